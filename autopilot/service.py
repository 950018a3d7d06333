"""The autopilot process: the shell that wires the layers to sockets and clocks.

The layers: the controller (`autopilot.control`, built through the registry), the `Autopilot`
core (`autopilot.flight.core`: mode, armed state, schedule), and the MAVLink side
(`autopilot.mavlink`: the HIL link's messages, the ground-control and API links).

`AutopilotService` owns the simulator-link socket: it sends a HEARTBEAT every second (which is
also how the simulator learns where to send), decodes each HIL_STATE through the one frames
module, answers every state with the current command, re-sends the same answer to a re-sent
state, and rejects (and counts) states with NaN or infinite fields, states whose time does not
increase, and messages from another system id. A state whose time jumps back by more than
RESTART_BACKSTEP_US (or back to 0) is a simulator restart: the controller is reset and the
schedule starts again.
"""

from __future__ import annotations

import dataclasses
import math
import socket
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TextIO

import numpy as np

from autopilot.flight.core import Autopilot, Decision
from autopilot.mavlink.gcs_link import FlightIntent, apply_intent
from autopilot.mavlink.hil_link import actuator_controls_message, autopilot_heartbeat, course_state, hil_state_fields
from autopilot.realtime import BudgetAccount, BudgetedController, StepAlarm
from quadmpc.config import Config
from quadmpc.flight_record import DISTURBANCE_AXES
from quadmpc.mavlink_transport import (
    AUTOPILOT_COMPONENT_ID,
    Address,
    CollectorPace,
    UdpMavlinkEndpoint,
    prepare_for_real_time,
)
from quadmpc.service_shell import StopFlag, StopRequested, open_telemetry, save_record
from quadmpc.vehicle import N_ROTORS, N_STATES, FloatArray

RESTART_BACKSTEP_US = 1_000_000
"""A HIL_STATE more than this far back in time (or at time 0) means the simulator restarted."""
HEARTBEAT_PERIOD_S = 1.0
SUBSYSTEM_STATUS_CODE = {"optimal": 0, "soft": 1, "lqr": 2, "shifted": 3, "hover": 4}
"""The telemetry schema's codes of a subsystem's law."""
SILENT_STATUS_PERIOD_S = 1.0
"""With no state arriving, the status topic is still published this often (link_ok false)."""
FAULTS_LOGGED = 5
"""The first few controller faults are logged with their reason; the rest are counted."""
FEEDBACK_MISMATCH = 1e-6
"""A feedback law's answer further than this from its step's command (rotor units, max over the
rotors) is counted and logged: the law is exact where it answers, so this would be a defect."""
STAND_IN_PERIOD_S = 0.0005
"""While a late step still solves, the alarm handler looks for states to answer this often (s)."""


@dataclass
class AutopilotCounters:
    states: int = 0
    repeated_states: int = 0
    """The same state again (the simulator re-sent it): answered again with the same command."""
    invalid_states: int = 0
    """HIL_STATE with NaN or infinite fields, ignored."""
    non_increasing_states: int = 0
    """HIL_STATE older than the last one (but not a restart), ignored."""
    simulator_restarts: int = 0
    superseded_states: int = 0
    """States that a newer one overtook while the autopilot was busy: not answered."""
    control_steps: int = 0
    fallbacks: int = 0
    deadline_misses: int = 0
    """Control steps whose wall time (state in -> answer out) exceeded the control period Ts."""
    foreign_states: int = 0
    """HIL_STATE from an address other than the simulator this autopilot connects to: dropped."""
    controller_faults: int = 0
    """Steps where the controller raised or returned an unusable command: hover flown instead."""
    feedback_answers: int = 0
    """Real time: control instants answered by the prepared feedback law before their step ran."""
    feedback_mismatches: int = 0
    """Of those, answers the step that followed disagreed with by more than FEEDBACK_MISMATCH."""


