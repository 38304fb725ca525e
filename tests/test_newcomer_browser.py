"""The README's Quickstart as a new operator follows it, in a real browser.

`flyinghand sim` exactly as the README runs it (only the ports are free ones, so tests can run
beside a flying sim), the printed URL opened in headless Chromium at 1280x720, and only what a
person does there: real mouse presses held on the hold-to-confirm buttons, a real drag of the
gizmo's arrow in the 3D view, clicks and keys. A second browser opens the URL without the token.
The test watches the vehicle through its own Zenoh subscriber (it never sends) and asserts what
an operator cares about: Track accepted on the first press, the EE follows a 0.3 m drag within
5 cm with no HOLD while dragging, Land and E-STOP work, the watch-only browser changes nothing
but can e-stop, and a dead onboard process shows LINK LOST. Screenshots of the four states go
to artifacts/ (newcomer_*.png).
"""

from __future__ import annotations

import math
import os
import re
import shutil
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from conftest import wait_for
from flyinghand.shared.messages import Mode, StatusCode
from flyinghand.webui.browser import CHROMIUM, launch_chromium

ARTIFACTS = Path(__file__).resolve().parents[1] / "artifacts"
VIEWPORT = {"width": 1024, "height": 640}
WATCHER_VIEWPORT = {"width": 800, "height": 500}
"""A second person's smaller window (a laptop beside the operator's): both pages render in
software here, each frame costs its pixels, and two full-size pages starved the station."""
DRAG_M = 0.3

pytestmark = [
    pytest.mark.browser,
    pytest.mark.slow,
    pytest.mark.skipif(
        shutil.which(CHROMIUM) is None, reason=f"{CHROMIUM} missing (apt-get install chromium)"
    ),
]


class Sim:
    """`flyinghand sim` as a child process, its output kept (printed when a test fails)."""

    def __init__(self, port: int, endpoint: str) -> None:
        cmd = [sys.executable, "-m", "flyinghand.groundstation.cli", "sim"]
        cmd += ["--port", str(port), "--listen", endpoint]
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
        )
        self.lines: list[str] = []
        self.url: str | None = None
        self._reader = threading.Thread(target=self._read, daemon=True)
        self._reader.start()

    def _read(self) -> None:
        assert self.proc.stdout is not None
        for line in self.proc.stdout:
            self.lines.append(line)
            m = re.search(r"ground station: open (http\S+)", line)
            if m:
                self.url = m.group(1)

    def onboard_pid(self) -> int:
        kids = Path(f"/proc/{self.proc.pid}/task/{self.proc.pid}/children").read_text().split()
        for pid in kids:
            if b"onboard" in Path(f"/proc/{pid}/cmdline").read_bytes():
                return int(pid)
        raise AssertionError(f"no onboard child of flyinghand sim (children {kids})")

    def stop(self) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=30)
            except subprocess.TimeoutExpired:
                self.proc.kill()
                self.proc.wait(timeout=10)
        self._reader.join(timeout=5)


class Watcher:
    """The vehicle as a subscriber sees it: every state's mode, and every status."""

    def __init__(self, endpoint: str) -> None:
        from flyinghand.groundstation.link import VehicleLink
        from flyinghand.shared.transport import TransportConfig

        self.link = VehicleLink(TransportConfig(connect=(endpoint,)), source="newcomer-test")
        self.modes: list[tuple[float, Mode]] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self._thread.start()

    def _run(self) -> None:
        last = None
        while not self._stop.wait(0.01):
            s = self.link.state.latest
            if s is not None and s is not last:
                last = s
                if not self.modes or self.modes[-1][1] is not s.mode:
                    self.modes.append((time.monotonic(), s.mode))

    @property
    def state(self):
        return self.link.state.latest

    def mode(self) -> Mode | None:
        """The newest mode in the log ``modes_since`` reads (not the link's newest state, which
        the log records up to 10 ms later: a wait on that and then a time taken from it saw the
        state before as newer)."""
        return self.modes[-1][1] if self.modes else None

    def modes_since(self, t: float) -> set[Mode]:
        seen = {m for ts, m in self.modes if ts >= t}
        before = [m for ts, m in self.modes if ts < t]
        return seen | ({before[-1]} if before else set())

    def close(self) -> None:
        self._stop.set()
        self._thread.join(timeout=2)
        self.link.close()


def _centre(locator) -> tuple[float, float]:
    box = locator.bounding_box()
    assert box is not None, f"{locator} is not on the page"
    return box["x"] + box["width"] / 2, box["y"] + box["height"] / 2


