"""Pad mapping and the control lease: the logic under the web UI."""

import numpy as np
import pytest
from flyinghand.groundstation.lease import ControlLease, LeaseError
from flyinghand.groundstation.teleop import (
    PadMapping,
    PadState,
    SenderClock,
    TargetJog,
    TeleopConfig,
    shape_axis,
)

CFG = TeleopConfig()


def pad(axes=(0, 0, 0, 0), pressed=(), stamp=0.0):
    buttons = [False] * 17
    for i in pressed:
        buttons[i] = True
    return PadState(tuple(float(a) for a in axes), tuple(buttons), stamp)


def test_deadzone_and_expo():
    assert shape_axis(0.1, CFG) == 0.0
    assert shape_axis(1.0, CFG) == pytest.approx(1.0)
    assert shape_axis(-1.0, CFG) == pytest.approx(-1.0)
    half = shape_axis(0.56, CFG)  # half-way past the deadzone: 0.5 * 0.5 + 0.5 * 0.125
    assert half == pytest.approx(0.3125)
    assert shape_axis(float("nan"), CFG) == 0.0
    assert shape_axis(3.0, CFG) == pytest.approx(1.0)


def test_target_moves_only_while_the_deadman_is_held():
    jog = TargetJog(np.zeros(3), np.eye(3))
    dead = PadMapping().deadman
    assert not jog.step(pad(axes=(0, -1, 0, 0)), now=0.0, dt=0.1)  # stick, no deadman
    assert np.all(jog.pos == 0)
    assert jog.step(pad(axes=(0, -1, 0, 0), pressed=[dead]), now=0.0, dt=0.1)
    assert jog.pos == pytest.approx([0.03, 0.0, 0.0])  # full forward at 0.3 m/s for 0.1 s
    before = jog.pos.copy()
    assert not jog.step(pad(axes=(0, -1, 0, 0)), now=0.1, dt=0.1)  # released: frozen
    assert np.all(jog.pos == before)


def test_a_stale_reading_freezes_the_target():
    jog = TargetJog(np.zeros(3), np.eye(3))
    held = pad(axes=(0, 0, 0, -1), pressed=[PadMapping().deadman], stamp=0.0)
    assert jog.step(held, now=0.1, dt=0.05)
    z = jog.pos[2]
    assert not jog.step(held, now=0.5, dt=0.05)  # the same reading, 0.5 s later: no input
    assert jog.pos[2] == z


def test_yaw_rotates_about_world_z_and_gripper_is_clamped():
    m = PadMapping()
    jog = TargetJog(np.zeros(3), np.eye(3))
    for _ in range(10):
        jog.step(pad(axes=(0, 0, -1, 0), pressed=[m.deadman, m.gripper_close]), now=0, dt=0.1)
    yaw = np.arctan2(jog.R[1, 0], jog.R[0, 0])
    assert yaw == pytest.approx(0.8, abs=1e-9)
    assert jog.gripper == 1.0
    assert jog.estop_pressed(pad(pressed=[m.estop]))


def test_lease_needs_the_token_and_an_explicit_take_over():
    lease = ControlLease("s3cret-token")
    with pytest.raises(LeaseError, match="wrong control token"):
        lease.acquire(1, "guess")
    lease.acquire(1, "s3cret-token")
    assert lease.is_controller(1)
    with pytest.raises(LeaseError, match="client 1 has control"):
        lease.acquire(2, "s3cret-token")
    lease.acquire(2, "s3cret-token", take_over=True)
    assert lease.is_controller(2) and not lease.is_controller(1)
    with pytest.raises(LeaseError, match="watch-only"):
        lease.require_controller(1, "arming")
    lease.release(1)  # not the holder: no effect
    assert lease.holder == 2
    lease.release(2)
    assert lease.holder is None


def test_readiness_names_why_the_vehicle_will_not_arm(vehicle_state):
    from flyinghand.groundstation.cockpit import arm_readiness
    from flyinghand.shared.messages import Mode

    def state(mode):
        return vehicle_state(mode=mode)

    assert "watch-only" in arm_readiness(state(Mode.DISARMED), 0.0, False)
    assert "no state" in arm_readiness(None, None, True)
    assert "no state" in arm_readiness(state(Mode.DISARMED), 2.0, True)
    assert "e-stop" in arm_readiness(state(Mode.ESTOP), 0.0, True)
    assert "already armed" in arm_readiness(state(Mode.HOVER), 0.0, True)
    assert arm_readiness(state(Mode.DISARMED), 0.0, True) is None


def test_browser_pad_wins_while_fresh_then_the_host_pad():
    from flyinghand.groundstation.teleop import choose_pad

    b, h = pad(stamp=10.0), pad(stamp=10.0)
    assert choose_pad(b, h, now=10.1) == (b, "browser")
    assert choose_pad(b, h, now=10.3) == (None, "none")  # both stale
    assert choose_pad(pad(stamp=9.0), pad(stamp=10.2), now=10.3)[1] == "host"
    assert choose_pad(None, None, now=0.0) == (None, "none")


def test_press_edge_fires_once_per_press():
    from flyinghand.groundstation.teleop import PressEdge

    e = PressEdge()
    assert [e.pressed(d) for d in (False, True, True, True, False, True)] == [
        False, True, False, False, False, True,
    ]  # fmt: skip


def test_a_backlog_of_pad_readings_arrives_stale():
    clock = SenderClock()
    cfg = TeleopConfig()
    # Browser clock 1000 s ahead of ours; readings every 20 ms, delivered in 5 ms.
    for k in range(50):
        sent = 1000.0 + 0.02 * k
        assert clock.stamp(sent, sent - 1000.0 + 0.005) == pytest.approx(sent - 1000.0 + 0.005)
    # The link stalls: the next readings were sent over 0.5 s and arrive at once, after it.
    arrival = 1.5 + 0.005
    stamps = [clock.stamp(1000.0 + 1.0 + 0.02 * k, arrival) for k in range(25)]
    ages = [arrival - s for s in stamps]
    assert ages[0] == pytest.approx(0.5, abs=0.01)  # stamped when sent, not when it arrived
    assert sum(age > cfg.stale_after for age in ages) == 15  # all but the newest 0.2 s stale
    # Clocks drifting 100 ppm apart: after an hour the newest reading is still fresh.
    drifting = SenderClock()
    for k in range(3600 * 50):
        t = 0.02 * k
        stamp = drifting.stamp(t * (1 - 1e-4), t + 0.005)
    assert t + 0.005 - stamp < 0.01
