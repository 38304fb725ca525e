"""`flyinghand bench link`: what misbehaving peers do to the 100 Hz flight loop.

The onboard service runs as `flyinghand onboard` does (realtime clock, MPC + L1, both cameras
at 30 Hz, hovering) in a child process on a free loopback port. A healthy ground client (this
process) holds a fixed EE target, asks for TRACKING, and records every state, telemetry and
status message. Misbehaving peers (``faultpeer.py``) run as processes of their own:

- ``slow-subscriber``: a subscriber on every onboard key sleeping 200 ms per sample, while a
  second peer sends 100 bad targets a second (so onboard has statuses to publish);
- ``flood``: as many mixed bad payloads as one process can send in 3 s on both command keys.

The loop's period comes from each tick's telemetry; ``telemetry_missed`` counts the ticks whose
telemetry the healthy client did not get (their periods are not in the figures).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import math
import signal
import subprocess
import sys
import tempfile
import threading
import time
from collections.abc import Iterator
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import numpy as np
import zenoh
from flyinghand.groundstation.link import VehicleLink
from flyinghand.shared import messages as msg
from flyinghand.shared.benchreport import percentiles, report
from flyinghand.shared.messages import Mode
from flyinghand.shared.transport import TransportConfig
from flyinghand.shared.waiting import wait_until

ONBOARD_OPTS = ("--start", "hover", "--clock", "realtime")
"""The default stack: MPC + L1, both cameras at 30 Hz, the loop under SCHED_FIFO."""
SCENARIOS = ("slow-subscriber", "flood", "partition", "delay", "loss")
NETWORK_FAULTS = ("partition", "delay", "loss")
"""Run in network namespaces joined by a faulty wire (``netfaults.py``)."""


def _finite(value: object) -> bool:
    if isinstance(value, float):
        return math.isfinite(value)
    if isinstance(value, list | tuple):
        return all(_finite(v) for v in value)
    return True


@dataclass
class Window:
    """What the healthy client saw while a window was open."""

    telemetry: list[msg.Telemetry] = field(default_factory=list)
    states: list[tuple[float, msg.VehicleState]] = field(default_factory=list)
    statuses: list[msg.Status] = field(default_factory=list)
    t0: float = 0.0
    t1: float = 0.0


class Observer:
    """Records every state, telemetry and status message into the open window, and any message
    with a non-finite number at any time."""

    def __init__(self, link: VehicleLink) -> None:
        self.window: Window | None = None
        self.non_finite: list[str] = []
        k, s = link.keys, link.session
        self._subs = [
            s.declare_subscriber(k.state, self._cb(msg.VehicleState)),
            s.declare_subscriber(k.telemetry, self._cb(msg.Telemetry)),
            s.declare_subscriber(k.status, self._cb(msg.Status)),
        ]

    def _cb(self, kind: type):
        def cb(sample: zenoh.Sample) -> None:
            m = msg.decode(sample.payload.to_bytes(), kind)
            if not _finite(list(msgspec.structs.astuple(m))):
                self.non_finite.append(f"{kind.__name__}: {m}"[:300])
            w = self.window
            if w is None:
                return
            if isinstance(m, msg.VehicleState):
                w.states.append((time.monotonic(), m))
            elif isinstance(m, msg.Telemetry):
                w.telemetry.append(m)
            else:
                w.statuses.append(m)

        return cb

    def record(self, seconds: float) -> Window:
        w = Window(t0=time.monotonic())
        self.window = w
        time.sleep(seconds)
        self.window = None
        w.t1 = time.monotonic()
        return w

    def close(self) -> None:
        for sub in self._subs:
            sub.undeclare()


HOLD_PERIOD_S = 0.02
"""The healthy client's target period (50 Hz)."""


class Holder:
    """Streams one fixed EE target at 50 Hz, and asks for TRACKING while onboard is not."""

    def __init__(self, link: VehicleLink, target: tuple[float, float, float]) -> None:
        self.link = link
        self.target = target
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="holder")
        self._thread.start()

    def _run(self) -> None:
        i = 0
        while not self._stop.is_set() and i < 50 * 600:  # bounded: 10 minutes at most
            self.link.send_target(self.target)
            state = self.link.state.latest
            if i % 25 == 10 and state is not None and state.mode is not Mode.TRACKING:
                self.link.send_mode("track")
            i += 1
            time.sleep(HOLD_PERIOD_S)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


@dataclass
class Flight:
    """The onboard process tracking a held target, and the healthy client watching it."""

    proc: subprocess.Popen
    link: VehicleLink
    endpoint: str
    log_path: Path
    observer: Observer
    target: np.ndarray


