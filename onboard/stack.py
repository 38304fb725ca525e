"""The one place an onboard stack is assembled: ``StackConfig`` -> ``build_stack``.

A stack is the vehicle's backend, its clock, the flight stack (``controllers.py``: the
EE-centric controller and the base-centric one for take-off, hover and landing) and the
onboard service that runs them with the limits and rates of ``vehicle.toml``. The onboard CLI,
every bench, demos, evaluation, replay, the episode runner and the tests build through here,
so a flight in any of them is flown by the same stack for the same options.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Literal

import zenoh
from flyinghand.onboard.clock import ClockMode, make_clock
from flyinghand.onboard.contact import ContactConfig
from flyinghand.onboard.controller import Controller
from flyinghand.onboard.controllers import (
    CONTROLLERS,
    ControllerName,
    make_base_controller,
    make_controller,
)
from flyinghand.onboard.l1 import L1Config
from flyinghand.onboard.mpc.config import MPCConfig
from flyinghand.onboard.service import OnboardService
from flyinghand.onboard.twin.disturbances import DisturbanceConfig
from flyinghand.shared.keys import Keys
from flyinghand.shared.messages import Mode
from flyinghand.shared.vehicle import DEFAULT_PARAMS_PATH, VehicleParams, load_vehicle_params

BackendName = Literal["twin", "hardware", "sitl"]
BACKENDS: tuple[BackendName, ...] = ("twin", "hardware", "sitl")
"""twin: the MuJoCo twin; hardware: the vehicle's devices (``hardware_config``); sitl: the
hardware drivers against the emulated devices (``onboard/hardware/emulators``) around the
twin's plant, in a process of their own."""
Start = Literal["ground", "hover"]


@dataclass(frozen=True)
class StackConfig:
    """Everything that decides how a stack flies, and nothing about how it is started."""

    controller: ControllerName = "mpc"
    backend: BackendName = "twin"
    clock: ClockMode = "realtime"
    """realtime paces to the wall clock (cameras render in their own process); lockstep runs as
    fast as it can, deterministically (cameras inline)."""
    seed: int = 0
    """The twin's draw: model mismatch, wind, sensor noise."""
    start: Start = "ground"
    """Disarmed on its gear, or hovering (with the EE at ``hover_ee``)."""
    task: str = ""
    """A manipulation task's scene (``onboard/twin/tasks``); the vehicle starts hovering at the
    task's start pose."""
    task_seed: int | None = None
    """The task's layout draw (None: ``seed``)."""
    hover_ee: tuple[float, float, float] = (0.0, 0.0, 1.3)
    disturbances: DisturbanceConfig = DisturbanceConfig()
    cameras: bool = True
    camera_rate_hz: float | None = None
    """None: ``vehicle.toml [rates] camera_hz``."""
    camera_niceness: int = 0
    vehicle_id: str = "uam0"
    params_path: Path = DEFAULT_PARAMS_PATH
    publisher_priority: int = 0
    """SCHED_FIFO priority of the outbox's publishers (give it just below a real-time loop's)."""
    device_priority: int = 0
    """SCHED_FIFO priority of the hardware drivers' threads (PX4, mocap, servos)."""
    l1: L1Config | None = None
    """The L1 loops' gains (None: the paper's)."""
    mpc: MPCConfig | None = field(default=None, hash=False)
    """The MPC's weights, horizon and solver options (None: the paper's)."""
    contact: ContactConfig = ContactConfig()
    """The contact guard (``onboard/contact.py``): off by default; ``enabled=True`` turns it on."""
    hardware_config: Path | None = None
    """``hw.toml`` of the hardware backend (required with ``backend="hardware"``)."""

    def __post_init__(self) -> None:
        if self.controller not in CONTROLLERS:
            raise ValueError(
                f"controller {self.controller!r} must be one of {', '.join(CONTROLLERS)}"
            )
        if self.backend not in BACKENDS:
            raise ValueError(f"backend {self.backend!r} must be one of {', '.join(BACKENDS)}")
        if self.backend == "hardware" and self.hardware_config is None:
            raise ValueError("the hardware backend needs a hardware config (--config hw.toml)")
        if self.backend != "twin" and self.clock != "realtime":
            raise ValueError(f"the {self.backend} backend runs in realtime only")
        if self.backend != "twin" and self.task:
            raise ValueError(f"task scenes are the twin's; the {self.backend} backend has none")
        if self.start not in ("ground", "hover"):
            raise ValueError(f"start {self.start!r} must be 'ground' or 'hover'")
        if self.camera_rate_hz is not None and not self.camera_rate_hz > 0:
            raise ValueError(f"camera rate must be > 0 Hz, got {self.camera_rate_hz}")

    @property
    def initial_mode(self) -> Mode:
        return Mode.HOVER if self.start == "hover" or self.task else Mode.DISARMED


