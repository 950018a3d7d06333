"""The sitl process: physics, clocks and the simulator link (ARCHITECTURE.md, "The simulator link").

The simulator listens on UDP (4560 by default); the autopilot connects by sending to it, and the
simulator answers to whoever last sent it a valid message from the vehicle's system id (so a
restarted autopilot, on a new port, takes over). It sends a HIL_STATE every state period
(1 / sitl.state_rate_hz of simulated time) and a HEARTBEAT every second of wall time, and holds
the last valid HIL_ACTUATOR_CONTROLS between messages.

Clocks:
- lockstep: simulated time goes from t_k to t_k+1 only once actuator controls answering t_k
  (time_usec == t_k) have arrived; the state is re-sent every sitl.resend_timeout_s of wall time
  until then. Before the first autopilot message nothing is sent (there is nobody to send to);
  the wait ends with an error after sitl.autopilot_wait_s.
- realtime: the state period is paced by the wall clock divided by --speed; the simulator waits
  for the first answer at t = 0 (so the vehicle does not fall before anyone flies it), then never
  waits again. An answer that arrives after the next state is due is a missed deadline (counted).

ESC timeout: with no valid actuator message for sitl.esc_timeout_s (wall time in lockstep,
simulated time in realtime) the motors stop, and the sitl says so on stderr; the next valid
armed message starts them again.

A world of several vehicles (quadmpc/fleet.py): one process, one clock, each vehicle with its own
socket (4560 + i), its own configuration (physics, disturbances, noise seed, ESC timeout, home),
its own autopilot (the link locked to it as above) and its own record and telemetry. Lockstep: the
world advances from t_k only when every vehicle has answered t_k, except that a vehicle owing an
answer for longer than its ESC timeout is gone (its motors are cut) and no longer holds the others;
when every vehicle is gone the world waits, as one vehicle's does, until sitl.autopilot_wait_s.
Real time: every vehicle's state leaves each period and each vehicle's answers and deadlines are
its own. The world (sitl/world.py) reports the smallest distance between any two vehicles, near
misses and collisions, on stderr, in its record and on telemetry (sitl/world, sitl/event). With
one vehicle everything is as it was before fleets: the same messages, records and telemetry.
"""

from __future__ import annotations

import dataclasses
import math
import selectors
import sys
import time
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Protocol, TextIO

import numpy as np

from quadmpc.config import Config
from quadmpc.mavlink_transport import (
    SITL_COMPONENT_ID,
    Address,
    CollectorPace,
    UdpMavlinkEndpoint,
    hold_cpu_wakeup_latency,
    mavlink2,
    prepare_for_real_time,
)
from quadmpc.scenarios import Scenario, make_scenario
from quadmpc.service_shell import StopFlag, StopRequested, open_telemetry, save_record
from quadmpc.vehicle import N_ROTORS, N_STATES, VEL, FloatArray
from sitl.ground import ground_contact
from sitl.hil_link import ActuatorCommand, actuator_command_from_message, hil_state_message, simulator_heartbeat
from sitl.plant import Plant
from sitl.world import WorldEvent, WorldMonitor

HEARTBEAT_PERIOD_S = 1.0
EXIT_NO_AUTOPILOT = 4
GROUND_SESSION_END_USEC = 2**62
"""A ground-station session runs until a signal stops it."""


@dataclass(frozen=True)
class SitlOptions:
    """What the command line adds to the configuration."""

    scenario: str | None = "mpc-path"
    """The course's scenario (its groundless world); None: a ground-station session, the vehicle at
    rest on the ground plane at home (sitl/ground.py), flying until stopped (or --duration)."""
    target: tuple[float, float, float, float] | None = None
    duration_s: float | None = None
    """Simulated flight length; None = the scenario's. Rounded up to whole control periods."""
    clock: str = "lockstep"
    speed: float = 1.0
    host: str = "127.0.0.1"
    port: int = 4560
    record_path: str | None = None
    progress: bool = False
    """Print `sitl: t ...` progress lines on stdout (what `quadmpc fly` reads)."""
    telemetry: bool = True
    """Publish the truth on Zenoh (quadmpc.telemetry) when it is available."""
    stagger: bool = True
    """Real time, several vehicles: each vehicle's state period on its own phase (run_realtime_phased);
    False: every vehicle's state leaves at the same instant."""


@dataclass
class SitlCounters:
    """What happened on the link, beyond the transport's own counters."""

    states_sent: int = 0
    resends: int = 0
    answers: int = 0
    stale_answers: int = 0
    """Answers to an earlier state (a re-send crossed the answer), ignored."""
    future_answers: int = 0
    """Answers naming a state not yet sent, ignored."""
    invalid_actuator: int = 0
    """HIL_ACTUATOR_CONTROLS with non-finite or out-of-range controls, ignored."""
    esc_timeouts: int = 0
    deadline_misses: int = 0
    """Realtime: states whose answer had not arrived when the next state was due."""
    control_deadline_misses: int = 0
    """Realtime: control instants (multiples of Ts) whose answer had not arrived within Ts, when
    the next control step is due: the controller's own deadline."""
    overruns: int = 0
    """Realtime: state periods the simulator itself could not keep up with."""
    autopilot_changes: int = 0
    """Another autopilot taken on after the one served fell silent past the ESC timeout."""
    foreign_hil: int = 0
    """HIL messages from an address other than the autopilot being served: dropped."""


