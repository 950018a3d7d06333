"""The feedback law: a control instant answered from what the controller prepared after its last
step, checked against the full step that runs after the answer.

The independent answer is the controller's own full step at the same state: the law must equal it
(to rounding) wherever it answers, preparing it must leave the controller's flight unchanged to
the bit, and it must refuse states it cannot answer exactly. Over the real processes the record's
`feedback_error` (law minus step, computed by the autopilot) says the same for a real-time flight.
"""

from __future__ import annotations

import math
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from sim_link_harness import autopilot_address

from autopilot.control.linear_mpc import LinearFeedbackLaw, make_lmpc, make_offset_free
from autopilot.control.protocol import ControlStep, FeedbackLaw
from autopilot.control.subsystem_mpc import SubsystemMpc
from autopilot.flight.core import Autopilot
from quadmpc.config import Config, config_from_dict
from quadmpc.integration import rk4_steps
from quadmpc.mavlink_transport import SITL_COMPONENT_ID, UdpMavlinkEndpoint
from quadmpc.scenarios import Reference, make_scenario
from quadmpc.vehicle import ExternalLoads, dynamics, hover_trim
from sitl.service import Simulator

ROOT = Path(__file__).resolve().parent.parent
TS_US = 200_000


def _fly(config: Config, prepare: bool, measure=lambda x, k: x, steps: int = 120):
    """The offset-free MPC on the nonlinear plant under the course's rotor bias along the "MPC"
    path, states as `measure` gives them; with `prepare`, a law prepared after every step and
    tried on the next state before the step. (commands, [(law command, step command)], laws)."""
    scenario = make_scenario("mpc-path", config)
    controller = make_offset_free(config)
    loads = ExternalLoads(rotor_bias=-0.1)
    x = np.zeros(12)
    commands, pairs, prepared = [], [], 0
    law: FeedbackLaw | None = None
    for k in range(steps):
        t_us = k * TS_US
        y = measure(x, k)
        reference = scenario.reference(t_us * 1e-6)
        answer = None if law is None else law.command_for(t_us, y)
        step = controller.step(t_us * 1e-6, y, reference)
        if answer is not None:
            pairs.append((answer, step.rotor_command))
        commands.append(step.rotor_command)
        if prepare:
            law = controller.prepare_feedback(t_us + TS_US, scenario.reference((t_us + TS_US) * 1e-6))
            prepared += law is not None
        x = rk4_steps(lambda s, v: dynamics(config.vehicle, s, v, loads), x, step.rotor_command, 0.2, 10)
    return np.array(commands), pairs, prepared


def test_preparing_laws_leaves_the_flight_unchanged_to_the_bit():
    """Five trial steps before every step, and yet every step's command is what it is without them:
    everything a step writes for the next is saved and restored around the trials."""
    config = Config()
    plain, _, _ = _fly(config, prepare=False)
    with_laws, _, prepared = _fly(config, prepare=True)
    assert prepared > 100
    assert np.array_equal(plain, with_laws)


@pytest.mark.parametrize("solver", ["daqp", "active-set"])
def test_the_law_is_the_step_where_it_answers(solver, monkeypatch):
    """On the path with states quantised as HIL_STATE carries them (float32) and a measurement
    error of 3 mm / 3 mm/s, so that active sets do change between prediction and measurement:
    wherever the law answers (by its margins, or by its prepared QPs) it is the step's command:
    to rounding by its margins, to the solver's tolerance where a QP had to be widened by its
    feasibility tolerance (the autopilot counts more than 1e-6 as a mismatch). Both ways are
    taken, with DAQP and with the hand-written active-set method."""
    config = config_from_dict({"mpc": {"qp_solver": solver}})
    rng = np.random.default_rng(7)
    resolved, solved_qps = [], []
    solve = LinearFeedbackLaw.solved_command
    monkeypatch.setattr(LinearFeedbackLaw, "solved_command", lambda law, x: resolved.append(1) or solve(law, x))
    quick = SubsystemMpc.quick_input
    monkeypatch.setattr(SubsystemMpc, "quick_input", lambda mpc, *a: solved_qps.append(1) or quick(mpc, *a))

    def measured(x, k):
        y = x.astype(np.float32).astype(float)
        y[6:] += rng.normal(0.0, 3e-3, 6)
        return y

    _, pairs, _ = _fly(config, prepare=True, measure=measured)
    assert len(pairs) > 100
    errors = np.array([float(np.max(np.abs(a - b))) for a, b in pairs])
    assert errors.max() < 1e-7
    assert np.median(errors) < 1e-12
    assert 10 <= len(resolved) <= len(pairs) - 10, (len(resolved), len(pairs))  # both ways taken
    # Where some QP's active set changed, only the QPs that need it are solved: the subsystems whose
    # margins still hold answer by their own affine laws (exact there too, as the bound above says).
    assert len(resolved) <= len(solved_qps) < 2 * len(resolved), (len(solved_qps), len(resolved))


