"""The telemetry schema every side uses, its wire encoding, and the publisher the services embed.

Key space: ``quadmpc/<vehicle>/<service>/<topic>`` (for example ``quadmpc/1/sitl/truth``), and
one liveliness token per running service at ``quadmpc/<vehicle>/<service>/alive``.

Wire format (schema version `SCHEMA_VERSION`, Zenoh encoding `ENCODING`): little-endian binary,
a 28-byte header then the topic's fields in schema order. Measured here, it encodes a 41-stage
prediction about 20 times faster than JSON (quadmpc/launch/bench/bench_ingest.py), which is what keeps the
publishing cost per control step small. Header::

    magic "QT" (2 bytes) | version u8 | reserved u8 (0) | seq u64 | sent f64 | publisher id (8 bytes)

- ``seq``: the sample's sequence number, counted per publisher and topic from 0. A publisher
  advances it for every sample it tries to send, so a sample lost anywhere (in Zenoh on
  overload, or while no logger ran) shows as a gap at the receiver.
- publisher id: random at every start (16 hex digits in the API), so a restarted service
  starts a new sequence instead of looking like a gap.
- ``sent``: Unix wall time (s) of the publication.

Fields: int i64, float f64 (NaN where absent), bool u8, text u16 length + UTF-8, vector n x f64,
matrix u32 rows + rows x width x f64 (row-major). A receiver rejects a sample whose version,
magic, field sizes or total length disagree with the schema.

The schema is data (`TOPICS`, `describe_schema()`), so the logger derives its SQLite tables from
it and the README documents it from the same source.

The publisher never blocks its caller: every publication uses congestion control DROP, a sample
Zenoh cannot send is lost (and shows as a sequence gap at the receiver), and a payload that
breaks the schema is counted and skipped instead of raising in a control loop (unless `strict`).
"""

from __future__ import annotations

import collections
import json
import logging
import math
import secrets
import struct
import sys
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import TYPE_CHECKING, Any, Generic, Literal, TypeVar

import numpy as np

if TYPE_CHECKING:  # zenoh is imported where a session is opened, so the schema loads without it
    import zenoh

    from quadmpc.config import ZenohSettings

SCHEMA_VERSION = 5
KEY_PREFIX = "quadmpc"
ENCODING = "application/x-quadmpc-telemetry"
LIVELINESS_TOPIC = "alive"
DEFAULT_ENDPOINT = "tcp/127.0.0.1:7447"
"""Where a peer ground station listens and peer services connect when no endpoint is given,
and where a client looks for its router: loopback only."""

TX_QUEUE_BATCHES = 16
"""Zenoh transmit queue of the data priority, in batches of up to 64 KB (Zenoh's default is 2)."""
WAIT_BEFORE_DROP_US = 50_000
"""How long a put waits for room in that queue before the sample is dropped (Zenoh's default 1 ms)."""

STATE_COMPONENTS = ("omega_x", "omega_y", "omega_z", "alpha", "beta", "gamma", "v_x", "v_y", "v_z", "p_x", "p_y", "p_z")
"""The 12 course-frame states, in the order of quadmpc.vehicle (rad/s, rad, m/s, m)."""
ROTOR_COMPONENTS = ("1", "2", "3", "4")
"""The course's rotors 1..4 (rotor i+1 is controls[i] on MAVLink)."""
AXIS_COMPONENTS = ("x", "y", "z", "yaw")
"""The four decoupled subsystems."""
POSITION_COMPONENTS = ("x", "y", "z")

log = logging.getLogger(__name__)


class TelemetrySchemaError(ValueError):
    """A payload does not follow the schema (missing or unknown field, wrong type or length)."""


FieldKind = Literal["int", "float", "text", "bool", "vector", "matrix"]


@dataclass(frozen=True)
class Field:
    """One field of a topic's payload and how the flight log stores it."""

    name: str
    kind: FieldKind
    unit: str
    doc: str
    components: tuple[str, ...] = ()
    """vector: the component labels; column ``<name>_<label>`` each (REAL)."""
    row_width: int = 0
    """matrix: values per row; stored as ``<name>_rows`` (INTEGER) and ``<name>`` (BLOB of
    little-endian float64, row-major)."""
    optional: bool = False
    """A payload may leave this field out: it is then sent as absent (null), as None would be.
    For fields added to a topic after its publishers were written (the estimate's filter account)."""

    def columns(self) -> list[tuple[str, str]]:
        """(column name, SQLite type) of this field in the topic's table."""
        if self.kind == "vector":
            return [(f"{self.name}_{c}", "REAL") for c in self.components]
        if self.kind == "matrix":
            return [(f"{self.name}_rows", "INTEGER"), (self.name, "BLOB")]
        return [(self.name, {"int": "INTEGER", "float": "REAL", "text": "TEXT", "bool": "INTEGER"}[self.kind])]


