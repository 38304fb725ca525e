"""Headless Chromium for the browser tests and the latency benchmark (Playwright)."""

from __future__ import annotations

import shutil
import tempfile
from pathlib import Path

CHROMIUM = "/usr/bin/chromium"
ARGS = (
    "--headless",
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
)


def launch_chromium(playwright, *, nice: int = 15, pin_nice: bool = True):
    """Chromium renders WebGL in software here; niced, it cannot starve the onboard 100 Hz
    loop when both share a small machine (in the field they run on different ones).

    Nice alone is not enough as root: Chromium raises its GPU process (the software WebGL
    renderer, most of its CPU) to nice -8, above the onboard loop. Without CAP_SYS_NICE
    (dropped by util-linux's setpriv, ``pin_nice``) it cannot.
    """
    if not Path(CHROMIUM).exists():
        raise FileNotFoundError(f"{CHROMIUM} is missing: apt-get install chromium")
    keep_nice = ""
    if pin_nice and shutil.which("setpriv"):
        keep_nice = "setpriv --bounding-set -sys_nice --inh-caps -sys_nice "
    wrapper = Path(tempfile.mkdtemp(prefix="fh-chromium-")) / "chromium"
    wrapper.write_text(f'#!/bin/sh\nexec {keep_nice}nice -n {nice} {CHROMIUM} "$@"\n')
    wrapper.chmod(0o755)
    return playwright.chromium.launch(executable_path=str(wrapper), args=list(ARGS))