@contextlib.contextmanager
def held_flight(
    log_path: Path, *, onboard_opts: tuple[str, ...] = ONBOARD_OPTS
) -> Iterator[Flight]:
    """Start onboard, hold its hover EE pose as the target until TRACKING, settle 3 s."""
    from flyinghand.webui.app import free_loopback_endpoint, onboard_command

    endpoint = free_loopback_endpoint()
    with open(log_path, "w") as log:
        proc = subprocess.Popen(
            onboard_command("--listen", endpoint, *onboard_opts),
            stdout=log,
            stderr=subprocess.STDOUT,
        )
        link = VehicleLink(TransportConfig(connect=(endpoint,)), source="healthy")
        # Through the relay process, as the ground station sends: this process's Python
        # threads share one interpreter with the observer's 200 callbacks a second, beside
        # the fault peers on a 2-core machine, and a target sent from here alone was once
        # late by 0.3 s (a HOLD that was the test client's, not onboard's).
        link.start_relay(HOLD_PERIOD_S)
        observer = Observer(link)
        holder = None
        try:
            wait_until(lambda: link.state.count > 50, 60, "state from the onboard process")
            target = np.array(link.state.latest.ee_pos)
            holder = Holder(link, tuple(target))
            wait_until(lambda: link.state.latest.mode is Mode.TRACKING, 20, "TRACKING")
            time.sleep(3.0)  # settle on the held target
            yield Flight(proc, link, endpoint, log_path, observer, target)
        finally:
            if holder is not None:
                holder.stop()
            observer.close()
            link.close()
            proc.send_signal(signal.SIGTERM)
            try:
                proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                proc.kill()


@dataclass
class Result:
    """One scenario: what the healthy client saw, and what the faulty peers said they did;
    ``quiet``: the same loop figures over a window just before, with no faulty peer."""

    window: Window
    peers: dict[str, dict]
    log_growth_bytes: int
    figures: dict[str, float | int | str]
    quiet: dict[str, float | int | str]


def _peer(f: Flight, out_dir: Path, mode: str, *extra: str) -> tuple[subprocess.Popen, Path]:
    out = out_dir / f"{mode}.json"
    cmd = [sys.executable, "-m", "flyinghand.onboard.bench.faultpeer", mode]
    cmd += ["--connect", f.endpoint, "--out", str(out), *extra]
    return subprocess.Popen(cmd), out


def _finish(proc: subprocess.Popen, out: Path) -> dict:
    if proc.wait(timeout=60) != 0:
        raise RuntimeError(f"fault peer {out.stem} exited {proc.returncode}")
    return json.loads(out.read_text())


def loop_figures(f: Flight, w: Window) -> dict[str, float | int | str]:
    """Loop period, overruns, state rate and EE deviation over one window."""
    tel = w.telemetry
    if len(tel) < 100:
        raise RuntimeError(f"only {len(tel)} telemetry messages in the window")
    seqs = np.array([t.seq for t in tel])
    dev = [float(np.linalg.norm(np.array(s.ee_pos) - f.target)) for _, s in w.states]
    rejected = [s for s in w.statuses if not s.accepted]
    return {
        **percentiles([t.period_ms for t in tel], "loop_period", "ms"),
        "loop_overruns": tel[-1].overruns - tel[0].overruns,
        "loop_late_ticks": tel[-1].late_ticks - tel[0].late_ticks,
        "telemetry_missed": int((np.diff(seqs) - 1).sum()),
        "state_rate_hz": len(w.states) / (w.t1 - w.t0),
        "ee_deviation_cm_max": 100 * max(dev),
        "modes": ",".join(sorted({s.mode.value for _, s in w.states})),
        "rejection_statuses": len(rejected),
        "rejection_statuses_per_s": len(rejected) / (w.t1 - w.t0),
        "reason_chars_max": max((len(s.reason) for s in w.statuses), default=0),
        "onboard_alive": int(f.proc.poll() is None),
        "window_s": w.t1 - w.t0,
    }


QUIET_KEYS = (
    "loop_period_ms_p50",
    "loop_period_ms_p99",
    "loop_period_ms_max",
    "loop_overruns",
    "state_rate_hz",
    "ee_deviation_cm_max",
)
"""The quiet window's figures the bench prints beside each scenario's."""


def quiet_figures(f: Flight, seconds: float) -> dict[str, float | int | str]:
    """The loop figures with no faulty peer: what this machine gives the loop right now. The
    loop's period and overruns depend on the machine's speed (a 2-core VM's drifts 2x within
    minutes); a fault's cost is what it adds to these."""
    return loop_figures(f, f.observer.record(seconds))