@dataclass
class AutopilotRecord:
    """One row per control step."""

    time_usec: list[int] = field(default_factory=list)
    reference: list[FloatArray] = field(default_factory=list)
    rotor_command: list[FloatArray] = field(default_factory=list)
    step_wall_s: list[float] = field(default_factory=list)
    iterations: list[int] = field(default_factory=list)
    status: list[str] = field(default_factory=list)
    measured: list[FloatArray] = field(default_factory=list)
    estimate: list[FloatArray] = field(default_factory=list)
    disturbance_estimate: list[FloatArray] = field(default_factory=list)
    subsystem_inputs: list[FloatArray] = field(default_factory=list)
    target_state: list[FloatArray] = field(default_factory=list)
    feedback_error: list[float] = field(default_factory=list)
    """How far the feedback law's answer was from the step's own command (NaN: the step answered)."""
    events: list[str] = field(default_factory=list)

    def add(self, time_usec: int, measured: FloatArray, decision: Decision, wall_s: float) -> None:
        step = decision.step
        assert step is not None and decision.reference is not None
        self.time_usec.append(time_usec)
        self.reference.append(decision.reference.as_vector())
        self.rotor_command.append(np.asarray(decision.rotor_command, dtype=float))
        self.feedback_error.append(decision.feedback_error)
        self.step_wall_s.append(wall_s)
        self.iterations.append(int(step.iterations))
        self.status.append(str(step.status))
        self.measured.append(np.asarray(measured, dtype=float))
        nan12 = np.full(N_STATES, np.nan)
        self.estimate.append(nan12 if step.state_estimate is None else np.asarray(step.state_estimate, dtype=float))
        self.target_state.append(nan12 if step.target_state is None else np.asarray(step.target_state, dtype=float))
        self.disturbance_estimate.append(np.array([step.disturbance_estimate.get(a, np.nan) for a in DISTURBANCE_AXES]))
        self.subsystem_inputs.append(np.array([step.subsystem_inputs.get(a, np.nan) for a in DISTURBANCE_AXES]))

    def save(self, path: str | Path, counters: dict[str, int], controller: str) -> None:
        n = len(self.time_usec)

        def rows(values: list[FloatArray], width: int) -> np.ndarray:
            return np.asarray(values, dtype=float).reshape(n, width)

        arrays: dict[str, Any] = {
            "controller": np.asarray(controller),
            "time_usec": np.asarray(self.time_usec, dtype=np.int64),
            "reference": rows(self.reference, 4),
            "rotor_command": rows(self.rotor_command, N_ROTORS),
            "step_wall_s": np.asarray(self.step_wall_s, dtype=float),
            "iterations": np.asarray(self.iterations, dtype=float),
            "status": np.asarray(self.status, dtype=str),
            "measured": rows(self.measured, N_STATES),
            "estimate": rows(self.estimate, N_STATES),
            "target_state": rows(self.target_state, N_STATES),
            "disturbance_estimate": rows(self.disturbance_estimate, 4),
            "subsystem_inputs": rows(self.subsystem_inputs, 4),
            "feedback_error": np.asarray(self.feedback_error, dtype=float),
            "events": np.asarray(self.events, dtype=str),
        }
        save_record(path, arrays, counters)


@dataclass(frozen=True)
class AutopilotOptions:
    scenario: str | None = None
    """Arm and fly this scenario's reference; None: wait disarmed for a ground station."""
    target: tuple[float, float, float, float] | None = None
    lockstep: bool = True
    sim_host: str = "127.0.0.1"
    sim_port: int = 4560
    bind_host: str = "127.0.0.1"
    bind_port: int = 0
    record_path: str | None = None
    telemetry: bool = True
    """Publish control, estimate, reference, prediction and status on Zenoh when available."""
    gcs_links: bool = True
    """Serve ground stations (with a scenario: as observers until Hold takes over); False: no links."""
    gcs: Any = None
    """autopilot.mavlink.gcs_link.GcsLinkOptions (None: the defaults, UDP 14550 and 14540 on loopback)."""
    gcs_settings: Any = None
    """autopilot.gcs_settings.GcsSettings (None: the defaults)."""


