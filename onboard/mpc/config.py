"""Configuration of the whole-body MPC: the paper's weights, limits, horizon, solver options."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from flyinghand.shared.vehicle import VehicleParams
from flyinghand.shared.world import wall_halfspaces


@dataclass(frozen=True)
class MPCLimits:
    v_max: float = 1.5
    """Base speed limit per axis (m/s)."""
    w_max: float = 2.0
    """Base angular rate limit per axis (rad/s)."""
    floor_margin: float = 0.03
    """Arm points keep this clearance above the floor (m)."""
    elbow_clearance: float = 0.05
    """Elbow stays this far below the rotor plane (m)."""
    keepout_radius: float = 0.45
    """Wrist and EE stay outside this sphere around the body centre (m)."""


@dataclass(frozen=True)
class MPCWeights:
    """The paper's controller parameters (Table "Controller Parameters")."""

    Q_p: float = 12.0
    Q_R: float = 10.0
    Q_v: float = 0.1
    """On linear and angular base velocity (6 entries)."""
    Q_theta: float = 0.1
    Q_tilt: float = 10.0
    """Not in the paper: keeps base roll/pitch from drifting along the task's null space.
    Without L1, seed 1 setpoint, 30 s: 2 -> 13.3 cm (60 s), 10 -> 1.97, 50 -> 2.16 cm; the
    full controller is unchanged at 10 (0.33 cm) and worse at 50 (0.78)."""
    Q_force: float = 0.03
    Q_torque: float = 0.02
    """On the mass-normalised torque J^-1 tau. The paper's 0.1 made torque 20x dearer than
    force per unit acceleration here (J ~ 0.22 kg m^2): the base then yielded to the plant's
    1-2 cm CoM offset (0.7-1.4 N m the model does not know), tilting 25 deg within 1.5 s,
    and the MPC without L1 crashed on every seed. At 0.02 it flies every seed, and the full
    controller tracks better too (`flyinghand bench tracking`)."""
    Q_theta_cmd: float = 2.5
    """Weight on theta_cmd - theta_hat. The paper lists 6 input weights for a 10-D input; the
    torque weight 0.1 on the joint command let the arm loop fight the servo lag and the base
    on 1 of 3 seeds (divergence within 10-40 s). Full controller, seed 1, 60 s, EE RMSE
    setpoint / figure-8 (cm): 0.5 -> 0.40 / 0.58 (mean of 3 seeds), 2.5 -> 0.33 / 0.51,
    12.5 -> 0.37 / 0.65: the servos' lag and backlash make a busy arm cost accuracy, a
    stiff one wastes its reach. The slow-arm ablation multiplies it by 5."""

    def vector(self, params: VehicleParams) -> np.ndarray:
        """Residual weights. The wrench weights act on the mass-normalised wrench M^-1 tau
        (accelerations): read as newtons, the paper's 0.03 would let a 1 N disturbance push
        the EE 5 cm, far from its measured 1.3 cm without L1. This reading matches the paper's
        'mass matrix', which looks like M^-1."""
        m = params.total_mass
        J = np.array(params.base.inertia_diag)
        return np.concatenate(
            [
                [self.Q_p] * 3,
                [self.Q_R] * 3,
                [self.Q_v] * 6,
                [self.Q_theta] * 4,
                [self.Q_tilt] * 2,
                np.full(3, self.Q_force / m**2),
                self.Q_torque / J**2,
                [self.Q_theta_cmd] * 4,
            ]
        )


@dataclass(frozen=True)
class MPCConfig:
    N: int = 100
    dt: float = 0.025
    """Stage length (s): horizon 2.5 s."""
    weights: MPCWeights = MPCWeights()
    limits: MPCLimits = MPCLimits()
    walls: tuple[tuple[float, float, float, float], ...] = wall_halfspaces()
    """Half-spaces n.p <= d for base and EE: the world's walls (``shared/world.py``)."""
    floor_z: float = 0.0
    preview_s: float = 0.5
    """The target is extrapolated along its velocity this far into the horizon (s); further
    out it is held. A longer look-ahead overshoots on curved paths."""
    iter_max: int = 3
    mu0: float = 1e3
    """Initial barrier: with slack penalties of 1e3 a small mu0 took 19 iterations, 1e3 takes
    4-5 cold and 2-3 warm."""
    max_failures: int = 5
    """Consecutive QP failures after which the warm start is rebuilt from the measurement."""
    extra: dict = field(default_factory=dict)
