"""Gamepad teleoperation: stick axes -> EE velocity -> an integrated EE target.

The mapping is plain arithmetic, independent of where the pad is read (browser Gamepad API or
the ground-station host): deadzone, expo, speed scaling, and a held deadman. The target only
moves while the deadman is held and the input is fresh; releasing the deadman, a hidden tab or
an unplugged pad freezes it where it is — it never drifts on the last value.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from flyinghand.shared.rotations import Array, exp_so3


@dataclass
class SenderClock:
    """Stamps remote readings with when they were sent, on this machine's monotonic clock.

    The smallest arrival-minus-sent offset seen is the link's fastest delivery; a reading that
    took longer is stamped that much earlier. So a backlog of queued readings (a starved
    browser, a congested websocket) arrives stale, not fresh: a deadman held 0.5 s ago must
    not move the vehicle now. The offset may creep up by ``drift`` seconds per second, so two
    clocks running at slightly different rates never make every reading look old.
    """

    drift: float = 1e-3
    offset: float = math.inf
    _last: float = -math.inf

    def stamp(self, sent: float, arrival: float) -> float:
        if math.isfinite(self.offset):
            self.offset += self.drift * max(arrival - self._last, 0.0)
        self._last = arrival
        self.offset = min(self.offset, arrival - sent)
        return sent + self.offset


class HostPadError(RuntimeError):
    """The ground-station host's gamepad layer (SDL) could not start."""


@dataclass(frozen=True)
class PadState:
    """One reading of a pad: axes in [-1, 1], buttons pressed or not, when it was read."""

    axes: tuple[float, ...]
    buttons: tuple[bool, ...]
    stamp: float


@dataclass(frozen=True)
class PadMapping:
    """Standard-layout pad (Gamepad API "standard" mapping indices)."""

    x: int = 1
    """Left stick vertical: forward/back (inverted: pushing up is -1)."""
    y: int = 0
    """Left stick horizontal: left/right (inverted)."""
    z: int = 3
    """Right stick vertical: up/down (inverted)."""
    yaw: int = 2
    """Right stick horizontal (inverted)."""
    pitch_up: int = 12
    pitch_down: int = 13
    roll_left: int = 14
    roll_right: int = 15
    deadman: int = 5
    """Right bumper: held to move."""
    gripper_close: int = 7
    """Right trigger (as a button)."""
    gripper_open: int = 6
    estop: int = 8
    """Back/select."""


@dataclass(frozen=True)
class TeleopConfig:
    deadzone: float = 0.12
    expo: float = 0.5
    """0: linear, 1: cubic."""
    max_speed: float = 0.3
    """EE speed at full deflection (m/s)."""
    max_rate: float = 0.8
    """EE angular rate at full deflection (rad/s)."""
    gripper_rate: float = 1.5
    """Gripper command change per second while a gripper button is held."""
    stale_after: float = 0.2
    """A reading older than this (s) counts as no input."""


def shape_axis(v: float, cfg: TeleopConfig) -> float:
    """Deadzone (rescaled so output starts at 0 at its edge), then expo, clipped to [-1, 1]."""
    if not np.isfinite(v):
        return 0.0
    a = min(abs(v), 1.0)
    if a <= cfg.deadzone:
        return 0.0
    a = (a - cfg.deadzone) / (1.0 - cfg.deadzone)
    a = (1.0 - cfg.expo) * a + cfg.expo * a**3
    return float(np.copysign(a, v))


class TargetJog:
    """Integrates pad velocity commands into an EE target pose, starting from ``start``."""

    def __init__(
        self,
        pos: Array,
        R: Array,
        gripper: float = 0.0,
        cfg: TeleopConfig = TeleopConfig(),
        mapping: PadMapping = PadMapping(),
    ) -> None:
        self.pos = np.array(pos, float)
        self.R = np.array(R, float)
        self.gripper = float(gripper)
        self.cfg = cfg
        self.map = mapping

    def reset(self, pos: Array, R: Array) -> None:
        """Re-anchor to another pose (e.g. after the gizmo moved the target)."""
        self.pos = np.array(pos, float)
        self.R = np.array(R, float)

    def _button(self, pad: PadState, i: int) -> bool:
        return i < len(pad.buttons) and bool(pad.buttons[i])

    def _axis(self, pad: PadState, i: int) -> float:
        return shape_axis(pad.axes[i], self.cfg) if i < len(pad.axes) else 0.0

    def active(self, pad: PadState | None, now: float) -> bool:
        return (
            pad is not None
            and now - pad.stamp <= self.cfg.stale_after
            and self._button(pad, self.map.deadman)
        )

    def step(self, pad: PadState | None, now: float, dt: float) -> bool:
        """Advance by ``dt`` seconds; returns whether the target moved."""
        if not self.active(pad, now) or not (0.0 < dt <= 0.5):
            return False
        assert pad is not None
        m, c = self.map, self.cfg
        v = -c.max_speed * np.array(
            [self._axis(pad, m.x), self._axis(pad, m.y), self._axis(pad, m.z)]
        )
        pitch = float(self._button(pad, m.pitch_up)) - float(self._button(pad, m.pitch_down))
        roll = float(self._button(pad, m.roll_right)) - float(self._button(pad, m.roll_left))
        w = c.max_rate * np.array([roll, pitch, -self._axis(pad, m.yaw)])
        grip = float(self._button(pad, m.gripper_close)) - float(self._button(pad, m.gripper_open))
        if not (np.any(v) or np.any(w) or grip):
            return False
        self.pos = self.pos + v * dt
        # Yaw about the world vertical, roll/pitch about the EE's own axes.
        self.R = (
            exp_so3(np.array([0.0, 0.0, w[2] * dt]))
            @ self.R
            @ exp_so3(np.array([w[0] * dt, w[1] * dt, 0.0]))
        )
        self.gripper = float(np.clip(self.gripper + grip * c.gripper_rate * dt, 0.0, 1.0))
        return True

    def estop_pressed(self, pad: PadState | None) -> bool:
        """E-stop works without the deadman, from any pad reading."""
        return pad is not None and self._button(pad, self.map.estop)


def choose_pad(
    browser: PadState | None, host: PadState | None, now: float, cfg: TeleopConfig = TeleopConfig()
) -> tuple[PadState | None, str]:
    """Which pad drives the target: the controlling browser's, while it reports one (the
    operator holds it), else the ground-station host's; (None, "none") when neither is fresh."""
    for pad, source in ((browser, "browser"), (host, "host")):
        if pad is not None and now - pad.stamp <= cfg.stale_after:
            return pad, source
    return None, "none"


class PressEdge:
    """True once per press of a button (a held e-stop sends one command, not fifty a second)."""

    def __init__(self) -> None:
        self._down = False

    def pressed(self, down: bool) -> bool:
        fired = down and not self._down
        self._down = down
        return fired