@dataclass(frozen=True, eq=False)
class Topic:
    """One topic: who publishes it, what it means, and its fields.

    Compared and hashed by identity (each topic is one object in `TOPICS`): the encoder looks its
    plan up per sample, and hashing every field's value instead cost more than the encoding."""

    service: str
    name: str
    doc: str
    fields: tuple[Field, ...]
    field_names: frozenset[str] = field(init=False, repr=False, compare=False)
    required_names: frozenset[str] = field(init=False, repr=False, compare=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "field_names", frozenset(f.name for f in self.fields))
        object.__setattr__(self, "required_names", frozenset(f.name for f in self.fields if not f.optional))

    @property
    def table(self) -> str:
        """The flight log's table of this topic, ``<service>_<topic>``."""
        return f"{self.service}_{self.name}"

    def key(self, vehicle: int | str) -> str:
        return topic_key(vehicle, self.service, self.name)

    def columns(self) -> list[tuple[str, str]]:
        """The payload columns of the topic's table, in payload field order."""
        return [col for f in self.fields for col in f.columns()]


def _f(name: str, unit: str, doc: str) -> Field:
    return Field(name, "float", unit, doc)


def _i(name: str, unit: str, doc: str) -> Field:
    return Field(name, "int", unit, doc)


def _t(name: str, doc: str) -> Field:
    return Field(name, "text", "", doc)


def _b(name: str, doc: str) -> Field:
    return Field(name, "bool", "", doc)


def _v(name: str, components: tuple[str, ...], unit: str, doc: str, optional: bool = False) -> Field:
    return Field(name, "vector", unit, doc, components=components, optional=optional)


_TIME = (
    _i("time_usec", "us", "simulated time of the state this sample belongs to (HIL_STATE time_usec)"),
    _f("t_s", "s", "simulated time from the start of the flight"),
)

