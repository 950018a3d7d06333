"""The flight log: a SQLite file the ground station writes and everything after a flight reads.

Schema (log format `LOG_FORMAT_VERSION`, telemetry schema `quadmpc.telemetry.SCHEMA_VERSION`).
The file is in WAL mode, so a report can read it while the ground station still writes. Its
SQLite header carries ``PRAGMA application_id`` = `APPLICATION_ID` ("QMPC"); logs written before
the marker existed are recognised by their `meta` table (log_format_version) and `logger_runs`.

Before anything opens a file as a log (`open_log` to write, `connect_read_only` to read),
`inspect_log` finds out what the file is, reading its header and its table names without
changing a byte (no journal mode switch, no -wal or -shm file left, the same mtime). A new or
empty file or a flight log of this format is opened; anything else (another SQLite database, a
flight log of another format, a file that is not SQLite, a folder) is refused with a one-line
`FlightLogError` naming the path and what it is. So are a missing or read-only folder, a
read-only file and a full disk.

One table per telemetry topic, named ``<service>_<topic>`` (``sitl_truth``, ``autopilot_control``,
...). Every such table starts with the same columns, then one typed column per payload value
(`quadmpc.telemetry.TOPICS`; ``describe_log_schema()`` prints them all):

    id INTEGER PRIMARY KEY      order of arrival
    run INTEGER                 the logger run that wrote the row (logger_runs.run)
    vehicle INTEGER             from the key quadmpc/<vehicle>/<service>/<topic>
    publisher TEXT              the publishing process's instance id (new at every start)
    seq INTEGER                 the sample's sequence number (per publisher and topic, from 0)
    sent_unix_s REAL            wall time of publication (publisher's clock)
    received_unix_s REAL        wall time of arrival (ground station's clock)
    <payload columns>           int -> INTEGER, float -> REAL (NULL for NaN), text -> TEXT,
                                bool -> INTEGER 0/1, vector v -> REAL v_<component> each,
                                matrix m -> INTEGER m_rows and BLOB m (little-endian float64, row-major)

The other tables:

    meta(key TEXT PRIMARY KEY, value TEXT)
        log_format_version, telemetry_schema_version, created_unix_s
    logger_runs(run INTEGER PRIMARY KEY, started_unix_s, stopped_unix_s, vehicle_filter, endpoints,
                received, written, malformed, gaps, missing, stop_reason)
        one row per ground-station run on this file; stopped_unix_s is NULL if it was killed
    service_events(id, run, time_unix_s, vehicle, service, event)
        event 'up' or 'down' from the services' liveliness tokens
    gaps(id, run, detected_unix_s, vehicle, service, topic, publisher, first_missing_seq,
         last_missing_seq, missing, cause)
        cause 'lost' (a jump within a run), 'logger down' (samples published while no ground
        station ran on this file), 'joined late' (the first sample seen of a publisher was not seq 0)
    malformed(id, run, received_unix_s, key, size, reason)
        samples on the key space that broke the schema (the first 1000 per run are kept;
        logger_runs.malformed counts them all)

A log written under an older telemetry schema is opened for writing with the columns the newer
schema added (`add_missing_columns`: NULL in its earlier rows), so a ground station of this build
goes on appending to it.

`read_flight_record` turns a log back into the `FlightRecord` that `quadmpc simulate` produces,
so `quadmpc.metrics.summary` judges a logged flight exactly as an in-process one.
"""

from __future__ import annotations

import errno
import json
import math
import os
import shutil
import sqlite3
import tempfile
import time
from collections.abc import Iterable
from pathlib import Path
from typing import Any, Literal

import numpy as np

from quadmpc.flight_record import FlightRecord
from quadmpc.telemetry import (
    AXIS_COMPONENTS,
    POSITION_COMPONENTS,
    ROTOR_COMPONENTS,
    SCHEMA_VERSION,
    STATE_COMPONENTS,
    TOPIC_LIST,
    TOPICS,
    Topic,
)

