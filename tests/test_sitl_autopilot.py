"""sitl and autopilot as real processes on loopback UDP: the simulator link's promises, over the wire.

Every port is ephemeral (the sitl binds port 0 and prints it; test sockets bind port 0), so these
tests can run next to other flights on the same machine. Telemetry is off (--no-telemetry):
nothing here should reach someone else's ground station.
"""

from __future__ import annotations

import math
import re
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from quadmpc.mavlink_transport import ARMED_MODE, MavlinkCodec, UdpMavlinkEndpoint, mavlink2

ROOT = Path(__file__).resolve().parent.parent
HOME = (46.5191, 6.5668, 400.0)


def start_sitl(tmp: Path, *args: str, name: str = "sitl") -> tuple[subprocess.Popen, int, Path]:
    """A sitl on a free port; returns the process, its port and its stderr file."""
    err = tmp / f"{name}.err"
    proc = subprocess.Popen(
        [sys.executable, "-m", "sitl", "--sim-port", "0", "--no-telemetry", *args],
        cwd=ROOT,
        stdout=subprocess.PIPE,
        stderr=open(err, "w"),
        text=True,
    )
    line = proc.stdout.readline()
    match = re.search(r"listening on udp:127\.0\.0\.1:(\d+)", line)
    assert match, f"sitl did not start: {line!r} {err.read_text()}"
    return proc, int(match.group(1)), err


def start_autopilot(tmp: Path, port: int, *args: str, name: str = "autopilot") -> tuple[subprocess.Popen, Path]:
    err = tmp / f"{name}.err"
    proc = subprocess.Popen(
        [sys.executable, "-m", "autopilot", "--sim-port", str(port), "--no-telemetry", *args],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=open(err, "w"),
        text=True,
    )
    return proc, err


def stop(proc: subprocess.Popen, sig: int = signal.SIGTERM) -> int:
    if proc.poll() is None:
        proc.send_signal(sig)
        try:
            proc.wait(15)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait()
    return proc.returncode


def counters(npz: Path) -> dict[str, int]:
    with np.load(npz) as data:
        return {k.removeprefix("counter_"): int(data[k]) for k in data.files if k.startswith("counter_")}


def write_config(tmp: Path, text: str) -> str:
    path = tmp / "config.toml"
    path.write_text(text)
    return str(path)


def fly_pair(
    tmp: Path,
    scenario: str,
    controller: str,
    duration: float,
    *extra: str,
    sitl_extra: tuple[str, ...] = (),
    via_port=None,
) -> tuple[Path, Path, str]:
    """Fly sitl + autopilot to the end; the two records and the sitl's log."""
    s_rec, a_rec = tmp / "sitl.npz", tmp / "autopilot.npz"
    common = ["--scenario", scenario, "--controller", controller, "--duration", str(duration), *extra]
    sitl, port, sitl_err = start_sitl(tmp, *common, *sitl_extra, "--record", str(s_rec))
    autopilot = None
    try:
        target_port = via_port(port) if via_port else port
        autopilot, _ = start_autopilot(tmp, target_port, *common, "--record", str(a_rec))
        assert sitl.wait(120) == 0, sitl_err.read_text()
        assert stop(autopilot) == 0
    finally:
        stop(sitl)
        if autopilot is not None:
            stop(autopilot)
    return s_rec, a_rec, sitl_err.read_text()


def joined(s_rec: Path, a_rec: Path):
    from quadmpc.launch.fly import flight_record_from_parts

    return flight_record_from_parts(s_rec, a_rec, "x", "lockstep", 0.2, -0.1)


