"""The four code folders install under one namespace, data files included."""

import subprocess
import sys
import zipfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def test_wheel_installs_under_the_flyinghand_namespace(tmp_path):
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "wheel",
            "--no-deps",
            "--no-build-isolation",
            "-q",
            "-w",
            str(tmp_path),
            str(ROOT),
        ],
        check=True,
        timeout=300,
    )
    wheel = next(tmp_path.glob("flyinghand-*.whl"))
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
