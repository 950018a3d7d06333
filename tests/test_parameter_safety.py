"""PARAM_SET against the real processes while the vehicle hovers: nothing a ground station sets
ends the autopilot or moves the vehicle off its hover point.

The real `python -m sitl` (ground plane, real time at --speed SPEED) and `python -m autopilot`
(offset-free MPC), pymavlink as the ground station on a free port. One hover session for the
module: takeoff to 2.5 m, then finding 1 repeated (EST_Q_DIST = 3.4e38, a finite float32 the
configuration alone accepts, used to make the first control step raise LinAlgError), a value in
range whose rebuild fails, and the property: any parameter, any float32.
"""

from __future__ import annotations

import math
import time
from collections.abc import Iterator
from dataclasses import dataclass
from typing import TYPE_CHECKING

import numpy as np
import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from autopilot.flight.parameters import PARAMETERS, ParameterSpec, ParameterTable
from quadmpc.config import Config, GcsSettings
from quadmpc.mavlink_transport import free_udp_port
from quadmpc.mavlink_transport import mavlink2 as m

if TYPE_CHECKING:
    from gcs_harness import GcsClient, ProcessVehicle

pytestmark = pytest.mark.slow

SPEED = 2.0
"""Simulated seconds per wall second (the sitl's --speed): the examples fly 1 s each in 0.5 s."""
CLOCK_PERIOD_US = 100_000
"""GPS_RAW_INT's period as the tests ask for it (1 Hz by default): its time_usec, the simulated time
of the state the streams carry, is the clock `Hover.fly` waits on."""
WALL_PER_SIM_S = 10.0
"""Wall seconds a wait may take per simulated second before the simulator counts as hung: far
more than a loaded 2-core machine slows it; the wait ends when simulated time gets there."""
HOVER_ALT_M = 2.5
HOVER_TOLERANCE_M = 0.5
"""How far from the hover point the vehicle may be after any PARAM_SET (the brief's bound)."""
TABLE = ParameterTable(Config(), GcsSettings())
DEFAULTS = {spec.name: TABLE.defaults[i] for i, spec in enumerate(PARAMETERS)}


def f32(value: float) -> float:
    return float(np.float32(value))


@dataclass
class Hover:
    vehicle: ProcessVehicle
    client: GcsClient
    point: np.ndarray
    """Where the vehicle hovers (ENU m from home)."""

    def position(self) -> np.ndarray:
        """The vehicle's position from the next LOCAL_POSITION_NED (ENU m)."""
        self.client.drain()
        p = self.client.wait("LOCAL_POSITION_NED", 3.0)
        assert p is not None, self.vehicle.logs()
        return np.array([p.y, p.x, -p.z])

    def fly(self, simulated_s: float) -> None:
        """Until `simulated_s` more simulated seconds have passed, by the simulated time the
        vehicle's GPS_RAW_INT carries (a loaded machine that runs the sitl behind its speed makes
        this longer in wall time, never shorter in flight)."""
        self.client.drain()
        first = self.client.wait("GPS_RAW_INT")
        assert first is not None, self.vehicle.logs()
        deadline = time.monotonic() + 30.0 + WALL_PER_SIM_S * simulated_s
        while True:
            clock = self.client.wait("GPS_RAW_INT")
            assert clock is not None and time.monotonic() < deadline, f"simulated time stuck\n{self.vehicle.logs()}"
            if clock.time_usec - first.time_usec >= simulated_s * 1e6:
                return

    def assert_hovering(self, what: str) -> None:
        assert self.vehicle.alive(), f"{what}: a process ended\n{self.vehicle.logs()}"
        off = float(np.linalg.norm(self.position() - self.point))
        assert off < HOVER_TOLERANCE_M, f"{what}: {off:.2f} m off the hover point\n{self.vehicle.logs()[-3000:]}"

    def param_set(
        self, name: str, value: float, timeout_s: float = 15.0, trailing_s: float = 0.3
    ) -> tuple[float, list[str]]:
        """PARAM_SET; the value the vehicle answers with and the STATUSTEXTs around the answer
        (those within `trailing_s` after it too: 0 when the texts are not read)."""
        self.client.drain()
        self.client.mav.param_set_send(1, 1, name.encode(), value, m.MAV_PARAM_TYPE_REAL32)
        texts: list[str] = []
        deadline = time.monotonic() + timeout_s
        answer = None
        while answer is None:
            message = self.client.wait(["PARAM_VALUE", "STATUSTEXT"], deadline - time.monotonic())
            assert message is not None, f"no PARAM_VALUE for {name} = {value!r}\n{self.vehicle.logs()[-3000:]}"
            if message.get_type() == "STATUSTEXT":
                texts.append(message.text)
            elif message.param_id == name:
                answer = float(message.param_value)
        # Why (refused) or "rebuilt" (accepted) follows the answer at once.
        while trailing_s > 0 and (message := self.client.wait("STATUSTEXT", trailing_s)) is not None:
            texts.append(message.text)
        return answer, texts


