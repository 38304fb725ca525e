"""``flyinghand bench seek``: what a dataset sample costs to read at each keyframe interval.

Training samples rows at random, and a video row decodes from the keyframe before it. One
scripted peg-in-hole episode is flown with both cameras (lockstep, as ``flyinghand demos``
records it); its frames are encoded once per interval with the recorder's encoder, and the
same random rows are read back the way a loader reads a sample (open, seek, decode forward:
``video.read_frame``), both cameras per row. Printed per interval: the sample's read time
(p50/p99), the packets decoded per frame, the size per minute of video, the encode cost per
frame, and the same sample read from JPEGs (the ``--images jpeg`` dataset) for scale.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np
from flyinghand.groundstation.dataset.video import (
    KEYFRAME_INTERVAL,
    VideoEncoder,
    keyframe_count,
    read_frame,
)
from flyinghand.shared.benchreport import percentiles, report

DEFAULT_INTERVALS = (2, 5, 10, 25, 250)
"""250 is FFmpeg's default: what the recorder wrote before it set an interval."""


def episode_frames(seed: int) -> tuple[dict[str, list[bytes]], float]:
    """Both cameras' JPEGs of one recorded peg-in-hole demo (a row per frame), and its fps."""
    from flyinghand.groundstation.episode import run_episode
    from flyinghand.groundstation.pilots.scripted import scripted_pilot
    from flyinghand.groundstation.recorder import FPS
    from flyinghand.onboard.twin.tasks import make_task
    from flyinghand.shared.vehicle import load_vehicle_params

    task = make_task("peg_in_hole", seed)
    frames: dict[str, list[bytes]] = {}

    def on_frame(cmd, rec, state, images) -> None:
        for name, image in images.items():
            frames.setdefault(name, []).append(image.jpeg)

    run_episode(
        load_vehicle_params(),
        task,
        scripted_pilot(task, seed),
        seed=seed,
        cameras=True,
        on_frame=on_frame,
    )
    return frames, float(FPS)


def measure(
    frames: dict[str, list[bytes]],
    fps: float,
    intervals: tuple[int, ...],
    samples: int,
    seed: int,
    folder: Path,
) -> dict[str, float | int | str]:
    rows = len(next(iter(frames.values())))
    picks = np.random.default_rng(seed).integers(0, rows, samples)
    minutes = rows / fps / 60
    figures: dict[str, float | int | str] = {"rows": rows, "samples": samples}
    jpeg_ms = []
    for i in picks:
        t0 = time.perf_counter()
        for jpegs in frames.values():
            cv2.imdecode(np.frombuffer(jpegs[i], np.uint8), cv2.IMREAD_COLOR)
        jpeg_ms.append(1e3 * (time.perf_counter() - t0))
    figures |= percentiles(jpeg_ms, "jpeg_sample", "ms")
    jpeg_bytes = sum(len(b) for jpegs in frames.values() for b in jpegs)
    figures["jpeg_MB_per_min"] = jpeg_bytes / 1e6 / minutes
    for k in intervals:
        paths, encode_s = {}, 0.0
        for name, jpegs in frames.items():
            h, w = cv2.imdecode(np.frombuffer(jpegs[0], np.uint8), cv2.IMREAD_COLOR).shape[:2]
            path = folder / f"{name}-g{k}.mp4"
            t0 = time.perf_counter()
            enc = VideoEncoder(path, w, h, int(fps), keyframe_interval=k)
            for jpeg in jpegs:
                enc.add(jpeg)
            enc.close()
            encode_s += time.perf_counter() - t0
            paths[name] = path
        sample_ms, packets = [], []
        for i in picks:
            t0 = time.perf_counter()
            for path in paths.values():
                _, n = read_frame(path, int(i))
                packets.append(n)
            sample_ms.append(1e3 * (time.perf_counter() - t0))
        size = sum(p.stat().st_size for p in paths.values())
        tag = f"g{k}"
        figures |= percentiles(sample_ms, f"{tag}_sample", "ms")
        figures[f"{tag}_packets_per_frame_mean"] = float(np.mean(packets))
        figures[f"{tag}_packets_per_frame_max"] = int(np.max(packets))
        figures[f"{tag}_keyframes"] = sum(keyframe_count(p) for p in paths.values())
        figures[f"{tag}_MB_per_min"] = size / 1e6 / minutes
        figures[f"{tag}_encode_ms_per_frame"] = 1e3 * encode_s / (rows * len(paths))
    figures["recorder_keyframe_interval"] = KEYFRAME_INTERVAL
    return figures


def run_bench_seek(args: argparse.Namespace) -> int:
    try:
        intervals = tuple(int(k) for k in args.intervals.split(","))
    except ValueError:
        raise ValueError(f"--intervals: comma-separated integers, got {args.intervals!r}") from None
    if any(k < 1 for k in intervals) or args.samples < 1:
        raise ValueError(f"--intervals and --samples must be >= 1, got {intervals}, {args.samples}")
    t0 = time.perf_counter()
    frames, fps = episode_frames(args.seed)
    with tempfile.TemporaryDirectory(prefix="fh-bench-seek-") as folder:
        figures = measure(frames, fps, intervals, args.samples, args.seed, Path(folder))
    figures["wall_s"] = time.perf_counter() - t0
    report("seek", figures, args.json)
    return 0