@dataclass(frozen=True)
class FlightStack:
    """What flies: comparable, so two entry points can be shown to fly the same stack."""

    controller: str
    """The EE-centric controller's chain, outermost first (e.g. 'L1Controller(MPCController)')."""
    base_controller: str
    limits: object
    rates: object
    mpc: object
    l1: object


def _chain(c: Controller) -> str:
    inner = getattr(c, "inner", None)  # L1Controller wraps the controller it augments
    return type(c).__name__ if inner is None else f"{type(c).__name__}({_chain(inner)})"


def flight_stack(service: OnboardService) -> FlightStack:
    ctrl = service.controller
    core = getattr(ctrl, "inner", ctrl)
    l1 = getattr(ctrl, "l1", None)
    return FlightStack(
        controller=_chain(ctrl),
        base_controller=_chain(service.base_controller),
        limits=service.safety,
        rates=service.params.rates,
        mpc=getattr(core, "config", None),
        l1=None if l1 is None else l1.config,
    )


def build_stack(
    cfg: StackConfig,
    *,
    params: VehicleParams | None = None,
    session: zenoh.Session | None = None,
) -> OnboardService:
    """The onboard service of ``cfg``, not started. ``params``: an already loaded vehicle (else
    ``cfg.params_path``); ``session``: publish and listen on it (None: in-process only)."""
    params = params or load_vehicle_params(cfg.params_path)
    clock = make_clock(cfg.clock, params.rates.control_period_s)
    backend = _backend(cfg, params, clock)
    return OnboardService(
        params,
        backend,
        clock,
        make_controller(cfg.controller, params, l1=cfg.l1, mpc=cfg.mpc),
        base_controller=make_base_controller(cfg.controller, params),
        keys=Keys(cfg.vehicle_id),
        session=session,
        initial_mode=cfg.initial_mode,
        publisher_priority=cfg.publisher_priority,
        controller_name=cfg.controller,
        contact=cfg.contact,
    )


def _backend(cfg: StackConfig, params: VehicleParams, clock):
    # Imported here: the hardware backend needs no MuJoCo, the twin no device drivers.
    if cfg.backend == "hardware":
        from flyinghand.onboard.hardware.backend import HardwareBackend
        from flyinghand.onboard.hardware.config import load_hardware_config

        assert cfg.hardware_config is not None
        return HardwareBackend(
            params,
            clock,
            load_hardware_config(cfg.hardware_config),
            device_priority=cfg.device_priority,
        )
    if cfg.backend == "sitl":
        from flyinghand.onboard.hardware.sitl import SitlBackend, SitlConfig

        return SitlBackend(
            params,
            clock,
            SitlConfig(
                seed=cfg.seed,
                start=cfg.start,
                hover_ee=cfg.hover_ee,
                params_path=cfg.params_path,
                camera_rate_hz=cfg.camera_rate_hz or params.rates.camera_hz,
                cameras=cfg.cameras,
            ),
            device_priority=cfg.device_priority,
        )
    from flyinghand.onboard.twin.twin import TwinBackend, TwinConfig

    return TwinBackend(
        params,
        clock,
        TwinConfig(
            seed=cfg.seed,
            start="hover" if cfg.task else cfg.start,
            hover_ee=cfg.hover_ee,
            task=cfg.task,
            task_seed=cfg.seed if cfg.task_seed is None else cfg.task_seed,
            disturbances=cfg.disturbances,
            cameras=cfg.cameras,
            camera_rate_hz=cfg.camera_rate_hz or params.rates.camera_hz,
            threaded_cameras=cfg.clock == "realtime",
            camera_niceness=cfg.camera_niceness,
        ),
    )
