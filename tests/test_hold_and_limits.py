"""Hold always holds, and targets outside the vehicle's limits are refused: the real processes.

The real `python -m sitl` (ground plane, real time) and `python -m autopilot` (offset-free MPC),
pymavlink as the ground station, real MAVLink frames. Finding 2 repeated: during a DO_REPOSITION
50 m away, DO_SET_MODE AUTO.LOITER (QGroundControl's Hold, MAVSDK's action.hold()) was accepted
and the vehicle flew on; a DO_REPOSITION to NaN, NaN, 1e30 m was flown (a climb without end); a
mission item at the antipode or at 3e38 m was accepted. Hold from the other modes is tested on
the flight modes themselves (tests/test_flight_modes.py).
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from typing import TYPE_CHECKING, Any

import numpy as np
import pytest
from gcs_harness import ANSWER_BOUND_S

from quadmpc.config import Config
from quadmpc.frames import DEFAULT_HOME, geodetic_from_local_enu
from quadmpc.mavlink_transport import free_udp_port
from quadmpc.mavlink_transport import mavlink2 as m

if TYPE_CHECKING:
    from gcs_harness import GcsClient, ProcessVehicle

pytestmark = pytest.mark.slow

AUTO_LOITER = (4 << 16) | (3 << 24)
SPEED = 2.0
"""The simulator runs at twice real time; the streams are paced by the wall clock, so the test
asks for them twice as often as their defaults and sees them at their default simulated rates."""
TELEMETRY_PERIOD_S = 0.2
"""LOCAL_POSITION_NED's period in simulated time (its default 5 Hz, asked for at 10 Hz at twice
real time): the age of the position the test saw at Hold."""
POSITION_PERIOD_US = int(TELEMETRY_PERIOD_S / SPEED * 1e6)
CLOCK_PERIOD_US = POSITION_PERIOD_US
"""GPS_RAW_INT's period as the test asks for it (default 1 Hz): its time_usec is the simulated
time of the state the streams carry, the test's clock, read as often as the positions."""
WALL_PER_SIM_S = 10.0
"""Wall seconds a wait may take per simulated second before the simulator counts as hung: the sitl
runs in real time and falls behind on a loaded 2-core machine by far less than that; a wait ends
when simulated time gets there, so the bound only catches a simulator that stopped."""


def braking_bound_m(speed_m_s: float, config: Config | None = None) -> float:
    """How far past the point where Hold came a vehicle at `speed_m_s` may go before it stops.

    * Decelerating: the linear MPC plans |roll|, |pitch| <= tilt_max - tilt_margin (0.0335 rad),
      so the horizontal deceleration is at most g tan(theta) = 0.33 m/s^2, and braking from v
      takes v^2 / (2 g tan(theta)) (1.52 m from 1 m/s).
    * Tilting into the brake first: the x input bound u_max (0.3) gives a pitch acceleration of
      at most 2 k_F L u_max / I_y (0.336 rad/s^2); reaching theta bang-bang takes 2 sqrt(theta /
      alpha) (0.63 s), during which the vehicle goes on at up to v.
    * Hearing it: the next control instant (Ts, 0.2 s) and the age of the telemetry the test read
      the position from (one LOCAL_POSITION_NED period, 0.2 s), at v.

    For 1 m/s (MPC_XY_CRUISE's default): 1.52 + 0.63 + 0.4 = 2.55 m.
    """
    config = config or Config()
    mpc, vehicle = config.mpc, config.vehicle
    theta = mpc.tilt_max_rad - mpc.tilt_margin_rad
    deceleration = vehicle.gravity_m_s2 * math.tan(theta)
    pitch_acceleration = 2.0 * vehicle.thrust_gain * vehicle.arm_length_m * mpc.input_x[1] / vehicle.inertia_kg_m2[1]
    tilt_time = 2.0 * math.sqrt(theta / pitch_acceleration)
    latency = config.autopilot.sample_time_s + TELEMETRY_PERIOD_S
    return speed_m_s**2 / (2.0 * deceleration) + speed_m_s * (tilt_time + latency)


def test_the_braking_bound_of_the_default_vehicle():
    assert braking_bound_m(1.0) == pytest.approx(2.55, abs=0.01)
    assert braking_bound_m(0.0) == 0.0


