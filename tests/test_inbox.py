"""The onboard inbox: bounded per key, oversize payloads dropped unread, rejections limited."""

import time

import pytest
from flyinghand.onboard.inbox import Inbox, RejectionLimiter
from flyinghand.shared.messages import MAX_COMMAND_BYTES
from flyinghand.shared.transport import TransportConfig, open_session

KEY = "flyinghand/test/cmd/ee_target"


def test_submissions_keep_the_newest_and_count_the_rest():
    box = Inbox({KEY: 4})
    for i in range(10):
        box.submit(KEY, bytes([i]))
    assert box.drain() == {KEY: [bytes([i]) for i in range(6, 10)]}
    assert box.shed == 6
    assert box.drain() == {KEY: []}


def test_oversize_payloads_are_counted_and_never_returned():
    box = Inbox({KEY: 8})
    box.submit(KEY, b"x" * (MAX_COMMAND_BYTES + 1))
    box.submit(KEY, b"ok")
    assert box.drain()[KEY] == [b"ok"]
    assert box.oversize == 1


def test_an_unknown_key_is_named():
    with pytest.raises(KeyError, match="not a command key"):
        Inbox({KEY: 1}).submit("flyinghand/test/cmd/other", b"")


def test_over_zenoh_a_tick_takes_at_most_its_capacity_and_notices_a_full_ring():
    session = open_session(TransportConfig())
    box = Inbox({KEY: 16})
    box.attach(session)
    try:
        pub = session.declare_publisher(KEY)
        for i in range(100):
            pub.put(i.to_bytes(2, "big"))
        pub.put(b"y" * (MAX_COMMAND_BYTES + 10))
        time.sleep(0.3)  # local delivery is immediate; leave margin on a loaded machine
        got = box.drain()[KEY]
        # The ring kept the newest 16 (the oversize one among them, counted and dropped).
        assert got == [i.to_bytes(2, "big") for i in range(85, 100)]
        assert box.oversize == 1
        assert box.overflows == 1
        assert box.drain()[KEY] == []
        assert box.overflows == 1
    finally:
        box.close()
        session.close()


def test_one_rejection_per_key_and_code_per_period_with_the_count_held_back():
    lim = RejectionLimiter(period_s=0.5)
    assert lim.admit(KEY, "malformed", 0.0) == 0
    assert lim.admit(KEY, "malformed", 0.1) is None
    assert lim.admit(KEY, "malformed", 0.2) is None
    assert lim.admit(KEY, "not_finite", 0.2) == 0  # another code: its own budget
    assert lim.admit("other/key", "malformed", 0.2) == 0  # another key too
    assert lim.admit(KEY, "malformed", 0.5) == 2
    assert lim.admit(KEY, "malformed", 0.6) is None
    assert lim.suppressed == 3
