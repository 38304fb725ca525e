"""The onboard outbox: the loop hands messages over and returns, whatever the network does."""

import threading
import time

from flyinghand.onboard.outbox import STATUS_QUEUE, Outbox


class BlockingPut:
    """A put that blocks until released, as Zenoh's does on a congested link."""

    def __init__(self) -> None:
        self.release = threading.Event()
        self.entered = threading.Event()
        self.sent: list[bytes] = []

    def __call__(self, payload: bytes) -> None:
        self.entered.set()
        assert self.release.wait(10), "never released"
        self.sent.append(payload)


def _wait(predicate, timeout=5.0):
    deadline = time.monotonic() + timeout
    while not predicate():
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.005)


def test_a_blocked_put_does_not_block_the_caller_and_the_newest_state_wins():
    put = BlockingPut()
    box = Outbox()
    box.add("state", "fast", put)
    box.start()
    box.offer("state", b"s0")
    box.flush()
    assert put.entered.wait(5)  # the publisher is now stuck in a put
    t0 = time.perf_counter()
    for i in range(1, 1001):
        box.offer("state", f"s{i}".encode())
        box.flush()
    assert time.perf_counter() - t0 < 1.0  # 1000 hand-overs while the put is blocked
    put.release.set()
    _wait(lambda: put.sent[-1:] == [b"s1000"])
    assert put.sent == [b"s0", b"s1000"]
    assert box.superseded == 999
    box.close()


def test_statuses_queue_in_order_and_rejections_are_dropped_first():
    put = BlockingPut()
    box = Outbox()
    box.add("status", "status", put)
    box.start()
    box.enqueue("status", b"first", important=True)
    box.flush()
    assert put.entered.wait(5)
    box.enqueue("status", b"mode changed", important=True)
    for i in range(STATUS_QUEUE + 10):
        box.enqueue("status", f"rejected {i}".encode(), important=False)
    box.enqueue("status", b"e-stop", important=True)
    assert box.dropped == 12  # the oldest rejections made room, one for each extra message
    put.release.set()
    box.flush()
    _wait(lambda: put.sent[-1:] == [b"e-stop"])
    assert put.sent[:3] == [b"first", b"mode changed", b"rejected 12"]
    assert len(put.sent) == 1 + STATUS_QUEUE
    box.close()


def test_when_only_important_statuses_wait_a_rejection_is_the_one_dropped():
    put = BlockingPut()
    box = Outbox()
    box.add("status", "status", put)
    box.start()
    box.enqueue("status", b"first", important=True)
    box.flush()
    assert put.entered.wait(5)
    for i in range(STATUS_QUEUE):
        box.enqueue("status", f"event {i}".encode(), important=True)
    box.enqueue("status", b"late rejection", important=False)
    assert box.dropped == 1
    put.release.set()
    box.flush()
    _wait(lambda: len(put.sent) == 1 + STATUS_QUEUE)
    assert b"late rejection" not in put.sent
    box.close()


def test_close_sends_what_is_waiting():
    sent: list[bytes] = []
    box = Outbox()
    box.add("status", "status", sent.append)
    box.add("state", "fast", sent.append)
    box.start()
    box.enqueue("status", b"landed", important=True)
    box.offer("state", b"last state")
    box.close()  # no flush: closing wakes the publishers and they drain first
    assert sorted(sent) == [b"landed", b"last state"]
