"""``flyinghand bench stream``: does the operator's target stream keep the vehicle tracking?

The stack as ``flyinghand sim`` runs it (onboard twin in its own process: MPC + L1, both
cameras 640x480 at 30 Hz; the ground station in this one), the vehicle hovering, and one
headless Chromium page with the 3D view and both camera feeds, as an operator has it. The page
itself drags the target gizmo round a circle (30 updates/s, through viser's websocket as a
mouse drag does) while the vehicle tracks, for ``--seconds``.

Figures: target-stale HOLDs onboard (each is resumed with Track, as an operator would, and
counted); the stream onboard receives (the relay's put times: period p50/p99/max, repeats of a
target while the station's interpreter was stalled); the station's own target updates (its
sender's period); EE error; camera frames shown in the browser and their capture -> shown age;
onboard loop overruns.
"""

from __future__ import annotations

import argparse
import contextlib
import time
from collections.abc import Iterator

import numpy as np
from flyinghand.groundstation.sendclock import stream_figures
from flyinghand.shared import messages as msg
from flyinghand.shared.benchreport import percentiles, report
from flyinghand.shared.messages import Mode
from flyinghand.webui.bench import _wait
from flyinghand.webui.gizmo import owner_scope
from flyinghand.webui.station import CAMERAS

_CIRCLE = """([c, r, period, owner]) => {
  const t0 = performance.now();
  window.__fhDrag = setInterval(() => {
    const a = 2 * Math.PI * (performance.now() - t0) / (1000 * period);
    window.__viserMutable.sendMessage({type: "TransformControlsUpdateMessage", name: "/target",
      wxyz: [1, 0, 0, 0], position: [c[0] + r * Math.cos(a) - r, c[1] + r * Math.sin(a), c[2]],
      owner: owner});
  }, 33);
}"""
RADIUS_M = 0.15
LAP_S = 20.0


@contextlib.contextmanager
def _session(args: argparse.Namespace) -> Iterator[tuple]:
    from flyinghand.groundstation.link import VehicleLink
    from flyinghand.shared.transport import TransportConfig
    from flyinghand.shared.vehicle import load_vehicle_params
    from flyinghand.webui.app import onboard_process
    from flyinghand.webui.station import GroundStation

    with onboard_process("--start", "hover", "--controller", args.controller, quiet=True) as (
        onboard,
        endpoint,
    ):
        link = VehicleLink(TransportConfig(connect=(endpoint,)))
        station = GroundStation(link, load_vehicle_params(), token="bench-token-123", port=0)
        updates: list[float] = []
        send = link.send_target

        def timed_send(*a, **k) -> int:
            seq = send(*a, **k)
            updates.append(time.monotonic())
            return seq

        link.send_target = timed_send  # the station's own target updates, timed
        station.start()
        try:
            _wait(lambda: link.state.latest is not None, 60, "vehicle state")
            yield onboard, link, station, updates
        finally:
            station.close()
            link.close()


class _WireLog:
    """All the relay's put times over a long run (its shared ring keeps the newest 1024)."""

    def __init__(self, relay) -> None:
        self.relay = relay
        self.times: list[float] = []

    def poll(self) -> None:
        last = self.times[-1] if self.times else -np.inf
        for t in self.relay.put_times():
            if not np.isfinite(t) or t > last:
                self.times.append(float(t))


def _track(link, station) -> None:
    station.start_tracking()
    _wait(lambda: link.state.latest.mode is Mode.TRACKING, 5.0, "TRACKING")


def _run(args: argparse.Namespace, onboard, link, station, updates) -> dict[str, float | int]:
    from flyinghand.webui.browser import launch_chromium
    from playwright.sync_api import sync_playwright

    figures: dict[str, float | int] = {"seconds": args.seconds}
    with sync_playwright() as pw:
        browser = launch_chromium(pw, nice=args.browser_nice)
        try:
            page = browser.new_page(viewport={"width": 1280, "height": 720})
            page.goto(station.url)
            page.get_by_text("you have control").wait_for(timeout=60_000)
            _wait(lambda: {"base", "ee"} <= set(link.cameras), 60, "both cameras")
            _track(link, station)
            centre = list(link.state.latest.ee_pos)
            statuses0, tel0 = link.status_total, link.telemetry.latest
            wire = _WireLog(link.relay)
            wire.poll()
            repeats0, n_updates = link.relay.repeats, len(updates)
            frames0 = page.evaluate("() => window.__fhFrames.length")
            page.evaluate(_CIRCLE, [centre, RADIUS_M, LAP_S, owner_scope(station.lease.holder)])
            holds, errors = 0, []
            t0 = time.monotonic()
            while (now := time.monotonic()) - t0 < args.seconds:
                if link.state.latest.mode is Mode.HOLD:
                    holds += 1  # counted, then resumed as an operator would
                    _track(link, station)
                tel = link.telemetry.latest
                if isinstance(tel, msg.Telemetry):
                    errors.append(100 * tel.ee_error_m)
                wire.poll()
                time.sleep(max(0.0, 0.1 - (time.monotonic() - now)))
            window = time.monotonic() - t0
            # What the window saw, taken before the browser closes: its disconnect releases
            # control, the stream stops and onboard holds 0.3 s later, by design (a bench that
            # counted after closing reported that HOLD, and the gap before it, as the stream's).
            wire.poll()
            n_new = link.status_total - statuses0
            new = list(link.statuses)[-n_new:] if n_new else []
            page.evaluate("() => clearInterval(window.__fhDrag)")
            records = page.evaluate(f"() => window.__fhFrames.slice({frames0})")
        finally:
            browser.close()
    stale = [s for s in new if s.code is msg.StatusCode.TARGET_STALE]
    end = t0 + window
    on_wire = stream_figures(np.array([t for t in wire.times if t0 <= t <= end or np.isnan(t)]))
    own = stream_figures(np.array(updates[n_updates:]))
    if on_wire is None or own is None:
        raise RuntimeError("the target stream did not run: no periods to measure")
    tel = link.telemetry.latest
    figures |= {
        "target_stale_holds": max(holds, len(stale)),
        "stream_rate_hz": on_wire["rate_hz"],
        "stream_period_ms_p50": on_wire["period_ms_p50"],
        "stream_period_ms_p99": on_wire["period_ms_p99"],
        "stream_period_ms_max": on_wire["period_ms_max"],
        "stream_repeats": link.relay.repeats - repeats0,
        "station_update_period_ms_p50": own["period_ms_p50"],
        "station_update_period_ms_p99": own["period_ms_p99"],
        "station_update_period_ms_max": own["period_ms_max"],
        **percentiles(errors, "ee_error", "cm"),
        "onboard_loop_overruns": tel.overruns - tel0.overruns,
        "onboard_alive": int(onboard.poll() is None),
    }
    for cam in CAMERAS:
        rows = [r for r in records if r[0] == cam]
        figures[f"{cam}_shown_frames_per_s"] = len(rows) / window
        if rows:
            figures |= percentiles([r[3] - r[2] for r in rows], f"{cam}_capture_to_shown", "ms")
    return figures


def run_bench_stream(args: argparse.Namespace) -> int:
    if args.seconds <= 0:
        raise SystemExit(f"--seconds must be > 0, got {args.seconds}")
    with _session(args) as (onboard, link, station, updates):
        figures = _run(args, onboard, link, station, updates)
    report("stream", figures, args.json)
    return 0