@dataclass
class SitlRecord:
    """One row per state sent and answered (or passed, in realtime)."""

    time_usec: list[int] = field(default_factory=list)
    truth: list[FloatArray] = field(default_factory=list)
    rotor_command: list[FloatArray] = field(default_factory=list)
    """The command held over the period that starts at this row."""
    answer_latency_s: list[float] = field(default_factory=list)
    """Wall time from the first send of the state to its answer (NaN: not answered in time)."""
    events: list[str] = field(default_factory=list)

    flight_wall_s: float = math.nan
    """Wall time from the first answered state to the end of the flight."""
    cpu_s: float = math.nan
    """CPU time of the whole sitl process (user + system), shared by every vehicle of its world."""

    def save(self, path: str | Path, counters: dict[str, int]) -> None:
        """Write the rows as .npz (arrays named as the fields, counters as `counter_<name>`)."""
        n = len(self.time_usec)
        arrays: dict[str, Any] = {
            "flight_wall_s": np.asarray(self.flight_wall_s),
            "time_usec": np.asarray(self.time_usec, dtype=np.int64),
            "truth": np.asarray(self.truth, dtype=float).reshape(n, N_STATES),
            "rotor_command": np.asarray(self.rotor_command, dtype=float).reshape(n, N_ROTORS),
            "answer_latency_s": np.asarray(self.answer_latency_s, dtype=float),
            "events": np.asarray(self.events, dtype=str),
            "cpu_s": np.asarray(self.cpu_s),
        }
        save_record(path, arrays, counters)


class Simulator:
    """The world without the wire: plant, simulated clock (integer microseconds) and the held command.

    Pure: it advances only when told to. The physics is RK4 at config.sitl.physics_rate_hz.
    """

    def __init__(self, config: Config, initial_state: FloatArray, ground: bool = False) -> None:
        settings = dataclasses.replace(config.plant, integrator="rk4", physics_rate_hz=config.sitl.physics_rate_hz)
        self.config = config
        self.ground = ground
        """Model the ground plane z = 0 (ground-station sessions); the course's scenarios have none."""
        self.on_ground = ground
        self.plant = Plant(config.vehicle, initial_state, config.disturbance, config.noise, settings)
        self.period_us = int(round(1e6 / config.sitl.state_rate_hz))
        self.time_usec = 0
        self.held_command = np.zeros(N_ROTORS)
        self.motors_running = False

    def state_message(self) -> Any:
        """HIL_STATE of what the sensors see now (truth plus the configured noise)."""
        accel = self.plant.acceleration_world(self.held_command)
        return hil_state_message(
            self.plant.measure(), accel, self.config.link.home, self.time_usec, self.config.vehicle.gravity_m_s2
        )

    def predict(self) -> Prediction:
        """The next state period as `advance` will make it if the held command stays as it is, and
        (when the sensors draw no noise) its HIL_STATE; nothing advances (pure)."""
        held = self.held_command.copy()
        state = self.plant.integrate(held, self.period_us * 1e-6)
        on_ground = self.on_ground
        if self.ground:
            state, on_ground = ground_contact(state)
        message = None
        if self.plant.measure_is_exact:
            accel = self.plant.derivative(state, held)[VEL]
            time_usec, gravity = self.time_usec + self.period_us, self.config.vehicle.gravity_m_s2
            message = hil_state_message(state, accel, self.config.link.home, time_usec, gravity)
        return Prediction(held.tolist(), state, on_ground, message)

    def apply(self, command: ActuatorCommand) -> None:
        self.held_command = np.array(command.rotor_command, dtype=float)
        self.motors_running = command.armed

    def stop_motors(self) -> None:
        self.held_command = np.zeros(N_ROTORS)
        self.motors_running = False

    def advance(self, prediction: Prediction | None = None) -> Any:
        """One state period of physics with the held command (Plant.advance: fused RK4); with a
        `prediction` made for this very held command, that one (the same numbers, computed while
        the autopilot worked). Returns the prediction's HIL_STATE for the new time, if it has one."""
        if prediction is not None and prediction.held == self.held_command.tolist():
            self.plant.adopt(prediction.state, self.period_us * 1e-6)
            self.on_ground = prediction.on_ground
            self.time_usec += self.period_us
            return prediction.message
        self.plant.advance(self.held_command, self.period_us * 1e-6)
        if self.ground:
            self.plant.state, self.on_ground = ground_contact(self.plant.state)
        self.time_usec += self.period_us
        return None


@dataclass(frozen=True)
class Prediction:
    """Simulator.predict: the next period under a held command, made before its answer arrived."""

    held: list[float]
    """The held command it was made with (Python floats: compared at every state)."""
    state: FloatArray
    on_ground: bool
    message: Any
    """Its HIL_STATE (None: the sensors draw noise, which must be drawn in order, at send time)."""


class NoAutopilot(Exception):
    """No valid autopilot message within sitl.autopilot_wait_s."""


def end_time_usec(config: Config, scenario_duration_s: float, duration_s: float | None) -> int:
    """The simulated time at which the flight ends: whole control periods, as run_closed_loop flies."""
    ts = config.autopilot.sample_time_s
    duration = scenario_duration_s if duration_s is None else duration_s
    steps = int(math.ceil(duration / ts - 1e-9))
    return int(round(steps * ts * 1e6))


class Publisher(Protocol):
    """What a vehicle publishes through: quadmpc.telemetry.TelemetryPublisher (one vehicle) or a
    sitl.fleet_telemetry.VehicleTelemetry (a world of several)."""

    @property
    def drops(self) -> int: ...

    def publish(self, topic: str, payload: Any) -> None: ...

    def matched(self, topic: str) -> bool: ...


@dataclass(frozen=True)
class VehicleSpec:
    """One vehicle of the world."""

    config: Config
    """Its own configuration: system id, home (at its start), physics, disturbances, noise, ESC timeout."""
    scenario: Scenario | None
    """What it starts in; None: a ground-station session on the ground plane."""
    port: int
    host: str = "127.0.0.1"
    origin_m: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """Where its local frame's origin (its start) is in the world frame (ENU at the fleet's home, m)."""
    duration_s: float | None = None
    """Its flight length (None: the world's --duration, else its scenario's)."""


def single_vehicle(config: Config, options: SitlOptions) -> VehicleSpec:
    """The one vehicle of `quadmpc sitl` without a fleet: the command line's scenario and port."""
    scenario = None if options.scenario is None else make_scenario(options.scenario, options.target)
    return VehicleSpec(config, scenario, options.port, options.host)