LOG_FORMAT_VERSION = 1
APPLICATION_ID = 0x514D5043
"""``PRAGMA application_id`` of a flight log: "QMPC" in ASCII, bytes 68-71 of the SQLite header."""
SQLITE_MAGIC = b"SQLite format 3\x00"
"""The first 16 bytes of every SQLite database file."""
ENVELOPE_COLUMNS: tuple[tuple[str, str], ...] = (
    ("run", "INTEGER NOT NULL"),
    ("vehicle", "INTEGER NOT NULL"),
    ("publisher", "TEXT NOT NULL"),
    ("seq", "INTEGER NOT NULL"),
    ("sent_unix_s", "REAL"),
    ("received_unix_s", "REAL"),
)
MALFORMED_KEPT_PER_RUN = 1000

_FIXED_TABLES = """
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT);
CREATE TABLE IF NOT EXISTS logger_runs (
    run INTEGER PRIMARY KEY, started_unix_s REAL NOT NULL, stopped_unix_s REAL,
    vehicle_filter TEXT, endpoints TEXT, received INTEGER DEFAULT 0, written INTEGER DEFAULT 0,
    malformed INTEGER DEFAULT 0, gaps INTEGER DEFAULT 0, missing INTEGER DEFAULT 0, stop_reason TEXT);
CREATE TABLE IF NOT EXISTS service_events (
    id INTEGER PRIMARY KEY, run INTEGER NOT NULL, time_unix_s REAL NOT NULL,
    vehicle INTEGER NOT NULL, service TEXT NOT NULL, event TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS gaps (
    id INTEGER PRIMARY KEY, run INTEGER NOT NULL, detected_unix_s REAL NOT NULL,
    vehicle INTEGER NOT NULL, service TEXT NOT NULL, topic TEXT NOT NULL, publisher TEXT NOT NULL,
    first_missing_seq INTEGER NOT NULL, last_missing_seq INTEGER NOT NULL, missing INTEGER NOT NULL,
    cause TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS malformed (
    id INTEGER PRIMARY KEY, run INTEGER NOT NULL, received_unix_s REAL NOT NULL,
    key TEXT NOT NULL, size INTEGER NOT NULL, reason TEXT NOT NULL);
"""


class FlightLogError(ValueError):
    """The file is not a flight log this build can read or write (its one-line message says what
    it is, or why it cannot be written), or holds no flight of the vehicle asked for."""


LogKind = Literal["new", "empty", "flight log"]


def inspect_log(path: str | Path) -> LogKind:
    """What is at `path`, found without changing it: "new" (nothing there yet; its folder exists),
    "empty" (a 0-byte file, or an SQLite database with no tables and no other application's id)
    or "flight log" (a quadmpc flight log of this format).

    Raises FlightLogError for anything else: a missing folder, a folder or special file, a file
    that is not SQLite, another SQLite database ("users.db is an SQLite database that is not a
    quadmpc flight log (tables: users)"), a flight log of another format version, a damaged file.
    The file is read through its header and, if SQLite, a read-only (immutable when it has no
    -wal file) connection, so nothing is written and no -wal or -shm file is left behind.
    """
    p = Path(path)
    try:
        st = p.stat()
    except FileNotFoundError:
        folder = p.absolute().parent
        if not folder.exists():
            raise FlightLogError(f"{path}: folder {folder} does not exist") from None
        if not folder.is_dir():
            raise FlightLogError(f"{path}: {folder} is not a folder") from None
        return "new"
    except OSError as exc:
        raise FlightLogError(f"{path}: cannot look at it ({exc.strerror})") from None
    if p.is_dir():
        raise FlightLogError(f"{path} is a folder, not a flight log")
    if not p.is_file():
        raise FlightLogError(f"{path} is not a regular file, so not a flight log")
    if st.st_size == 0:
        return "empty"
    try:
        with open(p, "rb") as handle:
            header = handle.read(100)
    except OSError as exc:
        raise FlightLogError(f"{path}: cannot read it ({exc.strerror})") from None
    if len(header) < 100 or not header.startswith(SQLITE_MAGIC):
        raise FlightLogError(f"{path} is not an SQLite database, so not a flight log")
    application_id = int.from_bytes(header[68:72], "big")
    tables, meta = _sqlite_contents(p, path)
    ours = application_id == APPLICATION_ID or (
        application_id == 0 and "log_format_version" in meta and "logger_runs" in tables
    )
    if ours:
        version = meta.get("log_format_version")
        if version is not None and version != str(LOG_FORMAT_VERSION):
            raise FlightLogError(
                f"{path}: flight log format {version}, this build reads and writes format {LOG_FORMAT_VERSION}"
            )
        return "flight log"
    if application_id == 0 and not tables:
        return "empty"
    shown = ", ".join(tables[:8]) + (f", ... ({len(tables)} tables)" if len(tables) > 8 else "")
    owner = f"application id {application_id:#010x}, " if application_id else ""
    raise FlightLogError(
        f"{path} is an SQLite database that is not a quadmpc flight log ({owner}tables: {shown or 'none'})"
    )


