"""The ACT autopilot from the browser (headless Chromium via Playwright): the tiny policy,
loaded in the Autopilot folder, flies the twin (realtime, another process, Zenoh on
127.0.0.1) until a gamepad touch hands the vehicle back to the operator without a jump."""

from __future__ import annotations

import contextlib
import itertools
import os
import shutil
import time

import numpy as np
import pytest
from flyinghand.groundstation.recorder import EpisodeRecording
from flyinghand.shared.messages import Mode
from flyinghand.shared.rotations import log_so3, quat_to_matrix
from flyinghand.webui.browser import CHROMIUM, launch_chromium

# The policy's training scene (peg-in-hole, seed 0: one of its two demonstrations), cameras at
# 10 Hz (the policy holds the newest frame), the baseline controller (as in
# test_webui_browser.py: the MPC's core is not to spare on this machine next to Chromium).
ONBOARD_OPTS = ("--scene", "peg_in_hole", "--seed", "0", "--camera-rate", "10")
ONBOARD_OPTS += ("--controller", "baseline")
TOKEN = "autopilot-token-123"
POS_TOL_M = 1e-3
ANG_TOL_RAD = 1e-3

pytestmark = pytest.mark.skipif(
    shutil.which(CHROMIUM) is None, reason=f"{CHROMIUM} missing (apt-get install chromium)"
)

T0 = time.monotonic()
MARKS = {}
FAKE_PAD = """
window.__pad = {axes: [0, 0, 0, 0], buttons: new Array(17).fill(false)};
navigator.getGamepads = () => [{
  id: "fake", index: 0, connected: true, mapping: "standard",
  timestamp: performance.now(), axes: window.__pad.axes,
  buttons: window.__pad.buttons.map((p) => ({pressed: p, touched: p, value: p ? 1 : 0})),
}];
"""


def wait_for(predicate, timeout: float, what: str, interval: float = 0.05):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@pytest.fixture(scope="module")
def autopilot_flight(tiny_policy_run, tmp_path_factory):
    """Onboard (twin in the policy's scene) in a child process + the ground station, its
    policy field filled with the tiny run, every sent target logged."""
    from flyinghand.groundstation.link import VehicleLink
    from flyinghand.shared.transport import TransportConfig
    from flyinghand.shared.vehicle import load_vehicle_params
    from flyinghand.webui.app import onboard_process
    from flyinghand.webui.station import GroundStation

    run_dir, _ = tiny_policy_run
    processes = contextlib.ExitStack()
    onboard, endpoint = processes.enter_context(onboard_process(*ONBOARD_OPTS))
    os.nice(5)  # the realtime twin keeps the CPU before everything started after it
    link = VehicleLink(TransportConfig(connect=(endpoint,)))
    sent: list[tuple[float, np.ndarray, np.ndarray, bool]] = []
    """(time, position, quaternion, autopilot engaged before this send) per sent target."""
    stations: list[GroundStation] = []
    send = link.send_target

    def logged_send(pos, quat=(1.0, 0.0, 0.0, 0.0), gripper=0.0) -> int:
        engaged = bool(stations) and stations[0].autopilot.engaged
        seq = send(pos, quat, gripper)
        sent.append((time.monotonic(), np.array(pos), np.array(quat), engaged))
        return seq

    link.send_target = logged_send
    params = load_vehicle_params()
    recording = EpisodeRecording(
        tmp_path_factory.mktemp("autopilot-dataset"),
        link,
        lambda: stations[0].command(),
        {c.name: (c.height, c.width) for c in params.cameras},
    )
    station = GroundStation(link, params, token=TOKEN, port=0, recording=recording, policy=run_dir)
    stations.append(station)
    station.start()
    try:
        wait_for(lambda: link.state.latest is not None, 60, "vehicle state")
        yield onboard, link, station, sent, str(run_dir)
    finally:
        station.close()
        link.close()
        processes.close()


