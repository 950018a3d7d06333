"""Real time that holds: the NMPC's recovery from upside down, flown in real time through the
three processes, answers every control step within its deadline, the cold start included.

The cold start (a righting guess and 10-15 SQP iterations with the dynamics' curvature) runs at
most [nmpc] cold_start_step_iterations (2) iterations a step, so on this kind of machine it fits
the 50 ms budget; should a step still run past it (a loaded machine), the autopilot does not wait:
the vehicle flies the righting law the cold start is seeded with, or the plan shifted, until the
solver catches up. Timing is not asserted (that is the benchmark's job); the behaviour is: no
answer later than Ts, every overrun answered by a fallback, and the vehicle upright at the origin
by 30 s.
"""

from __future__ import annotations

import json
import sqlite3
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_realtime_inverted_recovery_answers_every_step_in_time(tmp_path: Path) -> None:
    done = subprocess.run(
        [sys.executable, "-m", "quadmpc", "fly", "--controller", "nmpc", "--scenario", "recover-inverted"]
        + ["--bias", "0", "--clock", "realtime", "--duration", "30", "--json", "--quiet", "--no-gcs"]
        + ["--work-dir", str(tmp_path)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    summary = json.loads(done.stdout.strip().splitlines()[-1])
    link = summary["link"]
    assert link.get("autopilot_deadline_misses", 0) == 0
    # Every step past its budget (none on a quiet machine) was answered by a fallback on time.
    overruns = link.get("autopilot_budget_overruns", 0)
    answered = sum(link.get(f"autopilot_budget_{kind}", 0) for kind in ("shifted", "law", "hover"))
    assert answered >= overruns
    with sqlite3.connect(summary["log"]) as db:
        late = db.execute("SELECT COUNT(*) FROM autopilot_control WHERE deadline_missed").fetchone()[0]
        steps = db.execute("SELECT COUNT(*) FROM autopilot_control").fetchone()[0]
        worst = db.execute("SELECT MAX(step_time_s) FROM autopilot_control").fetchone()[0]
    assert steps == 150 and late == 0
    print(f"worst controller step {worst * 1e3:.1f} ms (budget 50 ms), {overruns} over it")
    # Upright and at the origin by 30 s.
    assert max(abs(v) for v in summary["final_error_m"].values()) < 0.05
    assert abs(summary["final_yaw_error_rad"]) < 0.05
