"""One task episode in lockstep: pilot -> onboard service (checks, controller) -> twin.

The pilot's targets enter the service exactly as the Zenoh link would deliver them (encoded
payloads into its inbox), so an episode runs the real loop. Every other tick (50 Hz) the
``on_frame`` callback gets the row a recorder would store: the command, the vehicle's state
as the ground would see it, and the newest camera frames. The episode ends a few seconds
after the task's success detector fires, when the pilot has finished its plan, at the task's
time limit, or on a crash.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np
from flyinghand.onboard.backend import CameraImage
from flyinghand.onboard.contact import ContactConfig
from flyinghand.onboard.controllers import ControllerName
from flyinghand.onboard.lockstep import Lockstep
from flyinghand.onboard.service import TickRecord, state_message
from flyinghand.onboard.stack import StackConfig, build_stack
from flyinghand.onboard.twin.disturbances import DisturbanceConfig
from flyinghand.onboard.twin.tasks import Task
from flyinghand.shared import messages as msg
from flyinghand.shared.messages import StatusCode
from flyinghand.shared.pilot import EpisodeEnd, Observation, Pilot
from flyinghand.shared.pose import EEPose
from flyinghand.shared.rotations import quat_to_matrix
from flyinghand.shared.vehicle import VehicleParams


@dataclass
class EpisodeResult:
    task: str
    seed: int
    success: bool
    success_time_s: float | None
    duration_s: float
    crashed: bool
    end_reason: str
    frames: int
    metrics: dict[str, float] = field(default_factory=dict)
    """The task's figures (``Task.metrics``) and ``TRACKING_METRIC``."""
    final_ee_pos: tuple[float, ...] = ()
    """Where the EE ended (m, W), as estimated onboard."""


TRACKING_METRIC = "tracking_error_final_m"
"""The EE's distance from onboard's last reference at the end (its tracking error, not the
task's): ``EpisodeResult.metrics`` beside the task's own figures."""

FrameSink = Callable[[EEPose, TickRecord, msg.VehicleState, dict[str, CameraImage]], None]


def vehicle_state(rec: TickRecord) -> msg.VehicleState:
    """The tick as the ground would receive it (the fields the recorder reads)."""
    return state_message(rec.t, rec.mode, rec.estimate, rec.reference)


def episode_stack(
    task: Task,
    *,
    seed: int,
    controller: ControllerName = "mpc",
    cameras: bool = False,
    disturbances: DisturbanceConfig | None = None,
    camera_rate_hz: float | None = None,
    contact: ContactConfig = ContactConfig(),
) -> StackConfig:
    """The stack an episode flies: ``flyinghand sim``'s for the same controller, in lockstep,
    hovering in the task's scene."""
    return StackConfig(
        controller=controller,
        clock="lockstep",
        seed=seed,
        start="hover",
        task=task.name,
        task_seed=task.seed,
        cameras=cameras,
        camera_rate_hz=camera_rate_hz,
        disturbances=DisturbanceConfig() if disturbances is None else disturbances,
        contact=contact,
    )


def run_episode(
    params: VehicleParams,
    task: Task,
    pilot: Pilot,
    controller: ControllerName = "mpc",
    *,
    seed: int,
    cameras: bool = False,
    disturbances: DisturbanceConfig | None = None,
    on_frame: FrameSink | None = None,
    camera_rate_hz: float | None = None,
    contact: ContactConfig = ContactConfig(),
) -> EpisodeResult:
    """Fly ``pilot`` on ``task`` (drawn already) until it ends; see the module docstring."""
    cfg = episode_stack(
        task,
        seed=seed,
        controller=controller,
        cameras=cameras,
        disturbances=disturbances,
        camera_rate_hz=camera_rate_hz,
        contact=contact,
    )
    run = Lockstep(build_stack(cfg, params=params), source=pilot.name)
    twin = run.service.backend
    clock = run.service.clock
    period = clock.period
    record_every = params.rates.ticks_per_record
    task = twin.task  # the twin's own draw (the same seed: the same layout)
    assert task is not None and twin.plant is not None
    plant = twin.plant
    latest: dict[str, CameraImage] = {}
    end = EpisodeEnd()
    crashed = False
    frames = 0
    reason = "time limit"
    est = None
    try:
        ticks = round(task.time_limit_s / period)
        for i in range(ticks):
            t = i * period
            src = plant if est is None else est
            ee = EEPose(src.ee_pos.copy(), src.ee_R.copy(), float(src.gripper))
            jpegs = {name: img.jpeg for name, img in latest.items()}
            base_R = quat_to_matrix(plant.base_quat) if est is None else est.base_R
            obs = Observation(
                t, ee, task.scene(plant), jpegs, src.base_pos.copy(), base_R, src.theta.copy()
            )
            cmd = pilot.act(obs)
            run.target(cmd.pos, cmd.quat, cmd.gripper)
            if i == 0:
                run.mode("track")
            rec = run.tick()
            est = rec.estimate
            for img in rec.images:
                latest[img.camera] = img
            have_images = not cameras or len(latest) == len(twin.camera_names)
            if on_frame is not None and i % record_every == 0 and have_images:
                on_frame(cmd, rec, vehicle_state(rec), dict(latest))
                frames += 1
            why = twin.crash_reason()
            if why is not None:
                crashed, reason = True, f"crashed: {why}"
                break
            # The service runs the detector each tick and reports it once: no second call here.
            success = any(st.code is StatusCode.TASK_SUCCESS for st in rec.statuses)
            stop = end.update(t, success=success, plan_done=pilot.done)
            if stop is not None:
                reason = stop
                break
        final = task.success(plant)
        metrics = {k: float(v) for k, v in task.metrics(plant).items()}
        if est is not None:  # the controller's own error: not how far the task is from done
            metrics[TRACKING_METRIC] = float(np.linalg.norm(est.ee_pos - rec.reference.ee_pos))
        return EpisodeResult(
            task=task.name,
            seed=seed,
            success=bool(final and not crashed),
            success_time_s=end.success_t,
            duration_s=float(clock.now()),
            crashed=crashed,
            end_reason=reason,
            frames=frames,
            metrics=metrics,
            final_ee_pos=() if est is None else tuple(float(v) for v in est.ee_pos),
        )
    finally:
        run.close()
