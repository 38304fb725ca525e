"""The whole-body MPC: model against the twin and the shared FK, QP against a dense reference,
constraints in closed loop, and the failure fallback."""

import casadi as ca
import numpy as np
from flyinghand.onboard.clock import LockstepClock
from flyinghand.onboard.controller import Reference
from flyinghand.onboard.estimator import estimate_state
from flyinghand.onboard.mpc import model
from flyinghand.onboard.mpc.config import MPCConfig, MPCLimits
from flyinghand.onboard.mpc.controller import MPCController
from flyinghand.onboard.mpc.ocp import build_functions
from flyinghand.onboard.twin.disturbances import DisturbanceConfig
from flyinghand.onboard.twin.twin import TwinBackend, TwinConfig
from flyinghand.shared.kinematics import arm_mass_moment, ee_pose_world
from flyinghand.shared.rotations import quat_to_matrix
from flyinghand.shared.rotors import allocation_matrix


def _hover_twin(params, disturbances=None):
    clock = LockstepClock(0.01)
    twin = TwinBackend(
        params,
        clock,
        TwinConfig(
            start="hover",
            cameras=False,
            disturbances=DisturbanceConfig.none() if disturbances is None else disturbances,
        ),
    )
    twin.connect()
    return twin, clock


def test_casadi_fk_and_mass_moment_match_the_shared_model(params):
    x = ca.SX.sym("x", model.NX)
    p_E, R_E, _ = model.ee_pose(params, x)
    fk = ca.Function("fk", [x], [p_E, R_E, model.arm_mass_moment(params, x[13:17])])
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        theta = rng.uniform(params.arm.theta_min, params.arm.theta_max)
        xv = np.concatenate([rng.uniform(-2, 2, 3), q, np.zeros(6), theta])
        T = ee_pose_world(params.arm, xv[:3], quat_to_matrix(q), theta)
        p, R, c = (np.array(v) for v in fk(xv))
        assert np.abs(p.ravel() - T[:3, 3]).max() < 1e-12
        assert np.abs(R - T[:3, :3]).max() < 1e-12
        assert np.abs(c.ravel() - arm_mass_moment(params.arm, theta)).max() < 1e-12


def _one_step(params, du: np.ndarray):
    """After a second of closed-loop hover (servos loaded, rotors trimmed), add ``du`` to the
    delivered wrench for one 25 ms stage; return (model, twin) changes of [v, omega]."""
    from flyinghand.onboard.allocation import Allocator
    from flyinghand.onboard.backend import Actuation

    twin, clock = _hover_twin(params)
    mpc = MPCController(params)
    alloc = Allocator(params.rotors)
    ref = Reference(twin.plant.ee_pos, np.eye(3), np.array(params.arm.theta_default))
    for _ in range(100):
        est = estimate_state(params, twin.read())
        out = mpc.compute(est, ref, 0.01)
        a = alloc.allocate(out.wrench)
        twin.write(Actuation(True, a.thrusts, a.wrench, out.theta_cmd))
        clock.wait_next_tick()
    est = estimate_state(params, twin.read())
    x0 = mpc.state_vector(est)
    A = allocation_matrix(params.rotors)
    u = np.concatenate([A @ twin.plant.data.act[:6] + du, out.theta_cmd])  # as applied now
    thrusts = np.linalg.solve(A, u[:6])
    twin.plant.command(armed=True, rotor_thrusts=thrusts, theta_cmd=u[6:], gripper=0.0)
    twin.plant.settle_rotors(thrusts)  # rotor lag is not part of the MPC model either
    t0, v0 = twin.plant.time, np.concatenate([twin.plant.base_lin_vel, twin.plant.base_ang_vel])
    twin.advance_to(clock.now() + 0.025)
    dt = twin.plant.time - t0
    xs, us = ca.SX.sym("x", model.NX), ca.SX.sym("u", model.NU)
    x1 = np.array(ca.Function("f", [xs, us], [model.rk4(params, xs, us, dt)])(x0, u)).ravel()
    v1 = np.concatenate([twin.plant.base_lin_vel, twin.plant.base_ang_vel])
    return x1[7:13] - x0[7:13], v1 - v0


def test_one_step_prediction_matches_the_twin(params):
    """The model leaves the arm's inertia and reaction out on purpose (L1's job), so a force
    step must match closely and a torque step in sign and rough size only."""
    dm, dt = _one_step(params, np.array([2.0, 0, 0, 0, 0, 0]))  # +7 mm/s in 25 ms
    assert np.abs(dm[:2] - dt[:2]).max() < 0.1 * abs(dm[0])
    # The force acts above the arm-laden centre of mass: the real vehicle also pitches and its
    # origin moves vertically, which the rigid-base model cannot show.
    assert abs(dm[2] - dt[2]) < 0.5 * abs(dm[0])
    dm, dt = _one_step(params, np.array([0, 0, 0, 0, 0.3, 0]))  # +34 mrad/s in 25 ms
    assert np.sign(dt[4]) == np.sign(dm[4])
    assert abs(dm[4] - dt[4]) < 0.6 * abs(dm[4])


