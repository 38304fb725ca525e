"""``flyinghand bench mpc``: per-tick MPC time over closed-loop flight, split into
linearisation and QP, on one core; with ``--reference acados``, ours and acados' SQP-RTI
(``acados_ref.py``) on the same recorded problems, tick by tick on that core.

The reference run: a closed-loop flight with our MPC records every solve's problem (x0, the
per-stage parameters: references, weights, floor, walls) and the first guess. Both solvers
then replay that sequence from the same guess, each warm-started from its own previous
solution shifted as the controller shifts it, and each timed around its one solver call
(ours ``RTISolver.step``, theirs ``AcadosOcpSolver.solve``: linearisation, QP, step). Ticks
alternate which solver goes first, so neither always finds the caches the other left.
Setting a problem up is outside both timings (for acados that is ~700 Python calls per tick).

Same problem? The operational solves (3 QP iterations each) are not converged, so they differ
by as much as two unconverged interior-point iterates do. The check that they pose the same
problem: at a few recorded ticks, both run 15 RTIs at that x0 with up to 100 QP iterations,
from the same guess, which converges to the NLP's solution; those first inputs and EE
trajectories must agree (``converged_*`` figures).
"""

from __future__ import annotations

import argparse
import gc
import os
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np
from flyinghand.onboard.bench.child import ChildProcess
from flyinghand.onboard.bench.flight import TRAJECTORIES, Flight, fly
from flyinghand.onboard.mpc.config import MPCConfig
from flyinghand.onboard.mpc.ocp import P
from flyinghand.onboard.mpc.solver import RTISolver, shift_plan
from flyinghand.shared.benchreport import percentiles, report
from flyinghand.shared.messages import solve_accepted
from flyinghand.shared.vehicle import VehicleParams, load_vehicle_params

CONVERGE_RTIS = 15
CONVERGE_QP_ITERS = 100
CONVERGE_CHECKS = 5
ACCURATE_QP_ITERS = 5
"""acados' QP iterations for an answer as good as ours at 3: this acados' SQP-RTI cold-starts
each QP (its ``qp_warm_start`` is ignored there: 0, 1 and 2 gave the same iterates), and at 3
iterations its first force was ~100 N for a 68 N hover, ~33 N from the converged solution
(ours at 3: < 0.5 N); from 5 iterations on it is the converged one to 0.01 N."""


def _one_core() -> int | None:
    if not hasattr(os, "sched_setaffinity"):
        return None
    core = sorted(os.sched_getaffinity(0))[0]
    os.sched_setaffinity(0, {core})  # children inherit it: the reference runs on it too
    return core


def run_bench_mpc(args: argparse.Namespace) -> int:
    _one_core()
    params = load_vehicle_params()
    if getattr(args, "reference", None) == "acados":
        return _against_acados(args, params)
    ticks: list[float] = []
    lin: list[float] = []
    qp: list[float] = []
    iters: list[int] = []
    statuses: list[str] = []

    def record(rec) -> None:
        out = rec.output
        if out is not None:
            ticks.append(out.lin_ms + out.qp_ms)
            lin.append(out.lin_ms)
            qp.append(out.qp_ms)
            iters.append(out.iterations)
            statuses.append(out.status)

    gc.collect()
    gc.freeze()  # the collector's pauses are not the solver's (seen: 60-400 ms spikes)
    flight = _flight(params, args, on_tick=record)
    figures = {
        "ticks": len(ticks),
        **percentiles(ticks, "solve", "ms"),
        **percentiles(lin, "linearisation", "ms"),
        **percentiles(qp, "qp", "ms"),
        "qp_iterations_mean": float(np.mean(iters)),
        "fallbacks": sum(not solve_accepted(s) for s in statuses),
        "ee_rmse_cm": flight.rmse * 100,
    }
    report("mpc", figures, args.json)
    return 0


def _flight(params: VehicleParams, args: argparse.Namespace, **hooks: Any) -> Flight:
    """The bench's closed-loop flight: the MPC stack on ``args``' trajectory, ticks and seed."""
    seconds = args.ticks * params.rates.control_period_s
    trajectory = TRAJECTORIES[args.trajectory]
    return fly(params, "mpc", trajectory, seconds=seconds, seed=args.seed, **hooks)


