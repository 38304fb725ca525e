"""The twin's flight battery: a LiPo pack drained by the rotors' electrical power.

Rotor power from momentum theory (ideal induced power T^1.5 / sqrt(2 rho A) over a figure of
merit and the motor and ESC efficiency), pack current = power / terminal voltage, the state of
charge integrated from the current, and the terminal voltage = open-circuit voltage of the
charge (a LiPo cell's curve) minus the sag across the pack's internal resistance. For the
default vehicle (6.9 kg, six 12" props) hover draws ~1.3 kW, ~58 A: ~22 min on the 22 Ah pack.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from flyinghand.shared.rotations import Array

AIR_DENSITY = 1.225
"""kg/m^3, sea level."""

# Open-circuit voltage of one LiPo cell against its state of charge (typical discharge curve).
_SOC = np.array([0.0, 0.05, 0.1, 0.2, 0.3, 0.5, 0.7, 0.8, 0.9, 1.0])
_CELL_V = np.array([3.30, 3.50, 3.62, 3.70, 3.74, 3.80, 3.90, 3.97, 4.06, 4.20])


@dataclass(frozen=True)
class BatteryConfig:
    cells: int = 6
    capacity_ah: float = 22.0
    internal_ohm: float = 0.012
    """Pack resistance: a 58 A hover sags 0.7 V."""
    efficiency: float = 0.5
    """Figure of merit x motor x ESC: electrical power per ideal induced power."""
    idle_a: float = 1.5
    """Avionics, companion computer, servos at rest."""
    start_charge: float = 1.0


class Battery:
    def __init__(self, config: BatteryConfig, prop_radius: float) -> None:
        self.config = config
        self.charge = config.start_charge
        """State of charge, 0..1."""
        self.current_a = config.idle_a
        self._k = 1.0 / (math.sqrt(2 * AIR_DENSITY * math.pi * prop_radius**2) * config.efficiency)

    def open_circuit_v(self) -> float:
        return self.config.cells * float(np.interp(self.charge, _SOC, _CELL_V))

    @property
    def voltage(self) -> float:
        """Terminal voltage (V) at the last drawn current."""
        return self.open_circuit_v() - self.current_a * self.config.internal_ohm

    def drain(self, rotor_thrusts: Array, dt: float) -> None:
        """Draw the rotors' power (and the idle load) for ``dt`` seconds."""
        thrust = np.clip(np.asarray(rotor_thrusts, dtype=float), 0.0, None)
        power = self._k * float(np.sum(thrust**1.5))
        v = max(self.voltage, 1.0)  # at the last current: the sag this draw starts from
        self.current_a = self.config.idle_a + power / v
        used = self.current_a * max(dt, 0.0) / 3600.0 / self.config.capacity_ah
        self.charge = max(self.charge - used, 0.0)
