"""The autopilot's status topic carries measured values: link health from the states' arrival
times (and a 1 Hz status once the link falls silent), deadline misses and budget overruns counted
from the steps' wall times; and a step slower than its budget never makes an answer late.

The real `quadmpc autopilot` process flies in real time; the test is its simulator (HIL_STATE over
UDP, at the sitl's 50 Hz) and its Zenoh subscriber. A plug-in controller that sleeps 0.3 s at one
control instant (the budget is 0.25 Ts = 50 ms, Ts = 0.2 s) makes the overrun real.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest
from sim_link_harness import autopilot_address

from quadmpc.config import ZenohSettings, config_from_dict
from quadmpc.mavlink_transport import SITL_COMPONENT_ID, UdpMavlinkEndpoint, free_tcp_port
from quadmpc.telemetry import decode_sample, open_session
from sitl.service import Simulator

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_status_measures_link_health_and_deadline_misses(tmp_path: Path) -> None:
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    session = open_session(ZenohSettings(mode="peer", listen=(endpoint,)))
    statuses: list[dict] = []
    lock = threading.Lock()

    def on_status(sample: object) -> None:
        decoded = decode_sample(str(sample.key_expr), bytes(sample.payload.to_bytes()))  # type: ignore[attr-defined]
        with lock:
            statuses.append(dict(decoded.data))

    controls: list[dict] = []

    def on_control(sample: object) -> None:
        decoded = decode_sample(str(sample.key_expr), bytes(sample.payload.to_bytes()))  # type: ignore[attr-defined]
        with lock:
            controls.append(dict(decoded.data))

    subscriber = session.declare_subscriber("quadmpc/1/autopilot/status", on_status)
    control_subscriber = session.declare_subscriber("quadmpc/1/autopilot/control", on_control)
    sim_link = UdpMavlinkEndpoint("127.0.0.1", 0, 1, SITL_COMPONENT_ID)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(tmp_path)])}
    autopilot = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "quadmpc",
            "autopilot",
            "--controller",
            "tests.slow_controllers:make_slow",
            "--scenario",
            "hover",
        ]
        + ["--clock", "realtime", "--sim-port", str(sim_link.address[1]), "--no-gcs", "--zenoh-connect", endpoint],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        config = config_from_dict({})
        sim = Simulator(config, np.r_[np.zeros(11), 1.0])
        address = autopilot_address(sim_link, autopilot)
        # 3 s of states at 50 Hz in real time (the autopilot's steps at 1.0 and 1.2 s sleep 0.3 s).
        start = time.monotonic()
        for _ in range(150):
            sim_link.send_to(sim.state_message(), address)
            sim.advance()
            sim_link.wait_readable(0.0)
            list(sim_link.receive())
            time.sleep(max(0.0, start + sim.time_usec * 1e-6 - time.monotonic()))
        # Then silence: the autopilot still publishes its status, at 1 Hz; the test listens until
        # three silent ones came (30 s: far above a loaded machine's 3 s, ended by their arrival).
        deadline = time.monotonic() + 30.0
        while True:
            with lock:
                silent_so_far = sum(1 for r in statuses if not r["link_ok"] and r["states_received"] > 0)
            if silent_so_far >= 3 or time.monotonic() > deadline:
                break  # short of three: the count asserted below says so
            time.sleep(0.05)  # the poll's period, not a wait
    finally:
        autopilot.terminate()
        _, err = autopilot.communicate(timeout=30)
        subscriber.undeclare()
        control_subscriber.undeclare()
        session.close()
        sim_link.close()
    assert autopilot.returncode == 0, err[-2000:]
    with lock:
        rows = list(statuses)
    in_flight = [r for r in rows if r["link_ok"]]
    before = [r for r in rows if not r["link_ok"] and r["states_received"] == 0]
    silent = [r for r in rows if not r["link_ok"] and r["states_received"] > 0]
    # Before the first state: silent since the start, counted from the process's start.
    assert all(r["link_age_s"] >= 1.0 and r["time_usec"] == 0 for r in before)
    assert len(in_flight) >= 12
    # The 0.3 s solve at t = 1.0 s ran past its 50 ms budget, and was still running at 1.2 s: both
    # instants answered on time with hover thrust (the plug-in plans nothing to shift), counted as
    # budget overruns, never as a deadline miss; from 1.4 s the controller flies again.
    assert max(r["deadline_misses"] for r in rows) == 0
    assert in_flight[0]["budget_overruns"] == 0 and in_flight[-1]["budget_overruns"] == 2
    assert in_flight[-1]["worst_overrun_s"] == pytest.approx(0.25, abs=0.05)
    with lock:
        steps = sorted(controls, key=lambda c: c["time_usec"])
    by_time = {round(c["t_s"], 3): c for c in steps}
    assert by_time[1.0]["status"] == by_time[1.2]["status"] == "hover"
    assert "step over its budget of 50 ms" in by_time[1.0]["fault"]
    assert "the previous step is still solving" in by_time[1.2]["fault"]
    assert all(c["status"] == "optimal" for t, c in by_time.items() if t not in (1.0, 1.2))
    assert len(by_time) >= 14
    # Every answer left within its deadline; the fallbacks at the budget.
    assert max(c["step_time_s"] for c in steps) < 0.2
    assert 0.045 <= by_time[1.0]["step_time_s"] < 0.1
    # At a control step, link_age_s is the gap before its state: about a state period (20 ms),
    # except after the sleeping steps, when the states waited behind the controller.
    ages = np.array([r["link_age_s"] for r in in_flight])
    assert np.median(ages) == pytest.approx(0.02, abs=0.015)
    # Silent: one status a second, link_ok false, link_age_s growing past 1 s with the silence.
    assert 2 <= len(silent) <= 5
    silent_ages = [r["link_age_s"] for r in silent]
    assert all(a >= 1.0 for a in silent_ages)
    assert silent_ages == sorted(silent_ages)
    assert silent_ages[-1] == pytest.approx(silent_ages[0] + len(silent_ages) - 1, abs=0.3)
    assert all(r["time_usec"] == silent[0]["time_usec"] for r in silent)  # simulated time stood still
