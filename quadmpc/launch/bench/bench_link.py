"""The simulator link: lockstep real-time factor of the whole loop against the bare link, and
real-time latency from HIL_STATE out to the answering HIL_ACTUATOR_CONTROLS in.

Peers measured in the same run:
- the bare link: two processes exchanging the same number of HIL_STATE / HIL_ACTUATOR_CONTROLS
  round trips with no physics and no controller (the ceiling lockstep could reach);
- the parts of one state period measured in-process (physics, HIL_STATE encoding, decoding,
  controller step), to say where the rest of the time goes.
"""

from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np
from numpy.typing import NDArray

if TYPE_CHECKING:
    from quadmpc.mavlink_transport import Address, UdpMavlinkEndpoint

ROOT = Path(__file__).resolve().parents[3]  # the checkout holding the packages
if str(ROOT) not in sys.path:
    # Run as a script, this checkout's packages must win over any installed copy (the subprocesses
    # get the same through PYTHONPATH).
    sys.path.insert(0, str(ROOT))


def _env() -> dict[str, str]:
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), os.environ.get("PYTHONPATH", "")])}


def echo_peer(port: int) -> None:
    """The bare autopilot: answer every HIL_STATE at once with fixed controls (run in a subprocess)."""
    from autopilot.mavlink.hil_link import actuator_controls_message
    from quadmpc.mavlink_transport import UdpMavlinkEndpoint, prepare_for_real_time

    link = UdpMavlinkEndpoint("127.0.0.1", 0, 1, 1)
    command = np.full(4, 0.7)
    target = ("127.0.0.1", port)
    prepare_for_real_time()  # as the autopilot's process does before its loop
    link.send_frame(b"hello", target)
    while True:
        link.wait_readable(1.0)
        for message, sender in link.receive():
            if message.get_type() == "HIL_STATE":
                link.send_to(actuator_controls_message(message.time_usec, command, True, True), sender)


@contextmanager
def _bare_link() -> Iterator[tuple[UdpMavlinkEndpoint, Address, Any]]:
    """The bare simulator's side (in a subprocess, as the sitl is): its link, the address of the
    echo_peer it starts (learnt from the peer's hello), and the HIL_STATE it sends; the process set
    up as the sitl's is before its loop. The peer is killed on leaving."""
    from quadmpc.mavlink_transport import UdpMavlinkEndpoint, mavlink2, prepare_for_real_time

    link = UdpMavlinkEndpoint("127.0.0.1", 0, 1, 25)
    peer = subprocess.Popen(
        [sys.executable, "-c", f"from quadmpc.launch.bench.bench_link import echo_peer; echo_peer({link.address[1]})"],
        env=_env(),
        cwd=ROOT,
    )
    try:
        address = None
        while address is None:
            link.wait_readable(5.0)
            for datagram_sender in _raw(link):
                address = datagram_sender
        state = mavlink2.MAVLink_hil_state_message(
            0, 0, 0, 0, 0, 0, 0, 465191000, 65668000, 400000, 0, 0, 0, 0, 0, -1000
        )
        prepare_for_real_time()
        yield link, address, state
    finally:
        peer.kill()
        peer.wait()
        link.close()


def bare_driver(count: int) -> None:
    """The bare simulator: `count` lockstep round trips with an echo_peer; prints the wall
    seconds they took."""
    with _bare_link() as (link, address, state):
        started = time.perf_counter()
        for k in range(count):
            state.time_usec = k * 20_000
            link.send_to(state, address)
            answered = False
            while not answered:
                link.wait_readable(1.0)
                answered = any(
                    m.get_type() == "HIL_ACTUATOR_CONTROLS" and m.time_usec == state.time_usec
                    for m, _ in link.receive()
                )
        print(time.perf_counter() - started, flush=True)


