"""Does a vehicle reachable over Zenoh fly? arm -> take off -> track a circle -> land, as a
station would, with its figures: the check a deployment (the compose stack's ``test`` profile,
``docker/ci.sh``) runs before anyone opens the UI. Exit 0 when every phase passed, 1 naming
the phase that did not.

    python -m flyinghand.groundstation.flightcheck --connect tcp/127.0.0.1:7447
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
from flyinghand.groundstation.link import VehicleLink
from flyinghand.shared.messages import Mode, Telemetry, VehicleState
from flyinghand.shared.transport import TransportConfig, TransportConfigError
from flyinghand.shared.waiting import wait_until

PERIOD_S = 0.02
CIRCLE_RADIUS_M = 0.15
CIRCLE_RAD_S = 0.6


class CheckFailed(RuntimeError):
    """A phase did not go as a station expects (the message names it)."""


def _wait(link: VehicleLink, done: Callable[[], bool], seconds: float, what: str) -> None:
    try:
        wait_until(done, seconds, what, interval=PERIOD_S)
    except TimeoutError:
        raise CheckFailed(f"{what}: not within {seconds:.0f} s ({_seen(link)})") from None


def _seen(link: VehicleLink) -> str:
    """The vehicle's mode, or how long it has been silent."""
    if link.state.latest is None:
        return "no vehicle state"
    age = time.monotonic() - link.state.arrivals[-1]
    mode = link.state.latest.mode.value
    return f"vehicle {mode}" if age <= 0.5 else f"no vehicle state for {age:.1f} s, last {mode}"


def fly_check(link: VehicleLink, *, track_s: float = 10.0) -> dict[str, float | str]:
    figures: dict[str, float | str] = {}
    _wait(link, lambda: link.state.latest is not None, 30, "first vehicle state")
    st = link.state.latest
    if st.mode is Mode.DISARMED:
        link.send_mode("arm")
    _wait(link, lambda: link.state.latest.mode is Mode.HOVER, 10, "HOVER after 'arm'")
    t0 = time.monotonic()
    # The take-off ends once the base is steady at hover height with the arm unfolded;
    # 'track' sent meanwhile waits onboard for it (up to 10 s), so ask again until TRACKING.
    asked = 0.0
    while link.state.latest.mode is not Mode.TRACKING:
        if time.monotonic() - t0 > 25:
            raise CheckFailed(f"TRACKING after the take-off: {_seen(link)}")
        link.send_target(tuple(link.state.latest.ee_target_pos))
        if time.monotonic() - asked > 1.0:
            link.send_mode("track")
            asked = time.monotonic()
        time.sleep(PERIOD_S)
    figures["takeoff_to_tracking_s"] = time.monotonic() - t0
    center = np.array(link.state.latest.ee_target_pos)
    n0, start = link.state.count, time.monotonic()
    s0, tel0 = link.state.latest, link.telemetry.latest
    errors = []
    while (t := time.monotonic() - start) < track_s:  # bounded by track_s
        a = CIRCLE_RAD_S * t
        goal = center + CIRCLE_RADIUS_M * np.array([math.sin(a), 1 - math.cos(a), 0.0])
        link.send_target(tuple(float(v) for v in goal))
        s = link.state.latest
        if s.mode is not Mode.TRACKING or time.monotonic() - link.state.arrivals[-1] > 0.5:
            raise CheckFailed(f"tracking the circle: {_seen(link)}")
        errors.append(float(np.linalg.norm(np.array(s.ee_pos) - np.array(s.ee_target_pos))))
        time.sleep(PERIOD_S)
    received = link.state.count - n0
    figures["state_rate_hz"] = received / track_s
    figures.update(_where_states_went(s0, link.state.latest, tel0, link.telemetry.latest, received))
    figures["ee_error_cm_rms"] = 100 * float(np.sqrt(np.mean(np.square(errors))))
    figures["camera_frames"] = float(sum(s.count for s in link.cameras.values()))
    link.send_mode("land")
    t0 = time.monotonic()
    _wait(link, lambda: link.state.latest.mode is Mode.DISARMED, 30, "touchdown after 'land'")
    figures["land_s"] = time.monotonic() - t0
    return figures


def _where_states_went(
    s0: VehicleState,
    s1: VehicleState,
    tel0: Telemetry | None,
    tel1: Telemetry | None,
    received: int,
) -> dict[str, float]:
    """Splits a low received state rate into its causes: the loop ticking slower (state seq
    advances once a tick, its stamp on the onboard clock) or states lost between the loop and
    this process (superseded in the outbox before sending, or dropped on the link)."""
    ticks = s1.seq - s0.seq
    span = s1.stamp - s0.stamp
    out = {
        "onboard_tick_hz": ticks / span if span > 0 else 0.0,
        "state_delivered_pct": 100.0 * received / ticks if ticks > 0 else 0.0,
    }
    if tel0 is not None and tel1 is not None:
        out["late_ticks"] = float(tel1.late_ticks - tel0.late_ticks)
        out["overruns"] = float(tel1.overruns - tel0.overruns)
        out["states_superseded"] = float(tel1.messages_superseded - tel0.messages_superseded)
    return out


def _rate_problem(figures: dict[str, float | str], min_rate_hz: float) -> str:
    rate = figures["state_rate_hz"]
    why = (
        f"onboard ticked at {figures['onboard_tick_hz']:.0f} Hz"
        f" ({figures.get('late_ticks', -1):.0f} ticks late, {figures.get('overruns', -1):.0f}"
        f" skipped), {figures['state_delivered_pct']:.0f} % of its states arrived"
        f" ({figures.get('states_superseded', -1):.0f} outbox messages superseded)"
    )
    return f"state at {rate:.0f} Hz < {min_rate_hz:.0f}: {why}"


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(
        prog="python -m flyinghand.groundstation.flightcheck", description=__doc__.split("\n\n")[0]
    )
    p.add_argument("--connect", default="tcp/127.0.0.1:7447", help="the vehicle's endpoint")
    p.add_argument("--track-s", type=float, default=10.0, help="seconds on the circle")
    p.add_argument("--min-rate-hz", type=float, default=80.0, help="least state rate to pass")
    p.add_argument("--max-error-cm", type=float, default=10.0, help="largest EE RMS to pass")
    p.add_argument("--json", type=Path, help="write the figures here")
    args = p.parse_args(argv)
    try:
        link = VehicleLink(TransportConfig(mode="client", connect=(args.connect,)), source="check")
    except TransportConfigError as exc:
        print(f"flightcheck: {exc}", file=sys.stderr)
        return 1
    try:
        figures = fly_check(link, track_s=args.track_s)
    except CheckFailed as exc:
        print(f"flightcheck: FAILED at {exc}", file=sys.stderr)
        return 1
    finally:
        link.close()
    for k, v in figures.items():
        print(f"{k:24s} {v:.2f}" if isinstance(v, float) else f"{k:24s} {v}")
    if args.json:
        args.json.write_text(json.dumps(figures, indent=1))
    problems = []
    if figures["state_rate_hz"] < args.min_rate_hz:
        problems.append(_rate_problem(figures, args.min_rate_hz))
    if figures["ee_error_cm_rms"] > args.max_error_cm:
        problems.append(f"EE error {figures['ee_error_cm_rms']:.1f} cm > {args.max_error_cm}")
    if problems:
        print(f"flightcheck: FAILED: {'; '.join(problems)}", file=sys.stderr)
        return 1
    print("flightcheck: passed")
    return 0


if __name__ == "__main__":
    sys.exit(main())
