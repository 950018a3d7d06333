"""MAVLink 2 over plain non-blocking UDP sockets: what the simulator link and the ground-control link share.

pymavlink's `pack` and `parse_buffer` on a plain socket are about six times faster than
`mavutil`'s `recv_match` (solver-notes.md, "The simulator link"), and they let this module
judge each datagram on its own: a UDP datagram carries whole MAVLink frames, so anything that
does not parse completely inside one datagram is counted (garbage, truncated, bad CRC, unknown
message id) and dropped, and the parser starts clean on the next datagram. Nothing a peer sends
can raise out of `receive`.

With `MavlinkCodec.require_signatures` (MAVLink 2 signing, autopilot/mavlink/signing.py) every
frame must also pass the verifier before it is returned: refused ones are counted `bad_signature`
or `bad_timestamp` and dropped like the others.

Only the socket and the MAVLink framing live here; what a message means belongs to the service.
"""

from __future__ import annotations

import errno
import gc
import operator
import os
import select
import socket
import struct
import sys
from collections.abc import Iterator
from dataclasses import asdict, dataclass
from typing import Any, Final, Protocol, TypeAlias

# pymavlink picks its wire protocol at import time (mavlink-notes.md): MAVLink 2 for the whole
# process, also for any `mavutil` user imported after this module.
os.environ.setdefault("MAVLINK20", "1")

from pymavlink.dialects.v20 import common as mavlink2  # noqa: E402

MAVLink = mavlink2.MAVLink
# pymavlink ships no type information: mavlink2 is Any to mypy, and so is this alias.
MAVLinkMessage: TypeAlias = mavlink2.MAVLink_message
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

_V2_MARKER: Final = mavlink2.PROTOCOL_MARKER_V2
_V2_HEADER: Final = struct.Struct("<BBBBBBBHB")
"""magic, len, incompat_flags, compat_flags, seq, sysid, compid, msgid bits 0-15, msgid bits 16-23."""
_V2_OVERHEAD: Final = 12
"""Header (10) and CRC (2) bytes of an unsigned MAVLink 2 frame."""
_crc16_mcrf4xx: Any = getattr(mavlink2, "mcrf4xx", None)
"""pymavlink's compiled CRC (fastcrc) when it has one; else the fast paths below stay off."""


class _HotMessage:
    """Precomputed framing of one message type that crosses the simulator link every state period.

    pack and parse here give exactly the bytes and the message objects pymavlink's own `pack` and
    `parse_buffer` give (tested on random messages): the same struct layout, MAVLink 2's trailing
    zero truncation, CRC with crc_extra, and the same fields set on the decoded object. What is
    skipped is pymavlink's per-byte state machine and per-call bookkeeping.
    """

    def __init__(self, msgtype: type[MAVLinkMessage]) -> None:
        self.msgtype = msgtype
        self.msg_id = int(msgtype.id)
        self.crc_extra = bytes([msgtype.crc_extra])
        self.unpacker = msgtype.unpacker
        # (start index in the unpacked tuple, count) of each constructor argument, as decode does it.
        wire_lengths = list(msgtype.lengths)
        self.slices = [(sum(wire_lengths[:order]), wire_lengths[order]) for order in msgtype.orders]
        # The fields in wire order, for packing; array fields are spread.
        self.wire_values = operator.attrgetter(*msgtype.ordered_fieldnames)
        self.arrays = [bool(n) for n in msgtype.array_lengths]
        self.flat = not any(self.arrays)

    def payload(self, message: MAVLinkMessage) -> bytes:
        values = self.wire_values(message)
        if self.flat:
            return self.unpacker.pack(*values)
        spread: list[Any] = []
        for value, is_array in zip(values, self.arrays):
            if is_array:
                spread.extend(value)
            else:
                spread.append(value)
        return self.unpacker.pack(*spread)

    def decode(self, frame: bytes, header: tuple[int, ...]) -> MAVLinkMessage:
        _magic, mlen, incompat, compat, seq, system, component, _lo, _hi = header
        body = bytearray(frame[10:-2])
        size = self.unpacker.size
        if len(body) < size:
            body.extend(bytes(size - len(body)))
        t = self.unpacker.unpack(body[:size])
        args = [t[start] if count == 1 else list(t[start : start + count]) for start, count in self.slices]
        message = self.msgtype(*args)
        msgbuf = bytearray(frame)
        message._signed = False
        message._msgbuf = msgbuf
        message._payload = msgbuf[6:-2]  # what pymavlink's decode stores (its v1 offset, kept as is)
        message._crc = frame[-2] | (frame[-1] << 8)
        message._header = mavlink2.MAVLink_header(self.msg_id, incompat, compat, mlen, seq, system, component)
        return message