def bare_realtime_driver(count: int, period_s: float) -> None:
    """The bare simulator in real time: a HIL_STATE every `period_s` of wall time, as the
    real-time sitl sends them, each answered by an echo_peer; waits between states as the sitl
    does (select until the period's end), with the CPU wake-up request the real-time sitl holds
    by default. Prints each answer's latency (s; nan: none within its period)."""
    from quadmpc.config import SitlSettings
    from quadmpc.mavlink_transport import hold_cpu_wakeup_latency

    wakeup_request, _ = hold_cpu_wakeup_latency(SitlSettings().cpu_wakeup_latency_us)
    try:
        with _bare_link() as (link, address, state):
            latencies = []
            tick = time.monotonic()
            for k in range(count):
                state.time_usec = (k + 1) * round(period_s * 1e6)
                frame = link.pack(state)
                sent = time.monotonic()
                link.send_frame(frame, address)
                latency = math.nan
                deadline = tick + period_s
                while (now := time.monotonic()) < deadline:
                    if link.wait_readable(deadline - now):
                        # Read whatever came (so a stray datagram never makes the wait spin).
                        if any(m.time_usec == state.time_usec for m, _ in link.receive()) and math.isnan(latency):
                            latency = time.monotonic() - sent
                latencies.append(latency)
                tick = deadline
            print(" ".join(repr(v) for v in latencies), flush=True)
    finally:
        if wakeup_request is not None:
            wakeup_request.close()


def bare_realtime_latency_ms(duration_s: float, period_s: float = 0.02) -> dict[str, float]:
    """The bare link in real time, in fresh processes: p50, p99 and max of HIL_STATE out -> answer
    in (ms) over `duration_s` of states every `period_s`: what the machine itself costs an answer
    that does no work (the floor under the flights' latencies, measured in the same run)."""
    count = round(duration_s / period_s)
    driver = subprocess.run(
        [
            sys.executable,
            "-c",
            "from quadmpc.launch.bench.bench_link import bare_realtime_driver;"
            f" bare_realtime_driver({count}, {period_s})",
        ],
        env=_env(),
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=duration_s * 3 + 60,
        check=True,
    )
    latency_ms = np.array([float(v) for v in driver.stdout.split()]) * 1e3
    answered = latency_ms[np.isfinite(latency_ms)]
    return {
        "p50": float(np.percentile(answered, 50)),
        "p99": float(np.percentile(answered, 99)),
        "max": float(np.max(answered)),
        "unanswered_in_period": int(np.sum(~np.isfinite(latency_ms))),
        "states": int(latency_ms.size),
    }


def bare_link_round_trips(count: int) -> float:
    """Wall seconds for `count` lockstep round trips between two processes, nothing else: both
    fresh processes set up as the sitl and the autopilot are (not this one, which holds the
    flights' records), exchanging the same messages through the same codec and sockets."""
    driver = subprocess.run(
        [sys.executable, "-c", f"from quadmpc.launch.bench.bench_link import bare_driver; bare_driver({count})"],
        env=_env(),
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        check=True,
    )
    return float(driver.stdout.strip().splitlines()[-1])


def _raw(link: UdpMavlinkEndpoint) -> Iterator[Address]:
    while True:
        try:
            _data, sender = link.sock.recvfrom(65535)
        except BlockingIOError:
            return
        yield sender


REALTIME_PRIORITY = 10
"""The SCHED_FIFO priority of the last real-time flight (the configuration's default is off)."""
REALTIME_FLIGHTS = (
    ("", 0, True, 0.001),
    ("_no_feedback_law", 0, False, 0.001),
    ("_no_grace", 0, True, 0.0),
    ("_sched_fifo", REALTIME_PRIORITY, True, 0.001),
)
"""The real-time flights (result keys' suffix, SCHED_FIFO priority, feedback law, answer grace):
the defaults; the step answering every control instant itself (the feedback law's peer, in the
same run); no grace after the answer (its peer); SCHED_FIFO."""