TOPIC_LIST: tuple[Topic, ...] = (
    Topic(
        "sitl",
        "truth",
        "The true state of the simulated vehicle at each HIL_STATE it sends.",
        _TIME
        + (
            _v("state", STATE_COMPONENTS, "rad/s, rad, m/s, m", "true state, course frame (ENU world, FLU body)"),
            _v(
                "rotor_applied", ROTOR_COMPONENTS, "N", "rotor thrusts the physics applied (bias and clipping included)"
            ),
        ),
    ),
    Topic(
        "sitl",
        "status",
        "The simulator's state and link counters (about 1 Hz).",
        _TIME
        + (
            _t("scenario", "scenario the vehicle started in"),
            _t("clock", "lockstep or realtime"),
            _f("rotor_bias", "N", "true rotor bias added to every rotor command"),
            _f("physics_rate_hz", "Hz", "RK4 physics rate"),
            _f("state_rate_hz", "Hz", "HIL_STATE rate"),
            _b("motors_running", "false when the ESC timeout stopped the motors"),
            _i("states_sent", "", "HIL_STATE messages sent"),
            _i("actuators_received", "", "valid HIL_ACTUATOR_CONTROLS received"),
            _i("resends", "", "lockstep re-sends of a state on timeout"),
            _i("bad_packets", "", "packets that did not parse or were out of range"),
            _i("telemetry_drops", "", "telemetry samples this service could not publish"),
        ),
    ),
    Topic(
        "sitl",
        "world",
        "A fleet's world (quadmpc/fleet.py), at each HIL_STATE period: where every vehicle is and how"
        " close any two come. Published under the world's first vehicle; only by worlds of two or more.",
        _TIME
        + (
            _i("vehicles", "", "vehicles in the world"),
            _f("min_separation_m", "m", "smallest distance between any two vehicles now"),
            _i("closest_a", "", "the closest pair: the lower vehicle id"),
            _i("closest_b", "", "the closest pair: the higher vehicle id"),
            Field(
                "positions",
                "matrix",
                "-, m",
                "one row per vehicle: vehicle id, then x, y, z in the world frame (ENU at the fleet's home)",
                row_width=4,
            ),
            _i("near_misses", "", "encounters so far closer than the near-miss distance (two arm lengths)"),
            _i("collisions", "", "encounters so far closer than the collision distance (one arm length)"),
        ),
    ),
    Topic(
        "sitl",
        "event",
        "What the world saw happen to a vehicle (fleets): near-miss, collision, clear (a pair apart"
        " again: distance_m is its closest approach, at time_usec), esc-timeout, motors-on, autopilot.",
        _TIME
        + (
            _t("kind", "near-miss, collision, clear, esc-timeout, motors-on, autopilot"),
            _i("other", "", "the other vehicle of a pair (0: none)"),
            _f("distance_m", "m", "the pair's distance (NaN: not a pair event)"),
            _t("text", "the status text the sitl printed"),
        ),
    ),
    Topic(
        "autopilot",
        "control",
        "What each control step decided, and how.",
        (
            _i("time_usec", "us", "time_usec of the HIL_STATE this step answers"),
            _f("t_s", "s", "control instant from the start of the flight"),
            _v("rotor_command", ROTOR_COMPONENTS, "N", "rotor thrust commands sent"),
            _v("subsystem_inputs", AXIS_COMPONENTS, "N", "linear MPC input v of each subsystem (null for the NMPC)"),
            _t("status", "the most degraded law used: optimal, soft, lqr, shifted, hover"),
            _t("fault", "why the controller's own law did not run (it raised, returned NaN): empty when it did"),
            _v(
                "subsystem_status",
                AXIS_COMPONENTS,
                "",
                "law used by each subsystem: 0 optimal, 1 soft, 2 lqr, 3 shifted, 4 hover (null where not applicable)",
            ),
            _i("iterations", "", "solver iterations summed over the step's QPs"),
            _f("solve_time_s", "s", "solver time summed over the step's QPs (the solver's own account)"),
            _f("step_time_s", "s", "wall time of the whole controller step (what `fly --json` reports as solve_ms)"),
            _b("deadline_missed", "the step took longer than its deadline"),
            _b("fallback", "status is not optimal"),
        ),
    ),
    Topic(
        "autopilot",
        "estimate",
        "The state and disturbance the controller acted on, and the state filter's account of them.",
        _TIME
        + (
            _v("state", STATE_COMPONENTS, "rad/s, rad, m/s, m", "estimated state, course frame"),
            _v(
                "disturbance",
                AXIS_COMPONENTS,
                "N",
                "estimated constant input disturbance per subsystem (null where none)",
            ),
            _v(
                "state_std",
                STATE_COMPONENTS,
                "rad/s, rad, m/s, m",
                "standard deviation of each state estimate, the state filter's covariance diagonal"
                " (null where the state is not filtered: no measurement noise, the measurement is used)",
                optional=True,
            ),
            _v(
                "innovation",
                STATE_COMPONENTS,
                "rad/s, rad, m/s, m",
                "the state filter's innovation, measurement minus prediction (null where none)",
                optional=True,
            ),
            _v(
                "disturbance_std",
                AXIS_COMPONENTS,
                "N",
                "standard deviation of each disturbance estimate (null where none or not known)",
                optional=True,
            ),
        ),
    ),
    Topic(
        "autopilot",
        "reference",
        "The reference and the steady-state target at each control instant.",
        _TIME
        + (
            _v("position", POSITION_COMPONENTS, "m", "reference position, course frame"),
            _f("yaw", "rad", "reference yaw"),
            _v("target_state", STATE_COMPONENTS, "rad/s, rad, m/s, m", "steady-state target x_s (null where none)"),
        ),
    ),
    Topic(
        "autopilot",
        "prediction",
        "The predicted trajectory over the horizon at each control instant.",
        _TIME
        + (
            Field(
                "states",
                "matrix",
                "rad/s, rad, m/s, m",
                "predicted states x_0..x_N, one row of 12 per stage (zero rows where the controller predicts nothing)",
                row_width=12,
            ),
        ),
    ),
    Topic(
        "autopilot",
        "status",
        "Flight mode, link health and counters (each control step or about 1 Hz).",
        _TIME
        + (
            _t("mode", "flight mode (for example idle, mission, hold)"),
            _b("armed", "motors armed"),
            _t("controller", "registered controller name (lmpc, offset-free, nmpc, pid, or a plug-in)"),
            _t("scenario", "scenario flown (empty when commanded by a ground station)"),
            _t("clock", "lockstep or realtime"),
            _f("sample_time_s", "s", "control period Ts"),
            _b("link_ok", "states arrive from the simulator (link_age_s within gcs.sim_loss_timeout_s)"),
            _f(
                "link_age_s",
                "s",
                "wall time the simulator link had been silent: at a control step, the gap before its state;"
                " in the 1 Hz status sent while no state arrives, the time since the last one (or since the start)",
            ),
            _i("states_received", "", "HIL_STATE messages received"),
            _i("actuators_sent", "", "HIL_ACTUATOR_CONTROLS sent"),
            _i("bad_packets", "", "packets that did not parse or were out of range"),
            _i("deadline_misses", "", "control steps answered later than the control period so far"),
            _i(
                "budget_overruns",
                "",
                "real time: control steps whose solve ran past its budget (autopilot.step_budget x Ts) or was"
                " still running, answered on time with the plan shifted or hover thrust",
            ),
            _f("worst_overrun_s", "s", "real time: the longest a late solve ran past its budget"),
            _i(
                "feedback_answers",
                "",
                "real time: control instants answered by the controller's prepared feedback law, before"
                " their step ran (the step then checks the answer)",
            ),
            _i(
                "feedback_mismatches",
                "",
                "of those, answers further than 1e-6 from their step's command (the law is exact where it"
                " answers: more than 0 is a defect)",
            ),
            _i("telemetry_drops", "", "telemetry samples this service could not publish"),
        ),
    ),
)

TOPICS: dict[tuple[str, str], Topic] = {(t.service, t.name): t for t in TOPIC_LIST}
"""Every topic by (service, topic name)."""
SERVICES: tuple[str, ...] = tuple(dict.fromkeys(t.service for t in TOPIC_LIST))
SUBSYSTEM_STATUS_CODES = {"optimal": 0, "soft": 1, "lqr": 2, "shifted": 3, "hover": 4}
"""How `autopilot/control.subsystem_status` encodes each law (a vector of numbers, so it has columns)."""


