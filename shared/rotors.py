"""Rotor geometry of the fully-actuated hexarotor and its wrench allocation map.

Rotor i: position p_i = l Rz(2 pi i / 6) e_x, orientation R_i = Rz(2 pi i / 6) Rx(+-tilt)
(alternating), thrust axis z_i = R_i e_z, spin sign s_i = (-1)^i. A thrust f_i produces force
f_i z_i and torque f_i (p_i x z_i + s_i c z_i) about the body origin, c the torque coefficient.
"""

from __future__ import annotations

import numpy as np
from flyinghand.shared.rotations import Array, rot_x, rot_z
from flyinghand.shared.vehicle import RotorParams


def rotor_frames(rotors: RotorParams) -> tuple[Array, Array, Array]:
    """Positions (6, 3), rotations (6, 3, 3) and spin signs (6,) in the body frame."""
    n = rotors.count
    pos = np.zeros((n, 3))
    rot = np.zeros((n, 3, 3))
    spin = np.zeros(n)
    for i in range(n):
        yaw = 2.0 * np.pi * i / n
        pos[i] = rotors.arm_length * rot_z(yaw) @ np.array([1.0, 0.0, 0.0])
        rot[i] = rot_z(yaw) @ rot_x(rotors.tilt if i % 2 == 0 else -rotors.tilt)
        spin[i] = 1.0 if i % 2 == 0 else -1.0
    return pos, rot, spin


def allocation_matrix(rotors: RotorParams) -> Array:
    """A (6, 6) with body wrench [force; torque] = A @ thrusts."""
    pos, rot, spin = rotor_frames(rotors)
    A = np.zeros((6, rotors.count))
    for i in range(rotors.count):
        z = rot[i][:, 2]
        A[:3, i] = z
        A[3:, i] = np.cross(pos[i], z) + spin[i] * rotors.torque_coefficient * z
    return A