def fly_parts(
    duration_s: float,
    clock: str,
    speed: float = 1.0,
    realtime_priority: int = 0,
    feedback_law: bool = True,
    answer_grace_s: float = 0.001,
) -> tuple[dict[str, NDArray[Any]], dict[str, NDArray[Any]]]:
    """sitl + autopilot (offset-free, MPC path) as processes, both loops at `realtime_priority`
    (SCHED_FIFO where the OS allows it; 0: ordinary time sharing), the autopilot answering from its
    feedback law or not (`[autopilot] feedback_law`); both records as dicts of arrays."""
    work = Path(tempfile.mkdtemp(prefix="quadmpc-bench-link-"))
    config = work / "priority.toml"
    config.write_text(
        f"[autopilot]\nrealtime_priority = {realtime_priority}\nfeedback_law = {str(feedback_law).lower()}\n"
        f"answer_grace_s = {answer_grace_s}\n"
        f"[sitl]\nrealtime_priority = {realtime_priority}\n"
    )
    common = [
        "--config",
        str(config),
        "--scenario",
        "mpc-path",
        "--controller",
        "offset-free",
        "--duration",
        str(duration_s),
        "--clock",
        clock,
        "--speed",
        str(speed),
        "--no-telemetry",
    ]
    sitl = subprocess.Popen(
        [sys.executable, "-m", "sitl", "--sim-port", "0", *common, "--record", str(work / "s.npz")],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        env=_env(),
        cwd=ROOT,
    )
    assert sitl.stdout is not None  # stdout=PIPE
    line = sitl.stdout.readline()
    found = re.search(r"udp:127\.0\.0\.1:(\d+)", line)
    if found is None:
        sitl.kill()
        raise RuntimeError(f"sitl did not announce its port: {line!r}")
    port = found.group(1)
    autopilot = subprocess.Popen(
        [sys.executable, "-m", "autopilot", "--sim-port", port, *common, "--record", str(work / "a.npz")],
        stderr=subprocess.DEVNULL,
        env=_env(),
        cwd=ROOT,
    )
    try:
        sitl.wait(600)
    finally:
        autopilot.send_signal(signal.SIGTERM)
        autopilot.wait(30)
        sitl.kill()
    with np.load(work / "s.npz") as s, np.load(work / "a.npz") as a:
        return {k: s[k] for k in s.files}, {k: a[k] for k in a.files}


def in_process_costs(states: int) -> dict[str, float]:
    """Median microseconds per state period of each part of the loop, measured in this process."""
    from autopilot.mavlink.hil_link import course_state, hil_state_fields
    from quadmpc.config import config_from_dict
    from quadmpc.mavlink_transport import MavlinkCodec
    from quadmpc.options import DEFAULT_BIAS
    from quadmpc.scenarios import make_scenario
    from sitl.service import Simulator

    config = config_from_dict({"disturbance": {"rotor_bias": DEFAULT_BIAS}})
    sim = Simulator(config, make_scenario("mpc-path").initial_state)
    sim.held_command[:] = 0.7
    out, back = MavlinkCodec(1, 25), MavlinkCodec(1, 1)
    times: dict[str, list[float]] = {"physics": [], "encode": [], "decode": []}
    for _ in range(states):
        t0 = time.perf_counter()
        frame = out.pack(sim.state_message())
        t1 = time.perf_counter()
        [message] = back.parse_datagram(frame)
        course_state(hil_state_fields(message), config.link.home)
        t2 = time.perf_counter()
        sim.advance()
        t3 = time.perf_counter()
        times["encode"].append(t1 - t0)
        times["decode"].append(t2 - t1)
        times["physics"].append(t3 - t2)
    return {k: float(np.median(v) * 1e6) for k, v in times.items()}


PAIRS = 5
"""Lockstep flights and bare links measured back to back, in pairs: on a shared machine the bare
link alone moved from 44 to 270 us a round trip between runs minutes apart, so each ratio is of a
flight and the bare link around it (the mean of one run just before and one just after), and the
medians are reported. Five, not three: the pairs of one run spread from 0.43 to 0.62 (three runs
of 3 pairs each on this VM), and the median of three moved with a single slow pair."""


