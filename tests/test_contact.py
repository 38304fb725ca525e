"""The contact guard: a blocked tool is held against the surface with a bounded push, not rammed."""

import numpy as np
import pytest
from flyinghand.groundstation.episode import run_episode
from flyinghand.groundstation.pilots import scripted_pilot
from flyinghand.onboard.contact import ContactConfig, ContactGuard
from flyinghand.onboard.controller import Reference
from flyinghand.onboard.estimator import StateEstimate
from flyinghand.onboard.l1 import L1Adaptation
from flyinghand.onboard.twin.tasks import make_task
from flyinghand.shared.pilot import Observation, Pilot
from flyinghand.shared.pose import EEPose

X = np.array([1.0, 0.0, 0.0])
EYE = np.eye(3)
ON = ContactConfig(enabled=True)
DT = 0.01


def ref_at(pos, vel=(0.0, 0.0, 0.0)) -> Reference:
    return Reference(np.array(pos, float), EYE, np.zeros(4), 1.0, np.array(vel, float))


def ahead(ee: np.ndarray) -> np.ndarray:
    """A shaped reference 2 cm ahead of the EE along its tool axis (+x): driven forward."""
    return ee + 0.02 * X


def pushing(n: float) -> np.ndarray:
    """An L1 force estimate (W) pushing the tool back along its axis (+x) with ``n`` newtons."""
    return -n * X


def press(g: ContactGuard, ee: np.ndarray, goal: np.ndarray, n: float = 12.0):
    """Drive the tool into something that pushes back with ``n`` for the latch's dwell."""
    ticks = round(g.config.latch_dwell_s / DT)
    for _ in range(ticks - 1):
        assert g.update(DT, ee, EYE, ahead(ee), goal, pushing(n)) is None
    return g.update(DT, ee, EYE, ahead(ee), goal, pushing(n))


def test_latches_on_a_pushback_free_flight_does_not_reach_and_holds_the_reference_at_the_plane():
    g = ContactGuard(ON)
    ee, goal = np.array([0.2, 0.05, 1.5]), np.array([0.26, 0.05, 1.5])
    # Up to 7 N back along the tool is what free flight shows on the same approaches.
    for n in (0.0, 5.0, 7.0, 9.9):
        assert g.update(DT, ee, EYE, ahead(ee), goal, pushing(n)) is None
    # Sideways and along-axis *pulls* (a drawer resisting) are no pushback.
    assert g.update(DT, ee, EYE, ahead(ee), goal, np.array([15.0, 0.0, 0.0])) is None
    assert g.update(DT, ee, EYE, ahead(ee), goal, np.array([0.0, 15.0, 0.0])) is None
    # A push with no lead (a gust on a hover: the reference where the EE is) is no contact.
    for _ in range(10):
        assert g.update(DT, ee, EYE, ee + 0.005 * X, goal, pushing(12.0)) is None
    # A brush (a hole's rim on the way in) is over it for a tick or two, then gone.
    assert ON.latch_dwell_s / DT == pytest.approx(3)
    for n in (12.0, 12.0, 5.0, 12.0, 12.0, 2.0):
        assert g.update(DT, ee, EYE, ahead(ee), goal, pushing(n)) is None
    k = press(g, ee, goal)
    assert k is not None and g.latches == 1
    np.testing.assert_allclose(k.point, ee)
    # A reference 3 cm into the surface, 1 cm to the side, moving in: back to the plane,
    # the sideways part untouched, no velocity into the surface.
    held = g.limit(ref_at([0.23, 0.06, 1.51], vel=[0.1, 0.02, 0.0]))
    np.testing.assert_allclose(held.ee_pos, [0.2, 0.06, 1.51])
    np.testing.assert_allclose(held.ee_vel, [0.0, 0.02, 0.0])
    # A reference in front of the plane is not touched.
    free = ref_at([0.18, 0.05, 1.5], vel=[-0.1, 0.0, 0.0])
    assert g.limit(free) is free