def record_path_for(path: str, vehicle: int | str, count: int) -> str:
    """Vehicle `vehicle`'s record file in a world of `count`: PATH itself for one vehicle, else
    PATH with `-<vehicle>` before its suffix (`-world` for the world's own record)."""
    if count == 1:
        return path
    p = Path(path)
    return str(p.with_name(f"{p.stem}-{vehicle}{p.suffix or '.npz'}"))


class SimulatedVehicle:
    """One vehicle of the world: its Simulator, socket, autopilot peer, ESC timeout, record, telemetry."""

    def __init__(
        self, world: SitlService, spec: VehicleSpec, index: int, end_usec: int, telemetry: Publisher | None
    ) -> None:
        config = spec.config
        self.world = world
        self.spec = spec
        self.index = index
        self.config = config
        if spec.scenario is None:
            # A ground-station session: at rest on the ground at home, until stopped.
            self.sim = Simulator(config, np.zeros(N_STATES), ground=True)
        else:
            self.sim = Simulator(config, spec.scenario.initial_state)
        self.end_usec = end_usec
        self.scenario_name = spec.scenario.name if spec.scenario is not None else ""
        self.was_on_ground = self.sim.on_ground
        self.system_id = config.link.system_id
        self.prefix = "" if world.count == 1 else f"vehicle {self.system_id}: "
        self.link = UdpMavlinkEndpoint(spec.host, spec.port, self.system_id, SITL_COMPONENT_ID)
        self.peer: Address | None = None
        """The autopilot served: the first to speak, until it falls silent past the ESC timeout."""
        self.peer_heard_wall = 0.0
        self.counters = SitlCounters()
        self.record = SitlRecord()
        self.last_valid_wall = time.monotonic()
        self.last_valid_sim_usec = 0
        self.next_heartbeat_wall = 0.0
        self.answer: ActuatorCommand | None = None
        self.ever_answered = False
        self.telemetry = telemetry
        self.next_status_wall = 0.0
        self.held_since_usec = 0
        self.control_period_us = int(round(config.autopilot.sample_time_s * 1e6))
        self.pending_control: int | None = None
        """Realtime: the control instant whose answer has not arrived yet."""
        self.pending_truth: tuple[int, FloatArray, FloatArray, bool] | None = None
        """The last recorded row's truth sample, not yet published (see _record_row)."""
        self.frame = b""
        self.first_sent = 0.0
        self.last_sent = 0.0
        self.owing = False
        """A state has been sent that this vehicle has not answered yet."""
        self.owed_since = 0.0
        """Wall time since which it owes an answer (the first send of the first state it owes)."""
        self.prediction: Prediction | None = None
        """Lockstep: the next period, computed while the autopilot answers (`speculate`)."""
        self.prepared: Any = None
        """The HIL_STATE of the current time, when `advance` took it from the prediction."""

    # -- logging ------------------------------------------------------------------------------
    def log(self, text: str, kind: str = "") -> None:
        self.record.events.append(f"{self.sim.time_usec * 1e-6:.3f} {text}")
        print(f"sitl: {self.prefix}{text}", file=self.world.err, flush=True)
        if kind and self.world.count > 1:
            self.world.publish_event(self, kind, 0, math.nan, text)

    # -- the wire -----------------------------------------------------------------------------
    def send(self, message: Any) -> None:
        if self.peer is not None:
            self.link.send_to(message, self.peer)

    def heartbeat_if_due(self, now: float) -> None:
        if now >= self.next_heartbeat_wall:
            self.send(simulator_heartbeat())
            self.next_heartbeat_wall = now + HEARTBEAT_PERIOD_S

    def poll(self) -> None:
        """Handle every waiting message: learn the autopilot's address, keep the latest answer."""
        for message, sender in self.link.receive():
            if message.get_srcSystem() != self.system_id:
                self.link.counters.unexpected_system += 1
                continue
            kind = message.get_type()
            if kind not in ("HIL_ACTUATOR_CONTROLS", "HEARTBEAT"):
                continue
            if kind == "HIL_ACTUATOR_CONTROLS":
                try:
                    command = actuator_command_from_message(message)
                except ValueError as exc:
                    self.counters.invalid_actuator += 1
                    if self.counters.invalid_actuator <= 3:
                        self.log(f"ignored HIL_ACTUATOR_CONTROLS: {exc}")
                    continue
            now = time.monotonic()
            if sender != self.peer:
                # The link is locked to the autopilot it serves: anyone else who speaks HIL is
                # counted and dropped, until the one served has been silent past the ESC timeout
                # (its motors are cut by then), when the newcomer takes over.
                if self.peer is not None and now - self.peer_heard_wall <= self.config.sitl.esc_timeout_s:
                    self.counters.foreign_hil += 1
                    if self.counters.foreign_hil <= 3:
                        served = f"udp:{self.peer[0]}:{self.peer[1]}"
                        self.log(f"ignored {kind} from udp:{sender[0]}:{sender[1]}: serving {served}")
                    continue
                if self.peer is not None:
                    self.counters.autopilot_changes += 1
                self.log(f"autopilot at udp:{sender[0]}:{sender[1]}", "autopilot")
                self.peer = sender
                self.next_heartbeat_wall = 0.0
            self.peer_heard_wall = now
            if kind == "HEARTBEAT":
                continue
            self.last_valid_wall = time.monotonic()
            self.last_valid_sim_usec = self.sim.time_usec
            if command.time_usec == self.sim.time_usec:
                self.answer = command
            elif command.time_usec < self.sim.time_usec:
                self.counters.stale_answers += 1
                if self.world.options.clock == "realtime" and command.time_usec >= self.held_since_usec:
                    # In real time the newest command counts, late or not (as an ESC takes it).
                    self.sim.apply(command)
                    self.held_since_usec = command.time_usec
                    self.note_control_answer(command.time_usec)
            else:
                self.counters.future_answers += 1

    def note_control_answer(self, time_usec: int) -> None:
        if self.pending_control is not None and time_usec == self.pending_control:
            self.pending_control = None

    def take_answer(self) -> ActuatorCommand | None:
        answer, self.answer = self.answer, None
        if answer is None:
            return None
        self.owing = False
        self.counters.answers += 1
        self.held_since_usec = answer.time_usec
        self.note_control_answer(answer.time_usec)
        if not self.sim.motors_running and answer.armed and self.counters.esc_timeouts:
            self.log("valid actuator controls again: motors running", "motors-on")
        self.sim.apply(answer)
        self.ever_answered = True
        return answer

    def check_esc(self, silence_s: float) -> None:
        if self.sim.motors_running and silence_s > self.config.sitl.esc_timeout_s:
            self.counters.esc_timeouts += 1
            self.sim.stop_motors()
            self.log(
                f"ESC timeout: no valid HIL_ACTUATOR_CONTROLS for {silence_s:.2f} s "
                f"(limit {self.config.sitl.esc_timeout_s} s): motors stopped",
                "esc-timeout",
            )

    def silence_s(self, now: float) -> float:
        """Lockstep: wall time this vehicle has been silent while owing an answer (a vehicle that
        answered and waits for the others is not silent)."""
        return now - max(self.last_valid_wall, self.owed_since)

    def gone(self, now: float) -> bool:
        """Lockstep: it has owed an answer past its ESC timeout (its motors are cut): it no longer
        holds the world."""
        return self.owing and self.silence_s(now) > self.config.sitl.esc_timeout_s

    def begin_state(self, publish: bool = True) -> None:
        """Pack the current state and send it (the start of its lockstep wait, or its real-time period)."""
        message, self.prepared = self.prepared, None
        self.frame = self.link.pack(self.sim.state_message() if message is None else message)
        self.first_sent = self.last_sent = time.monotonic()
        if not self.owing:
            self.owing = True
            self.owed_since = self.first_sent
        self.send_state(self.frame, publish)

    def send_state(self, frame: bytes, publish: bool = True) -> None:
        if self.peer is not None:
            self.link.send_frame(frame, self.peer)
            self.counters.states_sent += 1
        if publish:
            self.publish_pending_truth()

    def record_row(self, latency_s: float) -> None:
        truth, held = self.sim.plant.state.copy(), self.sim.held_command.copy()
        self.record.time_usec.append(self.sim.time_usec)
        self.record.truth.append(truth)
        self.record.rotor_command.append(held)
        self.record.answer_latency_s.append(latency_s)
        if self.telemetry is not None:
            # Published after the next state has left (publish_pending_truth), so that encoding the
            # sample overlaps the autopilot's work instead of delaying the next state.
            self.pending_truth = (self.sim.time_usec, truth, held, self.sim.motors_running)

    def publish_pending_truth(self) -> None:
        if self.pending_truth is not None and self.telemetry is not None:
            self._publish_truth(*self.pending_truth)
        self.pending_truth = None

    def _publish_truth(self, t_us: int, state: FloatArray, held: FloatArray, motors_running: bool) -> None:
        """Telemetry (quadmpc.telemetry schema); the publisher never blocks and never raises on a payload."""
        telemetry = self.telemetry
        if telemetry is None:  # callers publish only with telemetry on
            return
        sim = self.sim
        params, bias = self.config.vehicle, self.config.disturbance.rotor_bias
        applied = np.clip(held + bias, params.rotor_min, params.rotor_max) if motors_running else np.zeros(N_ROTORS)
        try:
            telemetry.publish(
                "truth", {"time_usec": t_us, "t_s": t_us * 1e-6, "state": state, "rotor_applied": applied}
            )
            now = time.monotonic()
            if now >= self.next_status_wall:
                self.next_status_wall = now + 1.0
                link = self.link.counters
                telemetry.publish(
                    "status",
                    {
                        "time_usec": t_us,
                        "t_s": t_us * 1e-6,
                        "scenario": self.scenario_name,
                        "clock": self.world.options.clock,
                        "rotor_bias": bias,
                        "physics_rate_hz": self.config.sitl.physics_rate_hz,
                        "state_rate_hz": self.config.sitl.state_rate_hz,
                        "motors_running": sim.motors_running,
                        "states_sent": self.counters.states_sent,
                        "actuators_received": self.counters.answers,
                        "resends": self.counters.resends,
                        "bad_packets": link.dropped + link.unexpected_system + self.counters.invalid_actuator,
                        "telemetry_drops": int(telemetry.drops),
                    },
                )
        except Exception as exc:  # noqa: BLE001 - telemetry must never stop the physics
            self.log(f"telemetry off after an error: {type(exc).__name__}: {exc}")
            self.telemetry = None

    def speculate(self) -> None:
        """Lockstep, once the state has left: the next period as it will be if the answer repeats
        the held command (every state between two control instants), so that when it does, the
        next state leaves without waiting for physics; on another core this overlaps the
        autopilot's work. A different answer throws it away (`advance` checks)."""
        self.prediction = self.sim.predict()

    def advance(self) -> None:
        """One state period of physics; on the ground plane, lift-off and touchdown are reported."""
        prediction, self.prediction = self.prediction, None
        self.prepared = self.sim.advance(prediction)
        if self.sim.on_ground != self.was_on_ground:
            self.was_on_ground = self.sim.on_ground
            self.log(f"{'touchdown' if self.sim.on_ground else 'lift-off'} at t = {self.sim.time_usec * 1e-6:.2f} s")

    def control_instant(self, t_us: int) -> None:
        """Realtime: account the controller's deadline at the state of t_us."""
        if self.pending_control is not None and t_us >= self.pending_control + self.control_period_us:
            self.counters.control_deadline_misses += 1
            self.pending_control = None
        if t_us % self.control_period_us == 0:
            if self.pending_control is not None:
                self.counters.control_deadline_misses += 1
            self.pending_control = t_us

    def all_counters(self) -> dict[str, int]:
        merged = {f"link_{k}": v for k, v in self.link.counters.as_dict().items()}
        merged.update(dataclasses.asdict(self.counters))
        return merged


