"""Closed-loop flights in lockstep, shared by the benchmarks and the tests.

The trajectory's targets enter the stack through ``Lockstep`` as the Zenoh link would deliver
them, so benchmarks measure the real loop: checks, shaping, controller, allocation, twin.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from flyinghand.onboard.controllers import ControllerName
from flyinghand.onboard.lockstep import Lockstep
from flyinghand.onboard.service import OnboardService, TickRecord
from flyinghand.onboard.stack import StackConfig, build_stack
from flyinghand.onboard.twin.disturbances import DisturbanceConfig
from flyinghand.shared.rotations import Array
from flyinghand.shared.vehicle import VehicleParams

Trajectory = Callable[[float], Array]


def setpoint(t: float) -> Array:
    return np.array([0.0, 0.0, 1.3])


def ellipse(t: float) -> Array:
    return np.array([0.5 * np.sin(0.3 * t), 0.0, 1.4 + 0.2 * np.sin(0.3 * t + 0.75)])


def figure8(t: float) -> Array:
    return np.array([0.1 + 0.6 * np.sin(0.3 * t), 0.0, 1.35 + 0.25 * np.sin(0.6 * t)])


TRAJECTORIES: dict[str, Trajectory] = {"setpoint": setpoint, "ellipse": ellipse, "figure8": figure8}


@dataclass
class Flight:
    t: list[float] = field(default_factory=list)
    target: list[Array] = field(default_factory=list)
    achieved: list[Array] = field(default_factory=list)
    solve_ms: list[float] = field(default_factory=list)
    lin_ms: list[float] = field(default_factory=list)
    qp_ms: list[float] = field(default_factory=list)
    statuses: list[str] = field(default_factory=list)
    crashed: bool = False

    @property
    def errors(self) -> Array:
        return np.linalg.norm(np.array(self.achieved) - np.array(self.target), axis=1)

    @property
    def rmse(self) -> float:
        return float(np.sqrt(np.mean(self.errors**2)))


def fly(
    params: VehicleParams,
    controller: ControllerName,
    trajectory: Trajectory,
    *,
    seconds: float,
    seed: int = 0,
    disturbances: DisturbanceConfig | None = None,
    on_tick: Callable[[TickRecord], None] | None = None,
    on_start: Callable[[OnboardService], None] | None = None,
) -> Flight:
    """Hover at trajectory(0), track for ``seconds`` with stack ``controller``; the error is the
    twin's true EE. ``on_start`` sees the service once it is built, before the first tick."""
    cfg = StackConfig(
        controller=controller,
        clock="lockstep",
        seed=seed,
        start="hover",
        cameras=False,
        hover_ee=tuple(trajectory(0.0)),
        disturbances=DisturbanceConfig() if disturbances is None else disturbances,
    )
    run = Lockstep(build_stack(cfg, params=params))
    if on_start is not None:
        on_start(run.service)
    twin = run.service.backend
    flight = Flight()
    run.target(trajectory(0.0))
    run.mode("track")
    try:
        for _ in range(round(seconds / run.service.clock.period)):
            run.target(trajectory(run.now + run.service.clock.period))
            rec = run.tick()
            if on_tick is not None:
                on_tick(rec)
            flight.t.append(rec.t)
            flight.target.append(trajectory(rec.t))
            flight.achieved.append(twin.true_ee_pos)
            out = rec.output
            if out is not None:
                flight.solve_ms.append(rec.tick_ms)
                flight.lin_ms.append(out.lin_ms)
                flight.qp_ms.append(out.qp_ms)
                flight.statuses.append(out.status)
            if twin.crashed():
                flight.crashed = True
                break
    finally:
        run.close()
    return flight
