"""``bench tracking --disturbances``: the identified-vehicle preset beside the default set."""

import json

import numpy as np
from flyinghand.groundstation.cli import main
from flyinghand.onboard.twin.disturbances import (
    DisturbanceConfig,
    disturbance_set,
    perturb_params,
)


def _draws(params, cfg: DisturbanceConfig, n: int = 200):
    rng = np.random.default_rng(0)
    return [perturb_params(params, cfg, rng) for _ in range(n)]


def test_the_identified_preset_bounds_mass_com_and_inertia_and_keeps_the_rest(params):
    b = params.base
    ident = _draws(params, disturbance_set("identified"))
    mass = np.array([p.base.mass / b.mass - 1 for p in ident])
    com = np.array([np.linalg.norm(p.base.com_offset) for p in ident])
    inertia = np.array([np.array(p.base.inertia_diag) / b.inertia_diag - 1 for p in ident])
    assert np.abs(mass).max() <= 0.02 and np.abs(mass).max() > 0.015  # drawn up to the bound
    assert com.max() <= 0.005
    assert inertia.max() <= 0.05 and inertia.min() >= -0.06  # the principal-moment cap may trim z
    default = _draws(params, disturbance_set("default"))
    assert max(abs(p.base.mass / b.mass - 1) for p in default) > 0.05  # the default is wider
    # Everything but the three identified quantities is the default set's.
    same = {
        k: v
        for k, v in vars(DisturbanceConfig.identified()).items()
        if k not in ("mass_scale", "inertia_scale", "com_offset_m")
    }
    assert same == {k: v for k, v in vars(DisturbanceConfig()).items() if k in same}


def test_bench_tracking_flies_each_set_on_the_same_seeds_and_keys_them_apart(tmp_path, capsys):
    path = tmp_path / "tracking.json"
    args = ["bench", "tracking", "--seeds", "1", "--seconds", "0.5", "--controllers", "full"]
    rc = main(
        [*args, "--disturbances", "default,identified", "--out", str(tmp_path), "--json", str(path)]
    )
    assert rc == 0
    out = capsys.readouterr().out
    assert "default disturbances)" in out and "identified disturbances)" in out
    figures = json.loads(path.read_text())
    assert figures["disturbances"] == ["default", "identified"]
    for key in ("full_setpoint_rmse_cm_mean", "identified_full_setpoint_rmse_cm_mean"):
        assert 0 < figures[key] < 5
    runs = figures["runs"]
    assert sorted({r["disturbances"] for r in runs}) == ["default", "identified"]
    assert len(runs) == 2 * 3  # two sets x three trajectories x one seed
    for bad in ("wind", "default,default", ""):
        assert main([*args, "--disturbances", bad]) == 2
    err = capsys.readouterr().err
    assert "unknown disturbance set 'wind'" in err and "give each set once" in err
