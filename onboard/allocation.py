"""Control allocation: body wrench -> six rotor thrusts, with saturation handling.

The hexarotor's 6x6 map A is invertible, so there is no null space to spend. When A^-1 tau
leaves the thrust box, a weighted box-constrained least-squares problem is solved instead; its
weights keep vertical force and roll/pitch torque (what keeps the vehicle in the air and
upright) before horizontal force and yaw.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from flyinghand.shared.rotations import Array
from flyinghand.shared.rotors import allocation_matrix
from flyinghand.shared.vehicle import RotorParams
from scipy.optimize import lsq_linear

# Priority weights on [fx, fy, fz, tx, ty, tz].
PRIORITY = np.array([1.0, 1.0, 10.0, 8.0, 8.0, 0.5])


@dataclass(frozen=True)
class Allocation:
    thrusts: Array
    """(6,) per-rotor thrust (N), within limits."""
    wrench: Array
    """(6,) the wrench these thrusts realise."""
    saturated: bool


class Allocator:
    def __init__(self, rotors: RotorParams) -> None:
        self.A = allocation_matrix(rotors)
        self.A_inv = np.linalg.inv(self.A)
        self.lo = rotors.thrust_min
        self.hi = rotors.thrust_max
        self._WA = PRIORITY[:, None] * self.A

    def allocate(self, wrench: Array) -> Allocation:
        wrench = np.asarray(wrench, dtype=float)
        if wrench.shape != (6,) or not np.all(np.isfinite(wrench)):
            raise ValueError(f"wrench must be 6 finite numbers, got {wrench.tolist()}")
        f = self.A_inv @ wrench
        if np.all(f >= self.lo) and np.all(f <= self.hi):
            return Allocation(f, wrench, False)
        sol = lsq_linear(self._WA, PRIORITY * wrench, bounds=(self.lo, self.hi), method="bvls")
        f = np.clip(sol.x, self.lo, self.hi)
        return Allocation(f, self.A @ f, True)
