"""``bench mpc --reference acados``: acados' SQP-RTI on the same recorded problems, beside ours."""

import json
import os
import subprocess
import sys

import pytest
from flyinghand.onboard.bench.acados_ref import ReferenceUnavailable, reference_env

try:
    reference_env()
    WHY = None
except ReferenceUnavailable as e:
    WHY = str(e)


@pytest.mark.skipif(WHY is not None, reason=f"{WHY}")
@pytest.mark.timeout(600)
def test_acados_solves_the_same_problem_beside_ours_and_both_are_timed(tmp_path):
    out = tmp_path / "mpc.json"
    cmd = [sys.executable, "-m", "flyinghand.groundstation.cli", "bench", "mpc"]
    cmd += ["--reference", "acados", "--ticks", "120", "--json", str(out)]
    # Its own process: the bench pins itself (and the reference) to one core.
    run = subprocess.run(cmd, capture_output=True, text=True, timeout=580)
    assert run.returncode == 0, run.stderr[-3000:]
    f = json.loads(out.read_text())
    assert f["ticks"] == 120
    for name in ("ours", "acados", "acados_5it"):
        assert f[f"{name}_fallbacks"] == 0, name
        assert 0 < f[f"{name}_solve_ms_p50"] <= f[f"{name}_solve_ms_p99"], name
    assert f["ratio_p50"] == pytest.approx(f["ours_solve_ms_p50"] / f["acados_solve_ms_p50"])
    assert not any(k.startswith("ratio_to_") for k in f)  # no ratio to a constant any more
    # The same problem: run to convergence from the same guess, both reach one solution, to
    # 1 mN of a 68 N hover thrust and 1 um of EE plan (measured: ~1e-11 N, ~1e-11 mm).
    assert f["converged_checks"] == 5
    assert f["converged_u0_force_diff_n_max"] < 1e-3
    assert f["converged_u0_theta_diff_rad_max"] < 1e-6
    assert f["converged_ee_plan_diff_mm_max"] < 1e-3
    # Why the 5-iteration reference: at our 3 iterations acados' cold-started QP is tens of
    # newtons from that solution, ours (warm-started) and acados' at 5 are not.
    assert f["ours_u0_force_to_converged_n_max"] < 1.0
    assert f["acados_u0_force_to_converged_n_max"] > 5.0
    assert f["acados_5it_u0_force_to_converged_n_max"] < 0.1


def test_a_missing_acados_is_named_before_anything_flies(tmp_path):
    cmd = [sys.executable, "-m", "flyinghand.groundstation.cli", "bench", "mpc"]
    env = {**os.environ, "FLYINGHAND_CACHE": str(tmp_path)}  # no acados wheel in this cache
    run = subprocess.run(
        [*cmd, "--reference", "acados"], capture_output=True, text=True, timeout=120, env=env
    )
    assert run.returncode == 2
    assert "acados is not at" in run.stderr and "mpc.build --fetch" in run.stderr, run.stderr
    assert "Traceback" not in run.stderr
