"""What the twin does to the vehicle that the controller does not model, drawn from a seed.

Model mismatch (the plant is built from perturbed parameters, the controller keeps the
nominal ones), wind gusts, motion-capture noise and latency, velocity and gyro noise, encoder
quantisation. Rotor lag, rotor saturation, ground effect, servo delay and backlash and the
arm's reaction on the base live in the plant itself (``plant.py``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
from flyinghand.shared.rotations import Array
from flyinghand.shared.vehicle import VehicleParams


@dataclass(frozen=True)
class DisturbanceConfig:
    mass_scale: float = 0.10
    """Plant base mass = nominal * (1 + U(-s, s))."""
    inertia_scale: float = 0.20
    """Plant inertia per axis = nominal * (1 + U(-s, s))."""
    com_offset_m: tuple[float, float] = (0.01, 0.02)
    """Plant CoM offset: a random direction, magnitude in this range (m)."""
    dh_offset_m: float = 0.002
    """Plant DH lengths a_i, d_i = nominal + U(-s, s) (m)."""
    servo_delay_scale: float = 0.30
    """Plant servo time constants = nominal * (1 + U(-s, s))."""
    wind_mean_n: float = 1.0
    """Steady wind force on the base: horizontal, random direction, this magnitude (N)."""
    wind_gust_std_n: float = 1.5
    """Gusts: Ornstein-Uhlenbeck force with this standard deviation per axis (N)."""
    wind_gust_tau_s: float = 1.5
    """Gust correlation time (s)."""
    mocap_pos_noise_m: float = 0.001
    mocap_rot_noise_rad: float = 0.003
    mocap_latency_s: tuple[float, float] = (0.005, 0.015)
    """Mocap latency drawn uniformly in this range (s)."""
    vel_noise_mps: float = 0.01
    gyro_noise_rps: float = 0.01
    encoder_quantisation: bool = True

    @classmethod
    def none(cls) -> DisturbanceConfig:
        """No disturbance at all: the plant equals the model and sensors are perfect."""
        return cls(
            mass_scale=0.0,
            inertia_scale=0.0,
            com_offset_m=(0.0, 0.0),
            dh_offset_m=0.0,
            servo_delay_scale=0.0,
            wind_mean_n=0.0,
            wind_gust_std_n=0.0,
            mocap_pos_noise_m=0.0,
            mocap_rot_noise_rad=0.0,
            mocap_latency_s=(0.0, 0.0),
            vel_noise_mps=0.0,
            gyro_noise_rps=0.0,
            encoder_quantisation=False,
        )

    @classmethod
    def identified(cls) -> DisturbanceConfig:
        """A well-identified vehicle (weighed, CoM balanced, inertia from CAD checked by a
        swing test): mass within 2 %, CoM within 5 mm, inertia within 5 %; wind, sensors and
        the arm's mismatch as by default."""
        return dataclasses.replace(
            cls(), mass_scale=0.02, inertia_scale=0.05, com_offset_m=(0.0, 0.005)
        )


DISTURBANCE_SETS = ("default", "identified")
"""Named disturbance sets (``bench tracking --disturbances``)."""


def disturbance_set(name: str) -> DisturbanceConfig:
    if name == "default":
        return DisturbanceConfig()
    if name == "identified":
        return DisturbanceConfig.identified()
    raise ValueError(f"unknown disturbance set {name!r}: choose from {', '.join(DISTURBANCE_SETS)}")


DEFAULT_SEED = 0


def perturb_params(
    params: VehicleParams, cfg: DisturbanceConfig, rng: np.random.Generator
) -> VehicleParams:
    """The plant's parameters: the nominal vehicle with seeded model mismatch."""
    b, a = params.base, params.arm
    u = lambda s, n=None: rng.uniform(-s, s, n)  # noqa: E731
    direction = rng.normal(size=3)
    direction /= np.linalg.norm(direction)
    com = direction * rng.uniform(*cfg.com_offset_m)
    inertia = np.array(b.inertia_diag) * (1 + u(cfg.inertia_scale, 3))
    # A rigid body's principal moments obey I_k <= the sum of the other two (the nominal
    # flat hexarotor is close to the limit about z): cap the draw there.
    inertia = np.minimum(inertia, 0.99 * (inertia.sum() - inertia))
    base = dataclasses.replace(
        b,
        mass=b.mass * (1 + u(cfg.mass_scale)),
        inertia_diag=tuple(inertia),
        com_offset=tuple(com),
    )
    n = a.n_joints
    arm = dataclasses.replace(
        a,
        dh_a=tuple(np.array(a.dh_a) + u(cfg.dh_offset_m, n)),
        dh_d=tuple(np.array(a.dh_d) + u(cfg.dh_offset_m, n)),
        servo_time_constant=tuple(
            np.array(a.servo_time_constant) * (1 + u(cfg.servo_delay_scale, n))
        ),
    )
    return dataclasses.replace(params, base=base, arm=arm)


class Wind:
    """Steady wind plus Ornstein-Uhlenbeck gusts, as a force on the base (N, world frame)."""

    def __init__(self, cfg: DisturbanceConfig, rng: np.random.Generator) -> None:
        heading = rng.uniform(0, 2 * np.pi)
        self.mean = cfg.wind_mean_n * np.array([np.cos(heading), np.sin(heading), 0.0])
        self.std = cfg.wind_gust_std_n
        self.tau = cfg.wind_gust_tau_s
        self.gust = np.zeros(3)
        self.rng = rng

    def step(self, dt: float) -> Array:
        if self.std > 0:
            a = np.exp(-dt / self.tau)
            scale = np.array([1.0, 1.0, 0.3])  # gusts are mostly horizontal
            self.gust = a * self.gust + self.std * np.sqrt(1 - a * a) * scale * self.rng.normal(
                size=3
            )
        return self.mean + self.gust
