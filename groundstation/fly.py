"""``flyinghand fly``: a pilot flying a vehicle over Zenoh, the same pilot objects as in lockstep.

``groundstation.episode`` flies a ``Pilot`` in-process against the twin, tick by tick; this
module flies the same pilot against whatever vehicle the link reaches (the twin in its own
process, or hardware), in real time:

1. wait for the vehicle's state and info (it must be up and reachable);
2. scripted pilots aim at objects: they need the vehicle's ``SceneState`` for the same task and
   layout seed they plan for (the twin publishes it when started with ``--scene``);
3. DISARMED: arm and wait for the take-off; then stream the EE-following target and ask for
   TRACKING, as the station's Track button does;
4. at the datasets' 50 Hz: observation (the newest state, scene, camera JPEGs) -> ``pilot.act``
   -> the station's rate limiter (onboard's reference speeds, as the autopilot's targets: a
   policy whose first action lies 80 cm away glides there instead of being rejected as a
   jump) -> target, sent through the target relay (its keep-alive covers a slow query);
5. end as an episode ends: some seconds after the task's success status, after the plan has
   finished, at the time limit — or at once if the vehicle leaves TRACKING (a failsafe, an
   e-stop), the link goes quiet or a target is rejected; then HOLD (``--land``: LAND).

A policy query runs in this loop: the chunk schedule counts in wall time, so a slow query
delays targets but never shifts which action belongs to which instant. The station's
autopilot (inference in a worker thread) is the way to fly a slow policy smoothly.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path

import numpy as np
from flyinghand.groundstation.autopilot.handover import HandoverConfig, RateLimiter
from flyinghand.groundstation.link import VehicleLink
from flyinghand.shared import messages as msg
from flyinghand.shared.messages import Mode, StatusCode
from flyinghand.shared.pilot import EpisodeEnd, Observation, Pilot
from flyinghand.shared.pose import EEPose, gripper_kept
from flyinghand.shared.rotations import quat_to_matrix
from flyinghand.shared.vehicle import default_params

STATE_TIMEOUT_S = 1.0
"""No state for this long: the link is gone (the vehicle's own failsafes take it from there)."""


class FlyError(RuntimeError):
    """The run cannot start or had to stop; the message names why."""


@dataclass
class FlyResult:
    pilot: str
    task: str
    end_reason: str
    success: bool
    """The vehicle reported the task's success (a twin's detector; hardware never does)."""
    success_time_s: float | None
    duration_s: float
    targets_sent: int
    send_period_ms_p99: float
    final_mode: str
    final_ee_pos: tuple[float, ...] = ()
    rejections: list[str] = field(default_factory=list)

    @property
    def faulted(self) -> bool:
        """Stopped by the vehicle or the link (a failsafe, a rejection, a lost link), not by
        the task, the plan or the clock."""
        return self.end_reason not in ("success", "plan finished", "time limit")


def _wait(what: str, ok: Callable[[], bool], timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not ok():
        if time.monotonic() > deadline:
            raise FlyError(f"{what} within {timeout_s:.0f} s")
        time.sleep(0.02)


def _state(link: VehicleLink) -> msg.VehicleState | None:
    st = link.state.latest
    return st if isinstance(st, msg.VehicleState) else None


def _scene(link: VehicleLink) -> msg.SceneState | None:
    sc = link.scene.latest
    return sc if isinstance(sc, msg.SceneState) else None


def measured(st: msg.VehicleState) -> EEPose:
    return EEPose.of(st.ee_pos, st.ee_quat, st.gripper)


TRACK_WAIT_S = 8.0
"""From 'track' to TRACKING at most: the end of a take-off (climb, arm unfold) included."""


def following(st: msg.VehicleState) -> EEPose:
    """The target that asks for nothing to change: where the EE is, the gripper as it is."""
    return EEPose.of(st.ee_pos, st.ee_quat, gripper_kept(st.gripper))


class LinkRunner:
    """Flies one pilot over ``link`` (see the module docstring)."""

    def __init__(
        self,
        link: VehicleLink,
        pilot: Pilot,
        *,
        task: str = "",
        task_seed: int = 0,
        time_limit_s: float = 30.0,
        rate_hz: float | None = None,
        connect_timeout_s: float = 10.0,
        takeoff_timeout_s: float = 20.0,
    ) -> None:
        self.link, self.pilot = link, pilot
        self.task, self.task_seed = task, task_seed
        self.time_limit_s = time_limit_s
        self.period = 1.0 / (rate_hz or default_params().rates.record_hz)
        self.connect_timeout_s, self.takeoff_timeout_s = connect_timeout_s, takeoff_timeout_s
        self._targets = 0
        self.limits = default_params().limits
        """The vehicle's limits once connected (its ``VehicleInfo``), which the runner's rate
        limiter and take-off check use: a runner has no operator to hold to its own copy."""
        self._limiter: RateLimiter | None = None
        self.commanded = False
        """Whether this runner has commanded the vehicle (armed it or sent a target): only
        then does it hand the vehicle on (HOLD or LAND) when it stops."""

    # --- before the pilot flies ------------------------------------------------------------
    def _connect(self) -> msg.VehicleState:
        key = self.link.keys.state
        _wait(
            f"no vehicle state on {key}: is flyinghand-onboard running and reachable at "
            f"{', '.join(self.link.transport.connect) or 'the default endpoint'}?",
            lambda: _state(self.link) is not None,
            self.connect_timeout_s,
        )
        _wait(
            f"no VehicleInfo on {self.link.keys.info} (the vehicle's limits): an onboard "
            "service older than this ground station?",
            lambda: isinstance(self.link.info.latest, msg.VehicleInfo),
            3.0,
        )
        info = self.link.info.latest
        assert isinstance(info, msg.VehicleInfo)
        self.limits = info.limits
        st = _state(self.link)
        assert st is not None
        if st.mode is Mode.ESTOP:
            raise FlyError("the vehicle is e-stopped: reset it (flyinghand ground) first")
        return st

    def _check_scene(self) -> None:
        if not self.task:
            return
        _wait(
            f"no scene on {self.link.keys.scene}: the vehicle knows no task objects (start "
            f"the twin with --scene {self.task} --seed {self.task_seed})",
            lambda: _scene(self.link) is not None,
            2.0,
        )
        sc = _scene(self.link)
        assert sc is not None
        if (sc.task, sc.task_seed) != (self.task, self.task_seed):
            raise FlyError(
                f"the vehicle flies {sc.task} seed {sc.task_seed}, the pilot plans for "
                f"{self.task} seed {self.task_seed}: start the twin with --scene {self.task} "
                f"--seed {self.task_seed}, or pass --task {sc.task} --seed {sc.task_seed}"
            )

    def _send(self, pose: EEPose) -> None:
        self.link.send_target(
            tuple(float(v) for v in pose.pos),  # type: ignore[arg-type]
            tuple(float(v) for v in pose.quat),  # type: ignore[arg-type]
            float(pose.gripper),
        )
        self._targets += 1
        self.commanded = True

    def _start_limiter(self, st: msg.VehicleState) -> None:
        cfg = HandoverConfig(
            max_speed=self.limits.max_ref_speed,
            max_ang_speed=self.limits.max_ref_ang_speed,
            max_dt_s=self.period,
        )
        self._limiter = RateLimiter(following(st), cfg)

    def _mode_is(self, mode: Mode) -> bool:
        st = _state(self.link)
        return st is not None and st.mode is mode

    def _take_off_and_track(self) -> None:
        link, limits = self.link, self.limits
        st = _state(link)
        assert st is not None
        if st.mode is Mode.DISARMED:
            self.commanded = True
            link.send_mode("arm")

            def airborne() -> bool:
                s = _state(link)
                return (
                    s is not None
                    and s.mode is Mode.HOVER
                    and s.base_pos[2] >= limits.takeoff_base_height - 0.05
                )

            _wait("the vehicle did not take off", airborne, self.takeoff_timeout_s)
        if not self._mode_is(Mode.TRACKING):
            # Onboard tracks only with a fresh target: stream where the EE is, then ask. A
            # 'track' during the take-off waits onboard for the arm to unfold (~2.5 s).
            deadline = time.monotonic() + TRACK_WAIT_S
            asked = False
            while not self._mode_is(Mode.TRACKING):
                st = _state(link)
                if st is None or time.monotonic() > deadline:
                    mode = "no state" if st is None else st.mode.name
                    raise FlyError(
                        f"the vehicle did not enter TRACKING within {TRACK_WAIT_S:.0f} s ({mode})"
                    )
                self._send(following(st))
                self._start_limiter(st)
                if not asked and self._targets >= 3:
                    link.send_mode("track")
                    asked = True
                time.sleep(self.period)

    # --- the flight ------------------------------------------------------------------------
    def run(self) -> FlyResult:
        link = self.link
        self._connect()
        self._check_scene()
        link.start_relay(self.period)
        self._take_off_and_track()
        st = _state(link)
        if self._limiter is None and st is not None:  # it was tracking already
            self._start_limiter(st)
        assert self._limiter is not None
        statuses_seen = link.status_total
        end = EpisodeEnd()
        rejections: list[str] = []
        sends: list[float] = []
        reason = "time limit"
        t0 = time.monotonic()
        next_t = t0
        while True:
            now = time.monotonic()
            t = now - t0
            st = _state(link)
            if st is None or now - link.state.arrivals[-1] > STATE_TIMEOUT_S:
                reason = f"link lost: no vehicle state for {STATE_TIMEOUT_S:.0f} s"
                break
            if st.mode is not Mode.TRACKING:
                why = self._last_mode_reason(statuses_seen)
                reason = f"vehicle left TRACKING for {st.mode.name}" + (f" ({why})" if why else "")
                break
            success = False
            for s in self._new_statuses(statuses_seen):
                if s.code is StatusCode.TASK_SUCCESS:
                    success = True
                elif not s.accepted and s.ref_key.endswith("ee_target"):
                    rejections.append(f"{s.code.value}: {s.reason}")
            statuses_seen = link.status_total
            if rejections:
                reason = f"target rejected ({rejections[0]})"
                break
            stop = end.update(t, success=success, plan_done=self.pilot.done)
            if stop is not None:
                reason = stop
                break
            if t >= self.time_limit_s:
                break
            self._send(self._limiter.step(self.pilot.act(self._observe(st, t)), self.period))
            sends.append(time.monotonic())
            next_t += self.period
            # A late loop skips the slots it missed instead of bursting to catch up.
            next_t = max(next_t, time.monotonic())
            time.sleep(max(0.0, next_t - time.monotonic()))
        final = _state(link)
        gaps = np.diff(sends) * 1e3 if len(sends) > 1 else np.zeros(1)
        return FlyResult(
            pilot=self.pilot.name,
            task=self.task,
            end_reason=reason,
            success=end.success_t is not None,
            success_time_s=end.success_t,
            duration_s=time.monotonic() - t0,
            targets_sent=len(sends),
            send_period_ms_p99=float(np.percentile(gaps, 99)),
            final_mode="none" if final is None else final.mode.name,
            final_ee_pos=() if final is None else tuple(float(v) for v in final.ee_pos),
            rejections=rejections[:10],
        )

    def _observe(self, st: msg.VehicleState, t: float) -> Observation:
        sc = _scene(self.link)
        scene = {} if sc is None else {n: np.array(p, float) for n, p in sc.objects.items()}
        images = {}
        for name, stream in list(self.link.cameras.items()):
            frame = stream.latest
            if isinstance(frame, msg.CameraFrame):
                images[name] = frame.jpeg
        base = np.array(st.base_pos, float), quat_to_matrix(np.array(st.base_quat, float))
        return Observation(t, measured(st), scene, images, *base, np.array(st.theta, float))

    def _new_statuses(self, seen: int) -> list[msg.Status]:
        n = self.link.status_total - seen
        return list(self.link.statuses)[-n:] if n > 0 else []

    def _last_mode_reason(self, seen: int) -> str:
        for s in reversed(self._new_statuses(seen)):
            if s.code is not StatusCode.ACCEPTED:
                return s.reason
        return ""


def make_pilot(args: argparse.Namespace) -> Pilot:
    if args.pilot == "scripted":
        from flyinghand.groundstation.pilots import scripted_pilot
        from flyinghand.onboard.twin.tasks import make_task

        return scripted_pilot(make_task(args.task, args.seed), args.seed)
    from flyinghand.shared.extras import require

    require("autopilot", "flyinghand fly --pilot policy")
    from flyinghand.groundstation.autopilot.pilot import ACTPilot
    from flyinghand.groundstation.autopilot.policy import ACTPolicy

    if not args.policy:
        raise FlyError("--pilot policy needs --policy RUN (a run directory or .pt file)")
    return ACTPilot(ACTPolicy.load(args.policy))


def run_fly(args: argparse.Namespace) -> int:
    from flyinghand.groundstation.link import link_transport
    from flyinghand.shared.keys import Keys

    try:
        pilot = make_pilot(args)
        link = VehicleLink(
            link_transport(args.secure, args.connect, args.identity),
            Keys(args.vehicle_id),
            source=f"fly/{pilot.name}",
        )
        runner = LinkRunner(
            link,
            pilot,
            task=args.task if args.pilot == "scripted" else "",
            task_seed=args.seed,
            time_limit_s=args.time_limit,
        )
        try:
            result = runner.run()
        finally:
            link.stop_targets()
            if runner.commanded:
                link.send_mode("land" if args.land else "hold")
                time.sleep(0.2)  # the mode command leaves before the session closes
            link.close()
    except FlyError as exc:
        print(f"flyinghand fly: error: {exc}", file=sys.stderr, flush=True)
        return 2
    for k, v in asdict(result).items():
        print(f"{k:>20}: {v}")
    if args.json:
        Path(args.json).write_text(json.dumps(asdict(result), indent=2))
    return 1 if result.faulted else 0