class AutopilotService:
    """The simulator-link shell around an Autopilot."""

    def __init__(
        self,
        config: Config,
        autopilot: Autopilot,
        controller_name: str,
        options: AutopilotOptions,
        err: TextIO = sys.stderr,
    ) -> None:
        self.config = config
        self.core = autopilot
        self.controller_name = controller_name
        self.options = options
        self.err = err
        self.system_id = config.link.system_id
        self.home = config.link.home
        self.link = UdpMavlinkEndpoint(options.bind_host, options.bind_port, self.system_id, AUTOPILOT_COMPONENT_ID)
        self.sim_address: Address = (options.sim_host, options.sim_port)
        self.simulator = _resolved(self.sim_address)
        """Where states may come from: the simulator this autopilot connects to, and no one else."""
        self.counters = AutopilotCounters()
        self.record = AutopilotRecord()
        self.last_time_usec: int | None = None
        self.last_answer: bytes | None = None
        self.previous_state: FloatArray | None = None
        self.next_heartbeat = 0.0
        self.started_wall = time.monotonic()
        self.last_state_wall: float | None = None
        """Wall time (monotonic) the last accepted state arrived."""
        self.link_age_s = 0.0
        """How long the simulator link had been silent when the last state arrived (wall s)."""
        self.next_silent_status = 0.0
        self.telemetry = open_telemetry(config, "autopilot") if options.telemetry else None
        self.stop = StopFlag()
        self.ground_control = _open_ground_control(config, controller_name, options, err)
        self.budget = BudgetAccount()
        """Real time: what the step budget did, over every controller flown (a rebuild swaps it)."""
        self._alarm: StepAlarm | None = None
        """Real time: the step budget's watchdog (autopilot/realtime.py)."""
        self._stepping: tuple[int, Address, FloatArray, float] | None = None
        """The control instant whose step is solving now: (time_usec, sender, state, perf_counter at its start)."""
        self._answered_late: tuple[int, Address, FloatArray, float] | None = None
        """That instant, once the alarm has answered it with a fallback."""
        self._late_schedule: tuple[FloatArray, int | None] = (np.zeros(N_ROTORS), None)
        """The core's held command and next control instant as the stand-in left them."""
        self._in_alarm = False
        self._standing_in = False
        """The alarm stands in for the loop while a step the law has answered runs late."""
        self._deferred_swap: FlightIntent | None = None
        """A rebuilt controller heard while a late step still solved, swapped in once it returned."""
        self._answered_early: tuple[int, Address, FloatArray, float] | None = None
        """The control instant the feedback law has answered, while its step runs."""
        self._feedback = not options.lockstep and config.autopilot.feedback_law
        """Real time: answer control instants from the controller's prepared feedback law."""
        self._grace_s = 0.0 if options.lockstep else config.autopilot.answer_grace_s
        """Real time: how long a control answer's receiver gets before the work after it."""
        self.collector: CollectorPace | None = None
        """Real time, set by the process: Python's collector runs after the answers, not in their path."""
        self._held_message: tuple[FloatArray, bool, Any] | None = None
        """The held command's answer message, and the command array and armed state it was built for."""
        if not options.lockstep:
            self._alarm = StepAlarm(self._on_alarm)
            if not self._alarm.available:
                self.log("no step budget: the alarm needs the main thread; steps run unbounded")
        self._install_controller()

    def log(self, text: str) -> None:
        self.record.events.append(text)
        print(f"autopilot: {text}", file=self.err, flush=True)

    def _install_controller(self) -> None:
        """The core's controller (at start, and after a swap) made the one that flies. Real time:
        it runs within its budget (lockstep waits for every step, so it keeps the plain controller
        and a flight is the same on any machine). The ground-control side learns which it is: a
        rebuilt controller is tried continuing from it."""
        controller = self.core.controller
        if not self.options.lockstep and not isinstance(controller, BudgetedController):
            ts = self.core.sample_time_us * 1e-6
            budget_s = self.config.autopilot.step_budget * ts
            budgeted = BudgetedController(controller, budget_s, ts, self.core.hover_command, self._alarm)
            budgeted.account = self.budget
            self.core.controller = budgeted
        if self.ground_control is not None:
            self.ground_control.flying = self.core.controller

    def _heartbeat_if_due(self, now: float) -> None:
        if now >= self.next_heartbeat:
            if self.simulator is None:
                self.simulator = _resolved(self.sim_address)
            self.link.send_to(autopilot_heartbeat(self.core.armed), self.sim_address)
            self.next_heartbeat = now + HEARTBEAT_PERIOD_S

    def handle_state(self, message: Any, sender: Address) -> None:
        """Answer one HIL_STATE (or refuse it, counted)."""
        try:
            fields = hil_state_fields(message)
        except ValueError as exc:
            self.counters.invalid_states += 1
            if self.counters.invalid_states <= 3:
                self.log(f"ignored HIL_STATE: {exc}")
            return
        t_us = int(fields.time_usec)
        last = self.last_time_usec
        if last is not None and t_us == last and self.last_answer is not None:
            self.counters.repeated_states += 1
            self.link.send_frame(self.last_answer, sender)
            return
        if last is not None and t_us <= last:
            if t_us == 0 or t_us < last - RESTART_BACKSTEP_US:
                self.counters.simulator_restarts += 1
                self.log(f"simulator restart (time {last * 1e-6:.3f} s -> {t_us * 1e-6:.3f} s): controller reset")
                self.core.reset()
                self.previous_state = None
            else:
                self.counters.non_increasing_states += 1
                return
        self.counters.states += 1
        self.last_time_usec = t_us
        arrived = time.monotonic()
        if self.last_state_wall is not None:
            self.link_age_s = arrived - self.last_state_wall
        self.last_state_wall = arrived
        if not self.core.control_due(t_us):
            # Between control instants the answer is the held command: it leaves first, and the
            # decoding and the ground-control side follow (a mode change takes effect at the next state).
            frame = self.link.pack(self._held_answer(t_us))
            self.last_answer = frame
            self.link.send_frame(frame, sender)
            state = course_state(fields, self.home, self.previous_state)
            self.previous_state = state
            self.core.observe(t_us, state)
            self._apply_ground_control(t_us, state)
            self._after_answer()
            self._collect()
            return
        state = course_state(fields, self.home, self.previous_state)
        self.previous_state = state
        tic = time.perf_counter()
        early = self.core.answer_from_law(t_us, state) if self._feedback else None
        answered_wall: float | None = None
        if early is not None:
            # The prepared law's command leaves now; the ground station's intent and the step
            # follow, off the answer's path. The law was prepared for the intent applied at the
            # last state, as a held state's answer is; what the intent changes now (armed, the
            # reference, a retuned controller once this step has run) applies from the next state.
            self._send_control(t_us, early, True, sender)
            answered_wall = time.perf_counter() - tic
            self._give_way()
            self._apply_ground_control(t_us, state, defer_swap=True)
        else:
            self._apply_ground_control(t_us, state)
        stepping = (t_us, sender, state, tic)
        outer = (self._stepping, self._answered_early, self._standing_in)
        self._stepping, self._answered_early, self._standing_in = (
            stepping,
            stepping if early is not None else None,
            False,
        )
        try:
            decision = self.core.on_state(t_us, state)
        finally:
            self._stepping, self._answered_early, self._standing_in = outer
        if self._answered_late is stepping:
            # The alarm answered this instant with a fallback (and the stand-in what came since):
            # the core holds what the stand-in left, not the late step's bookkeeping.
            self._answered_late = None
            self.core.command, self.core.next_control_us = self._late_schedule
            self._swap_in_deferred()
            return
        if answered_wall is not None:
            self._answer_control(t_us, sender, state, decision, answered_wall, sent=True)
        else:
            self._answer_control(t_us, sender, state, decision, time.perf_counter() - tic)
        if not self._in_alarm:  # the stand-in never swaps: the step it stands in for still runs
            self._swap_in_deferred()
        if self._feedback:
            self.core.prepare_next()
        self._collect()

    def _swap_in_deferred(self) -> None:
        """A rebuilt controller that waited for a step to return (heard after the law's answer,
        or by the stand-in of a late step), swapped in now: only the controller, since armed and
        the reference were applied when its intent was heard."""
        swap, self._deferred_swap = self._deferred_swap, None
        if swap is not None:
            self._apply_intent(dataclasses.replace(swap, armed=self.core.armed, reference=None))

    def _collect(self) -> None:
        """The state's answer and everything after it are done: the collector's turn (real time;
        not from the alarm's handler, which may be standing in for a step still running)."""
        if self.collector is not None and not self._in_alarm:
            self.collector.after_answer()

    def _held_answer(self, t_us: int) -> Any:
        """HIL_ACTUATOR_CONTROLS of the held command for the state at t_us. Nine states in ten
        between two control instants answer the same command: its message is built once and only
        its time changes (the core replaces its command array at each step, never writes into it)."""
        held, armed = self.core.held_command(), self.core.armed
        cached = self._held_message
        if cached is not None and cached[0] is held and cached[1] == armed:
            message = cached[2]
            message.time_usec = t_us
            return message
        message = actuator_controls_message(t_us, held, armed, self.options.lockstep)
        self._held_message = (held, armed, message)
        return message

    def _answer_control(
        self, t_us: int, sender: Address, state: FloatArray, decision: Decision, wall: float, sent: bool = False
    ) -> None:
        """Send the answer of a control instant (unless `sent`: the feedback law's went first);
        then (never before) count, log, record and publish it. `wall`: state in -> answer out."""
        if not sent:
            self._send_control(t_us, decision.rotor_command, decision.armed, sender)
            self._give_way()
        if decision.step is not None:
            self.counters.control_steps += 1
            if not math.isnan(decision.feedback_error):
                self.counters.feedback_answers += 1
                if decision.feedback_error > FEEDBACK_MISMATCH:
                    self.counters.feedback_mismatches += 1
                    if self.counters.feedback_mismatches <= FAULTS_LOGGED:
                        self.log(
                            f"t = {t_us * 1e-6:.3f} s: the feedback law's answer was"
                            f" {decision.feedback_error:.3g} off its step's command"
                        )
            if decision.step.fallback:
                self.counters.fallbacks += 1
            if wall > self.core.sample_time_us * 1e-6:
                self.counters.deadline_misses += 1
            if decision.step.deadline_fallback:
                if self.budget.overruns + self.budget.skipped <= FAULTS_LOGGED:
                    self.log(f"t = {t_us * 1e-6:.3f} s: {decision.step.fault}")
            elif decision.step.fault:
                self.counters.controller_faults += 1
                if self.counters.controller_faults <= FAULTS_LOGGED:
                    self.log(f"t = {t_us * 1e-6:.3f} s: {decision.step.fault}; flying hover thrust")
            self.record.add(t_us, state, decision, wall)
            self._publish(t_us, state, decision, wall)
        self._after_answer()

    def _send_control(self, t_us: int, command: FloatArray, armed: bool, sender: Address) -> None:
        """A control instant's HIL_ACTUATOR_CONTROLS, kept as the answer to a re-sent state."""
        frame = self.link.pack(actuator_controls_message(t_us, command, armed, self.options.lockstep))
        self.last_answer = frame
        self.link.send_frame(frame, sender)

    def _give_way(self) -> None:
        """Real time: a control instant's answer has left; its receiver reads it before the
        autopilot goes on with the work that follows (`[autopilot] answer_grace_s`). Not from
        the alarm's handler: a late step is waiting below it, and states may be arriving."""
        if self._grace_s > 0.0 and not self._in_alarm:
            time.sleep(self._grace_s)

    def _after_answer(self) -> None:
        """The answer has left and its bookkeeping is done: the ground-control links' turn."""
        if self.ground_control is not None:
            self.ground_control.after_answer(time.monotonic())

    def _on_alarm(self) -> None:
        """SIGALRM (on the main thread, inside a controller step that reached its budget): answer
        its instant with the fallback, then stand in for the busy loop until the step returns."""
        controller = self.core.controller
        stepping = self._stepping
        if self._in_alarm or stepping is None or not isinstance(controller, BudgetedController) or not controller.busy:
            return
        self._in_alarm = True
        try:
            if self._answered_early is stepping:
                # The law has answered this instant; the step is late only for its own history:
                # stand in for the loop (states arriving meanwhile get the law's command, held).
                if not self._standing_in and self._alarm is not None:
                    self._standing_in = True
                    self._alarm.arm(STAND_IN_PERIOD_S, STAND_IN_PERIOD_S)
                self.poll()
            elif self._answered_late is not stepping:
                step = controller.expire()
                if step is None:
                    return
                t_us, sender, state, tic = stepping
                wall = time.perf_counter() - tic
                # Held until the next instant, as the core holds a step's command answered in time.
                self.core.command = np.asarray(step.rotor_command, dtype=float).copy()
                self.core.next_control_us = t_us + self.core.sample_time_us
                self._answered_late = stepping
                decision = Decision(self.core.command, True, step, controller.job_reference())
                self._answer_control(t_us, sender, state, decision, wall)
                if self._alarm is not None:
                    self._alarm.arm(STAND_IN_PERIOD_S, STAND_IN_PERIOD_S)
            else:
                self.poll()  # states that arrived while the late step solves (held, or fallbacks)
            self._late_schedule = (self.core.command.copy(), self.core.next_control_us)
        finally:
            self._in_alarm = False

    def _apply_ground_control(self, t_us: int, state: FloatArray, defer_swap: bool = False) -> None:
        """The ground station's intent for the state at t_us applied to the core (no-op without
        links); a rebuilt controller in it waits for this instant's step with `defer_swap`."""
        if self.ground_control is not None:
            # The ground station's modes decide armed and reference; a rebuilt controller (PARAM_SET)
            # is swapped in here, between two steps. Never blocks: the links have their own thread.
            intent = self.ground_control.on_state(t_us, state, self.core.command)
            if intent.controller is not None and (self._in_alarm or defer_swap):
                # Heard by the stand-in while a late step still solves, or after a law's answer
                # whose step (the answer's check) is still to run: that step's controller stays
                # until it has returned (handle_state swaps this one in then).
                self._deferred_swap = intent
                intent = dataclasses.replace(intent, controller=None)
            self._apply_intent(intent)

    def _apply_intent(self, intent: FlightIntent) -> None:
        old = self.core.controller
        apply_intent(self.core, intent)
        if intent.controller is not None:
            self._install_controller()
            new = self.core.controller
            if isinstance(old, BudgetedController) and old is not new:
                if isinstance(new, BudgetedController):
                    new.take_over_from(old)
                old.close()
            self.controller_name = intent.controller_name
            self.log(f"controller {intent.controller_name} rebuilt from new parameters, swapped in")

    def _publish(self, t_us: int, state: FloatArray, decision: Decision, wall_s: float) -> None:
        """Telemetry (quadmpc.telemetry schema), after the answer has left so it never delays it.

        The publisher never blocks and counts a payload it refuses; any other failure turns
        telemetry off for the rest of the run rather than touching the control loop.
        """
        if self.telemetry is None:
            return
        step = decision.step
        assert step is not None and decision.reference is not None
        t_s = t_us * 1e-6
        try:
            publish = self.telemetry.publish
            publish(
                "control",
                {
                    "time_usec": t_us,
                    "t_s": t_s,
                    "rotor_command": np.asarray(decision.rotor_command, dtype=float),
                    "subsystem_inputs": dict(step.subsystem_inputs),
                    "status": str(step.status),
                    "subsystem_status": {a: SUBSYSTEM_STATUS_CODE[s] for a, s in step.subsystem_status.items()},
                    "iterations": int(step.iterations),
                    "solve_time_s": float(step.solve_time_s),
                    "step_time_s": wall_s,
                    "deadline_missed": wall_s > self.core.sample_time_us * 1e-6,
                    "fallback": bool(step.fallback),
                    "fault": step.fault,
                },
            )
            estimate = state if step.state_estimate is None else np.asarray(step.state_estimate, dtype=float)
            publish(
                "estimate",
                {
                    "time_usec": t_us,
                    "t_s": t_s,
                    "state": estimate,
                    "disturbance": dict(step.disturbance_estimate),
                    "state_std": None if step.estimate_std is None else np.asarray(step.estimate_std, dtype=float),
                    "innovation": None if step.innovation is None else np.asarray(step.innovation, dtype=float),
                    "disturbance_std": dict(step.disturbance_std),
                },
            )
            publish(
                "reference",
                {
                    "time_usec": t_us,
                    "t_s": t_s,
                    "position": np.asarray(decision.reference.position_m, dtype=float),
                    "yaw": float(decision.reference.yaw_rad),
                    "target_state": None if step.target_state is None else np.asarray(step.target_state, dtype=float),
                },
            )
            publish("prediction", {"time_usec": t_us, "t_s": t_s, "states": step.predicted_states})
            publish("status", self._status(t_us, self.link_age_s))
        except Exception as exc:  # noqa: BLE001 - telemetry must never stop the control loop
            self.log(f"telemetry off after an error: {type(exc).__name__}: {exc}")
            self.telemetry = None

    def _status(self, t_us: int, link_age_s: float) -> dict[str, Any]:
        """The status topic's sample; `link_age_s` is how long the simulator link has been silent."""
        link = self.link.counters
        return {
            "time_usec": t_us,
            "t_s": t_us * 1e-6,
            "mode": self.core.mode,
            "armed": self.core.armed,
            "controller": self.controller_name,
            "scenario": self.options.scenario or "",
            "clock": "lockstep" if self.options.lockstep else "realtime",
            "sample_time_s": self.core.sample_time_us * 1e-6,
            "link_ok": self.last_state_wall is not None and link_age_s <= self.config.gcs.sim_loss_timeout_s,
            "link_age_s": link_age_s,
            "states_received": self.counters.states,
            "actuators_sent": link.sent,
            "bad_packets": link.dropped + link.unexpected_system + self.counters.invalid_states,
            "deadline_misses": self.counters.deadline_misses,
            "budget_overruns": self.budget.overruns + self.budget.skipped,
            "worst_overrun_s": self.budget.worst_overrun_s,
            "feedback_answers": self.counters.feedback_answers,
            "feedback_mismatches": self.counters.feedback_mismatches,
            "telemetry_drops": int(self.telemetry.drops) if self.telemetry is not None else 0,
        }

    def _publish_status_if_silent(self, now: float) -> None:
        """Without states there are no control steps to carry the status: publish it at 1 Hz, so a
        ground station sees the link go down (link_ok false, link_age_s growing)."""
        if self.telemetry is None or now < self.next_silent_status:
            return
        self.next_silent_status = now + SILENT_STATUS_PERIOD_S
        # Silent since the last state, or since the start when none has arrived yet.
        silent_s = now - (self.started_wall if self.last_state_wall is None else self.last_state_wall)
        if silent_s < SILENT_STATUS_PERIOD_S:
            return
        try:
            self.telemetry.publish("status", self._status(self.last_time_usec or 0, silent_s))
        except Exception as exc:  # noqa: BLE001 - telemetry must never stop the control loop
            self.log(f"telemetry off after an error: {type(exc).__name__}: {exc}")
            self.telemetry = None

    def poll(self) -> None:
        """Handle what is waiting. Of several states waiting at once only the newest is answered
        (in real time an answer to an old state is too late to matter; in lockstep only one state
        is ever outstanding)."""
        newest: tuple[Any, Address] | None = None
        for message, sender in self.link.receive():
            if message.get_srcSystem() != self.system_id:
                self.link.counters.unexpected_system += 1
                continue
            if message.get_type() == "HIL_STATE":
                if sender != self.simulator:
                    # A trusted local link, locked to its peer: a state from anyone else is dropped.
                    self.counters.foreign_states += 1
                    if self.counters.foreign_states <= 3:
                        self.log(f"ignored HIL_STATE from udp:{sender[0]}:{sender[1]}: not the simulator")
                    continue
                if newest is not None:
                    self.counters.superseded_states += 1
                newest = (message, sender)
        if newest is not None:
            self.handle_state(*newest)

    def run(self) -> None:
        while True:
            now = time.monotonic()
            self._heartbeat_if_due(now)
            self._publish_status_if_silent(now)
            self.stop.check()
            self.stop.waiting = True
            try:
                self.link.wait_readable(max(0.0, self.next_heartbeat - time.monotonic()))
            finally:
                self.stop.waiting = False
            self.poll()

    def all_counters(self) -> dict[str, int]:
        merged = {f"link_{k}": v for k, v in self.link.counters.as_dict().items()}
        merged.update(dataclasses.asdict(self.counters))
        merged["controller_resets"] = self.core.resets
        merged["budget_overruns"] = self.budget.overruns
        merged["budget_skipped"] = self.budget.skipped
        merged["budget_shifted"] = self.budget.shifted
        merged["budget_law"] = self.budget.law
        merged["budget_hover"] = self.budget.hover
        merged["telemetry_drops"] = int(self.telemetry.drops) if self.telemetry is not None else 0
        if self.ground_control is not None:
            merged.update(self.ground_control.all_counters())
        return merged

    def close(self) -> None:
        if self._alarm is not None:
            self._alarm.close()
        if self.ground_control is not None:
            self.ground_control.close()
        self.link.close()
        if self.telemetry is not None:
            self.telemetry.close()


