"""``flyinghand bench onboard``: the flight stack's CPU budget, by component, on one core.

The onboard service flies the twin in realtime as ``flyinghand-onboard`` runs it (100 Hz loop
under SCHED_FIFO, publishers just below, cameras on, a Zenoh session on 127.0.0.1 with a
subscriber in another process taking every key, as a ground station would), the whole process
pinned to one core. What the twin does stands in for the world, not the vehicle, and is left
out: its physics and sensor models (``backend.read`` / ``write``) and its rendering (separate
processes). Everything else is the vehicle's and is counted, in CPU time (not wall time):

- on the loop thread, per call (``time.thread_time_ns``, exclusive of nested counted calls):
  estimation; safety (device faults, command validation, failsafes, take-off, contact guard);
  reference shaping and goal; MPC; L1 (adaptation, compensation, predictor); allocation;
  camera pass-through (taking frames from the camera driver, their messages); publishing
  (state, telemetry, scene messages and their encoding, handing them to the outbox); the
  loop's timer (its last 0.2 ms before each tick spins, ``clock.py``); the rest of the tick
  (the loop's own bookkeeping, and this profile's ~20 wrapped calls);
- other threads, from ``/proc/self/task/*/schedstat`` over the window: the outbox's publisher
  threads (publishing), the camera driver's receive threads (``twin-camera-*``: camera
  pass-through; on the vehicle, the V4L2 reader), and Zenoh's runtime (everything else).

Headroom: one core minus the flight stack's CPU per second, at 100 Hz.
"""

from __future__ import annotations

import argparse
import os
import subprocess
import sys
import threading
import time
from collections import defaultdict
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
from flyinghand.onboard import service as service_module
from flyinghand.onboard.app import DEFAULT_RT_PRIORITY
from flyinghand.onboard.stack import StackConfig, build_stack
from flyinghand.shared import messages as msg
from flyinghand.shared.benchreport import percentiles, report
from flyinghand.shared.messages import Mode
from flyinghand.shared.realtime import freeze_startup_heap, take_realtime_priority
from flyinghand.shared.transport import TransportConfig, free_loopback_endpoint, open_session
from flyinghand.shared.vehicle import load_vehicle_params

LOOP_PARTS = (
    "estimation",
    "safety",
    "reference",
    "mpc",
    "l1",
    "allocation",
    "camera_passthrough",
    "publishing",
    "loop_timer",
)
WORLD = "world"
"""The twin's physics and sensor models: not counted."""

SUBSCRIBER = """
import sys, time, zenoh
conf = zenoh.Config()
conf.insert_json5("mode", '"peer"')
conf.insert_json5("connect/endpoints", '["' + sys.argv[1] + '"]')
conf.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(conf)
n = [0, 0]
def on(sample):
    n[0] += 1; n[1] += len(sample.payload)
sub = s.declare_subscriber("**", on)
print("ready", flush=True)
sys.stdin.readline()
print(n[0], n[1], flush=True)
"""


class CallProfile:
    """Thread CPU time per part, exclusive of the counted calls nested inside (so a message's
    encoding inside publishing counts once, to the part of the innermost wrapper)."""

    def __init__(self) -> None:
        self.tick: dict[str, int] = defaultdict(int)
        self._stack: list[int] = []  # child time of each open call (ns)

    def wrap(self, part: str, fn: Callable[..., Any]) -> Callable[..., Any]:
        def timed(*args: Any, **kwargs: Any) -> Any:
            self._stack.append(0)
            t0 = time.thread_time_ns()
            try:
                return fn(*args, **kwargs)
            finally:
                spent = time.thread_time_ns() - t0
                children = self._stack.pop()
                self.tick[part] += spent - children
                if self._stack:
                    self._stack[-1] += spent

        return timed

    def take(self) -> dict[str, int]:
        out, self.tick = self.tick, defaultdict(int)
        return out


def _threads() -> dict[int, tuple[str, int]]:
    """(name, CPU ns) of each thread of this process: Python's name for its own threads (their
    OS name is the process's on Python 3.11), the OS name for Zenoh's."""
    python_names = {t.native_id: t.name for t in threading.enumerate()}
    out = {}
    for task in Path("/proc/self/task").iterdir():
        try:
            name = python_names.get(int(task.name)) or (task / "comm").read_text().strip()
            ns = int((task / "schedstat").read_text().split()[0])
        except (OSError, ValueError, IndexError):
            continue  # it ended meanwhile
        out[int(task.name)] = (name, ns)
    return out


