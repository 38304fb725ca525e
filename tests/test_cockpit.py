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
