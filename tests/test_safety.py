import numpy as np
import pytest
from flyinghand.onboard.safety import check_target, check_transition
from flyinghand.shared.messages import EETarget, Mode, StatusCode
from flyinghand.shared.vehicle import default_params

CFG = default_params().limits


@pytest.mark.parametrize(
    ("target", "code", "words"),
    [
        (EETarget(ee_pos=(0, float("nan"), 1.3)), StatusCode.NOT_FINITE, "not finite"),
        (EETarget(ee_pos=(0, 0, float("inf"))), StatusCode.NOT_FINITE, "not finite"),
        (EETarget(ee_pos=(0, 0, 1.3), stamp=float("nan")), StatusCode.NOT_FINITE, "stamp=nan"),
        (EETarget(ee_pos=(0, 0, 9.0)), StatusCode.OUTSIDE_WORKSPACE, "axis z"),
        (EETarget(ee_pos=(-7.0, 0, 1.0)), StatusCode.OUTSIDE_WORKSPACE, "axis x"),
        (EETarget(ee_pos=(0, 0, 1.3), ee_quat=(2, 0, 0, 0)), StatusCode.BAD_QUATERNION, "norm"),
        (EETarget(ee_pos=(0, 0, 1.3), gripper=1.5), StatusCode.BAD_GRIPPER, "gripper"),
        (EETarget(ee_pos=(1.0, 0, 1.3)), StatusCode.JUMP_TOO_LARGE, "jumps 1.000 m"),
    ],
)
def test_bad_targets_are_rejected_with_reason(target, code, words):
    v = check_target(target, np.array([0.0, 0.0, 1.3]), CFG)
    assert v.code is code
    assert words in v.reason


def test_good_target_and_0p3_step_are_accepted():
    assert check_target(EETarget(ee_pos=(0.3, 0, 1.3)), np.array([0.0, 0, 1.3]), CFG).accepted
    assert check_target(EETarget(ee_pos=(2.0, 0, 1.3)), None, CFG).accepted


def test_estop_from_anywhere_and_latch():
    for mode in Mode:
        nxt, _ = check_transition(mode, "estop", airborne=True, height=1.0, has_fresh_target=True)
        assert nxt is Mode.ESTOP
    nxt, v = check_transition(Mode.ESTOP, "arm", airborne=False, height=0.0, has_fresh_target=True)
    assert nxt is None and v.code is StatusCode.ESTOP_LATCHED
    nxt, v = check_transition(Mode.ESTOP, "reset", airborne=True, height=1.0, has_fresh_target=True)
    assert nxt is None and "airborne" in v.reason
    nxt, _ = check_transition(
        Mode.ESTOP, "reset", airborne=False, height=0.0, has_fresh_target=False
    )
    assert nxt is Mode.DISARMED


def test_track_needs_a_fresh_target_and_disarm_needs_the_ground():
    nxt, v = check_transition(
        Mode.HOVER, "track", airborne=True, height=1.0, has_fresh_target=False
    )
    assert nxt is None and "no fresh valid EE target" in v.reason
    nxt, v = check_transition(
        Mode.TRACKING, "disarm", airborne=True, height=1.0, has_fresh_target=True
    )
    assert nxt is None and v.code is StatusCode.TRANSITION_DENIED
    nxt, _ = check_transition(
        Mode.DISARMED, "arm", airborne=False, height=0.0, has_fresh_target=False
    )
    assert nxt is Mode.HOVER