def _sidecars(p: Path) -> list[Path]:
    return [Path(f"{p}{suffix}") for suffix in ("-wal", "-shm", "-journal")]


def _sqlite_contents(p: Path, shown: str | Path) -> tuple[list[str], dict[str, str]]:
    """The table names and (if it has one) the meta table of an SQLite file, read without a write.

    No -wal file, or an empty one: the database file holds it all and is opened immutable (SQLite
    then makes no -wal or -shm file, as a read-only open of a WAL database would). A -wal and a
    -shm file: a read-only open (it uses them and makes nothing). A -wal file without its -shm (a
    writer that crashed and lost it): a copy of the two in a temporary folder is read, since a
    reader would have to make the -shm."""
    wal, shm = Path(f"{p}-wal"), Path(f"{p}-shm")
    try:
        if not wal.exists() or wal.stat().st_size == 0:
            return _list_tables(p.resolve().as_uri() + "?mode=ro&immutable=1")
        if shm.exists():
            return _list_tables(p.resolve().as_uri() + "?mode=ro")
        with tempfile.TemporaryDirectory(prefix="quadmpc-inspect-") as folder:
            copy = Path(folder) / "log.db"
            shutil.copyfile(p, copy)
            shutil.copyfile(wal, Path(f"{copy}-wal"))
            return _list_tables(copy.as_uri() + "?mode=ro")
    except sqlite3.DatabaseError as exc:
        raise FlightLogError(f"{shown} is a damaged SQLite file, not a readable flight log ({exc})") from None
    except OSError as exc:
        raise FlightLogError(f"{shown}: cannot read it ({exc.strerror})") from None


def _list_tables(uri: str) -> tuple[list[str], dict[str, str]]:
    conn = sqlite3.connect(uri, uri=True, timeout=10.0)
    try:
        tables = [
            name
            for (name,) in conn.execute(
                "SELECT name FROM sqlite_master WHERE type = 'table' AND name NOT LIKE 'sqlite_%' ORDER BY name"
            )
        ]
        meta: dict[str, str] = {}
        if "meta" in tables:
            try:
                meta = {str(k): str(v) for k, v in conn.execute("SELECT key, value FROM meta")}
            except sqlite3.DatabaseError:
                meta = {}
        return tables, meta
    finally:
        conn.close()


def _why_read_only(p: Path) -> str:
    try:
        read_only = bool(os.statvfs(p).f_flag & os.ST_RDONLY)
    except OSError:
        read_only = False
    return "read-only file system" if read_only else "permission denied"


def check_writable(path: str | Path, kind: LogKind) -> None:
    """FlightLogError unless a log of `kind` (from inspect_log) at `path` can be written: the file
    itself, and its folder, where SQLite keeps the -wal and -shm files beside the log."""
    p = Path(path)
    folder = p.absolute().parent
    if not os.access(folder, os.W_OK | os.X_OK):
        why = _why_read_only(folder)
        if kind == "new":
            raise FlightLogError(f"{path}: cannot create the log: folder {folder} is read-only ({why})")
        raise FlightLogError(
            f"{path}: folder {folder} is read-only ({why}); SQLite writes the log's -wal and -shm files there"
        )
    if kind != "new" and not os.access(p, os.W_OK):
        raise FlightLogError(f"{path}: the log is read-only ({_why_read_only(p)})")