class SitlService:
    """The world: its vehicles, one clock (lockstep or real time), the watch on their distances."""

    def __init__(
        self,
        config: Config,
        options: SitlOptions,
        out: TextIO = sys.stdout,
        err: TextIO = sys.stderr,
        vehicles: Sequence[VehicleSpec] | None = None,
    ) -> None:
        specs = list(vehicles) if vehicles is not None else [single_vehicle(config, options)]
        if not specs:
            raise ValueError("a world needs at least one vehicle")
        ids = [s.config.link.system_id for s in specs]
        if len(set(ids)) != len(ids):
            raise ValueError(f"vehicle ids must differ, got {ids}")
        periods = {int(round(1e6 / s.config.sitl.state_rate_hz)) for s in specs}
        if len(periods) != 1:
            raise ValueError("every vehicle of one world needs the same sitl.state_rate_hz (one clock)")
        self.config = config
        self.options = options
        self.out, self.err = out, err
        self.count = len(specs)
        self.fleet_telemetry: Any = None
        publishers: list[Publisher | None] = [None] * self.count
        if options.telemetry and self.count == 1:
            publishers[0] = open_telemetry(specs[0].config, "sitl")
        elif options.telemetry:
            from sitl.fleet_telemetry import open_fleet_telemetry

            self.fleet_telemetry = open_fleet_telemetry(specs[0].config.zenoh, ids, err)
            if self.fleet_telemetry is not None:
                publishers = [self.fleet_telemetry.view(i) for i in ids]
        self.vehicles: list[SimulatedVehicle] = []
        try:
            for k, spec in enumerate(specs):
                end = self._end_usec(spec)
                self.vehicles.append(SimulatedVehicle(self, spec, k, end, publishers[k]))
        except BaseException:
            self.close()
            raise
        self.end_usec = max(v.end_usec for v in self.vehicles)
        self.selector = selectors.DefaultSelector()
        for v in self.vehicles:
            self.selector.register(v.link.sock, selectors.EVENT_READ, v)
        self.stop = StopFlag()
        self.next_progress_wall = 0.0
        self.world: WorldMonitor | None = None
        if self.count > 1:
            self.world = WorldMonitor(ids, [s.origin_m for s in specs], [s.config.vehicle.arm_length_m for s in specs])
        self.world_publish_failed = False
        self.flight_wall_s = math.nan

    def _end_usec(self, spec: VehicleSpec) -> int:
        duration = spec.duration_s if spec.duration_s is not None else self.options.duration_s
        if spec.scenario is None:
            return GROUND_SESSION_END_USEC if duration is None else end_time_usec(spec.config, 0.0, duration)
        return end_time_usec(spec.config, spec.scenario.default_duration_s, duration)

    # -- compatibility with the one-vehicle service --------------------------------------------
    @property
    def sim(self) -> Simulator:
        return self.vehicles[0].sim

    @property
    def link(self) -> UdpMavlinkEndpoint:
        return self.vehicles[0].link

    @property
    def system_id(self) -> int:
        return self.vehicles[0].system_id

    @property
    def record(self) -> SitlRecord:
        return self.vehicles[0].record

    @property
    def time_usec(self) -> int:
        return self.vehicles[0].sim.time_usec

    # -- logging ------------------------------------------------------------------------------
    def log(self, text: str) -> None:
        """A line about the whole world: one vehicle's own log line, or one line for all of them."""
        if self.count == 1:
            self.vehicles[0].log(text)
            return
        for v in self.vehicles:
            v.record.events.append(f"{v.sim.time_usec * 1e-6:.3f} {text}")
        print(f"sitl: {text}", file=self.err, flush=True)

    def publish_event(self, vehicle: SimulatedVehicle, kind: str, other: int, distance_m: float, text: str) -> None:
        telemetry = vehicle.telemetry
        if telemetry is None:
            return
        t_us = vehicle.sim.time_usec
        try:
            telemetry.publish(
                "event",
                {
                    "time_usec": t_us,
                    "t_s": t_us * 1e-6,
                    "kind": kind,
                    "other": other,
                    "distance_m": distance_m,
                    "text": text,
                },
            )
        except Exception:  # noqa: BLE001 - telemetry must never stop the physics
            pass

    # -- the wire -----------------------------------------------------------------------------
    def _wait(self, timeout_s: float) -> list[SimulatedVehicle]:
        """Block on every socket up to timeout_s; the vehicles with datagrams waiting. The one place a
        stop signal interrupts."""
        self.stop.check()
        self.stop.waiting = True
        try:
            try:
                ready = self.selector.select(max(0.0, timeout_s))
            except InterruptedError:
                ready = []
        finally:
            self.stop.waiting = False
        self.stop.check()
        return [key.data for key, _ in ready]

    def _progress(self, now: float, force: bool = False) -> None:
        if self.options.progress and (force or now >= self.next_progress_wall):
            print(f"sitl: t {self.time_usec * 1e-6:.2f} s of {self.end_usec * 1e-6:.2f} s", file=self.out, flush=True)
            self.next_progress_wall = now + 0.5

    def _heartbeats(self, now: float) -> None:
        for v in self.vehicles:
            v.heartbeat_if_due(now)

    def _flush_telemetry(self) -> None:
        if self.fleet_telemetry is not None:
            self.fleet_telemetry.flush()

    # -- the world ------------------------------------------------------------------------------
    def _observe_world(self) -> None:
        world = self.world
        if world is None:
            return
        t_us = self.time_usec
        local = np.array([v.sim.plant.state[9:12] for v in self.vehicles])
        positions, distance, pair, events = world.observe(t_us, local)
        for event in events:
            self._world_event(event)
        first = self.vehicles[0]
        if first.telemetry is None or self.world_publish_failed:
            return
        rows = np.column_stack([np.array([v.system_id for v in self.vehicles], dtype=float), positions])
        try:
            first.telemetry.publish(
                "world",
                {
                    "time_usec": t_us,
                    "t_s": t_us * 1e-6,
                    "vehicles": self.count,
                    "min_separation_m": distance,
                    "closest_a": pair[0],
                    "closest_b": pair[1],
                    "positions": rows,
                    "near_misses": world.near_misses,
                    "collisions": world.collisions,
                },
            )
        except Exception as exc:  # noqa: BLE001 - telemetry must never stop the physics
            self.world_publish_failed = True
            self.log(f"world telemetry off after an error: {type(exc).__name__}: {exc}")

    def _world_event(self, event: WorldEvent) -> None:
        by_id = {v.system_id: v for v in self.vehicles}
        for vid in (event.vehicle, event.other):
            by_id[vid].record.events.append(f"{event.time_usec * 1e-6:.3f} {event.text}")
        print(f"sitl: {event.text}", file=self.err, flush=True)
        self.publish_event(by_id[event.vehicle], event.kind, event.other, event.distance_m, event.text)

    # -- clocks -------------------------------------------------------------------------------
    def _wait_for_ground_station(self) -> None:
        """Hold the flight until something subscribes to every vehicle's truth, or until
        sitl.ground_station_wait_s of wall time passed (then fly anyway, saying so). Signals stop it."""
        wait_s = max(v.config.sitl.ground_station_wait_s for v in self.vehicles)
        publishers = [v.telemetry for v in self.vehicles if v.telemetry is not None]
        if wait_s <= 0 or not publishers or all(p.matched("truth") for p in publishers):
            return
        self.log(f"waiting up to {wait_s:g} s for a ground station to subscribe to the truth")
        deadline = time.monotonic() + wait_s
        while not all(p.matched("truth") for p in publishers):
            self.stop.check()
            if time.monotonic() >= deadline:
                self.log(f"no ground station subscribed within {wait_s:g} s: flying unlogged")
                return
            time.sleep(0.005)
        self.log("a ground station subscribed: flying")

    def _wait_for_autopilot(self) -> None:
        started = time.monotonic()
        wait_s = max(v.config.sitl.autopilot_wait_s for v in self.vehicles)
        waiting = sum(v.peer is None for v in self.vehicles)
        while any(v.peer is None for v in self.vehicles):
            now = time.monotonic()
            if sum(v.peer is None for v in self.vehicles) < waiting:
                # A fleet's autopilots come one by one (twenty take a while to start): the wait is
                # for the next one, not for all of them within one autopilot_wait_s.
                waiting = sum(v.peer is None for v in self.vehicles)
                started = now
            if now - started > wait_s:
                missing = [v for v in self.vehicles if v.peer is None]
                if self.count == 1:
                    v = missing[0]
                    raise NoAutopilot(
                        f"no autopilot within {wait_s:.1f} s on udp:{v.link.address[0]}:"
                        f"{v.link.address[1]} (system id {v.system_id})"
                    )
                where = ", ".join(f"{v.system_id} (udp:{v.link.address[0]}:{v.link.address[1]})" for v in missing)
                raise NoAutopilot(f"no autopilot within {wait_s:.1f} s for vehicle(s) {where}")
            for v in self._wait(min(0.1, wait_s)):
                v.poll()
        for v in self.vehicles:
            v.last_valid_wall = time.monotonic()

    def _answer_in_lockstep(self) -> list[float]:
        """Send every vehicle its current state until each has answered (a vehicle gone past its ESC
        timeout excepted, unless all are); the latency of each answer (s; NaN: not answered)."""
        vehicles = self.vehicles
        latency = [math.nan] * self.count
        one = self.count == 1
        for v in vehicles:
            v.begin_state(publish=one)
        if not one:  # every state has left before any telemetry is encoded
            for v in vehicles:
                v.publish_pending_truth()
        if self.options.clock == "lockstep":
            for v in vehicles:
                v.speculate()
        waiting = list(vehicles)
        if one:
            # One vehicle owes its answer from now on: wait for it at once (the bookkeeping below,
            # ESC, resends and giving up, is for a wait that lasts; the answer usually takes
            # microseconds, and a first read would only find the socket empty).
            ready = self._wait(vehicles[0].config.sitl.resend_timeout_s)
        else:
            ready = vehicles
        while True:
            for v in ready:
                v.poll()
            for v in list(waiting):
                if v.answer is not None:
                    latency[v.index] = time.monotonic() - v.first_sent
                    v.take_answer()
                    waiting.remove(v)
            if not waiting:
                self._flush_telemetry()
                return latency
            now = time.monotonic()
            for v in waiting:
                v.check_esc(v.silence_s(now))
            alive = self.count == 1 or any(not v.gone(now) for v in vehicles)
            holding = [v for v in waiting if not v.gone(now)] if alive and self.count > 1 else waiting
            if not holding:
                self._flush_telemetry()
                return latency  # those still owing are gone: their motors are cut, the world goes on
            silence = min(now - v.last_valid_wall for v in vehicles)
            limit = max(v.config.sitl.autopilot_wait_s for v in vehicles)
            if silence > limit:
                who = "the autopilot" if self.count == 1 else "any autopilot"
                raise NoAutopilot(f"no answer from {who} for {silence:.1f} s (sitl.autopilot_wait_s = {limit})")
            for v in waiting:
                if now - v.last_sent >= v.config.sitl.resend_timeout_s:
                    v.counters.resends += 1
                    v.send_state(v.frame)
                    v.last_sent = now
            self._heartbeats(now)
            self._progress(now)
            resend_at = min(v.last_sent + v.config.sitl.resend_timeout_s for v in waiting)
            ready = self._wait(max(0.0, resend_at - time.monotonic()))

    def _rows(self, latency: Sequence[float]) -> None:
        for v in self.vehicles:
            v.record_row(latency[v.index])
        self._observe_world()

    def _advance(self) -> None:
        for v in self.vehicles:
            v.advance()

    def run_lockstep(self) -> None:
        while self.time_usec < self.end_usec:
            self.stop.check()
            latency = self._answer_in_lockstep()
            self._rows(latency)
            now = time.monotonic()
            self._heartbeats(now)
            self._progress(now)
            self._advance()

    def run_realtime(self) -> None:
        # Python's collector runs once every answer is in, not while a state waits for one.
        collector = CollectorPace()
        try:
            self._run_realtime(collector)
        finally:
            collector.close()

    def _run_realtime(self, collector: CollectorPace) -> None:
        # Wait (as lockstep does) for the first answers, so nobody's vehicle falls before take-off.
        latency = self._answer_in_lockstep()
        self._rows(latency)
        self._advance()
        vehicles = self.vehicles
        period_wall = self.sim.period_us * 1e-6 / self.options.speed
        next_tick = time.monotonic()
        while self.time_usec < self.end_usec:
            self.stop.check()
            t_us = self.time_usec
            for v in vehicles:
                v.control_instant(t_us)
            sent = [0.0] * self.count
            one = self.count == 1
            for v in vehicles:
                frame = v.link.pack(v.sim.state_message())
                sent[v.index] = time.monotonic()
                v.send_state(frame, publish=one)
            if not one:  # every state has left before any telemetry is encoded
                for v in vehicles:
                    v.publish_pending_truth()
            deadline = next_tick + period_wall
            latency = [math.nan] * self.count
            answered = 0
            ready: list[SimulatedVehicle] = vehicles
            while True:
                for v in ready:
                    v.poll()
                for v in vehicles:
                    if v.answer is not None and math.isnan(latency[v.index]):
                        latency[v.index] = time.monotonic() - sent[v.index]
                        v.take_answer()
                        answered += 1
                        if answered == self.count:
                            self._flush_telemetry()  # all in: Zenoh's turn while the period runs out
                            collector.after_answer()
                now = time.monotonic()
                if now >= deadline:
                    break
                ready = self._wait(deadline - now)
            self._flush_telemetry()
            if answered < self.count:  # no answer to collect after (an autopilot gone): collect now
                collector.after_answer()
            for v in vehicles:
                if math.isnan(latency[v.index]):
                    v.counters.deadline_misses += 1
                v.check_esc((v.sim.time_usec - v.last_valid_sim_usec) * 1e-6)
            self._rows(latency)
            self._heartbeats(now)
            self._progress(now)
            self._advance()
            next_tick = deadline
            if time.monotonic() > next_tick + period_wall:
                # We fell more than a period behind: count it and do not try to catch up in a burst.
                for v in vehicles:
                    v.counters.overruns += 1
                next_tick = time.monotonic()
        for v in vehicles:
            if v.pending_control is not None:  # the last control step never answered
                v.counters.control_deadline_misses += 1

    def run_realtime_phased(self) -> None:
        """Real time for a world of several vehicles, each on its own phase: vehicle i's state
        period starts i / N of a period after the world's, as independent vehicles' clocks do, so
        N autopilots are not all woken in the same instant (on a few cores their control steps would
        queue behind each other). Simulated time stays one: every vehicle steps t_k -> t_k+1 once a
        period; the world is watched at each t_k when all are there; each vehicle's answer, deadline
        and ESC timeout are its own, measured from its own state."""
        latency = self._answer_in_lockstep()
        self._rows(latency)
        self._advance()
        vehicles = self.vehicles
        n = self.count
        period_wall = self.sim.period_us * 1e-6 / self.options.speed
        phase = [k * period_wall / n for k in range(n)]
        sent = [0.0] * n
        answered = [True] * n
        """The answer to the vehicle's outstanding state has arrived (or nothing is outstanding)."""
        started = [False] * n
        done = [False] * n
        pending_latency = [math.nan] * n
        world_start = time.monotonic()
        while not all(done):
            self.stop.check()
            # The round begins: every vehicle is at the same simulated time.
            if all(started):
                self._observe_world()
            now = time.monotonic()
            self._flush_telemetry()
            self._heartbeats(now)
            self._progress(now)
            for v in vehicles:
                if done[v.index]:
                    continue
                slot = world_start + phase[v.index]
                while True:  # until this vehicle's slot: take whatever answers arrive
                    now = time.monotonic()
                    if now >= slot:
                        break
                    for ready in self._wait(slot - now):
                        ready.poll()
                    self._take_answers(sent, answered, pending_latency)
                self._take_answers(sent, answered, pending_latency)
                k = v.index
                if started[k]:
                    # Its period is over: account its answer, record the row, step its physics.
                    if not answered[k]:
                        v.counters.deadline_misses += 1
                    v.check_esc((v.sim.time_usec - v.last_valid_sim_usec) * 1e-6)
                    v.record_row(pending_latency[k])
                    v.advance()
                    if v.sim.time_usec >= self.end_usec:
                        done[k] = True
                        if v.pending_control is not None:  # the last control step never answered
                            v.counters.control_deadline_misses += 1
                        continue
                started[k] = True
                v.control_instant(v.sim.time_usec)
                frame = v.link.pack(v.sim.state_message())
                sent[k] = time.monotonic()
                v.send_state(frame, publish=False)
                answered[k] = False
                pending_latency[k] = math.nan
                v.publish_pending_truth()
            world_start += period_wall
            if time.monotonic() > world_start + period_wall:
                # A whole period behind: count it and do not try to catch up in a burst.
                for v in vehicles:
                    v.counters.overruns += 1
                world_start = time.monotonic()

    def _take_answers(self, sent: list[float], answered: list[bool], latency: list[float]) -> None:
        for v in self.vehicles:
            k = v.index
            if v.answer is not None and not answered[k]:
                latency[k] = time.monotonic() - sent[k]
                answered[k] = True
                v.take_answer()

    def finish_world(self) -> None:
        if self.world is not None:
            for event in self.world.finish():
                self._world_event(event)

    def all_counters(self) -> dict[str, int]:
        return self.vehicles[0].all_counters()

    def save_records(self, path: str) -> None:
        cpu = time.process_time()
        for v in self.vehicles:
            v.record.flight_wall_s = self.flight_wall_s
            v.record.cpu_s = cpu
            v.record.save(record_path_for(path, v.system_id, self.count), v.all_counters())
        world = self.world
        if world is not None:
            r = world.record
            events = r.events
            save_record(
                record_path_for(path, "world", self.count),
                {
                    "vehicles": np.asarray([v.system_id for v in self.vehicles], dtype=np.int64),
                    "origins_m": world.origins,
                    "time_usec": np.asarray(r.time_usec, dtype=np.int64),
                    "min_separation_m": np.asarray(r.min_separation_m, dtype=float),
                    "closest": np.asarray(r.closest, dtype=np.int64).reshape(len(r.closest), 2),
                    "event_time_usec": np.asarray([e.time_usec for e in events], dtype=np.int64),
                    "event_kind": np.asarray([e.kind for e in events], dtype=str),
                    "event_vehicles": np.asarray([(e.vehicle, e.other) for e in events], dtype=np.int64).reshape(
                        len(events), 2
                    ),
                    "event_distance_m": np.asarray([e.distance_m for e in events], dtype=float),
                    "event_text": np.asarray([e.text for e in events], dtype=str),
                    "flight_wall_s": np.asarray(self.flight_wall_s),
                    "cpu_s": np.asarray(cpu),
                },
                {
                    "near_misses": world.near_misses,
                    "collisions": world.collisions,
                },
            )

    def world_summary(self) -> str:
        world = self.world
        if world is None:
            return ""
        a, b = world.min_pair
        return (
            f"world of {self.count} vehicles: smallest separation {world.min_separation_m:.3f} m (vehicles {a} and {b}"
            f" at t = {world.min_usec * 1e-6:.2f} s), {world.near_misses} near misses, {world.collisions} collisions"
        )

    def close(self) -> None:
        for v in self.vehicles:
            v.link.close()
            if v.telemetry is not None and self.fleet_telemetry is None:
                v.telemetry.close()  # type: ignore[attr-defined]
        if self.fleet_telemetry is not None:
            self.fleet_telemetry.close()