def test_the_law_refuses_what_it_cannot_answer_exactly():
    config = Config()
    scenario = make_scenario("mpc-path", config)
    controller = make_offset_free(config)
    x = np.zeros(12)
    reference = scenario.reference(0.0)
    controller.step(0.0, x, reference)
    law = controller.prepare_feedback(TS_US, scenario.reference(TS_US * 1e-6))
    assert law is not None
    here = law.state.copy()
    assert law.command_for(TS_US, here) is not None
    assert law.command_for(TS_US + 1, here) is None  # another instant
    far = here.copy()
    far[9] += 0.06  # 6 cm: beyond the radius
    assert law.command_for(TS_US, far) is None
    nan = here.copy()
    nan[0] = math.nan
    assert law.command_for(TS_US, nan) is None
    # Samples between steps (measurement noise on) change the estimate before the step: no law.
    noisy = config_from_dict({"noise": {"position_m": 0.02}})
    filtered = make_offset_free(noisy)
    filtered.step(0.0, x, reference)
    assert filtered.prepare_feedback(TS_US, scenario.reference(TS_US * 1e-6)) is None


def test_lmpc_without_the_bias_model_answers_far_from_its_prediction_with_the_step():
    """lmpc predicts without the rotor bias: the measured state is centimetres below the
    prediction, and the law leaves those instants to the step rather than extrapolate."""
    config = Config()
    controller = make_lmpc(config)
    scenario = make_scenario("hover", config)
    loads = ExternalLoads(rotor_bias=-0.1)
    x = np.zeros(12)
    x[11] = 1.0
    answered = 0
    law = None
    for k in range(20):
        t_us = k * TS_US
        reference = scenario.reference(t_us * 1e-6)
        if law is not None and law.command_for(t_us, x) is not None:
            answered += 1
        step = controller.step(t_us * 1e-6, x, reference)
        law = controller.prepare_feedback(t_us + TS_US, scenario.reference((t_us + TS_US) * 1e-6))
        x = rk4_steps(lambda s, v: dynamics(config.vehicle, s, v, loads), x, step.rotor_command, 0.2, 10)
    assert answered == 0


def test_the_core_flies_the_law_and_checks_it_against_the_step():
    config = Config()
    scenario = make_scenario("mpc-path", config)
    core = Autopilot(make_offset_free(config), config.autopilot.sample_time_s, hover_trim(config.vehicle))
    core.arm()
    core.fly_reference(scenario.reference)
    x = np.zeros(12)
    first = core.on_state(0, x)
    assert core.answer_from_law(0, x) is None  # nothing prepared yet
    core.prepare_next()
    assert first.step is not None
    predicted = np.asarray(first.step.predicted_states)[1]
    command = core.answer_from_law(TS_US, predicted)
    assert command is not None
    assert np.array_equal(core.held_command(), command)
    assert not core.control_due(TS_US + 20_000)  # held until the next instant, as a step's command
    decision = core.on_state(TS_US, predicted)
    assert decision.step is not None and np.array_equal(decision.rotor_command, command)
    assert decision.feedback_error < 1e-9
    assert np.max(np.abs(decision.step.rotor_command - command)) == pytest.approx(decision.feedback_error)
    # Another reference source (as a ground station's Hold installs one) with the same reference
    # at that instant keeps the law; with another reference it does not.
    following = np.asarray(decision.step.predicted_states)[1]
    core.prepare_next()
    same = scenario.reference(2 * TS_US * 1e-6)
    core.reference_source = lambda _t_s: same
    assert core.answer_from_law(2 * TS_US, following) is not None
    core.on_state(2 * TS_US, following)
    core.prepare_next()
    elsewhere = Reference(np.array([0.0, 0.0, 1.0]), 0.0)
    core.reference_source = lambda _t_s: elsewhere
    assert core.answer_from_law(3 * TS_US, following) is None
    # A new reference (a mode change) drops the law prepared for the old one.
    core.fly_reference(scenario.reference)
    core.on_state(3 * TS_US, following)
    core.prepare_next()
    core.fly_reference(make_scenario("hover", config).reference)
    assert core.answer_from_law(4 * TS_US, following) is None


