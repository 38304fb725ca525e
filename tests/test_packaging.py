"""The four code folders install under one namespace, data files included."""

import subprocess
import sys
import zipfile
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PIP = [sys.executable, "-m", "pip"]
ONBOARD = [sys.executable, "-m", "flyinghand.onboard.cli"]


@pytest.fixture(scope="module")
def wheel(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("wheel")
    subprocess.run(
        [*PIP, "wheel", "--no-deps", "--no-build-isolation", "-q", "-w", str(out), str(ROOT)],
        check=True,
        timeout=300,
    )
    return next(out.glob("flyinghand-*.whl"))


def test_wheel_installs_under_the_flyinghand_namespace(wheel, tmp_path):
    names = zipfile.ZipFile(wheel).namelist()
    for required in (
        "flyinghand/shared/vehicle.toml",
        "flyinghand/shared/messages.py",
        "flyinghand/onboard/twin/plant.py",
        "flyinghand/groundstation/cli.py",
        "flyinghand/webui/__init__.py",
        "flyinghand/onboard/mpc/rti.c",
    ):
        assert required in names
    # Every source package (a folder with __init__.py) ships: a subpackage missing from
    # pyproject's list would work in an editable install and break in the wheel.
    for folder in ("shared", "onboard", "groundstation", "webui"):
        for init in (ROOT / folder).rglob("__init__.py"):
            rel = init.relative_to(ROOT).as_posix()
            assert f"flyinghand/{rel}" in names, rel
    top = {n.split("/")[0] for n in names}
    assert top <= {
        "flyinghand",
        wheel.name.split("-")[0] + "-" + wheel.name.split("-")[1] + ".dist-info",
    }, top
    # The wheel imports on its own, from a directory that is not the source tree.
    target = tmp_path / "site"
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--no-deps",
            "-q",
            "--target",
            str(target),
            str(wheel),
        ],
        check=True,
        timeout=300,
    )
    out = subprocess.run(
        [
            sys.executable,
            "-c",
            "import flyinghand.shared.vehicle as v; "
            "print(v.load_vehicle_params().total_mass, v.__file__)",
        ],
        cwd=tmp_path,
        env={"PYTHONPATH": str(target), "PATH": "/usr/bin:/bin"},
        capture_output=True,
        text=True,
        check=True,
    )
    assert str(target) in out.stdout


BLOCKER = """
import importlib.abc, sys
BLOCKED = ("torch", "matplotlib", "viser", "playwright", "flyinghand.groundstation",
           "flyinghand.webui", "rerun", "sdl2", "pyarrow", "av", "tqdm", "websockets")
class Block(importlib.abc.MetaPathFinder):
    def find_spec(self, name, path=None, target=None):
        if name in BLOCKED or name.startswith(tuple(b + "." for b in BLOCKED)):
            raise ModuleNotFoundError(f"No module named {name!r} (blocked)", name=name)
sys.meta_path.insert(0, Block())
"""


def test_the_vehicle_runs_from_the_wheel_without_torch_or_the_ground_station(
    wheel, tmp_path, free_port
):
    """``pip install flyinghand`` without extras is a flight computer's install: the onboard
    entry point must not import torch, matplotlib, viser or any ground-station module."""
    entry = zipfile.ZipFile(wheel).read(
        f"{wheel.name.split('-')[0]}-{wheel.name.split('-')[1]}.dist-info/entry_points.txt"
    )
    assert b"flyinghand-onboard = flyinghand.onboard.cli:main" in entry
    target = tmp_path / "site"
    subprocess.run(
        [*PIP, "install", "--no-deps", "-q", "--target", str(target), str(wheel)],
        check=True,
        timeout=300,
    )
    blocker = tmp_path / "blocker"
    blocker.mkdir()
    (blocker / "sitecustomize.py").write_text(BLOCKER)
    env = {
        "PYTHONPATH": f"{blocker}:{target}",
        "PATH": "/usr/bin:/bin",
        "HOME": str(Path.home()),  # the MPC's compiled solver cache
    }
    probe = subprocess.run(
        [sys.executable, "-c", "import torch"], cwd=tmp_path, env=env, capture_output=True
    )
    assert probe.returncode == 1 and b"blocked" in probe.stderr  # the blocker works
    r = subprocess.run(
        [
            *ONBOARD,
            *("--backend", "twin", "--clock", "lockstep", "--duration", "1", "--no-cameras"),
            *("--listen", f"tcp/127.0.0.1:{free_port}"),
        ],
        cwd=tmp_path,
        env=env,
        capture_output=True,
        text=True,
        timeout=180,
    )
    assert r.returncode == 0, r.stderr[-2000:]
    assert "onboard: twin backend, lockstep clock" in r.stdout
    assert (
        str(target)
        in subprocess.run(
            [sys.executable, "-c", "import flyinghand.onboard.cli as c; print(c.__file__)"],
            cwd=tmp_path,
            env=env,
            capture_output=True,
            text=True,
        ).stdout
    )


def test_the_station_command_without_its_extra_names_the_install(tmp_path):
    """The vehicle's install (no ``[ground]``): ``flyinghand`` says what to install, exit 2."""
    blocker = tmp_path / "blocker"
    blocker.mkdir()
    (blocker / "sitecustomize.py").write_text(
        BLOCKER.replace('"flyinghand.groundstation",', "").replace('"flyinghand.webui", ', "")
    )
    r = subprocess.run(
        [
            sys.executable,
            "-c",
            "import sys; from flyinghand.groundstation.cli import main; sys.exit(main(['sim']))",
        ],
        env={"PYTHONPATH": str(blocker), "PATH": "/usr/bin:/bin", "HOME": str(Path.home())},
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert r.returncode == 2, r.stderr[-2000:]
    assert "pip install 'flyinghand[ground]'" in r.stderr
    assert "flyinghand-onboard, needs none of it" in r.stderr
