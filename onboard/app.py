"""Assemble and run the onboard service from command-line options."""

from __future__ import annotations

import argparse
import logging
import signal
from pathlib import Path

from flyinghand.onboard.contact import ContactConfig
from flyinghand.onboard.controllers import CONTROLLERS
from flyinghand.onboard.service import OnboardService
from flyinghand.onboard.stack import BACKENDS, StackConfig, build_stack
from flyinghand.shared.acl import onboard_access_control
from flyinghand.shared.certs import find_identity
from flyinghand.shared.keys import Keys
from flyinghand.shared.realtime import (
    ZENOH_THREADS,
    freeze_startup_heap,
    promote_threads,
    take_realtime_priority,
)
from flyinghand.shared.transport import (
    DEFAULT_ENDPOINT,
    DEFAULT_SECURE_ENDPOINT,
    TransportConfig,
    TransportConfigError,
    open_session,
)
from flyinghand.shared.vehicle import DEFAULT_PARAMS_PATH, load_vehicle_params

log = logging.getLogger(__name__)


DEFAULT_RT_PRIORITY = 20
"""SCHED_FIFO priority of the realtime control loop (above the recorder sampler's 10)."""


def add_onboard_args(p: argparse.ArgumentParser, *, default_clock: str = "realtime") -> None:
    p.add_argument(
        "--backend",
        choices=list(BACKENDS),
        default="twin",
        help="twin: the MuJoCo twin; hardware: the vehicle's devices (--config hw.toml); sitl: "
        "the hardware drivers against emulated devices around the twin's physics",
    )
    p.add_argument(
        "--config",
        type=Path,
        default=None,
        metavar="HW_TOML",
        help="the hardware backend's devices (example: onboard/hardware/hw.toml)",
    )
    p.add_argument(
        "--clock",
        choices=["realtime", "lockstep"],
        default=default_clock,
        help="realtime paces to the wall clock; lockstep runs as fast as it can",
    )
    p.add_argument(
        "--listen",
        action="append",
        metavar="ENDPOINT",
        help=f"Zenoh endpoint to listen on (repeatable; default {DEFAULT_ENDPOINT})",
    )
    p.add_argument(
        "--connect",
        action="append",
        metavar="ENDPOINT",
        default=[],
        help="Zenoh endpoint to connect to (repeatable)",
    )
    p.add_argument("--vehicle-id", default="uam0", help="vehicle id in the key expressions")
    p.add_argument(
        "--secure",
        type=Path,
        metavar="KEYS_DIR",
        default=None,
        help="mutual TLS with the onboard certificate in KEYS_DIR (flyinghand keys) and access "
        f"control: ground may command, monitor only read (default endpoint "
        f"{DEFAULT_SECURE_ENDPOINT})",
    )
    p.add_argument(
        "--monitor-estop",
        action="store_true",
        help="with --secure: a monitor certificate may also send e-stop",
    )
    p.add_argument(
        "--params", type=Path, default=DEFAULT_PARAMS_PATH, help="vehicle parameter file (TOML)"
    )
    p.add_argument("--seed", type=int, default=0, help="twin disturbance seed")
    p.add_argument(
        "--start",
        choices=["ground", "hover"],
        default="ground",
        help="twin initial condition: disarmed on the ground, or hovering",
    )
    from flyinghand.onboard.twin.tasks import TASKS

    p.add_argument(
        "--scene",
        choices=list(TASKS),
        default=None,
        help="a manipulation task's scene in the twin (drawn from --seed); the vehicle starts "
        "hovering at the task's start pose",
    )
    p.add_argument(
        "--camera-rate",
        type=float,
        default=None,
        help="camera frame rate (Hz; default: vehicle.toml's [rates] camera_hz)",
    )
    p.add_argument("--no-cameras", action="store_true", help="do not render cameras")
    p.add_argument(
        "--camera-nice",
        type=int,
        default=0,
        help="niceness of the twin's camera renderer (0-19): on a full machine, fewer frames "
        "instead of less time for everything else",
    )
    p.add_argument(
        "--controller",
        choices=CONTROLLERS,
        default="mpc",
        help="mpc: whole-body MPC with L1 adaptation (default); mpc-no-l1; baseline: cascaded "
        "PID + arm IK (the paper's w/o MPC)",
    )
    p.add_argument(
        "--contact-guard",
        action="store_true",
        help="hold a tool driven into a surface that does not give (onboard/contact.py; off by "
        "default: it can latch in free flight on a vehicle whose L1 estimate swings by 10-20 N)",
    )
    p.add_argument(
        "--duration", type=float, default=None, help="stop after this many seconds of onboard time"
    )
    p.add_argument(
        "--rt-priority",
        type=int,
        default=DEFAULT_RT_PRIORITY,
        help="SCHED_FIFO priority of the control loop in realtime (1-99; 0: normal scheduling)",
    )