def run_sitl(
    config: Config,
    options: SitlOptions,
    out: TextIO = sys.stdout,
    err: TextIO = sys.stderr,
    vehicles: Sequence[VehicleSpec] | None = None,
) -> int:
    """Run the simulator until the flight ends or a signal stops it; the process exit code.

    `vehicles`: the world's vehicles (None: the one vehicle of `config` and `options`).
    0: the flight ran to its end; 4: no autopilot (or it fell silent for sitl.autopilot_wait_s);
    128 + signal number: stopped by SIGINT or SIGTERM.
    """
    service = SitlService(config, options, out, err, vehicles)
    clock = f"{options.clock}{'' if options.clock == 'lockstep' else f' x{options.speed:g}'}"
    for v in service.vehicles:
        host, port = v.link.address
        until = (
            "ground-station session on the ground plane, until stopped"
            if v.end_usec == GROUND_SESSION_END_USEC
            else f"until t = {v.end_usec * 1e-6:.2f} s"
        )
        print(
            f"sitl: listening on udp:{host}:{port} (system id {v.system_id}, {clock}, {until})",
            file=out,
            flush=True,
        )
    if service.world is not None:
        w = service.world
        starts = "; ".join(
            f"{v.system_id} at ({', '.join(f'{c:g}' for c in v.spec.origin_m)})" for v in service.vehicles
        )
        print(
            f"sitl: one world of {service.count} vehicles, one {options.clock} clock; starts (m, ENU): {starts};"
            f" near miss under {float(np.min(w.near_m)):.2f} m, collision under {float(np.min(w.collision_m)):.2f} m",
            file=out,
            flush=True,
        )

    refused = prepare_for_real_time(0 if options.clock == "lockstep" else config.sitl.realtime_priority)
    if refused is not None:
        print(f"sitl: no real-time priority ({refused}): scheduled as any process", file=err, flush=True)
    # Real time only (lockstep never sleeps between states): the world's CPUs kept awake for the
    # flight, for the autopilots' wake-ups as much as the sitl's own. Released at exit.
    wakeup_request, refused = hold_cpu_wakeup_latency(
        -1 if options.clock == "lockstep" else config.sitl.cpu_wakeup_latency_us
    )
    if refused is not None:
        print(f"sitl: CPU wake-up latency left to the machine ({refused})", file=err, flush=True)
    code = 0
    started = time.monotonic()
    with service.stop.installed():
        try:
            service._wait_for_ground_station()
            service._wait_for_autopilot()
            flight_started = time.monotonic()
            if options.progress and service.count > 1:  # a fleet's launcher learns the flight began
                print(f"sitl: every autopilot connected: flying {service.count} vehicles", file=out, flush=True)
            if options.clock == "lockstep":
                service.run_lockstep()
            else:
                if service.count > 1 and options.stagger:
                    service.run_realtime_phased()
                else:
                    service.run_realtime()
            service.flight_wall_s = time.monotonic() - flight_started
            service._progress(time.monotonic(), force=True)
            service.log(
                f"flight complete at t = {service.time_usec * 1e-6:.2f} s ({time.monotonic() - started:.1f} s wall)"
            )
        except NoAutopilot as exc:
            service.log(f"error: {exc}")
            code = EXIT_NO_AUTOPILOT
        except StopRequested as exc:
            service.log(f"stopped by {exc} at t = {service.time_usec * 1e-6:.2f} s")
            code = 128 + exc.signum
        finally:
            service.finish_world()
            for v in service.vehicles:
                v.publish_pending_truth()
            if options.record_path:
                service.save_records(options.record_path)
            for v in service.vehicles:
                nonzero = {k: val for k, val in v.all_counters().items() if val}
                label = "counters" if service.count == 1 else f"vehicle {v.system_id} counters"
                print(f"sitl: {label} {nonzero}", file=err, flush=True)
            if service.world is not None:
                print(f"sitl: {service.world_summary()}", file=err, flush=True)
            service.close()
            if wakeup_request is not None:
                wakeup_request.close()  # withdraws the request
    return code


__all__ = [
    "SitlOptions",
    "SitlService",
    "Simulator",
    "VehicleSpec",
    "end_time_usec",
    "record_path_for",
    "run_sitl",
    "mavlink2",
]