def describe_sqlite_error(path: str | Path, exc: BaseException) -> tuple[str, str]:
    """(short reason, one-line message naming `path`) of an SQLite or OS error on a log."""
    name = getattr(exc, "sqlite_errorname", "") or ""
    text = str(exc)
    try:
        free: int | None = shutil.disk_usage(Path(path).absolute().parent).free
    except OSError:
        free = None
    # SQLite says SQLITE_FULL when a write of the database or -wal file finds no space, but an I/O
    # error when it cannot allocate the -shm file (SQLITE_IOERR_SHMSIZE) or other writes fail.
    full = (
        name.startswith("SQLITE_FULL")
        or name == "SQLITE_IOERR_SHMSIZE"
        or "disk is full" in text
        or getattr(exc, "errno", None) == errno.ENOSPC
        or (name.startswith("SQLITE_IOERR") and free is not None and free < 64 * 1024)
    )
    if full:
        left = f"{free // 1024} KiB free" if free is not None else "no space left"
        return "disk full", f"{path}: disk full ({left} on its file system)"
    if name.startswith("SQLITE_READONLY") or "readonly" in text:
        return "read-only", f"{path}: the log is read-only ({text})"
    if name.startswith("SQLITE_IOERR") or "disk I/O error" in text:
        return "I/O error", f"{path}: I/O error ({text})"
    if name.startswith("SQLITE_CANTOPEN"):
        return "cannot open", f"{path}: cannot open the file ({text})"
    if name.startswith("SQLITE_BUSY") or "locked" in text:
        return "locked", f"{path}: the log is locked by another process ({text})"
    return "database error", f"{path}: {text}"


def topic_table_sql(topic: Topic) -> list[str]:
    """CREATE statements of one topic's table and its indexes."""
    cols = [f"{name} {kind}" for name, kind in ENVELOPE_COLUMNS] + [f"{n} {t}" for n, t in topic.columns()]
    statements = [
        f"CREATE TABLE IF NOT EXISTS {topic.table} (id INTEGER PRIMARY KEY, {', '.join(cols)})",
        f"CREATE INDEX IF NOT EXISTS {topic.table}_stream ON {topic.table} (vehicle, publisher, seq)",
    ]
    if "time_usec" in topic.field_names:
        statements.append(f"CREATE INDEX IF NOT EXISTS {topic.table}_time ON {topic.table} (vehicle, time_usec)")
    return statements


def add_missing_columns(conn: sqlite3.Connection, topic: Topic) -> int:
    """Columns a newer telemetry schema added to the topic, added to a log written before it
    (NULL in its earlier rows, which is what a reader sees for a value not sent); how many. A
    schema only ever adds payload fields (a removed or retyped one is a new log format)."""
    have = {row[1] for row in conn.execute(f"PRAGMA table_info({topic.table})")}
    missing = [(name, kind) for name, kind in topic.columns() if name not in have]
    for name, kind in missing:
        conn.execute(f"ALTER TABLE {topic.table} ADD COLUMN {name} {kind}")
    return len(missing)


def insert_sql(topic: Topic) -> str:
    names = [n for n, _ in ENVELOPE_COLUMNS] + [n for n, _ in topic.columns()]
    return f"INSERT INTO {topic.table} ({', '.join(names)}) VALUES ({', '.join('?' * len(names))})"


def describe_log_schema() -> str:
    """Every table's columns, as SQL (the README's reference)."""
    parts = [_FIXED_TABLES.strip()]
    for topic in TOPIC_LIST:
        parts.extend(s + ";" for s in topic_table_sql(topic)[:1])
    return "\n".join(parts)


