"""``flyinghand bench latency``: gizmo update in the browser -> target accepted onboard, and
camera frames delivered into the browser, on loopback.

The onboard service (twin, realtime, cameras at 30 Hz) runs as its own process, the ground
station in this one, the operator's browser is headless Chromium. Latency is measured from the
moment the test hands the gizmo message to the page until this process sees the onboard
state acknowledge that target (``target_ack_seq``): one browser->station hop, one Zenoh hop,
the onboard tick that accepts it (<= 10 ms), and the state message back — an upper bound on
gizmo -> onboard-applied.
"""

from __future__ import annotations

import argparse
import os
import socket
import subprocess
import time

import numpy as np
from flyinghand.shared.benchreport import percentiles, report
from flyinghand.shared.messages import Mode

_SEND = """([p]) => window.__viserMutable.sendMessage({type: "TransformControlsUpdateMessage",
  name: "/target", wxyz: [1, 0, 0, 0], position: p, owner: ""})"""

# Counts frames the browser actually decoded: each camera <img> gets a new blob src per frame.
_COUNT_FRAMES = """() => {
  window.__fhFrames = {};
  const seen = new WeakMap();
  setInterval(() => {
    document.querySelectorAll("img").forEach((img, i) => {
      if (!img.src.startsWith("blob:") || !img.complete || img.naturalWidth < 640) return;
      if (seen.get(img) !== img.src) {
        seen.set(img, img.src);
        window.__fhFrames[i] = (window.__fhFrames[i] || 0) + 1;
      }
    });
  }, 2);
}"""


def _wait(predicate, timeout: float, what: str) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.001)
    raise TimeoutError(f"timed out after {timeout} s waiting for {what}")


def run_bench_latency(args: argparse.Namespace) -> int:
    from flyinghand.groundstation.link import VehicleLink
    from flyinghand.shared.transport import TransportConfig
    from flyinghand.shared.vehicle import load_vehicle_params
    from flyinghand.webui.app import onboard_command
    from flyinghand.webui.browser import launch_chromium
    from flyinghand.webui.station import GroundStation
    from playwright.sync_api import sync_playwright

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        endpoint = f"tcp/127.0.0.1:{s.getsockname()[1]}"
    onboard = subprocess.Popen(
        onboard_command(
            "--listen",
            endpoint,
            "--start",
            "hover",
            "--camera-rate",
            "30",
            "--controller",
            args.controller,
        ),
        stdout=subprocess.DEVNULL,
    )
    os.nice(5)  # everything below yields to the onboard loop (see tests/test_webui_browser.py)
    link = VehicleLink(TransportConfig(connect=(endpoint,)))
    station = GroundStation(
        link, load_vehicle_params(), token="bench-token-123", port=0, rate_hz=args.ui_rate
    )
    station.start()
    latencies: list[float] = []
    lost = holds = 0
    try:
        _wait(lambda: link.state.latest is not None, 60, "vehicle state")
        with sync_playwright() as pw:
            browser = launch_chromium(pw, nice=args.browser_nice)
            page = browser.new_page(viewport={"width": 480, "height": 360})
            page.goto(station.url)
            page.get_by_text("you have control").wait_for(timeout=30_000)
            page.get_by_role("button", name="Track target", exact=True).click()
            _wait(lambda: link.state.latest.mode == Mode.TRACKING, 10, "TRACKING")
            centre = np.array(link.state.latest.ee_pos)
            # Camera delivery into the browser over a fixed window.
            page.evaluate(_COUNT_FRAMES)
            time.sleep(1.0)
            f0 = page.evaluate("() => ({...window.__fhFrames})")
            t0 = time.monotonic()
            time.sleep(args.camera_seconds)
            f1 = page.evaluate("() => ({...window.__fhFrames})")
            cam_window = time.monotonic() - t0
            rates = sorted(
                ((int(k), (f1[k] - f0.get(k, 0)) / cam_window) for k in f1), key=lambda kv: kv[0]
            )
            for i in range(args.commands):
                if link.state.latest.mode == Mode.HOLD:
                    # A starved ground station let the target go stale: the onboard failsafe
                    # held. Resume, as an operator would, and count it.
                    holds += 1
                    link.send_mode("track")
                    _wait(lambda: link.state.latest.mode == Mode.TRACKING, 5, "TRACKING")
                if lost > max(20, args.commands // 10):
                    raise RuntimeError(f"{lost} of {i} gizmo updates were never acknowledged")
                goal = centre + 0.02 * np.array([np.sin(0.1 * i), np.cos(0.1 * i), 0.0])
                before = station.last_gizmo_seq
                t = time.perf_counter()
                page.evaluate(_SEND, [goal.tolist()])
                try:
                    _wait(lambda b=before: station.last_gizmo_seq > b, 5, "the gizmo update")
                    seq = station.last_gizmo_seq
                    _wait(lambda s=seq: link.state.latest.target_ack_seq >= s, 5, "the ack")
                except TimeoutError:
                    lost += 1  # counted, not hidden: a saturated machine drops or stalls some
                    continue
                latencies.append((time.perf_counter() - t) * 1e3)
            browser.close()
    finally:
        station.close()
        link.close()
        onboard.terminate()
        onboard.wait(timeout=10)
    figures = {
        "commands": len(latencies),
        "commands_lost": lost,
        "failsafe_holds": holds,
        **percentiles(latencies, "gizmo_to_onboard_ack", "ms"),
    }
    for n, (_, rate) in enumerate(rates[:2]):
        figures[f"camera{n}_browser_frames_per_s"] = rate
    report("latency", figures, args.json)
    return 0