def run(quick: bool = False) -> dict[str, Any]:
    from quadmpc.config import SitlSettings

    duration = 10.0 if quick else 40.0
    pairs = []
    states = int(round(duration * SitlSettings().state_rate_hz))
    for _ in range(1 if quick else PAIRS):
        # The bare link just before and just after the flight, their mean its peer: on this VM the
        # bare link alone moves by 2x within seconds, and one measurement on one side of the
        # flight made single pairs read 0.37 or 1.13.
        before = bare_link_round_trips(states)
        s, a = fly_parts(duration, "lockstep")
        states = int(len(s["time_usec"]))
        bare_s = 0.5 * (before + bare_link_round_trips(states))
        pairs.append((float(s["flight_wall_s"]) / bare_s, s, a))
    # The pair with the median ratio speaks for all: its walls, its records' breakdown.
    pairs.sort(key=lambda pair: pair[0])
    ratios = [1.0 / p[0] for p in pairs]
    _, s, a = pairs[len(pairs) // 2]
    states = int(len(s["time_usec"]))
    loop_wall = float(s["flight_wall_s"])
    bare_wall = loop_wall / pairs[len(pairs) // 2][0]
    costs = in_process_costs(200 if quick else 500)
    controller_s = float(np.sum(a["step_wall_s"]))
    per_state_us = {k: v for k, v in costs.items()}
    accounted = {
        "physics_s": per_state_us["physics"] * states * 1e-6,
        "encode_hil_state_s": per_state_us["encode"] * states * 1e-6,
        "decode_hil_state_s": per_state_us["decode"] * states * 1e-6,
        "controller_s": controller_s,
        "bare_link_s": bare_wall,
    }
    # One state period of the loop, from the records: the round trip the sitl waits for (state
    # out -> answer in; at control instants it holds the controller's step), and the sitl's own
    # part between an answer and the next state (physics, encoding, record, sending).
    latency_s = np.asarray(s["answer_latency_s"], dtype=float)[1:]
    at_control = control_instants(s, a)
    answered_s = latency_s[np.isfinite(latency_s)]
    period_us = {
        "round_trip_held": float(np.median(latency_s[~at_control & np.isfinite(latency_s)]) * 1e6),
        "round_trip_control": float(np.median(latency_s[at_control & np.isfinite(latency_s)]) * 1e6),
        "controller_step": float(np.median(a["step_wall_s"]) * 1e6),
        "sitl_between": (loop_wall - float(np.sum(answered_s))) / states * 1e6,
        "bare_round_trip": bare_wall / states * 1e6,
    }
    result: dict[str, Any] = {
        "loop_period_us": period_us,
        "simulated_s": duration,
        "states": states,
        "lockstep_wall_s": loop_wall,
        "lockstep_real_time_factor": duration / loop_wall,
        "bare_link_round_trips_per_s": states / bare_wall,
        "bare_link_real_time_factor": duration / bare_wall,
        "ratio_loop_to_bare_link": (duration / loop_wall) / (duration / bare_wall),
        "ratios_of_pairs": sorted(ratios),
        "per_state_us": per_state_us,
        "where_the_time_goes_s": accounted,
        "unaccounted_s": loop_wall - sum(accounted.values()),
    }
    rt_duration = 5.0 if quick else 40.0  # 200 control instants: the p99 is not the second-worst
    result["bare_realtime_latency_ms"] = bare_realtime_latency_ms(rt_duration)
    for suffix, priority, law, grace in REALTIME_FLIGHTS:
        s_rt, a_rt = fly_parts(rt_duration, "realtime", 1.0, priority, law, grace)
        result.update({f"{k}{suffix}": v for k, v in realtime_latency(s_rt, a_rt).items()})

    print(
        f"   lockstep, MPC path {duration:.0f} s, offset-free: {loop_wall:.2f} s wall, "
        f"real-time factor {result['lockstep_real_time_factor']:.1f}"
    )
    print(
        f"   bare link, same {states} round trips: {bare_wall:.3f} s, {result['bare_link_round_trips_per_s']:.0f}/s, "
        f"real-time factor {result['bare_link_real_time_factor']:.0f}; loop / bare = "
        f"{result['ratio_loop_to_bare_link']:.3f} (median of {len(ratios)} flights, each against the bare link"
        f" just before and after it:"
        f" {', '.join(f'{r:.3f}' for r in sorted(ratios))})"
    )
    print(
        "   per state period (median us): "
        + ", ".join(f"{k} {v:.0f}" for k, v in per_state_us.items())
        + f"; controller total {controller_s:.2f} s"
    )
    print(
        f"   loop per state (median us): round trip held {period_us['round_trip_held']:.0f}, at control"
        f" instants {period_us['round_trip_control']:.0f} (controller step {period_us['controller_step']:.0f});"
        f" sitl between answer and next state {period_us['sitl_between']:.0f} (mean); bare round trip"
        f" {period_us['bare_round_trip']:.0f} (mean)"
    )
    print(
        "   where the lockstep wall time goes (s): "
        + ", ".join(f"{k} {v:.2f}" for k, v in accounted.items())
        + f", rest {result['unaccounted_s']:.2f}"
    )
    bare_rt = result["bare_realtime_latency_ms"]
    print(
        f"   bare link in real time, {rt_duration:.0f} s of states every 20 ms answered at once (no physics, no"
        f" controller): p50 {bare_rt['p50']:.2f} ms, p99 {bare_rt['p99']:.2f} ms, max {bare_rt['max']:.2f} ms"
    )
    for suffix, priority, law, grace in REALTIME_FLIGHTS:
        how = (
            (f"SCHED_FIFO {priority}" if priority else "time sharing")
            + (", feedback law" if law else ", the step answering (no feedback law)")
            + (f", {grace * 1e3:g} ms grace" if grace else ", no grace after the answer")
        )
        lat = result[f"realtime_latency_ms{suffix}"]
        answers = result[f"feedback_law{suffix}"]
        print(
            f"   realtime x1, {rt_duration:.0f} s, {how}: HIL_STATE out -> actuator in p50 {lat['p50']:.2f} ms, "
            f"p99 {lat['p99']:.2f} ms, max {lat['max']:.2f} ms (control instants p50 "
            f"{result[f'realtime_latency_control_instants_ms{suffix}']['p50']:.2f} p99 "
            f"{result[f'realtime_latency_control_instants_ms{suffix}']['p99']:.2f} ms, held-command states p99 "
            f"{result[f'realtime_latency_held_command_ms{suffix}']['p99']:.2f} ms); law answers "
            f"{answers['answers']} of {answers['control_steps']}, worst {answers['worst_error']:.1e} off the step"
        )
    return result


def control_instants(sitl_record: dict[str, NDArray[Any]], autopilot_record: dict[str, NDArray[Any]]) -> NDArray[Any]:
    """Which of the sitl's states after its first (the start handshake) the autopilot took a control
    step on: its record's times, not the grid of Ts (a state missed at the start, or superseded
    later, moves the autopilot's instants off t = k Ts, and the grid then counts held states)."""
    return np.isin(np.asarray(sitl_record["time_usec"])[1:], np.asarray(autopilot_record["time_usec"]))


def realtime_latency(
    sitl_record: dict[str, NDArray[Any]], autopilot_record: dict[str, NDArray[Any]]
) -> dict[str, dict[str, float]]:
    """HIL_STATE out -> actuator in, from the sitl's record: every state, control instants, held ones."""
    latency_ms = np.asarray(sitl_record["answer_latency_s"], dtype=float)[1:] * 1e3  # row 0: the start handshake
    control_rows = control_instants(sitl_record, autopilot_record)
    answered = latency_ms[np.isfinite(latency_ms)]
    ctl = latency_ms[control_rows & np.isfinite(latency_ms)]
    hold = latency_ms[~control_rows & np.isfinite(latency_ms)]
    return {
        "realtime_latency_ms": {
            "p50": float(np.percentile(answered, 50)),
            "p99": float(np.percentile(answered, 99)),
            "max": float(np.max(answered)),
            "unanswered_in_period": int(np.sum(~np.isfinite(latency_ms))),
        },
        "realtime_latency_control_instants_ms": {
            "p50": float(np.percentile(ctl, 50)),
            "p99": float(np.percentile(ctl, 99)),
        },
        "realtime_latency_held_command_ms": {
            "p50": float(np.percentile(hold, 50)),
            "p99": float(np.percentile(hold, 99)),
        },
        "feedback_law": feedback_law_answers(autopilot_record),
    }


def feedback_law_answers(autopilot_record: dict[str, NDArray[Any]]) -> dict[str, Any]:
    """How many control instants the feedback law answered, and its worst difference from the step."""
    error = np.asarray(autopilot_record.get("feedback_error", np.zeros(0)), dtype=float)
    used = error[np.isfinite(error)]
    return {
        "control_steps": int(len(autopilot_record["time_usec"])),
        "answers": int(len(used)),
        "worst_error": float(used.max()) if len(used) else 0.0,
    }


if __name__ == "__main__":
    run(quick="--quick" in sys.argv)