class Session:
    """The test's ground station. Its clock is the simulated time the vehicle's telemetry carries
    (GPS_RAW_INT's time_usec, `sim_s`), so a wait for the vehicle to do something in a given time
    does not shrink when a loaded machine runs the simulator behind the wall clock."""

    def __init__(self, vehicle: ProcessVehicle, client: GcsClient) -> None:
        self.vehicle, self.client = vehicle, client
        self.sim_s = math.nan
        """Simulated time (s) of the newest GPS_RAW_INT read."""

    def state(self) -> tuple[np.ndarray, np.ndarray]:
        """Position and velocity (ENU) from the next LOCAL_POSITION_NED (and `sim_s` from the
        GPS_RAW_INTs read on the way)."""
        self.client.drain()
        while True:
            message = self.client.wait(["LOCAL_POSITION_NED", "GPS_RAW_INT"])
            assert message is not None, self.vehicle.logs()
            if message.get_type() == "GPS_RAW_INT":
                self.sim_s = message.time_usec * 1e-6
            elif not math.isnan(self.sim_s):
                p = message
                return np.array([p.y, p.x, -p.z]), np.array([p.vy, p.vx, -p.vz])

    def states_for(self, sim_s: float) -> Iterator[tuple[float, np.ndarray, np.ndarray]]:
        """(simulated seconds since the first, position, velocity) of each position read until
        `sim_s` simulated seconds have passed."""
        _ = self.state()
        start, wall_deadline = self.sim_s, time.monotonic() + WALL_PER_SIM_S * sim_s + 30.0
        while self.sim_s - start < sim_s:
            assert time.monotonic() < wall_deadline, f"simulated time stuck at {self.sim_s} s\n{self.vehicle.logs()}"
            p, v = self.state()
            yield self.sim_s - start, p, v

    def wait_sim(self, sim_s: float) -> tuple[np.ndarray, np.ndarray]:
        """Position and velocity once `sim_s` simulated seconds have passed."""
        *_, (_, p, v) = self.states_for(sim_s)
        return p, v

    def watch_hold(self, position: np.ndarray, velocity: np.ndarray, watch_s: float = 16.0) -> float:
        """After a Hold commanded at `position` (read just before, with `velocity`): the vehicle
        goes no farther past it than the braking bound, and ends stopped there (within one
        telemetry period at that speed plus 0.1 m of settling) over the last 3 of `watch_s`
        simulated seconds. How far past it went. (From 1 m/s it has settled by 8.4-9.7 s in five
        runs, once past 10 s: 16 s leaves the last 3 s of the watch 3 s after the latest seen.)"""
        speed = float(np.linalg.norm(velocity[:2]))
        direction = velocity[:2] / speed if speed > 0.05 else np.zeros(2)
        bound = braking_bound_m(speed)
        track = []
        for t, p, v in self.states_for(watch_s):
            track.append((t, float((p[:2] - position[:2]) @ direction), p, v))
        beyond = max(row[1] for row in track)
        assert beyond <= bound, f"went {beyond:.2f} m past the hold point at {speed:.2f} m/s (bound {bound:.2f} m)"
        settle = float(np.linalg.norm(velocity)) * TELEMETRY_PERIOD_S + 0.1
        last = [row for row in track if row[0] > watch_s - 3.0]
        for _, _, p, v in last:
            assert np.linalg.norm(p - position) < settle and np.linalg.norm(v) < 0.05, (p, v, position, settle)
        return beyond

    def command_with_text(self, command: int, *params: float) -> tuple[Any, list[str]]:
        p = list(params) + [0.0] * (7 - len(params))
        self.client.drain()
        self.client.mav.command_long_send(1, 1, command, 0, *p)
        return self._ack(command)

    def _ack(self, command: int) -> tuple[Any, list[str]]:
        texts: list[str] = []
        deadline = time.monotonic() + ANSWER_BOUND_S
        while time.monotonic() < deadline:
            message = self.client.wait(["COMMAND_ACK", "STATUSTEXT"], deadline - time.monotonic())
            if message is None:
                break
            if message.get_type() == "STATUSTEXT":
                texts.append(message.text)
            elif message.command == command:
                return message, texts
        raise AssertionError(f"no COMMAND_ACK for {command}\n{self.vehicle.logs()}")

    def upload(self, items: list) -> tuple[Any, list[str]]:
        """A mission upload; the MISSION_ACK and the STATUSTEXTs after it."""
        self.client.drain()
        self.client.mav.mission_count_send(1, 1, len(items), m.MAV_MISSION_TYPE_MISSION)
        ack = None
        while ack is None:
            message = self.client.wait(["MISSION_REQUEST_INT", "MISSION_ACK"])
            assert message is not None, "no mission request or ACK"
            if message.get_type() == "MISSION_ACK":
                ack = message
            else:
                self.client.mav.send(items[message.seq])
        # The ACK's STATUSTEXTs leave in one reply, before the next ATTITUDE (10 Hz) of the same
        # thread and socket: the texts are all here once one comes.
        texts: list[str] = []
        while (message := self.client.wait(["STATUSTEXT", "ATTITUDE"])).get_type() == "STATUSTEXT":
            texts.append(message.text)
        return ack, texts


def waypoint(seq: int, lat_e7: int, lon_e7: int, alt_m: float, command: int = m.MAV_CMD_NAV_WAYPOINT) -> Any:
    return m.MAVLink_mission_item_int_message(
        1, 1, seq, m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, command, 0, 1, 0, 0, 0, math.nan, lat_e7, lon_e7, alt_m
    )


