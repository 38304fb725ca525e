"""Two ground stations, one vehicle, two browsers: the second station's operator sees who
flies it and takes over only with Take control; the first is then told (as ``flyinghand sim``
and ``flyinghand ground`` run, driven by real clicks)."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

import pytest
from flyinghand.shared.transport import free_loopback_endpoint
from flyinghand.webui.browser import launch_chromium

ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts"
pytestmark = [pytest.mark.browser]
CLI = [sys.executable, "-m", "flyinghand.groundstation.cli"]


def _port() -> int:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _url(proc: subprocess.Popen, timeout_s: float = 90.0) -> str:
    """The URL the station prints once it serves (its other output is passed through)."""
    import threading

    found: list[str] = []

    def read() -> None:
        for line in proc.stdout:
            if line.startswith("ground station: open ") and not found:
                found.append(line.split("open ", 1)[1].strip())

    threading.Thread(target=read, daemon=True).start()
    deadline = time.monotonic() + timeout_s
    while not found and time.monotonic() < deadline and proc.poll() is None:
        time.sleep(0.1)
    assert found, f"no station URL within {timeout_s} s (exit {proc.poll()})"
    return found[0]


def _hold(page, label: str, seconds: float = 1.4) -> None:
    box = page.get_by_role("button", name=label, exact=True).bounding_box()
    page.mouse.move(box["x"] + box["width"] / 2, box["y"] + box["height"] / 2)
    page.mouse.down()
    time.sleep(seconds)
    page.mouse.up()


def test_a_second_station_takes_over_the_vehicle_only_by_take_control():
    endpoint = free_loopback_endpoint()
    pa, pb = _port(), _port()
    common = ["--no-cameras"]
    sim = subprocess.Popen(
        [*CLI, "sim", *common, "--listen", endpoint, "--port", str(pa), "--token", "tokenA-12345"],
        stdout=subprocess.PIPE,
        text=True,
    )
    ground = subprocess.Popen(
        [*CLI, "ground", "--connect", endpoint, "--port", str(pb), "--token", "tokenB-12345"],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        from playwright.sync_api import sync_playwright

        with sync_playwright() as pw:
            browser = launch_chromium(pw, nice=5)
            a = browser.new_page(viewport={"width": 1280, "height": 720})
            a.goto(_url(sim))
            a.get_by_text("you have control").wait_for(timeout=90_000)
            a.get_by_role("button", name="DISARMED", exact=True).wait_for(timeout=60_000)
            _hold(a, "Arm + take off (hold 1 s)")  # station A's first command takes the vehicle
            a.get_by_role("button", name="HOVER", exact=True).wait_for(timeout=20_000)

            b = browser.new_page(viewport={"width": 1280, "height": 720})
            b.goto(_url(ground))
            b.get_by_text("you have control").wait_for(timeout=90_000)
            b.get_by_text("NOT IN CONTROL", exact=False).wait_for(timeout=20_000)
            # The status bar agrees with the banner: the vehicle's control is elsewhere.
            b.get_by_text("(not this station)", exact=False).wait_for(timeout=20_000)
            assert a.get_by_text("NOT IN CONTROL", exact=False).count() == 0
            assert a.get_by_text("(not this station)", exact=False).count() == 0
            ARTIFACTS.mkdir(exist_ok=True)
            b.screenshot(path=str(ARTIFACTS / "takeover_1_second_station.png"))

            b.get_by_role("button", name="Take control", exact=True).click()
            a.get_by_text("NOT IN CONTROL", exact=False).wait_for(timeout=20_000)
            b.get_by_text("NOT IN CONTROL", exact=False).wait_for(state="detached", timeout=20_000)
            a.screenshot(path=str(ARTIFACTS / "takeover_2_first_station_told.png"))
            # A's Take control takes it back: the handshake works both ways.
            a.get_by_role("button", name="Take control", exact=True).click()
            b.get_by_text("NOT IN CONTROL", exact=False).wait_for(timeout=20_000)
            browser.close()
    finally:
        for p in (ground, sim):
            p.terminate()
            try:
                p.wait(15)
            except subprocess.TimeoutExpired:
                p.kill()
    assert sim.returncode in (0, -15) and ground.returncode in (0, -15)