@pytest.fixture(scope="module")
def hover(tmp_path_factory) -> Iterator[Hover]:
    from gcs_harness import GcsClient, ProcessVehicle

    port = free_udp_port()
    vehicle = ProcessVehicle(tmp_path_factory.mktemp("hover"), gcs_port=port, speed=SPEED)
    client = GcsClient(port)
    try:
        assert "ground plane" in vehicle.sitl_banner
        assert client.wait("HEARTBEAT", 20.0) is not None, vehicle.logs()
        assert client.command(511, 24, CLOCK_PERIOD_US).result == m.MAV_RESULT_ACCEPTED  # the test's clock
        deadline = time.monotonic() + 20.0
        while client.command(400, 1).result != m.MAV_RESULT_ACCEPTED:  # until the first healthy state
            assert time.monotonic() < deadline, vehicle.logs()
            time.sleep(0.2)
        assert client.command(22, 0, 0, 0, math.nan, 0, 0, HOVER_ALT_M).result == m.MAV_RESULT_ACCEPTED
        up = client.wait("GLOBAL_POSITION_INT", 30.0, lambda g: abs(g.relative_alt - HOVER_ALT_M * 1000) < 30)
        assert up is not None, vehicle.logs()
        session = Hover(vehicle, client, np.zeros(3))
        session.fly(4.0)
        session.point = session.position()
        assert abs(session.point[2] - HOVER_ALT_M) < 0.05
        yield session
        assert vehicle.alive(), vehicle.logs()
    finally:
        client.close()
        vehicle.close()


def test_finding_1_repeated_out_of_range_and_unbuildable_values_refused_in_flight(hover):
    # Finding 1: echoed, "rebuilt", the first step raised LinAlgError and the vehicle fell. Now the
    # range refuses it (1e-12..1e2): the old value comes back, then why.
    old = DEFAULTS["EST_Q_DIST"]
    value, texts = hover.param_set("EST_Q_DIST", 3.4e38)
    assert value == f32(old)
    assert any("Param refused: EST_Q_DIST" in t and "<= 100" in t for t in texts), texts
    hover.fly(5.0)
    hover.assert_hovering("EST_Q_DIST = 3.4e38")

    # In range, but the controller cannot be built from it (no position weight on z: the LQR loop
    # is not stable, no invariant terminal set): tried in the worker, refused with the reason.
    value, texts = hover.param_set("MPC_QZ_POS", 0.0)
    assert value == f32(DEFAULTS["MPC_QZ_POS"])
    joined = "".join(texts)
    assert "Param refused: MPC_QZ_POS" in joined and "not stable" in joined, texts
    hover.client.mav.param_request_read_send(1, 1, b"MPC_QZ_POS", -1)
    read = hover.client.wait("PARAM_VALUE", 3.0, lambda v: v.param_id == "MPC_QZ_POS")
    assert read.param_value == f32(DEFAULTS["MPC_QZ_POS"])
    assert "MPC_QZ_POS refused, offset-free kept" in hover.vehicle.autopilot_err.read_text()
    hover.fly(3.0)
    hover.assert_hovering("MPC_QZ_POS = 0")

    # In range and flying the nominal model, but under the rotor bias the vehicle has learned
    # (the course's -0.1 a rotor, which the test's sitl flies) a z input of at most 0.01 cannot
    # hold it up: the trial, continuing from the controller flying, refuses it (it once dropped
    # the vehicle 2.5 m in half a second).
    value, texts = hover.param_set("MPC_UZ_MAX", 0.01)
    assert value == f32(DEFAULTS["MPC_UZ_MAX"])
    joined = "".join(texts)
    assert "Param refused: MPC_UZ_MAX" in joined and "m off the reference" in joined, texts
    hover.fly(2.0)
    hover.assert_hovering("MPC_UZ_MAX = 0.01")

    # A good change still flies: answered once built and tried, then in force.
    value, texts = hover.param_set("MPC_HORIZON", 25.0)
    assert value == 25.0 and any("rebuilt" in t for t in texts), texts
    value, _ = hover.param_set("MPC_HORIZON", DEFAULTS["MPC_HORIZON"])
    assert value == DEFAULTS["MPC_HORIZON"]
    hover.fly(2.0)
    hover.assert_hovering("MPC_HORIZON 25 and back")
    assert "swapped in" in hover.vehicle.autopilot_err.read_text()


