"""``flyinghand ground`` and ``flyinghand sim``: assemble link, lease and UI from arguments.

``sim`` runs the onboard service (twin backend) as a child process and the ground station in
this one, as on a real vehicle: the two share nothing but Zenoh, so the onboard loop keeps its
own core and its failsafes see a dead ground station exactly as they would in the field.
"""

from __future__ import annotations

import argparse
import contextlib
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable, Iterator
from typing import TYPE_CHECKING

from flyinghand.groundstation.lease import check_token, new_token
from flyinghand.groundstation.link import VehicleLink, add_link_args, link_transport
from flyinghand.onboard.app import onboard_argv
from flyinghand.shared.keys import Keys
from flyinghand.shared.transport import (
    DEFAULT_ENDPOINT,
    DEFAULT_SECURE_ENDPOINT,
    free_loopback_endpoint,
)
from flyinghand.shared.vehicle import DEFAULT_PARAMS_PATH, load_vehicle_params

if TYPE_CHECKING:  # (imported where used: viser is slow to import)
    from flyinghand.webui.station import GroundStation


def add_ground_args(p: argparse.ArgumentParser, *, with_connect: bool = True) -> None:
    if with_connect:
        add_link_args(p)
        p.add_argument("--params", default=DEFAULT_PARAMS_PATH, help="vehicle parameter file")
    p.add_argument(
        "--host",
        default="127.0.0.1",
        help="address the web UI binds (default 127.0.0.1; 0.0.0.0 serves every interface)",
    )
    p.add_argument("--port", type=int, default=8080, help="web UI port (0: any free port)")
    p.add_argument(
        "--token", default=None, help="control token (default: a random one, printed in the URL)"
    )
    p.add_argument(
        "--record",
        metavar="DIR",
        help="record episodes into this LeRobotDataset v3.0 directory (created, or reopened "
        "and appended to); controls in the panel's Record folder, keys R/S/D",
    )
    p.add_argument("--task", default="teleop", help="task name stored with recorded episodes")
    p.add_argument(
        "--record-rerun",
        action="store_true",
        help="with --record: each kept episode also as DIR/rerun/episode_NNNNNN.rrd (rerun FILE)",
    )
    p.add_argument(
        "--rerun",
        action="store_true",
        help="also serve the vehicle live in a Rerun web viewer on 127.0.0.1 (ports 9876, 9090)",
    )
    p.add_argument(
        "--record-images",
        choices=["video", "jpeg"],
        default="video",
        help="camera frames as H.264 video per episode (default), or the cameras' JPEGs in the "
        "data files (no re-encoding: far less CPU, ~2x the disk)",
    )
    p.add_argument(
        "--playback",
        metavar="DIR",
        help="dataset whose episodes the Playback folder can show beside the live vehicle "
        "(default: the --record directory)",
    )
    p.add_argument(
        "--policy",
        metavar="RUN",
        help="ACT policy for the Autopilot folder: a training run directory or its .pt "
        "(filled into the policy field; Load, Preview, Engage there)",
    )
    p.add_argument(
        "--host-gamepad",
        action="store_true",
        help="also read a gamepad plugged into this machine (SDL): it drives the target for the "
        "browser that has control while that browser reports no gamepad of its own",
    )


def _scene(args: argparse.Namespace) -> dict | None:
    """The twin's task scene that ``flyinghand sim --scene`` flies (None for ``ground``)."""
    name = getattr(args, "scene", None)
    if not name:
        return None
    from flyinghand.onboard.twin.tasks import make_task

    return {"task": name, "seed": args.seed, "layout": make_task(name, args.seed).layout}


def open_station(
    args: argparse.Namespace, connect: list[str], restart_vehicle: Callable[[], str] | None = None
):
    from flyinghand.webui.station import GroundStation

    params = load_vehicle_params(args.params)
    host_pad = None
    if args.host_gamepad:
        from flyinghand.groundstation.hostpad import HostGamepad

        host_pad = HostGamepad()  # raises HostPadError, naming SDL's reason
        host_pad.start()
    # ``sim`` has no --identity: its keys folder holds one ground certificate.
    transport = link_transport(args.secure, connect, getattr(args, "identity", None))
    link = VehicleLink(transport, Keys(args.vehicle_id))
    recording = None
    stations: list[GroundStation] = []
    if args.record:
        from flyinghand.groundstation.recorder import EpisodeRecording

        cameras = {c.name: (c.height, c.width) for c in params.cameras}
        # The recorder's action is what the station commands: bound once it exists.
        recording = EpisodeRecording(
            args.record,
            link,
            lambda: stations[0].command(),
            cameras,
            image_format=args.record_images,
            scene=_scene(args),
            rerun=args.record_rerun,
        )
    elif args.record_rerun:
        link.close()
        raise ValueError("--record-rerun needs --record DIR")
    station = GroundStation(
        link,
        params,
        token=args.token or new_token(),
        host=args.host,
        port=args.port,
        host_pad=host_pad,
        recording=recording,
        task=args.task,
        playback=args.playback,
        policy=args.policy,
        restart_vehicle=restart_vehicle,
    )
    stations.append(station)
    station.start()
    if args.rerun:
        from flyinghand.groundstation.monitor import LiveMonitor

        try:
            station.live_monitor = LiveMonitor(link, [c.name for c in params.cameras])
        except BaseException:
            station.close()
            link.close()
            raise
    return link, station


