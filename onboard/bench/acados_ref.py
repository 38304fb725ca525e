"""acados' SQP-RTI on our OCP: the yardstick of ``flyinghand bench mpc --reference acados``.

The same problem as ``onboard/mpc`` (``ocp.residual_and_constraints`` and ``model.rk4``, built
from our own functions), generated with ``acados_template`` into C, solved by acados' SQP-RTI
with HPIPM on the same AVX2 BLASFEO our solver links. It is a benchmark reference only: it
runs in a process of its own (``python -m flyinghand.onboard.bench.acados_ref``) with the
acados wheel's vendored casadi 3.6.7 first on its path (``reference_env``), never in the
flight stack and never installed (that wheel would overwrite our casadi).

How the problem maps (the one-to-one reading of ``ocp.py`` / ``rti.c``):

- dynamics: ``DISCRETE``, our RK4 map itself, one step per stage;
- cost: ``NONLINEAR_LS`` on our residual (28 rows; 18 at the terminal) with W = diag(weights).
  acados multiplies stages 0..N-1 by dt, as our shim does, and not the terminal;
- hard: theta_cmd box (re-set every tick per stage to the servo-speed box around x0 / the
  guess, as ``rti.c`` clamps it), rotor thrust rows A^-1 tau in [thrust_min, thrust_max];
- soft: the 7 state boxes (stages 1..N), the 10 state rows (``idxsh``), penalties
  1/2 Z s^2 + z s with Z = z = 1e3 — acados scales stage slack penalties by dt too, so they
  are given as 1e3/dt (terminal 1e3);
- SQP_RTI, Gauss-Newton, no regularisation, HPIPM ``SPEED_ABS`` on the full OCP QP
  (``qp_solver_cond_N = N``: no condensing, as ours), mu0 1e3, tol_stat 1e-6, the same
  iteration cap, primal QP warm start; the guess shifted by one tick between solves, as the
  controller shifts ours.

Differences that remain (this acados is v0.2.x): no masks for one-sided bounds, so they stay as
±1e9 rows (the same row count, so the same cost per iteration; convergence is judged by the
caller from converged solves), and stage 0 carries the 10 soft state rows too (no
``con_h_expr_0``; constant given x0). Its HPIPM is older than casadi's, which ours uses.

Protocol (``child.py``: one JSON line each way, on the socket fd given as argv[1]):
``{"op": "load", "path": NPZ}`` the recorded problems; ``{"op": "solve", "k": K}`` tick K
timed around ``solve()`` alone; ``{"op": "converge", "k": K, "rtis": R, "iters": I, "guess":
NPZ}``; ``{"op": "finish", "path": NPZ}`` writes its solutions and exits.
"""

from __future__ import annotations

import hashlib
import json
import os
import sys
import time
from pathlib import Path

import numpy as np
from flyinghand.onboard.bench.child import answer, serve_socket
from flyinghand.onboard.mpc.build import ACADOS_VERSION, acados_prefix, cache_root
from flyinghand.shared.extras import MissingExtra

REFERENCE_NAME = f"acados {ACADOS_VERSION} SQP_RTI + HPIPM (its own), AVX2 BLASFEO"


class ReferenceUnavailable(MissingExtra):
    """The acados wheel is not in the cache (``python -m flyinghand.onboard.mpc.build
    --fetch`` puts it there): a missing optional part, as the CLI reports one."""


def reference_env() -> dict[str, str]:
    """The child's environment: the wheel's casadi and acados_template first, its libraries."""
    prefix = acados_prefix()
    wheel = prefix.parents[1]
    if not (prefix / "lib" / "libacados.so").exists():
        raise ReferenceUnavailable(
            f"acados is not at {prefix}: run `python3 -m flyinghand.onboard.mpc.build --fetch`"
        )
    env = dict(os.environ)
    path = [str(wheel), str(wheel / "acados"), env.get("PYTHONPATH", "")]
    env["PYTHONPATH"] = os.pathsep.join(p for p in path if p)
    env["LD_LIBRARY_PATH"] = os.pathsep.join(
        p for p in (str(prefix / "lib"), env.get("LD_LIBRARY_PATH", "")) if p
    )
    env["ACADOS_SOURCE_DIR"] = str(prefix)
    # Without it the generator looks for its layout file under install/interfaces/.
    env["ACADOS_PYTHON_INTERFACE_PATH"] = str(wheel / "acados" / "acados_template")
    return env