def topic_key(vehicle: int | str, service: str, topic: str) -> str:
    """``quadmpc/<vehicle>/<service>/<topic>``."""
    return f"{KEY_PREFIX}/{vehicle}/{service}/{topic}"


def liveliness_key(vehicle: int | str, service: str) -> str:
    """The key of a service's liveliness token."""
    return topic_key(vehicle, service, LIVELINESS_TOPIC)


def parse_key(key: str) -> tuple[int, str, str]:
    """(vehicle, service, topic) of a key of the key space; TelemetrySchemaError otherwise."""
    parts = key.split("/")
    if len(parts) != 4 or parts[0] != KEY_PREFIX:
        raise TelemetrySchemaError(f"key {key!r}: not quadmpc/<vehicle>/<service>/<topic>")
    try:
        vehicle = int(parts[1])
    except ValueError:
        raise TelemetrySchemaError(f"key {key!r}: vehicle {parts[1]!r} is not an integer") from None
    return vehicle, parts[2], parts[3]


def describe_schema() -> str:
    """The schema as Markdown: a table of fields per topic (for the README and `--help`)."""
    lines = [f"Telemetry schema version {SCHEMA_VERSION}; key `quadmpc/<vehicle>/<service>/<topic>`.", ""]
    for topic in TOPIC_LIST:
        lines += [
            f"### `{topic.service}/{topic.name}` (table `{topic.table}`)",
            "",
            topic.doc,
            "",
            "| field | type | unit | meaning |",
            "| --- | --- | --- | --- |",
        ]
        for f in topic.fields:
            kind: str = f.kind
            if f.kind == "vector":
                kind = f"float[{len(f.components)}] ({', '.join(f.components)})"
            elif f.kind == "matrix":
                kind = f"float[n][{f.row_width}]"
            doc = f"{f.doc} (optional: a payload may leave it out)" if f.optional else f.doc
            lines.append(f"| `{f.name}` | {kind} | {f.unit} | {doc} |")
        lines.append("")
    return "\n".join(lines)


# ---------------------------------------------------------------- encoding

_HEADER = struct.Struct("<2sBBQd8s")
MAGIC = b"QT"
_U16 = struct.Struct("<H")
_U32 = struct.Struct("<I")
_FIXED_CODES = {"int": "q", "float": "d", "bool": "?"}


def _segments(topic: Topic) -> list[tuple[str, Any, tuple[Field, ...]]]:
    """The topic's fields grouped into runs of fixed size (one compiled Struct per run), text and matrix."""
    segments: list[tuple[str, Any, tuple[Field, ...]]] = []
    run: list[Field] = []
    codes = ""

    def flush() -> None:
        nonlocal run, codes
        if run:
            segments.append(("fixed", struct.Struct("<" + codes), tuple(run)))
        run, codes = [], ""

    for f in topic.fields:
        if f.kind in _FIXED_CODES:
            run.append(f)
            codes += _FIXED_CODES[f.kind]
        elif f.kind == "vector":
            run.append(f)
            codes += "d" * len(f.components)
        else:
            flush()
            segments.append((f.kind, None, (f,)))
    flush()
    return segments


_SEGMENTS = {t: _segments(t) for t in TOPIC_LIST}


def _as_float(value: Any, where: str) -> float:
    if value is None:
        return math.nan
    if isinstance(value, (bool, str, bytes)):
        raise TelemetrySchemaError(f"{where}: must be a number, got {value!r}")
    try:
        return float(value)
    except (TypeError, ValueError):
        raise TelemetrySchemaError(f"{where}: must be a number, got {value!r}") from None


def _normalise(f: Field, value: Any, where: str) -> Any:
    """One field's value checked and converted: float, int, bool, str, list[float] (vector),
    (rows, width) float64 array (matrix)."""
    kind = f.kind
    if kind == "float":
        return _as_float(value, where)
    if kind == "vector":
        n = len(f.components)
        if isinstance(value, np.ndarray):
            if value.shape != (n,):
                raise TelemetrySchemaError(f"{where}: must have shape ({n},), got {value.shape}")
            if value.dtype.kind not in "fiu":
                raise TelemetrySchemaError(f"{where}: must be numbers, got dtype {value.dtype}")
            return value.astype(float).tolist()
        if isinstance(value, Mapping):
            unknown = set(value) - set(f.components)
            if unknown:
                raise TelemetrySchemaError(f"{where}: unknown components {sorted(unknown)}")
            return [_as_float(value.get(c), where) for c in f.components]
        if value is None:
            return [math.nan] * n
        if isinstance(value, (str, bytes)) or not isinstance(value, Sequence) or len(value) != n:
            raise TelemetrySchemaError(f"{where}: must be {n} numbers, got {value!r}")
        return [_as_float(v, where) for v in value]
    if kind == "matrix":
        if value is None:
            return np.empty((0, f.row_width))
        try:
            arr = np.asarray(value, dtype="<f8")
        except (TypeError, ValueError):
            raise TelemetrySchemaError(f"{where}: must be rows of {f.row_width} numbers") from None
        if arr.size == 0:
            return np.empty((0, f.row_width))
        if arr.ndim != 2 or arr.shape[1] != f.row_width:
            raise TelemetrySchemaError(f"{where}: must be rows of {f.row_width} numbers, got shape {arr.shape}")
        return arr
    if kind == "int":
        if isinstance(value, (bool, np.bool_)) or not isinstance(value, (int, np.integer)):
            raise TelemetrySchemaError(f"{where}: must be an integer, got {value!r}")
        if not -(2**63) <= int(value) < 2**63:
            raise TelemetrySchemaError(f"{where}: out of the 64-bit range, got {value!r}")
        return int(value)
    if kind == "bool":
        if not isinstance(value, (bool, np.bool_)):
            raise TelemetrySchemaError(f"{where}: must be true or false, got {value!r}")
        return bool(value)
    if not isinstance(value, str):
        raise TelemetrySchemaError(f"{where}: must be a string, got {value!r}")
    if len(value.encode()) > 0xFFFF:
        raise TelemetrySchemaError(f"{where}: longer than 65535 bytes")
    return value


