"""``flyinghand demos``: scripted demonstrations of a task, recorded into a LeRobotDataset.

Headless and in lockstep: the scripted pilot, the onboard service and the twin run one tick
at a time (``episode.run_episode``), the cameras render inline at 30 Hz of simulated time, and
every other tick becomes a dataset row through the same writer the ground station's recorder
uses. Seeds ``S, S+1, ...`` draw both the scene and the disturbances; an episode is kept when
the task's success detector holds at its end (``--keep-failures`` keeps the rest too, marked
failed). Each kept episode carries a ``scene`` event (task, seed, layout) so ``flyinghand
replay`` can rebuild its world.
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from flyinghand.groundstation.dataset.layout import ImageFormat
from flyinghand.groundstation.dataset.writer import DatasetWriter
from flyinghand.groundstation.episode import EpisodeResult, run_episode
from flyinghand.groundstation.pilots import scripted_pilot
from flyinghand.groundstation.recorder import FPS, VECTORS, camera_features, frame_values
from flyinghand.onboard.controllers import ControllerName
from flyinghand.onboard.twin.tasks import make_task
from flyinghand.shared.benchreport import report
from flyinghand.shared.vehicle import VehicleParams, load_vehicle_params


@dataclass
class DemoSummary:
    attempted: int
    kept: int
    successes: int
    frames: int
    bytes_on_disk: int
    wall_s: float
    results: list[EpisodeResult]

    def figures(self) -> dict[str, float]:
        return {
            "episodes_attempted": self.attempted,
            "episodes_kept": self.kept,
            "success_rate": self.successes / max(self.attempted, 1),
            "frames": self.frames,
            "size_on_disk_MB": self.bytes_on_disk / 1e6,
            "wall_s": self.wall_s,
            "episodes_per_min": 60 * self.attempted / max(self.wall_s, 1e-9),
        }


def _size(root: Path) -> int:
    return sum(f.stat().st_size for f in root.rglob("*") if f.is_file())


def record_demo(
    writer: DatasetWriter,
    params: VehicleParams,
    task_name: str,
    seed: int,
    *,
    controller: ControllerName = "mpc",
    keep_failures: bool = False,
) -> tuple[EpisodeResult, int | None]:
    """One scripted episode into ``writer``; returns its result and index (None: discarded)."""

    task = make_task(task_name, seed)
    ep = writer.start_episode(task.description)
    ep.add_event("scene", json.dumps({"task": task.name, "seed": seed, "layout": task.layout}))

    def on_frame(cmd, rec, state, images) -> None:
        out = rec.output
        values = frame_values(
            cmd,
            state,
            solve_ms=np.nan if out is None else out.lin_ms + out.qp_ms,
            solver_status=None if out is None else out.status,
            l1_wrench=[np.nan] * 6 if out is None else out.l1_wrench,
            latency_ms=0.0,  # in-process: no link
        )
        for st in rec.statuses:
            ep.add_event("mode" if st.accepted else "rejected", f"[{st.code}] {st.reason}")
        ep.add_frame(values, {f"observation.images.{k}": im.jpeg for k, im in images.items()})

    try:
        result = run_episode(
            params,
            task,
            scripted_pilot(task, seed),
            controller,
            seed=seed,
            cameras=True,
            on_frame=on_frame,
        )
    except BaseException:
        ep.discard()  # never half an episode in the dataset
        raise
    ep.add_event("end", result.end_reason)
    if result.success or keep_failures:
        return result, ep.keep(success=result.success)
    ep.discard()
    return result, None


def generate_demos(
    task_name: str,
    episodes: int,
    out: str | Path,
    *,
    seed: int = 0,
    controller: ControllerName = "mpc",
    keep_failures: bool = False,
    progress: bool = True,
    image_format: ImageFormat = "video",
) -> DemoSummary:
    from tqdm import tqdm

    make_task(task_name, seed)  # an unknown name fails here, before anything is written
    params = load_vehicle_params()
    cams = {c.name: (c.height, c.width) for c in params.cameras}
    writer = DatasetWriter(
        out, fps=FPS, vectors=VECTORS, videos=camera_features(cams), image_format=image_format
    )
    results: list[EpisodeResult] = []
    kept = frames = 0
    t0 = time.perf_counter()
    bar = tqdm(total=episodes, desc=task_name, unit="ep", disable=not progress, file=sys.stderr)
    for i in range(episodes):
        result, index = record_demo(
            writer, params, task_name, seed + i, controller=controller, keep_failures=keep_failures
        )
        results.append(result)
        if index is not None:
            kept += 1
            frames += result.frames
        bar.update(1)
        bar.set_postfix(kept=kept, success=f"{sum(r.success for r in results)}/{len(results)}")
    bar.close()
    return DemoSummary(
        attempted=episodes,
        kept=kept,
        successes=sum(r.success for r in results),
        frames=frames,
        bytes_on_disk=_size(Path(out)),
        wall_s=time.perf_counter() - t0,
        results=results,
    )


def run_demos(args: argparse.Namespace) -> int:
    if args.episodes < 1:
        raise SystemExit(f"flyinghand demos: error: --episodes must be >= 1, got {args.episodes}")
    summary = generate_demos(
        args.task,
        args.episodes,
        args.out,
        seed=args.seed,
        keep_failures=args.keep_failures,
        progress=not args.no_progress,
        image_format=args.images,
    )
    for r in summary.results:
        if not r.success:
            print(f"seed {r.seed}: failed ({r.end_reason})", file=sys.stderr)
    seeds = f"seeds {args.seed}..{args.seed + args.episodes - 1}"
    report(f"{args.task} ({seeds})", summary.figures(), args.json, heading="flyinghand demos")
    print(f"dataset: {args.out}")
    return 0 if summary.kept > 0 else 1


def run_bench_demos(args: argparse.Namespace) -> int:
    """Episodes per minute for each task (recorded with both cameras), one core's worth."""
    import tempfile

    from flyinghand.onboard.twin.tasks import TASKS

    figures: dict[str, float] = {}
    with tempfile.TemporaryDirectory(prefix="flyinghand-bench-demos-") as tmp:
        for name in TASKS:
            s = generate_demos(name, args.episodes, Path(tmp) / name, progress=False)
            f = s.figures()
            figures[f"{name}_episodes_per_min"] = f["episodes_per_min"]
            figures[f"{name}_success_rate"] = f["success_rate"]
            figures[f"{name}_s_per_episode"] = s.wall_s / s.attempted
            figures[f"{name}_MB_per_episode"] = f["size_on_disk_MB"] / max(s.kept, 1)
    figures["episodes_per_task"] = args.episodes
    report("demos", figures, args.json)
    return 0