def _hold(page, label: str, seconds: float = 1.6) -> None:
    """Press and hold a hold-to-confirm button with the mouse, as a person does."""
    button = page.get_by_role("button", name=label, exact=True)
    button.wait_for(timeout=10_000)
    x, y = _centre(button)
    page.mouse.move(x, y)
    page.mouse.down()
    time.sleep(seconds)
    page.mouse.up()


def _click(page, label: str, timeout_s: float = 10) -> None:
    button = page.get_by_role("button", name=label, exact=True)
    button.wait_for(timeout=timeout_s * 1000)
    x, y = _centre(button)
    page.mouse.click(x, y)


class View:
    """The 3D view's camera as the ground station sets it for a new browser (the station's
    initial camera, three.js's default 75 deg vertical field of view): world -> page pixels."""

    def __init__(self, page) -> None:
        from flyinghand.webui.station import INITIAL_CAMERA

        # One round trip for every canvas (feeds, plots, the 3D view): a locator call per
        # canvas took 10 s on a page busy rendering in software.
        boxes = page.evaluate(
            """() => [...document.querySelectorAll("canvas")].map((c) => {
                const r = c.getBoundingClientRect();
                return {x: r.x, y: r.y, width: r.width, height: r.height};
            })"""
        )
        self.box = max(boxes, key=lambda b: b["width"] * b["height"])
        self.eye = np.array(INITIAL_CAMERA.position)
        fwd = np.array(INITIAL_CAMERA.look_at) - self.eye
        self.fwd = fwd / np.linalg.norm(fwd)
        right = np.cross(self.fwd, INITIAL_CAMERA.up)
        self.right = right / np.linalg.norm(right)
        self.up = np.cross(self.right, self.fwd)
        self.f = (self.box["height"] / 2) / math.tan(INITIAL_CAMERA.fov / 2)

    def pixel(self, p: np.ndarray) -> tuple[float, float]:
        d = np.asarray(p) - self.eye
        z = d @ self.fwd
        x = self.box["x"] + self.box["width"] / 2 + self.f * (d @ self.right) / z
        y = self.box["y"] + self.box["height"] / 2 - self.f * (d @ self.up) / z
        return float(x), float(y)

    def inside(self, xy: tuple[float, float], margin: float = 20) -> bool:
        b = self.box
        return (
            b["x"] + margin < xy[0] < b["x"] + b["width"] - margin
            and b["y"] + margin < xy[1] < b["y"] + b["height"] - margin
        )


def _drag_arrow(page, view: View, origin: np.ndarray, scale: float, steps: int = 60) -> np.ndarray:
    """Drag the gizmo's arrow outwards along the world axis that shows longest on screen, by
    DRAG_M, slowly (3 s), as a person would; returns the axis. (The gizmo has one arrow per
    axis, on its + side.)"""
    best = None
    for a in np.eye(3)[:2]:  # x, y: a drag in z would be clamped by the ceiling or floor
        grab = origin + 0.85 * scale * a  # on the arrow's cone
        g, e = view.pixel(grab), view.pixel(grab + DRAG_M * a)
        length = math.dist(g, e)
        if view.inside(g) and view.inside(e) and (best is None or length > best[0]):
            best = (length, a, g, e)
    assert best is not None, "no gizmo arrow to grab inside the 3D view"
    _, a, (gx, gy), (ex, ey) = best
    page.mouse.move(gx, gy)
    page.mouse.down()
    for k in range(1, steps + 1):
        page.mouse.move(gx + (ex - gx) * k / steps, gy + (ey - gy) * k / steps)
        time.sleep(3.0 / steps)
    page.mouse.up()
    return a


def _shot(page, name: str) -> None:
    ARTIFACTS.mkdir(exist_ok=True)
    page.screenshot(path=str(ARTIFACTS / f"newcomer_{name}.png"))


@pytest.fixture
def sim(free_port):
    from flyinghand.webui.app import free_loopback_endpoint

    endpoint = free_loopback_endpoint()
    s = Sim(free_port, endpoint)
    watcher = None
    try:
        wait_for(lambda: s.url or s.proc.poll() is not None, 120, "the URL to open")
        assert s.url, f"flyinghand sim exited {s.proc.returncode}:\n{''.join(s.lines)}"
        watcher = Watcher(endpoint)
        yield s, watcher
    finally:
        if watcher is not None:
            watcher.close()
        s.stop()
        print("".join(s.lines[-60:]))


