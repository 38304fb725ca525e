"""Typed messages between onboard and ground, with a schema version.

Every message carries ``schema`` (bumped on any incompatible change), its sequence number and
its source timestamp (seconds on the sender's clock). Encoded as MessagePack by msgspec; the
decoder validates types and shapes and raises ``MessageError`` naming what is wrong.
"""

from __future__ import annotations

import enum
from typing import Literal, TypeVar

import msgspec
import numpy as np
from flyinghand.shared.limits import Limits, Rates

SCHEMA_VERSION = 3
"""Fields added with a default (read as that default from an older peer) keep the version; a new
enum value does not (an older peer cannot decode it): 2 added StatusCode.DEVICE_FAULT; 3 the
control lease (commands carry ``lease``; ``ControlRequest`` / ``ControlReply``; NO_CONTROL,
CONTROL): an older station's commands would carry none, so it is refused by schema, with its
reason, not by lease."""

MAX_COMMAND_BYTES = 4096
"""Largest command payload onboard decodes: an EETarget is ~150 bytes, a ModeCommand ~60;
anything bigger is rejected unread, so a 100 kB payload costs the loop nothing."""

MAX_REASON_CHARS = 200
"""Longest status reason: reasons name the offending value, but never echo a payload."""

Vec3 = tuple[float, float, float]
Quat = tuple[float, float, float, float]  # (w, x, y, z)
Vec4 = tuple[float, float, float, float]
Vec6 = tuple[float, float, float, float, float, float]


class Mode(enum.StrEnum):
    DISARMED = "DISARMED"
    HOVER = "HOVER"
    TRACKING = "TRACKING"
    HOLD = "HOLD"
    LAND = "LAND"
    ESTOP = "ESTOP"


ModeRequest = Literal["arm", "disarm", "track", "hold", "land", "estop", "reset"]


class _Message(msgspec.Struct, frozen=True, kw_only=True):
    schema: int = SCHEMA_VERSION
    """Schema version of the sender."""
    seq: int = 0
    """Sequence number, per publisher."""
    stamp: float = 0.0
    """Source timestamp (s, sender's clock)."""


class EETarget(_Message, frozen=True, kw_only=True):
    """A target end-effector pose from a pilot: the one seam between who decides and who flies."""

    ee_pos: Vec3
    """p_E^r in the world frame (m)."""
    ee_quat: Quat = (1.0, 0.0, 0.0, 0.0)
    """R_E^r as a unit quaternion (w, x, y, z)."""
    gripper: float = 0.0
    """Gripper command: 0 open, 1 closed."""
    source: str = ""
    """Who produced it (gamepad, gizmo, scripted, act, ...)."""
    lease: str = ""
    """The control lease of the station that sends it (``ControlReply.lease``)."""


class ModeCommand(_Message, frozen=True, kw_only=True):
    request: ModeRequest
    source: str = ""
    lease: str = ""
    """The sender's control lease; "estop" is taken without one."""


class ControlRequest(_Message, frozen=True, kw_only=True):
    """A ground station asks for command authority (a query on ``cmd/control``)."""

    station: str
    """Who asks: shown to the holder's operator when control changes hands."""
    take_over: bool = False
    """Take control from the station that holds it (that station is told)."""
    release: bool = False
    """Give up the lease named in ``lease``."""
    lease: str = ""


class ControlReply(_Message, frozen=True, kw_only=True):
    """The onboard's answer to a ``ControlRequest``, to the asking station only."""

    granted: bool
    lease: str = ""
    """The lease every command of that station must carry ("" when not granted)."""
    holder: str = ""
    """Who holds control now."""
    reason: str = ""


class VehicleState(_Message, frozen=True, kw_only=True):
    """Estimated state, published every control tick."""

    mode: Mode
    base_pos: Vec3
    base_quat: Quat
    base_vel: Vec6
    """[linear velocity in W; angular velocity in B]."""
    theta: Vec4
    """Measured joint angles (rad)."""
    ee_pos: Vec3
    ee_quat: Quat
    gripper: float
    ee_target_pos: Vec3
    """The reference the controller tracks this tick (after onboard rate limiting)."""
    ee_target_quat: Quat
    target_ack_seq: int = -1
    """seq of the newest accepted EE target (-1: none): the ground's acknowledgement."""
    target_ack_stamp: float = -1.0
    """Its stamp, echoed so the sender can measure command -> onboard latency."""
    control: str = ""
    """The station that holds command authority ("" when none does)."""


FALLBACK = "fallback:"
"""``Telemetry.solver_status`` of a solve the controller refused (``fallback:<why>``: it applied
its previous plan instead); any other status is a solve it accepted ("max_iter" included: a
real-time iteration stops at its fixed count)."""