def test_qp_matches_a_dense_kkt_solution(params):
    """With no constraint active, HPIPM's step equals the equality-constrained QP's."""
    twin, _ = _hover_twin(params)
    est = estimate_state(params, twin.read())
    mpc = MPCController(params, MPCConfig(iter_max=100))
    for field in ("tol_stat", "tol_eq", "tol_ineq", "tol_comp"):
        mpc.solver.set(field, 1e-12)  # converge far below the comparison's tolerance
    mpc.reset(est)
    ref = Reference(
        est.ee_pos + np.array([0.1, 0.0, 0.05]), np.eye(3), np.array(params.arm.theta_default)
    )
    mpc._set_params(est, ref, 0.0)
    s = mpc.solver
    N, nx, nu = s.N, model.NX, model.NU
    xbar, ubar, prm = s.xbar.copy(), s.ubar.copy(), s.params.copy()
    x0 = mpc.state_vector(est) + np.r_[0.01, np.zeros(nx - 1)]
    assert s.step(x0).ok
    stage, term = build_functions(params, MPCLimits(), N, 0.025)
    f, A, B, Q, S, R, q, r = (np.array(o) for o in stage(xbar[:N].T, ubar.T, prm[:N].T)[:8])
    QN, qN = (np.array(o) for o in term(xbar[N], prm[N])[:2])
    nz = N * nu + N * nx
    H, g = np.zeros((nz, nz)), np.zeros(nz)
    E, e = np.zeros((N * nx, nz)), np.zeros(N * nx)

    def ui(k):
        return slice(k * nu, (k + 1) * nu)

    def xi(k):
        return slice(N * nu + (k - 1) * nx, N * nu + k * nx)

    dx0 = x0 - xbar[0]
    for k in range(N):
        Ak, Bk = A[:, k * nx : (k + 1) * nx], B[:, k * nu : (k + 1) * nu]
        Sk = S[:, k * nx : (k + 1) * nx]
        H[ui(k), ui(k)] += R[:, k * nu : (k + 1) * nu]
        g[ui(k)] += r[:, k] + (Sk @ dx0 if k == 0 else 0.0)
        if k > 0:
            H[xi(k), xi(k)] += Q[:, k * nx : (k + 1) * nx]
            g[xi(k)] += q[:, k]
            H[ui(k), xi(k)] += Sk
            H[xi(k), ui(k)] += Sk.T
            E[k * nx : (k + 1) * nx, xi(k)] = -Ak
        E[k * nx : (k + 1) * nx, xi(k + 1)] = np.eye(nx)
        E[k * nx : (k + 1) * nx, ui(k)] = -Bk
        e[k * nx : (k + 1) * nx] = f[:, k] - xbar[k + 1] + (Ak @ dx0 if k == 0 else 0.0)
    H[xi(N), xi(N)] += QN
    g[xi(N)] += qN.ravel()
    K = np.block([[H, E.T], [E, np.zeros((N * nx, N * nx))]])
    sol = np.linalg.solve(K, np.r_[-g, e])
    assert np.abs((s.ubar - ubar) - sol[: N * nu].reshape(N, nu)).max() < 1e-6


def test_constraints_hold_on_a_target_below_the_floor(params):
    """A reference on the floor with the arm asked past its limits: the EE and base stay above
    the floor and every joint command stays within its limits."""
    twin, clock = _hover_twin(params)
    from flyinghand.onboard.allocation import Allocator
    from flyinghand.onboard.backend import Actuation

    mpc = MPCController(params)
    alloc = Allocator(params.rotors)
    lo, hi = np.array(params.arm.theta_min), np.array(params.arm.theta_max)
    ref = Reference(np.array([0.3, 0.0, -0.05]), np.eye(3), np.array([-3.0, 3.0, 0.0, 0.0]))
    min_ee_z = min_base = np.inf
    for _ in range(400):
        est = estimate_state(params, twin.read())
        out = mpc.compute(est, ref, 0.01)
        assert np.all(out.theta_cmd >= lo - 1e-9) and np.all(out.theta_cmd <= hi + 1e-9)
        a = alloc.allocate(out.wrench)
        twin.write(Actuation(True, a.thrusts, a.wrench, out.theta_cmd))
        clock.wait_next_tick()
        min_ee_z = min(min_ee_z, twin.plant.ee_pos[2])
        min_base = min(min_base, twin.plant.base_pos[2] - params.base.gear_height)
    assert not twin.crashed()
    assert min_ee_z > 0.0
    assert min_base > -0.01


def test_a_failed_solve_falls_back_to_the_previous_plan(params):
    twin, _ = _hover_twin(params)
    est = estimate_state(params, twin.read())
    mpc = MPCController(params)
    ref = Reference(est.ee_pos, est.ee_R, np.array(params.arm.theta_default))
    good = mpc.compute(est, ref, 0.01)
    assert good.status in ("ok", "max_iter")
    planned = mpc.solver.ubar[0].copy()
    broken = type(est)(**{**est.__dict__, "base_lin_vel": np.array([np.nan, 0.0, 0.0])})
    out = mpc.compute(broken, ref, 0.01)
    assert out.status.startswith("fallback")
    assert np.all(np.isfinite(out.wrench)) and np.all(np.isfinite(out.theta_cmd))
    assert np.allclose(np.concatenate([out.wrench, out.theta_cmd]), planned)
    assert np.all(np.isfinite(mpc.solver.ubar))
