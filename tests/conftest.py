from __future__ import annotations

import os
import socket
import time

import numpy as np
import pytest

os.environ.setdefault("MUJOCO_GL", "egl")

from flyinghand.shared import messages as msg
from flyinghand.shared.vehicle import VehicleParams, load_vehicle_params


@pytest.fixture(scope="session")
def params() -> VehicleParams:
    return load_vehicle_params()


@pytest.fixture
def vehicle_state():
    """Factory for a VehicleState at rest at 1 m; keyword arguments override its fields."""

    def make(**fields) -> msg.VehicleState:
        z3, q = (0.0, 0.0, 1.0), (1.0, 0.0, 0.0, 0.0)
        rest = {
            "mode": msg.Mode.DISARMED,
            "base_pos": z3,
            "base_quat": q,
            "base_vel": (0.0,) * 6,
            "theta": (0.0,) * 4,
            "ee_pos": z3,
            "ee_quat": q,
            "gripper": 0.0,
            "ee_target_pos": z3,
            "ee_target_quat": q,
        }
        return msg.VehicleState(**(rest | fields))

    return make


def make_telemetry(**fields) -> msg.Telemetry:
    """A Telemetry message of a tracking MPC + L1 tick with nothing wrong; keyword arguments
    override its fields."""
    zeros6 = (0.0,) * 6
    rest = {
        "controller": "mpc+l1",
        "mode": msg.Mode.TRACKING,
        "tick_ms": 5.0,
        "period_ms": 10.0,
        "overruns": 0,
        "ee_error_m": 0.01,
        "wrench_cmd": zeros6,
        "rotor_thrusts": zeros6,
        "saturated": False,
        "theta_cmd": (0.0,) * 4,
    }
    return msg.Telemetry(**(rest | fields))


def wait_for(predicate, timeout: float, what: str, interval: float = 0.05):
    """``predicate()``'s first truthy value within ``timeout`` s, else an error naming ``what``."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(interval)
    raise AssertionError(f"timed out after {timeout} s waiting for {what}")


@pytest.fixture
def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def rmse(errors: list[np.ndarray]) -> float:
    e = np.asarray(errors)
    return float(np.sqrt((e**2).sum(axis=1).mean()))


def pytest_sessionfinish(session, exitstatus):
    # In CI nothing may be skipped: a skipped rendering or browser test is a failure.
    reporter = session.config.pluginmanager.get_plugin("terminalreporter")
    skipped = reporter.stats.get("skipped", []) if reporter else []
    if os.environ.get("CI") == "true" and skipped:
        reporter.write_line(f"CI: {len(skipped)} test(s) skipped; failing the run", red=True)
        session.exitstatus = 1


OVERFIT_TASK = "peg_in_hole"
OVERFIT_SEEDS = (0, 1)
OVERFIT_STEPS = 400


@pytest.fixture(scope="session")
def demo_dataset(tmp_path_factory):
    """Two scripted peg-in-hole demonstrations (seeds 0 and 1, cameras as JPEG)."""
    from flyinghand.groundstation.demos import generate_demos

    out = tmp_path_factory.mktemp("demos") / "peg"
    s = generate_demos(
        OVERFIT_TASK,
        len(OVERFIT_SEEDS),
        out,
        seed=OVERFIT_SEEDS[0],
        progress=False,
        image_format="jpeg",
    )
    assert s.kept == len(OVERFIT_SEEDS), [r.end_reason for r in s.results]
    return out


def recorded_rows(root, episode: int = 0) -> tuple[dict[str, list], dict[str, list[bytes]]]:
    """A recorded episode's vector columns (``recorder.VECTORS`` key -> one value per row) and
    camera JPEGs (feature key -> one JPEG per row)."""
    import pyarrow.parquet as pq
    from flyinghand.groundstation.dataset.layout import data_path
    from flyinghand.groundstation.recorder import VECTORS

    table = pq.read_table(data_path(root, episode))
    values = {v.key: table.column(v.key).to_pylist() for v in VECTORS}
    cams = [k for k in table.column_names if k.startswith("observation.images.")]
    return values, {k: [v["bytes"] for v in table.column(k).to_pylist()] for k in cams}


def rerecord(root, rows, episodes, image_format: str = "video"):
    """A new dataset at ``root`` from ``recorded_rows``, through the recorder's writer: one
    episode per (task, row range) in ``episodes``. Returns ``root``."""
    from flyinghand.groundstation.dataset.writer import DatasetWriter
    from flyinghand.groundstation.recorder import FPS, VECTORS, camera_features

    values, jpegs = rows
    shape = {k.rsplit(".", 1)[-1]: (480, 640) for k in jpegs}
    writer = DatasetWriter(
        root, fps=FPS, vectors=VECTORS, videos=camera_features(shape), image_format=image_format
    )
    for task, span in episodes:
        ep = writer.start_episode(task)
        for i in span:
            ep.add_frame({k: v[i] for k, v in values.items()}, {k: j[i] for k, j in jpegs.items()})
        ep.keep(success=True)
    return root


@pytest.fixture(scope="session")
def tiny_policy_run(demo_dataset, tmp_path_factory):
    """The ``tiny`` ACT config trained on the two demonstrations (overfit on purpose)."""
    from flyinghand.groundstation.autopilot.config import named_config
    from flyinghand.groundstation.autopilot.train import train

    run = tmp_path_factory.mktemp("runs") / "tiny"
    result = train(
        demo_dataset, run, named_config("tiny"), OVERFIT_STEPS, progress=False, eval_every=250
    )
    return run, result
