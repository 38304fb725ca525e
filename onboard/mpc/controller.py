"""The paper's end-effector-centric whole-body MPC as a ``Controller`` (RTI, HPIPM).

Each tick: warm-started linearisation point (the previous solution, shifted by one control
period) -> one real-time iteration -> u_0 = [wrench, theta_cmd]. A failed QP never reaches the
vehicle: the previous solution's shifted input is applied instead and the status says so.
"""

from __future__ import annotations

import numpy as np
from flyinghand.onboard.controller import Controller, ControlOutput, Reference
from flyinghand.onboard.estimator import StateEstimate
from flyinghand.onboard.mpc.config import MPCConfig
from flyinghand.onboard.mpc.model import NU, NX
from flyinghand.onboard.mpc.ocp import N_WALLS, NR, P
from flyinghand.onboard.mpc.solver import RTISolver, shift_plan
from flyinghand.shared.kinematics import arm_mass_moment
from flyinghand.shared.messages import FALLBACK
from flyinghand.shared.rotations import cross3, matrix_to_quat
from flyinghand.shared.vehicle import GRAVITY, VehicleParams


class MPCController(Controller):
    name = "mpc"

    def __init__(self, params: VehicleParams, config: MPCConfig = MPCConfig()) -> None:
        if len(config.walls) > N_WALLS:
            raise ValueError(f"at most {N_WALLS} walls, got {len(config.walls)}")
        self.params = params
        self.config = config
        self.solver = RTISolver(
            params,
            config.limits,
            N=config.N,
            dt=config.dt,
            iter_max=config.iter_max,
            mu0=config.mu0,
        )
        self._W = config.weights.vector(params)
        assert self._W.size == NR
        self._walls = np.zeros(4 * N_WALLS)
        for k in range(N_WALLS):
            if k < len(config.walls):
                n = np.array(config.walls[k][:3], float)
                self._walls[4 * k : 4 * k + 4] = [*(n / np.linalg.norm(n)), config.walls[k][3]]
            else:
                self._walls[4 * k : 4 * k + 4] = [0.0, 0.0, 1.0, 1e3]  # inactive
        self._failures = 0
        self._initialised = False
        self.last_result = None
        self.solves = 0
        self.solves_refused = 0
        """Solves since start, and those it did not fly (fallback: the previous plan)."""

    @staticmethod
    def state_vector(est: StateEstimate) -> np.ndarray:
        return np.concatenate(
            [
                est.base_pos,
                matrix_to_quat(est.base_R),
                est.base_lin_vel,
                est.base_ang_vel,
                est.theta,
            ]
        )

    def _u_ref(self, est: StateEstimate) -> np.ndarray:
        """Hover wrench at the current attitude (the arm's weight moment included) and the
        current joint angles: u^r = [tau_hover, theta_hat]."""
        g_B = est.base_R.T @ np.array([0.0, 0.0, -GRAVITY])
        force = -self.params.total_mass * g_B
        torque = -cross3(arm_mass_moment(self.params.arm, est.theta), g_B)
        return np.concatenate([force, torque, est.theta])

    def reset(self, estimate: StateEstimate) -> None:
        x0 = self.state_vector(estimate)
        self.solver.xbar[:] = x0
        self.solver.ubar[:] = self._u_ref(estimate)
        self._failures = 0
        self._initialised = True

    def _set_params(self, est: StateEstimate, ref: Reference, floor_z: float) -> None:
        p = self.solver.params
        t = np.minimum(np.arange(self.config.N + 1) * self.config.dt, self.config.preview_s)
        p[:, P["p_ref"]] = ref.ee_pos + t[:, None] * ref.ee_vel
        p[:, P["v_ref"]] = ref.ee_vel
        p[:, P["q_ref"]] = matrix_to_quat(ref.ee_R)
        p[:, P["theta_ref"]] = ref.theta_ref
        p[:, P["u_ref"]] = self._u_ref(est)
        p[:, P["W"]] = self._W
        p[:, P["floor"]] = floor_z
        p[:, P["walls"]] = self._walls

    def compute(
        self,
        estimate: StateEstimate,
        reference: Reference,
        dt: float,
        *,
        floor_z: float | None = None,
    ) -> ControlOutput:
        if not self._initialised:
            self.reset(estimate)
        x0 = self.state_vector(estimate)
        self._set_params(estimate, reference, self.config.floor_z if floor_z is None else floor_z)
        u_prev = self.solver.ubar.copy()
        x_prev = self.solver.xbar.copy()
        result = self.solver.step(x0)
        self.last_result = result
        self.solves += 1
        u = self.solver.ubar[0]
        if not result.ok or not np.all(np.isfinite(self.solver.ubar)):
            # Never apply a failed solve: fall back to the previous plan, shifted.
            self._failures += 1
            self.solves_refused += 1
            self.solver.ubar[:] = u_prev
            self.solver.xbar[:] = x_prev
            u = u_prev[0].copy()
            status = f"{FALLBACK}{result.name}"
            if self._failures >= self.config.max_failures:
                self.reset(estimate)
        else:
            self._failures = 0
            status = result.name
        out = ControlOutput(
            wrench=u[:6].copy(),
            theta_cmd=u[6:].copy(),
            predicted_ee=self.solver.ee_pred.copy(),
            status=status,
            lin_ms=result.lin_ms,
            qp_ms=result.qp_ms,
            iterations=result.iterations,
        )
        shift_plan(self.solver.xbar, self.solver.ubar, dt, self.config.dt)
        return out


__all__ = ["NU", "NX", "MPCController"]
