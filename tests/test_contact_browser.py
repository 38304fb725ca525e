"""The contact guard as a watching operator sees it: ``flyinghand sim`` on peg-in-hole, its
station open in Chromium without the token, and a pilot over Zenoh (``groundstation/fly.py``)
driving the peg 3 cm beside the hole. Onboard holds the tool on the face and says so; the
station shows it, and names the pilot that has control."""

from __future__ import annotations

import subprocess
import sys
import threading
import time
from pathlib import Path

import pytest
from flyinghand.groundstation.fly import LinkRunner
from flyinghand.groundstation.link import VehicleLink
from flyinghand.groundstation.pilots import scripted_pilot
from flyinghand.onboard.twin.tasks import make_task
from flyinghand.shared.transport import TransportConfig, free_loopback_endpoint
from flyinghand.webui.browser import launch_chromium
from test_contact import Aside
from test_takeover_browser import _port, _url

ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts"
pytestmark = [pytest.mark.browser, pytest.mark.slow]
SEED = 5003
HELD = "tool blocked: held at the contact"


@pytest.mark.timeout(300)
def test_a_watching_station_shows_the_tool_held_at_the_contact():
    endpoint = free_loopback_endpoint()
    cmd = [sys.executable, "-m", "flyinghand.groundstation.cli", "sim", "--no-cameras"]
    cmd += ["--contact-guard"]  # opt-in (contact.py): handed on to the vehicle process
    cmd += ["--scene", "peg_in_hole", "--seed", str(SEED), "--listen", endpoint]
    sim = subprocess.Popen(
        [*cmd, "--port", str(_port()), "--token", "watch-token-123"],
        stdout=subprocess.PIPE,
        text=True,
    )
    flown: dict[str, object] = {}

    def fly() -> None:
        link = VehicleLink(TransportConfig(connect=(endpoint,)), source="fly/aside")
        pilot = Aside(scripted_pilot(make_task("peg_in_hole", SEED), SEED), 0.03)
        runner = LinkRunner(link, pilot, task="peg_in_hole", task_seed=SEED, time_limit_s=25)
        try:
            flown["result"] = runner.run()
        finally:
            link.stop_targets()
            link.send_mode("hold")
            time.sleep(0.3)
            link.close()

    try:
        from playwright.sync_api import sync_playwright

        url = _url(sim).split("?")[0]  # without the token: watch-only
        with sync_playwright() as pw:
            browser = launch_chromium(pw, nice=5)
            page = browser.new_page(viewport={"width": 1280, "height": 800})
            page.goto(url)
            page.get_by_text("watch-only", exact=False).first.wait_for(timeout=90_000)
            pilot = threading.Thread(target=fly, daemon=True)
            pilot.start()
            page.get_by_text("(not this station)", exact=False).wait_for(timeout=60_000)
            page.get_by_text(HELD, exact=False).wait_for(timeout=90_000)
            ARTIFACTS.mkdir(exist_ok=True)
            page.screenshot(path=str(ARTIFACTS / "contact_guard_held.png"))
            # This station sent no target: it has no command->ack latency of its own to show
            # (it once showed the other pilot's acks against its own clock, 11 s).
            assert page.get_by_text("command→ack", exact=False).count() == 0
            pilot.join(90)
            browser.close()
    finally:
        sim.terminate()
        try:
            sim.wait(20)
        except subprocess.TimeoutExpired:
            sim.kill()
    result = flown["result"]
    assert not result.success and not result.faulted, result  # held on the face, no failsafe
    assert result.rejections == []