def solve_accepted(status: str) -> bool:
    """Whether the controller flew this tick's solve (``Telemetry.solver_status``)."""
    return not status.startswith(FALLBACK)


SOLVER_OUTCOMES = ("ok", "max_iter", "min_step", "nan", "error")
"""What a solve can report (HPIPM's statuses; "error" for any other, e.g. ``error_3``)."""
SOLVER_STATUSES = ("none", *SOLVER_OUTCOMES, *(FALLBACK + o for o in SOLVER_OUTCOMES))
"""The categories of a dataset's ``mpc.status`` column (it stores the index): "none" when no
controller ran (disarmed, no telemetry yet), then each outcome as flown, then as refused."""


def solver_status_code(status: str) -> int:
    """``Telemetry.solver_status`` -> its index in ``SOLVER_STATUSES``."""
    if not status:
        return 0
    refused = status.startswith(FALLBACK)
    outcome = status[len(FALLBACK) :] if refused else status
    if outcome not in SOLVER_OUTCOMES:
        outcome = "error"
    return SOLVER_STATUSES.index(FALLBACK + outcome if refused else outcome)


class Telemetry(_Message, frozen=True, kw_only=True):
    controller: str
    mode: Mode
    tick_ms: float
    """Compute time of this control tick."""
    period_ms: float
    """Time since the previous tick started."""
    overruns: int
    """Ticks that missed their deadline since start."""
    ee_error_m: float
    wrench_cmd: Vec6
    """Commanded body wrench [force; torque] (N, N m)."""
    rotor_thrusts: Vec6
    saturated: bool
    theta_cmd: Vec4
    l1_wrench: Vec6 = (0.0, 0.0, 0.0, 0.0, 0.0, 0.0)
    l1_joint: Vec4 = (0.0, 0.0, 0.0, 0.0)
    predicted_ee: list[Vec3] = []
    """The controller's predicted EE path over its horizon (empty if it has none)."""
    target_age_s: float = -1.0
    """Age of the newest accepted target on the onboard clock (-1: none yet)."""
    solver_status: str = ""
    solve_ms: float = 0.0
    """Controller solve time this tick (MPC: linearisation + QP)."""
    qp_iterations: int = 0
    late_ticks: int = 0
    """Ticks that started more than one period late since start."""
    # The link's health, since start (onboard/inbox.py, onboard/outbox.py):
    inbox_overflows: int = 0
    """Ticks that found a command key's receive ring full: payloads were dropped before the
    tick saw them, oldest first (at least one each time; Zenoh's ring does not count them)."""
    commands_shed: int = 0
    """Command payloads taken from the inbox but not decoded: superseded targets beyond the
    per-tick budget (only the newest targets matter) and in-process submissions that overflowed."""
    oversize_payloads: int = 0
    """Command payloads over MAX_COMMAND_BYTES, rejected before decoding."""
    rejections_suppressed: int = 0
    """Rejection statuses (and their log lines) not sent: one per (key, code) per period."""
    statuses_dropped: int = 0
    """Statuses the publisher could not keep up with (its bounded queue overflowed)."""
    messages_superseded: int = 0
    """State, telemetry and camera messages replaced by a newer one before the publisher sent
    them (newest wins)."""
    contact_held: bool = False
    """The contact guard holds the tool at a surface it was blocked by (``onboard/contact.py``):
    no advance into it, a bounded push."""
    contact_latches: int = 0
    """Contacts the guard latched since start."""
    battery_v: float = -1.0
    """Flight battery terminal voltage (V); -1: not measured."""
    battery_charge: float = -1.0
    """Its remaining charge, 0..1; -1: unknown."""


class CameraFrame(_Message, frozen=True, kw_only=True):
    camera: str
    width: int
    height: int
    jpeg: bytes
    capture_stamp: float
    """When the image was captured (s, onboard clock)."""
    capture_unix_s: float = -1.0
    """The same instant on the wall clock (Unix s; -1: unknown), for capture -> display
    latency on the ground (across hosts this needs synced clocks, e.g. chrony)."""


class VehicleInfo(_Message, frozen=True, kw_only=True):
    """What a vehicle runs with, for the ground to agree with: published once a second and
    answered to a query on connect (``Keys.info``)."""

    vehicle: str
    backend: str
    controller: str
    limits: Limits
    """The limits onboard enforces; a station holds its operator to these."""
    rates: Rates


class SceneState(_Message, frozen=True, kw_only=True):
    """Object positions the vehicle knows (``Keys.scene``, at the recording rate): the twin's
    task objects, ground truth. Privileged: scripted pilots aim with it over the link as they
    do in-process; learned pilots see only the cameras."""

    task: str
    """The task whose scene this is."""
    task_seed: int
    """The seed its layout was drawn with (a pilot must plan for the same draw)."""
    objects: dict[str, Vec3]
    """Object name -> position (m, W)."""


