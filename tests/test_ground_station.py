"""The ground station end to end with real processes: Zenoh sessions on loopback, SQLite files.

The telemetry comes from tests/telemetry_source.py (real TelemetryPublisher processes flying a
closed-form synthetic flight), so every logged number has an independent answer.
"""

from __future__ import annotations

import csv
import json
import math
import os
import signal
import socket
import sqlite3
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from ground_station.flight_log import (
    FlightLogError,
    describe_log_schema,
    open_log,
    read_flight_record,
    read_prediction,
    telemetry_health,
)
from quadmpc.metrics import summary
from quadmpc.telemetry import SCHEMA_VERSION, TOPIC_LIST, TOPICS

ROOT = Path(__file__).resolve().parent.parent
TESTS = Path(__file__).resolve().parent
FLEET_ONLY = {"sitl_world", "sitl_event"}
"""The tables only a fleet's world fills (its vehicles' positions, near misses): empty for one vehicle."""
sys.path.insert(0, str(TESTS))
from telemetry_source import synthetic_record, truth_state  # noqa: E402

ENV = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
NOT_COMPARED = {"real_time_factor", "log"}


def free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


class Process:
    """A child process whose stderr is collected line by line (so a pipe never fills)."""

    def __init__(self, args: list[str], ready: str | None = None, env: dict[str, str] | None = None) -> None:
        self.proc = subprocess.Popen(
            args,
            stdout=subprocess.PIPE,
            stderr=subprocess.PIPE,
            text=True,
            env=ENV if env is None else env,
            cwd=str(ROOT),
        )
        self.lines: list[str] = []
        self.stdout = ""
        self._ready = threading.Event()
        self._pattern = ready
        self._err = threading.Thread(target=self._read_err, daemon=True)
        self._err.start()
        self._out = threading.Thread(target=self._read_out, daemon=True)
        self._out.start()

    def _read_err(self) -> None:
        for line in self.proc.stderr:
            self.lines.append(line)
            if self._pattern and self._pattern in line:
                self._ready.set()

    def _read_out(self) -> None:
        self.stdout = self.proc.stdout.read()

    def wait_ready(self, timeout_s: float = 30.0) -> None:
        if not self._ready.wait(timeout_s):
            self.proc.kill()
            raise AssertionError(f"not ready: {' '.join(self.proc.args)}\n{''.join(self.lines)}")

    def wait_text(self, text: str, timeout_s: float = 30.0) -> None:
        """Until `text` is in what the process has written on stderr (a bound for a loaded machine)."""
        deadline = time.monotonic() + timeout_s
        while text not in self.text:
            if self.proc.poll() is not None:
                self._err.join(5)  # all it wrote is read
                if text in self.text:
                    return
            if time.monotonic() > deadline or self.proc.poll() is not None:
                self.proc.kill()
                raise AssertionError(f"no {text!r} from {' '.join(self.proc.args)}\n{self.text}")
            time.sleep(0.05)

    def wait(self, timeout_s: float = 60.0) -> int:
        try:
            code = self.proc.wait(timeout_s)
        except subprocess.TimeoutExpired:
            self.proc.kill()
            raise
        self._err.join(5)
        self._out.join(5)
        return code

    def signal(self, signum: int) -> None:
        self.proc.send_signal(signum)

    @property
    def text(self) -> str:
        return "".join(self.lines)


def ground_station(log: Path, *args: str) -> Process:
    gs = Process([sys.executable, "-m", "ground_station", "--log", str(log), *args], ready="ground-station: logging")
    gs.wait_ready()
    return gs


def source(*args: str) -> Process:
    return Process([sys.executable, str(TESTS / "telemetry_source.py"), *args])


def flight(
    tmp_path: Path, name: str, source_args: list[str], gs_args: list[str] | None = None, endpoint: str | None = None
) -> tuple[Path, dict, dict]:
    """One synthetic flight logged peer to peer; returns the log, the publishers' counters and the GS's."""
    endpoint = endpoint or free_endpoint()
    log = tmp_path / f"{name}.db"
    counters = tmp_path / f"{name}-counters.json"
    gs = ground_station(log, "--until-services-leave", "--json", *(gs_args or ["--zenoh-listen", endpoint]))
    src = source("--connect", endpoint, "--counters", str(counters), *source_args)
    assert src.wait() == 0, src.text
    assert gs.wait() == 0, gs.text
    return log, json.loads(counters.read_text()), json.loads(gs.stdout.strip().splitlines()[-1])


