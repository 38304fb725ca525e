"""The compose sim: both compose files describe one stack, and (as root, in CI always) the
images build, the stack flies and records a demo (``docker/ci.sh``)."""

import os
import shutil
import subprocess
from pathlib import Path

import pytest
import yaml

ROOT = Path(__file__).resolve().parents[1]
NETWORK_WORDS = {
    "tcp/0.0.0.0:7447": "ENDPOINT",
    "tcp/127.0.0.1:7447": "ENDPOINT",
    "tcp/onboard:7447": "ENDPOINT",
    "0.0.0.0": "BIND",
    "127.0.0.1": "BIND",
}
"""Where the two files may differ: the bridge listens and binds on 0.0.0.0 (the container's
own interfaces) and reaches onboard by service name; the host file uses loopback for all."""


def _services(name: str) -> dict:
    return yaml.safe_load((ROOT / "docker" / name).read_text())["services"]


def test_the_bridge_and_host_compose_files_describe_one_stack():
    bridge, host = _services("compose.yaml"), _services("compose.host.yaml")
    assert bridge.keys() == host.keys() == {"onboard", "ground", "test", "demos"}
    for name in bridge:
        b, h = bridge[name], host[name]
        for key in (
            "image",
            "build",
            "entrypoint",
            "profiles",
            "depends_on",
            "volumes",
            "cap_add",
            "cpu_rt_runtime",
        ):
            assert b.get(key) == h.get(key), (name, key)
        assert h["network_mode"] == "host" and "ports" not in h, name
        assert all(p.startswith("127.0.0.1:") for p in b.get("ports", [])), name
        words = [[NETWORK_WORDS.get(w, w) for w in f.get("command", [])] for f in (b, h)]
        assert words[0] == words[1], name


@pytest.mark.timeout(2400)
def test_the_compose_stack_builds_flies_and_records_a_demo():
    """Cold on a fresh machine (debootstrap, both images): ~5 min; warm: ~1.5 min."""
    if os.geteuid() != 0 or shutil.which("apt-get") is None:
        if os.environ.get("CI"):
            pytest.fail("CI must run the docker check: it needs root and apt-get")
        pytest.skip("the docker check needs root and apt-get (CI runs it)")
    r = subprocess.run(
        ["bash", str(ROOT / "docker" / "ci.sh")], capture_output=True, text=True, timeout=2300
    )
    out = r.stdout + r.stderr
    assert r.returncode == 0, out[-4000:]
    assert "flightcheck: passed" in out
    assert "ok: 1 episodes" in out
    print(out[-1500:])
