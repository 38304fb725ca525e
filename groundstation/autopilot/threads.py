"""How many CPU threads torch may use.

torch's intra-op pool spins at barriers: with every core asked for and one of them busy (the
onboard loop, a renderer, a browser), a tiny-config training step on this 2-core machine went
from 0.08 s (1 thread) to 4.5 s (2 threads). So the default leaves half the cores to the rest
of the stack.
"""

from __future__ import annotations

import os

import torch


def default_threads() -> int:
    cores = len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count()
    return max(1, min(8, (cores or 2) // 2))


def use_threads(n: int | None = None) -> int:
    """Set torch's CPU threads (``None``: ``default_threads()``); returns the number set."""
    n = default_threads() if n is None else n
    if n < 1:
        raise ValueError(f"--threads must be >= 1, got {n}")
    torch.set_num_threads(n)
    return n