def open_log(path: str | Path) -> sqlite3.Connection:
    """Open (creating if needed) a flight log for writing: WAL mode, every table present.

    First, changing nothing, `inspect_log` and `check_writable`: a file that is not a flight log
    (or a new or empty file) is refused unchanged, as is one that cannot be written. Then the
    schema is made in one transaction (application id, tables, meta); if that fails (a full disk),
    a file this call created is removed again. Raises FlightLogError with a one-line message.
    """
    p = Path(path)
    kind = inspect_log(p)
    check_writable(p, kind)
    before = {s for s in _sidecars(p) if s.exists()}
    conn: sqlite3.Connection | None = None
    try:
        conn = sqlite3.connect(str(p), timeout=10.0, isolation_level=None)
        conn.execute("PRAGMA journal_mode=WAL")
        # NORMAL in WAL: a commit survives a killed process; only a power cut may lose the last ones.
        conn.execute("PRAGMA synchronous=NORMAL")
        conn.execute("BEGIN IMMEDIATE")
        conn.execute(f"PRAGMA application_id = {APPLICATION_ID}")
        for statement in _FIXED_TABLES.split(";"):
            if statement.strip():
                conn.execute(statement)
        for topic in TOPIC_LIST:
            for statement in topic_table_sql(topic):
                conn.execute(statement)
        added = sum(add_missing_columns(conn, topic) for topic in TOPIC_LIST)
        conn.executemany(
            "INSERT OR IGNORE INTO meta (key, value) VALUES (?, ?)",
            [
                ("log_format_version", str(LOG_FORMAT_VERSION)),
                ("telemetry_schema_version", str(SCHEMA_VERSION)),
                ("created_unix_s", repr(time.time())),
            ],
        )
        if added:  # the tables now follow this schema (the earlier rows hold NULL in the new columns)
            conn.execute("UPDATE meta SET value = ? WHERE key = 'telemetry_schema_version'", (str(SCHEMA_VERSION),))
        conn.execute("COMMIT")
    except (sqlite3.Error, OSError) as exc:
        if conn is not None:
            conn.close()
        if kind == "new":  # the file is this call's: remove it with the -wal and -shm it made
            for leftover in [p, *_sidecars(p)]:
                if leftover not in before:
                    leftover.unlink(missing_ok=True)
        # An existing log keeps whatever -wal and -shm files SQLite left: another process may be
        # opening them, and deleting a -shm in use is how WAL databases get corrupted.
        raise FlightLogError(describe_sqlite_error(path, exc)[1]) from None
    conn.isolation_level = "DEFERRED"  # Python's implicit transactions (`with conn:`) from here on
    return conn


def last_sequences(conn: sqlite3.Connection) -> dict[tuple[int, str, str, str], int]:
    """(vehicle, service, topic, publisher) -> the highest seq already in the log (to resume gap detection)."""
    out: dict[tuple[int, str, str, str], int] = {}
    for topic in TOPIC_LIST:
        rows = conn.execute(f"SELECT vehicle, publisher, MAX(seq) FROM {topic.table} GROUP BY vehicle, publisher")
        for vehicle, publisher, seq in rows:
            out[(vehicle, topic.service, topic.name, publisher)] = seq
    return out


# ---------------------------------------------------------------- reading


def connect_read_only(path: str | Path) -> sqlite3.Connection:
    """A read-only connection; FlightLogError if the file is missing or not a flight log.

    The file is identified first (`inspect_log`), so a file that is not a flight log is refused
    before SQLite opens it and stays as it was. A log without a -wal file in a read-only folder or
    on a full disk is read immutable (a read-only open of a WAL database makes -wal and -shm files)."""
    p = Path(path)
    if not p.exists():
        raise FlightLogError(f"{path}: no such flight log")
    kind = inspect_log(p)
    if kind != "flight log":
        raise FlightLogError(f"{path} is empty, not a flight log")
    base = p.resolve().as_uri()
    try:
        conn, meta = _read_meta(f"{base}?mode=ro")
    except sqlite3.OperationalError as exc:
        wal = Path(f"{p}-wal")
        if wal.exists() and wal.stat().st_size > 0:
            raise FlightLogError(describe_sqlite_error(path, exc)[1]) from None
        # A read-only folder or a full disk: SQLite could not make the -wal and -shm files a
        # read-only WAL reader needs. With no frames in a -wal file, the database file is the log.
        try:
            conn, meta = _read_meta(f"{base}?mode=ro&immutable=1")
        except sqlite3.DatabaseError as again:
            raise FlightLogError(f"{path}: not a flight log ({again})") from None
    except sqlite3.DatabaseError as exc:
        raise FlightLogError(f"{path}: not a flight log ({exc})") from None
    if meta.get("log_format_version") != str(LOG_FORMAT_VERSION):
        conn.close()
        raise FlightLogError(
            f"{path}: flight log format {meta.get('log_format_version')!r}, this build reads {LOG_FORMAT_VERSION}"
        )
    return conn


