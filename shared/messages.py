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

SCHEMA_VERSION = 1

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


class ModeCommand(_Message, frozen=True, kw_only=True):
    request: ModeRequest
    source: str = ""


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
    """stamp of the message this answers, for link-latency measurement at the sender."""


class MessageError(ValueError):
    """A payload that is not a valid message of the expected type."""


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
        raise MessageError(f"not a valid {kind.__name__}: {exc}") from exc
    if msg.schema != SCHEMA_VERSION:
        raise MessageError(
            f"{kind.__name__} has schema {msg.schema}, this build speaks {SCHEMA_VERSION}"
        )
    return msg
