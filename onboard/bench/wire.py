"""A point-to-point IP link in user space with netem's faults: delay, jitter, loss, partitions.

This machine's kernel has no ``sch_netem`` (``tc qdisc add ... netem`` answers "Specified qdisc
kind is unknown"), so the faults are applied where netem applies them, to whole IP packets, by
a relay between two TUN devices (one in each network namespace, ``netns.py``). TCP above it
sees what it sees on a bad Wi-Fi link: lost segments it must retransmit, queues, stalls.

Per packet and direction: dropped with probability ``loss`` (or while ``partitioned``), else
delivered ``delay_s`` plus a uniform ``±jitter_s`` after it arrived, never before the packet
ahead of it (netem's jitter reorders packets unless it is given a rate; here they keep their
order, as on one radio link). One process relays both directions, under SCHED_FIFO (netem
runs in the kernel, ahead of every process: a relay at normal priority on a busy 2-core
machine added its own jitter of ~100 ms). It is a process of its own, not a thread of the
bench's: as a thread it had to take the bench's GIL for every packet, and a normal-priority
thread holding it (the observer decoding states) made packets leave 39 ms late at p99 in one CI
run; alone in its process it needs nothing another thread holds. The bench sets the faults and
reads the counts over a control socket (``child.py``); ``close`` stops it. ``take_lateness``
says how late packets left against their due time, i.e. how faithful the emulation was.
"""

from __future__ import annotations

import contextlib
import fcntl
import heapq
import json
import os
import random
import select
import struct
import sys
import time
from collections import deque
from collections.abc import Callable
from dataclasses import asdict, dataclass, fields

from flyinghand.onboard.bench.child import ChildProcess, answer, serve_socket
from flyinghand.shared.realtime import take_realtime_priority

TUNSETIFF = 0x400454CA
IFF_TUN = 0x0001
IFF_NO_PI = 0x1000
MTU = 1500
WIRE_RT_PRIORITY = 17
"""Below the onboard loop (20) and Zenoh's threads (18, 19), above everything else."""


@dataclass
class Faults:
    """What the link does to each packet now (both directions); change it at any time."""

    delay_s: float = 0.0
    jitter_s: float = 0.0
    loss: float = 0.0
    partitioned: bool = False


@dataclass
class WireCounts:
    packets: int = 0
    dropped: int = 0
    bytes: int = 0


def open_tun(name: str) -> int:
    """A TUN device called ``name`` in this namespace, as a non-blocking fd (IP packets, no
    header); the device lives while the fd is open, also after it is moved to another
    namespace."""
    fd = os.open("/dev/net/tun", os.O_RDWR | os.O_NONBLOCK)
    try:
        fcntl.ioctl(fd, TUNSETIFF, struct.pack("16sH", name.encode(), IFF_TUN | IFF_NO_PI))
    except OSError as e:
        os.close(fd)
        raise OSError(f"cannot make TUN device {name!r}: {e}") from e
    return fd


class Relay:
    """The wire itself, run by ``python -m flyinghand.onboard.bench.wire`` (``FaultWire``
    starts it): packets between TUN fds ``a`` and ``b``, requests on ``control``."""

    def __init__(self, control: int, a: int, b: int, seed: int) -> None:
        self.faults = Faults()
        self.counts = {a: WireCounts(), b: WireCounts()}
        self._peer = {a: b, b: a}
        self._control, self._requests = serve_socket(control)
        self._rng = random.Random(seed)
        self._queue: list[tuple[float, int, int, bytes]] = []  # (due, seq, out fd, packet)
        self._last_due = {a: 0.0, b: 0.0}
        self._seq = 0
        self._late: deque[float] = deque(maxlen=500_000)

    def _arrive(self, fd: int, packet: bytes, now: float) -> None:
        f, c = self.faults, self.counts[fd]
        c.packets += 1
        c.bytes += len(packet)
        if f.partitioned or (f.loss > 0 and self._rng.random() < f.loss):
            c.dropped += 1
            return
        out = self._peer[fd]
        due = now + max(0.0, f.delay_s + self._rng.uniform(-f.jitter_s, f.jitter_s))
        due = max(due, self._last_due[out])  # in order, as on one link
        self._last_due[out] = due
        self._seq += 1
        heapq.heappush(self._queue, (due, self._seq, out, packet))

    def _answer(self) -> bool:
        """Serve one request from the bench; False when it has closed its end (stop)."""
        line = self._requests.readline()
        if not line:
            return False
        req = json.loads(line)
        if req.get("op") == "faults":
            self.faults = Faults(**req["faults"])
            reply: object = None
        elif req.get("op") == "counts":
            reply = {str(fd): asdict(c) for fd, c in self.counts.items()}
        else:  # take_lateness
            reply = list(self._late)
            self._late.clear()
        answer(self._control, reply)
        return True

    def run(self) -> None:
        take_realtime_priority(WIRE_RT_PRIORITY, "fault wire")
        ctl = self._control.fileno()
        watched = [*self._peer, ctl]
        while True:
            now = time.monotonic()
            while self._queue and self._queue[0][0] <= now:
                due, _, out, packet = heapq.heappop(self._queue)
                with contextlib.suppress(OSError):  # device down, queue full: a lost packet
                    os.write(out, packet)
                self._late.append(time.monotonic() - due)
            wait = min(0.05, self._queue[0][0] - now) if self._queue else 0.05
            ready, _, _ = select.select(watched, [], [], max(0.0, wait))
            now = time.monotonic()
            for fd in ready:
                if fd == ctl:
                    if not self._answer():
                        return
                    continue
                for _ in range(256):  # bounded: the queue is served between batches
                    try:
                        packet = os.read(fd, MTU + 64)
                    except BlockingIOError:
                        break
                    except OSError:
                        return  # the device is gone: so is the wire
                    self._arrive(fd, packet, now)


class RemoteFaults(Faults):
    """``Faults`` whose every change reaches the relay before the assignment returns."""

    def __init__(self, send: Callable[[dict], object]) -> None:
        super().__init__()
        object.__setattr__(self, "_send", send)  # after __init__: the relay starts at Faults()

    def __setattr__(self, name: str, value: object) -> None:
        object.__setattr__(self, name, value)
        send = self.__dict__.get("_send")
        if send is not None:
            now = {f.name: getattr(self, f.name) for f in fields(Faults)}
            send({"op": "faults", "faults": now})


class FaultWire:
    """Relays packets between TUN fds ``a`` and ``b`` with ``faults`` applied, in a process of
    its own (``Relay``); set ``faults`` fields at any time."""

    def __init__(self, a: int, b: int, *, seed: int = 0) -> None:
        self._relay = ChildProcess(
            __name__, (str(a), str(b), str(seed)), what="the fault wire", pass_fds=(a, b)
        )
        self.faults = RemoteFaults(self._relay.call)

    @property
    def counts(self) -> dict[int, WireCounts]:
        """Packets per input fd so far."""
        got = self._relay.call({"op": "counts"})
        return {int(fd): WireCounts(**c) for fd, c in got.items()}

    def take_lateness(self) -> list[float]:
        """Seconds each packet left after its due time, since the last call."""
        return self._relay.call({"op": "take_lateness"})

    def close(self) -> None:
        self._relay.close(timeout_s=5)


def main() -> None:
    Relay(*map(int, sys.argv[1:5])).run()


if __name__ == "__main__":
    main()