@pytest.mark.slow
def test_lockstep_mpc_path_through_mavlink_matches_the_in_process_loop(tmp_path: Path) -> None:
    """The same controller and RK4 physics at the same rate; the only difference is what HIL_STATE
    carries. Bound: the measurement differs from the truth by at most half a quantum (lat 0.56 cm,
    lon 0.39 cm, alt 0.05 cm, velocity 0.5 cm/s, float32 angles); the closed loop passes such an
    error to the position with a gain of order one, so each axis' RMS difference must stay below
    the quantum, about 1 cm, and 2 cm is a safe test bound (measured: about 0.3 cm)."""
    from quadmpc.config import config_from_dict
    from quadmpc.launch.closed_loop import run_closed_loop

    s_rec, a_rec, _ = fly_pair(tmp_path, "mpc-path", "offset-free", 40.0)
    through_link = joined(s_rec, a_rec)
    config = config_from_dict(
        {"disturbance": {"rotor_bias": -0.1}, "plant": {"integrator": "rk4", "physics_rate_hz": 250.0}}
    )
    in_process = run_closed_loop(config, "mpc-path", "offset-free")
    assert through_link.n_steps == in_process.n_steps == 200
    np.testing.assert_allclose(through_link.t_s, in_process.t_s, atol=1e-9)
    np.testing.assert_allclose(through_link.reference, in_process.reference)
    difference = through_link.state[:, 9:12] - in_process.state[:, 9:12]
    rms = np.sqrt(np.mean(difference**2, axis=0))
    assert np.all(rms < 0.02), rms
    # And it flew the path: within the in-process run's own tracking error, to a few millimetres.
    assert (
        abs(
            np.sqrt(np.mean((through_link.state[:, 9:12] - through_link.reference[:, :3]) ** 2))
            - np.sqrt(np.mean((in_process.state[:, 9:12] - in_process.reference[:, :3]) ** 2))
        )
        < 0.01
    )
    c = counters(s_rec)
    # Re-sends may happen (a slow step on a loaded machine outlasts the 50 ms re-send timeout);
    # the autopilot answers a re-sent state with the same cached command, so they change nothing.
    assert c["answers"] == 2000 and c["link_garbage"] == 0


ANSWER_BOUND_S = 30.0
"""How long a state that must be answered may take: answers take milliseconds, and a wait ends at
the first one, so the bound only has to be far above a loaded machine's worst (seconds)."""
QUIET_S = 1.0
"""How long a datagram that must not be answered is given before the next one is sent. A correct
autopilot never answers it, so the time cannot make this pass or fail falsely; it has to be long
enough that the autopilot has read the datagram alone (of several states waiting at once only the
newest is handled, and a state superseded unread would show in the counters below)."""


class FakeSimulator:
    """The test's side of the simulator link: a socket the autopilot connects to."""

    def __init__(self, system_id: int = 1) -> None:
        self.link = UdpMavlinkEndpoint("127.0.0.1", 0, system_id, 25)
        self.other = MavlinkCodec(99, 25)
        self.autopilot = None

    def wait_for_heartbeat(self, timeout_s: float = 30.0) -> None:
        deadline = time.monotonic() + timeout_s
        while self.autopilot is None and time.monotonic() < deadline:
            self.link.wait_readable(0.1)
            for message, sender in self.link.receive():
                if message.get_type() == "HEARTBEAT":
                    self.autopilot = sender
        assert self.autopilot is not None, "no autopilot heartbeat"

    def state(self, time_usec: int, z_m: float = 0.0, codec: MavlinkCodec | None = None, nan: bool = False) -> bytes:
        from sitl.hil_link import hil_state_message

        truth = np.zeros(12)
        truth[11] = z_m
        message = hil_state_message(truth, np.zeros(3), HOME, time_usec, 9.81)
        if nan:
            message.roll = math.nan
        return (codec or self.link.codec).pack(message)

    def exchange(self, frame: bytes, timeout_s: float = ANSWER_BOUND_S) -> list:
        """Send one datagram; the HIL_ACTUATOR_CONTROLS that come back, returned at the first one
        (for a state that must be answered, the bound is only there for a hung process), or [] after
        timeout_s (for a datagram that must not be: pass QUIET_S)."""
        self.link.send_frame(frame, self.autopilot)
        answers = []
        deadline = time.monotonic() + timeout_s
        while time.monotonic() < deadline:
            self.link.wait_readable(deadline - time.monotonic())
            answers += [m for m, _ in self.link.receive() if m.get_type() == "HIL_ACTUATOR_CONTROLS"]
            if answers:
                break
        return answers


