"""Network faults between the onboard service and a ground pilot, measured (``bench link``'s
``partition``, ``delay`` and ``loss`` scenarios).

The onboard service (twin, realtime, default stack, both cameras at 30 Hz) runs in its own
network namespace; the pilot (``netpilot.py``: target relay, 50 Hz targets, an operator's
recovery after a failsafe, the station's recorder) in another; they are joined only by the
``FaultWire`` (``netns.py``), whose faults this process sets. This process watches the vehicle
over a clean veth path, stamping each state with wall time as it arrives; the pilot stamps
what it does with the same clock, so a cut, a HOLD and a reconnection compare directly.

- ``partition``: cuts of random length (long enough for HOLD and LAND), each from steady
  TRACKING; figures: cut -> HOLD, cut -> LAND, heal -> the ground's first state, heal -> the
  vehicle's first new target; a few cuts longer than Zenoh's lease (10 s) end the session.
- ``delay``: a circle flown under each added one-way delay (jitter a fifth of it); the EE's
  RMSE against what the pilot commanded at that instant, and against onboard's reference.
- ``loss``: the circle under each packet-loss rate, both ways; one recorded episode per rate:
  how stale onboard's newest target gets, HOLDs, states and frames that reached the ground,
  the recorder's rows.
"""

from __future__ import annotations

import contextlib
import json
import random
import signal
import subprocess
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass
from itertools import pairwise
from pathlib import Path

import numpy as np
import zenoh
from flyinghand.onboard.bench.link import ONBOARD_OPTS
from flyinghand.onboard.bench.netns import ONBOARD_ADDR, ONBOARD_OBSERVED_ADDR, NetnsLink
from flyinghand.onboard.bench.netpilot import path_at
from flyinghand.shared import messages as msg
from flyinghand.shared.benchreport import percentiles
from flyinghand.shared.keys import Keys
from flyinghand.shared.messages import Mode
from flyinghand.shared.rotations import quat_to_matrix, tilt_deg
from flyinghand.shared.transport import TransportConfig, open_session
from flyinghand.shared.waiting import wait_until

PORT = 7447
CUT_S = (3.3, 6.0)
"""Short cuts: longer than the link timeout (3 s), so every one gives a HOLD and a LAND."""
LONG_CUT_S = 14.0
"""Longer than Zenoh's lease (10 s): the sessions close and must be opened again."""
DELAYS_MS = (0, 50, 100, 200, 300)
"""Ascending, at most 100 ms apart: a delay raised by d holds the queue d (in order)."""
LOSS_PCT = (0, 2, 5, 10)


@dataclass(frozen=True)
class Seen:
    t: float
    """Wall time of arrival over the clean path."""
    mode: Mode
    ee: np.ndarray
    ee_target: np.ndarray
    ack: int
    base: np.ndarray
    tilt_deg: float
    """Angle between the body's z axis and the world's: how far from upright."""


class Watch:
    """Every vehicle state and camera frame over the clean path (bounded by the run's length)."""

    def __init__(self, endpoint: str) -> None:
        self.session = open_session(TransportConfig(connect=(endpoint,)))
        keys = Keys()
        self.states: list[Seen] = []
        self.frames: list[float] = []
        self.target_ages: list[tuple[float, float]] = []
        """(arrival, age of onboard's newest target), from each tick's telemetry."""
        self._subs = [
            self.session.declare_subscriber(keys.state, self._on_state),
            self.session.declare_subscriber(keys.telemetry, self._on_telemetry),
            self.session.declare_subscriber(keys.cameras, self._on_frame),
        ]

    def _on_state(self, sample: zenoh.Sample) -> None:
        s = msg.decode(sample.payload.to_bytes(), msg.VehicleState)
        self.states.append(
            Seen(
                time.time(),
                s.mode,
                np.array(s.ee_pos),
                np.array(s.ee_target_pos),
                s.target_ack_seq,
                np.array(s.base_pos),
                tilt_deg(quat_to_matrix(np.array(s.base_quat))),
            )
        )

    def _on_telemetry(self, sample: zenoh.Sample) -> None:
        tel = msg.decode(sample.payload.to_bytes(), msg.Telemetry)
        self.target_ages.append((time.time(), tel.target_age_s))

    def _on_frame(self, _: zenoh.Sample) -> None:
        self.frames.append(time.time())  # counted, not decoded: the cameras' published rate

    @property
    def latest(self) -> Seen | None:
        return self.states[-1] if self.states else None

    def between(self, t0: float, t1: float) -> list[Seen]:
        return [s for s in self.states if t0 <= s.t < t1]

    def recent(self, seconds: float) -> list[Seen]:
        """The states of the last ``seconds``, read from the end (cheap while polled)."""
        since, out = time.time() - seconds, []
        for s in reversed(self.states):
            if s.t < since:
                break
            out.append(s)
        return out[::-1]

    def transitions(self, last_s: float = 60.0) -> str:
        """The mode changes of the last ``last_s`` seconds, each with its time from then and the
        base's position and tilt: what to print when a wait fails."""
        since, out, prev = time.time() - last_s, [], None
        for s in self.states:
            if s.t >= since and s.mode is not prev:
                at = ",".join(f"{v:.2f}" for v in s.base)
                out.append(f"{s.t - since:.2f} s {s.mode.value} (base {at}, {s.tilt_deg:.0f}°)")
            prev = s.mode
        return ", ".join(out)

    def first(self, pred, after: float, before: float = float("inf")) -> Seen | None:
        return next((s for s in self.states if after <= s.t < before and pred(s)), None)

    def save(self, path: Path) -> None:
        """Every state seen, for a look afterwards (``np.load``): where a run went wrong."""
        np.savez_compressed(
            path,
            t=np.array([s.t for s in self.states]),
            mode=np.array([s.mode.value for s in self.states]),
            base=np.array([s.base for s in self.states]).reshape(-1, 3),
            tilt_deg=np.array([s.tilt_deg for s in self.states]),
            ee=np.array([s.ee for s in self.states]).reshape(-1, 3),
            ee_target=np.array([s.ee_target for s in self.states]).reshape(-1, 3),
        )

    def close(self) -> None:
        self.session.close()