def record_problems(params: VehicleParams, args: argparse.Namespace, path: Path) -> float:
    """Fly closed loop with our MPC; every solve's problem and the first guess go to ``path``.
    Returns the time between ticks (s)."""
    x0s: list[np.ndarray] = []
    Ps: list[np.ndarray] = []
    guess: dict[str, np.ndarray] = {}

    def on_start(service) -> None:
        mpc = getattr(service.controller, "inner", service.controller)
        solver = mpc.solver
        step = solver.step

        def recording_step(x0: np.ndarray):
            if not guess:
                guess.update(x_guess=solver.xbar.copy(), u_guess=solver.ubar.copy())
            x0s.append(np.array(x0, float))
            Ps.append(solver.params.copy())
            return step(x0)

        solver.step = recording_step

    flight = _flight(params, args, on_start=on_start)
    if flight.crashed or not x0s:
        raise RuntimeError("the recording flight crashed or never solved: no problems to replay")
    np.savez(path, x0=np.array(x0s), P=np.array(Ps), floor_idx=P["floor"].start, **guess)
    return params.rates.control_period_s


class AcadosChild(ChildProcess):
    """The reference solver's process (``acados_ref.py``), on this process's core."""

    def __init__(self, iter_max: int, elapsed: float) -> None:
        from flyinghand.onboard.bench.acados_ref import reference_env

        module, args = "flyinghand.onboard.bench.acados_ref", (str(iter_max), repr(elapsed))
        super().__init__(module, args, what="the acados reference", env=reference_env())
        self.hello = self.read()  # sent once it is built (or loaded from the cache)


def _ours(params: VehicleParams, cfg: MPCConfig) -> RTISolver:
    return RTISolver(params, cfg.limits, N=cfg.N, dt=cfg.dt, iter_max=cfg.iter_max, mu0=cfg.mu0)


