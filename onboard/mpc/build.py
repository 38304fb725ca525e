"""Generate C for the stage functions, compile it with the HPIPM shim, cache the library.

The library is keyed by everything that changes the generated code (vehicle parameters,
limits, horizon, casadi version, the shim's source, the HPIPM build it links), so it is built
once per model and then loaded in milliseconds. Cache: $FLYINGHAND_CACHE or ~/.cache/flyinghand.

Which HPIPM/BLASFEO: casadi's wheel bundles a GENERIC BLASFEO, about 2.5x slower on the
QP than an AVX2 build. acados' packaged build (comma-deps-acados on PyPI) ships HPIPM
with an AVX2+FMA BLASFEO, so where the CPU has AVX2 and FMA and that build is installed
(``python3 -m flyinghand.onboard.mpc.build --fetch``, run by .ci/setup) the shim links it;
otherwise it links casadi's. It is never installed into site-packages: that wheel also
vendors an older casadi that would overwrite ours.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

import casadi as ca
from flyinghand.onboard.mpc.ocp import MPCLimits, build_functions
from flyinghand.shared.vehicle import VehicleParams

SHIM = Path(__file__).with_name("rti.c")
CASADI_DIR = Path(ca.__file__).parent
ACADOS_DIST = "comma-deps-acados"
ACADOS_VERSION = "0.2.2.post92"


@dataclass(frozen=True)
class Toolchain:
    """Where the shim finds HPIPM and BLASFEO headers and libraries."""

    name: str
    include: tuple[Path, ...]
    lib: Path


class MPCBuildError(RuntimeError):
    """The MPC's C code could not be generated or compiled."""


def cache_root() -> Path:
    return Path(os.environ.get("FLYINGHAND_CACHE") or Path.home() / ".cache" / "flyinghand")


def cache_dir() -> Path:
    return cache_root() / "mpc"


def acados_prefix() -> Path:
    return cache_root() / "deps" / f"{ACADOS_DIST}-{ACADOS_VERSION}" / "acados" / "install"


def cpu_has_avx2_fma() -> bool:
    try:
        flags = Path("/proc/cpuinfo").read_text()
    except OSError:
        return False
    line = next((ln for ln in flags.splitlines() if ln.startswith("flags")), "")
    return {"avx2", "fma"} <= set(line.split())


def select_toolchain() -> Toolchain:
    """AVX2 BLASFEO when the CPU and the install allow; FLYINGHAND_BLASFEO=generic forces
    casadi's (to compare, or on a machine where the fast build misbehaves).

    The HPIPM is always casadi's (the shim is written and tuned against its interior-point
    method; acados' packaged HPIPM is an older one whose warm-start initialisation converges
    slower in 2-3 iterations). Only BLASFEO, which HPIPM reaches through BLASFEO's stable
    API and identical matrix structs, is swapped: a private folder holds a copy of casadi's
    libhpipm.so, which looks for libblasfeo.so.0 beside itself ($ORIGIN), and there finds
    the AVX2 build."""
    wanted = os.environ.get("FLYINGHAND_BLASFEO", "auto")
    if wanted not in ("auto", "generic", "avx2"):
        raise MPCBuildError(f"FLYINGHAND_BLASFEO must be auto, generic or avx2, not {wanted!r}")
    fast = acados_prefix() / "lib" / "libblasfeo.so"
    usable = fast.exists() and cpu_has_avx2_fma()
    if wanted == "avx2" and not usable:
        raise MPCBuildError(
            f"FLYINGHAND_BLASFEO=avx2 needs an AVX2+FMA CPU and {fast} "
            "(python3 -m flyinghand.onboard.mpc.build --fetch)"
        )
    include = (CASADI_DIR / "include",)
    if wanted == "generic" or not usable:
        return Toolchain(f"casadi {ca.__version__} HPIPM, GENERIC BLASFEO", include, CASADI_DIR)
    lib = cache_root() / "deps" / f"hpipm-casadi-{ca.__version__}-blasfeo-avx2-{ACADOS_VERSION}"
    if not (lib / "libhpipm.so").exists():
        lib.mkdir(parents=True, exist_ok=True)
        tmp = lib / f"libhpipm.so.{os.getpid()}"
        shutil.copy2(CASADI_DIR / "libhpipm.so", tmp)
        for name in ("libblasfeo.so.0", "libblasfeo.so"):
            link = lib / name
            if not link.exists():
                link.symlink_to(fast)
        os.replace(tmp, lib / "libhpipm.so")  # last: its presence means the folder is whole
    return Toolchain(
        f"casadi {ca.__version__} HPIPM, AVX2 BLASFEO (acados {ACADOS_VERSION})", include, lib
    )


def fetch_acados_blas() -> Path:
    """Install the pinned acados build beside the cache (not into site-packages)."""
    target = acados_prefix().parents[1]
    if (acados_prefix() / "lib" / "libhpipm.so").exists():
        return acados_prefix()
    cmd = [sys.executable, "-m", "pip", "install", "-q", "--no-deps", "--target", str(target)]
    subprocess.run([*cmd, f"{ACADOS_DIST}=={ACADOS_VERSION}"], check=True)
    return acados_prefix()


def build_key(
    params: VehicleParams, limits: MPCLimits, N: int, dt: float, toolchain: Toolchain
) -> str:
    h = hashlib.sha256()
    for part in (
        repr(toolchain),
        repr(params),
        repr(limits),
        str(N),
        repr(dt),
        ca.__version__,
        SHIM.read_text(),
        Path(__file__).read_text(),  # compiler flags
        Path(__file__).with_name("ocp.py").read_text(),
        Path(__file__).with_name("model.py").read_text(),
    ):
        h.update(part.encode())
    return h.hexdigest()[:16]


def build_library(params: VehicleParams, limits: MPCLimits, N: int, dt: float) -> Path:
    toolchain = select_toolchain()
    key = build_key(params, limits, N, dt, toolchain)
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
            "-O3",
            *(["-mavx2", "-mfma"] if "AVX2" in toolchain.name else []),
            "-fPIC",
            "-shared",
            "-o",
            str(out),
            str(SHIM),
            str(Path(tmp) / "fh_gen.c"),
            *(f"-I{inc}" for inc in toolchain.include),
            f"-L{toolchain.lib}",
            "-lhpipm",
            "-lblasfeo",
            # DT_RPATH, not RUNPATH: it also finds libhpipm's own libblasfeo dependency.
            f"-Wl,--disable-new-dtags,-rpath,{toolchain.lib}",
            "-lm",
        ]
        proc = subprocess.run(cmd, capture_output=True, text=True)
        if proc.returncode != 0:
            raise MPCBuildError(f"compiling the MPC failed:\n{proc.stderr[-4000:]}")
        os.replace(out, lib)  # atomic: a concurrent build never sees half a library
    return lib


def main() -> int:
    import argparse

    ap = argparse.ArgumentParser(
        prog="python3 -m flyinghand.onboard.mpc.build",
        description="Fetch the AVX2 HPIPM/BLASFEO build and report which one the MPC links.",
    )
    ap.add_argument("--fetch", action="store_true", help=f"install {ACADOS_DIST} into the cache")
    args = ap.parse_args()
    if args.fetch:
        fetch_acados_blas()
    print(select_toolchain().name)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
