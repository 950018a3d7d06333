"""A viewer that subscribes to everything and never reads slows nothing: a real-time flight with
`--foxglove` and such a client (a raw socket with a 4 KiB receive buffer, `ground_station.
viewer_probe --no-read`). The flight log is complete (every state and control step the parts
counted, no gap, nothing lost) and the autopilot met every control deadline (no deadline miss, no
budget overrun), as every flight without a viewer does (tests/test_ground_station.py and
tests/test_sitl_autopilot.py check those). Afterwards the client reads what reached it: less
than the flight, so the server did hold back and drop for it."""

from __future__ import annotations

import json
import signal
import sqlite3
import subprocess
import sys
from pathlib import Path
from typing import Any

import pytest

from ground_station.viewer import vehicle_topics
from quadmpc.mavlink_transport import free_tcp_port

ROOT = Path(__file__).resolve().parent.parent
FLIGHT = ["--scenario", "mpc-path", "--clock", "realtime", "--speed", "2", "--duration", "20", "--no-gcs", "--quiet"]


def fly(work: Path, *extra: str) -> dict[str, Any]:
    done = subprocess.run(
        [sys.executable, "-m", "quadmpc", "fly", *FLIGHT, "--json", "--work-dir", str(work), *extra],
        capture_output=True,
        text=True,
        cwd=ROOT,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def check_complete_and_on_time(summary: dict[str, Any]) -> dict[str, int]:
    conn = sqlite3.connect(summary["log"])
    try:
        rows = {
            t: conn.execute(f"SELECT COUNT(*) FROM {t} WHERE vehicle = 1").fetchone()[0]
            for t in (
                "sitl_truth",
                "autopilot_control",
                "autopilot_estimate",
                "autopilot_reference",
                "autopilot_prediction",
            )
        }
        gaps = conn.execute("SELECT COUNT(*) FROM gaps").fetchone()[0]
        received, written, malformed = conn.execute(
            "SELECT received, written, malformed FROM logger_runs ORDER BY run DESC LIMIT 1"
        ).fetchone()
        misses, overruns = conn.execute(
            "SELECT deadline_misses, budget_overruns FROM autopilot_status WHERE vehicle = 1 ORDER BY id DESC LIMIT 1"
        ).fetchone()
        missed_steps = conn.execute("SELECT COUNT(*) FROM autopilot_control WHERE deadline_missed = 1").fetchone()[0]
    finally:
        conn.close()
    link = summary["link"]
    assert rows["sitl_truth"] == link["sitl_states_sent"], rows
    steps = link["autopilot_control_steps"]
    assert steps >= 95 and all(rows[t] == steps for t in rows if t != "sitl_truth"), (rows, steps)
    assert gaps == 0 and malformed == 0 and received == written
    assert (misses, overruns, missed_steps) == (0, 0, 0), (misses, overruns, missed_steps)
    return rows


@pytest.mark.slow
def test_a_viewer_that_never_reads_slows_neither_the_log_nor_the_autopilot(tmp_path: Path) -> None:
    port = free_tcp_port()
    out = tmp_path / "stuck.jsonl"
    client = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "ground_station.viewer_probe",
            f"ws://127.0.0.1:{port}",
            "--out",
            str(out),
            "--no-read",
            "--rcvbuf",
            "4096",
            "--wait-topics",
            str(len(vehicle_topics(1))),
            "--connect-timeout",
            "60",
        ],
        cwd=ROOT,
    )
    try:
        with_viewer = fly(tmp_path / "with", "--foxglove", f"127.0.0.1:{port}")
        assert client.poll() is None, "the stuck client should still be connected"
        client.send_signal(signal.SIGUSR1)  # now read what the server had sent, up to its close
        client.wait(30)
    finally:
        if client.poll() is None:
            client.kill()
            client.wait()
    rows = check_complete_and_on_time(with_viewer)
    events = [json.loads(line) for line in out.read_text().splitlines()]
    kinds = [e["event"] for e in events]
    assert "stuck" in kinds and kinds.index("stuck") < kinds.index("resumed"), kinds[:5]
    assert all(e["event"] != "message" for e in events[: kinds.index("resumed")])
    got = events[-1]["messages"]
    print(f"stuck client: received after the flight {got}; log rows {rows}")
    link = with_viewer["link"]
    print(f"with the viewer: sitl { ({k: v for k, v in link.items() if 'deadline' in k or 'overrun' in k}) }")
    # the simulator's view of the controller's deadline: as without a viewer (the flight's last step
    # may go unanswered when the flight ends)
    assert with_viewer["link"].get("sitl_control_deadline_misses", 0) <= 1
    assert got.get("/vehicle1/sitl/truth", 0) < rows["sitl_truth"], "the client was not held back"
