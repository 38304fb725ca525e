"""Generate C for the stage functions, compile it with the HPIPM shim, cache the library.

The library is keyed by everything that changes the generated code (vehicle parameters,
limits, horizon, casadi version, the shim's source), so it is built once per model and then
loaded in milliseconds. Cache: $FLYINGHAND_CACHE or ~/.cache/flyinghand.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import tempfile
from pathlib import Path

import casadi as ca
from flyinghand.onboard.mpc.ocp import MPCLimits, build_functions
from flyinghand.shared.vehicle import VehicleParams

SHIM = Path(__file__).with_name("rti.c")
CASADI_DIR = Path(ca.__file__).parent


class MPCBuildError(RuntimeError):
    """The MPC's C code could not be generated or compiled."""


def cache_dir() -> Path:
    root = os.environ.get("FLYINGHAND_CACHE") or Path.home() / ".cache" / "flyinghand"
    return Path(root) / "mpc"


def build_key(params: VehicleParams, limits: MPCLimits, N: int, dt: float) -> str:
    h = hashlib.sha256()
    for part in (
        repr(params),
        repr(limits),
        str(N),
        repr(dt),
        ca.__version__,
        SHIM.read_text(),
        Path(__file__).with_name("ocp.py").read_text(),
        Path(__file__).with_name("model.py").read_text(),
    ):
        h.update(part.encode())
    return h.hexdigest()[:16]


def build_library(params: VehicleParams, limits: MPCLimits, N: int, dt: float) -> Path:
    key = build_key(params, limits, N, dt)
    lib = cache_dir() / f"fh_mpc_{key}.so"
    if lib.exists():
        return lib
    if shutil.which("gcc") is None:
        raise MPCBuildError("gcc is needed to compile the MPC (apt-get install gcc)")
    stage, term = build_functions(params, limits, N, dt)
    lib.parent.mkdir(parents=True, exist_ok=True)
    with tempfile.TemporaryDirectory(dir=lib.parent) as tmp:
        gen = ca.CodeGenerator("fh_gen.c", {"casadi_int": "long long int", "with_header": False})
        gen.add(stage)
        gen.add(term)
        gen.generate(tmp + os.sep)
        out = Path(tmp) / lib.name
        cmd = [
            "gcc",
            "-O2",
            "-fPIC",
            "-shared",
            "-o",
            str(out),
            str(SHIM),
            str(Path(tmp) / "fh_gen.c"),
            f"-I{CASADI_DIR / 'include'}",
            f"-L{CASADI_DIR}",
            "-lhpipm",
            "-lblasfeo",
            f"-Wl,-rpath,{CASADI_DIR}",
            "-lm",
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise MPCBuildError(f"compiling the MPC failed:\n{proc.stderr[-4000:]}")
        os.replace(out, lib)  # atomic: a concurrent build never sees half a library
    return lib