def test_autopilot_answers_valid_states_and_refuses_bad_ones(tmp_path: Path) -> None:
    sim = FakeSimulator()
    a_rec = tmp_path / "autopilot.npz"
    autopilot, err = start_autopilot(
        tmp_path, sim.link.address[1], "--scenario", "hover", "--controller", "lmpc", "--record", str(a_rec)
    )
    try:
        sim.wait_for_heartbeat()
        [first] = sim.exchange(sim.state(0))
        assert first.time_usec == 0 and first.mode == ARMED_MODE and first.flags == 1
        assert all(0.0 <= c <= 1.0 for c in first.controls[:4]) and first.controls[4:] == [0.0] * 12
        assert sim.exchange(sim.state(20_000, nan=True), QUIET_S) == []  # NaN: ignored
        [second] = sim.exchange(sim.state(20_000))
        assert second.time_usec == 20_000
        assert sim.exchange(sim.state(10_000), QUIET_S) == []  # older: ignored
        assert sim.exchange(sim.state(20_000)) != []  # re-sent state: answered again
        assert sim.exchange(sim.state(40_000, codec=sim.other), QUIET_S) == []  # system id 99: ignored
        frame = sim.state(40_000)
        for bad in (b"\x01\x02garbage", frame[:30], frame[:-2] + b"\x00\x00"):
            assert sim.exchange(bad, QUIET_S) == []  # garbage, truncated, bad CRC
        [third] = sim.exchange(frame)
        assert third.time_usec == 40_000
        # Time jumps far back: a restarted simulator. The autopilot resets and answers.
        assert sim.exchange(sim.state(3_000_000)) != []
        [restart] = sim.exchange(sim.state(0))
        assert restart.time_usec == 0
    finally:
        assert stop(autopilot) == 0, err.read_text()
        sim.link.close()
    c = counters(a_rec)
    assert c["invalid_states"] == 1 and c["non_increasing_states"] == 1 and c["repeated_states"] == 1
    assert c["link_unexpected_system"] == 1
    assert c["link_garbage"] == 1 and c["link_truncated"] == 1 and c["link_bad_crc"] == 1
    assert c["simulator_restarts"] == 1 and c["controller_resets"] == 1
    assert "simulator restart" in err.read_text()


def test_sitl_drops_bad_datagrams_and_foreign_systems_then_flies(tmp_path: Path) -> None:
    s_rec, a_rec = tmp_path / "sitl.npz", tmp_path / "autopilot.npz"
    common = ["--scenario", "hover", "--controller", "lmpc", "--duration", "1"]
    sitl, port, sitl_err = start_sitl(tmp_path, *common, "--record", str(s_rec))
    autopilot = None
    try:
        intruder = MavlinkCodec(42, 1)
        good = MavlinkCodec(1, 1)
        frame = good.pack(mavlink2.MAVLink_hil_actuator_controls_message(0, [0.5] * 16, ARMED_MODE, 1))
        with UdpMavlinkEndpoint("127.0.0.1", 0, 42, 1) as probe:
            for datagram in (
                b"\xff" * 40,
                frame[:15],
                frame[:-1] + bytes([frame[-1] ^ 1]),
                intruder.pack(mavlink2.MAVLink_heartbeat_message(2, 8, 0, 0, 3, 3)),
            ):
                probe.send_frame(datagram, ("127.0.0.1", port))
            time.sleep(0.3)
            assert sitl.poll() is None  # still waiting: none of that was an autopilot
        autopilot, _ = start_autopilot(tmp_path, port, *common, "--record", str(a_rec))
        assert sitl.wait(60) == 0, sitl_err.read_text()
    finally:
        stop(sitl)
        if autopilot is not None:
            stop(autopilot)
    c = counters(s_rec)
    assert c["link_garbage"] == 1 and c["link_truncated"] == 1 and c["link_bad_crc"] == 1
    assert c["link_unexpected_system"] == 1 and c["answers"] == 50 and c["autopilot_changes"] == 0