def _interesting(spec: ParameterSpec) -> st.SearchStrategy[float]:
    lo, hi = TABLE.range_of(spec)
    edges = [
        lo,
        hi,
        float(np.nextafter(np.float32(lo), np.float32(-np.inf))),
        float(np.nextafter(np.float32(hi), np.float32(np.inf))),
        0.0,
        -0.0,
        1.4e-45,  # the smallest subnormal float32
        -1.0,
        3.4e38,
        -3.4e38,
        math.nan,
        math.inf,
        -math.inf,
    ]
    in_range = (
        st.integers(int(lo), int(hi)).map(float)
        if spec.kind != "float"
        else st.floats(min_value=f32(lo), max_value=f32(hi), width=32)
    )
    return st.one_of(st.floats(width=32), in_range, st.sampled_from(edges))


PARAMETER_VALUES = st.sampled_from(PARAMETERS).flatmap(lambda spec: st.tuples(st.just(spec.name), _interesting(spec)))


@settings(
    max_examples=20,
    deadline=None,
    derandomize=True,
    suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture],
)
@given(example=PARAMETER_VALUES)
def test_any_param_set_leaves_the_autopilot_running_and_the_vehicle_hovering(hover, example):
    """Any parameter, any float32 (NaN, infinities, subnormals, huge, negative, in range, the
    range's ends and just beyond): refused with the old value, or in force; either way the
    autopilot runs and the vehicle stays within 0.5 m of its hover point 1 s later. The default is
    set again afterwards, so examples do not add up."""
    name, value = example
    default = DEFAULTS[name]
    answer, texts = hover.param_set(name, value)
    if answer != f32(value):  # refused: the old value came back, and why
        assert answer == f32(default) and any("refused" in t for t in texts), (name, value, answer, texts)
        event("refused")
    else:
        event("in force" if answer != f32(default) else "the default again")
    hover.fly(1.0)
    hover.assert_hovering(f"{name} = {value!r}")
    # Set the default again; a tuning change is answered after its rebuild and trial, so an answer
    # still in flight from the previous example may come first: ask again until the default is
    # the value in force (three tries).
    for _ in range(3):
        restored, _ = hover.param_set(name, default, trailing_s=0.0)
        if restored == f32(default):
            break
    assert restored == f32(default), (name, restored)


def test_a_controller_failing_its_trial_at_the_vehicle_state_is_refused(tmp_path):
    """The plug-in tests/trial_failing_controller.py raises above 1.5 m when MPC_R = 7: it builds,
    passes the registry's trial at 1 m, and fails the rebuild worker's trial at the vehicle's state
    (2.5 m). Refused with the reason; the controller flying stays, and so does the vehicle."""
    from gcs_harness import GcsClient, ProcessVehicle

    port = free_udp_port()
    vehicle = ProcessVehicle(
        tmp_path, gcs_port=port, speed=SPEED, autopilot_args=("--controller", "tests.trial_failing_controller:make")
    )
    client = GcsClient(port)
    try:
        assert client.wait("HEARTBEAT", 20.0) is not None, vehicle.logs()
        assert client.command(511, 24, CLOCK_PERIOD_US).result == m.MAV_RESULT_ACCEPTED  # the test's clock
        deadline = time.monotonic() + 20.0
        while client.command(400, 1).result != m.MAV_RESULT_ACCEPTED:
            assert time.monotonic() < deadline, vehicle.logs()
            time.sleep(0.2)
        assert client.command(22, 0, 0, 0, math.nan, 0, 0, HOVER_ALT_M).result == m.MAV_RESULT_ACCEPTED
        assert client.wait("GLOBAL_POSITION_INT", 30.0, lambda g: abs(g.relative_alt - HOVER_ALT_M * 1000) < 30)
        session = Hover(vehicle, client, np.zeros(3))
        session.fly(3.0)
        session.point = session.position()
        value, texts = session.param_set("MPC_R", 7.0)
        assert value == 1.0
        joined = "".join(texts)
        assert "Param refused: MPC_R" in joined and "LinAlgError" in joined, texts
        session.fly(3.0)
        session.assert_hovering("MPC_R = 7 with the failing plug-in")
        log = vehicle.autopilot_err.read_text()
        assert "trial step raised LinAlgError: Singular matrix" in log and "swapped in" not in log
        assert "controller faults" not in log and "flying hover thrust" not in log
    finally:
        client.close()
        vehicle.close()
