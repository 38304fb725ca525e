"""``flyinghand bench mpc``: per-tick MPC time over closed-loop flight, split into
linearisation and QP, on one core."""

from __future__ import annotations

import argparse
import gc
import os

import numpy as np
from flyinghand.onboard.bench.flight import TRAJECTORIES, fly
from flyinghand.shared.benchreport import percentiles, report
from flyinghand.shared.messages import solve_accepted
from flyinghand.shared.vehicle import load_vehicle_params

ACADOS_MEDIAN_MS = 1.11
ACADOS_P99_MS = 1.70


def run_bench_mpc(args: argparse.Namespace) -> int:
    if hasattr(os, "sched_setaffinity"):
        os.sched_setaffinity(0, {sorted(os.sched_getaffinity(0))[0]})  # one core
    params = load_vehicle_params()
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
    flight = fly(
        params,
        "mpc",
        TRAJECTORIES[args.trajectory],
        seconds=args.ticks * params.rates.control_period_s,
        seed=args.seed,
        on_tick=record,
    )
    solve = np.array(ticks)
    figures = {
        "ticks": len(solve),
        **percentiles(solve, "solve", "ms"),
        **percentiles(lin, "linearisation", "ms"),
        **percentiles(qp, "qp", "ms"),
        "qp_iterations_mean": float(np.mean(iters)),
        "fallbacks": sum(not solve_accepted(s) for s in statuses),
        "ee_rmse_cm": flight.rmse * 100,
        "ratio_to_acados_median": float(np.median(solve)) / ACADOS_MEDIAN_MS,
        "ratio_to_acados_p99": float(np.percentile(solve, 99)) / ACADOS_P99_MS,
    }
    report("mpc", figures, args.json)
    return 0