def assert_same_metrics(got: dict, want: dict, tol: float = 1e-9) -> None:
    for key, value in want.items():
        if key in NOT_COMPARED:
            continue
        if isinstance(value, dict):
            assert_same_metrics(got[key], value, tol)
        elif isinstance(value, float):
            assert math.isclose(got[key], value, rel_tol=tol, abs_tol=tol) or (
                math.isnan(got[key]) and math.isnan(value)
            ), (key, got[key], value)
        else:
            assert got[key] == value, (key, got[key], value)


def published(counters: dict) -> int:
    return sum(sum(c["sent"].values()) for c in counters.values())


def test_log_has_one_typed_table_per_topic_in_wal_mode(tmp_path):
    conn = open_log(tmp_path / "schema.db")
    try:
        assert conn.execute("PRAGMA journal_mode").fetchone()[0] == "wal"
        for topic in TOPIC_LIST:
            info = {row[1]: row[2] for row in conn.execute(f"PRAGMA table_info({topic.table})")}
            for name, kind in topic.columns():
                assert info[name] == kind, (topic.table, name)
            assert info["seq"] == "INTEGER" and info["publisher"] == "TEXT"
        prediction = {row[1]: row[2] for row in conn.execute("PRAGMA table_info(autopilot_prediction)")}
        assert prediction["states_rows"] == "INTEGER" and prediction["states"] == "BLOB"
        truth = {row[1]: row[2] for row in conn.execute("PRAGMA table_info(sitl_truth)")}
        assert truth["state_p_z"] == "REAL" and truth["rotor_applied_4"] == "REAL" and truth["time_usec"] == "INTEGER"
    finally:
        conn.close()
    assert "CREATE TABLE IF NOT EXISTS sitl_truth" in describe_log_schema()


def test_not_a_flight_log_is_a_clear_error(tmp_path):
    bad = tmp_path / "bad.db"
    bad.write_bytes(b"this is not sqlite" * 100)
    with pytest.raises(FlightLogError, match="not a flight log"):
        read_flight_record(bad)
    with pytest.raises(FlightLogError, match="no such flight log"):
        read_flight_record(tmp_path / "missing.db")
    empty = tmp_path / "empty.db"
    open_log(empty).close()
    with pytest.raises(FlightLogError, match="no control steps"):
        read_flight_record(empty)
    code = subprocess.run(
        [sys.executable, "-m", "quadmpc", "report", str(bad)], env=ENV, capture_output=True, text=True
    )
    assert code.returncode == 2 and "not a flight log" in code.stderr


@pytest.mark.slow
def test_whole_flight_logged_without_loss_and_report_matches_the_flight(tmp_path):
    steps = 60
    log, counters, gs = flight(tmp_path, "whole", ["--steps", str(steps)])
    assert gs["received"] == gs["written"] == published(counters) == steps * (10 + 5) + 1
    assert gs["gaps"] == 0 and gs["malformed"] == 0 and gs["stop_reason"] == "services left"

    record = read_flight_record(log)
    want = synthetic_record(steps, 0.2)
    np.testing.assert_array_equal(record.state, want.state)
    np.testing.assert_array_equal(record.reference, want.reference)
    np.testing.assert_array_equal(record.rotor_command, want.rotor_command)
    assert record.status == want.status and record.rotor_bias == -0.1
    np.testing.assert_array_equal(read_prediction(log, 1, 400000), np.tile(truth_state(400000 * 1e-6), (41, 1)))

    report = subprocess.run(
        [sys.executable, "-m", "quadmpc", "report", str(log), "--json"],
        env=ENV,
        capture_output=True,
        text=True,
        check=True,
    )
    got = json.loads(report.stdout.strip().splitlines()[-1])
    assert_same_metrics(got, summary(want))
    assert got["telemetry"]["gaps"] == 0 and got["telemetry"]["malformed"] == 0
    assert got["fallbacks_by_law"] == {
        "soft": sum(s == "soft" for s in want.status),
        "lqr": sum(s == "lqr" for s in want.status),
    }
    # The status' last counts, as the source published them at its last step.
    assert got["feedback_answers"] == steps - 1 and got["feedback_mismatches"] == (steps - 1) // 7
    assert [e["event"] for e in got["telemetry"]["service_events"]].count("up") == 2
    assert [e["event"] for e in got["telemetry"]["service_events"]].count("down") == 2
    text = subprocess.run(
        [sys.executable, "-m", "quadmpc", "report", str(log)], env=ENV, capture_output=True, text=True, check=True
    ).stdout
    assert "telemetry: 0 gaps" in text and "RMS error" in text
    law = f"feedback law (real time only): {steps - 1} of {steps} control instants answered before their step, 8 off"
    assert law in text


