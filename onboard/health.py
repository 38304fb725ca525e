"""Is the onboard service up? Exit 0 once a vehicle state arrives over Zenoh, 1 if none does
in time: a container's healthcheck (``docker/Dockerfile``), or a script's wait. A port that
accepts connections says only that Zenoh listens; a state says the loop runs."""

from __future__ import annotations

import argparse
import sys
import threading

from flyinghand.shared import messages as msg
from flyinghand.shared.keys import Keys
from flyinghand.shared.transport import TransportConfig, TransportConfigError, open_session


def wait_for_state(endpoint: str, vehicle: str, timeout_s: float) -> msg.VehicleState | None:
    got: list[msg.VehicleState] = []
    arrived = threading.Event()

    def on_state(sample) -> None:
        try:
            got.append(msg.decode(sample.payload.to_bytes(), msg.VehicleState))
            arrived.set()
        except msg.MessageError:
            pass  # another schema: not this vehicle's state

    session = open_session(TransportConfig(mode="client", connect=(endpoint,)))
    try:
        sub = session.declare_subscriber(Keys(vehicle).state, on_state)
        arrived.wait(timeout_s)
        sub.undeclare()
    finally:
        session.close()
    return got[0] if got else None


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m flyinghand.onboard.health", description=__doc__)
    p.add_argument("--connect", default="tcp/127.0.0.1:7447", help="the vehicle's endpoint")
    p.add_argument("--vehicle-id", default="uam0")
    p.add_argument("--timeout", type=float, default=3.0, help="seconds to wait for a state")
    args = p.parse_args(argv)
    try:
        state = wait_for_state(args.connect, args.vehicle_id, args.timeout)
    except TransportConfigError as exc:
        print(f"health: {exc}", file=sys.stderr)
        return 1
    if state is None:
        print(f"health: no state from {args.vehicle_id} at {args.connect} in {args.timeout} s")
        return 1
    print(f"health: {args.vehicle_id} {state.mode.value} at {args.connect}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
