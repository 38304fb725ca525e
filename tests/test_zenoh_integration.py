"""The onboard service as its own process, commanded over Zenoh on 127.0.0.1."""

import math
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from flyinghand.groundstation.link import VehicleLink
from flyinghand.shared import messages as msg
from flyinghand.shared.messages import Mode, StatusCode
from flyinghand.shared.transport import TransportConfig

HERE = Path(__file__).parent


def _wait(predicate, timeout, what):
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if predicate():
            return
        time.sleep(0.02)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@pytest.fixture
def onboard(free_port, tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_port}"
    log = open(tmp_path / "onboard.log", "w")  # noqa: SIM115 - open for the fixture lifetime
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "flyinghand.onboard.cli",
            "--backend",
            "twin",
            "--clock",
            "realtime",
            "--listen",
            endpoint,
            "--start",
            "hover",
            "--camera-rate",
            "20",
        ],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    link = VehicleLink(TransportConfig(connect=(endpoint,)), source="test")
    # Targets through the relay process, as the ground station sends them: from this process
    # alone (normal priority, beside the camera callbacks) a CI run saw them 0.3 s late once.
    link.start_relay(0.02)
    try:
        _wait(lambda: link.state.count > 50, 60, "state from the onboard process")
        yield proc, link, endpoint
    finally:
        link.close()
        proc.send_signal(signal.SIGTERM)
        try:
            proc.wait(timeout=15)
        except subprocess.TimeoutExpired:
            proc.kill()
        log.close()
        print((tmp_path / "onboard.log").read_text()[-3000:])


def _stream(link, pos, seconds):
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        link.send_target(tuple(pos))
        time.sleep(0.02)


def test_follows_targets_with_a_state_every_tick_and_cameras_at_the_set_rate(onboard):
    _, link, _ = onboard
    start = np.array(link.state.latest.ee_pos)
    _stream(link, start, 0.3)  # 'track' needs a fresh target onboard first
    link.send_mode("track")
    n0, c0 = link.state.count, {k: s.count for k, s in link.cameras.items()}
    tel0 = link.telemetry.latest
    seq0, overruns0, superseded0 = link.state.latest.seq, tel0.overruns, tel0.messages_superseded
    t0 = time.monotonic()
    goal = start + np.array([0.25, 0.0, 0.1])
    _stream(link, goal, 6.0)
    elapsed = time.monotonic() - t0
    state = link.state.latest
    assert state.mode is Mode.TRACKING
    assert np.linalg.norm(np.array(state.ee_pos) - goal) < 0.05
    assert state.target_ack_seq > 0
    # One state per tick, and each one arrives unless a newer one superseded it in onboard's
    # outbox (newest wins, counted) while the loop ran its catch-up ticks back to back. How
    # many ticks the loop makes is the machine's speed (its 100 Hz figures: `flyinghand bench
    # twin`): the only slots it may miss are the overruns it counts itself (a 2-core VM at
    # its slowest: 86 Hz).
    tel = link.telemetry.latest
    published, delivered = state.seq - seq0, link.state.count - n0
    superseded = tel.messages_superseded - superseded0  # of every newest-wins key: at most
    slots = 100.0 * elapsed - (tel.overruns - overruns0)
    why = (
        f"{published} states published, {delivered} delivered in {elapsed:.2f} s; overruns "
        f"{tel.overruns - overruns0}, late {tel.late_ticks}, superseded {superseded}"
    )
    print(why)
    assert delivered + superseded >= 0.98 * published, why
    assert published >= slots - 5.0 * elapsed, why  # the catch-up backlog at either end
    assert published / elapsed >= 50.0, why
    for cam in ("base", "ee"):
        rate = (link.cameras[cam].count - c0.get(cam, 0)) / elapsed
        # Never above the set rate. Below it by as much as the machine is busy: the renderer
        # runs at normal priority (it yields to the loop), so beside a competing full core it
        # drew 9.6 Hz; its speed on this machine is `flyinghand bench twin`'s figure.
        assert 2.0 <= rate <= 21.0, f"camera {cam} at {rate:.1f} Hz (set: 20)"
        frame = link.cameras[cam].latest
        assert frame.width == 640 and frame.jpeg[:2] == b"\xff\xd8"
    assert link.telemetry.latest.controller == "mpc+l1"
    assert len(link.telemetry.latest.predicted_ee) == 101  # the MPC horizon, every tick


