"""`quadmpc fly --json` prints the same metrics as before the autopilot was split into layers.

tests/data/metrics_before_layers.json holds the summaries of every built-in controller on every
scenario, flown in lockstep through the three processes before the restructuring; lockstep is
deterministic, so the same flight must give the same numbers to 1e-9 (the NMPC's inverted
recovery amplifies rounding to parts in a thousand, and is held as test_metrics_unchanged says;
the NMPC flies the settings it was recorded with, RECORDED_NMPC).
CI flies a representative set (each controller on the "MPC" path, the offset-free regulation
with its one fallback, and the NMPC's recovery; the linear MPC's 4.9 km fall from upside down,
150 fallbacks and the slowest at 15 s, is held in-process by test_metrics_unchanged, as the
offset-free one's is);
`QUADMPC_ALL_FLIGHTS=1` flies the whole table.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
from test_metrics_unchanged import CHAOTIC, COUNTS, RECORDED_NMPC, flatten

ROOT = Path(__file__).resolve().parent.parent
BEFORE = json.loads((ROOT / "tests" / "data" / "metrics_before_layers.json").read_text())
FLIGHTS = [
    ("lmpc", "mpc-path"),
    ("offset-free", "mpc-path"),
    ("nmpc", "mpc-path"),
    ("offset-free", "regulation"),
    ("nmpc", "recover-inverted"),
]
if os.environ.get("QUADMPC_ALL_FLIGHTS"):
    FLIGHTS = [(c, s) for c, scenarios in BEFORE["fly"].items() for s in scenarios]


@pytest.mark.slow
@pytest.mark.parametrize(("controller", "scenario"), FLIGHTS)
def test_fly_metrics_equal_the_recorded_ones(controller: str, scenario: str, tmp_path: Path) -> None:
    recorded = tmp_path / "recorded.toml"
    recorded.write_text("[nmpc]\n" + "".join(f"{k} = {json.dumps(v)}\n" for k, v in RECORDED_NMPC.items()))
    done = subprocess.run(
        [sys.executable, "-m", "quadmpc", "fly", "--controller", controller, "--scenario", scenario, "--json"]
        + ["--quiet", "--no-gcs", "--work-dir", str(tmp_path), "--config", str(recorded)],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    now = flatten(json.loads(done.stdout.strip().splitlines()[-1]))
    before = BEFORE["fly"][controller][scenario]
    chaotic = (controller, scenario) in CHAOTIC
    for key, value in before.items():
        tolerance = CHAOTIC[(controller, scenario)] if chaotic and key not in COUNTS else 1e-9
        assert now[key] == pytest.approx(value, rel=tolerance, abs=tolerance), key
