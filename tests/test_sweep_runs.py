"""`quadmpc sweep` flying: the real command as a subprocess, real worker processes, a real Ray
cluster on loopback (`ray start --head` started and stopped here), no mocks.

- the same 2 x 2 x 3-seed table on local processes and on Ray, each row equal to
  `run_closed_loop` on that row's configuration (all rows, in this process) and to
  `quadmpc simulate --config <row config> --json` (two rows, by subprocess), to 1e-9;
- a run that raises, one that produces NaN, one past --run-timeout and one whose worker dies
  (retried) are rows with their reason, and the sweep finishes (local pool and Ray);
- killed mid-sweep (SIGINT, SIGKILL) the results are readable and a rerun flies only the rest;
- through MAVLink, each run a `quadmpc fly` subprocess.
"""

from __future__ import annotations

import csv
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import tempfile
import threading
import time
import tomllib
from collections.abc import Iterator
from pathlib import Path
from typing import Any

import pytest

from quadmpc.config import config_from_dict
from quadmpc.launch.closed_loop import run_closed_loop
from quadmpc.launch.sweep.spec import TIMING_METRICS, flatten
from quadmpc.metrics import summary

ROOT = Path(__file__).resolve().parent.parent
NOT_COMPARED = {*TIMING_METRICS, "host"}
LOOPBACK_ONLY = {"RAY_ENABLE_WINDOWS_OR_OSX_CLUSTER": "0"}  # Ray's switch: every address on loopback

GRID = """
duration = 4.0
[base]
scenario = "step"
controller = "offset-free"
[base.noise]
position_m = 0.01
velocity_m_s = 0.01
[[axes]]
field = "disturbance.rotor_bias"
values = [-0.1, 0.0]
[[axes]]
field = "disturbance.mass_change_kg"
values = [0.0, 0.5]
[[axes]]
field = "seed"
values = [0, 1, 2]
[objective]
metric = "rms_position_error_m"
constraints = ["max_tilt_violation_rad == 0", "fallbacks == 0"]
"""

PLUGINS = {
    "boom.py": """
def make(config):
    raise RuntimeError("boom: this factory always fails")
""",
    "sleepy.py": '''
import time
from autopilot.control.registry import build_controller

class Sleepy:
    """The linear MPC, half a second a step: 4 s of flight take 10 s."""
    name = "sleepy"
    def __init__(self, config):
        self.inner = build_controller("lmpc", config)
    def step(self, t_s, measured_state, reference):
        time.sleep(0.5)
        return self.inner.step(t_s, measured_state, reference)
    def reset(self):
        self.inner.reset()

def make(config):
    return Sleepy(config)
''',
    "dies_once.py": '''
import os
from pathlib import Path
from autopilot.control.registry import build_controller

def make(config):
    """Kills its own process the first time (as an out-of-memory kill would), then builds lmpc."""
    marker = Path(__file__).with_suffix(".died")
    if not marker.exists():
        marker.write_text("died once")
        os._exit(3)
    return build_controller("lmpc", config)
''',
}

# One flight per way to fail, zipped so that each controller meets its own disturbance. The NaN
# case is real: a wind of 1e308 N overflows the plant's position to inf, and the RMS error is NaN
# (a controller's NaN command cannot do it: the registry's guard flies it as hover).
FAILURES = """
duration = 4.0
[base]
scenario = "hover"
[[axes]]
field = "controller"
values = ["lmpc", "lmpc", "boom:make", "sleepy:make", "dies_once:make"]
zip = true
[[axes]]
field = "disturbance.force_world_n[2]"
values = [0.0, 1e308, 0.0, 0.0, 0.0]
zip = true
"""


def env(**extra: str) -> dict[str, str]:
    return {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")]),
        **extra,
    }


