"""``flyinghand eval``: a trained policy flown on fresh draws of a task, in lockstep.

Each trial is ``episode.run_episode`` — the same onboard service, controller and twin as the
demonstrations, cameras rendering at 30 Hz of simulated time — with the ACT pilot in the
loop. Written to ``--out`` (default ``RUN/eval-TASK-sSEED``): ``trials.json`` (per trial:
seed, success, time to success, duration, end reason, the task's own task-space figures and
the controller's final tracking error), ``summary.json`` (their medians), and an
MP4 of the first ``--videos`` trials (both cameras side by side, 50 fps, as the policy saw
them).
"""

from __future__ import annotations

import argparse
import json
import time
from dataclasses import asdict
from pathlib import Path

import cv2
import numpy as np
from flyinghand.groundstation.autopilot.pilot import ACTPilot
from flyinghand.groundstation.autopilot.policy import ACTPolicy
from flyinghand.groundstation.dataset.video import VideoEncoder
from flyinghand.groundstation.episode import EpisodeResult, run_episode
from flyinghand.groundstation.recorder import FPS
from flyinghand.onboard.contact import ContactConfig
from flyinghand.onboard.twin.tasks import make_task
from flyinghand.shared.benchreport import report
from flyinghand.shared.vehicle import load_vehicle_params


def _side_by_side(images: dict, names: list[str]) -> np.ndarray:
    frames = []
    for n in names:
        bgr = cv2.imdecode(np.frombuffer(images[n].jpeg, np.uint8), cv2.IMREAD_REDUCED_COLOR_2)
        frames.append(bgr[:, :, ::-1])
    return np.concatenate(frames, axis=1)


def evaluate(
    policy: ACTPolicy,
    task_name: str,
    trials: int,
    *,
    seed: int,
    out: Path,
    videos: int = 3,
    execute: int | None = None,
    ensemble: float | None = None,
    progress: bool = True,
    contact: ContactConfig = ContactConfig(),
) -> list[EpisodeResult]:
    from tqdm import tqdm

    make_task(task_name, seed)  # an unknown task fails before anything runs
    if trials < 1:
        raise ValueError(f"--trials must be >= 1, got {trials}")
    params = load_vehicle_params()
    out.mkdir(parents=True, exist_ok=True)
    results: list[EpisodeResult] = []
    bar = tqdm(total=trials, desc=f"eval {task_name}", unit="trial", disable=not progress)
    for i in range(trials):
        s = seed + i
        enc: VideoEncoder | None = None
        on_frame = None
        if i < videos:
            names = policy.camera_names

            def on_frame(cmd, rec, state, images, names=names, s=s) -> None:
                nonlocal enc
                frame = _side_by_side(images, names)
                if enc is None:
                    h, w = frame.shape[:2]
                    enc = VideoEncoder(out / f"trial-{s:04d}.mp4", w, h, fps=FPS)
                enc.add(frame)

        try:
            r = run_episode(
                params,
                make_task(task_name, s),
                ACTPilot(policy, execute=execute, ensemble=ensemble),
                "mpc",
                seed=s,
                cameras=True,
                on_frame=on_frame,
                contact=contact,
            )
        finally:
            if enc is not None:
                enc.close()
        results.append(r)
        bar.update(1)
        bar.set_postfix(success=f"{sum(x.success for x in results)}/{len(results)}")
        (out / "trials.json").write_text(json.dumps([asdict(x) for x in results], indent=2))
    bar.close()
    return results


def summary(results: list[EpisodeResult], wall_s: float) -> dict[str, float | int | str]:
    ok = [r for r in results if r.success]
    figures: dict[str, float | int | str] = {
        "trials": len(results),
        "successes": len(ok),
        "success_rate": len(ok) / len(results),
        "crashes": sum(r.crashed for r in results),
    }
    if ok:
        figures["time_to_success_s_median"] = float(
            np.median([r.success_time_s for r in ok if r.success_time_s is not None])
        )
    for key in dict.fromkeys(k for r in results for k in r.metrics):  # the task's own first
        values = [r.metrics[key] for r in results if key in r.metrics]
        figures[f"{key}_median"] = float(np.median(values))
    figures["wall_s"] = wall_s
    return figures


def run_eval(args: argparse.Namespace) -> int:
    policy = ACTPolicy.load(args.policy, threads=args.threads)
    run = Path(args.policy)
    run = run if run.is_dir() else run.parent
    out = Path(args.out) if args.out else run / f"eval-{args.task}-s{args.seed}"
    t0 = time.perf_counter()
    results = evaluate(
        policy,
        args.task,
        args.trials,
        seed=args.seed,
        out=out,
        videos=args.videos,
        execute=args.execute,
        ensemble=args.ensemble,
        progress=not args.no_progress,
        contact=ContactConfig(enabled=args.contact_guard),
    )
    figures = summary(results, time.perf_counter() - t0)
    figures["contact_guard"] = "on" if args.contact_guard else "off"
    (out / "summary.json").write_text(json.dumps(figures, indent=2))
    for r in results:
        task = ", ".join(f"{k} {v:.3f}" for k, v in r.metrics.items())
        print(
            f"seed {r.seed}: {'success' if r.success else 'failure'} ({r.end_reason}, "
            f"{r.duration_s:.1f} s; {task})"
        )
    report(
        f"{args.task} with {run.name} (seeds {args.seed}..{args.seed + args.trials - 1})",
        figures,
        args.json,
        heading="flyinghand eval",
    )
    print(f"trials: {out / 'trials.json'}")
    return 0
