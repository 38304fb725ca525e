"""``flyinghand bench tracking``: the paper's Experiment I in the lockstep twin.

Three 60 s EE trajectories x the controllers (full = MPC + L1, w/o L1, w/o MPC = the
baseline, and the slow-arm ablation), each on the same disturbance seeds. Prints the paper's
table (mean +- std RMSE in cm over seeds) beside the paper's hardware numbers, writes JSON and
one PNG per trajectory of the commanded vs achieved EE path in x-z.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import numpy as np
from flyinghand.onboard.bench.flight import TRAJECTORIES, fly
from flyinghand.onboard.controllers import EXPERIMENT_I
from flyinghand.onboard.twin.disturbances import disturbance_set
from flyinghand.shared.vehicle import load_vehicle_params

PAPER_CM = {  # Table "tracking" of the paper, hardware, mean over 3 repeats
    "full": {"setpoint": 1.00, "ellipse": 3.98, "figure8": 4.62},
    "wo_l1": {"setpoint": 1.33, "ellipse": 6.67, "figure8": 6.28},
    "wo_mpc": {"setpoint": 2.07, "ellipse": 11.25, "figure8": 9.64},
}
LABELS = {
    "full": "Ours (MPC + L1)",
    "wo_l1": "w/o L1",
    "wo_mpc": "w/o MPC",
    "slow_arm": "slow arm (arm cost x5)",
}


def _run(job: tuple[str, str, str, int, float]) -> dict:
    disturbances, controller, trajectory, seed, seconds = job
    params = load_vehicle_params()
    t0 = time.perf_counter()
    f = fly(
        params,
        EXPERIMENT_I[controller],  # the paper's labels
        TRAJECTORIES[trajectory],
        seconds=seconds,
        seed=seed,
        disturbances=disturbance_set(disturbances),
    )
    return {
        "disturbances": disturbances,
        "controller": controller,
        "trajectory": trajectory,
        "seed": seed,
        "rmse_cm": f.rmse * 100,
        "max_error_cm": float(f.errors.max() * 100),
        "crashed": f.crashed,
        "wall_s": time.perf_counter() - t0,
        "target": np.array(f.target)[::5, [0, 2]].tolist(),
        "achieved": np.array(f.achieved)[::5, [0, 2]].tolist(),
    }


def _plot(results: list[dict], trajectory: str, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(6, 4.5))
    runs = [r for r in results if r["trajectory"] == trajectory and r["seed"] == results[0]["seed"]]
    target = np.array(runs[0]["target"])
    ax.plot(target[:, 0], target[:, 1], "k--", lw=1.5, label="commanded")
    for r in runs:
        a = np.array(r["achieved"])
        ax.plot(a[:, 0], a[:, 1], lw=1, label=f"{LABELS[r['controller']]} ({r['rmse_cm']:.2f} cm)")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("z (m)")
    ax.set_title(f"EE path, {trajectory}, seed {runs[0]['seed']}")
    ax.axis("equal")
    ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


TARGET_CM = {"setpoint": 1.0, "ellipse": 4.0, "figure8": 4.6}  # the paper's table, rounded up


def acceptance(table: dict[str, dict[str, tuple[float, float]]]) -> dict[str, bool]:
    """The claims of the paper's Experiment I, checked on the mean RMSE per trajectory."""
    mean = {c: {t: v[0] for t, v in row.items()} for c, row in table.items()}
    checks: dict[str, bool] = {}
    if "full" in mean:
        checks["full_within_paper_rmse"] = all(mean["full"][t] <= TARGET_CM[t] for t in TARGET_CM)
    if {"full", "wo_l1", "wo_mpc"} <= mean.keys():
        checks["full_lt_wo_l1_lt_wo_mpc"] = all(
            mean["full"][t] < mean["wo_l1"][t] < mean["wo_mpc"][t] for t in TARGET_CM
        )
    if {"full", "slow_arm"} <= mean.keys():
        checks["slow_arm_worse_than_full"] = all(
            mean["slow_arm"][t] > mean["full"][t] for t in TARGET_CM
        )
    return checks


