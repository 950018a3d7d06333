"""MAVLink 2 over plain non-blocking UDP sockets: what the simulator link and the ground-control link share.

pymavlink's `pack` and `parse_buffer` on a plain socket are about six times faster than
`mavutil`'s `recv_match` (solver-notes.md, "The simulator link"), and they let this module
judge each datagram on its own: a UDP datagram carries whole MAVLink frames, so anything that
does not parse completely inside one datagram is counted (garbage, truncated, bad CRC, unknown
message id) and dropped, and the parser starts clean on the next datagram. Nothing a peer sends
can raise out of `receive`.

Only the socket and the MAVLink framing live here; what a message means belongs to the service.
"""

from __future__ import annotations

import errno
import gc
import os
import select
import socket
import sys
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from typing import Any, Final

# pymavlink picks its wire protocol at import time (mavlink-notes.md): MAVLink 2 for the whole
# process, also for any `mavutil` user imported after this module.
os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

MAVLink = mavlink2.MAVLink
MAVLinkMessage = mavlink2.MAVLink_message
MAVError = mavlink2.MAVError

# The simulator-link contract of ARCHITECTURE.md.
ACTUATOR_FULL_SCALE: Final = 1.5
"""HIL_ACTUATOR_CONTROLS.controls[i] = thrust command of rotor i+1 / ACTUATOR_FULL_SCALE (0..1)."""
LOCKSTEP_FLAG: Final = 1
"""HIL_ACTUATOR_CONTROLS.flags bit 0: the autopilot runs in lockstep."""
ARMED_MODE: Final = mavlink2.MAV_MODE_FLAG_SAFETY_ARMED | mavlink2.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED
"""HIL_ACTUATOR_CONTROLS.mode while armed (129, as PX4 sends)."""
SITL_COMPONENT_ID: Final = mavlink2.MAV_COMP_ID_USER1
"""The simulator's component id (not 1: ground stations must not take the simulator for an autopilot)."""
AUTOPILOT_COMPONENT_ID: Final = mavlink2.MAV_COMP_ID_AUTOPILOT1

MAX_DATAGRAM_BYTES: Final = 65535


@dataclass
class LinkCounters:
    """What crossed one socket, and what was refused. Every refused datagram lands in one bucket."""

    datagrams: int = 0
    messages: int = 0
    sent: int = 0
    garbage: int = 0
    """Datagrams with bytes that are not a MAVLink frame (bad start marker, bad incompat flags)."""
    truncated: int = 0
    """Datagrams ending inside a frame, or whose frame is shorter than its message needs."""
    bad_crc: int = 0
    unknown_message: int = 0
    """Frames with a valid layout but a message id this dialect does not know."""
    bad_signature: int = 0
    unexpected_system: int = 0
    """Valid messages from a system id this link does not serve (the service counts these)."""
    send_errors: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)

    @property
    def dropped(self) -> int:
        return self.garbage + self.truncated + self.bad_crc + self.unknown_message + self.bad_signature


def _classify(reason: str) -> str:
    """The LinkCounters field for a pymavlink error message."""
    text = reason.lower()
    if "crc" in text:
        return "bad_crc"
    if "signature" in text:
        return "bad_signature"
    if "unknown mavlink message id" in text:
        return "unknown_message"
    if "length" in text or "unpack" in text or "needs" in text:
        return "truncated"
    return "garbage"


class MavlinkCodec:
    """MAVLink 2 framing for one local endpoint (system id, component id): pack out, parse datagrams in."""

    def __init__(self, system_id: int, component_id: int) -> None:
        self.mav = MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        # Bad frames become MAVLink_bad_data instead of exceptions, so they can be counted.
        self.mav.robust_parsing = True
        self.counters = LinkCounters()

    @property
    def system_id(self) -> int:
        return int(self.mav.srcSystem)

    def pack(self, message: MAVLinkMessage) -> bytes:
        """One frame with this endpoint's ids and the next sequence number."""
        frame = message.pack(self.mav)
        self.mav.seq = (self.mav.seq + 1) % 256
        return bytes(frame)

    def _reset_parser(self) -> None:
        mav = self.mav
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False

    def parse_datagram(self, datagram: bytes) -> list[MAVLinkMessage]:
        """The valid messages of one datagram. A datagram with any bad part is counted once, by its
        first fault, and its valid frames (if any) are still returned."""
        self.counters.datagrams += 1
        fault: str | None = None
        messages: list[MAVLinkMessage] = []
        try:
            parsed = self.mav.parse_buffer(datagram) or []
        except MAVError as exc:  # signing and a few paths raise even with robust parsing
            parsed = []
            fault = _classify(str(getattr(exc, "message", exc)))
        except Exception as exc:  # noqa: BLE001 - a peer must never crash the loop
            parsed = []
            fault = _classify(str(exc))
        for message in parsed:
            if isinstance(message, mavlink2.MAVLink_unknown):
                # pymavlink cannot check the CRC of an id it does not know; random bytes land here too.
                fault = fault or "unknown_message"
            elif isinstance(message, mavlink2.MAVLink_bad_data):
                fault = fault or _classify(str(message.reason))
            else:
                messages.append(message)
        if fault is None and (self.mav.buf_len() > 0 or not datagram):
            fault = "truncated"
        if fault is not None:
            setattr(self.counters, fault, getattr(self.counters, fault) + 1)
        self._reset_parser()
        self.counters.messages += len(messages)
        return messages


