"""The optimal control problem: Gauss-Newton stage and terminal functions for the RTI.

Per stage k the residual r = [e_p (3), e_R (3), e_v (6), e_theta (4), e_tilt (2), e_u (10)]
with weights W (28, a parameter, so ablations need no rebuild) gives the Gauss-Newton QP terms
Q = Jx' W Jx, S = Ju' W Jx, R = Ju' W Ju, q = Jx' W r, r_u = Ju' W r. Stage weights are
multiplied by dt (the stage cost approximates an integral, as acados does); the terminal
cost is not.

State boxes (soft): |v| <= v_max, |omega| <= w_max per axis, base feet above the floor
parameter (p_z >= floor + gear height). Input boxes (hard): theta_cmd within joint limits.
Constraint rows h(x, u) with constant bounds (``bounds``):
  0-5   rotor thrusts A^-1 tau in [thrust_min, thrust_max]          (hard; input only)
  6-8   elbow, wrist, EE at least floor_margin above the floor      (soft)
  9     elbow below the rotor plane: z_B <= -clearance              (soft, self-collision)
  10-11 wrist and EE outside the rotor sphere of radius r_keepout   (soft, self-collision)
  12-15 base and EE inside up to two wall half-spaces n.p <= d      (soft)
"""

from __future__ import annotations

import casadi as ca
import numpy as np
from flyinghand.onboard.mpc.config import MPCLimits
from flyinghand.onboard.mpc.model import (
    IDX_P,
    IDX_Q,
    IDX_TH,
    IDX_V,
    IDX_W,
    NU,
    NX,
    ee_pose,
    quat_to_rot,
    rk4,
)
from flyinghand.shared.rotors import allocation_matrix
from flyinghand.shared.vehicle import VehicleParams

N_WALLS = 2
NR = 28  # residual rows
NP = 3 + 4 + 4 + 3 + NU + NR + 1 + 4 * N_WALLS  # per-stage parameters
NG_U = 6
NG = 16
NG_N = NG - NG_U  # terminal: state rows only
IDX_BX = (7, 8, 9, 10, 11, 12, 2)  # v, omega, p_z (the floor row last, as rti.c expects)
INF = 1e9  # rti.c masks bounds beyond 1e8: one-sided constraints


def param_layout() -> dict[str, slice]:
    names = [
        ("p_ref", 3),
        ("q_ref", 4),
        ("theta_ref", 4),
        ("v_ref", 3),
        ("u_ref", NU),
        ("W", NR),
        ("floor", 1),
        ("walls", 4 * N_WALLS),
    ]
    out, i = {}, 0
    for name, n in names:
        out[name] = slice(i, i + n)
        i += n
    assert i == NP
    return out


P = param_layout()


def residual_and_constraints(
    params: VehicleParams, limits: MPCLimits, x: ca.SX, u: ca.SX | None, p: ca.SX
) -> tuple[ca.SX, ca.SX, ca.SX]:
    p_E, R_E, pts = ee_pose(params, x)
    R_ref = quat_to_rot(p[P["q_ref"]])
    S = R_ref.T @ R_E - R_E.T @ R_ref
    e_R = 0.5 * ca.vertcat(S[2, 1], S[0, 2], S[1, 0])
    R_B = quat_to_rot(x[IDX_Q])
    # Base tilt: the horizontal part of the body z axis. The paper's cost leaves it free, and
    # with 10 DoF for a 6-DoF EE task an unmodelled torque walked the base along that free
    # direction into the joint limits; a small weight anchors it.
    e_tilt = R_B[0:2, 2]
    res = [
        p_E - p[P["p_ref"]],
        e_R,
        x[IDX_V] - p[P["v_ref"]],
        x[IDX_W],
        x[IDX_TH] - p[P["theta_ref"]],
        e_tilt,
    ]
    if u is not None:
        res.append(u - p[P["u_ref"]])
    r = ca.vertcat(*res)
    floor = p[P["floor"]]
    p_B = x[IDX_P]
    elbow_B, wrist_B, ee_B = (R_B.T @ (pts[i] - p_B) for i in (0, 2, 3))
    rows = [
        pts[0][2] - floor - limits.floor_margin,
        pts[2][2] - floor - limits.floor_margin,
        p_E[2] - floor - limits.floor_margin,
        -elbow_B[2] - limits.elbow_clearance,
        ca.sumsqr(wrist_B) - limits.keepout_radius**2,
        ca.sumsqr(ee_B) - limits.keepout_radius**2,
    ]
    walls = p[P["walls"]]
    for k in range(N_WALLS):
        n, d = walls[4 * k : 4 * k + 3], walls[4 * k + 3]
        rows += [d - ca.dot(n, p_B), d - ca.dot(n, p_E)]
    h_state = ca.vertcat(*rows)
    return r, h_state, p_E


def bounds(params: VehicleParams, limits: MPCLimits) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of the rows of h."""
    r = params.rotors
    n_state = NG - NG_U
    lb = np.concatenate([np.full(6, r.thrust_min), np.zeros(n_state)])
    ub = np.concatenate([np.full(6, r.thrust_max), np.full(n_state, INF)])
    return lb, ub


def box_bounds(limits: MPCLimits) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of the state boxes IDX_BX; the floor row's lower bound is set per tick."""
    lo = np.array([-limits.v_max] * 3 + [-limits.w_max] * 3 + [0.0])
    hi = np.array([limits.v_max] * 3 + [limits.w_max] * 3 + [INF])
    return lo, hi


def build_functions(
    params: VehicleParams, limits: MPCLimits, N: int, dt: float
) -> tuple[ca.Function, ca.Function]:
    """fh_stage (mapped over N stages) and fh_term, with dense outputs for HPIPM."""
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    p = ca.SX.sym("p", NP)
    A_inv = np.linalg.inv(allocation_matrix(params.rotors))
    f = rk4(params, x, u, dt)
    r, h_state, p_E = residual_and_constraints(params, limits, x, u, p)
    W = p[P["W"]] * dt
    Jx, Ju = ca.jacobian(r, x), ca.jacobian(r, u)
    WJx, WJu = ca.diag(W) @ Jx, ca.diag(W) @ Ju
    h = ca.vertcat(ca.SX(A_inv) @ u[:6], h_state)
    d = ca.densify
    stage = ca.Function(
        "fh_stage1",
        [x, u, p],
        [
            d(f),
            d(ca.jacobian(f, x)),
            d(ca.jacobian(f, u)),
            d(Jx.T @ WJx),
            d(Ju.T @ WJx),
            d(Ju.T @ WJu),
            d(Jx.T @ (W * r)),
            d(Ju.T @ (W * r)),
            d(ca.jacobian(h, x)),
            d(ca.jacobian(h, u)),
            d(h),
            d(p_E),
        ],
    )
    mapped = stage.map("fh_stage", "serial", N, [], [])
    rN, hN, p_EN = residual_and_constraints(params, limits, x, None, p)
    WN = p[P["W"]][: rN.numel()]
    JxN = ca.jacobian(rN, x)
    term = ca.Function(
        "fh_term",
        [x, p],
        [d(JxN.T @ ca.diag(WN) @ JxN), d(JxN.T @ (WN * rN)), d(ca.jacobian(hN, x)), d(hN), d(p_EN)],
    )
    return mapped, term
