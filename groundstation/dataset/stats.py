"""Per-feature statistics as LeRobot stores them (min, max, mean, std, count), per episode and
merged over episodes without re-reading the data."""

from __future__ import annotations

import numpy as np


def vector_stats(x: np.ndarray) -> dict[str, list[float] | list[int]]:
    """Stats of an (N, D) array, per dimension."""
    x = np.asarray(x, np.float64)
    return {
        "min": x.min(axis=0).tolist(),
        "max": x.max(axis=0).tolist(),
        "mean": x.mean(axis=0).tolist(),
        "std": x.std(axis=0).tolist(),
        "count": [int(x.shape[0])],
    }


def merge_stats(parts: list[dict]) -> dict[str, list[float] | list[int]]:
    """Combine per-episode stats: count-weighted mean, pooled variance (exact, not approximate)."""
    n = np.array([p["count"][0] for p in parts], np.float64)
    mean = np.array([p["mean"] for p in parts], np.float64)
    var = np.array([p["std"] for p in parts], np.float64) ** 2
    total = n.sum()
    m = (n[:, None] * mean).sum(axis=0) / total
    v = (n[:, None] * (var + (mean - m) ** 2)).sum(axis=0) / total
    return {
        "min": np.min([p["min"] for p in parts], axis=0).tolist(),
        "max": np.max([p["max"] for p in parts], axis=0).tolist(),
        "mean": m.tolist(),
        "std": np.sqrt(v).tolist(),
        "count": [int(total)],
    }