@pytest.mark.slow
def test_a_log_of_the_previous_schema_is_appended_to_with_the_new_columns(tmp_path):
    """A log written before the status carried the feedback law's counts (telemetry schema 4): a
    ground station of this build adds the two columns and goes on appending; the old rows read
    NULL there, and the report reads the new flight's counts."""
    log = tmp_path / "old.db"
    open_log(log).close()
    conn = sqlite3.connect(log)
    conn.execute("ALTER TABLE autopilot_status DROP COLUMN feedback_answers")
    conn.execute("ALTER TABLE autopilot_status DROP COLUMN feedback_mismatches")
    conn.execute(
        "INSERT INTO autopilot_status (run, vehicle, publisher, seq, sent_unix_s, received_unix_s, mode)"
        " VALUES (0, 1, 'schema4', 0, 1.0, 1.0, 'hold')"
    )
    conn.execute("UPDATE meta SET value = '4' WHERE key = 'telemetry_schema_version'")
    conn.commit()
    conn.close()

    steps = 20
    again, _, gs = flight(tmp_path, "old", ["--steps", str(steps)])
    assert again == log and gs["received"] == gs["written"] and gs["malformed"] == 0
    conn = sqlite3.connect(log)
    old = conn.execute("SELECT feedback_answers, feedback_mismatches FROM autopilot_status WHERE publisher = 'schema4'")
    assert old.fetchall() == [(None, None)]
    (last,) = conn.execute("SELECT MAX(feedback_answers) FROM autopilot_status WHERE publisher != 'schema4'").fetchone()
    (version,) = conn.execute("SELECT value FROM meta WHERE key = 'telemetry_schema_version'").fetchone()
    conn.close()
    assert last == steps - 1 and version == str(SCHEMA_VERSION)
    report = subprocess.run(
        [sys.executable, "-m", "quadmpc", "report", str(log), "--json"], env=ENV, capture_output=True, text=True
    )
    assert report.returncode == 0, report.stderr
    got = json.loads(report.stdout.strip().splitlines()[-1])
    assert got["feedback_answers"] == steps - 1 and got["feedback_mismatches"] == (steps - 1) // 7


@pytest.mark.slow
def test_lost_and_malformed_samples_are_counted(tmp_path):
    log, counters, gs = flight(tmp_path, "lossy", ["--steps", "20", "--skip", "7", "--skip", "8", "--malformed", "5"])
    assert gs["malformed"] == 5 and gs["gaps"] == 1 and gs["missing"] == 2
    conn = sqlite3.connect(log)
    gaps = conn.execute(
        "SELECT service, topic, first_missing_seq, last_missing_seq, missing, cause FROM gaps"
    ).fetchall()
    reasons = [r for (r,) in conn.execute("SELECT reason FROM malformed")]
    conn.close()
    assert gaps == [("autopilot", "control", 7, 8, 2, "lost")]
    assert len(reasons) == 5 and all("magic" in r or "shorter" in r for r in reasons)
    record = read_flight_record(log)
    assert record.n_steps == 18  # the two steps without a control sample are not in the record
    health = telemetry_health(log)
    assert health["gaps_by_cause"] == {"lost": {"gaps": 1, "missing": 2}} and health["malformed"] == 5


