"""Retuning by PARAM_SET in the real autopilot process, seen in the flight log.

`python -m sitl` (ground plane, real time) and `python -m autopilot` publish their telemetry to a
real `python -m ground_station` on loopback; pymavlink sets MPC_HORIZON and then MPC_CONTROLLER
while the vehicle hovers. The log shows the new tuning flown from one control step to the next:
the predicted horizon goes from N + 1 = 41 states to 11, then the status' controller from
offset-free to lmpc, the control loop stepping through both rebuilds, and the vehicle flying each
tuning as it should.
"""

from __future__ import annotations

import math

import numpy as np
import pytest
from log_harness import BOUND_S, free_endpoint, rows, start_ground_station, stop_ground_station, wait_for

from quadmpc.mavlink_transport import free_udp_port
from quadmpc.mavlink_transport import mavlink2 as m

pytestmark = pytest.mark.slow


def param_set(client, name: str, value: float) -> tuple[float, str]:
    """PARAM_SET; the value the vehicle echoes once the rebuilt controller has passed its trial,
    and the status text that comes with it."""
    client.drain()
    client.mav.param_set_send(1, 1, name.encode(), value, m.MAV_PARAM_TYPE_REAL32)
    echo = client.wait("PARAM_VALUE", BOUND_S, lambda p: p.param_id == name)
    assert echo is not None, name
    text = client.wait("STATUSTEXT", BOUND_S, lambda t: "rebuilt" in t.text or "refused" in t.text)
    assert text is not None, name
    return echo.param_value, text.text


def test_param_set_retunes_the_real_autopilot_and_the_log_shows_it(tmp_path):
    from gcs_harness import GcsClient, Heartbeats, ProcessVehicle

    endpoint = free_endpoint()
    log = tmp_path / "flight.db"
    gs, gs_err = start_ground_station(tmp_path, log, "--zenoh-listen", endpoint)
    port = free_udp_port()
    vehicle = ProcessVehicle(tmp_path, gcs_port=port, speed=2.0, telemetry=("--zenoh-connect", endpoint))
    client = GcsClient(port)
    try:
        assert client.wait("HEARTBEAT", BOUND_S) is not None, vehicle.logs()
        prearm = m.MAV_SYS_STATUS_PREARM_CHECK
        assert client.wait("SYS_STATUS", BOUND_S, lambda s: s.onboard_control_sensors_health & prearm)
        with Heartbeats(client):
            assert client.command(400, 1, timeout_s=10.0).result == m.MAV_RESULT_ACCEPTED
            assert client.command(22, 0, 0, 0, math.nan, 0, 0, 2.0, timeout_s=10.0).result == m.MAV_RESULT_ACCEPTED
            reached = client.wait("LOCAL_POSITION_NED", BOUND_S, lambda p: abs(p.z + 2.0) < 0.05 and abs(p.vz) < 0.05)
            assert reached is not None, vehicle.logs()
            wait_for("logged predictions", lambda: len(rows(log, "SELECT id FROM autopilot_prediction")) >= 5, gs_err)

            assert param_set(client, "MPC_HORIZON", 10.0) == (10.0, "Controller offset-free rebuilt")
            wait_for(
                "11-state predictions",
                lambda: rows(log, "SELECT COUNT(*) FROM autopilot_prediction WHERE states_rows = 11")[0][0] >= 5,
                gs_err,
            )
            assert param_set(client, "MPC_CONTROLLER", 0.0) == (0.0, "Controller lmpc rebuilt")  # the registry's first
            wait_for(
                "lmpc in the status",
                lambda: rows(log, "SELECT COUNT(*) FROM autopilot_status WHERE controller = 'lmpc'")[0][0] >= 15,
                gs_err,
            )
    finally:
        client.close()
        vehicle.close()
        stop_ground_station(gs, gs_err)

    horizon = [n for (n,) in rows(log, "SELECT states_rows FROM autopilot_prediction WHERE run = 1 ORDER BY seq")]
    switch = horizon.index(11)
    assert set(horizon[:switch]) == {41} and set(horizon[switch:]) == {11}, horizon
    controllers = [c for (c,) in rows(log, "SELECT controller FROM autopilot_status WHERE run = 1 ORDER BY seq")]
    flown = list(dict.fromkeys(controllers))
    assert flown == ["offset-free", "lmpc"], flown
    lmpc_from = controllers.index("lmpc")
    assert set(controllers[lmpc_from:]) == {"lmpc"}
    # The control loop kept stepping through both rebuilds (they run off it): a step every Ts, or
    # sooner when a swapped-in controller takes its first step at the next state (one state
    # period, 20 ms, at the least). Real time on a shared 2-core machine can take a step a few
    # state periods late, hence 1 s (5 Ts) as the bound; a loop that waited for a rebuild (the
    # build, then a 2 s trial flight in simulation) would show a longer silence.
    steps = np.array([t for (t,) in rows(log, "SELECT t_s FROM autopilot_control WHERE run = 1 ORDER BY seq")])
    intervals = np.diff(steps)
    assert np.all(intervals >= 0.02 - 1e-6) and np.all(intervals < 1.0), intervals
    [(first_short,)] = rows(log, "SELECT MIN(t_s) FROM autopilot_prediction WHERE run = 1 AND states_rows = 11")
    [(first_lmpc,)] = rows(log, "SELECT MIN(t_s) FROM autopilot_status WHERE run = 1 AND controller = 'lmpc'")
    assert rows(log, "SELECT COUNT(*) FROM gaps WHERE service = 'autopilot'")[0][0] == 0
    # The feedback law answered control instants in this flight too, and through both rebuilds
    # no answer was off its step (test_feedback_law holds a rebuild heard at a law's instant).
    [(answers, mismatches)] = rows(
        log, "SELECT MAX(feedback_answers), MAX(feedback_mismatches) FROM autopilot_status WHERE run = 1"
    )
    assert answers >= 5 and mismatches == 0, (answers, mismatches)
    # And each tuning flew as it should (z from the estimate topic, course frame): the offset-free
    # MPC with N = 10 held 2 m (the swapped-in controller's Kalman filter starts from no
    # disturbance, so it sags first, about 5 cm as on the path's start, then recovers); the lmpc,
    # which has no disturbance estimate, sagged under the rotor bias toward its 12.9 cm offset,
    # without falling.
    estimate = rows(log, "SELECT t_s, state_p_z FROM autopilot_estimate WHERE run = 1 ORDER BY seq")
    t, z = np.array(estimate).T
    held = (t >= first_short) & (t < first_lmpc)
    assert held.sum() >= 5 and np.all(np.abs(z[held] - 2.0) < 0.08), z[held]
    assert 1.8 < z[-1] < 1.95 and np.all(z[t >= first_lmpc] > 1.8), z[t >= first_lmpc]
