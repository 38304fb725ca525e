"""Benchmark reporting: a printed table and the same figures as JSON (units in the key names)."""

from __future__ import annotations

import json
import platform
from pathlib import Path

import numpy as np


def percentiles(
    values: list[float] | np.ndarray, prefix: str, unit: str, qs: tuple[int, ...] = (50, 99)
) -> dict[str, float]:
    v = np.asarray(values, dtype=float)
    if v.size == 0:
        raise ValueError(f"no samples for {prefix}")
    return {
        **{f"{prefix}_{unit}_p{q}": float(np.percentile(v, q)) for q in qs},
        f"{prefix}_{unit}_max": float(v.max()),
    }


def report(
    name: str,
    figures: dict[str, float | int | str],
    json_path: str | None,
    *,
    heading: str = "flyinghand bench",
) -> None:
    width = max(len(k) for k in figures)
    print(f"\n## {heading} {name}\n")
    print(f"| {'figure':<{width}} | value |")
    print(f"|{'-' * (width + 2)}|-------|")
    for k, v in figures.items():
        text = str(v)
        if isinstance(v, float):  # small figures (solution differences) keep their digits
            text = f"{v:.2e}" if 0 < abs(v) < 1e-3 else f"{v:.3f}"
        print(f"| {k:<{width}} | {text} |")
    if json_path:
        out = {
            "bench": name,
            "machine": platform.machine(),
            "python": platform.python_version(),
            **figures,
        }
        Path(json_path).parent.mkdir(parents=True, exist_ok=True)
        Path(json_path).write_text(json.dumps(out, indent=2) + "\n")
        print(f"\nwrote {json_path}")
