"""The real ground station as its own process, for the failsafe tests: it takes the control
lease for a stand-in operator (no browser), asks for tracking, streams the target, and prints
what it receives, until killed."""

import argparse
import time

from flyinghand.groundstation.link import VehicleLink
from flyinghand.shared.messages import Mode
from flyinghand.shared.transport import TransportConfig
from flyinghand.shared.vehicle import load_vehicle_params
from flyinghand.webui.station import GroundStation


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--connect", required=True)
    p.add_argument("--track", action="store_true", help="take control and ask for tracking")
    args = p.parse_args()

    link = VehicleLink(TransportConfig(connect=(args.connect,)))
    station = GroundStation(link, load_vehicle_params(), token="proc-token-123", port=0)
    station.start()
    if args.track:
        station.lease.acquire(-1, "proc-token-123")  # a stand-in operator, as if by a browser
    while True:
        st = link.state.latest
        if st is not None:
            if args.track and st.mode is Mode.HOVER and station.target_ready:
                link.send_mode("track")
            print(f"state {link.state.count} {st.mode}", flush=True)
        time.sleep(0.2)


# Guarded: the station starts its target relay as a spawned process, which imports this
# file again as a module.
if __name__ == "__main__":
    main()