class LossyRelay:
    """A UDP relay between autopilot and simulator that drops chosen actuator datagrams."""

    def __init__(self, sim_port: int, drop_every: int) -> None:
        self.link = UdpMavlinkEndpoint("127.0.0.1", 0, 1, 0)
        self.sim = ("127.0.0.1", sim_port)
        self.drop_every = drop_every
        self.autopilot = None
        self.actuators = 0
        self.dropped = 0
        self.running = True
        self.thread = threading.Thread(target=self._run, daemon=True)
        self.thread.start()

    def _run(self) -> None:
        sock = self.link.sock
        while self.running:
            if not self.link.wait_readable(0.1):
                continue
            while True:
                try:
                    data, sender = sock.recvfrom(65535)
                except BlockingIOError:
                    break
                if sender == self.sim:
                    if self.autopilot:
                        sock.sendto(data, self.autopilot)
                    continue
                self.autopilot = sender
                if len(data) > 12 and data[7] == 93:  # HIL_ACTUATOR_CONTROLS, MAVLink 2 msgid byte
                    self.actuators += 1
                    if self.actuators % self.drop_every == 0:
                        self.dropped += 1
                        continue
                sock.sendto(data, self.sim)

    def close(self) -> None:
        self.running = False
        self.thread.join(2)
        self.link.close()


def test_lost_actuator_messages_are_recovered_by_the_resend(tmp_path: Path) -> None:
    relays: list[LossyRelay] = []

    def via_relay(port: int) -> int:
        relays.append(LossyRelay(port, drop_every=37))
        return relays[0].link.address[1]

    try:
        s_rec, a_rec, _ = fly_pair(tmp_path, "step", "lmpc", 4.0, via_port=via_relay)
    finally:
        for relay in relays:
            relay.close()
    dropped = relays[0].dropped
    assert dropped >= 5
    s, a = counters(s_rec), counters(a_rec)
    assert s["resends"] >= dropped and s["answers"] == 200
    assert a["repeated_states"] >= dropped
    # The re-sends changed nothing: the flight is the in-process one, to HIL_STATE quantisation.
    from quadmpc.config import config_from_dict
    from quadmpc.launch.closed_loop import run_closed_loop

    record = joined(s_rec, a_rec)
    reference = run_closed_loop(
        config_from_dict({"disturbance": {"rotor_bias": -0.1}, "plant": {"integrator": "rk4"}}), "step", "lmpc", 4.0
    )
    assert np.sqrt(np.mean((record.state[:, 9:12] - reference.state[:, 9:12]) ** 2)) < 0.02


@pytest.mark.slow
def test_killed_autopilot_stops_the_motors_and_a_new_one_flies_again(tmp_path: Path) -> None:
    """Every step below waits for an event the sitl reports (its progress on stdout, its log), never
    for a duration. In lockstep the ESC timeout is wall time while the simulated time waits, so a
    loaded machine that leaves the first autopilot unscheduled past 0.3 s adds an ESC timeout that
    changes nothing in the flight (its own next answer restarts the motors): the count is at least
    the kill's, and the kill's is the one a new autopilot takes over from."""
    config = write_config(tmp_path, "[sitl]\nesc_timeout_s = 0.3\nresend_timeout_s = 0.02\n")
    s_rec, a2_rec = tmp_path / "sitl.npz", tmp_path / "autopilot2.npz"
    # Long enough in simulated time that the first autopilot is surely killed mid-flight however fast
    # lockstep runs.
    common = ["--config", config, "--scenario", "step", "--controller", "offset-free", "--duration", "60"]
    sitl, port, sitl_err = start_sitl(tmp_path, *common, "--record", str(s_rec), "--progress")
    first = second = None
    try:
        first, _ = start_autopilot(tmp_path, port, *common, name="autopilot1")
        # Let it fly 2 s of simulated time (the sitl's progress lines, every 0.5 s of wall time).
        for line in sitl.stdout:
            progress = re.match(r"sitl: t ([0-9.]+) s", line)
            if progress and float(progress.group(1)) >= 2.0:
                break
        else:
            raise AssertionError(f"the sitl ended before the kill: {sitl_err.read_text()}")
        timeouts_before = sitl_err.read_text().count("ESC timeout")
        first.kill()  # no goodbye: as a crash
        first.wait()
        deadline = time.monotonic() + 30
        while sitl_err.read_text().count("ESC timeout") == timeouts_before:
            assert time.monotonic() < deadline, sitl_err.read_text()
            time.sleep(0.05)
        assert "motors stopped" in sitl_err.read_text()
        assert sitl.poll() is None
        second, _ = start_autopilot(tmp_path, port, *common, "--record", str(a2_rec), name="autopilot2")
        assert sitl.wait(120) == 0, sitl_err.read_text()
        assert stop(second) == 0
    finally:
        for proc in (sitl, first, second):
            if proc is not None:
                stop(proc)
        sitl.stdout.close()
    c = counters(s_rec)
    log = sitl_err.read_text()
    assert c["esc_timeouts"] == log.count("ESC timeout") >= 1, log
    assert c["autopilot_changes"] == 1 and c["answers"] == 3000
    with np.load(a2_rec) as a2, np.load(s_rec) as s:
        restart_us = int(a2["time_usec"][0])
        assert 2_000_000 <= restart_us < 60_000_000  # it took over mid-flight, at the simulator's time
        final = s["truth"][-1]
    # ... and flew the step to its target (2 m in x, y, z) by the end.
    np.testing.assert_allclose(final[9:12], [2.0, 2.0, 2.0], atol=0.15)
    assert "valid actuator controls again" in log


