"""The vehicle goes away and comes back: the ground station says LINK LOST, offers the restart
(under ``flyinghand sim``), and picks the vehicle up again by itself, with no reconnect step.

The real pieces: the onboard service as a child process (``OnboardChild``, as ``flyinghand
sim`` runs it), the ground station and its Zenoh link in this process, as ``flyinghand
ground`` builds them, connected to the onboard's endpoint."""

from __future__ import annotations

import os
import signal

from conftest import wait_for
from flyinghand.groundstation.link import VehicleLink
from flyinghand.shared.transport import TransportConfig
from flyinghand.shared.vehicle import load_vehicle_params
from flyinghand.webui.app import OnboardChild, free_loopback_endpoint, onboard_command
from flyinghand.webui.station import GroundStation


def test_the_station_shows_link_lost_and_picks_the_vehicle_up_again_after_a_restart():
    endpoint = free_loopback_endpoint()
    onboard = OnboardChild(onboard_command("--listen", endpoint, "--no-cameras"))
    link = VehicleLink(TransportConfig(connect=(endpoint,)))
    station = GroundStation(
        link, load_vehicle_params(), token="t-123456", port=0, restart_vehicle=onboard.restart
    )
    station.start()
    try:
        wait_for(lambda: link.state.count > 20, 60, "state from the first onboard process")
        assert "LINK LOST" not in station.banner.content
        assert not station.restart_button.visible

        os.kill(onboard.proc.pid, signal.SIGKILL)
        wait_for(lambda: "LINK LOST" in station.banner.content, 10, "LINK LOST in the banner")
        assert "no vehicle state for" in station.banner.content  # with its age
        assert station.restart_button.visible  # the page offers the restart
        assert station.mode_badge.label == "LINK LOST"
        assert onboard.restart().startswith("the twin is starting again")
        assert onboard.restart() == "the twin is running"  # a second press starts no second

        count = link.state.count
        wait_for(lambda: link.state.count > count + 20, 60, "state from the restarted process")
        wait_for(lambda: station.banner.content == "", 5, "the banner cleared")
        assert not station.restart_button.visible
        assert station.mode_badge.label != "LINK LOST"
    finally:
        station.close()
        link.close()
        onboard.stop()