def payload_data(topic: Topic, payload: Mapping[str, Any]) -> dict[str, Any]:
    """A payload checked against the schema and normalised (see `_normalise`).

    Raises TelemetrySchemaError naming the field on a missing (not optional) or unknown field, a
    wrong type or a wrong length. Numpy arrays and scalars are accepted; vectors may also be given
    as a mapping from component label to value (missing components, and None, become NaN); an
    optional field left out is None.
    """
    keys = payload.keys()
    if keys != topic.field_names:
        missing = sorted(topic.required_names - set(keys))
        unknown = sorted(set(keys) - topic.field_names)
        if missing or unknown:
            raise TelemetrySchemaError(
                f"{topic.service}/{topic.name}: missing fields {missing}, unknown fields {unknown}"
            )
    return {f.name: _normalise(f, payload.get(f.name), f"{topic.service}/{topic.name}.{f.name}") for f in topic.fields}


def _plan(topic: Topic) -> tuple[tuple[Field, str, str, str, int, frozenset[str], str], ...]:
    """Per field: (field, name, kind, struct code, length, component labels, where) for the encoder."""
    codes = {"float": "d", "int": "q", "bool": "?"}
    return tuple(
        (
            f,
            f.name,
            f.kind,
            f"{len(f.components)}d" if f.kind == "vector" else codes.get(f.kind, ""),
            len(f.components),
            frozenset(f.components),
            f"{topic.service}/{topic.name}.{f.name}",
        )
        for f in topic.fields
    )


_PLANS = {t: _plan(t) for t in TOPIC_LIST}
_HEADER_FORMAT = _HEADER.format
_NAN = math.nan


def encode_sample(topic: Topic, payload: Mapping[str, Any], seq: int, publisher_id: str, sent_unix_s: float) -> bytes:
    """One sample on the wire (layout in the module docstring); TelemetrySchemaError if the
    payload breaks the schema. `publisher_id` is 16 hex digits.

    One pass and one struct.pack: the common types (float, int, bool, str, float64 arrays,
    dicts of floats) take a fast path; anything else goes through `_normalise`, which converts
    it or names the fault.
    """
    if payload.keys() != topic.field_names:
        payload_data(topic, payload)  # raises, naming the missing and unknown fields
        payload = {**dict.fromkeys(topic.field_names), **payload}  # optional fields left out: None
    fmt = [_HEADER_FORMAT]
    values: list[Any] = [MAGIC, SCHEMA_VERSION, 0, seq, sent_unix_s, bytes.fromhex(publisher_id)]
    append, extend, code = values.append, values.extend, fmt.append
    for f, name, kind, struct_code, n, labels, where in _PLANS[topic]:
        v = payload[name]
        if kind == "vector":
            code(struct_code)
            tv = type(v)
            if tv is np.ndarray and v.dtype == np.float64 and v.shape == (n,):
                extend(v.tolist())
            elif v is None:
                extend([_NAN] * n)
            elif tv is dict and v.keys() <= labels:
                vec = [v.get(c, _NAN) for c in f.components]
                if all(type(x) is float or type(x) is int for x in vec):
                    extend(vec)
                else:
                    extend(_normalise(f, v, where))
            else:
                extend(_normalise(f, v, where))
        elif kind == "float":
            code("d")
            append(v if type(v) is float else _normalise(f, v, where))
        elif kind == "int":
            code("q")
            append(v if type(v) is int and -0x8000000000000000 <= v <= 0x7FFFFFFFFFFFFFFF else _normalise(f, v, where))
        elif kind == "bool":
            code("?")
            append(v if type(v) is bool else _normalise(f, v, where))
        elif kind == "text":
            text = (v if type(v) is str else _normalise(f, v, where)).encode()
            if len(text) > 0xFFFF:
                raise TelemetrySchemaError(f"{where}: longer than 65535 bytes")
            code(f"H{len(text)}s")
            append(len(text))
            append(text)
        else:
            arr = _normalise(f, v, where)
            blob = np.ascontiguousarray(arr, dtype="<f8").tobytes()
            code(f"I{len(blob)}s")
            append(arr.shape[0])
            append(blob)
    return struct.pack("".join(fmt), *values)