def _thread_part(name: str) -> str:
    if name.startswith("outbox-"):
        return "publishing"
    if name.startswith("twin-camera-"):
        return "camera_passthrough"
    return "zenoh_runtime"


def _instrument(svc, prof: CallProfile) -> None:
    """Wrap the service's parts in ``prof`` (instance attributes shadow the methods)."""
    safety = ("_device_faults", "_drain_inbox", "_failsafes", "_finish_takeoff", "_guard_contact")
    for name in safety:
        setattr(svc, name, prof.wrap("safety", getattr(svc, name)))
    svc._update_goal = prof.wrap("reference", svc._update_goal)
    svc.shaper.step = prof.wrap("reference", svc.shaper.step)
    svc._publish = prof.wrap("publishing", svc._publish)
    svc.outbox.flush = prof.wrap("publishing", svc.outbox.flush)
    svc.allocator.allocate = prof.wrap("allocation", svc.allocator.allocate)
    svc.clock.wait_next_tick = prof.wrap("loop_timer", svc.clock.wait_next_tick)
    ctl = svc.controller
    mpc = getattr(ctl, "inner", ctl)
    mpc.compute = prof.wrap("mpc", mpc.compute)
    if mpc is not ctl:  # the L1 wrapper's own work (its output) is L1's
        ctl.compute = prof.wrap("l1", ctl.compute)
    l1 = getattr(ctl, "l1", None)
    if l1 is not None:
        for name in ("adapt", "compensate", "predict"):
            setattr(l1, name, prof.wrap("l1", getattr(l1, name)))
    backend = svc.backend
    backend.read = prof.wrap(WORLD, backend.read)
    backend.write = prof.wrap(WORLD, backend.write)
    backend.read_cameras = prof.wrap("camera_passthrough", backend.read_cameras)
    estimate = service_module.estimate_state
    service_module.estimate_state = prof.wrap("estimation", estimate)
    # Camera frames' messages are pass-through; every other message is publishing.
    encode = msg.encode

    def encode_by_kind(m: Any) -> bytes:
        return (camera_encode if isinstance(m, msg.CameraFrame) else encode)(m)

    camera_encode = prof.wrap("camera_passthrough", encode)
    service_module.msg = _Messages(encode_by_kind)


class _Messages:
    """``shared.messages`` as the service sees it, with ``encode`` routed by message kind."""

    def __init__(self, encode: Callable[[Any], bytes]) -> None:
        self.encode = encode

    def __getattr__(self, name: str) -> Any:
        return getattr(msg, name)


def run_bench_onboard(args: argparse.Namespace) -> int:
    params = load_vehicle_params()
    core = sorted(os.sched_getaffinity(0))[0]
    endpoint = free_loopback_endpoint()
    session = open_session(TransportConfig(listen=(endpoint,)))
    cfg = StackConfig(start="hover", cameras=True, publisher_priority=DEFAULT_RT_PRIORITY - 1)
    service = build_stack(cfg, params=params, session=session)
    sub = subprocess.Popen(
        [sys.executable, "-c", SUBSCRIBER, endpoint],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
    )
    prof = CallProfile()
    estimate, message_module = service_module.estimate_state, service_module.msg
    rt = False
    try:
        if sub.stdout is None or sub.stdout.readline().strip() != "ready":
            raise RuntimeError("the subscriber process did not start")
        _instrument(service, prof)
        service.start()  # the camera processes start here, on every core (the world's)
        os.sched_setaffinity(0, {core})  # the flight stack: this process, one core
        freeze_startup_heap()
        rt = take_realtime_priority(DEFAULT_RT_PRIORITY, "bench loop")
        figures = _fly(service, prof, args.seconds)
        sub.stdin.write("\n")
        sub.stdin.flush()
        got = sub.stdout.readline().split()
        figures["subscriber_samples"] = int(got[0]) if got else 0
        figures["subscriber_mb"] = int(got[1]) / 1e6 if got else 0.0
    finally:
        if rt:
            os.sched_setscheduler(0, os.SCHED_OTHER, os.sched_param(0))
        service_module.estimate_state, service_module.msg = estimate, message_module
        service.close()
        session.close()
        sub.kill()
        sub.wait(timeout=10)
    figures["core"] = core
    figures["sched_fifo"] = int(rt)
    report("onboard", figures, args.json)
    return 0


