"""What the operator's plots and status line show: link latency and a rolling telemetry history.

Link latency is measured on the ground's own clock, so the two machines need no clock sync:
each target carries its send time, the onboard state echoes the stamp of the newest target it
accepted, and the ground takes arrival minus that stamp — command -> onboard acceptance -> state
back, once per acknowledged target. Jitter is the mean absolute change between consecutive
latencies (the RFC 3550 interarrival-jitter idea without its smoothing), in the same units.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

import numpy as np
from flyinghand.shared import messages as msg

SENT_KEPT = 4096
"""Targets remembered for matching acknowledgements: 80 s at 50 Hz."""


class LatencyMonitor:
    """Command -> acknowledgement latency (ms) over the newest ``window`` acknowledged targets
    that this link sent (``sent``): the vehicle acknowledges whichever pilot's target it
    flies, and a watching station measured another pilot's acks against its own clock
    (11 s "command→ack" beside `flyinghand fly`, whose link had started 11 s later)."""

    def __init__(self, window: int = 256) -> None:
        self.samples: deque[float] = deque(maxlen=window)
        self.acks: deque[tuple[int, float]] = deque(maxlen=window)
        """(seq, arrival s) of each newly acknowledged target of ours, oldest first."""
        self.total = 0
        self._last_seq = -1
        self._sent: dict[int, float] = {}
        """stamp by seq of the targets this link sent, oldest first (seqs only grow)."""
        self._lock = threading.Lock()  # sends from the UI's threads, acks from Zenoh's

    def sent(self, seq: int, stamp: float) -> None:
        """A target this link sent: only its acknowledgement is a latency of ours."""
        with self._lock:
            self._sent[seq] = stamp
            if len(self._sent) > SENT_KEPT:
                del self._sent[next(iter(self._sent))]

    def on_state(self, state: msg.VehicleState, arrival_s: float) -> float | None:
        """Record the latency this state acknowledges (once per target); returns it in ms."""
        seq, stamp = state.target_ack_seq, state.target_ack_stamp
        with self._lock:
            ours = self._sent.get(seq)
        if seq <= self._last_seq or seq < 0 or ours is None or abs(ours - stamp) > 1e-9:
            # Seen already, none yet, or not a target of ours (another pilot's, or one from
            # before the link restarted): nothing to measure.
            return None
        self._last_seq = seq
        latency_ms = 1e3 * (arrival_s - stamp)
        self.acks.append((seq, arrival_s))
        self.samples.append(latency_ms)
        self.total += 1
        return latency_ms

    def first_ack_at_or_after(self, seq: int) -> float | None:
        """Arrival time of the first state acknowledging ``seq`` or a newer target."""
        for s, arrival in list(self.acks):
            if s >= seq:
                return arrival
        return None

    def reset(self) -> None:
        """Forget the sequence (the link was reopened: seqs start again)."""
        self._last_seq = -1

    def _samples(self) -> list[float]:
        # A copy first: the link's callback thread appends while the UI reads, and numpy's
        # conversion of a deque can let it in mid-way ("deque mutated during iteration",
        # which reached the operator's log); list() copies without letting go of the GIL.
        return list(self.samples)

    def percentile(self, q: float) -> float | None:
        samples = self._samples()
        return float(np.percentile(samples, q)) if samples else None

    def jitter_ms(self) -> float | None:
        samples = self._samples()
        if len(samples) < 2:
            return None
        return float(np.mean(np.abs(np.diff(samples))))


@dataclass(frozen=True)
class PlotSpec:
    title: str
    unit: str
    series: tuple[str, ...]


PLOTS: dict[str, PlotSpec] = {
    "ee_error": PlotSpec("EE tracking error", "cm", ("error",)),
    "solve": PlotSpec("MPC solve time", "ms", ("solve",)),
    "l1_force": PlotSpec("L1 force estimate", "N", ("x", "y", "z")),
    "l1_torque": PlotSpec("L1 torque estimate", "N m", ("x", "y", "z")),
    "latency": PlotSpec("Link latency (command -> ack)", "ms", ("latency",)),
}


PLOT_POINTS = 400
"""Points per plotted series sent to a browser, at most."""


class TelemetryHistory:
    """The last ``window_s`` seconds of each plotted quantity, sampled as telemetry arrives."""

    def __init__(self, window_s: float = 20.0, max_points: int = 2048) -> None:
        self.window_s = window_s
        self._t: deque[float] = deque(maxlen=max_points)
        self._rows: deque[tuple[float, ...]] = deque(maxlen=max_points)
        self._columns = [(key, s) for key, spec in PLOTS.items() for s in spec.series]

    def add(self, t: float, tel: msg.Telemetry, latency_ms: float | None) -> None:
        row = (
            100.0 * tel.ee_error_m,
            tel.solve_ms,
            *tel.l1_wrench[:3],
            *tel.l1_wrench[3:],
            np.nan if latency_ms is None else latency_ms,
        )
        assert len(row) == len(self._columns)
        self._t.append(t)
        self._rows.append(tuple(float(v) if np.isfinite(v) else np.nan for v in row))

    def __len__(self) -> int:
        return len(self._t)

    def plot_data(
        self, key: str, now: float, max_points: int = PLOT_POINTS
    ) -> tuple[np.ndarray, ...]:
        """(seconds relative to ``now``, one array per series) over the window, as float32, at
        most ``max_points`` long: beyond that each run of rows becomes its first and last time
        with each series' minimum and maximum, so a spike still shows (a stride would drop it).
        A plot a few hundred pixels wide shows no more, and the full 100 Hz window (~2,000
        rows a series, five plots four times a second) was most of the ~0.6 MB/s the station
        sent every browser."""
        cols = [i for i, (k, _) in enumerate(self._columns) if k == key]
        if not cols:
            raise KeyError(f"no plot named {key!r} (have: {', '.join(PLOTS)})")
        t = np.asarray(self._t, float)
        rows = np.asarray(self._rows, float).reshape(len(t), len(self._columns))[:, cols]
        # Rows without this quantity (no latency sample yet) are left out rather than sent as
        # NaN, which breaks the plot's auto-scaling.
        keep = (t >= now - self.window_s) & np.isfinite(rows).all(axis=1)
        t, rows = t[keep] - now, rows[keep]
        if len(t) > max_points:
            starts = np.linspace(0, len(t), max_points // 2, endpoint=False).astype(int)
            ends = np.append(starts[1:], len(t)) - 1
            t = np.stack([t[starts], t[ends]], axis=1).ravel()
            lo, hi = np.minimum.reduceat(rows, starts), np.maximum.reduceat(rows, starts)
            rows = np.stack([lo, hi], axis=1).reshape(-1, rows.shape[1])
        return (t.astype(np.float32), *rows.T.astype(np.float32))
