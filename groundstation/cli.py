"""``flyinghand``: the ground station's commands (the vehicle's is ``flyinghand-onboard``,
``onboard/cli.py``)."""

from __future__ import annotations

import argparse
import importlib
import sys

from flyinghand.groundstation.autopilot.errors import PolicyError
from flyinghand.groundstation.dataset.layout import DatasetError
from flyinghand.groundstation.link import add_link_args
from flyinghand.groundstation.teleop import HostPadError
from flyinghand.onboard.controllers import EXPERIMENT_I
from flyinghand.shared.extras import MissingExtra, require
from flyinghand.shared.transport import TransportConfigError
from flyinghand.shared.vehicle import VehicleParamsError


def _parser() -> argparse.ArgumentParser:
    from flyinghand.onboard.app import add_onboard_args
    from flyinghand.webui.app import add_ground_args

    p = argparse.ArgumentParser(
        prog="flyinghand",
        description=("End-effector-centric teleoperation and control for aerial manipulators."),
    )
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND")

    sim = sub.add_parser(
        "sim",
        help="run the simulated vehicle with its ground station UI",
        description="Start the MuJoCo twin with its onboard service (a child process) and "
        "the ground station web UI connected to it; prints the URL with the control token.",
    )
    add_onboard_args(sim)
    add_ground_args(sim, with_connect=False)

    onboard = sub.add_parser(
        "onboard",
        help="run the onboard service (what flyinghand-onboard runs)",
        description="The vehicle's process: the 100 Hz loop, safety and the Zenoh link, on the "
        "twin, the hardware (--backend hardware --config hw.toml) or SITL (--backend sitl).",
    )
    add_onboard_args(onboard)
    from flyinghand.onboard.hardware.preflight import add_preflight_args

    preflight = sub.add_parser(
        "preflight",
        help="check every device of the hardware config; exit 1 if one is not ready",
        description="PX4 (heartbeat, firmware, rotor geometry, EKF2 vision, offboard loss), each "
        "servo (model, voltage, temperature, error bits), motion capture (rate, latency), each "
        "camera (format, rate): one table of what is ready and what is missing. Arms and "
        "moves nothing.",
    )
    add_preflight_args(preflight)

    from flyinghand.groundstation.fieldkeys import add_keys_args

    keys = sub.add_parser(
        "keys",
        help="make the certificates of a secured field link (mTLS + access control)",
        description="init DIR: a certificate authority; issue DIR --role onboard|ground|monitor "
        "--name N: a machine's certificate. Then run onboard, ground, sim or fly with "
        "--secure DIR.",
    )
    add_keys_args(keys)

    from flyinghand.groundstation.monitor import add_monitor_args

    monitor = sub.add_parser(
        "monitor",
        help="watch the vehicle live in Rerun (read-only; the viewer on 127.0.0.1)",
        description="Join the link as a reader (--secure: the monitor role) and serve a Rerun "
        "web viewer on 127.0.0.1: poses, target, MPC horizon, cameras, events, solve time, L1. "
        "From elsewhere: ssh -L 9090:127.0.0.1:9090 -L 9876:127.0.0.1:9876 HOST.",
    )
    add_monitor_args(monitor)

    from flyinghand.groundstation.router import add_router_args

    router = sub.add_parser(
        "router",
        help="a Zenoh router between the vehicle and monitors on other machines",
        description="Run a full Zenoh router in this process: it joins the vehicle (--secure: "
        "as a monitor, so it can read, never command) and takes monitors' links (--secure: "
        "mutual TLS, each monitor read-only). Point flyinghand monitor --connect at it.",
    )
    add_router_args(router)

    ground = sub.add_parser(
        "ground",
        help="run the ground station web UI",
        description="Serve the operator's web UI (viser) for a vehicle reachable over Zenoh.",
    )
    add_ground_args(ground)

    dataset = sub.add_parser(
        "dataset",
        help="inspect or check a recorded dataset (LeRobotDataset v3.0)",
        description="info: what a dataset holds; check: read every file and report each "
        "inconsistency (exit status 1 if any).",
    )
    dataset_sub = dataset.add_subparsers(dest="dataset", required=True, metavar="ACTION")
    for name, text in (("info", "episodes, frames, tasks, size"), ("check", "consistency")):
        dataset_sub.add_parser(name, help=text).add_argument("dir", help="dataset directory")

    from flyinghand.onboard.twin.tasks import TASKS

    demos = sub.add_parser(
        "demos",
        help="generate scripted demonstrations of a task into a dataset",
        description="Headless, lockstep: the task's scripted pilot flies the full closed loop "
        "(MPC + L1, twin) once per seed, recorded at 50 Hz with both cameras into a "
        "LeRobotDataset v3.0 (appended if DIR holds one). Successful episodes are kept.",
    )
    demos.add_argument("--task", required=True, choices=list(TASKS))
    demos.add_argument("--episodes", type=int, required=True, help="episodes to fly")
    demos.add_argument("--out", required=True, metavar="DIR", help="dataset directory")
    demos.add_argument("--seed", type=int, default=0, help="first seed (scene + disturbances)")
    demos.add_argument("--keep-failures", action="store_true", help="keep failed episodes too")
    demos.add_argument("--no-progress", action="store_true", help="no progress bar")
    demos.add_argument(
        "--images",
        choices=["video", "jpeg"],
        default="video",
        help="camera frames as H.264 video (default), or the cameras' JPEGs in the data files",
    )
    demos.add_argument("--json", metavar="PATH", help="write the summary as JSON")

    rep = sub.add_parser(
        "replay",
        help="replay an episode's recorded EE targets open-loop in the twin",
        description="Rebuild the episode's task scene, stream its recorded actions to the "
        "onboard service (lockstep twin) and report the EE deviation from the recorded "
        "trajectory.",
    )
    rep.add_argument("dir", help="dataset directory")
    rep.add_argument("--episode", type=int, required=True, help="episode index")
    rep.add_argument(
        "--disturbance-seed",
        type=int,
        default=None,
        help="fly under this disturbance draw (default: the one recorded: the same flight)",
    )
    rep.add_argument("--json", metavar="PATH", help="write the figures as JSON")

    fly = sub.add_parser(
        "fly",
        help="fly a scripted pilot or a policy against a vehicle over Zenoh",
        description="Connect to a running vehicle (flyinghand-onboard, twin or hardware), take "
        "off if it is on the ground, track, and stream the pilot's EE targets at 50 Hz until "
        "the task succeeds, the plan ends or the time limit; then hold (or land). Scripted "
        "pilots need the vehicle's scene: start the twin with --scene TASK --seed SEED.",
    )
    fly.add_argument("--pilot", choices=["scripted", "policy"], required=True)
    fly.add_argument("--task", required=True, choices=list(TASKS), help="the task to fly")
    fly.add_argument("--seed", type=int, default=0, help="the task layout the pilot plans for")
    fly.add_argument("--policy", metavar="RUN", help="run directory or .pt (--pilot policy)")
    add_link_args(fly)
    fly.add_argument("--time-limit", type=float, default=30.0, help="seconds of tracking at most")
    fly.add_argument("--land", action="store_true", help="land afterwards (default: hold)")
    fly.add_argument("--json", metavar="PATH", help="write the result as JSON")

    tr_ = sub.add_parser(
        "train",
        help="train an ACT policy on a recorded dataset",
        description="ACT (CVAE + transformer, ResNet-18/GroupNorm backbone) on both camera "
        "images and the measured EE pose, predicting chunks of commanded EE targets + gripper. "
        "Validation split by episode; RUN gets best.pt (lowest validation L1), last.pt (for "
        "--resume), loss.png and train.json.",
    )
    tr_.add_argument("--dataset", required=True, metavar="DIR", help="LeRobotDataset v3.0")
    tr_.add_argument("--out", required=True, metavar="RUN", help="run directory")
    tr_.add_argument("--config", choices=["paper", "tiny"], default="paper")
    tr_.add_argument(
        "--space",
        choices=["ee", "joint"],
        default="ee",
        help="what the policy observes and commands: the EE pose (the paper's) or the "
        "whole-body configuration (its joint-space baseline)",
    )
    tr_.add_argument("--steps", type=int, default=25000, help="gradient steps (default 25000)")
    tr_.add_argument("--device", choices=["cpu", "cuda"], default="cpu")
    tr_.add_argument("--batch", type=int, default=None, help="batch size (default: the config's)")
    tr_.add_argument("--val-fraction", type=float, default=0.1, help="episodes held out")
    tr_.add_argument("--eval-every", type=int, default=500, help="steps between validations")
    tr_.add_argument("--seed", type=int, default=0)
    tr_.add_argument("--resume", action="store_true", help="continue RUN's last checkpoint")
    tr_.add_argument(
        "--workers", type=int, default=0, help="DataLoader processes decoding images (GPU: 4-8)"
    )
    tr_.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (default: half the cores)"
    )
    tr_.add_argument("--no-progress", action="store_true", help="no progress bar")

    ev = sub.add_parser(
        "eval",
        help="fly a trained policy on a task in the twin (lockstep) and score it",
        description="Trials on seeds S..S+N-1 through the full closed loop (MPC + L1, twin, "
        "cameras); success rate, per-trial metrics JSON, videos of the first trials.",
    )
    ev.add_argument("--policy", required=True, metavar="RUN", help="run directory or .pt file")
    ev.add_argument("--task", required=True, choices=list(TASKS))
    ev.add_argument("--trials", type=int, default=50)
    ev.add_argument("--seed", type=int, default=1000, help="first seed (default 1000: unseen)")
    ev.add_argument("--out", default=None, metavar="DIR", help="default RUN/eval-TASK-sSEED")
    ev.add_argument("--videos", type=int, default=3, help="trials to save as MP4")
    ev.add_argument("--execute", type=int, default=None, help="actions flown per chunk (def. K)")
    ev.add_argument(
        "--ensemble",
        type=float,
        default=None,
        metavar="M",
        help="temporal ensembling with weights exp(-M i) (e.g. 0.01)",
    )
    ev.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (default: half the cores)"
    )
    ev.add_argument(
        "--contact-guard",
        action="store_true",
        help="fly with onboard's contact guard (onboard/contact.py; off by default)",
    )
    ev.add_argument("--no-progress", action="store_true", help="no progress bar")
    ev.add_argument("--json", metavar="PATH", help="write the summary as JSON")

    bench = sub.add_parser(
        "bench",
        help="run a benchmark and print its table",
        description="Benchmarks print a table; --json writes the figures.",
    )
    bench_sub = bench.add_subparsers(dest="bench", required=True, metavar="NAME")
    twin = bench_sub.add_parser(
        "twin",
        help="physics steps/s, render frames/s, loop jitter",
        description="Physics steps/s, render frames/s per camera at "
        "640x480, control-loop period jitter in realtime mode.",
    )
    twin.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    onb = bench_sub.add_parser(
        "onboard",
        help="the flight stack's CPU per tick and per second by component, headroom on one core",
        description="The onboard service flying the twin in realtime with cameras and a Zenoh "
        "subscriber, pinned to one core: CPU time of estimation, safety, MPC, L1, allocation, "
        "publishing and camera pass-through (the twin's physics and rendering left out), and "
        "the headroom of one core at 100 Hz.",
    )
    onb.add_argument("--seconds", type=float, default=30.0, help="measured flight (s)")
    onb.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    mpc = bench_sub.add_parser(
        "mpc",
        help="MPC time per tick (linearisation + QP), one core",
        description="Per-tick MPC solve time over closed-loop flight of "
        "the full controller in the lockstep twin, on one core.",
    )
    mpc.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    mpc.add_argument("--ticks", type=int, default=3000, help="closed-loop ticks (100 Hz)")
    mpc.add_argument("--trajectory", choices=["setpoint", "ellipse", "figure8"], default="figure8")
    mpc.add_argument("--seed", type=int, default=0)
    mpc.add_argument(
        "--reference",
        choices=["acados"],
        help="also solve the flight's recorded problems with acados' SQP-RTI, tick by tick on "
        "the same core, and print both (onboard/bench/acados_ref.py)",
    )
    drv = bench_sub.add_parser(
        "drivers",
        help="hardware drivers against their emulators: servo cycle, MAVLink, mocap latency",
        description="Servo sync read + write cycle rate and latency (Dynamixel emulator on a "
        "pty), MAVLink setpoint -> fake PX4 receipt latency, mocap exposure -> tracker latency.",
    )
    drv.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    drv.add_argument("--seconds", type=float, default=5.0, help="length of each measurement")
    drv.add_argument("--servo-rate", type=float, default=250.0, help="servo cycle rate (Hz)")
    sitl = bench_sub.add_parser(
        "sitl",
        help="the same realtime flight on the twin and through SITL (the hardware drivers)",
        description="Arm, take off, hover, a circle, land: on the MuJoCo twin, then through the "
        "hardware drivers against the emulated vehicle; measured EE RMSE, pose age at read.",
    )
    sitl.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    sitl.add_argument("--hover", type=float, default=5.0, help="hover on a held target (s)")
    sitl.add_argument("--circle", type=float, default=20.0, help="track the circle (s)")
    tr = bench_sub.add_parser(
        "tracking",
        help="the paper's Experiment I: EE tracking RMSE",
        description="Setpoint, ellipse and figure-8 EE trajectories with "
        "full / w/o L1 / w/o MPC / slow-arm controllers on several "
        "disturbance seeds (lockstep twin).",
    )
    tr.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    tr.add_argument("--seeds", type=int, default=3, help="disturbance seeds 0..N-1")
    tr.add_argument("--seconds", type=float, default=60.0, help="length of each run (s)")
    tr.add_argument("--out", default="artifacts", help="folder for the PNG plots")
    tr.add_argument("--workers", type=int, default=0, help="parallel runs (default: cores)")
    tr.add_argument(
        "--disturbances",
        default="default",
        metavar="SETS",
        help="comma-separated disturbance sets, each flown on the same seeds: default, "
        "identified (a well-identified vehicle: mass ±2 %%, CoM ≤ 5 mm, inertia ±5 %%)",
    )
    tr.add_argument(
        "--controllers",
        nargs="+",
        choices=list(EXPERIMENT_I),
        help="subset of controllers (default: all)",
    )
    recb = bench_sub.add_parser(
        "recording",
        help="record simulated flight (50 Hz, 2 cameras) and count lost frames",
        description="Record simulated flight at 50 Hz with both 640x480 cameras at 30 Hz "
        "into consecutive episodes; report lost frames, onboard loop period during recording, "
        "CPU use and MB per minute.",
    )
    recb.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    recb.add_argument("--seconds", type=float, default=600.0, help="recorded time (s)")
    recb.add_argument("--episode-seconds", type=float, default=12.0, help="episode length (s)")
    recb.add_argument("--out", metavar="DIR", help="where to write the dataset (default: tmp)")
    recb.add_argument(
        "--images",
        choices=["video", "jpeg"],
        default="video",
        help="camera frames as H.264 video, or the cameras' JPEGs in the data files",
    )
    recb.add_argument(
        "--camera-nice",
        type=int,
        default=0,
        help="niceness of the twin's camera renderer (its frames yield to the loop and recorder)",
    )
    dem = bench_sub.add_parser(
        "demos",
        help="demo generation throughput (episodes per minute) for each task",
        description="Scripted demonstrations of every task recorded with both cameras "
        "(lockstep), timed per task.",
    )
    dem.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    dem.add_argument("--episodes", type=int, default=3, help="episodes per task")
    learn = bench_sub.add_parser(
        "learning",
        help="success on unseen scenes: scripted demos -> ACT training -> eval, per task",
        description="Per task: scripted demos (seeds 0..N-1, JPEG), the ACT config trained "
        "for a fixed number of steps, trials on unseen seeds; success and crash rates, time "
        "to success, the task's own figure, wall time per stage. Paper protocol on a GPU: "
        "--config paper --device cuda --demos 50 --trials 50.",
    )
    learn.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    learn.add_argument("--tasks", default="all", help="comma-separated task names, or all")
    learn.add_argument("--config", default="tiny", help="ACT config (tiny, paper)")
    learn.add_argument("--device", default="cpu", choices=["cpu", "cuda"])
    learn.add_argument("--demos", type=int, default=30, help="scripted demos per task")
    learn.add_argument("--steps", type=int, default=3000, help="training steps per task")
    learn.add_argument("--batch", type=int, default=None, help="batch size (default: config's)")
    learn.add_argument("--trials", type=int, default=20, help="eval trials per task")
    learn.add_argument("--eval-seed", type=int, default=5000, help="first unseen eval seed")
    learn.add_argument(
        "--space",
        default="ee",
        help="comma-separated action spaces, each trained on the same demos: ee (the "
        "paper's), joint (its baseline, Table II); e.g. ee,joint",
    )
    learn.add_argument("--out", metavar="DIR", help="where demos, runs and evals go (default tmp)")
    learn.add_argument("--no-progress", action="store_true", help="no progress bars")
    seek = bench_sub.add_parser(
        "seek",
        help="a video dataset sample's random-access read time at several keyframe intervals",
        description="One peg-in-hole demo (both cameras) encoded at each keyframe interval; "
        "random rows read as a loader does (seek + decode): time per sample, packets decoded, "
        "MB per minute, encode cost, and the JPEG dataset's read time beside them.",
    )
    seek.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    seek.add_argument("--intervals", default="2,5,10,25,250", help="keyframe intervals (frames)")
    seek.add_argument("--samples", type=int, default=200, help="random rows read per interval")
    seek.add_argument("--seed", type=int, default=0, help="the demo's seed and the rows' draw")
    pil = bench_sub.add_parser(
        "pilots",
        help="success rate of each task's scripted pilot over seeds (closed loop, lockstep)",
        description="Each task's scripted pilot through MPC + L1 and the twin (default "
        "disturbances) on seeds 0..N-1, without cameras: successes, mean episode length, and "
        "why each failure ended.",
    )
    pil.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    pil.add_argument("--seeds", type=int, default=20, help="seeds per task")
    pol = bench_sub.add_parser(
        "policy",
        help="ACT inference latency per chunk and training steps/s (tiny and paper)",
        description="Per config: inference per chunk (two 640x480 JPEGs + EE pose -> K "
        "targets) and training steps/s at the config's batch on synthetic episodes.",
    )
    pol.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    pol.add_argument("--configs", default="tiny,paper", help="comma-separated config names")
    pol.add_argument("--chunks", type=int, default=100, help="inference calls timed (tiny)")
    pol.add_argument("--train-steps", type=int, default=50, help="training steps timed (tiny)")
    pol.add_argument("--paper-train-steps", type=int, default=3, help="for paper (slow on CPU)")
    pol.add_argument(
        "--threads", type=int, default=None, help="torch CPU threads (default: half the cores)"
    )
    lnk = bench_sub.add_parser(
        "link",
        help="misbehaving peers and network faults (partitions, delay, loss) vs the vehicle",
        description="The onboard service (twin, realtime, default stack) tracking a held target "
        "while misbehaving Zenoh peers run as their own processes: a subscriber on every key "
        "sleeping 200 ms per sample with 100 bad targets/s, and a 3 s flood of mixed bad "
        "payloads on both command keys. Loop period, overruns, state rate, EE deviation, "
        "rejection statuses and the link counters onboard reports. Then, with onboard and a "
        "ground pilot in network namespaces joined by a faulty wire: random partitions (cut "
        "to HOLD and LAND, reconnection), added delay (tracking RMSE) and packet loss "
        "(commands, states, frames and recorded rows).",
    )
    lnk.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    lnk.add_argument(
        "--scenarios",
        default="slow-subscriber,flood,partition,delay,loss",
        help="comma-separated: slow-subscriber, flood, partition, delay, loss (default all; "
        "the last three need root for network namespaces)",
    )
    lnk.add_argument("--seconds", type=float, default=30.0, help="slow-subscriber watch window (s)")
    lnk.add_argument("--cuts", type=int, default=50, help="partition: random cuts of 3.3-6 s")
    lnk.add_argument(
        "--long-cuts", type=int, default=2, help="partition: 14 s cuts (past Zenoh's lease)"
    )
    lnk.add_argument("--seed", type=int, default=0, help="cut lengths, loss draws")
    stream = bench_sub.add_parser(
        "stream",
        help="the operator's target stream vs onboard's 0.3 s target timeout, with a browser",
        description="flyinghand sim's stack (twin hovering, MPC + L1, both cameras at 30 Hz) and "
        "one headless Chromium with the 3D view and both feeds, dragging the target gizmo round "
        "a circle while the vehicle tracks: target-stale HOLDs, the stream's period onboard "
        "receives (p50/p99/max) and the station's own, EE error, camera frames shown.",
    )
    stream.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    stream.add_argument("--seconds", type=float, default=600.0, help="tracking window (s)")
    stream.add_argument(
        "--controller", choices=["mpc", "baseline"], default="mpc", help="onboard controller"
    )
    stream.add_argument(
        "--browser-nice", type=int, default=15, help="niceness of the browser (0-19)"
    )
    lat = bench_sub.add_parser(
        "latency",
        help="gizmo -> onboard latency and camera capture -> browser latency",
        description="Gizmo update in headless Chromium (or a bare websocket client) -> target "
        "acknowledged by the onboard service (twin, realtime) over Zenoh on loopback, and camera "
        "capture -> decoded in the browser with delivered frames/s (2 cameras, 640x480, 30 Hz).",
    )
    lat.add_argument("--json", metavar="PATH", help="write the figures as JSON")
    lat.add_argument("--commands", type=int, default=1000, help="gizmo updates to time")
    lat.add_argument("--camera-seconds", type=float, default=10.0, help="frame-rate window (s)")
    lat.add_argument("--ui-rate", type=float, default=30.0, help="ground station UI rate (Hz)")
    lat.add_argument(
        "--controller",
        choices=["mpc", "baseline"],
        default="mpc",
        help="onboard controller (baseline leaves the browser more of a small machine)",
    )
    lat.add_argument("--browser-nice", type=int, default=15, help="niceness of the browser (0-19)")
    lat.add_argument(
        "--dpr",
        type=float,
        default=None,
        help="render the browser's 3D view at this pixel ratio (viser's fixedDpr URL option)",
    )
    lat.add_argument(
        "--hide-3d",
        action="store_true",
        help="hide the browser's 3D view (shows what software WebGL costs the camera feeds)",
    )
    lat.add_argument(
        "--client",
        choices=["browser", "ws"],
        default="browser",
        help="headless Chromium (gizmo + cameras), or a bare websocket client speaking viser's "
        "protocol (gizmo only; no page to render)",
    )
    twin.add_argument(
        "--seconds",
        type=float,
        default=20.0,
        help="realtime loop duration for the jitter measurement (s)",
    )
    return p