def sweep(folder: Path, *args: str, timeout: float = 240, **extra: str) -> dict[str, Any]:
    """`quadmpc sweep ... --json` in `folder`; its JSON summary."""
    done = subprocess.run(
        [sys.executable, "-m", "quadmpc", "sweep", *args, "--json", "--quiet"],
        cwd=folder,
        env=env(**extra),
        capture_output=True,
        text=True,
        timeout=timeout,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return json.loads(done.stdout.strip().splitlines()[-1])


def table(out: Path) -> list[dict[str, Any]]:
    import pyarrow.parquet as pq

    return pq.read_table(out / "results.parquet").to_pylist()


def same_rows(a: list[dict[str, Any]], b: list[dict[str, Any]]) -> None:
    assert [r["run"] for r in a] == [r["run"] for r in b]
    for x, y in zip(a, b):
        keys = set(x) - NOT_COMPARED
        assert keys == set(y) - NOT_COMPARED
        for k in keys:
            if isinstance(x[k], float) and math.isnan(x[k]):
                assert math.isnan(y[k]), k
            else:
                assert x[k] == y[k], (x["run"], k, x[k], y[k])


def assert_matches_simulate(row: dict[str, Any], flown: dict[str, Any]) -> None:
    metrics = {k: v for k, v in flatten(flown).items() if k not in NOT_COMPARED and not isinstance(v, bool)}
    assert metrics
    for k, v in metrics.items():
        assert abs(row[k] - v) <= 1e-9, (row["run"], k, row[k], v)


@pytest.fixture(scope="module")
def ray_cluster() -> Iterator[str]:
    """A Ray head on loopback (2 CPUs), as `ray start --head` runs on a real cluster's first host;
    `--block` keeps it under this process, which stops it by its pid (SIGTERM: it stops its own)."""
    pytest.importorskip("ray")
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    temp = tempfile.mkdtemp(prefix="qray", dir="/tmp")  # short: Ray's socket paths have a length limit
    head = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "ray.scripts.scripts",
            "start",
            "--head",
            f"--port={port}",
            "--num-cpus=2",
            "--include-dashboard=false",
            "--node-ip-address=127.0.0.1",
            f"--temp-dir={temp}",
            "--block",
        ],
        env=env(**LOOPBACK_ONLY),
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    # `ray start` says "Ray runtime started" once its node (GCS and raylet) is up; its output is
    # read to the end on a thread so the pipe never fills while it blocks.
    output: list[str] = []
    started = threading.Event()

    def read() -> None:
        assert head.stdout is not None
        for line in head.stdout:
            output.append(line)
            if "Ray runtime started" in line:
                started.set()
        started.set()  # ended: the wait below says how

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    try:
        # 120 s: Ray's own start-up (seconds, several times that on a loaded 2-core machine)
        assert started.wait(120) and head.poll() is None, "ray start --head did not come up:\n" + "".join(output)
        yield f"127.0.0.1:{port}"
    finally:
        head.send_signal(signal.SIGTERM)
        try:
            head.wait(60)
        except subprocess.TimeoutExpired:
            os.killpg(head.pid, signal.SIGKILL)  # its own session: only what it started
            head.wait()
        shutil.rmtree(temp, ignore_errors=True)


def check_failures(rows: list[dict[str, Any]]) -> None:
    by = {(r["controller"], r["disturbance.force_world_n[2]"]): r for r in rows}
    assert len(by) == 5
    assert by[("lmpc", 0.0)]["ok"] and by[("lmpc", 0.0)]["error"] == ""
    nan = by[("lmpc", 1e308)]
    assert not nan["ok"] and nan["error"].startswith("nan:") and math.isnan(nan["rms_position_error_m"])
    boom = by[("boom:make", 0.0)]
    assert not boom["ok"] and "its factory raised RuntimeError: boom" in boom["error"]
    sleepy = by[("sleepy:make", 0.0)]
    assert not sleepy["ok"] and sleepy["error"].startswith("timeout:") and sleepy["wall_time_s"] < 8
    retried = by[("dies_once:make", 0.0)]  # its worker died once; the run was flown again
    assert retried["ok"], retried["error"]
    assert retried["rms_position_error_m"] == by[("lmpc", 0.0)]["rms_position_error_m"]


def fly_failures(tmp_path: Path, *where: str) -> dict[str, Any]:
    for name, text in PLUGINS.items():
        (tmp_path / name).write_text(text)
    (tmp_path / "failures.toml").write_text(FAILURES)
    result = sweep(tmp_path, "failures.toml", "--out", "out", "--run-timeout", "3", "--no-figures", *where)
    assert result["runs"] == result["done"] == 5 and result["failed"] == 3
    check_failures(table(tmp_path / "out"))
    return result