class _Preparing:
    """A controller whose feedback law is wrong by a known amount, or whose preparation raises."""

    name = "preparing"

    def __init__(self, offset: float, fails: bool = False) -> None:
        self.offset, self.fails = offset, fails

    def step(self, t_s, measured_state, reference):
        return ControlStep(rotor_command=np.full(4, 0.7), status="optimal", iterations=0, solve_time_s=0.0)

    def reset(self) -> None:
        pass

    def prepare_feedback(self, time_usec, reference):
        if self.fails:
            raise RuntimeError("no law today")
        return FeedbackLaw(
            time_usec=time_usec,
            reference=reference.as_vector(),
            state=np.zeros(12),
            command=np.full(4, 0.7 + self.offset),
            gain=np.zeros((4, 12)),
            radius=np.ones(12),
            rotor_bounds=(0.0, 1.5),
            margin=np.zeros(0),
            margin_gain=np.zeros((0, 12)),
        )


def test_the_core_reports_how_far_a_law_was_from_its_step_and_survives_a_failing_one():
    """A plug-in's law 0.05 off its own step: flown (it is the answer), and the decision says
    0.05; a preparation that raises leaves no law, and the step answers."""
    hover = np.full(4, 0.7)
    core = Autopilot(_Preparing(0.05), 0.2, hover)
    core.arm()
    core.fly_reference(make_scenario("hover", Config()).reference)
    core.on_state(0, np.zeros(12))
    core.prepare_next()
    command = core.answer_from_law(TS_US, np.zeros(12))
    assert command is not None and np.allclose(command, 0.75)
    decision = core.on_state(TS_US, np.zeros(12))
    assert np.allclose(decision.rotor_command, 0.75) and decision.feedback_error == pytest.approx(0.05)
    failing = Autopilot(_Preparing(0.0, fails=True), 0.2, hover)
    failing.arm()
    failing.fly_reference(make_scenario("hover", Config()).reference)
    failing.on_state(0, np.zeros(12))
    failing.prepare_next()
    assert failing.answer_from_law(TS_US, np.zeros(12)) is None
    decision = failing.on_state(TS_US, np.zeros(12))
    assert decision.step is not None and math.isnan(decision.feedback_error)


@pytest.mark.slow
def test_realtime_flight_with_the_law_off_answers_every_instant_with_the_step(tmp_path: Path) -> None:
    """`[autopilot] feedback_law = false`: sitl and autopilot as processes over UDP, 4 s of the path
    in real time, and no control instant is answered by a law (the record's `feedback_error` is
    NaN throughout). With the law on (the default) the real-time path flight of
    tests/test_sitl_autopilot.py checks its answers against their steps."""
    config = tmp_path / "c.toml"
    config.write_text("[autopilot]\nfeedback_law = false\n")
    common = ["--config", str(config), "--scenario", "mpc-path", "--controller", "offset-free"]
    common += ["--duration", "4", "--clock", "realtime", "--speed", "1", "--no-telemetry"]
    sitl = subprocess.Popen(
        [sys.executable, "-m", "sitl", "--sim-port", "0", *common],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
        text=True,
        cwd=ROOT,
    )
    assert sitl.stdout is not None
    port = re.search(r"udp:127\.0\.0\.1:(\d+)", sitl.stdout.readline())
    assert port is not None
    autopilot = subprocess.Popen(
        [sys.executable, "-m", "autopilot", "--sim-port", port.group(1), *common, "--record", str(tmp_path / "a.npz")],
        stderr=subprocess.DEVNULL,
        cwd=ROOT,
    )
    try:
        assert sitl.wait(120) == 0
    finally:
        autopilot.send_signal(signal.SIGTERM)
        autopilot.wait(30)
        sitl.kill()
    with np.load(tmp_path / "a.npz") as record:
        error = np.asarray(record["feedback_error"], dtype=float)
        steps = len(record["time_usec"])
    assert steps >= 18 and not np.isfinite(error).any()