def test_the_limit_probes_forward_only_while_nothing_pushes_and_never_far_ahead_of_the_ee():
    c = ON
    g = ContactGuard(c)
    ee, goal = np.array([0.2, 0.0, 1.5]), np.array([0.3, 0.0, 1.5])
    k = press(g, ee, goal)
    for _ in range(50):  # 0.5 s pressed at the cap: the surface is there, the limit stays
        g.update(DT, ee, EYE, ahead(ee), goal, pushing(c.hold_push_n))
    assert k.limit == 0.0
    for _ in range(100):  # 1 s with nothing pushing while the EE does not move: 5 mm, no more
        g.update(DT, ee, EYE, ahead(ee), goal, pushing(0.0))
    assert k.limit == pytest.approx(c.probe_lead_m)
    # The EE following the creeping limit in (over the hole): at the probe speed...
    x = ee.copy()
    for _ in range(50):
        x[0] = 0.2 + k.limit - 0.001
        assert g.update(DT, x, EYE, ahead(x), goal, pushing(0.0)) is k
        assert k.limit <= x[0] - 0.2 + c.probe_lead_m + 1e-12
    # ...until it is release_depth_m past the plane: nothing there any more.
    for _ in range(200):
        x[0] = 0.2 + k.limit
        if g.update(DT, x, EYE, ahead(x), goal, pushing(0.0)) is None:
            break
    assert g.contact is None
    assert x[0] - 0.2 == pytest.approx(c.release_depth_m, abs=c.probe_speed * DT + 1e-9)


def test_a_goal_behind_the_plane_releases_and_a_disabled_guard_never_latches():
    g = ContactGuard(ON)
    ee = np.array([0.2, 0.0, 1.5])
    press(g, ee, ee + 0.05 * X)
    assert g.contact is not None
    assert g.update(DT, ee, EYE, ee, ee - 0.01 * X, pushing(12.0)) is None  # it withdraws
    off = ContactGuard(ContactConfig(enabled=False))
    for _ in range(10):
        assert off.update(DT, ee, EYE, ahead(ee), ee + 0.05 * X, pushing(50.0)) is None


def test_the_l1_estimate_may_not_push_back_past_the_hold_force_while_latched(params):
    # The base held still while the compensated command pushes forward: the estimate grows
    # along -x (a wall in front), as a jammed tool makes it.
    l1 = L1Adaptation(params)
    theta = np.array(params.arm.theta_default)
    z3 = np.zeros(3)
    est = StateEstimate(0.0, np.array([0, 0, 1.0]), EYE, z3, z3, theta, 0.0, z3, EYE)
    l1.reset(est)
    push_wrench = np.array([30.0, 0.0, params.total_mass * 9.81, 0.0, 0.0, 0.0])

    def run(ticks: int) -> float:
        for _ in range(ticks):
            l1.adapt(est, DT)
            l1.predict(est, push_wrench, theta, DT)
        return -float(l1.s.force_W @ X)

    assert run(100) > 15.0  # uncapped it answers the wall (clamped at max_force, 20 N)
    l1.pushback_cap = (X, 6.0)
    assert run(1) == pytest.approx(6.0)
    assert run(100) == pytest.approx(6.0)
    l1.pushback_cap = None
    assert run(100) > 15.0


class Aside(Pilot):
    """The scripted pilot with every target shifted sideways: it aims beside the hole."""

    name = "aside"

    def __init__(self, inner: Pilot, dy: float) -> None:
        self.inner, self.dy = inner, dy

    def act(self, obs: Observation) -> EEPose:
        cmd = self.inner.act(obs)
        return EEPose(cmd.pos + np.array([0.0, self.dy, 0.0]), cmd.R, cmd.gripper)

    @property
    def done(self) -> bool:
        return self.inner.done


@pytest.mark.parametrize("guard", [False, True], ids=["no guard", "guard"])
def test_a_peg_aimed_beside_the_hole_is_held_on_the_face_not_pushed_into_the_wrist(params, guard):
    task = make_task("peg_in_hole", 5003)
    r = run_episode(
        params,
        task,
        Aside(scripted_pilot(task, 5003), 0.03),
        seed=5003,
        contact=ContactConfig(enabled=guard),
    )
    assert not r.success  # 3 cm off a 15 mm clearance: no way in
    if guard:
        assert not r.crashed, r.end_reason
        assert r.metrics["peg_tip_depth_m"] < 0.005  # still on the face
    else:  # the jam the guard is for: L1 and the reference push the peg through the jaws
        assert r.crashed and "link4 touched peg" in r.end_reason
