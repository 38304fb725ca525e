"""Operator-side lines built from onboard telemetry."""

from conftest import make_telemetry
from flyinghand.groundstation.cockpit import link_health
from flyinghand.shared import messages as msg


def test_a_healthy_link_says_nothing():
    assert link_health(make_telemetry()) is None


def test_the_link_line_names_only_what_happened():
    line = link_health(make_telemetry(oversize_payloads=3, rejections_suppressed=120))
    assert line == "onboard link: 3 oversize payloads, 120 rejections summarised"


def test_the_operator_log_keeps_a_repeated_line_once_with_its_count_newest_first():
    from flyinghand.groundstation.cockpit import OperatorLog

    log = OperatorLog(keep=3)
    log.add("track refused: no fresh target", 100.0)
    for i in range(40):  # a burst of one rejection
        log.add("REJECTED [outside_workspace] z=0.05", 101.0 + i)
    log.add("sent ESTOP (browser 1)", 200.0)
    lines = log.lines(6)
    assert len(lines) == 3
    assert lines[0].endswith("sent ESTOP (browser 1)")
    assert lines[1].endswith("z=0.05 (×40)")
    assert lines[2].endswith("no fresh target")  # not pushed out by the burst
    for i in range(3):
        log.add(f"other {i}", 300.0 + i)
    assert [x.split("` ")[1] for x in log.lines(6)] == ["other 2", "other 1", "other 0"]


def _state(mode: msg.Mode, z: float) -> msg.VehicleState:
    zero3 = (0.0, 0.0, 0.0)
    quat = (1.0, 0.0, 0.0, 0.0)
    return msg.VehicleState(
        mode=mode, base_pos=(0.0, 0.0, z), base_quat=quat, base_vel=(0.0,) * 6,
        theta=(0.0,) * 4, ee_pos=zero3, ee_quat=quat, gripper=0.0,
        ee_target_pos=zero3, ee_target_quat=quat,
    )  # fmt: skip


def test_the_buttons_offer_what_onboard_would_accept_now():
    from flyinghand.groundstation.cockpit import possible_requests
    from flyinghand.shared.vehicle import default_params

    gear = 0.2
    M = msg.Mode

    def possible(mode, z, *, ctrl=True, age=0.05):
        return possible_requests(
            _state(mode, z),
            age,
            is_controller=ctrl,
            safety=default_params().limits,
            gear_height=gear,
        )

    on_ground, flying = gear + 0.01, 1.2
    assert possible(M.DISARMED, on_ground) == {"arm"}
    assert possible(M.HOVER, flying) == {"track", "hold", "land"}
    assert possible(M.TRACKING, flying) == {"hold", "land"}  # Track again would change nothing
    assert possible(M.HOLD, flying) == {"track", "land"}
    assert possible(M.LAND, flying) == {"hold"}  # no disarm in the air
    assert possible(M.LAND, on_ground) == {"hold", "disarm"}
    assert possible(M.ESTOP, flying) == set()  # reset only once on the ground
    assert possible(M.ESTOP, on_ground) == {"reset"}
    assert possible(M.DISARMED, flying) == set()  # carried off the ground: no arming
    assert possible(M.HOVER, flying, ctrl=False) == set()  # watch-only
    assert possible(M.HOVER, flying, age=2.0) == set()  # link lost


def test_the_battery_as_the_status_bar_shows_it():
    from flyinghand.groundstation.cockpit import battery_text

    assert battery_text(None) == "battery –"
    assert battery_text(make_telemetry()) == "battery –"  # a backend that does not measure it
    assert (
        battery_text(make_telemetry(battery_v=23.46, battery_charge=0.781)) == "battery 23.5 V 78 %"
    )
    assert battery_text(make_telemetry(battery_v=21.9, battery_charge=0.2)) == (
        "**battery 21.9 V 20 % LOW: land**"
    )
    assert battery_text(make_telemetry(battery_v=24.0)) == "battery 24.0 V"  # charge unknown


def test_the_arming_line_says_why_not_and_nothing_while_flying():
    from flyinghand.groundstation.cockpit import readiness_line

    M = msg.Mode
    assert readiness_line(_state(M.DISARMED, 0.0), 0.05, True) == "ready to arm"
    assert readiness_line(_state(M.ESTOP, 0.0), 0.05, True).startswith("not ready: e-stop")
    for mode in (M.HOVER, M.TRACKING, M.HOLD, M.LAND):
        assert readiness_line(_state(mode, 1.0), 0.05, True) == "", mode
    # Not for a watcher, nor on a lost link: those still say why.
    assert readiness_line(_state(M.HOVER, 1.0), 0.05, False).startswith("not ready: watch-only")
    assert readiness_line(_state(M.HOVER, 1.0), 2.0, True).startswith("not ready: no state")
    assert readiness_line(None, None, True).startswith("not ready: no state")