def _read_meta(uri: str) -> tuple[sqlite3.Connection, dict[str, str]]:
    conn = sqlite3.connect(uri, uri=True, timeout=10.0)
    try:
        return conn, dict(conn.execute("SELECT key, value FROM meta").fetchall())
    except BaseException:
        conn.close()
        raise


def _vector(prefix: str, components: Iterable[str]) -> str:
    return ", ".join(f"{prefix}_{c}" for c in components)


def _floats(rows: list[tuple], n: int) -> np.ndarray:
    """Rows of REAL columns (None for NaN) as a float array."""
    if not rows:
        return np.empty((0, n))
    return np.array([[math.nan if v is None else v for v in row] for row in rows], dtype=float)


def vehicles_in_log(conn: sqlite3.Connection) -> list[int]:
    return [v for (v,) in conn.execute("SELECT DISTINCT vehicle FROM autopilot_control ORDER BY vehicle")]


def read_flight_record(db_path: str | Path, vehicle: int | None = None) -> FlightRecord:
    """The flight of `vehicle` in the log as a FlightRecord, one row per control step.

    The control steps are those of the last autopilot run (publisher) of the vehicle, in
    time order, one per `time_usec` (the HIL_STATE each step answered). Row k joins, at that
    time_usec: the true state (`sitl_truth`, the sitl's last run holding that instant), the
    reference and steady-state target, the estimate and disturbance estimate. A step whose
    truth or reference did not reach the log is left out and counted in
    ``extra["steps_without_truth"]`` / ``extra["steps_without_reference"]``.

    `solve_time_s` is the control topic's `step_time_s` (the wall time of the whole controller
    step, as `quadmpc simulate` records it). controller, scenario, clock and Ts come from the
    autopilot's last status sample; the rotor bias from the sitl's last status (0 without one).
    `wall_time_s` is the span of the control samples' send times plus one period (approximate).
    With `vehicle` None the log must hold exactly one vehicle.
    """
    conn = connect_read_only(db_path)
    try:
        return _read_flight_record(conn, db_path, vehicle)
    finally:
        conn.close()