@pytest.mark.slow
def test_a_step_running_late_behind_its_laws_answer_is_not_answered_again(tmp_path: Path) -> None:
    """Real time over UDP (the test is the simulator, 50 Hz): the law answers the instant at 1.0 s
    and its step then sleeps 0.3 s, past the 50 ms budget. That instant gets one answer, the law's;
    the states arriving during the sleep are answered by the alarm's stand-in with the law's
    command held (not hover, not a fallback); no budget overrun or deadline miss is counted (the
    answer was on time), and the record shows the law's answers 0.01 off their steps."""
    sim_link = UdpMavlinkEndpoint("127.0.0.1", 0, 1, SITL_COMPONENT_ID)
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(ROOT), str(tmp_path)])}
    autopilot = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "autopilot",
            "--controller",
            "tests.slow_controllers:make_slow_with_law",
            "--scenario",
            "hover",
        ]
        + ["--clock", "realtime", "--sim-port", str(sim_link.address[1]), "--no-gcs", "--no-telemetry"]
        + ["--record", str(tmp_path / "a.npz")],
        cwd=tmp_path,
        env=env,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    answers: dict[int, list[np.ndarray]] = {}
    try:
        config = Config()
        hover = hover_trim(config.vehicle)
        sim = Simulator(config, np.r_[np.zeros(11), 1.0])
        address = autopilot_address(sim_link, autopilot)
        start = time.monotonic()
        for _ in range(100):  # 2 s of states
            sim_link.send_to(sim.state_message(), address)
            sim.advance()
            while True:
                for message, _sender in sim_link.receive():
                    if message.get_type() == "HIL_ACTUATOR_CONTROLS":
                        answers.setdefault(message.time_usec, []).append(np.array(message.controls[:4]) * 1.5)
                pause = start + sim.time_usec * 1e-6 - time.monotonic()
                if pause <= 0:
                    break
                sim_link.wait_readable(pause)
    finally:
        autopilot.terminate()
        _, err = autopilot.communicate(timeout=30)
        sim_link.close()
    assert autopilot.returncode == 0, err[-2000:]
    law = hover + 0.01
    late = 1_000_000
    assert len(answers[late]) == 1 and np.allclose(answers[late][0], law, atol=1e-6), answers[late]
    # Until the next control instant (1.2 s, which finds the step still solving: a fallback, as
    # without a law) the stand-in answered the states that came during the sleep, with the law's.
    during = [t for t in answers if late < t < late + 200_000]
    assert len(during) >= 5, sorted(answers)
    assert all(np.allclose(a, law, atol=1e-6) for t in during for a in answers[t]), {t: answers[t] for t in during}
    with np.load(tmp_path / "a.npz") as record:
        counters = {k.removeprefix("counter_"): int(record[k]) for k in record.files if k.startswith("counter_")}
        error = np.asarray(record["feedback_error"], dtype=float)
    assert counters["budget_overruns"] == 0 and counters["deadline_misses"] == 0, counters
    assert counters["feedback_answers"] >= 8 and counters["feedback_mismatches"] == counters["feedback_answers"]
    assert np.allclose(error[np.isfinite(error)], 0.01)
    assert "feedback law's answer was 0.01 off" in err


