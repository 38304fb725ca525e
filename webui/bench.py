"""``flyinghand bench latency``: gizmo update -> target accepted onboard, and camera capture ->
frame decoded in the browser, on loopback.

The onboard service (twin, realtime, both cameras 640x480 at 30 Hz) runs as its own process,
the ground station in this one, the operator's client is headless Chromium (``--client
browser``) or a bare websocket client speaking viser's protocol (``--client ws``: the same
messages with no page to render, which isolates the ground-station path from a software-WebGL
browser competing for the CPU).

Gizmo latency runs from the wall-clock instant the client hands the gizmo message to its
websocket (stamped inside the page) until the ground station receives the first onboard state
that acknowledges that target (``target_ack_seq``): client -> station, station -> Zenoh ->
onboard tick that accepts it (<= 10 ms), and the state message back — an upper bound on gizmo ->
onboard-applied. ``station_to_ack`` is the second part alone (the ground's command -> ack).

Camera latency runs from the twin's capture (wall clock, taken when the renderer is handed the
state) until the page's camera worker has decoded the frame and drawn it into its canvas
(``webui/camerafeed.py``; the frame is identified by the tag the station writes into the
JPEG's comment segment). The feed server sends each browser a frame only when it has drawn
the previous one (``FrameGate``), so a slow browser gets fewer, fresh frames rather than a
queue.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import threading
import time
from collections.abc import Callable, Iterator

import msgspec
import numpy as np
from flyinghand.shared.benchreport import percentiles, report
from flyinghand.shared.messages import Mode
from flyinghand.shared.waiting import wait_until
from flyinghand.webui.gizmo import owner_scope
from flyinghand.webui.station import CAMERAS

_SEND = """([p, owner]) => { const t = performance.timeOrigin + performance.now();
  window.__viserMutable.sendMessage({type: "TransformControlsUpdateMessage",
    name: "/target", wxyz: [1, 0, 0, 0], position: p, owner: owner});
  return t; }"""


POLL_S = 0.001
"""Waits poll every millisecond: they stand between the latencies this bench measures."""

# The viewer's WebGL canvas (the only large one) hidden: what the software renderer costs.
_HIDE_3D = """() => document.querySelectorAll("canvas").forEach((c) => {
  if (c.width > 300) c.parentElement.style.display = "none"; })"""


@contextlib.contextmanager
def _sim_session(args: argparse.Namespace) -> Iterator[tuple]:
    """Onboard service as a child process, link and ground station in this one."""
    from flyinghand.groundstation.link import VehicleLink
    from flyinghand.shared.transport import TransportConfig
    from flyinghand.shared.vehicle import load_vehicle_params
    from flyinghand.webui.app import onboard_process
    from flyinghand.webui.station import GroundStation

    opts = ("--start", "hover", "--camera-rate", "30", "--controller", args.controller)
    with onboard_process(*opts, quiet=True) as (_, endpoint):
        os.nice(5)  # everything below yields to the onboard loop (see test_webui_browser.py)
        link = VehicleLink(TransportConfig(connect=(endpoint,)))
        station = GroundStation(
            link, load_vehicle_params(), token="bench-token-123", port=0, rate_hz=args.ui_rate
        )
        station.start()
        try:
            wait_until(lambda: link.state.latest is not None, 60, "vehicle state", interval=POLL_S)
            yield link, station
        finally:
            station.close()
            link.close()


def _track(link, station, timeout: float = 30.0) -> None:
    """Ask for TRACKING until onboard grants it: on a starved machine the anchoring target can
    arrive late, and onboard rightly refuses 'track' without a fresh one."""
    deadline = time.monotonic() + timeout
    while True:
        station.start_tracking()
        try:
            wait_until(
                lambda: link.state.latest.mode == Mode.TRACKING, 2.0, "TRACKING", interval=POLL_S
            )
            return
        except TimeoutError:
            if time.monotonic() > deadline:
                raise TimeoutError(f"onboard did not enter TRACKING within {timeout} s") from None


def _gizmo_latency(
    link, station, send: Callable[[list[float]], float], commands: int
) -> dict[str, float]:
    """Time ``commands`` gizmo updates; ``send`` returns its wall-clock send time (ms)."""
    centre = np.array(link.state.latest.ee_pos)
    latencies: list[float] = []
    lost = holds = 0
    link.latency.samples.clear()
    for i in range(commands):
        if link.state.latest.mode == Mode.HOLD:
            # A starved ground station let the target go stale: the onboard failsafe held.
            # Resume, as an operator would, and count it.
            holds += 1
            _track(link, station)
        if lost > max(20, commands // 10):
            raise RuntimeError(f"{lost} of {i} gizmo updates were never acknowledged")
        goal = centre + 0.02 * np.array([np.sin(0.1 * i), np.cos(0.1 * i), 0.0])
        before = station.last_gizmo_seq
        sent_ms = send(goal.tolist())
        try:
            wait_until(
                lambda b=before: station.last_gizmo_seq > b, 5, "the gizmo update", interval=POLL_S
            )
            seq = station.last_gizmo_seq
            wait_until(
                lambda s=seq: link.latency.first_ack_at_or_after(s) is not None,
                5,
                "the ack",
                interval=POLL_S,
            )
        except TimeoutError:
            lost += 1  # counted, not hidden: a saturated machine drops or stalls some
            continue
        arrival = link.latency.first_ack_at_or_after(seq)
        unix_offset = time.time() - link.now()  # the link's clock -> wall clock, now
        latencies.append(1e3 * (arrival + unix_offset) - sent_ms)
    return {
        "commands": len(latencies),
        "commands_lost": lost,
        "failsafe_holds": holds,
        **percentiles(latencies, "gizmo_to_onboard_ack", "ms"),
        **percentiles(list(link.latency.samples), "station_to_ack", "ms"),
    }


def _camera_figures(page, link, seconds: float) -> dict[str, float]:
    """Frames the page drew (its camera worker records each, by its tag) over
    ``seconds``, against the frames that reached the ground station meanwhile."""
    n0 = page.evaluate("() => window.__fhFrames.length")
    arrived0 = {cam: link.cameras[cam].count for cam in CAMERAS}
    t0 = time.monotonic()
    time.sleep(seconds)
    records = page.evaluate(f"() => window.__fhFrames.slice({n0})")
    window = time.monotonic() - t0
    figures: dict[str, float] = {}
    for cam in CAMERAS:
        rows = [r for r in records if r[0] == cam]
        if len(rows) < 2:
            raise RuntimeError(f"the browser decoded {len(rows)} frames of camera {cam!r}")
        latency = [r[3] - r[2] for r in rows]
        figures[f"{cam}_station_frames_per_s"] = (link.cameras[cam].count - arrived0[cam]) / window
        figures[f"{cam}_browser_frames_per_s"] = len(rows) / window
        figures.update(percentiles(latency, f"{cam}_capture_to_decoded", "ms", (50, 95)))
    return figures


def _browser_run(args, link, station) -> dict[str, float]:
    from flyinghand.webui.browser import launch_chromium
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        browser = launch_chromium(pw, nice=args.browser_nice)
        try:
            page = browser.new_page(viewport={"width": 960, "height": 720})
            page.goto(station.url + (f"&fixedDpr={args.dpr}" if args.dpr else ""))
            page.get_by_text("you have control").wait_for(timeout=30_000)
            if args.hide_3d:
                page.evaluate(_HIDE_3D)
            _track(link, station)
            figures = _camera_figures(page, link, args.camera_seconds)
            owner = owner_scope(station.lease.holder)  # the gizmo is in this page's scope
            figures.update(
                _gizmo_latency(
                    link, station, lambda p: page.evaluate(_SEND, [p, owner]), args.commands
                )
            )
        finally:
            browser.close()
    return figures


def _ws_run(args, link, station) -> dict[str, float]:
    """The browser's messages over a bare websocket: no page, no rendering."""
    import viser
    from websockets.exceptions import ConnectionClosed
    from websockets.sync.client import connect

    before = set(station.panels)
    ws = connect(
        f"ws://{station.host}:{station.port}", subprotocols=[f"viser-v{viser.__version__}"]
    )

    def drain() -> None:  # the server's scene and GUI updates: read and dropped
        with contextlib.suppress(ConnectionClosed, OSError):
            while True:
                ws.recv()

    threading.Thread(target=drain, daemon=True).start()
    # viser counts a client as connected once it reports its viewer camera, as a page does.
    camera = {"wxyz": [1.0, 0.0, 0.0, 0.0], "position": [3.0, 3.0, 2.0], "fov": 1.0}
    camera |= {"near": 0.01, "far": 100.0, "image_height": 480, "image_width": 640}
    camera |= {"look_at": [0.0, 0.0, 1.0], "up_direction": [0.0, 0.0, 1.0]}
    ws.send(msgspec.msgpack.encode({"type": "ViewerCameraMessage", **camera}))
    try:
        wait_until(
            lambda: set(station.panels) - before,
            10,
            "the websocket client's panel",
            interval=POLL_S,
        )
        (client_id,) = set(station.panels) - before
        station.lease.acquire(client_id, station.lease.token, take_over=True)
        station.gizmo.attach(client_id)
        _track(link, station)

        def send(p: list[float]) -> float:
            t = time.time() * 1e3
            ws.send(
                msgspec.msgpack.encode(
                    {
                        "type": "TransformControlsUpdateMessage",
                        "name": "/target",
                        "wxyz": [1.0, 0.0, 0.0, 0.0],
                        "position": p,
                        "owner": owner_scope(client_id),
                    }
                )
            )
            return t

        return _gizmo_latency(link, station, send, args.commands)
    finally:
        ws.close()


def run_bench_latency(args: argparse.Namespace) -> int:
    with _sim_session(args) as (link, station):
        run = _browser_run if args.client == "browser" else _ws_run
        figures = run(args, link, station)
    hidden = args.hide_3d and args.client == "browser"
    variant = args.client + (", 3D view hidden" if hidden else "")
    report(f"latency ({variant} client)", figures, args.json)
    return 0
