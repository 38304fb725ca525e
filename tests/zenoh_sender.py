"""A separate ground-side process for the integration tests: arms tracking and streams EE
targets at 50 Hz around a given point until killed (or for --seconds)."""

import argparse
import math
import time

from flyinghand.groundstation.link import VehicleLink
from flyinghand.shared.transport import TransportConfig

p = argparse.ArgumentParser()
p.add_argument("--connect", required=True)
p.add_argument("--x", type=float, default=0.0)
p.add_argument("--z", type=float, default=1.3)
p.add_argument("--seconds", type=float, default=60.0)
args = p.parse_args()

with VehicleLink(TransportConfig(connect=(args.connect,)), source="test-sender") as link:
    deadline = time.monotonic() + args.seconds
    i = 0
    while time.monotonic() < deadline:
        link.send_target((args.x + 0.05 * math.sin(0.5 * i / 50), 0.0, args.z))
        if i % 25 == 0:
            link.send_mode("track")
        i += 1
        print(f"sent {i}", flush=True)
        time.sleep(0.02)
