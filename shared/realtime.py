"""Real-time scheduling for the threads that must not be late: the onboard control loop, the
recorder's 50 Hz sampler."""

from __future__ import annotations

import gc
import logging
import os
import threading
import time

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


ZENOH_THREADS = ("acc-", "rx-", "tx-")
"""Name prefixes of the Zenoh runtime threads a sample passes through: the acceptor's (its
reactor watches every accepted link's socket), the receive threads (they decode and run the
callbacks) and the send threads (they write what a put queued). Its application and network
threads are not among them: with those real-time too, a flood of bad payloads cost the loop
overruns."""


def promote_threads(
    prefixes: tuple[str, ...], priority: int, what: str, period_s: float = 0.5
) -> None:
    """Run every thread of this process whose name starts with one of ``prefixes`` — now, and
    each one started later — under SCHED_FIFO at ``priority``, from a watcher thread that looks
    every ``period_s``. For threads a library starts on its own schedule (Zenoh starts some of
    its threads when the first peer connects)."""
    done: set[int] = set()

    def scan() -> None:
        for tid in os.listdir("/proc/self/task"):
            t = int(tid)
            if t in done:
                continue
            try:
                with open(f"/proc/self/task/{tid}/comm") as f:
                    name = f.read().strip()
            except OSError:
                continue  # the thread ended meanwhile
            if not name.startswith(prefixes):
                continue
            done.add(t)
            try:
                os.sched_setscheduler(t, os.SCHED_FIFO, os.sched_param(priority))
            except (PermissionError, OSError) as exc:
                log.warning("%s %s stays at normal priority (%s)", what, name, exc)
                continue
            log.info("%s %s at SCHED_FIFO priority %d", what, name, priority)

    def watch() -> None:
        while True:
            scan()
            time.sleep(period_s)

    threading.Thread(target=watch, name=f"promote-{prefixes[0]}", daemon=True).start()