def _against_acados(args: argparse.Namespace, params: VehicleParams) -> int:
    from flyinghand.onboard.bench.acados_ref import reference_env

    reference_env()  # before the flight: a missing acados is said at once
    cfg = MPCConfig()
    work = Path(tempfile.mkdtemp(prefix="fh-bench-mpc-"))
    t0 = time.perf_counter()
    elapsed = record_problems(params, args, work / "problems.npz")
    record_s = time.perf_counter() - t0
    d = np.load(work / "problems.npz")
    x0s, Ps = d["x0"], d["P"]
    T = len(x0s)
    # acados at our iteration cap, and at the cap its answer needs (ACCURATE_QP_ITERS).
    caps = {"acados": cfg.iter_max, f"acados_{ACCURATE_QP_ITERS}it": ACCURATE_QP_ITERS}
    children: dict[str, AcadosChild] = {}
    try:
        for name, cap in caps.items():
            children[name] = AcadosChild(cap, elapsed)
            children[name].call({"op": "load", "path": str(work / "problems.npz")})
        ours = _ours(params, cfg)
        ours.xbar[:] = d["x_guess"]
        ours.ubar[:] = d["u_guess"]
        checks = set(np.linspace(T // 10, T - 1, CONVERGE_CHECKS).astype(int).tolist())
        guesses: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        names = ["ours", *caps]
        ms = {n: np.zeros(T) for n in names}
        iters = {n: np.zeros(T) for n in names}
        internal = {n: np.zeros(T) for n in caps}
        refused = dict.fromkeys(names, 0)
        u0 = np.full((T, ours.ubar.shape[1]), np.nan)
        ee = np.full((T, cfg.N + 1, 3), np.nan)

        def ours_tick(k: int) -> None:
            ours.params[:] = Ps[k]
            xb, ub = ours.xbar.copy(), ours.ubar.copy()
            t = time.perf_counter()
            r = ours.step(x0s[k])
            ms["ours"][k] = (time.perf_counter() - t) * 1e3
            iters["ours"][k] = r.iterations
            if r.ok and np.all(np.isfinite(ours.ubar)):
                u0[k], ee[k] = ours.ubar[0], ours.ee_pred
            else:  # as the controller: never keep a failed solve, fly the previous plan
                refused["ours"] += 1
                ours.xbar[:], ours.ubar[:] = xb, ub
            shift_plan(ours.xbar, ours.ubar, elapsed, cfg.dt)

        def reference_tick(name: str, k: int) -> None:
            r = children[name].call({"op": "solve", "k": k})
            ms[name][k], iters[name][k] = r["ms"], r["iters"]
            internal[name][k] = r["internal_ms"]
            refused[name] += not r["ok"]

        order = [ours_tick] + [(lambda k, n=n: reference_tick(n, k)) for n in caps]
        gc.collect()
        gc.freeze()
        gc.disable()  # no collector pause inside any timing
        t1 = time.perf_counter()
        for k in range(T):
            if k in checks:
                guesses[k] = (ours.xbar.copy(), ours.ubar.copy())
            for i in range(len(order)):  # each tick another solver goes first
                order[(k + i) % len(order)](k)
        replay_s = time.perf_counter() - t1
        gc.enable()
        converged = _converged(params, cfg, children["acados"], x0s, Ps, guesses, work)
        theirs = {}
        for name, child in children.items():
            child.call({"op": "finish", "path": str(work / f"{name}.npz")})
            theirs[name] = np.load(work / f"{name}.npz")
    finally:
        for child in children.values():
            child.close()
    hello = children["acados"].hello
    figures: dict[str, float | int | str] = {
        "ticks": T,
        "trajectory": args.trajectory,
        "reference": hello["name"],
    }
    for name in names:
        figures |= percentiles(ms[name], f"{name}_solve", "ms")
        figures[f"{name}_qp_iterations_mean"] = float(np.mean(iters[name]))
        figures[f"{name}_fallbacks"] = int(refused[name])
    for name in caps:
        # What acados' own timer says of the same calls: the Python wrapper adds no more.
        figures[f"{name}_internal_ms_p50"] = float(np.median(internal[name]))
    for name in caps:
        tag = "" if name == "acados" else f"{name.removeprefix('acados')}"
        for q in ("p50", "p99", "max"):
            figures[f"ratio{tag}_{q}"] = (
                figures[f"ours_solve_ms_{q}"] / figures[f"{name}_solve_ms_{q}"]
            )
    figures |= _agreement(u0, ee, theirs, converged)
    figures |= {
        "record_flight_s": record_s,
        "acados_build_s": hello["build_s"],
        "replay_s": replay_s,
    }
    report("mpc", figures, args.json)
    return 0


def _converged(
    params: VehicleParams,
    cfg: MPCConfig,
    child: AcadosChild,
    x0s: np.ndarray,
    Ps: np.ndarray,
    guesses: dict[int, tuple[np.ndarray, np.ndarray]],
    work: Path,
) -> list[tuple[int, np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """(tick, our u0, their u0, our EE plan, their EE plan) per check, both RTIs run to the
    NLP's solution from the same guess."""
    out = []
    solver = _ours(params, cfg)
    solver.set("iter_max", CONVERGE_QP_ITERS)
    for k, (xb, ub) in sorted(guesses.items()):
        np.savez(work / f"guess{k}.npz", X=xb, U=ub)
        solver.xbar[:], solver.ubar[:] = xb, ub
        solver.params[:] = Ps[k]
        for _ in range(CONVERGE_RTIS):
            solver.step(x0s[k])
        guess = str(work / f"guess{k}.npz")
        theirs = child.call(
            {
                "op": "converge",
                "k": k,
                "rtis": CONVERGE_RTIS,
                "iters": CONVERGE_QP_ITERS,
                "guess": guess,
            }
        )
        u0, ee = np.array(theirs["u0"]), np.array(theirs["ee"])
        out.append((k, solver.ubar[0].copy(), u0, solver.ee_pred.copy(), ee))
    return out


def _agreement(u0, ee, theirs, converged) -> dict[str, float | int]:
    """Same problem? The converged solutions' differences; then how far each solver's
    operational first force is from the converged one at those ticks, and how far the
    operational solutions are apart over the whole replay."""
    du = [np.abs(a - b) for _, a, b, _, _ in converged]
    dee = [np.linalg.norm(a - b, axis=1).max() for _, _, _, a, b in converged]
    f: dict[str, float | int] = {
        "converged_checks": len(converged),
        "converged_u0_force_diff_n_max": max(float(d[:3].max()) for d in du),
        "converged_u0_theta_diff_rad_max": max(float(d[6:].max()) for d in du),
        "converged_ee_plan_diff_mm_max": 1e3 * float(max(dee)),
    }
    answers = {"ours": u0} | {name: t["u0"] for name, t in theirs.items()}
    for name, got in answers.items():
        err = [float(np.abs(got[k][:3] - a[:3]).max()) for k, a, _, _, _ in converged]
        f[f"{name}_u0_force_to_converged_n_max"] = max(err)
    for name, t in theirs.items():
        both = np.isfinite(u0).all(axis=1) & np.isfinite(t["u0"]).all(axis=1)
        du = np.abs(u0[both] - t["u0"][both])[:, :3].max(axis=1)
        dee = np.linalg.norm(ee[both] - t["ee"][both], axis=2).max(axis=1)
        f[f"{name}_vs_ours_u0_force_diff_n_p99"] = float(np.percentile(du, 99))
        f[f"{name}_vs_ours_ee_plan_diff_mm_p99"] = 1e3 * float(np.percentile(dee, 99))
    return f
