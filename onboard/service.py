"""The onboard service: a fixed-rate loop that owns the vehicle and its safety.

Each tick: clock -> backend.read -> state estimate (EE by FK) -> drain ground commands (decode,
validate, mode transitions) -> failsafes (stale target, lost link, touchdown) -> shaped
reference -> controller -> allocation -> backend.write -> publish state, telemetry, cameras.

The loop never waits on the network. Commands arrive in per-key rings that Zenoh fills in its
own threads (``inbox.py``); a tick takes a bounded number of them, checks only the newest few
targets, and says each kind of rejection at most once per period. What the loop publishes goes
to an outbox (``outbox.py``) whose threads make the Zenoh puts, so a slow subscriber or a
congested link costs the loop nothing.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, field

import numpy as np
import zenoh
from flyinghand.onboard.allocation import Allocator
from flyinghand.onboard.authority import ControlAuthority
from flyinghand.onboard.backend import (
    Actuation,
    Backend,
    BackendFault,
    CameraImage,
    disarmed_actuation,
)
from flyinghand.onboard.clock import Clock
from flyinghand.onboard.contact import ContactConfig, ContactGuard
from flyinghand.onboard.controller import Controller, ControlOutput, Reference
from flyinghand.onboard.estimator import StateEstimate, estimate_state
from flyinghand.onboard.inbox import MODE_CAPACITY, TARGET_CAPACITY, Inbox, RejectionLimiter
from flyinghand.onboard.l1 import L1Adaptation
from flyinghand.onboard.outbox import Outbox
from flyinghand.onboard.reference import Goal, ReferenceShaper, joint_step
from flyinghand.onboard.safety import (
    AIRBORNE_M,
    FLYING,
    check_target,
    check_transition,
)
from flyinghand.shared import messages as msg
from flyinghand.shared.keys import DELIVERY, Keys
from flyinghand.shared.kinematics import arm_fk
from flyinghand.shared.messages import Mode, StatusCode
from flyinghand.shared.pose import EEPose, gripper_kept
from flyinghand.shared.rotations import Array, matrix_to_quat, rot_z, yaw_of
from flyinghand.shared.vehicle import VehicleParams

log = logging.getLogger(__name__)

_DURING_FAULT: dict[str, tuple[str, ...]] = {
    "hold": ("hold", "land", "estop", "disarm"),
    "land": ("land", "estop", "disarm"),
}
"""Mode requests still taken while a device fault lasts: nothing that flies on a broken
device (a servo's error bit refuses 'track'; lost motion capture refuses all but landing)."""

TARGET_BUDGET = 8
"""Targets a tick decodes and checks at most: the newest, in order (the last valid one wins).
A sender streams one or two per tick; beyond this, older ones are superseded (counted in
telemetry, not answered), so a flood costs the loop at most eight decodes a tick."""
TAKEOFF_DONE_M = 0.1
"""A take-off has climbed once the base is this close to its hover height (the arm then
unfolds, as HOVER's goal does)."""
UNFOLDED_RAD = 0.05
"""...and is over once the arm's reference is this close to its default posture,"""
SETTLED_RAD = 0.15
"""the arm itself this close,"""
SETTLED_M = 0.1
"""the EE this close to its reference,"""
STEADY_RATE = 0.4
STEADY_SPEED = 0.3
STEADY_S = 0.3
"""and the base steady (body rate under STEADY_RATE rad/s, speed under STEADY_SPEED m/s) for
STEADY_S: the whole-body MPC taking over a base still pitching at 1 rad/s from the PID's
take-off tipped it 25-38 deg within 0.3 s and flew it 3 m off (network-fault bench)."""
TRACK_PENDING_S = 10.0
"""A 'track' waits this long for the take-off to complete, then is dropped with the reason."""
ANSWERED = (
    StatusCode.ACCEPTED,
    StatusCode.MODE_CHANGED,
    StatusCode.TASK_SUCCESS,
    StatusCode.CONTROL,
)
"""Status codes that report success (``Status.accepted``)."""

_CONGESTION = {"drop": zenoh.CongestionControl.DROP, "block": zenoh.CongestionControl.BLOCK}
_PRIORITY = {
    "real_time": zenoh.Priority.REAL_TIME,
    "interactive_high": zenoh.Priority.INTERACTIVE_HIGH,
    "data": zenoh.Priority.DATA,
}


def _floats(a: np.ndarray) -> tuple[float, ...]:
    """Python floats for a message field: numpy scalars go through msgspec's encode hook one
    by one (the telemetry's 101 predicted EE points took 0.65 ms a tick that way, 0.03 now)."""
    return tuple(np.asarray(a, dtype=float).tolist())


def _finite_or(value: float, default: float = -1.0) -> float:
    """Echoed stamps come from the ground: a NaN one must not reach a published message."""
    return value if math.isfinite(value) else default


@dataclass
class TickRecord:
    """What one tick did, for in-process observers (tests, benchmarks, demo generation)."""

    t: float
    mode: Mode
    estimate: StateEstimate
    reference: Reference
    output: ControlOutput | None
    actuation: Actuation
    tick_ms: float
    statuses: list[msg.Status] = field(default_factory=list)
    images: list[CameraImage] = field(default_factory=list)
    """Camera frames captured since the last tick (published, if there is a session)."""


def state_message(
    now: float,
    mode: Mode,
    est: StateEstimate,
    ref: Reference,
    *,
    seq: int = 0,
    target: msg.EETarget | None = None,
    control: str = "",
) -> msg.VehicleState:
    """The ``VehicleState`` a tick publishes (``target``: the newest accepted, acknowledged)."""
    return msg.VehicleState(
        seq=seq,
        stamp=now,
        mode=mode,
        base_pos=_floats(est.base_pos),
        base_quat=_floats(matrix_to_quat(est.base_R)),
        base_vel=_floats(np.concatenate([est.base_lin_vel, est.base_ang_vel])),
        theta=_floats(est.theta),
        ee_pos=_floats(est.ee_pos),
        ee_quat=_floats(matrix_to_quat(est.ee_R)),
        gripper=float(est.gripper),
        ee_target_pos=_floats(ref.ee_pos),
        ee_target_quat=_floats(matrix_to_quat(ref.ee_R)),
        target_ack_seq=-1 if target is None else target.seq,
        target_ack_stamp=-1.0 if target is None else _finite_or(target.stamp),
        control=control,
    )


class OnboardService:
    def __init__(
        self,
        params: VehicleParams,
        backend: Backend,
        clock: Clock,
        controller: Controller,
        *,
        keys: Keys = Keys(),
        session: zenoh.Session | None = None,
        initial_mode: Mode = Mode.DISARMED,
        base_controller: Controller | None = None,
        publisher_priority: int = 0,
        controller_name: str = "",
        contact: ContactConfig = ContactConfig(),
    ) -> None:
        """``controller`` tracks EE targets (TRACKING, HOLD). ``base_controller``, if given,
        flies the base-centric phases (take-off and HOVER, LAND): an EE-centric cost leaves
        the base height free, and a 10-DoF vehicle can hold the EE goal from many heights.
        ``publisher_priority``: SCHED_FIFO priority of the outbox's publisher threads (0: normal;
        give it just below the loop's when the loop runs real-time). ``controller_name``: the
        stack's registry name, published in the vehicle info (``stack.build_stack`` gives it).
        ``contact``: the contact guard's settings (``contact.py``)."""
        if initial_mode not in (Mode.DISARMED, Mode.HOVER):
            raise ValueError(f"initial mode must be DISARMED or HOVER, got {initial_mode}")
        self.params = params
        self.backend = backend
        self.clock = clock
        self.controller = controller
        self.base_controller = base_controller or controller
        self._active = self._controller_for(initial_mode)
        self.safety = safety = params.limits
        """The limits this service enforces and publishes: ``params.limits``, one source."""
        self.keys = keys
        self.session = session
        self.info = msg.VehicleInfo(
            vehicle=keys.vehicle,
            backend=backend.name,
            controller=controller_name or controller.name,
            limits=params.limits,
            rates=params.rates,
        )
        """What this vehicle runs with: published once a second and answered to queries, so a
        ground station holds its operator to these limits (``Keys.info``)."""
        self._info_payload = msg.encode(self.info)
        self._info_every = max(1, round(params.rates.control_hz))
        self._queryable: zenoh.Queryable | None = None
        self._control_queryable: zenoh.Queryable | None = None
        self.mode = initial_mode
        self.allocator = Allocator(params.rotors)
        self.shaper = ReferenceShaper(
            max_speed=safety.max_ref_speed, max_ang_speed=safety.max_ref_ang_speed
        )
        self.contact = ContactGuard(contact)
        self.inbox = Inbox(
            {
                keys.ee_target: TARGET_CAPACITY,
                keys.mode_cmd: MODE_CAPACITY,
                keys.estop: MODE_CAPACITY,
            }
        )
        self.authority = ControlAuthority(lapse_s=safety.link_timeout_s)
        """Which ground station may command (``authority.py``)."""
        self.limiter = RejectionLimiter()
        self.outbox = Outbox(priority=publisher_priority)
        self.superseded_targets = 0
        """Targets not checked because a newer one arrived in the same tick."""
        self._goal: Goal | None = None
        self._kept_gripper = 0.0
        """The gripper command HOVER and LAND hold (``_gripper_to_keep``)."""
        self._target: msg.EETarget | None = None
        self._target_time = -np.inf
        self._link_time = -np.inf
        self._device_fault: BackendFault | None = None
        """The device fault the vehicle is holding or landing on, while it lasts."""
        self._faults_said: set[tuple[str, str]] = set()
        self._touchdown_since: float | None = None
        self._unsteady_at = -math.inf
        """When the base last turned or moved faster than steady (``takeoff_left``)."""
        self._hover_base: tuple[np.ndarray, np.ndarray] | None = None
        self._hover_theta: np.ndarray | None = None
        self._track_pending = False
        """A 'track' taken while taking off (``_finish_takeoff``), since this time."""
        self._track_pending_since = -np.inf
        self._seq = {"state": 0, "telemetry": 0, "status": 0, "camera": 0, "scene": 0}
        self._last_tick_start: float | None = None
        self._last_stamp: float | None = None
        self._stop = threading.Event()
        self._started = False
        self.ticks = 0
        self._pub: dict[str, zenoh.Publisher] = {}
        self._token: zenoh.LivelinessToken | None = None
        self._task_done = False
        self.on_tick: list = []
        """Callables taking a TickRecord, run at the end of each tick."""

    # --- wiring ----------------------------------------------------------------------------
    def start(self) -> None:
        """Connect the backend and declare Zenoh publishers and subscribers."""
        if self._started:
            return
        self.backend.connect()
        s = self.session
        if s is not None:
            k = self.keys
            topics = {"state": k.state, "telemetry": k.telemetry, "status": k.status}
            topics["info"] = k.info
            if self.backend.task_draw is not None:
                topics["scene"] = k.scene
            topics |= {f"camera/{c}": k.camera(c) for c in self.backend.camera_names}
            for name, key in topics.items():
                d = DELIVERY[name.split("/")[0]]
                pub = s.declare_publisher(
                    key,
                    congestion_control=_CONGESTION[d.congestion],
                    priority=_PRIORITY[d.priority],
                    express=d.lane == "fast",  # state: no batching delay
                )
                self._pub[name] = pub
                self.outbox.add(name, d.lane, pub.put, realtime=d.realtime)
            self.outbox.start()
            self.inbox.attach(s)
            # Answered in Zenoh's thread from the bytes encoded once: a ground station that
            # connects learns the limits at once, without waiting for the periodic put.
            payload = self._info_payload
            self._queryable = s.declare_queryable(k.info, lambda q: q.reply(k.info, payload))
            self._control_queryable = s.declare_queryable(k.control, self._on_control_query)
            self._token = s.liveliness().declare_token(k.alive)
        est = estimate_state(self.params, self.backend.read())
        self._active.reset(est)
        self._enter(self.mode, est, reason="start")
        self.clock.align()
        self._started = True

    def submit(self, key: str, payload: bytes) -> None:
        """Queue a raw command payload (as received on ``key``) for the next tick."""
        self.inbox.submit(key, payload)

    def request_control(self, payload: bytes) -> bytes:
        """Answer one encoded ``ControlRequest`` (Zenoh's query thread, or in-process)."""
        try:
            req = msg.decode(payload, msg.ControlRequest)
        except msg.MessageError as exc:
            reply = msg.ControlReply(granted=False, reason=f"control request rejected: {exc}")
        else:
            reply = self.authority.request(req, self.clock.now())
        return msg.encode(reply)

    def _on_control_query(self, query: zenoh.Query) -> None:
        payload = b"" if query.payload is None else query.payload.to_bytes()
        query.reply(self.keys.control, self.request_control(payload))

    def stop(self) -> None:
        self._stop.set()

    def close(self) -> None:
        self.inbox.close()
        for q in (self._queryable, self._control_queryable):
            if q is not None:
                q.undeclare()
        self._queryable = self._control_queryable = None
        if self._token is not None:
            self._token.undeclare()
            self._token = None
        self.outbox.close()  # sends what is waiting (the last statuses), then stops
        for pub in self._pub.values():
            pub.undeclare()
        self._pub.clear()
        self.backend.close()

    # --- loop ------------------------------------------------------------------------------
    def run(self, *, duration: float | None = None, max_ticks: int | None = None) -> None:
        self.start()
        t_end = None if duration is None else self.clock.now() + duration
        while not self._stop.is_set():
            if max_ticks is not None and self.ticks >= max_ticks:
                break
            if t_end is not None and self.clock.now() >= t_end - 1e-9:
                break
            self.tick()

    def tick(self) -> TickRecord:
        now = self.clock.wait_next_tick()
        t0 = time.perf_counter()
        period = 0.0 if self._last_tick_start is None else now - self._last_tick_start
        self._last_tick_start = now
        dt = self.clock.period
        est = estimate_state(self.params, self.backend.read())
        statuses: list[msg.Status] = []
        # Device faults first: a command this tick is judged against the devices as they are.
        changed = self._device_faults(est, statuses)
        self._drain_inbox(now, est, statuses)
        if (
            float(np.linalg.norm(est.base_ang_vel)) > STEADY_RATE
            or float(np.linalg.norm(est.base_lin_vel)) > STEADY_SPEED
        ):
            self._unsteady_at = now
        if not changed:
            self._failsafes(now, est, statuses)
            self._finish_takeoff(now, est, statuses)
        if not self._task_done and self.backend.task_success():
            self._task_done = True  # said once: the recorder's auto-stop starts from it
            self._status(statuses, StatusCode.TASK_SUCCESS, "task success: the detector fired")
        goal = self._update_goal(est, dt)
        live = self.mode not in FLYING or self.backend.rotors_live()
        if not live:
            # Arming (a flight controller's handshake): the reference waits with the vehicle, so
            # the take-off starts from where it is once the rotors turn.
            self.shaper.reset(Reference(est.ee_pos.copy(), est.ee_R.copy(), est.theta.copy()))
        ref = self._guard_contact(est, goal, self.shaper.step(goal, dt))
        output: ControlOutput | None = None
        saturated = False
        if self.mode in FLYING:
            # The controller gets the time that really passed since the last measurement: in
            # realtime a late tick is followed by catch-up ticks only microseconds apart.
            elapsed = dt if self._last_stamp is None else est.stamp - self._last_stamp
            if not live:
                self._active.reset(est)  # nothing may wind up before the rotors turn
            output = self._active.compute(est, ref, elapsed)
            alloc = self.allocator.allocate(output.wrench)
            saturated = alloc.saturated
            act = Actuation(
                armed=True,
                rotor_thrusts=alloc.thrusts,
                wrench=alloc.wrench,
                theta_cmd=output.theta_cmd,
                gripper=ref.gripper,
            )
        else:
            hold = est.theta if self.mode is Mode.ESTOP else np.array(self.params.arm.theta_stow)
            act = disarmed_actuation(hold, ref.gripper, estop=self.mode is Mode.ESTOP)
        self._last_stamp = est.stamp
        self.backend.write(act)
        tick_ms = (time.perf_counter() - t0) * 1e3
        images = self._publish(now, est, ref, output, act, saturated, tick_ms, period)
        self.outbox.flush()  # the publishers run while this thread sleeps until the next tick
        self.ticks += 1
        rec = TickRecord(now, self.mode, est, ref, output, act, tick_ms, statuses, images)
        for cb in self.on_tick:
            cb(rec)
        return rec

    def _guard_contact(self, est: StateEstimate, goal: Goal, ref: Reference) -> Reference:
        """The tracked reference under the contact guard (``contact.py``): it reads the L1
        force estimate, so it acts only where one runs, and only while a pilot tracks."""
        l1 = getattr(self._active, "l1", None)
        if self.mode is not Mode.TRACKING or not isinstance(l1, L1Adaptation):
            self.contact.reset()
            if isinstance(l1, L1Adaptation):
                l1.pushback_cap = None
            return ref
        before = self.contact.contact
        k = self.contact.update(
            self.clock.period, est.ee_pos, est.ee_R, ref.ee_pos, goal.ee.pos, l1.s.force_W
        )
        if k is not None and before is None:
            log.info("contact: tool blocked at %s, holding", np.round(k.point, 3).tolist())
        self.contact.apply_cap(l1)
        limited = self.contact.limit(ref)
        if limited is not ref:
            self.shaper.current = limited  # the shaper goes on from where the guard held it
        return limited

    # --- commands --------------------------------------------------------------------------
    def _drain_inbox(self, now: float, est: StateEstimate, statuses: list[msg.Status]) -> None:
        batch = self.inbox.drain()
        for event in self.authority.take_events():
            self._status(statuses, StatusCode.CONTROL, event.reason)
            if event.taken_over and self.mode is Mode.TRACKING:
                # The old holder's targets are no longer this vehicle's: hold where it is
                # until the new holder sends its own and says 'track'.
                self._enter(Mode.HOLD, est, reason="control taken over")
        for payload in batch[self.keys.estop]:
            self._handle_mode(payload, now, est, statuses, estop_only=True)
        # Targets first: a 'track' that arrives with its anchoring target finds it fresh.
        targets = batch[self.keys.ee_target]
        if len(targets) > TARGET_BUDGET:  # a burst or a flood: the newest are the ones that count
            self.superseded_targets += len(targets) - TARGET_BUDGET
            targets = targets[-TARGET_BUDGET:]
        for payload in targets:
            self._handle_target(payload, now, statuses)
        for payload in batch[self.keys.mode_cmd]:
            self._handle_mode(payload, now, est, statuses)

    def _handle_target(self, payload: bytes, t_recv: float, statuses: list[msg.Status]) -> None:
        """Decode and check one target; an accepted one becomes the goal."""
        key = self.keys.ee_target
        try:
            target = msg.decode(payload, msg.EETarget)
        except msg.MessageError as exc:
            self._status(statuses, _decode_code(exc), f"EE target rejected: {exc}", key=key)
            return
        previous = None
        if self._target is not None and t_recv - self._target_time < self.safety.link_timeout_s:
            previous = np.asarray(self._target.ee_pos)
        elif self.shaper.current is not None:
            previous = self.shaper.current.ee_pos
        verdict = check_target(target, previous, self.safety)
        refused = self.authority.check(target.lease, t_recv)
        if refused is None:  # only the holder's commands keep the link alive
            self._link_time = t_recv
        if not verdict.accepted:
            self._status(
                statuses, verdict.code, f"EE target rejected: {verdict.reason}", key=key, ref=target
            )
            return
        if refused is not None:
            self._refuse_for_control(statuses, f"EE target rejected: {refused}", key, target)
            return
        self._target = target
        self._target_time = t_recv

    def _handle_mode(
        self,
        payload: bytes,
        now: float,
        est: StateEstimate,
        statuses: list[msg.Status],
        *,
        estop_only: bool = False,
    ) -> None:
        key = self.keys.estop if estop_only else self.keys.mode_cmd
        try:
            cmd = msg.decode(payload, msg.ModeCommand)
        except msg.MessageError as exc:
            self._status(statuses, _decode_code(exc), f"mode command rejected: {exc}", key=key)
            return
        if estop_only and cmd.request != "estop":
            self._status(
                statuses,
                StatusCode.TRANSITION_DENIED,
                f"{cmd.request} refused on {key}: only estop is taken there",
                key=key,
                ref=cmd,
            )
            return
        if cmd.request != "estop":  # e-stop from whoever can reach the vehicle; the rest
            refused = self.authority.check(cmd.lease, now)  # from the holder only
            if refused is not None:
                self._refuse_for_control(statuses, f"{cmd.request} refused: {refused}", key, cmd)
                return
            self._link_time = now
        fault = self._device_fault
        if fault is not None and cmd.request not in _DURING_FAULT[fault.action]:
            self._status(
                statuses,
                StatusCode.TRANSITION_DENIED,
                f"{cmd.request} refused: {fault.device}: {fault.reason}",
                key=key,
                ref=cmd,
            )
            return
        if cmd.request in ("hold", "track") and (left := self.takeoff_left(est, now)):
            # Holding or tracking the EE from mid-take-off (arm still stowed) sent the whole-body
            # MPC metres off and into the floor (a re-take-off after a link-loss landing): HOVER
            # keeps holding the base, and a 'track' waits for the take-off to complete.
            tracking = cmd.request == "track"
            if tracking and not self._track_pending:
                self._track_pending_since = now
            self._track_pending = tracking
            what = "tracking once" if tracking else "hovering while"
            self._status(
                statuses,
                StatusCode.ACCEPTED,
                f"'{cmd.request}' taken: {what} the take-off completes ({left})",
                key=key,
                ref=cmd,
            )
            return
        height = self._height_above_landed(est)
        nxt, verdict = check_transition(
            self.mode,
            cmd.request,
            airborne=height > AIRBORNE_M,
            height=height,
            has_fresh_target=now - self._target_time <= self.safety.target_timeout_s,
        )
        if nxt is None:
            self._status(statuses, verdict.code, verdict.reason, key=key, ref=cmd)
            return
        source = msg.bounded(cmd.source, 40) or "ground"
        self._enter(nxt, est, reason=f"{cmd.request} from {source}")
        self._status(statuses, StatusCode.ACCEPTED, verdict.reason, key=key, ref=cmd)

    def _refuse_for_control(
        self,
        statuses: list[msg.Status],
        reason: str,
        key: str,
        cmd: msg.EETarget | msg.ModeCommand,
    ) -> None:
        """A command without the current lease. Such refusals are limited per station that
        once held control (each is told), and together for every other sender (a flood of
        made-up leases is one)."""
        scope = cmd.lease if self.authority.issued(cmd.lease) else ""
        self._status(statuses, StatusCode.NO_CONTROL, reason, key=key, ref=cmd, scope=scope)

    # --- modes -----------------------------------------------------------------------------
    def _controller_for(self, mode: Mode) -> Controller:
        return self.base_controller if mode in (Mode.HOVER, Mode.LAND) else self.controller

    def _height_above_landed(self, est: StateEstimate) -> float:
        return float(est.base_pos[2] - self.safety.ground_z - self.params.base.gear_height)

    def _enter(self, mode: Mode, est: StateEstimate, *, reason: str) -> None:
        prev = self.mode
        self.mode = mode
        self._track_pending = False  # any mode change, by command or failsafe, cancels it
        arm = self.params.arm
        incoming = self._controller_for(mode)
        if incoming is not self._active:
            incoming.reset(est)  # no stale integrators or warm start from its last use
            self._active = incoming
        if mode in (Mode.HOVER, Mode.LAND):
            self._kept_gripper = self._gripper_to_keep(est)
        if mode is Mode.HOVER and (prev is not Mode.HOVER or self.shaper.current is None):
            if prev in (Mode.DISARMED, Mode.ESTOP):
                self._active.reset(est)
            # Start from where the EE is, with theta_ref where the arm is.
            self.shaper.reset(
                Reference(est.ee_pos.copy(), est.ee_R.copy(), est.theta.copy(), self._kept_gripper)
            )
            airborne = self._height_above_landed(est) > AIRBORNE_M
            base_z = est.base_pos[2] if airborne else self.safety.takeoff_base_height
            self._hover_base = (
                np.array([est.base_pos[0], est.base_pos[1], base_z]),
                rot_z(yaw_of(est.base_R)),
            )
            self._hover_theta = np.array(arm.theta_default if airborne else arm.theta_stow)
        elif mode is Mode.LAND:
            self._land_base_z = float(est.base_pos[2])
            self._land_base_xy = est.base_pos[:2].copy()
            self._land_yaw = rot_z(yaw_of(est.base_R))
            self._touchdown_since = None
        elif mode is Mode.HOLD and self.shaper.current is not None:
            cur = self.shaper.current
            self._hold_goal = Goal(
                EEPose(cur.ee_pos.copy(), cur.ee_R.copy(), cur.gripper),
                np.array(arm.theta_default),
            )
        if prev is not mode:
            log.info("mode %s -> %s (%s)", prev.value, mode.value, reason)

    def takeoff_left(self, est: StateEstimate, now: float) -> str:
        """What a HOVER take-off still has to do ("" once hovering, and in any other mode): the
        base climbs to its hover height, then the arm's reference unfolds to its default."""
        if self.mode is not Mode.HOVER or self._hover_base is None:
            return ""
        climb = float(self._hover_base[0][2] - est.base_pos[2])
        if climb > TAKEOFF_DONE_M:
            return f"{climb:.2f} m to climb"
        cur = self.shaper.current
        default = np.asarray(self.params.arm.theta_default)
        if cur is None or float(np.abs(cur.theta_ref - default).max()) > UNFOLDED_RAD:
            return "arm unfolding"
        # The servos lag their reference: a 'track' before they caught up began with the EE
        # 0.4 m off its reference, and the MPC's first correction flew the vehicle into the floor.
        arm_off = float(np.abs(est.theta - default).max())
        if arm_off > SETTLED_RAD:
            return f"arm unfolding: {arm_off:.2f} rad off its default"
        ee_off = float(np.linalg.norm(est.ee_pos - cur.ee_pos))
        if ee_off > SETTLED_M:
            return f"EE settling: {ee_off:.2f} m off its reference"
        if now - self._unsteady_at < STEADY_S:
            rate = float(np.linalg.norm(est.base_ang_vel))
            speed = float(np.linalg.norm(est.base_lin_vel))
            return f"base settling: {rate:.2f} rad/s, {speed:.2f} m/s"
        return ""

    def _finish_takeoff(self, now: float, est: StateEstimate, statuses: list[msg.Status]) -> None:
        """A 'track' taken during the take-off: TRACKING once it is over, with a fresh target."""
        if not self._track_pending:
            return
        if left := self.takeoff_left(est, now):
            if now - self._track_pending_since > TRACK_PENDING_S:
                self._track_pending = False
                self._status(
                    statuses,
                    StatusCode.TRANSITION_DENIED,
                    f"'track' dropped: the take-off did not complete in {TRACK_PENDING_S:.0f} s "
                    f"({left})",
                )
            return
        self._track_pending = False
        if now - self._target_time > self.safety.target_timeout_s:
            self._status(
                statuses,
                StatusCode.TRANSITION_DENIED,
                "'track' dropped: no fresh EE target when the take-off completed; stream "
                "targets, then track",
            )
            return
        self._enter(Mode.TRACKING, est, reason="take-off complete")
        self._status(statuses, StatusCode.MODE_CHANGED, "take-off complete: tracking")

    def _gripper_to_keep(self, est: StateEstimate) -> float:
        """The gripper command a mode change keeps: the reference's; at start (no reference
        yet) a gripper found closed stays closed — a task scene starts with the peg in the
        jaws, and opening them at start-up would drop it."""
        cur = self.shaper.current
        if cur is not None:
            return cur.gripper
        return gripper_kept(est.gripper)

    def _device_faults(self, est: StateEstimate, statuses: list[msg.Status]) -> bool:
        """Hold or land on the backend's device faults; True when this tick changed the mode."""
        faults = self.backend.faults()
        land = next((f for f in faults if f.action == "land"), None)
        fault = land or next(iter(faults), None)
        self._device_fault = fault
        # Said once per device and action while it lasts (a reason may carry a changing age).
        said = {(f.device, f.action) for f in faults}
        for f in faults:
            if (f.device, f.action) not in self._faults_said:
                log.warning("device fault: %s: %s (%s)", f.device, f.reason, f.action)
                self._status(statuses, StatusCode.DEVICE_FAULT, f"{f.device}: {f.reason}")
        self._faults_said = said
        if land is not None and self.mode in (Mode.HOVER, Mode.TRACKING, Mode.HOLD):
            self._enter(Mode.LAND, est, reason=f"{land.device} fault")
            self._status(
                statuses, StatusCode.MODE_CHANGED, f"{land.device}: {land.reason}: landing"
            )
            return True
        if fault is not None and self.mode is Mode.TRACKING:
            self._enter(Mode.HOLD, est, reason=f"{fault.device} fault")
            self._status(
                statuses, StatusCode.MODE_CHANGED, f"{fault.device}: {fault.reason}: holding"
            )
            return True
        return False

    def _failsafes(self, now: float, est: StateEstimate, statuses: list[msg.Status]) -> None:
        s = self.safety
        if self.mode in (Mode.HOVER, Mode.TRACKING, Mode.HOLD):
            silent = now - self._link_time
            if np.isfinite(self._link_time) and silent > s.link_timeout_s:
                self._enter(Mode.LAND, est, reason="link lost")
                self._status(
                    statuses,
                    StatusCode.LINK_LOST,
                    f"nothing from the ground for {silent:.2f} s (limit "
                    f"{s.link_timeout_s} s): landing",
                )
                return
        if self.mode is Mode.TRACKING:
            age = now - self._target_time
            if age > s.target_timeout_s:
                self._enter(Mode.HOLD, est, reason="target stale")
                self._status(
                    statuses,
                    StatusCode.TARGET_STALE,
                    f"no EE target for {age:.2f} s (timeout {s.target_timeout_s} s; last "
                    f"command of any kind {now - self._link_time:.2f} s ago): holding the "
                    "last safe pose",
                )
        if self.mode is Mode.LAND:
            landed = (
                self._height_above_landed(est) < 0.04
                and float(np.linalg.norm(est.base_lin_vel)) < 0.15
            )
            if not landed:
                self._touchdown_since = None
            elif self._touchdown_since is None:
                self._touchdown_since = now
            elif now - self._touchdown_since >= s.touchdown_time_s:
                self._enter(Mode.DISARMED, est, reason="touchdown")
                self._status(statuses, StatusCode.MODE_CHANGED, "landed: rotors stopped")

    def _update_goal(self, est: StateEstimate, dt: float) -> Goal:
        arm = self.params.arm
        mode = self.mode
        if mode is Mode.TRACKING and self._target is not None:
            t = self._target
            return Goal(EEPose.of(t.ee_pos, t.ee_quat, t.gripper), np.array(arm.theta_default))
        if mode is Mode.HOVER:
            base_p, base_R = self._hover_base
            if self._hover_theta is not None and abs(est.base_pos[2] - base_p[2]) < TAKEOFF_DONE_M:
                self._hover_theta = np.array(arm.theta_default)  # climbed: unfold the arm
            return self._goal_from_base(base_p, base_R, self._posture_step(self._hover_theta, dt))
        if mode is Mode.HOLD:
            return self._hold_goal
        if mode is Mode.LAND:
            # Slightly below touching: contact is certain, and the EE goal (stowed arm) stays
            # reachable above the floor, which the MPC keeps the arm off.
            floor = self.safety.ground_z + self.params.base.gear_height - 0.02
            self._land_base_z = max(self._land_base_z - self.safety.land_speed * dt, floor)
            base_p = np.array([*self._land_base_xy, self._land_base_z])
            return self._goal_from_base(
                base_p, self._land_yaw, self._posture_step(np.array(arm.theta_stow), dt)
            )
        # DISARMED / ESTOP: the reference follows the vehicle, so arming starts from here.
        self.shaper.reset(Reference(est.ee_pos.copy(), est.ee_R.copy(), est.theta.copy()))
        return Goal(EEPose(est.ee_pos.copy(), est.ee_R.copy()), est.theta.copy())

    def _posture_step(self, theta_goal: Array, dt: float) -> Array:
        """Move theta_ref one rate-limited step: base-centric goals (take-off, landing) then
        ask for an EE pose the arm can reach at that posture, so the arm never whips."""
        cur = self.shaper.current
        if cur is None:
            return theta_goal
        return cur.theta_ref + joint_step(
            theta_goal - cur.theta_ref, self.shaper.max_joint_speed * dt
        )

    def _goal_from_base(self, base_p: Array, base_R: Array, theta: Array) -> Goal:
        T = arm_fk(self.params.arm, theta)
        return Goal(
            EEPose(base_p + base_R @ T[:3, 3], base_R @ T[:3, :3], self._kept_gripper), theta
        )

    # --- output ----------------------------------------------------------------------------
    def _status(
        self,
        statuses: list[msg.Status],
        code: StatusCode,
        reason: str,
        *,
        key: str = "",
        ref: msg.EETarget | msg.ModeCommand | None = None,
        scope: str = "",
    ) -> None:
        """Report a command's fate or an event; rejections at most once per (key, code,
        ``scope``) per period, with the count suppressed since (log lines likewise)."""
        now = self.clock.now()
        accepted = code in ANSWERED
        suppressed = 0
        if not accepted:
            admitted = self.limiter.admit(f"{key}|{scope}" if scope else key, code, now)
            if admitted is None:
                return
            suppressed = admitted
        if suppressed:
            reason = f"{reason} (+{suppressed} like it in the last {self.limiter.period_s} s)"
        self._seq["status"] += 1
        st = msg.Status(
            seq=self._seq["status"],
            stamp=now,
            code=code,
            accepted=accepted,
            reason=msg.bounded(reason),
            mode=self.mode,
            ref_key=key,
            ref_seq=-1 if ref is None else ref.seq,
            ref_stamp=-1.0 if ref is None else _finite_or(ref.stamp),
            suppressed=suppressed,
        )
        statuses.append(st)
        if code is StatusCode.TASK_SUCCESS:
            log.info("%s: %s", code.value, st.reason)
        elif code is not StatusCode.ACCEPTED:
            log.warning("%s: %s", code.value, st.reason)
        if "status" in self.outbox:
            # Acceptances and events are the last to go if the publisher falls behind.
            self.outbox.enqueue("status", msg.encode(st), important=accepted or not key)

    def _publish(
        self,
        now: float,
        est: StateEstimate,
        ref: Reference,
        output: ControlOutput | None,
        act: Actuation,
        saturated: bool,
        tick_ms: float,
        period: float,
    ) -> list[CameraImage]:
        images = self.backend.read_cameras()  # taken every tick: the rig never backs up
        if "state" not in self.outbox:
            return images
        self._seq["state"] += 1
        t = self._target
        state = state_message(
            now,
            self.mode,
            est,
            ref,
            seq=self._seq["state"],
            target=t,
            control=self.authority.holder,
        )
        self.outbox.offer("state", msg.encode(state))
        if self.ticks % self._info_every == 0:
            self.outbox.offer("info", self._info_payload)
        if "scene" in self.outbox and self.ticks % self.params.rates.ticks_per_record == 0:
            task, seed = self.backend.task_draw or ("", 0)
            objects = {n: _floats(p) for n, p in self.backend.scene().items()}
            self._seq["scene"] += 1
            scene = msg.SceneState(
                seq=self._seq["scene"], stamp=now, task=task, task_seed=seed, objects=objects
            )
            self.outbox.offer("scene", msg.encode(scene))
        self._seq["telemetry"] += 1
        zeros6 = (0.0,) * 6
        tel = msg.Telemetry(
            seq=self._seq["telemetry"],
            stamp=now,
            controller=self._active.name,
            mode=self.mode,
            tick_ms=tick_ms,
            period_ms=period * 1e3,
            overruns=self.clock.overruns,
            ee_error_m=float(np.linalg.norm(est.ee_pos - ref.ee_pos)),
            wrench_cmd=_floats(act.wrench),
            rotor_thrusts=_floats(act.rotor_thrusts),
            saturated=saturated,
            theta_cmd=_floats(act.theta_cmd),
            l1_wrench=zeros6 if output is None else _floats(output.l1_wrench),
            l1_joint=(0.0,) * 4 if output is None else _floats(output.l1_joint),
            predicted_ee=[] if output is None else np.asarray(output.predicted_ee).tolist(),
            target_age_s=-1.0 if t is None else now - self._target_time,
            solver_status="" if output is None else output.status,
            solve_ms=0.0 if output is None else output.lin_ms + output.qp_ms,
            qp_iterations=0 if output is None else output.iterations,
            late_ticks=self.clock.late_ticks,
            inbox_overflows=self.inbox.overflows,
            commands_shed=self.inbox.shed + self.superseded_targets,
            oversize_payloads=self.inbox.oversize,
            rejections_suppressed=self.limiter.suppressed,
            statuses_dropped=self.outbox.dropped,
            messages_superseded=self.outbox.superseded,
            contact_held=self.contact.contact is not None,
            contact_latches=self.contact.latches,
            battery_v=_finite_or(est.battery_v),
            battery_charge=_finite_or(est.battery_charge),
        )
        self.outbox.offer("telemetry", msg.encode(tel))
        for img in images:
            name = f"camera/{img.camera}"
            if name not in self.outbox:
                continue
            self._seq["camera"] += 1
            self.outbox.offer(
                name,
                msg.encode(
                    msg.CameraFrame(
                        seq=img.seq,
                        stamp=now,
                        camera=img.camera,
                        width=img.width,
                        height=img.height,
                        jpeg=img.jpeg,
                        capture_stamp=img.stamp,
                        capture_unix_s=img.capture_unix_s,
                    )
                ),
            )
        return images


def _decode_code(exc: msg.MessageError) -> StatusCode:
    return (
        StatusCode.SCHEMA_MISMATCH if isinstance(exc, msg.SchemaMismatch) else StatusCode.MALFORMED
    )