_HOT_MESSAGES: Final = {
    cls.id: _HotMessage(cls)
    for cls in (mavlink2.MAVLink_hil_state_message, mavlink2.MAVLink_hil_actuator_controls_message)
}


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
    """With signing required: frames unsigned, or signed with another key (nothing about their stream changes)."""
    bad_timestamp: int = 0
    """With signing required: correctly signed frames refused for their timestamp (a replay: not newer
    than their stream's last or than the vehicle's start; a new stream more than a minute off)."""
    unexpected_system: int = 0
    """Valid messages from a system id this link does not serve (the service counts these)."""
    send_errors: int = 0

    def as_dict(self) -> dict[str, int]:
        return asdict(self)

    @property
    def dropped(self) -> int:
        return (
            self.garbage
            + self.truncated
            + self.bad_crc
            + self.unknown_message
            + self.bad_signature
            + self.bad_timestamp
        )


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


class FrameVerifier(Protocol):
    """Who judges signed frames (autopilot.mavlink.signing.SigningState), for `require_signatures`."""

    def verify(self, frame: bytes) -> str | None:
        """None: accept this whole frame; else the LinkCounters field it is refused under."""
        ...

    def stamp(self, proposed: int) -> int:
        """The signing timestamp of the next outgoing frame (at least `proposed`)."""
        ...