@pytest.mark.slow
@pytest.mark.parametrize("signum", [signal.SIGTERM, signal.SIGINT])
def test_signal_stops_without_losing_what_was_received(tmp_path, signum):
    endpoint = free_endpoint()
    log = tmp_path / "signal.db"
    counters = tmp_path / "counters.json"
    gs = ground_station(log, "--zenoh-listen", endpoint, "--json")
    src = source("--connect", endpoint, "--steps", "400", "--counters", str(counters))
    assert src.wait() == 0, src.text
    gs.signal(signum)  # at once: the writer may still hold a queue
    assert gs.wait() == 0, gs.text
    stats = json.loads(gs.stdout.strip().splitlines()[-1])
    assert stats["stop_reason"] == signal.Signals(signum).name
    assert stats["received"] == stats["written"]
    conn = sqlite3.connect(log)
    rows = sum(conn.execute(f"SELECT COUNT(*) FROM {t.table}").fetchone()[0] for t in TOPIC_LIST)
    run = conn.execute("SELECT written, stopped_unix_s, stop_reason FROM logger_runs").fetchall()
    conn.close()
    assert rows == stats["written"]
    assert run[0][0] == rows and run[0][1] is not None and run[0][2] == signal.Signals(signum).name
    # every sample the publishers sent either arrived or shows as a gap; none vanished
    assert rows + stats["missing"] == published(json.loads(counters.read_text()))


def wait_until(what: str, condition, bound_s: float = 60.0) -> None:
    """Wait for a condition; the bound is far above what any of these take (a loaded 2-core machine)."""
    deadline = time.monotonic() + bound_s
    while not condition():
        assert time.monotonic() < deadline, f"no {what} within {bound_s} s"
        time.sleep(0.05)


def count_rows(log: Path, sql: str) -> int:
    try:
        conn = sqlite3.connect(log)
        try:
            return conn.execute(sql).fetchone()[0]
        finally:
            conn.close()
    except sqlite3.OperationalError:  # the file or the table not there yet
        return 0


