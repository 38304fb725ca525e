"""Which HPIPM/BLASFEO the MPC links, and that a bad choice is named."""

import os

import pytest
from flyinghand.onboard.mpc import build


def test_generic_is_forced_by_the_environment(monkeypatch):
    monkeypatch.setenv("FLYINGHAND_BLASFEO", "generic")
    tc = build.select_toolchain()
    assert "GENERIC" in tc.name and tc.lib == build.CASADI_DIR


def test_an_unknown_choice_is_named(monkeypatch):
    monkeypatch.setenv("FLYINGHAND_BLASFEO", "fastest")
    with pytest.raises(build.MPCBuildError, match="'fastest'"):
        build.select_toolchain()


def test_avx2_without_the_build_says_how_to_fetch_it(monkeypatch, tmp_path):
    monkeypatch.setenv("FLYINGHAND_CACHE", str(tmp_path))
    monkeypatch.setenv("FLYINGHAND_BLASFEO", "avx2")
    with pytest.raises(build.MPCBuildError, match="--fetch"):
        build.select_toolchain()
    monkeypatch.setenv("FLYINGHAND_BLASFEO", "auto")
    assert "GENERIC" in build.select_toolchain().name  # auto falls back


def test_the_toolchain_is_part_of_the_cache_key(params):
    from flyinghand.onboard.mpc.config import MPCLimits

    generic = build.Toolchain("g", (build.CASADI_DIR,), build.CASADI_DIR)
    fast = build.Toolchain("f", (build.CASADI_DIR,), build.CASADI_DIR / "x")
    assert build.build_key(params, MPCLimits(), 100, 0.025, generic) != build.build_key(
        params, MPCLimits(), 100, 0.025, fast
    )


@pytest.mark.skipif(not build.cpu_has_avx2_fma(), reason="CPU without AVX2+FMA")
def test_the_solver_runs_on_the_avx2_blasfeo_where_set_up(params):
    """.ci/setup fetches the AVX2 build; in CI the fast path must be the one taken (the QP is
    ~2.5x slower on casadi's generic BLASFEO)."""
    from flyinghand.onboard.mpc.controller import MPCController

    if os.environ.get("CI") != "true" and not (build.acados_prefix() / "lib").exists():
        pytest.skip("AVX2 BLASFEO not fetched (python3 -m flyinghand.onboard.mpc.build --fetch)")
    MPCController(params)
    with open("/proc/self/maps") as maps:
        loaded = {line.split()[-1] for line in maps if "libblasfeo" in line}
    assert loaded and all(str(build.acados_prefix()) in p for p in loaded), loaded