def _fly(service, prof: CallProfile, seconds: float) -> dict[str, float | int | str]:
    clock = service.clock
    lease = msg.decode(
        service.request_control(msg.encode(msg.ControlRequest(station="bench onboard"))),
        msg.ControlReply,
    ).lease
    ee = np.array(service.backend.config.hover_ee)
    warmup = round(3.0 / clock.period)  # into TRACKING, the solver and caches warm
    n = round(seconds / clock.period)
    per_tick: list[dict[str, int]] = []
    loop_ns: list[int] = []
    before: dict[int, tuple[str, int]] = {}
    frames0 = 0
    t_start = 0.0
    for i in range(warmup + n):
        if i % 5 == 0:  # a ground station streaming targets at 20 Hz, on a slow circle
            a = 0.5 * clock.now()
            goal = ee + 0.1 * np.array([np.sin(a), 1 - np.cos(a), 0.0])
            target = msg.EETarget(seq=i, stamp=clock.now(), ee_pos=tuple(goal), lease=lease)
            service.submit(service.keys.ee_target, msg.encode(target))
        if i == 1:
            track = msg.ModeCommand(seq=0, request="track", lease=lease)
            service.submit(service.keys.mode_cmd, msg.encode(track))
        if i == warmup:
            if service.mode is not Mode.TRACKING:
                raise RuntimeError(f"not tracking after the warm-up: {service.mode}")
            before, frames0, t_start = _threads(), service._seq["camera"], time.monotonic()
            prof.take()
        t0 = time.thread_time_ns()
        service.tick()  # its timer's wait is inside: counted as loop_timer
        spent = time.thread_time_ns() - t0
        if i >= warmup:
            per_tick.append(prof.take())
            loop_ns.append(spent)
    wall = time.monotonic() - t_start
    after = _threads()
    frames = service._seq["camera"] - frames0
    return _budget(per_tick, loop_ns, before, after, wall, frames, clock)


def _budget(per_tick, loop_ns, before, after, wall, frames, clock) -> dict[str, float | int]:
    n = len(per_tick)
    main = os.getpid()
    f: dict[str, float | int] = {"ticks": n, "seconds": wall}
    parts = {p: np.array([t.get(p, 0) for t in per_tick]) / 1e6 for p in LOOP_PARTS}
    world = np.array([t.get(WORLD, 0) for t in per_tick]) / 1e6
    loop = np.array(loop_ns) / 1e6
    rest = loop - world - sum(parts.values())
    stack_per_tick = loop - world
    threads: dict[str, float] = defaultdict(float)
    runtime_names: set[str] = set()
    for tid, (name, ns) in after.items():
        if tid == main or tid not in before:
            continue
        part = _thread_part(name)
        threads[part] += (ns - before[tid][1]) / 1e6
        if part == "zenoh_runtime":
            runtime_names.add(name.rstrip("0123456789-"))
    per_s = {p: float(parts[p].sum()) / wall for p in LOOP_PARTS}
    per_s["loop_other"] = float(rest.sum()) / wall
    for p, ms in threads.items():
        per_s[p] = per_s.get(p, 0.0) + ms / wall
    per_s.setdefault("zenoh_runtime", 0.0)
    for p in LOOP_PARTS:
        f[f"{p}_ms_per_tick_p50"] = float(np.median(parts[p]))
        f[f"{p}_ms_per_tick_p99"] = float(np.percentile(parts[p], 99))
    f["loop_other_ms_per_tick_p50"] = float(np.median(rest))
    for p, v in per_s.items():
        f[f"{p}_cpu_ms_per_s"] = v
    total = sum(per_s.values())
    f |= percentiles(stack_per_tick, "loop_thread_stack", "ms")
    f |= {
        "world_excluded_ms_per_tick_p50": float(np.median(world)),
        "flight_stack_cpu_ms_per_s": total,
        "flight_stack_core_fraction": total / 1000.0,
        "headroom_pct_of_one_core": 100.0 * (1.0 - total / 1000.0),
        "tick_rate_hz": n / wall,
        "late_ticks": clock.late_ticks,
        "overruns": clock.overruns,
        "camera_frames_per_s": frames / wall,
        "zenoh_runtime_threads": ", ".join(sorted(runtime_names)),
    }
    return f