@dataclass(frozen=True)
class Sample:
    """One decoded sample."""

    vehicle: int
    topic: Topic
    seq: int
    publisher_id: str
    sent_unix_s: float
    data: dict[str, Any]
    """Field name -> value: float, int, str, bool, list[float] (vector), (rows, width) float64 array (matrix)."""
    row: list[Any]
    """The payload columns in `Topic.columns()` order, ready for the flight log (matrices as blobs)."""


def decode_sample(key: str, payload: bytes) -> Sample:
    """A sample from its key and bytes, checked against the schema; TelemetrySchemaError if malformed."""
    vehicle, service, name = parse_key(key)
    topic = TOPICS.get((service, name))
    if topic is None:
        raise TelemetrySchemaError(f"key {key!r}: no topic {service}/{name} in schema {SCHEMA_VERSION}")
    size = len(payload)
    if size < _HEADER.size:
        raise TelemetrySchemaError(f"{key}: {size} bytes, shorter than the {_HEADER.size}-byte header")
    magic, version, _reserved, seq, sent, pub = _HEADER.unpack_from(payload, 0)
    if magic != MAGIC:
        raise TelemetrySchemaError(f"{key}: not a quadmpc telemetry sample (magic {magic!r})")
    if version != SCHEMA_VERSION:
        raise TelemetrySchemaError(f"{key}: schema version {version}, this build reads {SCHEMA_VERSION}")
    offset = _HEADER.size
    data: dict[str, Any] = {}
    row: list[Any] = []
    try:
        for kind, packer, fields in _SEGMENTS[topic]:
            if kind == "fixed":
                values = packer.unpack_from(payload, offset)
                offset += packer.size
                i = 0
                for f in fields:
                    if f.kind == "vector":
                        n = len(f.components)
                        vec = list(values[i : i + n])
                        data[f.name] = vec
                        row.extend(vec)
                        i += n
                    else:
                        data[f.name] = values[i]
                        row.append(int(values[i]) if f.kind == "bool" else values[i])
                        i += 1
            elif kind == "text":
                (length,) = _U16.unpack_from(payload, offset)
                offset += 2
                if offset + length > size:
                    raise TelemetrySchemaError(f"{key}.{fields[0].name}: text runs past the end")
                text = bytes(payload[offset : offset + length]).decode()
                offset += length
                data[fields[0].name] = text
                row.append(text)
            else:
                f = fields[0]
                (rows,) = _U32.unpack_from(payload, offset)
                offset += 4
                nbytes = rows * f.row_width * 8
                if offset + nbytes > size:
                    raise TelemetrySchemaError(f"{key}.{f.name}: {rows} rows run past the end")
                blob = bytes(payload[offset : offset + nbytes])
                offset += nbytes
                data[f.name] = np.frombuffer(blob, dtype="<f8").reshape(rows, f.row_width)
                row.append(rows)
                row.append(blob)
    except struct.error:
        raise TelemetrySchemaError(f"{key}: {size} bytes, too short for {service}/{name}") from None
    except UnicodeDecodeError:
        raise TelemetrySchemaError(f"{key}: text field is not UTF-8") from None
    if offset != size:
        raise TelemetrySchemaError(f"{key}: {size - offset} bytes left over after {service}/{name}")
    return Sample(vehicle, topic, seq, pub.hex(), sent, data, row)


# ---------------------------------------------------------------- sessions


def zenoh_config(settings: ZenohSettings, *, listen_by_default: bool = False) -> zenoh.Config:
    """An explicit Zenoh configuration that stays on loopback unless the settings say otherwise.

    Multicast and gossip scouting are off; the listen and connect endpoints are exactly those
    of `settings`. With neither given, a peer that is `listen_by_default` (the ground station)
    listens on `DEFAULT_ENDPOINT` and any other peer connects there; a client with no connect
    endpoint looks for its router at `DEFAULT_ENDPOINT`, and listens nowhere (clients do not).
    Every session retries a lost connection within 0.5 s, so a restarted ground station or
    router is rejoined quickly. A client is not told to wait for its router here: Zenoh's own
    wait (``connect/timeout_ms: -1``) retries only the first endpoint, forever, even when a later
    one is up; `open_session` waits instead, trying every endpoint in turn.
    """
    import zenoh

    listen, connect = list(settings.listen), list(settings.connect)
    if settings.mode == "client":
        connect = connect or [DEFAULT_ENDPOINT]
        listen = []
    elif not listen and not connect:
        if listen_by_default:
            listen = [DEFAULT_ENDPOINT]
        else:
            connect = [DEFAULT_ENDPOINT]
    config = zenoh.Config()
    config.insert_json5("mode", json.dumps(settings.mode))
    config.insert_json5("listen/endpoints", json.dumps(listen))
    config.insert_json5("connect/endpoints", json.dumps(connect))
    config.insert_json5("scouting/multicast/enabled", "false")
    config.insert_json5("scouting/gossip/enabled", "false")
    config.insert_json5(
        "connect/retry", json.dumps({"period_init_ms": 50, "period_max_ms": 500, "period_increase_factor": 2})
    )
    # Bursts (a lockstep flight flat out, a backlog after a pause) must not overflow Zenoh's queue
    # of 2 batches and be dropped after 1 ms: more room, and a longer wait before dropping. Only
    # the publisher's sender thread ever waits; the control loop never calls put().
    config.insert_json5("transport/link/tx/queue/size/data", str(TX_QUEUE_BATCHES))
    config.insert_json5("transport/link/tx/queue/congestion_control/drop/wait_before_drop", str(WAIT_BEFORE_DROP_US))
    return config