COMMANDS: dict[str, tuple[str, str | None]] = {
    "sim": ("flyinghand.webui.app:run_sim", None),
    "ground": ("flyinghand.webui.app:run_ground", None),
    "onboard": ("flyinghand.onboard.cli:run_from_args", None),
    "preflight": ("flyinghand.onboard.hardware.preflight:run_preflight", None),
    "keys": ("flyinghand.groundstation.fieldkeys:run_keys", None),
    "monitor": ("flyinghand.groundstation.monitor:run_monitor", None),
    "router": ("flyinghand.groundstation.router:run_router", None),
    "dataset": ("flyinghand.groundstation.dataset.cli:run_dataset", None),
    "demos": ("flyinghand.groundstation.demos:run_demos", None),
    "replay": ("flyinghand.groundstation.replay:run_replay", None),
    "fly": ("flyinghand.groundstation.fly:run_fly", None),
    "train": ("flyinghand.groundstation.autopilot.train:run_train", "autopilot"),
    "eval": ("flyinghand.groundstation.autopilot.evaluate:run_eval", "autopilot"),
    "bench policy": ("flyinghand.groundstation.autopilot.bench:run_bench_policy", "autopilot"),
    "bench pilots": ("flyinghand.groundstation.demos:run_bench_pilots", None),
    "bench demos": ("flyinghand.groundstation.demos:run_bench_demos", None),
    "bench twin": ("flyinghand.onboard.bench.twin:run_bench_twin", None),
    "bench tracking": ("flyinghand.onboard.bench.tracking:run_bench_tracking", "bench"),
    "bench learning": (
        "flyinghand.groundstation.autopilot.learnbench:run_bench_learning",
        "autopilot",
    ),
    "bench seek": ("flyinghand.groundstation.dataset.seekbench:run_bench_seek", None),
    "bench recording": ("flyinghand.groundstation.dataset.bench:run_bench_recording", None),
    "bench link": ("flyinghand.onboard.bench.link:run_bench_link", None),
    "bench stream": ("flyinghand.webui.streambench:run_bench_stream", "bench"),
    "bench latency": ("flyinghand.webui.bench:run_bench_latency", "bench"),
    "bench mpc": ("flyinghand.onboard.bench.mpc:run_bench_mpc", None),
    "bench onboard": ("flyinghand.onboard.bench.onboard:run_bench_onboard", None),
    "bench drivers": ("flyinghand.onboard.hardware.bench:run_bench_drivers", None),
    "bench sitl": ("flyinghand.onboard.bench.sitl:run_bench_sitl", None),
}
"""Command -> the function that runs it (imported only when asked for) and the optional extra it
needs (``shared/extras.py``)."""


def main(argv: list[str] | None = None) -> int:
    try:  # before the parser, whose commands' options come from the station's modules
        require("ground", "flyinghand (the ground station's command)")
    except MissingExtra as exc:
        print(
            f"flyinghand: error: {exc} (the vehicle's own command, flyinghand-onboard, needs "
            "none of it)",
            file=sys.stderr,
        )
        return 2
    args = _parser().parse_args(argv)
    name = args.command if args.command != "bench" else f"bench {args.bench}"
    target, extra = COMMANDS[name]
    try:
        if extra is not None:
            require(extra, f"flyinghand {name}")
        module, func = target.split(":")
        return importlib.import_module(module).__dict__[func](args)
    except (
        VehicleParamsError,
        TransportConfigError,
        HostPadError,
        DatasetError,
        PolicyError,
        FileExistsError,
        MissingExtra,
        ValueError,  # a bad option value (a short --token, a hardware config's bad key)
    ) as exc:
        print(f"flyinghand: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