def _read_flight_record(conn: sqlite3.Connection, db_path: str | Path, vehicle: int | None) -> FlightRecord:
    present = vehicles_in_log(conn)
    if vehicle is None:
        if not present:
            raise FlightLogError(f"{db_path}: no control steps in the log")
        if len(present) > 1:
            raise FlightLogError(f"{db_path}: vehicles {present} in the log; name one with --vehicle")
        vehicle = present[0]
    elif vehicle not in present:
        raise FlightLogError(f"{db_path}: no control steps of vehicle {vehicle} (vehicles in the log: {present})")
    (publisher,) = conn.execute(
        "SELECT publisher FROM autopilot_control WHERE vehicle = ? ORDER BY id DESC LIMIT 1", (vehicle,)
    ).fetchone()

    control = conn.execute(
        "SELECT time_usec, t_s, sent_unix_s, iterations, step_time_s, status, "
        f"{_vector('rotor_command', ROTOR_COMPONENTS)}, "
        f"{_vector('subsystem_inputs', AXIS_COMPONENTS)} FROM autopilot_control "
        "WHERE vehicle = ? AND publisher = ? ORDER BY time_usec, id",
        (vehicle, publisher),
    ).fetchall()
    seen: set[int] = set()
    steps = []
    for row in control:
        if row[0] not in seen:  # a re-sent state answered twice: keep the first answer
            seen.add(row[0])
            steps.append(row)

    def by_time(sql: str, params: tuple) -> dict[int, tuple]:
        # later rows win: the last run of a publisher holding that instant
        return {r[0]: r[1:] for r in conn.execute(sql, params)}

    truth = by_time(
        f"SELECT time_usec, {_vector('state', STATE_COMPONENTS)} FROM sitl_truth WHERE vehicle = ? ORDER BY id",
        (vehicle,),
    )
    reference = by_time(
        f"SELECT time_usec, {_vector('position', POSITION_COMPONENTS)}, yaw, "
        f"{_vector('target_state', STATE_COMPONENTS)} FROM autopilot_reference "
        "WHERE vehicle = ? AND publisher = ? ORDER BY id",
        (vehicle, publisher),
    )
    estimate = by_time(
        f"SELECT time_usec, {_vector('state', STATE_COMPONENTS)}, "
        f"{_vector('disturbance', AXIS_COMPONENTS)} FROM autopilot_estimate "
        "WHERE vehicle = ? AND publisher = ? ORDER BY id",
        (vehicle, publisher),
    )

    kept = [s for s in steps if s[0] in truth and s[0] in reference]
    without_truth = sum(1 for s in steps if s[0] not in truth)
    without_reference = sum(1 for s in steps if s[0] in truth and s[0] not in reference)
    nan16 = (None,) * 16
    est_rows = [estimate.get(s[0], nan16) for s in kept]

    status = conn.execute(
        "SELECT controller, scenario, clock, sample_time_s FROM autopilot_status "
        "WHERE vehicle = ? AND publisher = ? ORDER BY id DESC LIMIT 1",
        (vehicle, publisher),
    ).fetchone()
    t_s = np.array([s[1] for s in kept], dtype=float)
    if status is not None:
        controller, scenario, clock, sample_time_s = status
    else:
        controller, scenario, clock = "unknown", "unknown", "unknown"
        sample_time_s = float(np.median(np.diff(t_s))) if t_s.size > 1 else math.nan
    sitl_status = conn.execute(
        "SELECT rotor_bias FROM sitl_status WHERE vehicle = ? ORDER BY id DESC LIMIT 1", (vehicle,)
    ).fetchone()
    sent = [s[2] for s in kept if s[2] is not None]
    wall = (max(sent) - min(sent) + sample_time_s) if len(sent) > 1 else math.nan
    gaps = conn.execute("SELECT COUNT(*), COALESCE(SUM(missing), 0) FROM gaps WHERE vehicle = ?", (vehicle,)).fetchone()

    record = FlightRecord(
        controller=controller,
        scenario=scenario,
        clock=clock,
        sample_time_s=float(sample_time_s),
        t_s=t_s,
        state=_floats([truth[s[0]] for s in kept], 12),
        reference=_floats([reference[s[0]][:4] for s in kept], 4),
        rotor_command=_floats([s[6:10] for s in kept], 4),
        solve_time_s=np.array([s[4] for s in kept], dtype=float),
        iterations=np.array([s[3] for s in kept], dtype=float),
        status=[s[5] for s in kept],
        estimate=_floats([r[:12] for r in est_rows], 12),
        disturbance_estimate=_floats([r[12:16] for r in est_rows], 4),
        subsystem_inputs=_floats([s[10:14] for s in kept], 4),
        target_state=_floats([reference[s[0]][4:16] for s in kept], 12),
        rotor_bias=float(sitl_status[0]) if sitl_status and sitl_status[0] is not None else 0.0,
        wall_time_s=wall,
        log=str(db_path),
        extra={
            "steps_without_truth": float(without_truth),
            "steps_without_reference": float(without_reference),
            "telemetry_gaps": float(gaps[0]),
            "telemetry_missing": float(gaps[1]),
        },
    )
    record.check()
    return record


def read_prediction(db_path: str | Path, vehicle: int, time_usec: int) -> np.ndarray:
    """(N + 1, 12) the horizon predicted at `time_usec` (the last autopilot run's), empty if none."""
    conn = connect_read_only(db_path)
    try:
        row = conn.execute(
            "SELECT states_rows, states FROM autopilot_prediction WHERE vehicle = ? AND time_usec = ? "
            "ORDER BY id DESC LIMIT 1",
            (vehicle, time_usec),
        ).fetchone()
    finally:
        conn.close()
    if row is None or not row[0]:
        return np.empty((0, 12))
    return np.frombuffer(row[1], dtype="<f8").reshape(row[0], 12).copy()