def test_a_retune_heard_after_a_laws_answer_waits_for_that_instants_step(tmp_path: Path) -> None:
    """Real time over UDP, the test the simulator (ground plane) and the ground station: a state
    at every control instant, each answered by the law where it applies; the vehicle armed, sent
    up to 30 m, and MPC_R set to ten times its value during the climb. The rebuilt controller is
    swapped in after the step of the instant at which it was heard, so every law's answer is
    checked against the step of the controller that prepared it: the record shows the law
    answering before and after the retune, and never off its step. (Swapped in before that step,
    the old tuning's law is checked against the new tuning's step: a mismatch, 5 runs in 5.)"""
    from gcs_harness import GcsClient, Heartbeats

    from quadmpc.mavlink_transport import free_udp_port
    from quadmpc.mavlink_transport import mavlink2 as m

    sim_link = UdpMavlinkEndpoint("127.0.0.1", 0, 1, SITL_COMPONENT_ID)
    gcs_port = free_udp_port()
    autopilot = subprocess.Popen(
        [sys.executable, "-m", "autopilot", "--controller", "offset-free", "--clock", "realtime"]
        + ["--sim-port", str(sim_link.address[1]), "--no-telemetry", "--record", str(tmp_path / "a.npz")]
        + ["--gcs-port", str(gcs_port), "--api-port", str(free_udp_port())],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.PIPE,
        text=True,
    )
    client = GcsClient(gcs_port)
    config = Config()
    sim = Simulator(config, np.zeros(12), ground=True)
    rebuilt_at: int | None = None
    armed = False

    def fly_one_instant(address, instant: int) -> None:
        """One state (a control instant) out, its answer flown for Ts."""
        nonlocal rebuilt_at, armed
        sent = sim.time_usec
        sim_link.send_to(sim.state_message(), address)
        answer = None
        wait_until = time.monotonic() + 2.0
        while answer is None and time.monotonic() < wait_until:
            sim_link.wait_readable(0.05)
            for message, _sender in sim_link.receive():
                if message.get_type() == "HIL_ACTUATOR_CONTROLS" and message.time_usec == sent:
                    answer = message
        assert answer is not None, f"no answer to the state at {sent} us"
        sim.held_command = np.array(answer.controls[:4]) * 1.5
        sim.motors_running = bool(answer.mode & m.MAV_MODE_FLAG_SAFETY_ARMED)
        for _ in range(round(TS_US / sim.period_us)):
            sim.advance()
        while (reply := client.conn.recv_match(type=["STATUSTEXT", "COMMAND_ACK"], blocking=False)) is not None:
            if reply.get_type() == "COMMAND_ACK" and reply.command == 400:
                armed = armed or reply.result == m.MAV_RESULT_ACCEPTED
            elif reply.get_type() == "STATUSTEXT" and "rebuilt" in reply.text and rebuilt_at is None:
                rebuilt_at = sent
        time.sleep(0.03)  # a state every 30 ms of wall time: the rebuild's trial runs meanwhile

    try:
        address = autopilot_address(sim_link, autopilot)
        with Heartbeats(client):
            instant = 0
            while not armed:  # until the link is healthy and the vehicle arms
                assert instant < 50, "the vehicle did not arm"
                if instant % 5 == 4:
                    client.mav.command_long_send(1, 1, 400, 0, 1, 0, 0, 0, 0, 0, 0)
                fly_one_instant(address, instant)
                instant += 1
            client.mav.command_long_send(1, 1, 22, 0, 0, 0, 0, math.nan, 0, 0, 30.0)
            for _ in range(10):  # into the climb
                fly_one_instant(address, instant)
                instant += 1
            client.mav.param_set_send(1, 1, b"MPC_R", 10.0 * config.mpc.r, m.MAV_PARAM_TYPE_REAL32)
            after = 0
            while after < 30:
                assert instant < 400, "no rebuild"
                fly_one_instant(address, instant)
                instant += 1
                after += rebuilt_at is not None
    finally:
        client.conn.close()
        autopilot.terminate()
        _, err = autopilot.communicate(timeout=30)
        sim_link.close()
    assert autopilot.returncode == 0, err[-2000:]
    assert rebuilt_at is not None and "swapped in" in err, err[-2000:]
    with np.load(tmp_path / "a.npz") as record:
        counters = {k.removeprefix("counter_"): int(record[k]) for k in record.files if k.startswith("counter_")}
        error = np.asarray(record["feedback_error"], dtype=float)
        times = np.asarray(record["time_usec"])
    by_law = np.isfinite(error)
    assert by_law[times < rebuilt_at].sum() >= 10 and by_law[times > rebuilt_at].sum() >= 10, (by_law, rebuilt_at)
    assert counters["feedback_mismatches"] == 0 and np.max(error[by_law]) < 1e-6, np.nanmax(error)