def journal_rows(out: Path) -> list[dict[str, Any]]:
    """The journal as a reader finds it at any moment: complete lines only."""
    path = out / "journal.jsonl"
    if not path.exists():
        return []
    lines = path.read_bytes().split(b"\n")[:-1]
    return [json.loads(line)["row"] for line in lines[1:]]


def descendants(pid: int) -> set[int]:
    found: set[int] = set()
    todo = [pid]
    while todo:
        p = todo.pop()
        try:
            children = Path(f"/proc/{p}/task/{p}/children").read_text().split()
        except OSError:
            continue
        for c in map(int, children):
            if c not in found:
                found.add(c)
                todo.append(c)
    return found


def alive(pid: int) -> bool:
    try:
        state = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0]
    except OSError:
        return False
    return state != "Z"


INTERRUPTED = """
duration = 10.0
[base]
scenario = "mpc-path"
controller = "offset-free"
[[axes]]
field = "seed"
linspace = [0, 11, 12]
[base.noise]
position_m = 0.002
"""
RUNS = 12


@pytest.mark.slow
@pytest.mark.parametrize("how", [signal.SIGINT, signal.SIGKILL])
def test_killed_mid_sweep_keeps_what_finished_and_the_rerun_flies_the_rest(tmp_path: Path, how: int) -> None:
    (tmp_path / "long.toml").write_text(INTERRUPTED)
    out = tmp_path / "out"
    argv = [sys.executable, "-m", "quadmpc", "sweep", "long.toml", "--out", str(out), "--workers", "1"]
    process = subprocess.Popen(
        argv + ["--no-figures"], cwd=tmp_path, env=env(), stdout=subprocess.PIPE, stderr=subprocess.PIPE
    )
    deadline = time.monotonic() + 120
    while len(journal_rows(out)) < 3:
        assert process.poll() is None, process.communicate()[1].decode()[-2000:]
        assert time.monotonic() < deadline
        time.sleep(0.05)
    children = descendants(process.pid)
    assert children  # the fork server and the worker
    process.send_signal(how)
    _, err = process.communicate(timeout=60)
    rows = journal_rows(out)
    assert 3 <= len(rows) < RUNS
    assert all(r["ok"] for r in rows)
    if how == signal.SIGINT:
        assert process.returncode == 130, err.decode()
        assert "interrupted by SIGINT" in err.decode()
        with open(out / "results.csv", newline="") as f:
            assert [r["run"] for r in csv.DictReader(f)] == [r["run"] for r in rows]
        assert {r["run"] for r in table(out)} == {r["run"] for r in rows}
    else:
        assert process.returncode == -signal.SIGKILL
    deadline = time.monotonic() + 15
    while any(alive(c) for c in children):  # the workers die with the sweep, even by SIGKILL
        assert time.monotonic() < deadline, [c for c in children if alive(c)]
        time.sleep(0.1)

    again = sweep(tmp_path, "long.toml", "--out", str(out), "--workers", "2", "--no-figures")
    assert again["resumed"] == len(rows)
    assert again["flown"] == RUNS - len(rows)
    assert again["done"] == RUNS and again["failed"] == 0
    final = table(out)
    assert len(final) == RUNS and len({r["run"] for r in final}) == RUNS
    before = {r["run"]: r["rms_position_error_m"] for r in rows}
    assert all(before[r["run"]] == r["rms_position_error_m"] for r in final if r["run"] in before)
    # Once more: nothing left to fly.
    assert sweep(tmp_path, "long.toml", "--out", str(out), "--no-figures")["flown"] == 0


@pytest.mark.slow
def test_through_mavlink_each_run_is_a_fly(tmp_path: Path) -> None:
    (tmp_path / "link.toml").write_text(
        """
duration = 3.0
[base]
scenario = "hover"
controller = "lmpc"
[[axes]]
field = "disturbance.rotor_bias"
values = [-0.1, 0.0]
"""
    )
    result = sweep(tmp_path, "link.toml", "--out", "out", "--through-mavlink", "--keep-logs", "--workers", "2")
    assert result["failed"] == 0 and result["flown"] == 2 and result["mode"] == "through MAVLink"
    rows = table(tmp_path / "out")
    for row in rows:
        assert row["ok"], row["error"]
        assert (tmp_path / "out" / "runs" / row["run"] / "flight.db").stat().st_size > 0
        assert row["mean_abs_input_deviation"] > 0
        config = config_from_dict(tomllib.loads(row["config"]))
        in_process = summary(run_closed_loop(config, "hover", duration_s=3.0), config.mpc.tilt_max_rad)
        # fly's RK4 plant and MAVLink's quantised states against simulate's RK45: centimetres.
        assert abs(row["rms_position_error_m"] - in_process["rms_position_error_m"]) < 0.02
    biased = next(r for r in rows if r["disturbance.rotor_bias"] == -0.1)
    assert biased["rms_error_m.z"] > 0.02  # lmpc has no estimator: the bias leaves an offset