@dataclass
class FaultFlight:
    link: NetnsLink
    proc: subprocess.Popen
    pilot: subprocess.Popen
    watch: Watch
    center: np.ndarray
    t0: float
    out: Path

    def tracking_for(self, seconds: float) -> bool:
        """True once the last ``seconds`` of states were all TRACKING."""
        recent = self.watch.between(time.time() - seconds, time.time())
        return (
            bool(recent)
            and recent[0].t < time.time() - 0.9 * seconds
            and all(s.mode is Mode.TRACKING for s in recent)
        )

    def finish(self) -> dict:
        """Stop the pilot (it keeps its last episode and writes its summary)."""
        self.pilot.send_signal(signal.SIGTERM)
        if self.pilot.wait(timeout=90) != 0:
            raise RuntimeError(f"the ground pilot exited {self.pilot.returncode}")
        return json.loads(self.out.read_text())


@contextlib.contextmanager
def faulted_flight(
    link: NetnsLink,
    out_dir: Path,
    name: str,
    *,
    seconds: float,
    circle: bool,
    windows: tuple[float, ...] = (),
    record: bool = False,
) -> Iterator[FaultFlight]:
    """Onboard in its namespace, the pilot in the ground one, tracking before it yields."""
    from flyinghand.webui.app import onboard_command

    wire_ep, clean_ep = f"tcp/{ONBOARD_ADDR}:{PORT}", f"tcp/{ONBOARD_OBSERVED_ADDR}:{PORT}"
    out = out_dir / f"pilot-{name}.json"
    pilot = None
    with open(out_dir / f"onboard-{name}.log", "w") as log:
        cmd = onboard_command("--listen", wire_ep, "--listen", clean_ep, *ONBOARD_OPTS)
        proc = subprocess.Popen(link.run_in(link.onboard_ns, cmd), stdout=log, stderr=log)
        watch = Watch(clean_ep)
        try:
            wait_until(lambda: len(watch.states) > 50, 60, "state from the onboard namespace")
            center = watch.latest.ee.copy()
            t0 = time.time() + 5.0  # the circle starts once the pilot is up and tracking
            opts = ["--connect", wire_ep, "--center=" + ",".join(f"{v:.4f}" for v in center)]
            opts += ["--t0", f"{t0}", "--seconds", f"{seconds}", "--out", str(out)]
            opts += ["--circle"] * circle
            opts += ["--windows", ",".join(f"{t:.3f}" for t in windows)] * bool(windows)
            opts += ["--record", str(out_dir / f"dataset-{name}")] * record
            pilot_cmd = [sys.executable, "-m", "flyinghand.onboard.bench.netpilot", *opts]
            pilot = subprocess.Popen(link.run_in(link.ground_ns, pilot_cmd))
            wait_until(
                lambda: watch.latest.mode is Mode.TRACKING or pilot.poll() is not None,
                60,
                "TRACKING from the pilot",
            )
            if pilot.poll() is not None:
                raise RuntimeError(f"the ground pilot exited {pilot.returncode} before TRACKING")
            yield FaultFlight(link, proc, pilot, watch, center, t0, out)
        finally:
            if pilot is not None and pilot.poll() is None:
                pilot.kill()
                pilot.wait(timeout=10)
            watch.close()
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()
                proc.wait(timeout=5)


