"""Telemetry benchmarks: sustained ingest into the flight log, and the publishing cost per control step.

1. Ingest: a publisher process sends `sitl/truth` samples at a fixed rate for a few seconds to a
   FlightLogger in this process (real Zenoh on loopback, a real SQLite file); counted: samples
   sent, rows written, loss. Goal: at least 20,000 samples/s with zero loss. Peer: the same rows
   written one transaction per sample (what a logger without batching would do), measured here.
   The same rates again with the live view on (ground_station.viewer.LiveViewer fed by the
   logger) and a viewer client connected in a process of its own, subscribed to every channel and
   reading (ground_station.viewer_probe): the log must still lose nothing; what the view published,
   dropped and the client received is reported. Skipped (said so) without foxglove-sdk.
2. Publishing: the autopilot's five topics of one control step (control, estimate, reference, a
   41-stage prediction, status) through a TelemetryPublisher with a logger attached, against the
   offset-free controller's own step time on the same machine. Goal: under 5 % of the step.
   Peer: the same five payloads encoded as JSON (the obvious alternative wire format).

    python -m quadmpc.launch.bench.bench_ingest [--quick]
"""

from __future__ import annotations

import json
import os
import signal
import socket
import sqlite3
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

ROOT = Path(__file__).resolve().parents[3]  # the checkout holding the packages


def _free_endpoint() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp/127.0.0.1:{s.getsockname()[1]}"


def _truth_payload(k: int) -> dict[str, Any]:
    state = np.full(12, 0.001 * k)
    return {"time_usec": k * 4000, "t_s": k * 0.004, "state": state, "rotor_applied": np.full(4, 0.7)}


def publish_at_rate(endpoint: str, rate_hz: float, duration_s: float) -> dict[str, Any]:
    """(In the publisher process.) Send truth samples at `rate_hz` for `duration_s`; the counts."""
    from quadmpc.config import ZenohSettings
    from quadmpc.telemetry import TelemetryPublisher

    with TelemetryPublisher(ZenohSettings(connect=(endpoint,)), 1, "sitl", strict=True) as pub:
        if not pub.wait_for_subscribers(10.0, ["truth"]):
            return {"error": "no subscriber"}
        payload = _truth_payload(1)
        total = int(rate_hz * duration_s)
        start = time.perf_counter()
        sent = 0
        while sent < total:
            due = min(total, int((time.perf_counter() - start) * rate_hz) + 1)
            while sent < due:
                payload["time_usec"] = sent
                pub.publish("truth", payload)
                sent += 1
            if sent < total:
                time.sleep(0.0005)
        elapsed = time.perf_counter() - start
        time.sleep(0.3)  # let the last samples leave before the session closes
        return {"sent": sent, "publish_s": elapsed, "dropped_here": pub.drops}