def test_sitl_without_autopilot_gives_a_clear_error(tmp_path: Path) -> None:
    config = write_config(tmp_path, "[sitl]\nautopilot_wait_s = 0.5\n")
    sitl, _port, err = start_sitl(tmp_path, "--config", config, "--scenario", "hover")
    try:
        assert sitl.wait(30) == 4
    finally:
        stop(sitl)
    assert "no autopilot within 0.5 s" in err.read_text()


def realtime_flight(tmp_path: Path, speed: float, duration: float) -> dict[str, int]:
    """A real-time flight; its sitl counters, and the autopilot's as `autopilot_<name>`. A control
    deadline is met when the answer to the state at a control instant arrives before the next
    control instant (Ts later in simulated time): the controller's own deadline. `deadline_misses`
    (an answer later than one state period) is reported, not asserted: the linear MPC's worst
    steps on the path's corners take ~40 ms."""
    # The ESC timeout at 5 s: it is not what this measures, and at its default (0.5 s) a loaded
    # machine that leaves the autopilot unscheduled that long would stop the motors mid-path.
    config = write_config(tmp_path, "[sitl]\nesc_timeout_s = 5.0\n")
    s_rec, a_rec, log = fly_pair(
        tmp_path,
        "mpc-path",
        "offset-free",
        duration,
        "--clock",
        "realtime",
        "--speed",
        str(speed),
        sitl_extra=("--config", config),
    )
    c = counters(s_rec)
    c.update({f"autopilot_{k}": v for k, v in counters(a_rec).items()})
    with np.load(s_rec) as s:
        wall = float(s["flight_wall_s"])
    assert wall >= 0.95 * duration / speed  # it did run on the wall clock
    return c


@pytest.mark.slow
def test_realtime_at_speed_1_keeps_every_deadline_over_the_first_24_s_of_the_path(tmp_path: Path) -> None:
    """The path's first 24 s: the climb, the "M" with its corners (where the steps are longest)."""
    c = realtime_flight(tmp_path, 1.0, 24.0)
    assert c["states_sent"] == 1200 and c["esc_timeouts"] == 0
    # The autopilot's own account: once it has read a state, no answer left later than Ts (the
    # step budget answers on time whatever the solver does). This does not depend on the load.
    assert c["autopilot_deadline_misses"] == 0
    # Most control instants were answered by the feedback law prepared after the step before (the
    # default in real time), and every one of those answers was its step's own command (the full
    # step that ran after it counts an answer more than 1e-6 off as a mismatch).
    assert c["autopilot_feedback_answers"] >= 60, c
    assert c["autopilot_feedback_mismatches"] == 0
    # Seen from the simulator, a control answer can also be late because the OS did not run the
    # autopilot for Ts (200 ms) on a 2-core machine shared with other work (measured 0 on a quiet
    # machine, up to 3 of the 200 instants with five other test processes running): a property of
    # the machine's load, not of the code, so it is reported here and measured by `quadmpc bench
    # link` (HIL_STATE out to actuator in), not asserted.
    print(f"control deadline misses seen by the simulator: {c['control_deadline_misses']} of 120")
