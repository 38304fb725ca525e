"""``flyinghand bench learning``: success on unseen scenes, end to end, per task.

For each task: ``--demos`` scripted demonstrations (seeds 0..N-1, both cameras, recorded as
JPEG like ``flyinghand demos --images jpeg``), the ACT config trained for ``--steps`` steps
(``flyinghand train``), then ``--trials`` closed-loop trials on unseen seeds (``--eval-seed``
on, default 5000; ``flyinghand eval``). Printed per task: demos kept, success rate, crash
rate, median time to success, the task's own figure, and the wall time of each stage.
Everything lands under ``--out`` (one folder per task: demos, run, eval), so a run can be
read again, trained further (``flyinghand train --resume``) or evaluated with other options.

``--space ee,joint`` trains and evaluates each space on the same demos (the paper's Table II):
the EE-space figures keyed ``<task>_...`` as always, the joint-space ones ``<task>_joint_...``
(folders ``run-joint``, ``eval-joint``), with the command lag its actions were read at
(``spaces``).

The GPU protocol is the same command with the paper's sizes:
``flyinghand bench learning --config paper --device cuda --demos 50 --trials 50``.
"""

from __future__ import annotations

import argparse
import math
import tempfile
import time
from pathlib import Path

from flyinghand.shared.benchreport import report


def learn_task(
    task: str,
    out: Path,
    *,
    config: str,
    demos: int,
    steps: int,
    trials: int,
    eval_seed: int,
    device: str,
    batch: int | None,
    progress: bool,
    spaces: tuple[str, ...] = ("ee",),
) -> dict[str, float | int | str]:
    """One task through demos -> (train -> eval per space); its figures, keyed ``<task>_...``
    (EE space) and ``<task>_joint_...``."""
    from flyinghand.groundstation.autopilot.config import named_config
    from flyinghand.groundstation.autopilot.evaluate import evaluate, summary
    from flyinghand.groundstation.autopilot.policy import BEST, ACTPolicy
    from flyinghand.groundstation.autopilot.train import train
    from flyinghand.groundstation.demos import generate_demos

    fig: dict[str, float | int | str] = {}
    t0 = time.perf_counter()
    dataset = out / task / "demos"
    demo_run = generate_demos(task, demos, dataset, seed=0, progress=progress, image_format="jpeg")
    fig[f"{task}_demos_kept"] = demo_run.kept
    fig[f"{task}_demos_s"] = time.perf_counter() - t0
    if demo_run.kept == 0:
        raise ValueError(f"{task}: none of {demos} scripted demos succeeded: nothing to train on")

    for space in spaces:
        key, suffix = (task, "") if space == "ee" else (f"{task}_{space}", f"-{space}")
        t0 = time.perf_counter()
        overrides: dict[str, object] = {"space": space} | ({"batch": batch} if batch else {})
        cfg = named_config(config, **overrides)
        run = out / task / f"run{suffix}"
        trained = train(dataset, run, cfg, steps, device=device, progress=progress)
        fig[f"{key}_train_s"] = time.perf_counter() - t0
        fig[f"{key}_train_steps"] = trained.steps
        fig[f"{key}_best_val_l1"] = trained.best_loss
        policy = ACTPolicy.load(run / BEST, device=device)
        if space != "ee":
            fig[f"{key}_command_lag_rows"] = policy.meta["command_lag_rows"]

        t0 = time.perf_counter()
        results = evaluate(
            policy,
            task,
            trials,
            seed=eval_seed,
            out=out / task / f"eval{suffix}",
            videos=0,
            progress=progress,
        )
        fig[f"{key}_eval_s"] = time.perf_counter() - t0
        scored = summary(results, fig[f"{key}_eval_s"])  # what ``flyinghand eval`` prints
        fig[f"{key}_success_rate"] = scored["success_rate"]
        fig[f"{key}_crash_rate"] = scored["crashes"] / scored["trials"]
        fig[f"{key}_time_to_success_s_median"] = scored.get("time_to_success_s_median", math.nan)
        first = next(iter(results[0].metrics), None)  # the task's own figure (Task.metrics)
        if first is not None:
            fig[f"{key}_{first}_median"] = scored[f"{first}_median"]
    return fig


def run_bench_learning(args: argparse.Namespace) -> int:
    from flyinghand.groundstation.autopilot.config import named_config
    from flyinghand.groundstation.autopilot.spaces import space
    from flyinghand.onboard.twin.tasks import TASKS

    tasks = list(TASKS) if args.tasks == "all" else args.tasks.split(",")
    unknown = [t for t in tasks if t not in TASKS]
    if unknown:
        raise ValueError(f"--tasks: unknown {', '.join(unknown)} (have: {', '.join(TASKS)})")
    for name, value in (
        ("--demos", args.demos),
        ("--steps", args.steps),
        ("--trials", args.trials),
    ):
        if value < 1:
            raise ValueError(f"{name} must be >= 1, got {value}")
    named_config(args.config)  # an unknown config fails before any demo is flown
    spaces = tuple(args.space.split(","))
    for name in spaces:
        space(name)  # ...and an unknown space
    if len(set(spaces)) != len(spaces):
        raise ValueError(f"--space: {args.space!r} names a space twice")
    if args.device == "cuda":
        import torch

        if not torch.cuda.is_available():
            raise ValueError(f"--device cuda: no CUDA device here (torch {torch.__version__})")
    out = Path(args.out) if args.out else Path(tempfile.mkdtemp(prefix="fh-bench-learning-"))
    figures: dict[str, float | int | str] = {
        "config": args.config,
        "device": args.device,
        "demos": args.demos,
        "train_steps": args.steps,
        "trials": args.trials,
        "eval_seeds": f"{args.eval_seed}..{args.eval_seed + args.trials - 1}",
    }
    if spaces != ("ee",):
        figures["spaces"] = ",".join(spaces)
    t0 = time.perf_counter()
    for task in tasks:
        figures |= learn_task(
            task,
            out,
            config=args.config,
            demos=args.demos,
            steps=args.steps,
            trials=args.trials,
            eval_seed=args.eval_seed,
            device=args.device,
            batch=args.batch,
            progress=not args.no_progress,
            spaces=spaces,
        )
    figures["wall_s"] = time.perf_counter() - t0
    report("learning", figures, args.json)
    print(f"runs: {out}")
    return 0
