"""What both sides must agree on: the vehicle's safety limits and its loop and recording rates.

Their values live in ``vehicle.toml`` (``[limits]``, ``[rates]``) and nowhere else. Onboard
enforces the limits it was started with and publishes them (``messages.VehicleInfo``); the
ground station holds its operator to the limits the vehicle says it runs with, and refuses to
command a vehicle whose limits differ from its own (``limits_mismatch``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

Vec3 = tuple[float, float, float]


@dataclass(frozen=True)
class Limits:
    workspace_lo: Vec3
    """Lower corner of the box EE targets must lie in (m, W)."""
    workspace_hi: Vec3
    max_target_jump_m: float
    """Largest accepted distance between consecutive targets (m)."""
    target_timeout_s: float
    """No fresh target for this long while TRACKING -> HOLD at the last safe pose."""
    link_timeout_s: float
    """Nothing at all from the ground for this long while flying -> LAND."""
    max_ref_speed: float
    """Onboard rate limit of the tracked reference (m/s)."""
    max_ref_ang_speed: float
    """Onboard rate limit of the reference orientation (rad/s)."""
    takeoff_base_height: float
    """Base height the vehicle climbs to on arming (m)."""
    land_speed: float
    """Descent rate of the landing reference (m/s)."""
    ground_z: float
    touchdown_time_s: float
    """Feet on the ground and still for this long -> DISARMED."""

    def check(self) -> str | None:
        """What makes these limits impossible, or None."""
        if any(lo >= hi for lo, hi in zip(self.workspace_lo, self.workspace_hi, strict=True)):
            return f"workspace_lo {self.workspace_lo} must lie below workspace_hi " + str(
                self.workspace_hi
            )
        for name in (
            "max_target_jump_m",
            "target_timeout_s",
            "link_timeout_s",
            "max_ref_speed",
            "max_ref_ang_speed",
            "land_speed",
            "touchdown_time_s",
        ):
            if not getattr(self, name) > 0:
                return f"{name} must be > 0, got {getattr(self, name)}"
        if self.target_timeout_s >= self.link_timeout_s:
            return "target_timeout_s must be shorter than link_timeout_s (HOLD before LAND)"
        return None


@dataclass(frozen=True)
class Rates:
    control_hz: float
    """The onboard loop: estimate, checks, controller, allocation, state published (Hz)."""
    record_hz: float
    """Dataset rows and policy actions (Hz)."""
    camera_hz: float
    """Camera frames, each camera (Hz)."""

    @property
    def control_period_s(self) -> float:
        return 1.0 / self.control_hz

    @property
    def record_period_s(self) -> float:
        return 1.0 / self.record_hz

    @property
    def ticks_per_record(self) -> int:
        """Control ticks per recorded row (the recording rate divides the loop's)."""
        return round(self.control_hz / self.record_hz)

    def check(self) -> str | None:
        for name in ("control_hz", "record_hz", "camera_hz"):
            if not getattr(self, name) > 0:
                return f"{name} must be > 0, got {getattr(self, name)}"
        ratio = self.control_hz / self.record_hz
        if abs(ratio - round(ratio)) > 1e-9:
            return f"record_hz {self.record_hz} must divide control_hz {self.control_hz}"
        return None


def limits_mismatch(ours: Limits, theirs: Limits, tol: float = 1e-9) -> list[str]:
    """Each limit that differs, as 'name: ours -> theirs' (empty: they agree)."""
    out = []
    for f in dataclasses.fields(Limits):
        a, b = getattr(ours, f.name), getattr(theirs, f.name)
        pairs = zip(a, b, strict=True) if isinstance(a, tuple) else [(a, b)]
        if any(abs(float(x) - float(y)) > tol for x, y in pairs):
            out.append(f"{f.name}: {a} here, {b} onboard")
    return out
