"""Headless Chromium for the browser tests and the latency benchmark (Playwright)."""

from __future__ import annotations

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


def launch_chromium(playwright, *, nice: int = 15):
    """Chromium renders WebGL in software here; niced, it cannot starve the onboard 100 Hz
    loop when both share a small machine (in the field they run on different ones)."""
    if not Path(CHROMIUM).exists():
        raise FileNotFoundError(f"{CHROMIUM} is missing: apt-get install chromium")
    wrapper = Path(tempfile.mkdtemp(prefix="fh-chromium-")) / "chromium"
    wrapper.write_text(f'#!/bin/sh\nexec nice -n {nice} {CHROMIUM} "$@"\n')
    wrapper.chmod(0o755)
    return playwright.chromium.launch(executable_path=str(wrapper), args=list(ARGS))