@pytest.fixture(scope="module")
def browser():
    from playwright.sync_api import sync_playwright

    with sync_playwright() as pw:
        b = launch_chromium(pw, nice=5)
        yield b
        b.close()


def _button(page, label: str):
    return page.get_by_role("button", name=label, exact=True)


def _click_until(page, label: str, done, timeout: float, what: str) -> None:
    """Click until ``done()``: a click sent while the page still syncs can be lost here."""

    def attempt():
        if not done():
            _button(page, label).evaluate("el => el.click()")
            time.sleep(0.5)
        return done()

    wait_for(attempt, timeout, what, interval=0.5)


def test_autopilot_flies_and_a_gamepad_touch_hands_back(browser, autopilot_flight):
    onboard, link, station, sent, run_dir = autopilot_flight
    ap, panel_ui = station.autopilot, station.autopilot_panel
    ctx = browser.new_context(viewport={"width": 900, "height": 640})
    ctx.add_init_script(FAKE_PAD)
    page = ctx.new_page()
    page.goto(station.url + "&fixedDpr=0.5")
    page.get_by_text("you have control").wait_for(timeout=30_000)
    MARKS["page"] = time.monotonic()
    panel = next(iter(station.panels.values()))
    wait_for(lambda: panel.pad is not None, 10, "the page's gamepad readings")
    wait_for(lambda: {"base", "ee"} <= set(link.cameras), 30, "both cameras")

    # The policy field is filled from --policy; Load reads it.
    assert panel_ui.path.value == run_dir
    MARKS["load"] = time.monotonic()
    _click_until(page, "Load policy", lambda: ap.policy is not None, 90, "the policy loaded")
    MARKS["loaded"] = time.monotonic()
    time.sleep(10)
    MARKS["waited"] = time.monotonic()
    assert ap.policy.camera_names == ["base", "ee"]
    page.get_by_text("loaded").first.wait_for(timeout=10_000)

    # Engaging is refused, with the reason, until the vehicle tracks.
    assert link.state.latest.mode is Mode.HOVER
    _click_until(
        page, "Engage autopilot", lambda: "not TRACKING" in panel.notice.content, 20, "refusal"
    )
    assert not ap.engaged

    # Preview: the predicted chunk drawn as a ghost trajectory before engaging.
    MARKS["preview"] = time.monotonic()
    page.get_by_label("Preview plan").check()
    wait_for(lambda: ap.latest_chunk() is not None, 30, "a preview chunk")
    chunk = ap.latest_chunk()
    k = ap.policy.cfg.chunk
    assert chunk.actions.shape == (k, 8)
    wait_for(lambda: panel_ui.ghost.visible, 5, "the ghost trajectory shown")
    ghost = np.asarray(panel_ui.ghost.points)
    assert ghost.shape == (k - 1, 2, 3)
    assert np.all(np.linalg.norm(ghost[:, 0] - ghost[0, 0], axis=1) < 1.0)  # near, not garbage
    page.get_by_text("inference").first.wait_for(timeout=10_000)

    MARKS["track"] = time.monotonic()
    _click_until(
        page, "Track target", lambda: link.state.latest.mode is Mode.TRACKING, 20, "TRACKING"
    )
    rec = station.recording
    MARKS["tracking"] = time.monotonic()
    _click_until(page, "Start (R)", lambda: rec.recording, 20, "recording")
    MARKS["recording"] = time.monotonic()
    statuses_before = link.status_total
    start_ee = np.array(link.state.latest.ee_pos)
    try:
        _click_until(page, "Engage autopilot", lambda: ap.engaged, 20, "the autopilot engaged")
    except AssertionError:
        print("notice:", panel.notice.content, "log:", station._log[-8:], ap.status())
        ts = [x[0] for x in sent]
        gaps = [(round(b - T0, 3), round(b - a, 3)) for a, b in zip(ts, ts[1:]) if b - a > 0.08]
        print("GAPS", gaps, "marks", {k: round(v - T0, 3) for k, v in MARKS.items()})
        raise
    n_engaged = len(sent)

    # The policy flies the vehicle: the EE moves, towards the targets the policy sends.
    def moved() -> float:
        return float(np.linalg.norm(np.array(link.state.latest.ee_pos) - start_ee))

    t0 = time.monotonic()
    while time.monotonic() - t0 < 10:
        st = link.state.latest
        print(f"t={time.monotonic()-t0:5.2f} ee={np.round(st.ee_pos,3)} ref={np.round(st.ee_target_pos,3)} sent={np.round(sent[-1][1],3)} eng={ap.engaged} mode={st.mode} {ap.status()}")
        time.sleep(0.5)
    print("start_ee", start_ee, "start target", sent[n_engaged-1][1])
    wait_for(lambda: moved() > 0.02, 45, "the EE moved > 2 cm by the autopilot")
    time.sleep(1.0)
    assert ap.engaged and link.state.latest.mode is Mode.TRACKING
    ee = np.array(link.state.latest.ee_pos)
    commanded = sent[-1][1]
    assert np.linalg.norm(ee - commanded) < np.linalg.norm(start_ee - commanded)
    moved_m = moved()

    # A touch of the gamepad (left stick, no deadman) hands back at once.
    page.evaluate("window.__pad.axes[0] = 0.6")
    wait_for(lambda: not ap.engaged, 5, "the hand-back on a gamepad touch")
    handback_at = time.monotonic()
    page.evaluate("window.__pad.axes[0] = 0.0")
    time.sleep(1.0)  # the operator's target, untouched, stays where the autopilot left it
    assert link.state.latest.mode is Mode.TRACKING

    flown = [s for s in sent[n_engaged:] if s[3]]
    after = [s for s in sent if s[0] > handback_at + 0.1]
    assert len(flown) > 30 and len(after) > 15, (len(flown), len(after))
    last = flown[-1]
    # From the operator's target before engaging to the last one after the hand-back, no
    # consecutive sent targets are further apart than the onboard limits allow in one period.
    window = sent[n_engaged - 1 :]
    steps = [np.linalg.norm(b[1] - a[1]) for a, b in itertools.pairwise(window)]
    turns = [
        np.linalg.norm(log_so3(quat_to_matrix(b[2]) @ quat_to_matrix(a[2]).T))
        for a, b in itertools.pairwise(window)
    ]
    limit_m = station.safety.max_ref_speed * station.period
    limit_rad = station.safety.max_ref_ang_speed * station.period
    print(
        f"autopilot: EE moved {100 * moved_m:.1f} cm; {len(flown)} targets flown; "
        f"max step {1e3 * max(steps):.1f} mm (limit {1e3 * limit_m:.1f}), "
        f"max turn {max(turns):.4f} rad (limit {limit_rad:.3f}); "
        f"{ap.status().chunks} chunks, inference {ap.status().infer_ms:.0f} ms"
    )
    assert max(steps) <= limit_m + POS_TOL_M
    assert max(turns) <= limit_rad + ANG_TOL_RAD
    assert max(steps) > 0.2 * limit_m  # it did fly at a good fraction of the limit
    # The target after the hand-back continues from the autopilot's last one.
    for s in after:
        assert np.linalg.norm(s[1] - last[1]) < 1e-6
        assert np.allclose(s[2], last[2], atol=1e-6)
    assert np.allclose(station.command().ee_pos, last[1], atol=1e-9)  # the recorder's action

    # No target was refused onboard.
    new = list(link.statuses)[-(link.status_total - statuses_before) :]
    refused = [(st.code, st.reason) for st in new if not st.accepted]
    assert refused == []

    # Engagement and hand-back, with its cause, are events of the take.
    events = [(e.kind, e.detail) for e in rec.episode.events if e.kind == "autopilot"]
    assert events[0] == ("autopilot", f"engaged ({run_dir})")
    assert events[1:] == [("autopilot", "handback: gamepad")]
    page.get_by_text("handback: gamepad").first.wait_for(timeout=10_000)
    rec.discard()
    assert onboard.poll() is None
    ctx.close()
