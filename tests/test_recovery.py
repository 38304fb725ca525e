"""Link cuts with an operator recovering after each, in lockstep: the network-fault bench's
ground pilot (``onboard/bench/netpilot.py``) without the network, so what the vehicle does
after HOLD -> LAND -> 'hold'/'arm' -> 'track' is deterministic and fast to check."""

import random

import numpy as np
import pytest
from flyinghand.groundstation.autopilot.handover import HandoverConfig, RateLimiter
from flyinghand.onboard.lockstep import Lockstep
from flyinghand.onboard.reference import joint_step
from flyinghand.onboard.service import STEADY_RATE, STEADY_SPEED
from flyinghand.onboard.stack import StackConfig, build_stack
from flyinghand.shared.messages import Mode
from flyinghand.shared.pose import EEPose
from flyinghand.shared.rotations import tilt_deg


def test_joint_step_moves_all_joints_in_proportion():
    delta = np.array([-0.75, 1.2, -0.45, 0.0])
    step = joint_step(delta, 0.012)
    assert np.abs(step).max() == pytest.approx(0.012)
    assert step / np.linalg.norm(step) == pytest.approx(delta / np.linalg.norm(delta))
    small = np.array([0.001, -0.002, 0.0, 0.0])
    assert joint_step(small, 0.012) is small


@pytest.mark.parametrize("seed", [3])
def test_cuts_with_an_operator_recovering_never_tip_or_crash_the_vehicle(params, seed):
    """Three cuts of 3.3-6 s from steady tracking; between them the pilot streams targets at
    50 Hz (its glide while tracking, the vehicle's own reference otherwise) and recovers as an
    operator does. This draw's third take-off handed a base pitching at 1 rad/s to the MPC,
    which tipped it 25 deg within 0.3 s (before: its arm IK had slipped to the other elbow
    solution and the arm's unfold dipped it towards the floor)."""
    svc = build_stack(
        StackConfig(controller="mpc", clock="lockstep", start="hover", seed=seed, cameras=False),
        params=params,
    )
    run = Lockstep(svc, source="pilot")
    twin = svc.backend
    rng = random.Random(seed)
    lim = params.limits
    glide = RateLimiter(
        EEPose.of(svc.shaper.current.ee_pos),
        HandoverConfig(
            max_speed=lim.max_ref_speed, max_ang_speed=lim.max_ref_ang_speed, max_dt_s=0.02
        ),
    )
    center = svc.shaper.current.ee_pos.copy()
    dt = svc.clock.period
    t, cuts, cut_until, next_cut, next_recover = 0.0, 0, -1.0, 6.0, 0.0
    tracking_since: float | None = None
    takeoffs, worst_tilt = [], 0.0
    for n in range(int(60.0 / dt)):  # bounded: three cuts and recoveries take ~40 s
        if svc.mode is Mode.TRACKING:
            tracking_since = t if tracking_since is None else tracking_since
        else:
            tracking_since = None
        cutting = t < cut_until
        if cuts == 3 and not cutting and tracking_since is not None and t - tracking_since > 2:
            break
        if not cutting and tracking_since is not None and t - tracking_since > 2 and t > next_cut:
            cut_until = t + rng.uniform(3.3, 6.0)
            next_cut = cut_until + rng.uniform(0.0, 0.5)
            cuts += 1
            cutting = True
        if not cutting and n % 2 == 0:
            if svc.mode is Mode.TRACKING:
                run.target(glide.step(EEPose.of(center), 0.02).pos)
            else:
                glide.out = EEPose.of(svc.shaper.current.ee_pos)
                run.target(glide.out.pos)
            if t >= next_recover:
                request = {Mode.HOVER: "track", Mode.HOLD: "track", Mode.DISARMED: "arm"}.get(
                    svc.mode
                )
                if svc.mode is Mode.LAND and twin.plant.base_pos[2] > 0.3:
                    request = "hold"
                if request:
                    run.mode(request)
                    next_recover = t + 0.5
        before = svc.mode
        rec = svc.tick()
        t += dt
        if before is Mode.HOVER and rec.mode is Mode.TRACKING:
            takeoffs.append(rec.estimate)
        plant = twin.plant
        R = plant.data.xmat[plant._base_body].reshape(3, 3)
        worst_tilt = max(worst_tilt, tilt_deg(R))
        assert not twin.crashed(), f"{twin.plant.crash_reason()} at t = {t:.2f} s in {rec.mode}"
        assert worst_tilt < 15.0, f"tilted {worst_tilt:.0f} deg at t = {t:.2f} s in {rec.mode}"
    assert cuts == 3 and svc.mode is Mode.TRACKING, (cuts, svc.mode, t)
    assert len(takeoffs) >= 3  # each cut ended in a landing or a low hold, then a take-off
    for est in takeoffs:  # the MPC takes over a steady base only
        assert np.linalg.norm(est.base_ang_vel) <= STEADY_RATE
        assert np.linalg.norm(est.base_lin_vel) <= STEADY_SPEED
    assert np.linalg.norm(twin.true_ee_pos - center) < 0.1
    run.close()