class MavlinkCodec:
    """MAVLink 2 framing for one local endpoint (system id, component id): pack out, parse datagrams in."""

    def __init__(self, system_id: int, component_id: int) -> None:
        self.mav = MAVLink(None, srcSystem=system_id, srcComponent=component_id)
        # Bad frames become MAVLink_bad_data instead of exceptions, so they can be counted.
        self.mav.robust_parsing = True
        self._parser = self.mav
        """What parses incoming datagrams: `mav` itself, or a keyless one once signatures are required."""
        self.verifier: FrameVerifier | None = None
        self.counters = LinkCounters()

    def require_signatures(self, verifier: FrameVerifier) -> None:
        """From now on every incoming frame must pass `verifier` (after the CRC check), and outgoing
        signed frames take its timestamps.

        pymavlink's parser then runs without the key, so its own `check_signature` (which stores the
        stream's timestamp before checking the signature) never sees a frame; `mav` keeps the key
        for signing what is sent.
        """
        self.verifier = verifier
        parser = MAVLink(None, srcSystem=self.mav.srcSystem, srcComponent=self.mav.srcComponent)
        parser.robust_parsing = True
        self._parser = parser

    @property
    def system_id(self) -> int:
        return int(self.mav.srcSystem)

    def pack(self, message: MAVLinkMessage) -> bytes:
        """One frame with this endpoint's ids and the next sequence number."""
        mav = self.mav
        hot = _HOT_MESSAGES.get(getattr(message, "id", None)) if _crc16_mcrf4xx is not None else None
        if hot is not None and not mav.signing.sign_outgoing and type(message) is hot.msgtype:
            frame = self._pack_hot(hot, message)
        else:
            if self.verifier is not None and mav.signing.sign_outgoing:
                mav.signing.timestamp = self.verifier.stamp(mav.signing.timestamp)
            frame = bytes(message.pack(mav))
        mav.seq = (mav.seq + 1) % 256
        return frame

    def _pack_hot(self, hot: _HotMessage, message: MAVLinkMessage) -> bytes:
        """pymavlink's MAVLink 2 `_pack` for an unsigned frame, without its per-call objects."""
        payload = hot.payload(message)
        # MAVLink 2 drops trailing zero bytes of the payload (at least one byte stays).
        trimmed = payload.rstrip(b"\0") or payload[:1]
        mav = self.mav
        header = _V2_HEADER.pack(
            _V2_MARKER,
            len(trimmed),
            0,
            0,
            mav.seq,
            mav.srcSystem,
            mav.srcComponent,
            hot.msg_id & 0xFFFF,
            hot.msg_id >> 16,
        )
        assert _crc16_mcrf4xx is not None  # pack() takes this path only with the compiled CRC
        crc = _crc16_mcrf4xx(header[1:] + trimmed + hot.crc_extra, 0xFFFF)
        return header + trimmed + bytes((crc & 0xFF, crc >> 8))

    def _parse_hot(self, datagram: bytes) -> MAVLinkMessage | None:
        """The message of a datagram that is exactly one unsigned, CRC-valid MAVLink 2 frame of a hot
        message type (HIL_STATE, HIL_ACTUATOR_CONTROLS); None: anything else, for pymavlink's path."""
        if (
            _crc16_mcrf4xx is None
            or len(datagram) < _V2_OVERHEAD
            or datagram[0] != _V2_MARKER
            or datagram[2] != 0
            or len(datagram) != datagram[1] + _V2_OVERHEAD
            or self.mav.signing.secret_key is not None
            or self.verifier is not None
        ):
            return None
        hot = _HOT_MESSAGES.get(datagram[7] | (datagram[8] << 8) | (datagram[9] << 16))
        if hot is None:
            return None
        crc = _crc16_mcrf4xx(datagram[1:-2] + hot.crc_extra, 0xFFFF)
        if crc != datagram[-2] | (datagram[-1] << 8):
            return None
        try:
            return hot.decode(datagram, _V2_HEADER.unpack_from(datagram))
        except Exception:  # noqa: BLE001 - pymavlink's path counts what this one cannot take
            return None

    def _reset_parser(self) -> None:
        mav = self._parser
        mav.buf = bytearray()
        mav.buf_index = 0
        mav.expected_length = mavlink2.HEADER_LEN_V1 + 2
        mav.have_prefix_error = False

    def parse_datagram(self, datagram: bytes) -> list[MAVLinkMessage]:
        """The valid messages of one datagram. A datagram with any bad part is counted once, by its
        first fault, and its valid frames (if any) are still returned."""
        self.counters.datagrams += 1
        hot = self._parse_hot(datagram)
        if hot is not None:
            self.counters.messages += 1
            return [hot]
        fault: str | None = None
        messages: list[MAVLinkMessage] = []
        try:
            parsed = self._parser.parse_buffer(datagram) or []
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
            elif self.verifier is None:
                messages.append(message)
            else:
                refused = self.verifier.verify(bytes(message._msgbuf))
                if refused is None:
                    message._signed = True  # as pymavlink marks a frame it verified
                    message._link_id = message._msgbuf[-13]
                    messages.append(message)
                else:
                    fault = fault or refused
        if fault is None and (self._parser.buf_len() > 0 or not datagram):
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