def _resolved(address: Address) -> Address | None:
    """The numeric (IPv4 host, port) that datagrams from `address` carry as their source; None
    while the name does not resolve (a container not up yet: tried again at each heartbeat)."""
    try:
        info = socket.getaddrinfo(address[0], address[1], socket.AF_INET, socket.SOCK_DGRAM)
    except OSError:
        return None
    host, port = info[0][4][:2]
    return (str(host), int(port))


def _open_ground_control(config: Config, controller_name: str, options: AutopilotOptions, err: TextIO) -> Any:
    """The ground-control and API links, started (with a scenario: an observer's until Hold takes
    over, see autopilot/gcs_link.py); None with gcs_links off."""
    if not options.gcs_links:
        return None
    from autopilot.mavlink.gcs_link import GcsLinkOptions, GroundControl
    from autopilot.mavlink.signing import load_signing_key

    settings = options.gcs_settings or config.gcs
    key = load_signing_key(settings.signing_key_file, settings.signing_key_env)
    gc = GroundControl(
        config,
        settings,
        options.gcs or GcsLinkOptions(),
        controller_name=controller_name,
        signing_key=key,
        err=err,
        scenario=options.scenario,
        target=options.target,
    )
    gc.start()
    links = ", ".join(
        f"{link.name} udp:{link.endpoint.address[0]}:{link.endpoint.address[1]}"
        f" -> {f'udp:{link.target[0]}:{link.target[1]}' if link.target else 'whoever speaks'}"
        for link in gc.links
    )
    signing = f", signing on (key {key.fingerprint} from {key.source})" if key is not None else ""
    role = f"; flying scenario {options.scenario} (AUTO.MISSION): Hold takes over" if options.scenario else ""
    print(f"autopilot: ground-control links {links}{signing}{role}", file=err, flush=True)
    return gc


