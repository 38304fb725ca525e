"""Camera flow control towards one browser: only the newest frame, never a backlog.

Sending every frame to a browser that cannot keep up does not drop frames, it queues them —
in the websocket and the kernel's socket buffers, seconds deep on loopback — and the operator
watches the past. So each browser reports every frame it has decoded (by the frame's tag),
and a camera sends that browser a new frame only once the previous one was shown: at most one
frame in flight, and whichever frame is newest when the browser is ready goes next. A lost
report is covered by a timeout, after which the newest frame goes anyway.
"""

from __future__ import annotations

from collections import deque

import numpy as np


class FrameGate:
    """One camera's frames to one browser."""

    def __init__(self, ack_timeout_s: float = 0.5) -> None:
        self.ack_timeout_s = ack_timeout_s
        self.in_flight: int | None = None
        self._sent_at = 0.0
        self._last_sent = -1
        self.sent = 0
        self.shown = 0
        self._shown_at: deque[float] = deque(maxlen=256)
        self.latency_ms: deque[float] = deque(maxlen=256)
        """Capture -> decoded in the browser, as the browser measured it."""

    def offer(self, seq: int, now: float) -> bool:
        """Whether to send frame ``seq`` now (and if so, it counts as in flight)."""
        if seq == self._last_sent:  # (not <=: a restarted camera counts from 0 again)
            return False
        if self.in_flight is not None and now - self._sent_at < self.ack_timeout_s:
            return False
        self.in_flight, self._sent_at, self._last_sent = seq, now, seq
        self.sent += 1
        return True

    def on_shown(self, seq: int, latency_ms: float, now: float) -> None:
        if self.in_flight is not None and seq >= self.in_flight:
            self.in_flight = None
        self.shown += 1
        self._shown_at.append(now)
        if np.isfinite(latency_ms) and latency_ms >= 0:
            self.latency_ms.append(latency_ms)

    def shown_rate_hz(self, now: float, window_s: float = 2.0) -> float:
        # Copied first (list() does not let go of the GIL): the browser's reports append from
        # viser's thread while the UI reads, and iterating the deque itself raised
        # "deque mutated during iteration" into the operator's log.
        recent = [t for t in list(self._shown_at) if now - t <= window_s]
        return 0.0 if len(recent) < 2 else (len(recent) - 1) / (recent[-1] - recent[0])

    def latency_p50_ms(self) -> float | None:
        latency = list(self.latency_ms)
        return float(np.median(latency)) if latency else None


def parse_shown(report: str) -> tuple[str, int, float]:
    """A browser's "camera:seq:latency_ms" report; ValueError names what is wrong."""
    parts = report.split(":")
    if len(parts) != 3:
        raise ValueError(f"frame report {report!r} is not camera:seq:latency_ms")
    return parts[0], int(parts[1]), float(parts[2])
