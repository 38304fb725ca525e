"""Real-time scheduling for the threads that must not be late: the onboard control loop, the
recorder's 50 Hz sampler."""

from __future__ import annotations

import gc
import logging
import os

log = logging.getLogger(__name__)


def take_realtime_priority(priority: int, what: str) -> bool:
    """Run the calling thread under SCHED_FIFO at ``priority``, as onboard computers run their
    control loops: such a thread sleeps most of each period, and when it wakes nothing of lower
    priority (simulated cameras, video encoders, a browser on the same machine) delays it. Needs
    CAP_SYS_NICE; without it the thread keeps normal scheduling, and says so once."""
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (PermissionError, OSError, AttributeError) as exc:
        log.warning("%s stays at normal priority: SCHED_FIFO %d refused (%s)", what, priority, exc)
        return False
    log.info("%s at SCHED_FIFO priority %d", what, priority)
    return True


def freeze_startup_heap() -> None:
    """Move everything allocated so far (models, compiled solvers, renderer handles) out of the
    garbage collector's reach. A full collection otherwise walks those ~90,000 objects, which
    stalled the 100 Hz loop for ~28 ms a time on this project's 2-core VM; after this it walks
    only what the loop itself allocates. Call once, from a process's own entry point, when
    start-up is done (garbage created before it is never freed)."""
    gc.collect()
    gc.freeze()
