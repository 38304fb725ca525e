"""Vehicle model parameters: one TOML file, loaded into frozen dataclasses.

Every number that describes the vehicle lives in ``vehicle.toml`` beside this module. The
controller uses these nominal values; the twin perturbs a copy of them (model mismatch).
"""

from __future__ import annotations

import dataclasses
import functools
import tomllib
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from flyinghand.shared.limits import Limits, Rates

DEFAULT_PARAMS_PATH = Path(__file__).with_name("vehicle.toml")
GRAVITY = 9.81


class VehicleParamsError(ValueError):
    """The parameter file is missing, malformed, or describes an impossible vehicle."""


@dataclass(frozen=True)
class BaseParams:
    mass: float
    """Base mass without the arm (kg)."""
    inertia_diag: tuple[float, float, float]
    """Principal moments of inertia at the base centre of mass, body frame (kg m^2)."""
    body_half_extents: tuple[float, float, float]
    """Half extents of the central body box (m)."""
    gear_height: float
    """Distance from the centre of mass down to the landing-gear feet (m)."""
    gear_radius: float
    """Horizontal radius of the landing-gear feet (m)."""
    com_offset: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Centre-of-mass offset from the body frame origin (m); nonzero only in a perturbed plant."""


@dataclass(frozen=True)
class RotorParams:
    count: int
    """Number of rotors (6)."""
    arm_length: float
    """Distance from the body centre to each rotor (m)."""
    tilt: float
    """Rotor tilt about its arm, alternating sign (rad)."""
    prop_radius: float
    """Propeller radius (m), for ground effect and drawing."""
    thrust_min: float
    """Minimum thrust per rotor while armed (N)."""
    thrust_max: float
    """Maximum thrust per rotor (N)."""
    torque_coefficient: float
    """Drag torque per unit thrust (m)."""
    time_constant: float
    """First-order rotor lag (s)."""


@dataclass(frozen=True)
class ArmParams:
    p_D: tuple[float, float, float]
    """Arm base position in the body frame (m)."""
    R_BD: tuple[tuple[float, float, float], ...]
    """Arm base orientation in the body frame (3x3, columns are D's axes)."""
    dh_d: tuple[float, ...]
    dh_a: tuple[float, ...]
    dh_alpha: tuple[float, ...]
    theta_min: tuple[float, ...]
    theta_max: tuple[float, ...]
    theta_default: tuple[float, ...]
    """Reference joint angles theta^r (rad)."""
    theta_stow: tuple[float, ...]
    """Joint angles for take-off and landing (rad)."""
    servo_time_constant: tuple[float, ...]
    """First-order servo delay beta per joint (s)."""
    link_mass: tuple[float, ...]
    link_radius: tuple[float, ...]
    servo_stiffness: tuple[float, ...]
    servo_damping_ratio: float
    servo_max_torque: tuple[float, ...]
    servo_max_speed: tuple[float, ...]
    """Motor speed limit per joint (rad/s)."""
    backlash: float
    """Total gear play per joint (rad)."""
    encoder_counts_per_rev: int
    armature: float

    @property
    def n_joints(self) -> int:
        return len(self.dh_a)


@dataclass(frozen=True)
class GripperParams:
    max_opening: float
    """Jaw opening at command 0 (m)."""
    finger_mass: float = 0.015
    """Mass of each jaw (kg)."""
    max_force: float = 12.0
    """Squeeze force limit of each jaw's servo (N)."""
    stiffness: float = 1500.0
    """Position gain of each jaw's servo (N/m)."""
    friction: float = 1.5
    """Sliding friction coefficient of the jaw pads."""


@dataclass(frozen=True)
class CameraParams:
    name: str
    body: str
    """"base" or "ee": the body the camera is mounted on."""
    pos: tuple[float, float, float]
    """Mount position in that body's frame (m)."""
    pitch_down: float
    """Downward pitch from the body's forward axis (rad)."""
    fovy_deg: float
    width: int
    height: int


@dataclass(frozen=True)
class VehicleParams:
    base: BaseParams
    rotors: RotorParams
    arm: ArmParams
    gripper: GripperParams
    limits: Limits
    rates: Rates
    cameras: tuple[CameraParams, ...] = field(default_factory=tuple)

    @property
    def total_mass(self) -> float:
        """Base plus arm (kg): what the rotors carry."""
        return self.base.mass + float(sum(self.arm.link_mass))

    @property
    def hover_thrust_per_rotor(self) -> float:
        return self.total_mass * GRAVITY / (self.rotors.count * np.cos(self.rotors.tilt))

    def replace(self, **sections: object) -> VehicleParams:
        return dataclasses.replace(self, **sections)


def _tuple(value: object) -> object:
    if isinstance(value, list):
        return tuple(_tuple(v) for v in value)
    return value


def _build(cls: type, table: dict, section: str) -> object:
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = set(table) - names
    if unknown:
        raise VehicleParamsError(f"[{section}]: unknown keys {sorted(unknown)}")
    try:
        return cls(**{k: _tuple(v) for k, v in table.items()})
    except TypeError as exc:
        raise VehicleParamsError(f"[{section}]: {exc}") from exc


def load_vehicle_params(path: Path | str = DEFAULT_PARAMS_PATH) -> VehicleParams:
    """Load and check a vehicle parameter file."""
    path = Path(path)
    try:
        raw = tomllib.loads(path.read_text())
    except FileNotFoundError as exc:
        raise VehicleParamsError(f"vehicle parameter file not found: {path}") from exc
    except tomllib.TOMLDecodeError as exc:
        raise VehicleParamsError(f"{path}: not valid TOML: {exc}") from exc
    for section in ("base", "rotors", "arm", "gripper", "limits", "rates"):
        if section not in raw:
            raise VehicleParamsError(f"{path}: missing section [{section}]")
    params = VehicleParams(
        base=_build(BaseParams, raw["base"], "base"),  # type: ignore[arg-type]
        rotors=_build(RotorParams, raw["rotors"], "rotors"),  # type: ignore[arg-type]
        arm=_build(ArmParams, raw["arm"], "arm"),  # type: ignore[arg-type]
        gripper=_build(GripperParams, raw["gripper"], "gripper"),  # type: ignore[arg-type]
        limits=_build(Limits, raw["limits"], "limits"),  # type: ignore[arg-type]
        rates=_build(Rates, raw["rates"], "rates"),  # type: ignore[arg-type]
        cameras=tuple(
            _build(CameraParams, c, "camera")  # type: ignore[misc]
            for c in raw.get("camera", [])
        ),
    )
    _check(params, path)
    return params


def _check(p: VehicleParams, path: Path) -> None:
    n = p.arm.n_joints
    for name in (
        "dh_d",
        "dh_alpha",
        "theta_min",
        "theta_max",
        "theta_default",
        "theta_stow",
        "servo_time_constant",
        "link_mass",
        "link_radius",
        "servo_stiffness",
        "servo_max_torque",
        "servo_max_speed",
    ):
        if len(getattr(p.arm, name)) != n:
            raise VehicleParamsError(
                f"{path}: arm.{name} has {len(getattr(p.arm, name))} entries, expected {n}"
            )
    for name in ("servo_time_constant", "servo_max_torque", "servo_max_speed"):
        if min(getattr(p.arm, name)) <= 0:
            raise VehicleParamsError(f"{path}: arm.{name} must be positive")
    lo, hi = np.array(p.arm.theta_min), np.array(p.arm.theta_max)
    for name in ("theta_default", "theta_stow"):
        q = np.array(getattr(p.arm, name))
        if np.any(q < lo) or np.any(q > hi):
            raise VehicleParamsError(f"{path}: arm.{name} = {q.tolist()} is outside joint limits")
    if p.rotors.count != 6:
        raise VehicleParamsError(f"{path}: rotors.count = {p.rotors.count}; only hexarotors")
    if not 0.0 <= p.rotors.thrust_min < p.rotors.thrust_max:
        raise VehicleParamsError(f"{path}: need 0 <= thrust_min < thrust_max")
    if p.hover_thrust_per_rotor > 0.8 * p.rotors.thrust_max:
        raise VehicleParamsError(
            f"{path}: hover needs {p.hover_thrust_per_rotor:.1f} N per rotor, more than 80 % "
            f"of thrust_max = {p.rotors.thrust_max} N"
        )
    for section, problem in (("limits", p.limits.check()), ("rates", p.rates.check())):
        if problem is not None:
            raise VehicleParamsError(f"{path}: [{section}] {problem}")
    if len({c.name for c in p.cameras}) != len(p.cameras):
        raise VehicleParamsError(f"{path}: camera names must be unique")
    for c in p.cameras:
        if c.body not in ("base", "ee"):
            raise VehicleParamsError(f"{path}: camera {c.name!r} body must be 'base' or 'ee'")


@functools.cache
def default_params() -> VehicleParams:
    """``vehicle.toml`` beside this module, loaded once (for defaults that need its values)."""
    return load_vehicle_params()