# --- the child ------------------------------------------------------------------------------


def _build(iter_max: int):  # -> (AcadosOcpSolver, build s): its types exist in the child only
    """Generate and compile the solver once per model (cached), and load it."""
    import casadi as ca
    from acados_template import AcadosOcp, AcadosOcpSolver
    from flyinghand.onboard.mpc import model, ocp
    from flyinghand.onboard.mpc.config import MPCConfig
    from flyinghand.shared.rotors import allocation_matrix
    from flyinghand.shared.vehicle import load_vehicle_params

    cfg, params = MPCConfig(), load_vehicle_params()
    key = hashlib.sha256()
    for part in (repr(params), repr(cfg), ca.__version__, ACADOS_VERSION):
        key.update(part.encode())
    for src in (model.__file__, ocp.__file__, __file__):
        key.update(Path(src).read_bytes())
    where = cache_root() / "acados-ref" / key.hexdigest()[:16]
    json_file = where / "fh_ref.json"
    if (where / "built").exists():
        return AcadosOcpSolver(None, json_file=str(json_file), build=False, generate=False), 0.0
    t0 = time.perf_counter()
    where.mkdir(parents=True, exist_ok=True)
    N, dt, lim = cfg.N, cfg.dt, cfg.limits
    x, u, p = ca.SX.sym("x", model.NX), ca.SX.sym("u", model.NU), ca.SX.sym("p", ocp.NP)
    r, h_state, _ = ocp.residual_and_constraints(params, lim, x, u, p)
    r_N, h_N, _ = ocp.residual_and_constraints(params, lim, x, None, p)
    A_inv = np.linalg.inv(allocation_matrix(params.rotors))
    o = AcadosOcp()
    m = o.model
    m.name, m.x, m.u, m.p = "fh_ref", x, u, p
    m.disc_dyn_expr = model.rk4(params, x, u, dt)
    m.cost_y_expr_0 = m.cost_y_expr = r
    m.cost_y_expr_e = r_N
    m.con_h_expr = ca.vertcat(ca.SX(A_inv) @ u[:6], h_state)
    m.con_h_expr_e = h_N
    o.parameter_values = np.zeros(ocp.NP)
    o.dims.N = N
    W = cfg.weights.vector(params)
    c = o.cost
    c.cost_type_0 = c.cost_type = c.cost_type_e = "NONLINEAR_LS"
    c.W_0 = c.W = np.diag(W)
    c.W_e = np.diag(W[: r_N.numel()])
    c.yref_0 = c.yref = np.zeros(ocp.NR)
    c.yref_e = np.zeros(r_N.numel())
    k = o.constraints
    k.x0 = np.zeros(model.NX)
    k.idxbu = np.arange(6, model.NU)  # theta_cmd: u = [f_B, tau_B, theta_cmd]
    k.lbu, k.ubu = np.array(params.arm.theta_min, float), np.array(params.arm.theta_max, float)
    lo, hi = ocp.box_bounds(lim)
    lo[-1] = cfg.floor_z + params.base.gear_height
    nbx = len(ocp.IDX_BX)
    k.idxbx = k.idxbx_e = np.array(ocp.IDX_BX)
    k.lbx = k.lbx_e = lo
    k.ubx = k.ubx_e = hi
    k.idxsbx = k.idxsbx_e = np.arange(nbx)
    lh, uh = ocp.bounds(params, lim)
    k.lh, k.uh, k.idxsh = lh, uh, np.arange(ocp.NG_U, ocp.NG)
    k.lh_e, k.uh_e, k.idxsh_e = lh[ocp.NG_U :], uh[ocp.NG_U :], np.arange(ocp.NG_N)
    ns = nbx + ocp.NG_N
    c.Zl = c.Zu = c.zl = c.zu = np.full(ns, 1e3 / dt)
    c.Zl_e = c.Zu_e = c.zl_e = c.zu_e = np.full(ns, 1e3)
    s = o.solver_options
    s.tf = N * dt
    s.integrator_type = "DISCRETE"
    s.nlp_solver_type = "SQP_RTI"
    s.hessian_approx = "GAUSS_NEWTON"
    s.regularize_method = "NO_REGULARIZE"
    s.qp_solver = "PARTIAL_CONDENSING_HPIPM"
    s.qp_solver_cond_N = N
    s.hpipm_mode = "SPEED_ABS"
    s.qp_solver_iter_max = iter_max
    s.qp_solver_tol_stat = 1e-6
    s.qp_solver_warm_start = 1
    s.print_level = 0
    s.ext_fun_compile_flags = "-O2"
    o.code_export_directory = str(where / "c_generated_code")
    cwd = os.getcwd()
    os.chdir(where)  # the generator and make write beside the json
    try:
        AcadosOcpSolver.generate(o, json_file=str(json_file))
        AcadosOcpSolver.build(o.code_export_directory, with_cython=False, verbose=False)
    finally:
        os.chdir(cwd)
    (where / "built").write_text(REFERENCE_NAME)
    solver = AcadosOcpSolver(o, json_file=str(json_file), build=False, generate=False)
    return solver, time.perf_counter() - t0


