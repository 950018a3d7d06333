"""The test as the simulator: what every test that plays the sitl to a real autopilot process needs."""

from __future__ import annotations

import subprocess
import time

from quadmpc.mavlink_transport import Address, UdpMavlinkEndpoint


def autopilot_address(sim_link: UdpMavlinkEndpoint, autopilot: subprocess.Popen, timeout_s: float = 30.0) -> Address:
    """Where the autopilot process listens on the simulator link: its first HEARTBEAT's sender
    (it sends them to the simulator until states come). Fails the test if the process exits or
    stays silent for `timeout_s`."""
    deadline = time.monotonic() + timeout_s
    while True:
        assert time.monotonic() < deadline and autopilot.poll() is None, "the autopilot did not start"
        sim_link.wait_readable(0.5)
        for message, sender in sim_link.receive():
            if message.get_type() == "HEARTBEAT":
                return sender
