"""The flight loop never waits on the network: link faults a field team would try, against the
onboard service as its own process (realtime clock, 127.0.0.1), with misbehaving peers as
separate processes (tests/link_fault_client.py) and a healthy ground client (this process)
holding a fixed EE target.

Bounds (the issue's acceptance): loop period p99 <= 12 ms and max <= 30 ms, no overrun, the EE
within 3 cm of the held target, state at >= 95 Hz at the healthy client.
"""

from __future__ import annotations

import json
import math
import signal
import subprocess
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path

import msgspec
import numpy as np
import pytest
import zenoh
from flyinghand.groundstation.link import VehicleLink
from flyinghand.shared import messages as msg
from flyinghand.shared.messages import Mode
from flyinghand.shared.transport import TransportConfig
from flyinghand.webui.app import free_loopback_endpoint, onboard_command

HERE = Path(__file__).parent
PERIOD_P99_MS = 12.0
PERIOD_MAX_MS = 30.0
EE_BOUND_M = 0.03
STATE_RATE_HZ = 95.0
ONBOARD_OPTS = ("--start", "hover", "--clock", "realtime")
"""The default stack: MPC + L1, both cameras at 30 Hz."""
STATUS_PERIOD_S = 0.5
"""Onboard sends at most one rejection per (key, code) per this period (onboard/inbox.py)."""


def _wait(predicate, timeout, what):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


def _finite(value) -> bool:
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
    non_finite: list[str] = field(default_factory=list)
    t0: float = 0.0
    t1: float = 0.0


class Observer:
    """Records every state, telemetry and status message into the open window."""

    def __init__(self, link: VehicleLink) -> None:
        self.window: Window | None = None
        self.non_finite: list[str] = []
        k = link.keys
        s = link.session
        self._subs = [
            s.declare_subscriber(k.state, self._cb(msg.VehicleState)),
            s.declare_subscriber(k.telemetry, self._cb(msg.Telemetry)),
            s.declare_subscriber(k.status, self._cb(msg.Status)),
        ]

    def _cb(self, kind):
        def cb(sample: zenoh.Sample) -> None:
            m = msg.decode(sample.payload.to_bytes(), kind)
            if not _finite(list(msgspec.structs.astuple(m))):
                self.non_finite.append(f"{kind.__name__}: {m}"[:300])
            w = self.window
            if w is None:
                return
            if kind is msg.VehicleState:
                w.states.append((time.monotonic(), m))
            elif kind is msg.Telemetry:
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


class Holder:
    """Streams one fixed EE target at 50 Hz, and asks for TRACKING until onboard grants it."""

    def __init__(self, link: VehicleLink, target: tuple[float, float, float]) -> None:
        self.link = link
        self.target = target
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        i = 0
        while not self._stop.is_set() and i < 50 * 600:  # bounded: 10 minutes at most
            self.link.send_target(self.target)
            state = self.link.state.latest
            if i % 25 == 10 and state is not None and state.mode is not Mode.TRACKING:
                self.link.send_mode("track")
            i += 1
            time.sleep(0.02)

    def stop(self) -> None:
        self._stop.set()
        self._thread.join(timeout=5)


@dataclass
class Flight:
    proc: subprocess.Popen
    link: VehicleLink
    endpoint: str
    log_path: Path
    observer: Observer
    target: np.ndarray
    holder: Holder


