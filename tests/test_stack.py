"""`flyinghand sim` (its onboard service), the demo generator and the policy evaluation fly the
same flight stack for the same options: one registry builds it (``onboard/controllers.py``).
Each path is run up to the point where it constructs its ``OnboardService``, which records
what it was given and stops the run there."""

from __future__ import annotations

from pathlib import Path
from types import SimpleNamespace

import pytest
from flyinghand.groundstation.cli import _parser
from flyinghand.onboard.baseline import BaselineController
from flyinghand.onboard.controllers import CONTROLLERS, FlightStack, make_stack
from flyinghand.shared.vehicle import load_vehicle_params


class _Built(Exception):
    """Raised by the recording service: the run has built its stack, nothing else is needed."""

    def __init__(self, controller, base_controller) -> None:
        super().__init__("built")
        self.stack = FlightStack("mpc", controller, base_controller)


def _record_service(*args, base_controller=None, **kwargs):
    raise _Built(args[3], base_controller)  # (params, backend, clock, controller)


def _built(run) -> tuple[str, ...]:
    with pytest.raises(_Built) as e:
        run()
    return e.value.stack.describe()


def test_sim_demos_and_eval_fly_the_same_stack(monkeypatch, tmp_path: Path):
    import flyinghand.groundstation.autopilot.evaluate as evaluate
    import flyinghand.groundstation.episode as episode
    import flyinghand.onboard.app as app
    from flyinghand.groundstation.dataset.writer import DatasetWriter
    from flyinghand.groundstation.demos import record_demo
    from flyinghand.groundstation.recorder import FPS, VECTORS, camera_features

    monkeypatch.setattr(app, "OnboardService", _record_service)
    monkeypatch.setattr(episode, "OnboardService", _record_service)
    params = load_vehicle_params()

    # `flyinghand sim` starts `flyinghand onboard` with its defaults (the controller included).
    args = _parser().parse_args(["onboard", "--no-cameras", "--listen", "tcp/127.0.0.1:0"])
    sim = _built(lambda: app.build_service(args))

    cams = {c.name: (c.height, c.width) for c in params.cameras}
    writer = DatasetWriter(tmp_path, fps=FPS, vectors=VECTORS, videos=camera_features(cams))
    demos = _built(lambda: record_demo(writer, params, "rotate_valve", 0))

    monkeypatch.setattr(evaluate, "ACTPilot", lambda *a, **k: SimpleNamespace(name="act"))
    policy = SimpleNamespace(camera_names=["base", "ee"])
    ev = _built(lambda: evaluate.evaluate(policy, "rotate_valve", 1, seed=0, out=tmp_path / "e"))

    assert sim == demos == ev == make_stack("mpc", params).describe()
    assert "L1Controller(inner=MPCController" in sim[1]  # the paper's full stack ...
    assert sim[2] == "BaselineController()"  # ... with the PID flying take-off and landing


def test_every_stack_is_built_and_names_its_parts():
    params = load_vehicle_params()
    stacks = {name: make_stack(name, params) for name in CONTROLLERS}
    assert isinstance(stacks["baseline"].controller, BaselineController)
    assert stacks["baseline"].base_controller is None
    for name in ("mpc", "mpc-no-l1", "mpc-slow-arm"):
        assert isinstance(stacks[name].base_controller, BaselineController)
    assert "L1" not in stacks["mpc-no-l1"].describe()[1]
    slow, full = stacks["mpc-slow-arm"].describe()[1], stacks["mpc"].describe()[1]
    assert "Q_theta_cmd=12.5" in slow and "Q_theta_cmd=2.5" in full  # the arm cost x5
    with pytest.raises(ValueError, match="must be one of mpc, mpc-no-l1, baseline"):
        make_stack("full", params)  # type: ignore[arg-type]