def test_rejections_over_the_wire_name_the_reason_and_flight_goes_on(onboard):
    _, link, _ = onboard
    here = tuple(link.state.latest.ee_pos)
    _stream(link, here, 0.3)
    link.send_mode("track")
    _stream(link, here, 0.5)
    nan_seq = link.send_target((0.0, math.nan, 1.3))
    out_seq = link.send_target((0.0, 0.0, 9.0))
    link.send_raw(link.keys.ee_target, b"\xc1 definitely not msgpack")
    _stream(link, here, 0.5)
    nan = link.wait_status(lambda s: s.ref_seq == nan_seq)
    out = link.wait_status(lambda s: s.ref_seq == out_seq)
    garbage = link.wait_status(lambda s: s.code is StatusCode.MALFORMED)
    assert nan.code is StatusCode.NOT_FINITE and "not finite" in nan.reason
    assert out.code is StatusCode.OUTSIDE_WORKSPACE and "outside the workspace" in out.reason
    assert garbage is not None and "not a valid EETarget" in garbage.reason
    assert link.state.latest.mode is Mode.TRACKING
    assert np.linalg.norm(np.array(link.state.latest.ee_pos) - here) < 0.05


def test_killing_the_sender_holds_then_lands(onboard):
    _, link, endpoint = onboard
    sender = subprocess.Popen(
        [sys.executable, str(HERE / "zenoh_sender.py"), "--connect", endpoint],
        stdout=subprocess.DEVNULL,
    )
    try:
        _wait(lambda: link.state.latest.mode is Mode.TRACKING, 20, "TRACKING")
        time.sleep(2.0)
        sender.send_signal(signal.SIGKILL)
        sender.wait(timeout=5)
        t_kill = time.monotonic()
        _wait(lambda: link.state.latest.mode is Mode.HOLD, 2.0, "HOLD after the sender died")
        t_hold = time.monotonic() - t_kill
        held = np.array(link.state.latest.ee_target_pos)
        ref_motion = 0.0
        deviations = []
        settle = time.monotonic() + 0.5  # the EE first closes its tracking lag
        deadline = time.monotonic() + 6.0
        while link.state.latest.mode is Mode.HOLD and time.monotonic() < deadline:
            st = link.state.latest
            ref_motion = max(ref_motion, float(np.linalg.norm(np.array(st.ee_target_pos) - held)))
            if time.monotonic() > settle:
                deviations.append(float(np.linalg.norm(np.array(st.ee_pos) - held)))
            time.sleep(0.01)
        assert link.state.latest.mode is Mode.LAND, "no LAND after the link timeout"
        t_land = time.monotonic() - t_kill
        assert ref_motion < 1e-6, "the hold reference moved"
        # Realtime on a shared 2-core VM: stalls of tens of ms hold the last command, so the
        # bound is on the RMS, with a looser bound on the worst sample.
        hold_rms = float(np.sqrt(np.mean(np.square(deviations))))
        assert hold_rms < 0.03, f"EE {hold_rms:.3f} m RMS from the hold pose"
        assert max(deviations) < 0.08, f"EE up to {max(deviations):.3f} m from the hold pose"
        _wait(lambda: link.state.latest.mode is Mode.DISARMED, 30.0, "touchdown")
    finally:
        if sender.poll() is None:
            sender.kill()
    assert t_hold < 1.0
    assert 2.5 < t_land < 5.0
    codes = [s.code for s in link.statuses]
    assert StatusCode.TARGET_STALE in codes and StatusCode.LINK_LOST in codes
    assert link.state.latest.base_pos[2] < 0.4
    assert isinstance(link.telemetry.latest, msg.Telemetry)


def test_killing_the_ground_station_holds_then_lands_and_a_restart_reconnects(onboard):
    proc, link, endpoint = onboard
    station = subprocess.Popen(
        [sys.executable, str(HERE / "ground_station_proc.py"), "--connect", endpoint, "--track"],
        stdout=subprocess.DEVNULL,
    )
    try:
        _wait(lambda: link.state.latest.mode is Mode.TRACKING, 30, "TRACKING from the station")
        time.sleep(1.0)
        station.send_signal(signal.SIGKILL)
        station.wait(timeout=5)
        _wait(lambda: link.state.latest.mode is Mode.HOLD, 2.0, "HOLD after the station died")
        _wait(lambda: link.state.latest.mode is Mode.LAND, 5.0, "LAND after the link timeout")
    finally:
        if station.poll() is None:
            station.kill()
    # A new ground station finds the same onboard service, which kept running.
    again = subprocess.Popen(
        [sys.executable, str(HERE / "ground_station_proc.py"), "--connect", endpoint],
        stdout=subprocess.PIPE,
        text=True,
    )
    try:
        line = ""
        deadline = time.monotonic() + 30
        while not line.startswith("state") and time.monotonic() < deadline:
            line = again.stdout.readline()
        assert line.startswith("state"), "the restarted station received no state"
        assert proc.poll() is None
    finally:
        again.kill()
        again.wait(timeout=5)