def _ms(values: list[float], name: str) -> dict[str, float]:
    if not values:
        return {f"{name}_ms_p50": float("nan"), f"{name}_ms_max": float("nan")}
    p = percentiles([1e3 * v for v in values], name, "ms")
    return {f"{name}_ms_p50": p[f"{name}_ms_p50"], f"{name}_ms_max": p[f"{name}_ms_max"]}


def run_partitions(
    link: NetnsLink, out_dir: Path, *, cuts: int, long_cuts: int, seed: int = 0
) -> dict[str, float | int | str]:
    """``cuts`` short cuts then ``long_cuts`` long ones, each from 2 s of steady TRACKING."""
    rng = random.Random(seed)
    plan = [rng.uniform(*CUT_S) for _ in range(cuts)] + [LONG_CUT_S] * long_cuts
    done: list[tuple[float, float, int]] = []  # (cut, heal, ack before the cut)
    budget = sum(plan) + 30.0 * len(plan) + 60.0
    with faulted_flight(link, out_dir, "partition", seconds=budget, circle=False) as f:
        not_recovered = 0
        for length in plan:
            try:
                wait_until(lambda: f.tracking_for(2.0), 40, "TRACKING again after the last cut")
            except TimeoutError:
                not_recovered += 1
                print(f"partition: not tracking 40 s after a cut: {f.watch.transitions()}")
                if not_recovered >= 2:  # stuck: the figures so far, not 40 s per cut left
                    print(f"partition: stopped after {len(done)} of {len(plan)} cuts")
                    break
                continue
            time.sleep(rng.uniform(0.0, 0.5))  # any phase of the 50 Hz stream
            ack = f.watch.latest.ack
            t_cut = time.time()
            link.wire.faults.partitioned = True
            time.sleep(length)
            link.wire.faults.partitioned = False
            done.append((t_cut, time.time(), ack))
        try:
            wait_until(lambda: f.tracking_for(1.0), 40, "TRACKING after the last cut")
        except TimeoutError:
            not_recovered += 1
            print(f"partition: not tracking after the last cut: {f.watch.transitions()}")
        pilot = f.finish()
        alive = f.proc.poll() is None
        watch = f.watch
        watch.save(out_dir / "states-partition.npz")
    holds, lands, to_state, to_target = [], [], {"short": [], "long": []}, {"short": [], "long": []}
    missed = {"hold": 0, "land": 0, "reconnect": 0}
    for (t_cut, t_heal, ack), length in zip(done, plan, strict=False):
        kind = "long" if length >= LONG_CUT_S else "short"
        hold = watch.first(lambda s: s.mode is Mode.HOLD, t_cut, t_heal)
        land = watch.first(lambda s: s.mode is Mode.LAND, t_cut, t_heal)
        for seen, into, key in ((hold, holds, "hold"), (land, lands, "land")):
            if seen is None:
                missed[key] += 1
            else:
                into.append(seen.t - t_cut)
        resumed = [g["resumed_at"] for g in pilot["state_gaps"] if g["resumed_at"] >= t_heal]
        fresh = watch.first(lambda s, a=ack: s.ack > a, t_heal)
        if not resumed or fresh is None:
            missed["reconnect"] += 1
            continue
        to_state[kind].append(min(resumed) - t_heal)
        to_target[kind].append(fresh.t - t_heal)
    return {
        "cuts": len(done),
        "cut_s_min": min(plan),
        "cut_s_max": max(plan),
        **_ms(holds, "cut_to_hold"),
        **_ms(lands, "cut_to_land"),
        "cuts_without_hold": missed["hold"],
        "cuts_without_land": missed["land"],
        **_ms(to_state["short"], "heal_to_ground_state"),
        **_ms(to_target["short"], "heal_to_onboard_target"),
        **_ms(to_state["long"], "long_cut_heal_to_ground_state"),
        **_ms(to_target["long"], "long_cut_heal_to_onboard_target"),
        "long_cuts": long_cuts,
        "cuts_not_reconnected": missed["reconnect"],
        "cuts_not_recovered": not_recovered,
        "pilot_recoveries": ",".join(f"{k}:{v}" for k, v in sorted(pilot["recoveries"].items())),
        "onboard_alive": int(alive),
    }


def _rmse(errors: list[float]) -> float:
    return 100 * float(np.sqrt(np.mean(np.square(errors)))) if errors else float("nan")


def _holds(states: list[Seen]) -> int:
    return sum(a.mode is not Mode.HOLD and b.mode is Mode.HOLD for a, b in pairwise(states))