def _serve_until_signal(extra_alive=lambda: True) -> None:
    done = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: done.set())
    try:
        while not done.is_set() and extra_alive():
            done.wait(0.2)
    except KeyboardInterrupt:
        pass


def _announce(station: GroundStation) -> None:
    print(f"ground station: open {station.url}", flush=True)
    # A second port: a remote browser needs both (a firewall or a forwarded port too).
    print(f"camera feeds: {station.feed_url} (the page connects to it)", flush=True)
    if station.live_monitor is not None:
        print(f"rerun: open {station.live_monitor.url}", flush=True)


def run_ground(args: argparse.Namespace) -> int:
    link, station = open_station(args, args.connect)
    _announce(station)
    try:
        _serve_until_signal()
    finally:
        station.close()
        link.close()
    return 0


def onboard_command(*options: str) -> list[str]:
    """The onboard service as a child process of this Python, with ``options``."""
    return [sys.executable, "-m", "flyinghand.onboard.cli", *options]


@contextlib.contextmanager
def onboard_process(*options: str, quiet: bool = False) -> Iterator[tuple[subprocess.Popen, str]]:
    """The onboard service as a child process on a free loopback port, for benches and tests:
    yields (process, endpoint); terminated on exit."""
    endpoint = free_loopback_endpoint()
    proc = subprocess.Popen(
        onboard_command("--listen", endpoint, *options),
        stdout=subprocess.DEVNULL if quiet else None,
    )
    try:
        yield proc, endpoint
    finally:
        proc.terminate()
        proc.wait(timeout=10)


class OnboardChild:
    """``flyinghand sim``'s onboard service: a child process that can die (a crash, a kill)
    and be started again from the page, while the ground station stays up."""

    def __init__(self, cmd: list[str]) -> None:
        self.cmd = cmd
        self.proc = subprocess.Popen(cmd)
        self.reported = False

    def alive(self) -> bool:
        return self.proc.poll() is None

    def check(self) -> None:
        """Say once, in the terminal, that the onboard service exited and what happens now."""
        if self.alive() or self.reported or self.proc.returncode == 0:
            return  # (0: a --duration run that ended)
        self.reported = True
        print(
            f"flyinghand sim: the onboard service exited with code {self.proc.returncode} "
            "(its output is above). The ground station stays up and shows LINK LOST; restart "
            "the twin from the page (Restart the twin), or press Ctrl-C to quit.",
            file=sys.stderr,
            flush=True,
        )

    def restart(self) -> str:
        if self.alive():
            return "the twin is running"
        self.proc = subprocess.Popen(self.cmd)
        self.reported = False
        print("flyinghand sim: onboard service restarted", file=sys.stderr, flush=True)
        return "the twin is starting again (it starts on the ground, disarmed)"

    def stop(self) -> None:
        if self.alive():
            self.proc.send_signal(signal.SIGTERM)
            try:
                self.proc.wait(timeout=5)
            except subprocess.TimeoutExpired:
                self.proc.kill()


def run_sim(args: argparse.Namespace) -> int:
    check_token(args.token)  # before the vehicle starts: a bad option costs no start-up
    if not args.listen:
        args.listen = [DEFAULT_ENDPOINT if args.secure is None else DEFAULT_SECURE_ENDPOINT]
    endpoint = args.listen[0]
    cmd = onboard_command(*onboard_argv(args))
    onboard = OnboardChild(cmd)
    try:
        time.sleep(0.5)
        if not onboard.alive():
            if onboard.proc.returncode == 0:
                return 0  # a short --duration already ran out
            print(
                f"flyinghand sim: the onboard service exited ({onboard.proc.returncode}) before "
                "the ground station started: see its error above",
                file=sys.stderr,
            )
            return 1
        link, station = open_station(args, [endpoint], restart_vehicle=onboard.restart)
        _announce(station)
        try:
            # A --duration run ends with the onboard service; otherwise only a signal ends it.
            def keep_serving() -> bool:
                onboard.check()
                return args.duration is None or onboard.alive()

            _serve_until_signal(keep_serving)
        finally:
            station.close()
            link.close()
    finally:
        onboard.stop()
    code = onboard.proc.returncode
    return 0 if code in (0, -signal.SIGTERM, None) else 1
