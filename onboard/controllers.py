"""The flight stacks by name: one registry for `flyinghand onboard`, the benches, demos,
evaluation and replay.

A stack is the EE-centric controller that tracks targets (TRACKING, HOLD) and the
base-centric one that flies take-off, hover and landing. The names are the onboard CLI's;
the paper's Experiment I calls the same stacks full / w/o L1 / w/o MPC / slow-arm
(``EXPERIMENT_I``).
"""

from __future__ import annotations

import dataclasses
from typing import Literal, get_args

from flyinghand.onboard.baseline import BaselineController
from flyinghand.onboard.controller import Controller
from flyinghand.onboard.l1 import L1Adaptation, L1Config, L1Controller
from flyinghand.onboard.mpc.config import MPCConfig
from flyinghand.shared.vehicle import VehicleParams

ControllerName = Literal["mpc", "mpc-no-l1", "baseline", "mpc-slow-arm"]
CONTROLLERS: tuple[ControllerName, ...] = get_args(ControllerName)
EXPERIMENT_I: dict[str, ControllerName] = {
    "full": "mpc",
    "wo_l1": "mpc-no-l1",
    "wo_mpc": "baseline",
    "slow_arm": "mpc-slow-arm",
}
"""The paper's Experiment I labels -> the stacks they name."""
SLOW_ARM_FACTOR = 5.0
"""mpc-slow-arm: the arm input cost times this (the paper's slow-arm ablation)."""


def make_controller(
    name: ControllerName,
    params: VehicleParams,
    *,
    l1: L1Config | None = None,
    mpc: MPCConfig | None = None,
) -> Controller:
    """The EE-centric controller of stack ``name`` (the MPC compiles its C code on first use,
    cached)."""
    if name not in CONTROLLERS:
        raise ValueError(f"controller {name!r} must be one of {', '.join(CONTROLLERS)}")
    if name == "baseline":
        return BaselineController(params)
    from flyinghand.onboard.mpc.controller import MPCController

    mpc = mpc or MPCConfig()
    if name == "mpc-slow-arm":
        w = mpc.weights
        weights = dataclasses.replace(w, Q_theta_cmd=SLOW_ARM_FACTOR * w.Q_theta_cmd)
        mpc = dataclasses.replace(mpc, weights=weights)
    core = MPCController(params, mpc)
    if name == "mpc-no-l1":
        return core
    return L1Controller(core, L1Adaptation(params, l1 or L1Config()))


def make_base_controller(name: ControllerName, params: VehicleParams) -> Controller | None:
    """Stack ``name``'s take-off/hover/landing controller: the cascaded PID (base-centric
    phases), None where the stack's own controller is that PID already."""
    return None if name == "baseline" else BaselineController(params)