@pytest.fixture
def flight(tmp_path):
    """The onboard twin hovering, tracking a fixed target held by a healthy client, settled."""
    endpoint = free_loopback_endpoint()
    log_path = tmp_path / "onboard.log"
    log = open(log_path, "w")  # noqa: SIM115 - open for the fixture lifetime
    proc = subprocess.Popen(
        onboard_command("--listen", endpoint, *ONBOARD_OPTS),
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    link = VehicleLink(TransportConfig(connect=(endpoint,)), source="healthy")
    observer = Observer(link)
    holder = None
    try:
        _wait(lambda: link.state.count > 50, 60, "state from the onboard process")
        target = np.array(link.state.latest.ee_pos)
        holder = Holder(link, tuple(target))
        _wait(lambda: link.state.latest.mode is Mode.TRACKING, 20, "TRACKING")
        time.sleep(3.0)  # settle on the held target
        yield Flight(proc, link, endpoint, log_path, observer, target, holder)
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
        log.close()
        print(log_path.read_text()[-3000:])


def _fault(f: Flight, tmp_path: Path, mode: str, *extra: str) -> tuple[subprocess.Popen, Path]:
    out = tmp_path / f"{mode}.json"
    cmd = [sys.executable, str(HERE / "link_fault_client.py"), mode]
    cmd += ["--connect", f.endpoint, "--out", str(out), *extra]
    return subprocess.Popen(cmd), out


def _finish(proc: subprocess.Popen, out: Path) -> dict:
    assert proc.wait(timeout=60) == 0, f"fault client exited {proc.returncode}"
    return json.loads(out.read_text())


def _assert_flight_held(f: Flight, w: Window, *, also: tuple[Mode, ...] = ()) -> str:
    """The loop and the vehicle bounds over one window; returns a one-line summary. The vehicle
    stays TRACKING, or in one of the modes ``also`` allows."""
    tel = w.telemetry
    assert len(tel) > 100, f"only {len(tel)} telemetry messages in the window"
    periods = np.array([t.period_ms for t in tel])
    seqs = np.array([t.seq for t in tel])
    missed = int((np.diff(seqs) - 1).sum())
    p99, pmax = float(np.percentile(periods, 99)), float(periods.max())
    overruns = tel[-1].overruns - tel[0].overruns
    rate = len(w.states) / (w.t1 - w.t0)
    err = max(float(np.linalg.norm(np.array(s.ee_pos) - f.target)) for _, s in w.states)
    modes = {s.mode for _, s in w.states}
    summary = (
        f"period p99 {p99:.2f} ms, max {pmax:.2f} ms, overruns {overruns}, "
        f"telemetry missed {missed}, state {rate:.1f} Hz, EE deviation {err * 100:.2f} cm, "
        f"modes {sorted(modes)}"
    )
    print(summary)
    for i in np.argsort(periods)[-5:][::-1]:  # the longest periods, for a failing run's reader
        t = tel[i]
        print(f"  tick {t.seq}: period {t.period_ms:.1f} ms, compute {t.tick_ms:.1f} ms")
    assert f.proc.poll() is None, "the onboard process died"
    assert p99 <= PERIOD_P99_MS, summary
    assert pmax <= PERIOD_MAX_MS, summary
    assert overruns == 0, summary
    assert rate >= STATE_RATE_HZ, summary
    assert err <= EE_BOUND_M, summary
    assert modes <= {Mode.TRACKING, *also}, summary
    return summary


def test_a_slow_subscriber_does_not_stall_the_loop(flight, tmp_path):
    f = flight
    slow, slow_out = _fault(f, tmp_path, "slow-subscriber", "--seconds", "32", "--sleep", "0.2")
    bad, bad_out = _fault(f, tmp_path, "bad-targets", "--seconds", "32", "--hz", "100")
    # Both connected and running (they wait 0.5 s after connecting). The backlog takes ~18 s to
    # fill the subscriber's queue, the sockets and onboard's transmit queue: watch for 30 s.
    time.sleep(1.5)
    w = f.observer.record(30.0)
    slow_summary, bad_summary = _finish(slow, slow_out), _finish(bad, bad_out)
    print(f"slow subscriber received {slow_summary['received']}; bad targets {bad_summary}")
    assert bad_summary["sent"] >= 3000  # ~100 per second for 32 s
    _assert_flight_held(f, w)
    assert not f.observer.non_finite, f.observer.non_finite[:3]


def test_a_flood_of_bad_payloads_does_not_starve_the_loop(flight, tmp_path):
    f = flight
    log_before = f.log_path.stat().st_size
    flood, flood_out = _fault(f, tmp_path, "flood", "--seconds", "3", "--count", "1000000")
    time.sleep(0.4)
    w = f.observer.record(5.0)  # the 3 s flood and what follows it
    summary = _finish(flood, flood_out)
    print(f"flood: {summary}")
    assert summary["sent"] >= 100_000, summary
    # The flood drowns the healthy client's targets on the same key (a ring keeps the newest
    # payloads, a tick checks the newest few): onboard may HOLD at the last safe pose, and
    # tracks again once the flood is over.
    _assert_flight_held(f, w, also=(Mode.HOLD,))
    _wait(lambda: f.link.state.latest.mode is Mode.TRACKING, 5, "TRACKING again after the flood")
    assert not f.observer.non_finite, f.observer.non_finite[:3]

    # Rejections are rate-limited per (key, code) and never echo a payload.
    rejected = [s for s in w.statuses if not s.accepted]
    pairs = {(s.ref_key, s.code) for s in rejected}
    bound = len(pairs) * (math.ceil((w.t1 - w.t0) / STATUS_PERIOD_S) + 1)
    longest = max((len(s.reason) for s in w.statuses), default=0)
    print(f"{len(rejected)} rejection statuses over {len(pairs)} (key, code) pairs, bound {bound}")
    assert rejected, "the flood got no rejection at all"
    assert len(rejected) <= bound
    assert longest <= msg.MAX_REASON_CHARS
    assert {s.code for s in rejected} >= {msg.StatusCode.MALFORMED, msg.StatusCode.SCHEMA_MISMATCH}
    assert sum(s.suppressed for s in rejected) > 1000, "suppressed rejections are counted"
    growth = f.log_path.stat().st_size - log_before
    print(f"onboard log grew {growth} bytes")
    assert growth <= 64_000
    # The link's health, as onboard counts it, reaches the ground.
    tel = f.link.telemetry.latest
    print(
        f"telemetry: inbox_overflows {tel.inbox_overflows}, commands_shed {tel.commands_shed}, "
        f"oversize {tel.oversize_payloads}, suppressed {tel.rejections_suppressed}, "
        f"statuses_dropped {tel.statuses_dropped}, superseded {tel.messages_superseded}"
    )
    assert tel.inbox_overflows > 100  # rings found full on many of the flood's ~300 ticks
    assert tel.commands_shed > 1000  # superseded targets, never decoded
    assert tel.oversize_payloads > 0  # the 100 kB ones
    assert tel.rejections_suppressed >= sum(s.suppressed for s in rejected)