def _fly_scripted(job: tuple[str, int]) -> EpisodeResult:

    name, seed = job
    params = load_vehicle_params()
    task = make_task(name, seed)
    return run_episode(params, task, scripted_pilot(task, seed), "mpc", seed=seed)


def scripted_results(name: str, seeds: range, workers: int = 0) -> list[EpisodeResult]:
    """The scripted pilot of ``name`` on each seed (no cameras, no recording), in parallel."""
    import os
    from concurrent.futures import ProcessPoolExecutor

    workers = workers or min(len(os.sched_getaffinity(0)), len(seeds))
    with ProcessPoolExecutor(max_workers=workers) as pool:
        return list(pool.map(_fly_scripted, [(name, s) for s in seeds]))


def run_bench_pilots(args: argparse.Namespace) -> int:
    """Success rate and episode length of each task's scripted pilot over seeds 0..N-1."""
    from flyinghand.onboard.twin.tasks import TASKS

    figures: dict[str, float | int | str] = {"seeds": args.seeds}
    t0 = time.perf_counter()
    for name in TASKS:
        results = scripted_results(name, range(args.seeds))
        ok = [r for r in results if r.success]
        figures[f"{name}_successes"] = len(ok)
        figures[f"{name}_success_rate"] = len(ok) / len(results)
        if ok:
            figures[f"{name}_episode_s_mean"] = float(np.mean([r.duration_s for r in ok]))
        failed = [f"{r.seed}: {r.end_reason}" for r in results if not r.success]
        figures[f"{name}_failed_seeds"] = "; ".join(failed) or "none"
    figures["wall_s"] = time.perf_counter() - t0
    report("pilots", figures, args.json)
    return 0