class SessionWaitInterrupted(RuntimeError):
    """`open_session` was asked to stop while it still waited for a Zenoh router."""


def open_session(
    settings: ZenohSettings,
    *,
    listen_by_default: bool = False,
    stop: threading.Event | None = None,
    retry_s: float = 0.25,
) -> Any:
    """A Zenoh session of `zenoh_config(settings)`. A peer opens at once (and connects when it
    can); a client waits until one of its connect endpoints answers, trying them all in turn
    every `retry_s`, saying once on stderr that it waits. With `stop` set while waiting it
    raises SessionWaitInterrupted (a signal handler can set it: the wait is in Python)."""
    import zenoh

    announced = False
    while True:
        try:
            return zenoh.open(zenoh_config(settings, listen_by_default=listen_by_default))
        except zenoh.ZError as exc:
            if settings.mode != "client" or "Unable to connect" not in str(exc):
                raise
        if not announced:
            announced = True
            endpoints = ", ".join(settings.connect) or DEFAULT_ENDPOINT
            print(f"telemetry: waiting for a Zenoh router at {endpoints}", file=sys.stderr, flush=True)
        if stop is not None:
            if stop.wait(retry_s):
                raise SessionWaitInterrupted("stopped while waiting for a Zenoh router")
        else:
            time.sleep(retry_s)


Item = TypeVar("Item")