@pytest.mark.timeout(540)  # a slow page on this machine: each step has its own wait
def test_a_newcomer_flies_the_quickstart(sim):
    from playwright.sync_api import sync_playwright

    s, w = sim
    with sync_playwright() as pw:
        # Not niced, as a person's browser is not: the onboard loop and the target relay run
        # SCHED_FIFO and a browser cannot delay them. Niced to 15 beside the twin's renderers,
        # each of the page's input events waited ~1.7 s for a CPU and the flow outran the
        # test's time limit (two runs in 300 s: at the drag and the watch-only page).
        browser = launch_chromium(pw, nice=0)
        try:
            _fly(browser, s, w)
        finally:
            browser.close()


def _phase(t0: float, what: str) -> None:
    """Print how long the flow took to get here (on this machine a slow page is the usual
    cause of a timeout, and this says which step waited)."""
    print(f"[{time.monotonic() - t0:6.1f} s] {what}", flush=True)


def _fly(browser, s: Sim, w: Watcher) -> None:
    t0 = time.monotonic()
    page = browser.new_page(viewport=VIEWPORT)
    page.goto(s.url)
    page.get_by_text("you have control").wait_for(timeout=60_000)
    wait_for(lambda: w.mode() is Mode.DISARMED, 60, "the vehicle on the ground, disarmed")
    page.get_by_role("button", name="DISARMED", exact=True).wait_for(timeout=20_000)
    _shot(page, "1_default")
    _phase(t0, "page loaded, vehicle disarmed")

    # Arm + take off: press and hold 1 s.
    _hold(page, "Arm + take off (hold 1 s)")
    wait_for(lambda: w.mode() is Mode.HOVER, 10, "HOVER after the hold")
    wait_for(lambda: w.state.base_pos[2] > 0.9, 30, "the take-off")
    time.sleep(2.0)  # settled in the hover, as an operator would wait to see
    _phase(t0, "hovering")

    # Track target: accepted on the first press.
    _click(page, "Track target")
    wait_for(lambda: w.mode() is Mode.TRACKING, 5, "TRACKING on the first press of Track")
    t_track = time.monotonic()
    refused = [
        st for st in list(w.link.statuses) if not st.accepted and st.ref_key.endswith("mode")
    ]
    assert not refused, [(st.code, st.reason) for st in refused]
    page.get_by_role("button", name="TRACKING", exact=True).wait_for(timeout=10_000)
    time.sleep(1.0)
    _shot(page, "2_tracking")
    _phase(t0, "tracking")

    # Drag the gizmo's arrow 0.3 m in the 3D view: the EE follows, no HOLD on the way.
    from flyinghand.webui.scene import GIZMO_SCALE

    view = View(page)
    start = np.array(w.state.ee_target_pos)
    t_drag = time.monotonic()
    axis = _drag_arrow(page, view, start, GIZMO_SCALE, steps=6)

    def along() -> float:
        return float((np.array(w.state.ee_target_pos) - start) @ axis)

    try:
        wait_for(lambda: along() > DRAG_M - 0.05, 10, f"the target {DRAG_M} m along {axis}")
    except AssertionError as e:
        raise AssertionError(f"{e}: it moved {along():.3f} m, mode {w.mode()}") from None
    moved = along()
    print(f"a {DRAG_M} m drag moved the target {moved:.3f} m")
    wait_for(
        lambda: np.linalg.norm(np.array(w.state.ee_pos) - w.state.ee_target_pos) < 0.05,
        15,
        "the EE within 5 cm of the dragged target",
    )
    assert moved < DRAG_M + 0.08, f"the target moved {moved:.3f} m for a {DRAG_M} m drag"
    assert w.modes_since(t_drag) == {Mode.TRACKING}, w.modes_since(t_drag)
    assert w.modes_since(t_track) == {Mode.TRACKING}, "left TRACKING while the operator flew"
    _phase(t0, "dragged, the EE followed")

    # A second browser without the token watches: it changes nothing, but it can e-stop.
    t_watch, statuses_at_watch = time.monotonic(), w.link.status_total
    watcher_page = browser.new_context(viewport=WATCHER_VIEWPORT).new_page()
    # The 3D view at half resolution (viser's fixedDpr): the watcher's checks are of the panel,
    # and a second full page rendering in software starved both here (125 s runs under load).
    watcher_page.goto(s.url.split("?")[0] + "?fixedDpr=0.5")
    watcher_page.get_by_text("watch-only").first.wait_for(timeout=90_000)
    _phase(t0, "the watch-only browser loaded")
    target = np.array(w.state.ee_target_pos)
    for label in ("Track target", "Hold", "Land (hold 1 s)", "Arm + take off (hold 1 s)"):
        button = watcher_page.get_by_role("button", name=label, exact=True)
        wait_for(button.is_disabled, 10, f"{label} disabled without the token")
    # A click that reaches a disabled button anyway (a script, a stale page) is refused by
    # the station: no mode command reaches the vehicle (checked below with the rest).
    watcher_page.get_by_role("button", name="Hold", exact=True).evaluate("el => el.click()")
    # Its view has no gizmo (only the controller's has): the same drag only turns its camera.
    # Few mouse moves: each re-renders two pages in software, 1-6 s a move on a 2-core VM.
    _drag_arrow(watcher_page, View(watcher_page), target, GIZMO_SCALE, steps=3)
    time.sleep(1.0)
    assert np.linalg.norm(np.array(w.state.ee_target_pos) - target) < 0.02, "watcher moved it"
    # No command from it: the vehicle tracks, or it holds by its own failsafe (a second page
    # rendering in software beside a busy core starved the station for over a second once:
    # "target_stale", never a command of the watcher's).
    modes = w.modes_since(t_watch)
    assert modes <= {Mode.TRACKING, Mode.HOLD}, modes
    n_new = w.link.status_total - statuses_at_watch
    new = list(w.link.statuses)[-n_new:] if n_new else []
    answered = [st for st in new if st.ref_key == w.link.keys.mode_cmd]
    assert answered == [], [(st.code, st.reason) for st in answered]  # no mode command at all
    if Mode.HOLD in modes:
        assert StatusCode.TARGET_STALE in {st.code for st in new}, [st.code for st in new]
    _phase(t0, "the watch-only browser changed nothing")

    # Land (hold), then E-STOP from the watch-only browser.
    t_land = time.monotonic()
    _hold(page, "Land (hold 1 s)")
    try:
        # Seen, not read now: on a loaded machine the page's mouse-up came back after the
        # vehicle had landed (the page said "landed: rotors stopped", the mode DISARMED).
        wait_for(lambda: Mode.LAND in w.modes_since(t_land), 10, "LAND after the hold")
    except AssertionError:
        _shot(page, "land_not_taken")
        box = page.get_by_role("button", name="Land (hold 1 s)", exact=True).bounding_box()
        raise AssertionError(
            f"no LAND after holding Land (button at {box}; page text: "
            f"{page.inner_text('body')[:1500]!r})"
        ) from None
    # The watcher's page answers slowest (a second page rendering in software): in one CI run
    # its watch-only checks above took 112 s for eight page calls, ~14 s a call, and a 10 s
    # wait for its E-STOP ran out. Its budget is its own measured pace, not the operator's.
    t_estop = time.monotonic()
    try:
        _click(watcher_page, "E-STOP (Esc)", timeout_s=45)
    except Exception:
        _shot(watcher_page, "watcher_estop_not_found")
        raise
    wait_for(lambda: w.mode() is Mode.ESTOP, 10, "ESTOP from the watch-only browser")
    print(f"the watcher's E-STOP: found, pressed and taken in {time.monotonic() - t_estop:.1f} s")
    # The watcher's job is done: close it before the operator's page is read. Two pages
    # rendering in software on two cores starved the operator's page past 10 s once in CI
    # (the vehicle was in ESTOP, the page had not yet drawn it).
    watcher_page.close()
    try:
        page.get_by_role("button", name="ESTOP", exact=True).wait_for(timeout=20_000)
    except Exception:
        _shot(page, "estop_not_shown")
        raise AssertionError(
            f"the vehicle is in {w.mode()} but the operator's page does not say ESTOP "
            f"(page text: {page.inner_text('body')[:1500]!r})"
        ) from None
    time.sleep(1.0)
    _shot(page, "3_estop")
    _phase(t0, "landing, then e-stopped from the watch-only browser")

    # The onboard process dies: the page says LINK LOST, the ground station stays up.
    os.kill(s.onboard_pid(), signal.SIGKILL)
    page.get_by_role("button", name="LINK LOST", exact=True).wait_for(timeout=15_000)
    page.get_by_text("LINK LOST: no vehicle state").first.wait_for(timeout=10_000)
    time.sleep(1.0)
    _shot(page, "4_link_lost")
    assert s.proc.poll() is None, "flyinghand sim exited with the onboard process"
    wait_for(lambda: any("stays up" in line for line in s.lines), 10, "the terminal saying why")
    _phase(t0, "LINK LOST shown, the ground station up")
