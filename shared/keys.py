"""Zenoh key expressions: ``flyinghand/<vehicle>/<topic>``."""

from __future__ import annotations

import re
from dataclasses import dataclass

_VEHICLE_ID = re.compile(r"^[A-Za-z0-9_-]{1,64}$")


@dataclass(frozen=True)
class Keys:
    vehicle: str = "uam0"
    """Vehicle id: letters, digits, '-' and '_' (no Zenoh wildcards)."""

    def __post_init__(self) -> None:
        if not _VEHICLE_ID.match(self.vehicle):
            raise ValueError(f"vehicle id {self.vehicle!r} must match {_VEHICLE_ID.pattern}")

    @property
    def root(self) -> str:
        return f"flyinghand/{self.vehicle}"

    # Onboard -> ground.
    @property
    def state(self) -> str:
        return f"{self.root}/state"

    @property
    def telemetry(self) -> str:
        return f"{self.root}/telemetry"

    @property
    def status(self) -> str:
        return f"{self.root}/status"

    def camera(self, name: str) -> str:
        return f"{self.root}/camera/{name}"

    @property
    def cameras(self) -> str:
        return f"{self.root}/camera/*"

    @property
    def alive(self) -> str:
        """Liveliness token of the onboard service."""
        return f"{self.root}/alive/onboard"

    # Ground -> onboard.
    @property
    def ee_target(self) -> str:
        return f"{self.root}/cmd/ee_target"

    @property
    def mode_cmd(self) -> str:
        return f"{self.root}/cmd/mode"