@pytest.mark.slow
def test_killed_and_restarted_mid_flight(tmp_path):
    """Kill -9 mid-flight, a new ground station on the same file. Each step waits for what it needs
    (rows in the log, the source stopped at its gate, the new station connected), not for a time:
    the source (tests/gated_source.py) stops between two samples while the new one starts, and 20
    of its samples go out while no ground station runs."""
    endpoint = free_endpoint()
    log = tmp_path / "restart.db"
    counters = tmp_path / "counters.json"
    gate = tmp_path / "gate"
    paused = tmp_path / "gate.paused"
    first = ground_station(log, "--zenoh-listen", endpoint)
    src = Process(
        [
            sys.executable,
            str(TESTS / "gated_source.py"),
            str(gate),
            "--connect",
            endpoint,
            "--steps",
            "50",
            "--speed",
            "2.5",
            "--counters",
            str(counters),
        ]
    )
    wait_until("truth rows", lambda: count_rows(log, "SELECT COUNT(*) FROM sitl_truth") > 10)
    gate.write_text("0")  # stop at the next sample
    wait_until("the source at its gate", paused.exists)
    first.proc.kill()  # no chance to flush: what was committed must survive
    first.wait()
    conn = sqlite3.connect(log)
    before = conn.execute("SELECT seq FROM sitl_truth ORDER BY id").fetchall()
    before_rows = {t.table: conn.execute(f"SELECT * FROM {t.table}").fetchall() for t in TOPIC_LIST}
    conn.close()
    assert len(before) > 10 and [s for (s,) in before] == list(range(len(before)))
    gate.write_text("20")  # 20 samples into the void, then stop again
    wait_until("20 samples published", lambda: gate.read_text().strip() == "0" and paused.exists())
    second = ground_station(log, "--zenoh-listen", endpoint, "--until-services-leave")
    # On once the source has rejoined the new station (the station logs the services coming up).
    wait_until(
        "the services up again", lambda: count_rows(log, "SELECT COUNT(*) FROM service_events WHERE run = 2") >= 2
    )
    gate.unlink()
    assert src.wait() == 0, src.text
    assert second.wait() == 0, second.text

    conn = sqlite3.connect(log)
    for table, rows in before_rows.items():  # intact, and still first
        assert conn.execute(f"SELECT * FROM {table} ORDER BY id LIMIT ?", (len(rows),)).fetchall() == rows
    runs = conn.execute("SELECT run, stopped_unix_s FROM logger_runs ORDER BY run").fetchall()
    assert len(runs) == 2 and runs[0][1] is None and runs[1][1] is not None
    seqs = [s for (s,) in conn.execute("SELECT seq FROM sitl_truth WHERE run = 2 ORDER BY id")]
    gap = conn.execute(
        "SELECT first_missing_seq, last_missing_seq, missing, cause FROM gaps "
        "WHERE service = 'sitl' AND topic = 'truth'"
    ).fetchall()
    total = sum(conn.execute(f"SELECT COUNT(*) FROM {t.table}").fetchone()[0] for t in TOPIC_LIST)
    missing = conn.execute("SELECT COALESCE(SUM(missing), 0) FROM gaps").fetchone()[0]
    conn.close()
    assert seqs and seqs == list(range(seqs[0], seqs[0] + len(seqs)))
    assert gap == [(len(before), seqs[0] - 1, seqs[0] - len(before), "logger down")]
    assert seqs[0] - len(before) >= 20  # at least the 20 sent while no ground station ran
    assert total + missing == published(json.loads(counters.read_text()))
    report = json.loads(
        subprocess.run(
            [sys.executable, "-m", "quadmpc", "report", str(log), "--json"],
            env=ENV,
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    )
    assert report["telemetry"]["gaps_by_cause"]["logger down"]["missing"] == missing
    assert report["telemetry"]["logger_killed"] == 1


@pytest.mark.slow
def test_router_in_client_mode_gives_the_same_log_as_peer_to_peer(tmp_path):
    peer_log, _, _ = flight(tmp_path, "peer", ["--steps", "20"])
    router_endpoint = free_endpoint()
    router = Process([sys.executable, str(TESTS / "zenoh_router.py"), router_endpoint], ready="router ready")
    router.wait_ready()
    try:
        client_log, _, gs = flight(
            tmp_path,
            "client",
            ["--steps", "20", "--mode", "client"],
            gs_args=["--zenoh-mode", "client", "--zenoh-connect", router_endpoint],
            endpoint=router_endpoint,
        )
    finally:
        router.signal(signal.SIGTERM)
        assert router.wait() == 0
    assert gs["gaps"] == 0
    payload = {t.table: ", ".join(["vehicle", "seq"] + [n for n, _ in t.columns()]) for t in TOPIC_LIST}
    a, b = sqlite3.connect(peer_log), sqlite3.connect(client_log)
    try:
        for table, cols in payload.items():
            rows_a = a.execute(f"SELECT {cols} FROM {table} ORDER BY seq").fetchall()
            rows_b = b.execute(f"SELECT {cols} FROM {table} ORDER BY seq").fetchall()
            assert rows_a == rows_b and (rows_a or table in FLEET_ONLY), table
    finally:
        a.close()
        b.close()


def test_client_without_router_waits_for_it(tmp_path):
    """In client mode the ground station does not fail at start when the router is not up yet."""
    router_endpoint = free_endpoint()
    log = tmp_path / "wait.db"
    gs = Process(
        [
            sys.executable,
            "-m",
            "ground_station",
            "--log",
            str(log),
            "--zenoh-mode",
            "client",
            "--zenoh-connect",
            router_endpoint,
        ],
        ready="waiting for a Zenoh router",
    )
    gs.wait_ready()  # it says it waits, and waits: still running, not logging
    assert gs.proc.poll() is None and "ground-station: logging" not in gs.text
    router = Process([sys.executable, str(TESTS / "zenoh_router.py"), router_endpoint], ready="router ready")
    try:
        router.wait_ready()
        gs.wait_text("ground-station: logging")
    finally:
        gs.signal(signal.SIGTERM)
        gs.wait()
        router.signal(signal.SIGTERM)
        router.wait()


def test_sigterm_while_waiting_for_the_router_exits_cleanly(tmp_path):
    gs = Process(
        [
            sys.executable,
            "-m",
            "ground_station",
            "--log",
            str(tmp_path / "never.db"),
            "--zenoh-mode",
            "client",
            "--zenoh-connect",
            free_endpoint(),
        ],
        ready="waiting for a Zenoh router",
    )
    gs.wait_ready()
    gs.signal(signal.SIGTERM)
    assert gs.wait(10) == 0
    assert "SIGTERM before the Zenoh router was reached" in gs.text


@pytest.mark.slow
def test_vehicle_filter_and_several_vehicles(tmp_path):
    endpoint = free_endpoint()
    log = tmp_path / "fleet.db"
    gs = ground_station(log, "--zenoh-listen", endpoint, "--vehicle", "2", "--json")
    one = source("--connect", endpoint, "--vehicle", "1", "--steps", "5", "--wait-subscriber", "0")
    two = source("--connect", endpoint, "--vehicle", "2", "--steps", "5")
    assert one.wait() == 0 and two.wait() == 0
    gs.signal(signal.SIGTERM)
    assert gs.wait() == 0
    conn = sqlite3.connect(log)
    vehicles = {v for (v,) in conn.execute("SELECT DISTINCT vehicle FROM sitl_truth")}
    conn.close()
    assert vehicles == {2}
    assert read_flight_record(log, vehicle=2).n_steps == 5
    with pytest.raises(FlightLogError, match="no control steps of vehicle 1"):
        read_flight_record(log, vehicle=1)


@pytest.mark.slow
def test_export_csv_reads_back_the_same_numbers_and_plot_writes_figures(tmp_path):
    log, _, _ = flight(tmp_path, "export", ["--steps", "8"])
    out = tmp_path / "csv"
    done = subprocess.run(
        [sys.executable, "-m", "quadmpc", "ground-station", "export", str(log), "--format", "csv", "--out", str(out)],
        env=ENV,
        capture_output=True,
        text=True,
    )
    assert done.returncode == 0, done.stderr
    with open(out / "sitl_truth.csv", newline="") as handle:
        rows = list(csv.DictReader(handle))
    conn = sqlite3.connect(log)
    db = conn.execute("SELECT seq, state_p_x, time_usec FROM sitl_truth ORDER BY id").fetchall()
    conn.close()
    assert [(int(r["seq"]), float(r["state_p_x"]), int(r["time_usec"])) for r in rows] == db
    with open(out / "autopilot_prediction.csv", newline="") as handle:
        first = next(csv.DictReader(handle))
    np.testing.assert_array_equal(np.array(json.loads(first["states"])), np.tile(truth_state(0.0), (41, 1)))

    parquet = subprocess.run(
        [
            sys.executable,
            "-m",
            "quadmpc",
            "ground-station",
            "export",
            str(log),
            "--format",
            "parquet",
            "--out",
            str(tmp_path / "pq"),
        ],
        env=ENV,
        capture_output=True,
        text=True,
    )
    try:
        import pyarrow.parquet as pq
    except ImportError:
        assert parquet.returncode == 2 and "needs pyarrow" in parquet.stderr
    else:
        assert parquet.returncode == 0, parquet.stderr
        assert pq.read_table(tmp_path / "pq" / "sitl_truth.parquet").column("seq").to_pylist() == [r[0] for r in db]

    figures = subprocess.run(
        [sys.executable, "-m", "quadmpc", "plot", str(log), "--out", str(tmp_path / "fig")],
        env=ENV,
        capture_output=True,
        text=True,
    )
    assert figures.returncode == 0, figures.stderr
    pngs = [Path(p) for p in figures.stdout.split()]
    assert pngs and all(p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" for p in pngs)


def test_topics_cover_the_architecture_key_space():
    for service, topic in [
        ("sitl", "truth"),
        ("autopilot", "control"),
        ("autopilot", "estimate"),
        ("autopilot", "prediction"),
        ("autopilot", "status"),
        ("autopilot", "reference"),
    ]:
        assert (service, topic) in TOPICS


# ---------------------------------------------------------------- with `quadmpc fly` (the real services)


def fly_available() -> bool:
    import importlib.util

    return all(
        importlib.util.find_spec(m) is not None for m in ("quadmpc.launch.fly", "sitl.service", "autopilot.service")
    )


needs_fly = pytest.mark.skipif(not fly_available(), reason="quadmpc fly and the services are not built yet")


def fly(tmp_path: Path, name: str, *args: str) -> dict:
    work = tmp_path / name
    done = subprocess.run(
        [sys.executable, "-m", "quadmpc", "fly", "--work-dir", str(work), "--quiet", "--json", *args],
        env=ENV,
        capture_output=True,
        text=True,
        timeout=300,
        cwd=str(ROOT),
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def stream_completeness(log: Path) -> list[tuple[str, int, int]]:
    """(table, rows, max seq + 1) per publisher stream: equal when nothing was lost, tail included."""
    conn = sqlite3.connect(log)
    try:
        return [
            (t.table, n, top + 1)
            for t in TOPIC_LIST
            for n, top in conn.execute(f"SELECT COUNT(*), MAX(seq) FROM {t.table} GROUP BY vehicle, publisher")
        ]
    finally:
        conn.close()


def payload_rows(log: Path) -> dict[str, list[tuple]]:
    conn = sqlite3.connect(log)
    try:
        return {
            t.table: conn.execute(
                f"SELECT {', '.join(['vehicle', 'publisher', 'seq'] + [n for n, _ in t.columns()])} "
                f"FROM {t.table} ORDER BY vehicle, publisher, seq"
            ).fetchall()
            for t in TOPIC_LIST
        }
    finally:
        conn.close()


@needs_fly
@pytest.mark.slow
def test_fly_logs_the_whole_flight_and_a_router_client_logs_the_same(tmp_path):
    """One flight, two ground stations: fly's own (peer to peer) and one in client mode behind a router."""
    router_endpoint = free_endpoint()
    router = Process([sys.executable, str(TESTS / "zenoh_router.py"), router_endpoint], ready="router ready")
    router.wait_ready()
    client_log = tmp_path / "client.db"
    client = ground_station(client_log, "--zenoh-mode", "client", "--zenoh-connect", router_endpoint, "--json")
    try:
        log = tmp_path / "flight.db"
        flown = fly(
            tmp_path,
            "fly",
            "--scenario",
            "step",
            "--duration",
            "6",
            "--log",
            str(log),
            "--zenoh-connect",
            router_endpoint,
        )
        client.signal(signal.SIGTERM)
        assert client.wait() == 0, client.text
    finally:
        router.signal(signal.SIGTERM)
        router.wait()

    completeness = stream_completeness(log)
    assert completeness and all(rows == top for _, rows, top in completeness), completeness
    health = telemetry_health(log)
    assert health["gaps"] == 0 and health["malformed"] == 0
    assert health["rows"]["autopilot_control"] == flown["steps"]
    report = json.loads(
        subprocess.run(
            [sys.executable, "-m", "quadmpc", "report", str(log), "--json"],
            env=ENV,
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    )
    shared = {k: v for k, v in flown.items() if k in report}
    assert set(shared) >= {"rms_error_m", "final_error_m", "solve_ms", "fallbacks", "max_abs_roll_rad", "min_rotor"}
    assert_same_metrics(report, shared)

    assert payload_rows(client_log) == payload_rows(log)  # through the router: the same samples, bit for bit


def slow_subscriber(endpoint: str) -> Process:
    """A subscriber that takes 50 ms per sample (it cannot keep up), counting what it got by seq."""
    script = (
        "import json, os, signal, sys, threading, time, zenoh\n"
        "from quadmpc.config import ZenohSettings\n"
        "from quadmpc.telemetry import decode_sample, zenoh_config\n"
        "stop = threading.Event(); signal.signal(signal.SIGTERM, lambda *a: stop.set())\n"
        "got = {}\n"
        "def slow(sample):\n"
        "    s = decode_sample(str(sample.key_expr), sample.payload.to_bytes())\n"
        "    got.setdefault((s.topic.table, s.publisher_id), []).append(s.seq)\n"
        "    time.sleep(0.05)\n"
        f"with zenoh.open(zenoh_config(ZenohSettings(listen=({endpoint!r},)))) as session:\n"
        "    session.declare_subscriber('quadmpc/**', slow)\n"
        "    print('slow subscriber ready', file=sys.stderr, flush=True)\n"
        "    stop.wait()\n"
        "    print(json.dumps({'received': sum(len(v) for v in got.values())}), flush=True)\n"
        # closing would first run the callback on the 256 samples queued behind it (13 s)
        "    os._exit(0)\n"
    )
    process = Process([sys.executable, "-c", script], ready="slow subscriber ready")
    process.wait_ready()
    return process


def deadline_misses(log: Path) -> int:
    conn = sqlite3.connect(log)
    try:
        return conn.execute("SELECT COALESCE(SUM(deadline_missed), 0) FROM autopilot_control").fetchone()[0]
    finally:
        conn.close()


@needs_fly
@pytest.mark.slow
def test_slow_subscriber_does_not_slow_the_control_loop(tmp_path):
    common = ["--scenario", "step", "--duration", "6", "--clock", "realtime", "--speed", "3"]
    baseline_log = tmp_path / "baseline.db"
    baseline = fly(tmp_path, "baseline", *common, "--log", str(baseline_log))
    endpoint = free_endpoint()
    slow = slow_subscriber(endpoint)
    log = tmp_path / "slow.db"
    try:
        flown = fly(tmp_path, "slow", *common, "--log", str(log), "--zenoh-connect", endpoint)
    finally:
        slow.signal(signal.SIGTERM)
        assert slow.wait() == 0, slow.text
    seen_by_slow = json.loads(slow.stdout.strip().splitlines()[-1])["received"]
    logged = sum(rows for _, rows, _ in stream_completeness(log))
    # The slow subscriber fell behind; the healthy ground station lost nothing; the autopilot's
    # publisher never waited on it (no sample dropped on its side, every step published). The
    # deadline statistics are printed, not asserted (no timing asserts: this machine is shared);
    # quadmpc/launch/bench/bench_ingest.py measures the publishing cost per step.
    assert seen_by_slow < logged
    assert all(rows == top for _, rows, top in stream_completeness(log))
    print(
        f"deadline misses: {deadline_misses(baseline_log)} of {baseline['steps']} steps without the slow "
        f"subscriber, {deadline_misses(log)} of {flown['steps']} with it"
    )
    conn = sqlite3.connect(log)
    drops = conn.execute("SELECT telemetry_drops FROM autopilot_status ORDER BY id DESC LIMIT 1").fetchone()[0]
    conn.close()
    assert drops == 0  # nothing was dropped on the autopilot's side: its sender never blocked it


@needs_fly
@pytest.mark.slow
def test_fly_ground_station_killed_and_restarted_mid_flight(tmp_path):
    """`quadmpc fly` in real time with an outside ground station killed mid-flight and a new one
    started on the same file. The flight is longer than the test (600 s of simulated time) and is
    ended by Ctrl-C once the new station has logged control steps of its own, so nothing depends on
    how long a start takes."""
    endpoint = free_endpoint()
    log = tmp_path / "restart.db"
    first = ground_station(log, "--zenoh-listen", endpoint)
    flight_proc = Process(
        [
            sys.executable,
            "-m",
            "quadmpc",
            "fly",
            "--work-dir",
            str(tmp_path / "fly"),
            "--quiet",
            "--json",
            "--scenario",
            "hover",
            "--duration",
            "600",
            "--clock",
            "realtime",
            "--speed",
            "2",
            "--no-ground-station",
            "--zenoh-connect",
            endpoint,
        ]
    )
    steps = "SELECT COUNT(*) FROM autopilot_control"
    wait_until("the autopilot's first steps in the log", lambda: count_rows(log, steps) >= 3)
    first.proc.kill()
    first.wait()
    before = payload_rows(log)
    second = ground_station(log, "--zenoh-listen", endpoint, "--until-services-leave")
    wait_until("new steps", lambda: count_rows(log, "SELECT COUNT(*) FROM autopilot_control WHERE run = 2") >= 3)
    flight_proc.signal(signal.SIGINT)
    assert flight_proc.wait(120) == 130, flight_proc.text
    assert second.wait(30) == 0, second.text

    after = payload_rows(log)
    for table, rows in before.items():
        assert after[table][: len(rows)] == rows  # everything before the kill intact
    assert len(after["autopilot_control"]) > len(before["autopilot_control"])  # new data appended
    health = telemetry_health(log)
    assert set(health["gaps_by_cause"]) == {"logger down"}
    assert [r["stopped_unix_s"] is None for r in health["logger_runs"]] == [True, False]
    # rows plus the reported gap account for every sample of every stream
    for table, rows, top in stream_completeness(log):
        missing = sum(g["missing"] for g in health["gap_list"] if f"{g['service']}_{g['topic']}" == table)
        assert rows + missing == top, table
    report = json.loads(
        subprocess.run(
            [sys.executable, "-m", "quadmpc", "report", str(log), "--json"],
            env=ENV,
            capture_output=True,
            text=True,
            check=True,
        ).stdout
    )
    assert report["telemetry"]["gaps"] >= 1 and report["telemetry"]["logger_killed"] == 1
