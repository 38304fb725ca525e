"""Optional parts of the install: the vehicle needs none of them.

``pip install flyinghand`` is the vehicle's install (``flyinghand-onboard``: twin, MPC, drivers);
the ground station (``flyinghand``: web UI, recorder, datasets, monitor), the ACT autopilot
(torch) and the benchmarks' extras are asked for by name, and a command that needs one that is
missing says which to install instead of failing on an import deep inside.
"""

from __future__ import annotations

import importlib.util

EXTRAS: dict[str, tuple[str, ...]] = {
    "ground": ("viser", "rerun", "sdl2", "pyarrow", "av", "tqdm", "websockets"),
    "autopilot": ("torch", "matplotlib"),
    "bench": ("matplotlib", "playwright"),
}
"""Each extra (pyproject's ``[project.optional-dependencies]``) -> the modules it brings."""


class MissingExtra(ImportError):
    """A command needs an optional part of the install that is not there."""


def _missing(module: str) -> bool:
    try:
        return importlib.util.find_spec(module) is None
    except ImportError:  # a finder that refuses it (or a missing parent package): not there
        return True


def missing_modules(extra: str) -> list[str]:
    return [m for m in EXTRAS[extra] if _missing(m)]


def require(extra: str, what: str) -> None:
    """Raise ``MissingExtra`` naming the pip command if ``extra``'s modules are not installed."""
    missing = missing_modules(extra)
    if missing:
        raise MissingExtra(
            f"{what} needs {', '.join(missing)}, which this install lacks: "
            f"pip install 'flyinghand[{extra}]'"
        )