class Reference:
    """The child's side: recorded problems in, acados' solutions and times out."""

    def __init__(self, iter_max: int, elapsed: float) -> None:
        import ctypes

        import casadi as ca
        from flyinghand.onboard.mpc import model
        from flyinghand.onboard.mpc.config import MPCConfig
        from flyinghand.onboard.mpc.ocp import box_bounds
        from flyinghand.onboard.mpc.solver import shift_plan
        from flyinghand.shared.vehicle import load_vehicle_params

        cfg = MPCConfig()
        self._shift_plan = shift_plan
        self.solver, self.build_s = _build(cfg.iter_max)  # the cap: set below
        params = load_vehicle_params()
        self.N, self.dt = cfg.N, cfg.dt
        self._box_lo = box_bounds(cfg.limits)[0]
        """The state boxes' lower bounds; the floor row's is set per tick (``_lbx``)."""
        self.elapsed = elapsed
        """Time between recorded ticks (s): the guess is shifted by it, as the controller's."""
        xs = ca.SX.sym("x", model.NX)
        self._ee = ca.Function("ee", [xs], [model.ee_pose(params, xs)[0]]).map(self.N + 1)
        self._step = np.array(params.arm.servo_max_speed) * np.array(params.arm.servo_time_constant)
        self._th_lo = np.array(params.arm.theta_min, float)
        self._th_hi = np.array(params.arm.theta_max, float)
        self._gear = params.base.gear_height
        self._th = model.IDX_TH
        s = self.solver
        s.options_set("qp_mu0", cfg.mu0)
        s.options_set("warm_start_first_qp", 1)
        self._opts_set = s.shared_lib.ocp_nlp_solver_opts_set
        self._opts_set.argtypes = [ctypes.c_void_p] * 4
        self._ctypes = ctypes
        self.iter_max = iter_max
        self.set_iter_max(iter_max)
        self._floor = [float("nan")] * (self.N + 1)

    def set_iter_max(self, n: int) -> None:
        # Not reachable through options_set in this acados version: its C setter directly.
        v = self._ctypes.c_int(n)
        s = self.solver
        self._opts_set(s.nlp_config, s.nlp_opts, b"qp_iter_max", self._ctypes.byref(v))

    def load(self, path: str) -> None:
        d = np.load(path)
        self.x0, self.P = d["x0"], d["P"]
        self.floor_idx = int(d["floor_idx"])
        self.X = d["x_guess"].copy()
        self.U = d["u_guess"].copy()
        T = len(self.x0)
        self.u0 = np.full((T, self.U.shape[1]), np.nan)
        self.ee = np.full((T, self.N + 1, 3), np.nan)
        self.status = np.zeros(T, int)
        self.iters = np.zeros(T, int)
        self.ms = np.zeros(T)
        self.internal_ms = np.zeros(T)
        """acados' own timer of the same call (the wrapper's overhead: ms - internal_ms)."""

    def _pose(self, k: int, X: np.ndarray, U: np.ndarray) -> None:
        """The problem of tick k with guess (X, U), everything but the solve."""
        s, N, x0, P = self.solver, self.N, self.x0[k], self.P[k]
        for i in range(N + 1):
            s.set(i, "p", P[i])
            s.set(i, "x", X[i])
            if i < N:
                s.set(i, "u", U[i])
            floor = float(P[i, self.floor_idx])
            if i > 0 and floor != self._floor[i]:  # the floor box's lower bound, when it moves
                s.constraints_set(i, "lbx", self._lbx(floor))
                self._floor[i] = floor
        s.constraints_set(0, "lbx", x0)
        s.constraints_set(0, "ubx", x0)
        for i in range(N):  # the servo-speed box around x0 / the guess, as rti.c clamps it
            lo, hi = self._theta_box((x0 if i == 0 else X[i])[self._th])
            s.constraints_set(i, "lbu", lo)
            s.constraints_set(i, "ubu", hi)

    def _theta_box(self, th: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        lo, hi = self._th_lo, self._th_hi
        a, b = th - self._step, th + self._step
        lo = np.where(a > lo, np.minimum(a, hi), lo)
        hi = np.where(b < hi, np.maximum(b, lo), hi)
        return lo, hi

    def _lbx(self, floor: float) -> np.ndarray:
        lo = self._box_lo.copy()
        lo[-1] = floor + self._gear
        return lo

    def _read(self) -> tuple[np.ndarray, np.ndarray]:
        s, N = self.solver, self.N
        X = np.array([s.get(i, "x") for i in range(N + 1)])
        U = np.array([s.get(i, "u") for i in range(N)])
        return X, U

    def solve(self, k: int) -> dict:
        self._pose(k, self.X, self.U)
        t = time.perf_counter()
        status = self.solver.solve()
        ms = (time.perf_counter() - t) * 1e3
        self.internal_ms[k] = 1e3 * float(np.ravel(self.solver.get_stats("time_tot"))[0])
        X, U = self._read()
        ok = status in (0, 2) and np.all(np.isfinite(U))
        iters = int(np.sum(self.solver.get_stats("qp_iter")))
        self.ms[k], self.status[k], self.iters[k] = ms, status, iters
        if ok:
            self.u0[k] = U[0]
            self.ee[k] = np.array(self._ee(X.T)).T
            self.X, self.U = X, U
        self._shift_plan(self.X, self.U, self.elapsed, self.dt)  # the controller's, as ours
        return {
            "ms": ms,
            "internal_ms": self.internal_ms[k],
            "status": int(status),
            "iters": iters,
            "ok": bool(ok),
        }

    def converge(self, k: int, rtis: int, iters: int, guess: str) -> dict:
        """``rtis`` RTIs at tick k's x0 from the given guess, ``iters`` QP iterations each:
        the NLP's solution, to compare with ours (the 3-iteration ones are not converged)."""
        g = np.load(guess)
        X, U = g["X"].copy(), g["U"].copy()
        self.set_iter_max(iters)
        for _ in range(rtis):
            self._pose(k, X, U)
            status = self.solver.solve()
            X, U = self._read()
        self.set_iter_max(self.iter_max)
        ee = np.array(self._ee(X.T)).T
        return {"status": int(status), "u0": U[0].tolist(), "ee": ee.tolist()}


def main() -> None:
    ctl, requests = serve_socket(int(sys.argv[1]))
    ref = Reference(int(sys.argv[2]), float(sys.argv[3]))
    answer(ctl, {"build_s": ref.build_s, "name": REFERENCE_NAME})  # the greeting: built
    for line in requests:
        req = json.loads(line)
        op = req["op"]
        if op == "load":
            ref.load(req["path"])
            reply: object = {"ok": True}
        elif op == "solve":
            reply = ref.solve(req["k"])
        elif op == "converge":
            reply = ref.converge(req["k"], req["rtis"], req["iters"], req["guess"])
        elif op == "finish":
            np.savez(req["path"], u0=ref.u0, ee=ref.ee, ms=ref.ms, status=ref.status,
                     iters=ref.iters)  # fmt: skip
            reply = {"ok": True}
        else:
            reply = {"error": f"unknown op {op!r}"}
        answer(ctl, reply)
        if op == "finish":
            return


if __name__ == "__main__":
    main()