def run_slow_subscriber(
    f: Flight,
    out_dir: Path,
    *,
    seconds: float = 30.0,
    sleep_s: float = 0.2,
    bad_hz: float = 100.0,
    quiet_s: float = 10.0,
) -> Result:
    """A subscriber on every onboard key sleeping ``sleep_s`` per sample and ``bad_hz`` bad
    targets from another peer, watched for ``seconds`` (the backlog takes ~18 s to fill the
    subscriber's queue, the sockets and onboard's transmit queue on this machine), after a
    quiet window of ``quiet_s``."""
    quiet = quiet_figures(f, quiet_s)
    run_s = f"{seconds + 2.0}"
    slow = _peer(f, out_dir, "slow-subscriber", "--seconds", run_s, "--sleep", f"{sleep_s}")
    bad = _peer(f, out_dir, "bad-targets", "--seconds", run_s, "--hz", f"{bad_hz}")
    time.sleep(1.5)  # both connected and running (they wait 0.5 s after connecting)
    size0 = f.log_path.stat().st_size
    w = f.observer.record(seconds)
    growth = f.log_path.stat().st_size - size0
    peers = {"slow-subscriber": _finish(*slow), "bad-targets": _finish(*bad)}
    figures = loop_figures(f, w) | {
        "slow_subscriber_samples": peers["slow-subscriber"]["received"],
        "bad_targets_sent": peers["bad-targets"]["sent"],
        "onboard_log_growth_kB": growth / 1e3,
    }
    return Result(w, peers, growth, figures, quiet)


def run_flood(
    f: Flight,
    out_dir: Path,
    *,
    seconds: float = 3.0,
    count: int = 1_000_000,
    watch_s: float = 5.0,
    quiet_s: float = 5.0,
) -> Result:
    """Up to ``count`` bad payloads in ``seconds`` on both command keys; watched for ``watch_s``
    from just after the flood starts, after a quiet window of ``quiet_s``."""
    quiet = quiet_figures(f, quiet_s)
    size0 = f.log_path.stat().st_size
    flood = _peer(f, out_dir, "flood", "--seconds", f"{seconds}", "--count", f"{count}")
    time.sleep(0.4)  # connected (the peer waits 0.5 s, then floods)
    w = f.observer.record(watch_s)
    peers = {"flood": _finish(*flood)}
    growth = f.log_path.stat().st_size - size0
    tel = f.link.telemetry.latest
    assert isinstance(tel, msg.Telemetry)
    figures = loop_figures(f, w) | {
        "flood_payloads_sent": peers["flood"]["sent"],
        "flood_MB_sent": peers["flood"]["bytes"] / 1e6,
        "flood_seconds": peers["flood"]["seconds"],
        "suppressed_rejections_reported": sum(s.suppressed for s in w.statuses),
        "onboard_log_growth_kB": growth / 1e3,
        "inbox_overflows": tel.inbox_overflows,
        "commands_shed": tel.commands_shed,
        "oversize_payloads": tel.oversize_payloads,
        "rejections_suppressed": tel.rejections_suppressed,
        "statuses_dropped": tel.statuses_dropped,
    }
    return Result(w, peers, growth, figures, quiet)


def run_bench_link(args: argparse.Namespace) -> int:
    out_dir = Path(tempfile.mkdtemp(prefix="fh-bench-link-"))
    names = args.scenarios.split(",")
    for name in names:
        if name not in SCENARIOS:
            raise SystemExit(f"--scenarios: {name!r} is not one of {', '.join(SCENARIOS)}")
    figures: dict[str, float | int | str] = {}
    for name in (n for n in names if n not in NETWORK_FAULTS):
        with held_flight(out_dir / f"onboard-{name}.log") as f:
            if name == "slow-subscriber":
                r = run_slow_subscriber(f, out_dir, seconds=args.seconds)
            else:
                r = run_flood(f, out_dir)
        key = name.replace("-", "_")
        figures |= {f"{key}_quiet_{k}": r.quiet[k] for k in QUIET_KEYS}
        figures |= {f"{key}_{k}": v for k, v in r.figures.items()}
    if faults := [n for n in names if n in NETWORK_FAULTS]:
        figures |= _network_faults(faults, out_dir, args)
    report("link", figures, args.json)
    print(f"\nonboard logs, pilot summaries and datasets in {out_dir}")
    return 0


def _network_faults(
    names: list[str], out_dir: Path, args: argparse.Namespace
) -> dict[str, float | int | str]:
    from flyinghand.onboard.bench import netfaults, netns

    if (why := netns.unavailable()) is not None:
        raise SystemExit(f"bench link {','.join(names)}: cannot make network namespaces: {why}")
    figures: dict[str, float | int | str] = {}
    # Stopped with SIGTERM, the namespaces and the processes in them are still removed.
    signal.signal(signal.SIGTERM, lambda *_: sys.exit(143))
    with netns.netns_link(seed=args.seed) as n:
        for name in names:
            if name == "partition":
                r = netfaults.run_partitions(
                    n, out_dir, cuts=args.cuts, long_cuts=args.long_cuts, seed=args.seed
                )
            elif name == "delay":
                r = netfaults.run_delays(n, out_dir)
            else:
                r = netfaults.run_losses(n, out_dir)
            figures |= {f"{name}_{k}": v for k, v in r.items()}
    return figures
