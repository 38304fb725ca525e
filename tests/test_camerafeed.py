"""The camera feed server against a websocket client speaking the page worker's protocol."""

from __future__ import annotations

import threading
import time

import cv2
import numpy as np
import pytest
from conftest import wait_for
from flyinghand.shared import messages as msg
from flyinghand.webui.camerafeed import CameraFeedServer
from flyinghand.webui.frametag import read_tag
from websockets.exceptions import InvalidStatus
from websockets.sync.client import connect

CAMERAS = ("base", "ee")


def _jpeg() -> bytes:
    ok, buf = cv2.imencode(".jpg", np.full((48, 64, 3), 128, np.uint8))
    assert ok
    return buf.tobytes()


class Cameras:
    """The newest frame of each camera, as the link holds them; ``capture`` makes a new one."""

    def __init__(self) -> None:
        self.frames: dict[str, msg.CameraFrame] = {}
        self.seq = 0
        self.jpeg = _jpeg()

    def capture(self) -> int:
        self.seq += 1
        for name in CAMERAS:
            self.frames[name] = msg.CameraFrame(
                seq=self.seq,
                stamp=0.0,
                camera=name,
                width=64,
                height=48,
                jpeg=self.jpeg,
                capture_stamp=0.0,
                capture_unix_s=time.time(),
            )
        return self.seq

    def newest(self, name: str) -> msg.CameraFrame | None:
        return self.frames.get(name)


@pytest.fixture
def feeds():
    cams = Cameras()
    server = CameraFeedServer(cams.newest, CAMERAS)
    try:
        yield server, cams
    finally:
        server.close()


def _recv_frames(ws, n: int, timeout: float = 2.0) -> dict[str, int]:
    """camera -> seq of the next ``n`` frames."""
    got = {}
    for _ in range(n):
        cam, seq, _ = read_tag(ws.recv(timeout=timeout))
        got[cam] = seq
    return got


def test_one_frame_in_flight_then_the_newest(feeds):
    server, cams = feeds
    cams.capture()
    with connect(f"ws://127.0.0.1:{server.port}/cameras?client=7") as ws:
        assert _recv_frames(ws, 2) == {"base": 1, "ee": 1}
        for _ in range(5):  # the vehicle goes on capturing: nothing more until it is shown
            cams.capture()
        with pytest.raises(TimeoutError):
            ws.recv(timeout=0.3)
        ws.send("base:1:42.5")
        assert _recv_frames(ws, 1) == {"base": 6}  # the newest, not the backlog
        gates = server.gates(7)
        assert gates is not None and gates["base"].latency_p50_ms() == 42.5
        assert gates["ee"].shown == 0
    wait_for(lambda: server.gates(7) is None, 5, "the viewer gone with its socket")


def test_an_unanswered_frame_is_followed_by_the_newest_after_the_timeout(feeds):
    server, cams = feeds
    cams.capture()
    with connect(f"ws://127.0.0.1:{server.port}/cameras?client=1") as ws:
        _recv_frames(ws, 2)
        seq = cams.capture()
        t0 = time.monotonic()
        assert _recv_frames(ws, 2) == {"base": seq, "ee": seq}
        assert 0.4 < time.monotonic() - t0 < 1.5  # FrameGate's 0.5 s


def test_nonsense_from_a_page_is_counted_and_changes_nothing(feeds):
    server, cams = feeds
    cams.capture()
    with connect(f"ws://127.0.0.1:{server.port}/cameras?client=3") as ws:
        _recv_frames(ws, 2)
        for bad in ("hello", "base:x:1", "nocam:1:1.0", b"\x00\x01"):
            ws.send(bad)
        wait_for(lambda: server.viewers[3].bad_acks == 4, 5, "four bad acknowledgements")
        ws.send("ee:1:10.0")  # and a good one still works
        cams.capture()
        assert _recv_frames(ws, 1) == {"ee": 2}


def test_a_wrong_address_is_refused_with_a_reason(feeds):
    server, _ = feeds
    for path, status, reason in (
        ("/video", 404, "camera feeds are at /cameras"),
        ("/cameras", 400, "needs ?client="),
        ("/cameras?client=abc", 400, "needs ?client="),
    ):
        with pytest.raises(InvalidStatus) as e:
            connect(f"ws://127.0.0.1:{server.port}{path}")
        assert e.value.response.status_code == status
        assert reason in e.value.response.body.decode()


def test_no_frames_until_the_vehicle_sends_some_and_a_closed_server_stops_the_feed(feeds):
    server, cams = feeds
    with connect(f"ws://127.0.0.1:{server.port}/cameras?client=2") as ws:
        with pytest.raises(TimeoutError):
            ws.recv(timeout=0.3)
        cams.capture()
        _recv_frames(ws, 2)
        done = threading.Event()
        threading.Thread(target=lambda: (server.close(), done.set()), daemon=True).start()
        assert done.wait(10), "the feed server did not close within 10 s"
