from pathlib import Path

import numpy as np
import pytest
from flyinghand.shared.vehicle import DEFAULT_PARAMS_PATH, VehicleParamsError, load_vehicle_params


def test_default_params_describe_a_flyable_vehicle(params):
    assert params.rotors.count == 6
    assert params.arm.n_joints == 4
    # Hover must leave thrust margin for control: at most ~half of the maximum per rotor.
    assert params.hover_thrust_per_rotor < 0.5 * params.rotors.thrust_max
    assert params.arm.dh_a == (0.363, 0.441, 0.007, 0.200)  # the paper's sysid table
    assert {c.name for c in params.cameras} == {"base", "ee"}


def test_missing_file_names_the_path(tmp_path):
    with pytest.raises(VehicleParamsError, match="not found: .*nope.toml"):
        load_vehicle_params(tmp_path / "nope.toml")


def test_missing_section_is_named(tmp_path: Path):
    text = DEFAULT_PARAMS_PATH.read_text().replace("[gripper]", "[grabber]")
    (tmp_path / "v.toml").write_text(text)
    with pytest.raises(VehicleParamsError, match=r"missing section \[gripper\]"):
        load_vehicle_params(tmp_path / "v.toml")


def test_wrong_length_is_named(tmp_path: Path):
    text = DEFAULT_PARAMS_PATH.read_text().replace(
        "dh_d = [0.0, 0.050, 0.0, 0.076]", "dh_d = [0.0, 0.050, 0.0]"
    )
    (tmp_path / "v.toml").write_text(text)
    with pytest.raises(VehicleParamsError, match="arm.dh_d has 3 entries, expected 4"):
        load_vehicle_params(tmp_path / "v.toml")


def test_default_pose_outside_limits_is_refused(tmp_path: Path):
    text = DEFAULT_PARAMS_PATH.read_text().replace(
        "theta_default = [-0.75, 1.2, -0.45, 0.0]", "theta_default = [-0.75, 3.2, -0.45, 0.0]"
    )
    (tmp_path / "v.toml").write_text(text)
    with pytest.raises(VehicleParamsError, match="theta_default .* outside joint limits"):
        load_vehicle_params(tmp_path / "v.toml")


def test_not_toml(tmp_path: Path):
    (tmp_path / "v.toml").write_text("[base\nmass = ")
    with pytest.raises(VehicleParamsError, match="not valid TOML"):
        load_vehicle_params(tmp_path / "v.toml")


def test_total_mass_sums_base_and_arm(params):
    assert params.total_mass == pytest.approx(params.base.mass + sum(params.arm.link_mass))
    assert np.isfinite(params.hover_thrust_per_rotor)