def run_delays(
    link: NetnsLink,
    out_dir: Path,
    *,
    delays_ms: tuple[int, ...] = DELAYS_MS,
    settle_s: float = 4.0,
    window_s: float = 16.0,
) -> dict[str, float | int | str]:
    """The circle under each of ``delays_ms``: ``settle_s`` after each change, then scored over
    ``window_s``."""
    figures: dict[str, float | int | str] = {}
    budget = len(delays_ms) * (settle_s + window_s) + 60.0
    with faulted_flight(link, out_dir, "delay", seconds=budget, circle=True) as f:
        time.sleep(max(0.0, f.t0 + 2.0 - time.time()))  # on the circle
        for d in delays_ms:
            link.wire.faults.delay_s, link.wire.faults.jitter_s = d / 1e3, d / 5e3
            t_set = time.time()
            time.sleep(settle_s)
            link.wire.take_lateness()
            time.sleep(window_s)
            late = link.wire.take_lateness()
            states = f.watch.between(t_set + settle_s, time.time())
            intent = [np.linalg.norm(s.ee - path_at(s.t, f.center, f.t0, True)) for s in states]
            ref = [np.linalg.norm(s.ee - s.ee_target) for s in states]
            t_a, t_b = t_set + settle_s, time.time()
            ages = [1e3 * a for t, a in f.watch.target_ages if t_a <= t < t_b and a >= 0]
            figures |= {
                f"delay_{d}ms_rmse_vs_commanded_cm": _rmse(intent),
                f"delay_{d}ms_rmse_vs_onboard_reference_cm": _rmse(ref),
                f"delay_{d}ms_target_age_ms_p99": float(np.percentile(ages, 99)),
                f"delay_{d}ms_holds": _holds(f.watch.between(t_set, time.time())),
                f"delay_{d}ms_wire_late_ms_p99": 1e3 * float(np.percentile(late, 99)),
            }
        f.finish()
        figures["onboard_alive"] = int(f.proc.poll() is None)
    return figures


def run_losses(
    link: NetnsLink,
    out_dir: Path,
    *,
    losses_pct: tuple[int, ...] = LOSS_PCT,
    window_s: float = 20.0,
    lead_s: float = 40.0,
) -> dict[str, float | int | str]:
    """The circle under each of ``losses_pct``, each window one recorded episode; the first
    window opens ``lead_s`` from now (the pilot up and tracking well before)."""
    start = time.time() + lead_s
    edges = tuple(start + k * window_s for k in range(len(losses_pct) + 1))
    budget = edges[-1] - time.time() + 30.0
    figures: dict[str, float | int | str] = {}
    with faulted_flight(
        link, out_dir, "loss", seconds=budget, circle=True, windows=edges, record=True
    ) as f:
        for k, pct in enumerate(losses_pct):
            time.sleep(max(0.0, edges[k] - time.time()))
            link.wire.faults.loss = pct / 100
        time.sleep(max(0.0, edges[-1] + 1.0 - time.time()))
        link.wire.faults.loss = 0.0
        pilot = f.finish()
        alive = f.proc.poll() is None
    rows0 = slots0 = 0  # the dataset's counts are cumulative over its episodes
    for pct, w in zip(losses_pct, pilot["windows"], strict=False):
        seen = f.watch.between(w["t0"], w["t1"])
        acks = {s.ack for s in seen}
        published = len(f.watch.between(w["t0"], w["t1"]))
        frames = sum(1 for t in f.watch.frames if w["t0"] <= t < w["t1"])
        rec = w.get("recording", {})
        ages = [1e3 * a for t, a in f.watch.target_ages if w["t0"] <= t < w["t1"] and a >= 0]
        key = f"loss_{pct}pct"
        figures |= {
            f"{key}_targets_sent": w["targets_sent"],
            # Newest wins onboard: a target that arrives in a burst behind a retransmission is
            # superseded before a state shows it. Against the 0 % row, this is what loss costs.
            f"{key}_targets_never_newest_pct": 100 * (1 - len(acks) / max(1, w["targets_sent"])),
            f"{key}_target_age_ms_p99": float(np.percentile(ages, 99)) if ages else float("nan"),
            f"{key}_target_age_ms_max": max(ages, default=float("nan")),
            f"{key}_states_received_pct": 100 * w["states_received"] / max(1, published),
            f"{key}_camera_frames_received_pct": 100
            * sum(w["camera_frames_received"].values())
            / max(1, frames),
            f"{key}_holds": _holds(seen),
            f"{key}_rmse_vs_commanded_cm": _rmse(
                [np.linalg.norm(s.ee - path_at(s.t, f.center, f.t0, True)) for s in seen]
            ),
            f"{key}_recorder_rows": rec.get("rows", 0) - rows0,
            f"{key}_recorder_rows_missing": (rec.get("slots", 0) - slots0)
            - (rec.get("rows", 0) - rows0),
            f"{key}_recorder_camera_frames_missing": rec.get("camera_frames_missing", -1),
            f"{key}_dataset_problems": len(rec.get("problems", ["not recorded"])),
        }
        rows0, slots0 = rec.get("rows", rows0), rec.get("slots", slots0)
    figures["onboard_alive"] = int(alive)
    return figures