def telemetry_health(db_path: str | Path, vehicle: int | None = None) -> dict[str, Any]:
    """What the log says about its own completeness: gaps by cause, malformed samples, logger runs,
    services coming and going, rows per topic (of `vehicle`, or all vehicles)."""
    conn = connect_read_only(db_path)
    try:
        where, params = ("WHERE vehicle = ?", (vehicle,)) if vehicle is not None else ("", ())
        gaps_by_cause = {
            cause: {"gaps": n, "missing": m}
            for cause, n, m in conn.execute(
                f"SELECT cause, COUNT(*), SUM(missing) FROM gaps {where} GROUP BY cause ORDER BY cause", params
            )
        }
        gap_rows = [
            dict(zip(("service", "topic", "first_missing_seq", "last_missing_seq", "missing", "cause"), r))
            for r in conn.execute(
                f"SELECT service, topic, first_missing_seq, last_missing_seq, missing, cause "
                f"FROM gaps {where} ORDER BY id",
                params,
            )
        ]
        runs = [
            dict(zip(("run", "started_unix_s", "stopped_unix_s", "received", "written", "malformed", "stop_reason"), r))
            for r in conn.execute(
                "SELECT run, started_unix_s, stopped_unix_s, received, written, malformed, "
                "stop_reason FROM logger_runs ORDER BY run"
            )
        ]
        malformed = sum(r["malformed"] or 0 for r in runs)
        events = [
            dict(zip(("time_unix_s", "vehicle", "service", "event"), r))
            for r in conn.execute(
                f"SELECT time_unix_s, vehicle, service, event FROM service_events {where} ORDER BY id", params
            )
        ]
        rows = {
            t.table: conn.execute(f"SELECT COUNT(*) FROM {t.table} {where}", params).fetchone()[0] for t in TOPIC_LIST
        }
    finally:
        conn.close()
    return {
        "gaps": sum(g["gaps"] for g in gaps_by_cause.values()),
        "missing_samples": sum(g["missing"] for g in gaps_by_cause.values()),
        "gaps_by_cause": gaps_by_cause,
        "gap_list": gap_rows[:100],
        "malformed": malformed,
        "logger_runs": runs,
        "service_events": events,
        "rows": rows,
    }


# ---------------------------------------------------------------- export


def _table_names(conn: sqlite3.Connection) -> list[str]:
    return [n for (n,) in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table' ORDER BY name")]


def export_csv(db_path: str | Path, out_dir: str | Path) -> list[Path]:
    """Every table as `<out_dir>/<table>.csv` (a matrix blob as JSON rows of numbers; NULL as empty)."""
    import csv

    conn = connect_read_only(db_path)  # before anything is made: a file that is no log gets no folder
    out = Path(out_dir)
    written = []
    try:
        out.mkdir(parents=True, exist_ok=True)
        for table in _table_names(conn):
            cursor = conn.execute(f"SELECT * FROM {table}")
            names = [d[0] for d in cursor.description]
            widths = _matrix_widths(table)
            path = out / f"{table}.csv"
            with open(path, "w", newline="") as handle:
                writer = csv.writer(handle)
                writer.writerow(names)
                for row in cursor:
                    writer.writerow([_csv_cell(v, widths.get(n)) for n, v in zip(names, row)])
            written.append(path)
    finally:
        conn.close()
    return written


def _matrix_widths(table: str) -> dict[str, int]:
    for topic in TOPICS.values():
        if topic.table == table:
            return {f.name: f.row_width for f in topic.fields if f.kind == "matrix"}
    return {}


def _csv_cell(value: Any, width: int | None) -> Any:
    if isinstance(value, bytes):
        values = np.frombuffer(value, dtype="<f8")
        rows = values.reshape(-1, width) if width else values.reshape(1, -1)
        return json.dumps(rows.tolist())
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)  # shortest text that reads back as the same double
    return value


def export_parquet(db_path: str | Path, out_dir: str | Path) -> list[Path]:
    """Every table as `<out_dir>/<table>.parquet` (matrix blobs as binary). Needs pyarrow."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    conn = connect_read_only(db_path)  # before anything is made: a file that is no log gets no folder
    out = Path(out_dir)
    written = []
    try:
        out.mkdir(parents=True, exist_ok=True)
        for table in _table_names(conn):
            cursor = conn.execute(f"SELECT * FROM {table}")
            names = [d[0] for d in cursor.description]
            columns = list(zip(*cursor.fetchall())) or [()] * len(names)
            arrow = pa.table({n: pa.array(list(c)) for n, c in zip(names, columns)})
            path = out / f"{table}.parquet"
            pq.write_table(arrow, path)
            written.append(path)
    finally:
        conn.close()
    return written