def prepare_for_real_time(priority: int = 0) -> str | None:
    """Process settings for a link loop that must answer within a millisecond; call once, after
    setup, from the loop's thread. Returns why the priority could not be had (None: it was, or 0).

    - Everything allocated so far (imports, the controller's matrices) moves out of the collector's
      reach (gc.freeze): a full collection over the ~60,000 objects of numpy, scipy and pymavlink
      took 30-40 ms here, long enough to miss a state period.
    - Threads beside the loop (Zenoh's telemetry sender, the ground-control links) hold the GIL for
      at most GIL_SWITCH_INTERVAL_S when the loop wakes up with a datagram, not Python's 5 ms.
    - priority > 0: the calling thread (only it: the threads started before keep their policy)
      runs SCHED_FIFO at that priority, so a datagram wakes it at once instead of after another
      process's time slice.
    """
    gc.collect()
    gc.freeze()
    sys.setswitchinterval(min(sys.getswitchinterval(), GIL_SWITCH_INTERVAL_S))
    if priority <= 0:
        return None
    try:
        os.sched_setscheduler(0, os.SCHED_FIFO, os.sched_param(priority))
    except (AttributeError, OSError) as exc:  # not Linux, or no CAP_SYS_NICE (a container, a user)
        return f"{type(exc).__name__}: {exc}"
    return None


class CollectorPace:
    """Python's cyclic garbage collector, run by a real-time link loop right after it has answered
    instead of whenever allocations cross the collector's threshold, which may be while a state
    waits for its answer (decoding one allocates enough to trigger it).

    The automatic collector is switched off (gc.disable) and the loop calls `after_answer` once
    its answer is out and the work that follows is done: the young generation every time (2 us
    when there is little to collect), the middle one every MIDDLE_EVERY answers, the whole heap
    (after gc.freeze, only what the flight itself allocated) every OLD_EVERY. Measured on the
    real-time MPC path: control instants' answer p99 2.4-3.5 ms against 3.5-4.4 ms with the
    automatic collector, four alternating pairs of 20 s flights.
    """

    MIDDLE_EVERY: Final = 10
    OLD_EVERY: Final = 1000

    def __init__(self) -> None:
        self.answers = 0
        gc.disable()

    def after_answer(self) -> None:
        self.answers += 1
        if self.answers % self.OLD_EVERY == 0:
            gc.collect(2)
        elif self.answers % self.MIDDLE_EVERY == 0:
            gc.collect(1)
        else:
            gc.collect(0)

    def close(self) -> None:
        """Back to the automatic collector (a loop that ends inside a longer-lived process)."""
        gc.enable()


CPU_DMA_LATENCY = "/dev/cpu_dma_latency"
"""Linux's PM QoS request for CPU wake-up latency: held open with a value written, it keeps every
CPU out of idle states slower to leave than that many microseconds; closing it withdraws it."""


def hold_cpu_wakeup_latency(limit_us: int, device: str = CPU_DMA_LATENCY) -> tuple[Any | None, str | None]:
    """Ask the kernel to keep every CPU out of idle states that take more than `limit_us` to wake
    from, for as long as the returned file stays open (the process's exit closes it); negative:
    ask nothing. Returns (the open request or None, why it could not be made or None).

    Why: a real-time link sleeps between states, so each state wakes an idle CPU. On this project's
    VM (2 vCPUs, the `haltpoll` idle driver) a quiet machine answered a control instant at p99
    4-6 ms and no fleet of even one vehicle kept its state -> actuator p99 under 5 ms; with the
    request at 0 us, 10 vehicles did, each taking 0.06 core instead of 0.16 (`quadmpc bench
    fleet`). cyclictest makes the same request by default. It costs power while held, and it is
    machine-wide, so only a real-time run makes it."""
    if limit_us < 0:
        return None, None
    try:
        # Held open: closing withdraws it. O_WRONLY alone: a missing device is an error, not a new file.
        request = os.fdopen(os.open(device, os.O_WRONLY), "wb", buffering=0)
    except OSError as exc:  # no such device (not Linux, a container) or not permitted (not root)
        return None, f"{type(exc).__name__}: {exc}"
    try:
        request.write(int(limit_us).to_bytes(4, sys.byteorder, signed=True))
    except OSError as exc:
        request.close()
        return None, f"{type(exc).__name__}: {exc}"
    return request, None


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
