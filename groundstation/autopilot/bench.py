"""``flyinghand bench policy``: what ACT costs on this machine.

Per named config: parameters, inference latency per chunk (``ACTPolicy.predict``: two
640x480 JPEGs + the EE pose in, K targets out — JPEG decoding included, as in flight), and
training steps/s at the config's batch size on synthetic episodes (the data path, augmentation,
forward, backward and optimiser step; untrained weights cost the same as trained ones).
"""

from __future__ import annotations

import argparse
import time

import numpy as np
import torch
from flyinghand.groundstation.autopilot.config import ACTConfig, named_config
from flyinghand.groundstation.autopilot.data import ChunkDataset, Episode
from flyinghand.groundstation.autopilot.features import POSE_DIM, encode_camera
from flyinghand.groundstation.autopilot.model import ACT
from flyinghand.groundstation.autopilot.normalize import Normalizer
from flyinghand.groundstation.autopilot.policy import ACTPolicy
from flyinghand.groundstation.autopilot.threads import use_threads
from flyinghand.groundstation.autopilot.train import Trainer
from flyinghand.shared.benchreport import percentiles, report

CAMERAS = ["observation.images.base", "observation.images.ee"]


def _camera_jpeg(rng: np.random.Generator) -> bytes:
    """A 640x480 frame with the structure of a scene (smooth gradients plus noise), so JPEG
    decoding costs what a real frame does."""
    y, x = np.mgrid[0:480, 0:640]
    base = np.stack([x / 640 * 255, y / 480 * 255, (x + y) / 1120 * 255], axis=-1)
    return encode_camera(np.clip(base + rng.normal(0, 12, base.shape), 0, 255).astype(np.uint8))


def _synthetic_episode(rng: np.random.Generator, n: int, hw: tuple[int, int]) -> Episode:
    jpeg = encode_camera(np.clip(rng.normal(128, 40, (*hw, 3)), 0, 255).astype(np.uint8))
    return Episode(
        0,
        rng.normal(size=(n, POSE_DIM)),
        rng.normal(size=(n, POSE_DIM)),
        {c: [jpeg] * n for c in CAMERAS},
    )


def counted_flops(model: ACT, cfg: ACTConfig) -> tuple[float, float]:
    """(training step, inference query) floating-point operations of ``model``, counted by
    torch's ``FlopCounterMode`` on one forward pass (matmuls and convolutions); a training
    step is taken as 3x its forward at the config's batch (the backward pass ~2x), since the
    counter cannot follow this torch's backward through its module hooks."""
    from torch.utils.flop_counter import FlopCounterMode

    b, (h, w), k, dim = cfg.batch, cfg.image_hw, cfg.chunk, model.action_dim
    images = torch.zeros(b, model.cameras, 3, h, w)
    state, actions = torch.zeros(b, dim), torch.zeros(b, k, dim)
    was_training = model.training
    try:
        model.train()
        with FlopCounterMode(display=False) as train_count:
            model(images, state, actions, torch.zeros(b, k, dtype=torch.bool))
        model.eval()
        with FlopCounterMode(display=False) as query_count:
            model(images[:1], state[:1])
    finally:
        model.train(was_training)
    return 3.0 * train_count.get_total_flops(), float(query_count.get_total_flops())


def bench_config(name: str, chunks: int, steps: int) -> dict[str, float]:
    cfg = named_config(name)
    rng = np.random.default_rng(0)
    torch.manual_seed(0)
    norm = Normalizer(np.zeros(POSE_DIM), np.ones(POSE_DIM))
    policy = ACTPolicy(ACT(cfg, len(CAMERAS)), CAMERAS, norm, norm)
    jpegs = {n: _camera_jpeg(rng) for n in policy.camera_names}
    state = np.array([0.4, 0.0, 1.5, 1.0, 0.0, 0.0, 0.0, 0.0])
    for _ in range(2):
        policy.predict(jpegs, state)  # warm-up: allocator, kernels
    times = []
    for _ in range(chunks):
        t0 = time.perf_counter()
        policy.predict(jpegs, state)
        times.append(1e3 * (time.perf_counter() - t0))
    figures: dict[str, float] = {
        f"{name}_params_M": sum(p.numel() for p in policy.model.parameters()) / 1e6,
        f"{name}_chunk": cfg.chunk,
        **percentiles(times, f"{name}_inference", "ms"),
    }
    train_flop, query_flop = counted_flops(policy.model, cfg)
    figures[f"{name}_train_step_tflop"] = train_flop / 1e12
    figures[f"{name}_inference_gflop"] = query_flop / 1e9
    if steps > 0:
        ds = ChunkDataset([_synthetic_episode(rng, 200, cfg.image_hw)], cfg.chunk, cfg.image_hw)
        trainer = Trainer(cfg, ds, None, norm, norm, "cpu", 0)
        trainer.train_step()  # warm-up
        t0 = time.perf_counter()
        for _ in range(steps):
            trainer.train_step()
        figures[f"{name}_train_steps_per_s"] = steps / (time.perf_counter() - t0)
        figures[f"{name}_train_batch"] = cfg.batch
    return figures


def run_bench_policy(args: argparse.Namespace) -> int:
    figures: dict[str, float | int | str] = {"torch_threads": use_threads(args.threads)}
    for name in args.configs.split(","):
        chunks = args.chunks if name == "tiny" else max(3, args.chunks // 10)
        steps = args.train_steps if name == "tiny" else args.paper_train_steps
        figures.update(bench_config(name.strip(), chunks, steps))
    report("policy", figures, args.json)
    return 0