def test_finding_2_repeated_hold_stops_a_goto_and_targets_beyond_the_limits_are_refused(tmp_path):
    from gcs_harness import GcsClient, ProcessVehicle

    port = free_udp_port()
    vehicle = ProcessVehicle(tmp_path, gcs_port=port, speed=SPEED)
    client = GcsClient(port)
    s = Session(vehicle, client)
    try:
        assert client.wait("HEARTBEAT", 20.0) is not None, vehicle.logs()
        # The telemetry clock (GPS_RAW_INT) as often as the positions it dates.
        assert client.command(511, 24, CLOCK_PERIOD_US).result == m.MAV_RESULT_ACCEPTED
        assert client.command(511, 32, POSITION_PERIOD_US).result == m.MAV_RESULT_ACCEPTED
        deadline = time.monotonic() + 20.0
        while client.command(400, 1).result != m.MAV_RESULT_ACCEPTED:
            assert time.monotonic() < deadline, vehicle.logs()
            time.sleep(0.2)  # the retries' pace (refused until a healthy state arrives), not a wait
        assert client.command(22, 0, 0, 0, math.nan, 0, 0, 2.5).result == m.MAV_RESULT_ACCEPTED
        assert client.wait("GLOBAL_POSITION_INT", 30.0, lambda g: abs(g.relative_alt - 2500) < 50), vehicle.logs()
        s.wait_sim(2.0)  # a settled hover before the goto

        # A goto 50 m north (what QGroundControl's "Go to location" and MAVSDK's goto_location send).
        lat, lon, _ = geodetic_from_local_enu(np.array([0.0, 50.0, 2.5]), DEFAULT_HOME)
        ack, _ = s.command_with_text(192, -1, 1, 0, math.nan, float(lat), float(lon), DEFAULT_HOME.alt_m + 2.5)
        assert ack.result == m.MAV_RESULT_ACCEPTED
        deadline = time.monotonic() + 20.0
        while True:
            position, velocity = s.state()
            if position[1] > 5.0 and np.linalg.norm(velocity) > 0.9:
                break
            assert time.monotonic() < deadline, f"not under way: {position} {velocity}"

        # Hold, as QGroundControl and MAVSDK send it: DO_SET_MODE AUTO.LOITER.
        ack, texts = s.command_with_text(176, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 4, 3)
        assert ack.result == m.MAV_RESULT_ACCEPTED, texts
        beyond = s.watch_hold(position, velocity)
        assert beyond > 0.3  # it did brake from speed: the hold point is behind it, not the old target
        beat = client.wait("HEARTBEAT", 3.0, lambda h: h.get_srcComponent() == 1)
        assert beat.custom_mode == AUTO_LOITER
        hold_point = s.state()[0]

        # A goto to NaN, NaN, 1e30 m (COMMAND_LONG and COMMAND_INT): refused with the reason.
        ack, texts = s.command_with_text(192, -1, 1, 0, math.nan, math.nan, math.nan, 1e30)
        assert ack.result == m.MAV_RESULT_DENIED and any("Reposition denied: alt" in t for t in texts), texts
        client.mav.command_int_send(
            1, 1, m.MAV_FRAME_GLOBAL_RELATIVE_ALT_INT, 192, 0, 0, -1, 1, 0, math.nan, 2**31 - 1, 2**31 - 1, 3e38
        )
        ack, texts = s._ack(192)
        assert ack.result == m.MAV_RESULT_DENIED and any("alt" in t for t in texts), texts
        # Mission items beyond the limits: the upload refused with the field and why, the
        # stored mission (the preloaded "MPC" letters) unchanged, nothing flown.
        home = (int(round(DEFAULT_HOME.lat_deg * 1e7)), int(round(DEFAULT_HOME.lon_deg * 1e7)))
        antipode = (-home[0], int(round((DEFAULT_HOME.lon_deg - 180.0) * 1e7)))
        ack, texts = s.upload([waypoint(0, *home, 3.0), waypoint(1, *antipode, 10.0)])
        assert ack.type == m.MAV_MISSION_INVALID_PARAM5_X and any("km from home" in t for t in texts), texts
        ack, texts = s.upload([waypoint(0, *home, 3.0), waypoint(1, *home, 3e38)])
        assert ack.type == m.MAV_MISSION_INVALID_PARAM7 and any("alt" in t for t in texts), texts
        client.mav.mission_request_list_send(1, 1, m.MAV_MISSION_TYPE_MISSION)
        assert client.wait("MISSION_COUNT").count == 17
        position, velocity = s.wait_sim(3.0)  # none of it flown in 3 s
        assert np.linalg.norm(position - hold_point) < 0.1 and np.linalg.norm(velocity) < 0.05

        # Hold from a mission, by the SET_MODE message (MAVProxy's "mode loiter"): where it is.
        ack, _ = s.command_with_text(300, 0, 0)
        assert ack.result == m.MAV_RESULT_ACCEPTED
        position, velocity = s.wait_sim(6.0)
        assert np.linalg.norm(position - hold_point) > 0.5  # the mission had moved it
        client.mav.set_mode_send(1, m.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, AUTO_LOITER)
        s.watch_hold(position, velocity)
        assert client.wait("HEARTBEAT", 3.0, lambda h: h.get_srcComponent() == 1).custom_mode == AUTO_LOITER
        assert vehicle.alive(), vehicle.logs()
    finally:
        client.close()
        vehicle.close()