class SampleSender(Generic[Item]):
    """A bounded queue of encoded samples and the one thread that hands them to Zenoh.

    `offer` never blocks (a full or closed queue refuses the item: the caller counts the drop);
    the sender wakes when asked (`offer(..., wake=True)`, once per burst, or `flush`) and, in any
    case, once the queue is half full; it takes the whole queue at once and calls `send` on each
    item outside the lock. `close` sends what is queued and ends the thread."""

    def __init__(self, name: str, limit: int, send: Callable[[Item], None]) -> None:
        self.limit = limit
        self._send = send
        self._queue: collections.deque[Item] = collections.deque()
        self._lock = threading.Lock()
        self._wake = threading.Event()
        self._pending = False
        self._closed = False
        self._thread = threading.Thread(target=self._run, name=name, daemon=True)
        self._thread.start()

    def __len__(self) -> int:
        return len(self._queue)

    def offer(self, item: Item, wake: bool) -> bool:
        """Queue `item` (False: full or closed, nothing queued); `wake`: start the sender now,
        unless a wake-up is already pending for this burst."""
        with self._lock:
            if self._closed or len(self._queue) >= self.limit:
                return False
            self._queue.append(item)
            if not self._pending and (wake or len(self._queue) >= self.limit // 2):
                self._pending = True
                self._wake.set()
        return True

    def flush(self) -> None:
        """Start the sender on what is queued (cheap when nothing is or a wake-up is pending)."""
        if self._queue and not self._pending:
            with self._lock:
                self._pending = True
                self._wake.set()

    def _run(self) -> None:
        while True:
            self._wake.wait()
            with self._lock:
                batch = list(self._queue)
                self._queue.clear()
                self._pending = False
                self._wake.clear()
                closed = self._closed
            for item in batch:
                self._send(item)
            if closed:
                return

    def close(self) -> bool:
        """Send what is queued and end the thread; False when it was closed already."""
        with self._lock:
            if self._closed:
                return False
            self._closed = True
            self._wake.set()
        self._thread.join()
        return True


class TelemetryPublisher:
    """One service's telemetry: a Zenoh session, a publisher per topic, a liveliness token.

    `publish` never blocks the caller: it checks and encodes the payload (microseconds) and
    appends it to a bounded queue; a sender thread of its own hands the queue to Zenoh with
    congestion control DROP. Measured here, a Zenoh put with a remote subscriber costs the
    calling thread tens of microseconds when the process is busy (cross-thread wake-ups), so
    the control loop pays only the encoding. A full queue drops the sample and counts it.
    Counters (`sent`, `dropped`, `rejected`, per topic) tell what was lost on this side; what
    Zenoh dropped downstream shows as sequence gaps at the receiver.

    Close it (or use it as a context manager): `close()` sends what is queued, withdraws the
    liveliness token and closes the session (a session left open can hang the process at exit).
    """

    QUEUE_LIMIT = 10000
    """Samples waiting for the sender beyond which `publish` drops (about 40 MB of predictions)."""

    def __init__(self, settings: ZenohSettings, vehicle: int, service: str, *, strict: bool = False) -> None:
        import zenoh

        topics = {name: t for (svc, name), t in TOPICS.items() if svc == service}
        if not topics:
            raise ValueError(f"service {service!r}: no topics in the telemetry schema (known: {', '.join(SERVICES)})")
        if isinstance(vehicle, bool) or not isinstance(vehicle, int) or vehicle < 0:
            raise ValueError(f"vehicle: must be an integer >= 0, got {vehicle!r}")
        self.vehicle = vehicle
        self.service = service
        self.strict = strict
        self.publisher_id = secrets.token_hex(8)
        self._topics = topics
        self._seq = dict.fromkeys(topics, 0)
        self.sent = dict.fromkeys(topics, 0)
        self.dropped = dict.fromkeys(topics, 0)
        self.rejected = dict.fromkeys(topics, 0)
        self._warned: set[str] = set()
        self._session = open_session(settings)
        try:
            self._publishers = {
                name: self._session.declare_publisher(
                    t.key(vehicle), encoding=ENCODING, congestion_control=zenoh.CongestionControl.DROP
                )
                for name, t in topics.items()
            }
            self._token = self._session.liveliness().declare_token(liveliness_key(vehicle, service))
        except Exception:
            self._session.close()
            raise
        self._zerror = zenoh.ZError
        self._sender: SampleSender[tuple[str, bytes]] = SampleSender(
            f"telemetry-{service}", self.QUEUE_LIMIT, self._put
        )

    @property
    def topics(self) -> tuple[str, ...]:
        return tuple(self._topics)

    @property
    def drops(self) -> int:
        """Samples this side could not send or would not send (queue full, put failures, schema rejections)."""
        return sum(self.dropped.values()) + sum(self.rejected.values())

    def publish(self, topic: str, payload: Mapping[str, Any]) -> None:
        """Queue one sample of `topic` (a topic of this service) for sending; never blocks, never
        raises on a bad payload unless `strict` (it is counted in `rejected` and logged once per topic)."""
        t = self._topics.get(topic)
        if t is None:
            raise ValueError(f"{self.service} publishes no topic {topic!r} (known: {', '.join(self._topics)})")
        seq = self._seq[topic]
        try:
            data = encode_sample(t, payload, seq, self.publisher_id, time.time())
        except TelemetrySchemaError as exc:
            self.rejected[topic] += 1
            if self.strict:
                raise
            if topic not in self._warned:
                self._warned.add(topic)
                log.warning(
                    "telemetry %s/%s: payload rejected (%s); further rejections are only counted",
                    self.service,
                    topic,
                    exc,
                )
            return
        self._seq[topic] = seq + 1  # a sample dropped from here on shows as a gap at the receiver
        if not self._sender.offer((topic, data), wake=True):  # woken once per burst, not per sample
            self.dropped[topic] += 1

    def _put(self, item: tuple[str, bytes]) -> None:
        """On the sender thread: one sample to Zenoh, counted."""
        topic, data = item
        try:
            self._publishers[topic].put(data)
        except self._zerror:
            self.dropped[topic] += 1
        else:
            self.sent[topic] += 1

    def matched(self, topic: str) -> bool:
        """Whether some subscriber currently matches `topic`."""
        return bool(self._publishers[topic].matching_status.matching)

    def wait_for_subscribers(self, timeout_s: float, topics: Sequence[str] | None = None) -> bool:
        """Wait (up to `timeout_s` wall seconds) until every one of `topics` (all by default) has a
        subscriber, so the first samples are not published into the void. True if they all do."""
        names = list(topics) if topics is not None else list(self._topics)
        deadline = time.monotonic() + timeout_s
        while True:
            if all(self.matched(n) for n in names):
                return True
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.005)

    def wait_until_sent(self, timeout_s: float = 5.0) -> bool:
        """Wait until the sender has handed every queued sample to Zenoh (True), or `timeout_s` passed."""
        deadline = time.monotonic() + timeout_s
        while len(self._sender):
            if time.monotonic() >= deadline:
                return False
            time.sleep(0.001)
        return True

    def counters(self) -> dict[str, dict[str, int]]:
        return {"sent": dict(self.sent), "dropped": dict(self.dropped), "rejected": dict(self.rejected)}

    def close(self) -> None:
        """Send what is queued, withdraw the liveliness token, close the session (idempotent)."""
        if not self._sender.close():
            return
        try:
            self._token.undeclare()
        except Exception:  # already gone with a broken session; closing is what matters
            pass
        self._session.close()

    def __enter__(self) -> TelemetryPublisher:
        return self

    def __exit__(self, *_exc: object) -> None:
        self.close()