def _start_viewer_client(url: str, out: Path, channels: int) -> subprocess.Popen[bytes]:
    """A reading viewer client in its own process, once it has subscribed to `channels` channels."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    client = subprocess.Popen(
        [sys.executable, "-m", "ground_station.viewer_probe", url, "--quiet", "--out", str(out)],
        env=env,
        cwd=str(ROOT),
    )
    deadline = time.monotonic() + 30.0
    while time.monotonic() < deadline:
        if out.exists() and out.read_text().count('"advertise"') >= channels:
            time.sleep(0.2)  # its subscribe request on its way
            return client
        if client.poll() is not None:
            break
        time.sleep(0.05)
    client.kill()
    client.wait()
    raise RuntimeError("the viewer client did not connect")


def _ingest_once(rate_hz: float, duration_s: float, viewer: bool = False) -> dict[str, Any]:
    from ground_station.logger import FlightLogger
    from quadmpc.config import ZenohSettings

    endpoint = _free_endpoint()
    with tempfile.TemporaryDirectory() as tmp:
        log = Path(tmp) / "ingest.db"
        live = client = None
        if viewer:
            from ground_station.viewer import LiveViewer, vehicle_topics

            live = LiveViewer(("127.0.0.1", 0), vehicles=(1,))
            live.start()
            try:
                client = _start_viewer_client(str(live.url), Path(tmp) / "client.jsonl", len(vehicle_topics(1)))
            except BaseException:
                live.stop()
                raise
        logger = FlightLogger(log, ZenohSettings(listen=(endpoint,)), viewer=live)
        logger.start()
        env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
        try:
            done = subprocess.run(
                [
                    sys.executable,
                    "-m",
                    "quadmpc.launch.bench.bench_ingest",
                    "--publish",
                    endpoint,
                    str(rate_hz),
                    str(duration_s),
                ],
                capture_output=True,
                text=True,
                env=env,
                cwd=str(ROOT),
                timeout=duration_s + 60,
            )
            counts: dict[str, Any] = (
                json.loads(done.stdout.strip().splitlines()[-1]) if done.stdout.strip() else {"error": done.stderr}
            )
            logger.wait_for_quiet(0.3, 5.0)
        finally:
            stats = logger.stop()
            view = live.stop() if live is not None else None
            received: dict[str, int] = {}
            if client is not None:
                client.wait(10)  # the server closed: the client writes its summary and ends
                lines = (Path(tmp) / "client.jsonl").read_text().splitlines()
                received = json.loads(lines[-1]).get("messages", {}) if lines else {}
        if "error" in counts:
            raise RuntimeError(f"publisher failed: {counts['error']}")
        conn = sqlite3.connect(log)
        rows = conn.execute("SELECT COUNT(*) FROM sitl_truth").fetchone()[0]
        conn.close()
    result = {
        "rate_hz": rate_hz,
        "viewer": viewer,
        "sent": counts["sent"],
        "written": rows,
        "lost": counts["sent"] - rows,
        "achieved_rate_hz": counts["sent"] / counts["publish_s"],
        "gaps": stats.gaps,
        "max_queue": stats.max_queue,
        "batches": stats.batches,
    }
    if view is not None:
        result.update(
            {
                "viewer_fed": view.fed,
                "viewer_published": view.published,
                "viewer_dropped": view.dropped,
                "client_received_truth": received.get("/vehicle1/sitl/truth", 0),
                "client_received_messages": sum(received.values()),
            }
        )
    return result


def _writer_rate(n: int, batch: int) -> float:
    """Rows/s of decoding and inserting `n` truth samples, committing every `batch` rows
    (batch 1 is the peer: one transaction per sample, as a logger without batching would do)."""
    from ground_station.flight_log import insert_sql, open_log
    from quadmpc.telemetry import TOPICS, decode_sample, encode_sample

    topic = TOPICS["sitl", "truth"]
    wire = encode_sample(topic, _truth_payload(1), 0, "0123456789abcdef", 0.0)
    sql = insert_sql(topic)
    with tempfile.TemporaryDirectory() as tmp:
        conn = open_log(Path(tmp) / "writer.db")
        start = time.perf_counter()
        for first in range(0, n, batch):
            rows = []
            for k in range(first, min(n, first + batch)):
                sample = decode_sample("quadmpc/1/sitl/truth", wire)
                rows.append([1, 1, sample.publisher_id, k, sample.sent_unix_s, 0.0, *sample.row])
            with conn:
                conn.executemany(sql, rows)
        elapsed = time.perf_counter() - start
        conn.close()
    return n / elapsed


def _control_step_payloads(step: Any, state: np.ndarray, t_us: int) -> list[tuple[str, dict[str, Any]]]:
    t = t_us * 1e-6
    codes = {"optimal": 0, "soft": 1, "lqr": 2, "shifted": 3, "hover": 4}
    predicted = step.predicted_states if step.predicted_states is not None else np.zeros((41, 12))
    return [
        (
            "control",
            {
                "time_usec": t_us,
                "t_s": t,
                "rotor_command": np.asarray(step.rotor_command, dtype=float),
                "subsystem_inputs": dict(step.subsystem_inputs),
                "status": str(step.status),
                "subsystem_status": {a: codes[s] for a, s in step.subsystem_status.items()},
                "iterations": int(step.iterations),
                "solve_time_s": float(step.solve_time_s),
                "step_time_s": 0.001,
                "deadline_missed": False,
                "fallback": bool(step.fallback),
                "fault": step.fault,
            },
        ),
        (
            "estimate",
            {
                "time_usec": t_us,
                "t_s": t,
                "state": state,
                "disturbance": dict(step.disturbance_estimate),
                "state_std": None if step.estimate_std is None else np.asarray(step.estimate_std, dtype=float),
                "innovation": None if step.innovation is None else np.asarray(step.innovation, dtype=float),
                "disturbance_std": dict(step.disturbance_std),
            },
        ),
        (
            "reference",
            {"time_usec": t_us, "t_s": t, "position": np.zeros(3), "yaw": 0.0, "target_state": step.target_state},
        ),
        ("prediction", {"time_usec": t_us, "t_s": t, "states": predicted}),
        (
            "status",
            {
                "time_usec": t_us,
                "t_s": t,
                "mode": "mission",
                "armed": True,
                "controller": "offset-free",
                "scenario": "mpc-path",
                "clock": "lockstep",
                "sample_time_s": 0.2,
                "link_ok": True,
                "link_age_s": 0.0,
                "states_received": 1,
                "actuators_sent": 1,
                "bad_packets": 0,
                "deadline_misses": 0,
                "budget_overruns": 0,
                "worst_overrun_s": 0.0,
                "feedback_answers": 0,
                "feedback_mismatches": 0,
                "telemetry_drops": 0,
            },
        ),
    ]


def _json_default(value: Any) -> Any:
    return value.tolist() if isinstance(value, np.ndarray) else value


def _start_ground_station(log: Path, endpoint: str) -> subprocess.Popen[str]:
    """The real ground station in its own process (as in a flight), once it is listening."""
    env = {**os.environ, "PYTHONPATH": os.pathsep.join(filter(None, [str(ROOT), os.environ.get("PYTHONPATH")]))}
    gs = subprocess.Popen(
        [sys.executable, "-m", "ground_station", "--log", str(log), "--zenoh-listen", endpoint],
        stderr=subprocess.PIPE,
        text=True,
        env=env,
        cwd=str(ROOT),
    )
    assert gs.stderr is not None
    for line in gs.stderr:
        if "ground-station: logging" in line:
            return gs
    raise RuntimeError(f"the ground station did not start (exit {gs.wait()})")


def _publishing_overhead(steps: int) -> dict[str, Any]:
    from autopilot.control.registry import build_controller
    from quadmpc.config import ZenohSettings, load_config
    from quadmpc.scenarios import make_scenario
    from quadmpc.telemetry import TOPICS, TelemetryPublisher, encode_sample

    config = load_config(None)
    scenario = make_scenario("mpc-path")
    controller = build_controller("offset-free", config)
    step_s, publish_s, publish_cpu_s, binary_s, json_s = [], [], [], [], []
    endpoint = _free_endpoint()
    with tempfile.TemporaryDirectory() as tmp:
        gs = _start_ground_station(Path(tmp) / "overhead.db", endpoint)
        try:
            with TelemetryPublisher(ZenohSettings(connect=(endpoint,)), 1, "autopilot", strict=True) as pub:
                pub.wait_for_subscribers(10.0)
                state = scenario.initial_state.copy()
                for k in range(steps):
                    t = 0.2 * k
                    tic = time.perf_counter()
                    step = controller.step(t, state, scenario.reference(t))
                    step_s.append(time.perf_counter() - tic)
                    payloads = _control_step_payloads(step, state, round(t * 1e6))
                    # publishing first, as the autopilot does: it pays the cold caches after the step
                    tic, cpu = time.perf_counter(), time.thread_time()
                    for topic, payload in payloads:
                        pub.publish(topic, payload)
                    publish_s.append(time.perf_counter() - tic)
                    publish_cpu_s.append(time.thread_time() - cpu)
                    tic = time.perf_counter()
                    for topic, payload in payloads:
                        encode_sample(TOPICS["autopilot", topic], payload, k, pub.publisher_id, 0.0)
                    binary_s.append(time.perf_counter() - tic)
                    tic = time.perf_counter()
                    for _topic, payload in payloads:
                        json.dumps(payload, default=_json_default).encode()
                    json_s.append(time.perf_counter() - tic)
                    # a crude plant step keeps the controller's problem changing without the sitl
                    state = state.copy()
                    state[9:12] += 0.1 * (scenario.reference(t).as_vector()[:3] - state[9:12])
                drops = pub.drops
        finally:
            gs.send_signal(signal.SIGTERM)
            gs.wait(30)
    step_ms, publish_ms, cpu_ms, binary_ms, json_ms = (
        statistics.median(v) * 1e3 for v in (step_s, publish_s, publish_cpu_s, binary_s, json_s)
    )
    return {
        "controller_step_ms_p50": step_ms,
        "publish_ms_p50": publish_ms,
        "publish_thread_cpu_ms_p50": cpu_ms,
        "publish_cpu_fraction_of_step": cpu_ms / step_ms,
        "binary_encode_ms_p50": binary_ms,
        "json_encode_ms_p50": json_ms,
        "publish_fraction_of_step": publish_ms / step_ms,
        "json_vs_binary_encode_ratio": json_ms / binary_ms,
        "drops": drops,
        "steps": steps,
    }


def run(quick: bool = False) -> dict[str, Any]:
    duration = 2.0 if quick else 5.0
    rates = (20000.0,) if quick else (10000.0, 20000.0, 30000.0, 40000.0)
    ingest = [_ingest_once(rate, duration) for rate in rates]
    for r in ingest:
        print(
            f"   ingest at {r['rate_hz']:8.0f}/s for {duration:.0f} s: sent {r['sent']}, written {r['written']}, "
            f"lost {r['lost']} (achieved {r['achieved_rate_hz']:.0f}/s, deepest queue {r['max_queue']})"
        )
    zero_loss = [r["rate_hz"] for r in ingest if r["lost"] == 0]
    best = max(zero_loss) if zero_loss else 0.0
    print(f"   highest rate with zero loss: {best:.0f} samples/s (goal >= 20000)")
    viewer_results: dict[str, Any] = {}
    try:
        import foxglove  # noqa: F401
    except ImportError:
        print("   with the live view: skipped (foxglove-sdk is not installed: pip install -e '.[viewer]')")
        viewer_results = {"skipped": "foxglove-sdk is not installed"}
    else:
        with_view = [_ingest_once(rate, duration, viewer=True) for rate in rates]
        for r in with_view:
            print(
                f"   ingest at {r['rate_hz']:8.0f}/s, live view + a reading client: sent {r['sent']}, written "
                f"{r['written']}, lost {r['lost']}; view published {r['viewer_published']} of {r['viewer_fed']} "
                f"(dropped {r['viewer_dropped']}), client got {r['client_received_truth']} truth samples "
                f"({r['client_received_messages']} messages)"
            )
        zero = [r["rate_hz"] for r in with_view if r["lost"] == 0]
        best_view = max(zero) if zero else 0.0
        print(f"   highest rate with zero loss with the live view: {best_view:.0f} samples/s (goal >= 20000)")
        viewer_results = {"ingest": with_view, "zero_loss_max_rate_hz": best_view}
    n = 5000 if quick else 50000
    batched_rate = statistics.median(_writer_rate(n, 1000) for _ in range(3))
    peer_rate = statistics.median(_writer_rate(n // 5, 1) for _ in range(3))
    print(
        f"   writer alone (decode + insert), flat out: batched {batched_rate:.0f} rows/s; peer, one transaction "
        f"per row: {peer_rate:.0f} rows/s; ratio {batched_rate / peer_rate:.1f}"
    )
    overhead = _publishing_overhead(15 if quick else 60)
    print(
        f"   control step (offset-free) median {overhead['controller_step_ms_p50']:.3f} ms; publishing its five "
        f"topics median {overhead['publish_ms_p50']:.3f} ms = {100 * overhead['publish_fraction_of_step']:.2f} % "
        f"of the step (goal < 5 %); CPU time of the calling thread {overhead['publish_thread_cpu_ms_p50']:.3f} ms = "
        f"{100 * overhead['publish_cpu_fraction_of_step']:.2f} %"
    )
    print(
        f"   encoding alone: binary {overhead['binary_encode_ms_p50']:.3f} ms; peer, the same payloads as JSON "
        f"{overhead['json_encode_ms_p50']:.3f} ms ({overhead['json_vs_binary_encode_ratio']:.1f}x)"
    )
    return {
        "ingest": ingest,
        "zero_loss_max_rate_hz": best,
        "with_viewer": viewer_results,
        "writer_batched_rows_per_s": batched_rate,
        "writer_per_row_commit_rows_per_s": peer_rate,
        "batched_vs_per_row_ratio": batched_rate / peer_rate,
        "publishing": overhead,
    }


if __name__ == "__main__":
    if len(sys.argv) == 5 and sys.argv[1] == "--publish":
        print(json.dumps(publish_at_rate(sys.argv[2], float(sys.argv[3]), float(sys.argv[4]))))
    else:
        print(json.dumps(run(quick="--quick" in sys.argv), default=float))