class StatusCode(enum.StrEnum):
    ACCEPTED = "accepted"
    MALFORMED = "malformed"
    SCHEMA_MISMATCH = "schema_mismatch"
    NOT_FINITE = "not_finite"
    OUTSIDE_WORKSPACE = "outside_workspace"
    JUMP_TOO_LARGE = "jump_too_large"
    BAD_QUATERNION = "bad_quaternion"
    BAD_GRIPPER = "bad_gripper"
    TRANSITION_DENIED = "transition_denied"
    ESTOP_LATCHED = "estop_latched"
    TARGET_STALE = "target_stale"
    LINK_LOST = "link_lost"
    MODE_CHANGED = "mode_changed"
    TASK_SUCCESS = "task_success"
    """The simulated task's success detector fired (twin only)."""
    DEVICE_FAULT = "device_fault"
    """A device of the vehicle failed (a servo's error bit, stale motion capture, the flight
    controller's link): the reason names the device and what it reported."""
    NO_CONTROL = "no_control"
    """A command without the current control lease (another station holds it, or none was
    taken): the reason says who holds control."""
    CONTROL = "control"
    """Command authority changed hands (granted, taken over, released, lapsed)."""


class Status(_Message, frozen=True, kw_only=True):
    """Acknowledgement or rejection of a command, or an onboard event, with a reason."""

    code: StatusCode
    accepted: bool
    reason: str
    """Human-readable, names the offending value."""
    mode: Mode
    ref_key: str = ""
    """Key expression of the message this answers ("" for events)."""
    ref_seq: int = -1
    """seq of the message this answers (-1 when unknown, e.g. a garbage payload)."""
    ref_stamp: float = -1.0
    """stamp of the message this answers, for link-latency measurement at the sender (-1 when
    unknown or not finite)."""
    suppressed: int = 0
    """Statuses of this code on this key not sent since the previous one (onboard sends one
    per period): a flood of bad commands is summarised, not echoed."""


class MessageError(ValueError):
    """A payload that is not a valid message of the expected type."""


class SchemaMismatch(MessageError):
    """A message that says it is of another schema version than this build's."""


class _Header(msgspec.Struct):
    # Only the version, read from a payload that failed to decode as a whole.
    schema: int = SCHEMA_VERSION


def bounded(text: str, limit: int = MAX_REASON_CHARS) -> str:
    """``text`` cut to ``limit`` characters (with an ellipsis), control characters replaced: a
    reason may quote a value, never a whole payload."""
    text = "".join(c if c.isprintable() else "?" for c in text[: limit + 1])
    return text if len(text) <= limit else text[: limit - 1] + "…"


M = TypeVar("M", bound=_Message)


def _enc_hook(obj: object) -> object:
    # numpy scalars (np.float64 from array arithmetic) are not msgspec-native.
    if isinstance(obj, np.generic):
        return obj.item()
    raise NotImplementedError(f"cannot encode {type(obj).__name__}")


_encoder = msgspec.msgpack.Encoder(enc_hook=_enc_hook)
_decoders: dict[type, msgspec.msgpack.Decoder] = {}


def encode(msg: _Message) -> bytes:
    return _encoder.encode(msg)


def decode(payload: bytes, kind: type[M]) -> M:
    """Decode and validate; raises MessageError naming the problem."""
    dec = _decoders.get(kind)
    if dec is None:
        dec = _decoders[kind] = msgspec.msgpack.Decoder(kind)
    try:
        msg = dec.decode(payload)
    except (msgspec.DecodeError, msgspec.ValidationError) as exc:
        schema = _schema_of(payload)
        if schema is not None and schema != SCHEMA_VERSION:
            raise _mismatch(kind, schema) from exc
        # msgspec names the path and may quote the value: keep it short.
        raise MessageError(f"not a valid {kind.__name__}: {bounded(str(exc), 120)}") from exc
    if msg.schema != SCHEMA_VERSION:
        raise _mismatch(kind, msg.schema)
    return msg


def _schema_of(payload: bytes) -> int | None:
    """The schema number of a map payload that carries an integer one, else None."""
    try:
        return _header_decoder.decode(payload).schema
    except (msgspec.DecodeError, msgspec.ValidationError):
        return None


def _mismatch(kind: type, schema: int) -> SchemaMismatch:
    return SchemaMismatch(
        f"{kind.__name__} has schema {schema}, this build speaks {SCHEMA_VERSION}"
    )


_header_decoder = msgspec.msgpack.Decoder(_Header)