def onboard_argv(args: argparse.Namespace) -> list[str]:
    """The command line that gives ``args``' onboard options (``add_onboard_args``): how
    ``flyinghand sim`` hands its own onboard options to the vehicle process, every one of them."""
    p = argparse.ArgumentParser(add_help=False)
    add_onboard_args(p)
    argv: list[str] = []
    for action in p._actions:
        value = getattr(args, action.dest, None)
        flag = action.option_strings[0]
        if value is None or value is False:
            continue
        if value is True:
            argv.append(flag)
        elif isinstance(value, list):
            for v in value:
                argv += [flag, str(v)]
        else:
            argv += [flag, str(value)]
    return argv


def stack_config(args: argparse.Namespace) -> StackConfig:
    """The stack the options ask for (``flyinghand-onboard`` and ``flyinghand sim``)."""
    if args.camera_rate is not None and args.camera_rate <= 0:
        raise SystemExit(f"--camera-rate must be > 0, got {args.camera_rate}")
    return StackConfig(
        controller=args.controller,
        backend=args.backend,
        clock=args.clock,
        seed=args.seed,
        start="hover" if args.scene else args.start,
        task=args.scene or "",
        cameras=not args.no_cameras,
        camera_rate_hz=args.camera_rate,
        camera_niceness=args.camera_nice,
        contact=ContactConfig(enabled=args.contact_guard),
        vehicle_id=args.vehicle_id,
        params_path=args.params,
        hardware_config=args.config,
        # Just below the loop: never preempts it, never left holding the interpreter lock
        # behind the twin's renderers.
        publisher_priority=max(0, args.rt_priority - 1) if args.clock == "realtime" else 0,
        # The drivers that close the loop (flight controller, pose, arm servos) just below it
        # too: a browser or an encoder on the companion computer must not delay a servo cycle
        # or a pose (their threads take it as they start, before the heap is frozen).
        device_priority=max(0, args.rt_priority - 1) if args.clock == "realtime" else 0,
    )


def build_service(args: argparse.Namespace) -> OnboardService:
    cfg = stack_config(args)
    params = load_vehicle_params(cfg.params_path)  # a bad file fails before the link opens
    return build_stack(cfg, params=params, session=open_session(onboard_transport(args)))


def onboard_transport(args: argparse.Namespace) -> TransportConfig:
    """The onboard listener: plain on 127.0.0.1 by default; with ``--secure``, mTLS with the
    onboard certificate and the access control that lets ground command and monitor read."""
    if args.secure is None:
        if args.monitor_estop:
            raise TransportConfigError("--monitor-estop needs --secure KEYS_DIR")
        return TransportConfig(
            listen=tuple(args.listen or [DEFAULT_ENDPOINT]), connect=tuple(args.connect)
        )
    return TransportConfig(
        listen=tuple(args.listen or [DEFAULT_SECURE_ENDPOINT]),
        connect=tuple(args.connect),
        secure=find_identity(args.secure, "onboard"),
        access_control=onboard_access_control(
            Keys(args.vehicle_id), monitor_estop=args.monitor_estop
        ),
    )


def run_onboard(args: argparse.Namespace) -> int:
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(levelname)s %(message)s")
    if not 0 <= args.rt_priority <= 99:
        raise SystemExit(f"--rt-priority must be 0 (off) or 1-99, got {args.rt_priority}")
    service = build_service(args)
    signal.signal(signal.SIGTERM, lambda *_: service.stop())
    try:
        if args.backend != "twin":
            # Frozen before the devices start too: the full collection over the models'
            # objects takes ~60 ms, which a running servo bus's 100 ms watchdog barely survives.
            freeze_startup_heap()
        service.start()
        endpoints = ", ".join(onboard_transport(args).listen)
        print(
            f"onboard: {service.backend.name} backend, {args.clock} clock, "
            f"vehicle '{service.keys.vehicle}', listening on {endpoints}",
            flush=True,
        )
        freeze_startup_heap()
        if args.clock == "realtime" and args.rt_priority > 0:
            # Zenoh's acceptor, receive and send threads: a socket's readiness is dispatched
            # by the reactor of the runtime that accepted it ("acc-0"), and only then are the
            # receive threads woken. At normal priority, beside a software-rendering browser
            # and the twin's renderers on a 2-core machine, it waited up to 0.45 s for a CPU
            # while the ground's targets sat in the socket (read from /proc/net/tcp): a
            # target-stale HOLD. The send threads the same way out: with them at normal
            # priority, 12 % of the states onboard put never reached a ground subscriber in one
            # CI run (the test asks for 98 %, met again with them real-time). Not its
            # application and network threads: with those real-time too, a flood of bad
            # payloads cost the loop overruns (26 in 5 s in CI).
            promote_threads(ZENOH_THREADS, max(1, args.rt_priority - 2), "zenoh thread")

            take_realtime_priority(args.rt_priority, "control loop")
        service.run(duration=args.duration)
    except KeyboardInterrupt:
        pass
    finally:
        service.close()
        if service.session is not None:
            service.session.close()
    return 0