@pytest.mark.slow
def test_failing_runs_are_rows_with_their_reason(tmp_path: Path) -> None:
    result = fly_failures(tmp_path, "--workers", "2", "--keep-logs")
    assert result["engine"] == "2 local worker processes"
    for row in table(tmp_path / "out"):  # --keep-logs: the flight record of each run that flew
        kept = tmp_path / "out" / "runs" / row["run"] / "record.npz"
        assert kept.exists() == (row["ok"] or row["error"].startswith("nan:")), row["error"]


# Ray last: the cluster (a module fixture) is up only for these.


@pytest.mark.slow
def test_failing_runs_are_rows_with_their_reason_on_ray(tmp_path: Path, ray_cluster: str) -> None:
    fly_failures(tmp_path, "--ray", ray_cluster)


@pytest.mark.slow
def test_local_pool_and_ray_give_the_same_table_and_simulate_agrees(tmp_path: Path, ray_cluster: str) -> None:
    (tmp_path / "grid.toml").write_text(GRID)
    local = sweep(tmp_path, "grid.toml", "--out", "local", "--workers", "2")
    on_ray = sweep(tmp_path, "grid.toml", "--out", "ray", "--ray", ray_cluster, "--no-figures")
    assert local["runs"] == on_ray["runs"] == 12 and local["flown"] == on_ray["flown"] == 12
    assert local["failed"] == on_ray["failed"] == 0
    assert "Ray" in on_ray["engine"] and "127.0.0.1" in on_ray["engine"]
    rows, ray_rows = table(tmp_path / "local"), table(tmp_path / "ray")
    same_rows(rows, ray_rows)
    assert len({(r["disturbance.rotor_bias"], r["disturbance.mass_change_kg"], r["seed"]) for r in rows}) == 12
    assert len({r["rms_position_error_m"] for r in rows}) == 12  # the seeds matter
    assert all(r["mean_abs_input_deviation"] > 0 for r in rows)
    # The CSV holds the same table (floats written exactly).
    with open(tmp_path / "local" / "results.csv", newline="") as f:
        csv_rows = list(csv.DictReader(f))
    assert [r["run"] for r in csv_rows] == [r["run"] for r in rows]
    assert all(float(c["rms_position_error_m"]) == r["rms_position_error_m"] for c, r in zip(csv_rows, rows))
    # The figures: box plots per axis, the heat map of the two disturbance axes, objective vs effort.
    names = {Path(p).name for p in local["figures"]}
    assert "heatmap_disturbance.rotor_bias__disturbance.mass_change_kg.png" in names
    assert {"box_seed.png", "objective_vs_effort.png"} <= names
    assert all((tmp_path / p).stat().st_size > 1000 for p in local["figures"])

    # Every row: the closed loop on that row's configuration, in this process.
    for row in rows:
        config = config_from_dict(tomllib.loads(row["config"]))
        record = run_closed_loop(config, row["scenario"], duration_s=4.0)
        flown = summary(record, config.mpc.tilt_max_rad)
        assert_matches_simulate(row, flown)
        assert config.noise.seed == row["seed"]
    # Two rows: `quadmpc simulate --config <row config> --json`, as a user would check one.
    for row in (rows[0], rows[7]):
        config_file = tmp_path / f"{row['run']}.toml"
        config_file.write_text(row["config"])
        done = subprocess.run(
            [sys.executable, "-m", "quadmpc", "simulate", "--config", str(config_file), "--scenario", "step"]
            + ["--duration", "4.0", "--json"],
            env=env(),
            capture_output=True,
            text=True,
            timeout=120,
        )
        assert done.returncode == 0, done.stderr
        assert_matches_simulate(row, json.loads(done.stdout.strip().splitlines()[-1]))
