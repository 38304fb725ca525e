"""Per-feature statistics as LeRobot stores them, per episode and merged over episodes without
re-reading the data: min, max, mean, std, count and the quantiles q01, q10, q50, q90, q99 (its
quantile normalisations read them; a feature missing from ``stats.json`` silently loses its
normalisation there).

Vectors and the index columns: per dimension, over the episode's rows. Camera images: per
channel, in [0, 1], shaped (3, 1, 1), over every ``IMAGE_SAMPLE_EVERY``-th frame at a quarter
of its size (LeRobot also samples ~N^0.75 frames and downsizes them to ~150 px); ``count`` is
the frames sampled. Image stats come from a 256-bin histogram per channel, so they are exact
for the pixels sampled.
"""

from __future__ import annotations

import numpy as np

QUANTILES = {"q01": 0.01, "q10": 0.10, "q50": 0.50, "q90": 0.90, "q99": 0.99}
STAT_NAMES = ("min", "max", "mean", "std", "count", *QUANTILES)
IMAGE_SAMPLE_EVERY = 5
IMAGE_STRIDE = 4
"""Sampled frames are read every 4th pixel (a 640x480 frame: 160x120)."""


def vector_stats(x: np.ndarray) -> dict[str, list]:
    """Stats of an (N, D) array, per dimension."""
    x = np.asarray(x, np.float64)
    if x.ndim == 1:
        x = x[:, None]
    q = np.quantile(x, list(QUANTILES.values()), axis=0)
    return {
        "min": x.min(axis=0).tolist(),
        "max": x.max(axis=0).tolist(),
        "mean": x.mean(axis=0).tolist(),
        "std": x.std(axis=0).tolist(),
        "count": [int(x.shape[0])],
        **{name: q[i].tolist() for i, name in enumerate(QUANTILES)},
    }


class ImageStats:
    """Per-channel pixel histograms of sampled RGB frames."""

    def __init__(self) -> None:
        self.hist = np.zeros((3, 256), np.int64)
        self.frames = 0

    def add(self, rgb: np.ndarray, stride: int = IMAGE_STRIDE) -> None:
        """One sampled (H, W, 3) uint8 frame, read every ``stride``-th pixel (1: a frame the
        JPEG decoder already reduced)."""
        px = np.ascontiguousarray(rgb[::stride, ::stride]).reshape(-1, 3)
        for c in range(3):
            self.hist[c] += np.bincount(px[:, c], minlength=256)
        self.frames += 1

    def stats(self) -> dict[str, list]:
        """LeRobot's image stats: (3, 1, 1) per stat in [0, 1], count = frames sampled."""
        if self.frames == 0:
            raise ValueError("no frames sampled for image stats")
        levels = np.arange(256) / 255.0
        total = self.hist.sum(axis=1)
        mean = (self.hist * levels).sum(axis=1) / total
        var = (self.hist * levels**2).sum(axis=1) / total - mean**2
        cum = np.cumsum(self.hist, axis=1) / total[:, None]
        seen = self.hist > 0

        def per_channel(values: np.ndarray) -> list:
            return np.asarray(values, float).reshape(3, 1, 1).tolist()

        return {
            "min": per_channel([levels[s.argmax()] for s in seen]),
            "max": per_channel([levels[255 - s[::-1].argmax()] for s in seen]),
            "mean": per_channel(mean),
            "std": per_channel(np.sqrt(np.maximum(var, 0.0))),
            "count": [self.frames],
            **{
                name: per_channel([levels[np.searchsorted(c, q)] for c in cum])
                for name, q in QUANTILES.items()
            },
        }


def merge_stats(parts: list[dict]) -> dict[str, list]:
    """Combine per-episode stats of any shape: count-weighted mean, pooled variance (exact),
    min of mins, max of maxes, count-weighted quantiles (LeRobot's approximation: exact
    quantiles would need the data again)."""
    n = np.array([p["count"][0] for p in parts], np.float64)
    mean = np.array([p["mean"] for p in parts], np.float64)
    w = n.reshape(-1, *([1] * (mean.ndim - 1)))
    var = np.array([p["std"] for p in parts], np.float64) ** 2
    total = n.sum()
    m = (w * mean).sum(axis=0) / total
    v = (w * (var + (mean - m) ** 2)).sum(axis=0) / total
    out = {
        "min": np.min([p["min"] for p in parts], axis=0).tolist(),
        "max": np.max([p["max"] for p in parts], axis=0).tolist(),
        "mean": m.tolist(),
        "std": np.sqrt(v).tolist(),
        "count": [int(total)],
    }
    for name in QUANTILES:
        if all(name in p for p in parts):
            q = np.array([p[name] for p in parts], np.float64)
            out[name] = ((w * q).sum(axis=0) / total).tolist()
    return out