def build_autopilot(
    config: Config, controller_name: str, scenario: str | None, target: tuple[float, float, float, float] | None = None
) -> Autopilot:
    """An Autopilot with the named controller; armed on the scenario's reference when one is given."""
    from autopilot.control.registry import build_controller, check_scenario
    from quadmpc.scenarios import make_scenario
    from quadmpc.vehicle import hover_trim

    if scenario is not None:
        check_scenario(controller_name, scenario)
    controller = build_controller(controller_name, config)
    core = Autopilot(controller, config.autopilot.sample_time_s, np.full(N_ROTORS, hover_trim(config.vehicle)))
    if scenario is not None:
        core.fly_reference(make_scenario(scenario, target).reference)
        core.arm()
    return core


def run_autopilot(
    config: Config, options: AutopilotOptions, controller_name: str | None = None, err: TextIO = sys.stderr
) -> int:
    """Run until SIGINT or SIGTERM (the normal way to end: exit code 0 after writing the record)."""
    name = controller_name or config.autopilot.controller
    core = build_autopilot(config, name, options.scenario, options.target)
    service = AutopilotService(config, core, name, options, err)
    host, port = service.link.address
    print(
        f"autopilot: {name} at udp:{host}:{port} -> simulator udp:{options.sim_host}:{options.sim_port}"
        f" (system id {service.system_id},"
        f" {'armed on ' + options.scenario if options.scenario else 'disarmed, waiting'})",
        file=err,
        flush=True,
    )

    refused = prepare_for_real_time(0 if options.lockstep else config.autopilot.realtime_priority)
    if refused is not None:
        print(f"autopilot: no real-time priority ({refused}): scheduled as any process", file=err, flush=True)
    if not options.lockstep:
        service.collector = CollectorPace()
    with service.stop.installed():
        try:
            service.run()
        except StopRequested as exc:
            service.log(f"stopped by {exc} after {service.counters.control_steps} control steps")
        finally:
            counters = service.all_counters()
            if options.record_path:
                service.record.save(options.record_path, counters, name)
            print(f"autopilot: counters { ({k: v for k, v in counters.items() if v}) }", file=err, flush=True)
            service.close()
            if service.collector is not None:
                service.collector.close()
    return 0
