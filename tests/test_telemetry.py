"""Link latency, the telemetry history behind the plots, and the camera frame tag."""

import cv2
import numpy as np
import pytest
from conftest import make_telemetry
from flyinghand.groundstation.framegate import FrameGate, parse_shown
from flyinghand.groundstation.telemetry import PLOTS, LatencyMonitor, TelemetryHistory
from flyinghand.shared import messages as msg
from flyinghand.shared.messages import Mode
from flyinghand.webui.frametag import FrameTagError, read_tag, tag_jpeg


def telemetry(err_m: float, solve_ms: float, l1=(0.0,) * 6) -> msg.Telemetry:
    return make_telemetry(
        controller="mpc", tick_ms=1.0, ee_error_m=err_m, l1_wrench=l1, solve_ms=solve_ms
    )


def test_latency_counts_each_acknowledged_target_once(vehicle_state):
    def state(ack_seq: int, ack_stamp: float) -> msg.VehicleState:
        return vehicle_state(mode=Mode.TRACKING, target_ack_seq=ack_seq, target_ack_stamp=ack_stamp)

    lat = LatencyMonitor()
    for seq, stamp in ((2, 0.98), (3, 1.0), (4, 1.02), (5, 1.04)):
        lat.sent(seq, stamp)
    assert lat.on_state(state(-1, -1.0), 1.0) is None  # nothing acknowledged yet
    assert lat.on_state(state(3, 1.000), 1.012) == pytest.approx(12.0)
    assert lat.on_state(state(3, 1.000), 1.022) is None  # same ack in the next state message
    assert lat.on_state(state(4, 1.020), 1.028) == pytest.approx(8.0)
    assert lat.on_state(state(5, 1.040), 1.060) == pytest.approx(20.0)
    assert lat.percentile(50) == pytest.approx(12.0)
    assert lat.jitter_ms() == pytest.approx((4.0 + 12.0) / 2)  # mean |change| of 12, 8, 20
    assert lat.total == 3
    assert lat.first_ack_at_or_after(4) == pytest.approx(1.028)
    assert lat.first_ack_at_or_after(2) == pytest.approx(1.012)  # 2 was superseded by 3
    assert lat.first_ack_at_or_after(9) is None
    # Another pilot's target, acknowledged by the vehicle that flies it: a seq this link never
    # sent, or one it sent with another stamp (the other link's clock), is not a latency --
    # also where that stamp lies in our past (a link that started later).
    assert lat.on_state(state(6, 0.5), 1.1) is None
    lat.sent(7, 1.09)
    assert lat.on_state(state(7, 0.3), 1.1) is None
    assert lat.total == 3
    lat.reset()
    lat.sent(1, 2.0)
    assert lat.on_state(state(1, 2.0), 2.005) == pytest.approx(5.0)


def test_history_keeps_the_window_and_splits_series():
    h = TelemetryHistory(window_s=2.0)
    for i in range(30):  # 3 s at 10 Hz
        h.add(0.1 * i, telemetry(0.01 * i, 2.0, l1=(1.0, 2.0, 3.0, 0.1, 0.2, 0.3)), None)
    t, err = h.plot_data("ee_error", now=2.9)
    assert t[0] == pytest.approx(-2.0) and t[-1] == pytest.approx(0.0)
    assert err[-1] == pytest.approx(29.0)  # cm
    t, fx, fy, fz = h.plot_data("l1_force", now=2.9)
    assert (fx[-1], fy[-1], fz[-1]) == (1.0, 2.0, 3.0)
    t, *_ = h.plot_data("latency", now=2.9)
    assert len(t) == 0  # no latency sample yet: no points rather than NaN
    h.add(3.0, telemetry(0.0, float("nan")), 15.0)
    t, lat = h.plot_data("latency", now=3.0)
    assert list(lat) == [15.0]
    _, solve = h.plot_data("solve", now=3.0)
    assert np.all(np.isfinite(solve))  # a NaN solve time is dropped, not plotted
    assert set(PLOTS) == {"ee_error", "solve", "l1_force", "l1_torque", "latency"}
    with pytest.raises(KeyError, match="no plot named 'speed'"):
        h.plot_data("speed", now=3.0)


def test_a_long_history_is_plotted_in_few_points_with_its_spikes():
    h = TelemetryHistory(window_s=20.0)
    for i in range(2000):  # 20 s at 100 Hz, one 1-sample spike in the solve time
        h.add(0.01 * i, telemetry(0.01, 80.0 if i == 1234 else 5.0, l1=(-1.0,) * 6), None)
    t, solve = h.plot_data("solve", now=19.99, max_points=400)
    assert len(t) == len(solve) == 400
    assert solve.max() == 80.0 and solve.min() == 5.0  # kept, not strided away
    assert np.all(np.diff(t) >= 0) and t[0] == pytest.approx(-19.99, abs=1e-4)
    assert t[-1] == pytest.approx(0.0, abs=1e-6)
    _, fx, _, _ = h.plot_data("l1_force", now=19.99, max_points=400)
    assert np.all(fx == -1.0)
    short, _ = h.plot_data("solve", now=19.99, max_points=4000)
    assert len(short) == 2000  # under the limit: every row


def test_frame_tag_round_trip_leaves_the_picture_unchanged():
    img = np.full((48, 64, 3), 120, np.uint8)
    img[10:20, 10:30] = (0, 200, 40)
    jpeg = cv2.imencode(".jpg", img)[1].tobytes()
    tagged = tag_jpeg(jpeg, "ee", 42, 1765650000.123456)
    assert read_tag(tagged) == ("ee", 42, pytest.approx(1765650000.123456))
    decoded = cv2.imdecode(np.frombuffer(tagged, np.uint8), cv2.IMREAD_COLOR)
    assert np.array_equal(decoded, cv2.imdecode(np.frombuffer(jpeg, np.uint8), cv2.IMREAD_COLOR))
    with pytest.raises(FrameTagError, match="not a JPEG"):
        tag_jpeg(b"\x89PNG....", "base", 1, 0.0)
    with pytest.raises(FrameTagError, match="no comment segment"):
        read_tag(jpeg)


def test_frame_gate_sends_the_newest_frame_once_the_last_was_shown():
    gate = FrameGate(ack_timeout_s=0.5)
    assert gate.offer(10, now=0.0)
    assert not gate.offer(10, now=0.01)  # the same frame never goes twice
    assert not gate.offer(12, now=0.03)  # 10 still in flight: 12 waits (and is superseded)
    assert not gate.offer(14, now=0.06)
    gate.on_shown(10, latency_ms=45.0, now=0.08)
    assert gate.offer(16, now=0.09)  # the newest frame when the browser is ready, not 12
    assert gate.sent == 2
    # A lost report: after the timeout the newest frame goes anyway.
    assert not gate.offer(18, now=0.5)
    assert gate.offer(20, now=0.6)
    gate.on_shown(16, latency_ms=60.0, now=0.65)  # a late report of an older frame
    assert gate.in_flight == 20  # does not release the newer one
    gate.on_shown(20, latency_ms=float("nan"), now=0.7)
    assert gate.in_flight is None
    assert gate.latency_p50_ms() == pytest.approx(52.5)  # NaN latency not kept
    assert gate.shown_rate_hz(now=0.7) == pytest.approx(2 / 0.62)
    assert gate.offer(3, now=0.8)  # a restarted camera counts from 0 again: still sent


def test_frame_report_parsing():
    assert parse_shown("ee:42:31.5") == ("ee", 42, 31.5)
    for bad in ("ee:42", "ee:x:1.0", "", "a:b:c:d"):
        with pytest.raises(ValueError):
            parse_shown(bad)