def parse_sets(text: str) -> list[str]:
    sets = [x.strip() for x in text.split(",") if x.strip()]
    for name in sets:
        disturbance_set(name)  # an unknown name fails here, naming the choices
    if not sets or len(set(sets)) != len(sets):
        raise ValueError(f"--disturbances {text!r}: give each set once, e.g. default,identified")
    return sets


def _table(
    results: list[dict], controllers: list[str], dset: str
) -> dict[str, dict[str, tuple[float, float]]]:
    table: dict[str, dict[str, tuple[float, float]]] = {c: {} for c in controllers}
    for c in controllers:
        for t in TRAJECTORIES:
            vals = [
                r["rmse_cm"]
                for r in results
                if r["disturbances"] == dset and r["controller"] == c and r["trajectory"] == t
            ]
            table[c][t] = (float(np.mean(vals)), float(np.std(vals)))
    return table


def run_bench_tracking(args: argparse.Namespace) -> int:
    try:
        sets = parse_sets(args.disturbances)
    except ValueError as exc:
        print(f"flyinghand bench tracking: {exc}", file=sys.stderr)
        return 2
    seeds = list(range(args.seeds))
    controllers = args.controllers or list(EXPERIMENT_I)
    jobs = [
        (d, c, t, s, args.seconds)
        for d in sets
        for t in TRAJECTORIES
        for c in controllers
        for s in seeds
    ]
    workers = args.workers or min(len(os.sched_getaffinity(0)), len(jobs))
    t0 = time.perf_counter()
    with ProcessPoolExecutor(max_workers=workers) as pool:
        results = list(pool.map(_run, jobs))
    wall = time.perf_counter() - t0
    figures: dict[str, float | int | bool] = {}
    for dset in sets:
        # The default set keeps its keys as before; another set's are prefixed with its name.
        pre = "" if dset == "default" else f"{dset}_"
        table = _table(results, controllers, dset)
        print(
            f"\n## flyinghand bench tracking ({args.seconds:.0f} s per run, seeds {seeds}, "
            f"{dset} disturbances)\n"
        )
        print("| method | setpoint (cm) | ellipse (cm) | figure-8 (cm) |")
        print("|---|---|---|---|")
        for c in controllers:
            cells = []
            for t in TRAJECTORIES:
                m, s = table[c][t]
                paper = PAPER_CM.get(c, {}).get(t)
                cells.append(f"{m:.2f} ± {s:.2f}" + (f" (paper {paper:.2f})" if paper else ""))
            print(f"| {LABELS[c]} | " + " | ".join(cells) + " |")
        crashed = [r for r in results if r["disturbances"] == dset and r["crashed"]]
        print(f"\ncrashed runs: {len(crashed)}")
        checks = acceptance(table)
        for name, ok in checks.items():
            print(f"- {name}: {'holds' if ok else 'FAILS'}")
        for c in controllers:
            for t in TRAJECTORIES:
                figures[f"{pre}{c}_{t}_rmse_cm_mean"] = table[c][t][0]
                figures[f"{pre}{c}_{t}_rmse_cm_std"] = table[c][t][1]
        figures[f"{pre}crashed_runs"] = len(crashed)
        figures.update({f"check_{pre}{k}": v for k, v in checks.items()})
    print(f"\nwall time {wall:.0f} s on {workers} workers")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    first = [r for r in results if r["disturbances"] == sets[0]]
    for t in TRAJECTORIES:
        _plot(first, t, out / f"tracking_{t}.png")
    figures["seeds"] = len(seeds)
    figures["seconds_per_run"] = args.seconds
    if args.json:
        runs = [{k: v for k, v in r.items() if k not in ("target", "achieved")} for r in results]
        Path(args.json).write_text(
            json.dumps(
                {"bench": "tracking", "disturbances": sets, **figures, "runs": runs}, indent=2
            )
            + "\n"
        )
        print(f"wrote {args.json}")
    print(f"plots ({sets[0]} disturbances) in {out}/tracking_*.png")
    return 0