Address = tuple[str, int]


class UdpMavlinkEndpoint:
    """A non-blocking UDP socket speaking MAVLink 2 through a MavlinkCodec.

    `receive` never raises for what a peer sends; `send_to` never raises for a peer that is gone
    (counted in `send_errors`).
    """

    def __init__(self, host: str, port: int, system_id: int, component_id: int) -> None:
        self.codec = MavlinkCodec(system_id, component_id)
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.setblocking(False)
        try:
            self.sock.bind((host, port))
        except OSError as exc:
            self.sock.close()
            raise OSError(exc.errno, f"cannot bind UDP {host}:{port}: {exc.strerror}") from None

    @property
    def counters(self) -> LinkCounters:
        return self.codec.counters

    @property
    def address(self) -> Address:
        host, port = self.sock.getsockname()[:2]
        return str(host), int(port)

    def pack(self, message: MAVLinkMessage) -> bytes:
        return self.codec.pack(message)

    def send_to(self, message: MAVLinkMessage, address: Address) -> bool:
        """Pack and send one message; False (and counted) when the socket refused it."""
        return self.send_frame(self.codec.pack(message), address)

    def send_frame(self, frame: bytes, address: Address) -> bool:
        try:
            self.sock.sendto(frame, address)
        except OSError:
            self.codec.counters.send_errors += 1
            return False
        self.codec.counters.sent += 1
        return True

    def wait_readable(self, timeout_s: float) -> bool:
        """Block up to timeout_s (>= 0) until a datagram is waiting."""
        try:
            ready, _, _ = select.select([self.sock], [], [], max(0.0, timeout_s))
        except InterruptedError:
            return False
        return bool(ready)

    def receive(self) -> Iterator[tuple[MAVLinkMessage, Address]]:
        """Every valid message waiting on the socket now, with its sender; never blocks."""
        while True:
            try:
                datagram, sender = self.sock.recvfrom(MAX_DATAGRAM_BYTES)
            except (BlockingIOError, InterruptedError):
                return
            except OSError as exc:
                # ICMP errors surface here on some systems; they say nothing about our state.
                if exc.errno in (errno.ECONNREFUSED, errno.ECONNRESET, errno.EHOSTUNREACH):
                    continue
                return
            address = (str(sender[0]), int(sender[1]))
            for message in self.codec.parse_datagram(datagram):
                yield message, address

    def close(self) -> None:
        self.sock.close()

    def __enter__(self) -> UdpMavlinkEndpoint:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()


GIL_SWITCH_INTERVAL_S: Final = 2e-4
"""How long another thread may hold the GIL before a waking link loop gets it (Python's default: 5 ms)."""


def prepare_for_real_time() -> None:
    """Process settings for a link loop that must answer within a millisecond; call once, after setup.

    - Everything allocated so far (imports, the controller's matrices) moves out of the collector's
      reach (gc.freeze): a full collection over the ~60,000 objects of numpy, scipy and pymavlink
      took 30-40 ms here, long enough to miss a state period.
    - Threads beside the loop (Zenoh's telemetry sender, the ground-control links) hold the GIL for
      at most GIL_SWITCH_INTERVAL_S when the loop wakes up with a datagram, not Python's 5 ms.
    """
    gc.collect()
    gc.freeze()
    sys.setswitchinterval(min(sys.getswitchinterval(), GIL_SWITCH_INTERVAL_S))


def free_udp_port(host: str = "127.0.0.1") -> int:
    """A UDP port that was free a moment ago (for tests and launchers that cannot pass port 0)."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as probe:
        probe.bind((host, 0))
        return int(probe.getsockname()[1])


def free_tcp_port(host: str = "127.0.0.1") -> int:
    """A TCP port that was free a moment ago (for Zenoh listen endpoints)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind((host, 0))
        return int(probe.getsockname()[1])
