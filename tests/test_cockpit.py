"""Operator-side lines built from onboard telemetry."""

from flyinghand.groundstation.cockpit import link_health
from flyinghand.shared import messages as msg


def _telemetry(**counters) -> msg.Telemetry:
    zeros6 = (0.0,) * 6
    return msg.Telemetry(
        controller="mpc+l1",
        mode=msg.Mode.TRACKING,
        tick_ms=5.0,
        period_ms=10.0,
        overruns=0,
        ee_error_m=0.01,
        wrench_cmd=zeros6,
        rotor_thrusts=zeros6,
        saturated=False,
        theta_cmd=(0.0,) * 4,
        **counters,
    )


def test_a_healthy_link_says_nothing():
    assert link_health(_telemetry()) is None


def test_the_link_line_names_only_what_happened():
    line = link_health(_telemetry(oversize_payloads=3, rejections_suppressed=120))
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
