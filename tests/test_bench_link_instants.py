"""`quadmpc bench link` tells control instants by the autopilot's own record, not by the grid of Ts,
and its bare real-time peer (two real processes on real UDP sockets) answers states on the wall clock."""

from __future__ import annotations

import numpy as np
import pytest

from quadmpc.launch.bench.bench_link import bare_realtime_latency_ms, control_instants, realtime_latency


def test_control_instants_are_the_autopilots_steps_even_off_the_grid():
    # States every 20 ms; the autopilot missed the first two, so its steps are at 40, 240, 440 ms.
    sitl = {
        "time_usec": np.arange(0, 500_000, 20_000),
        "answer_latency_s": np.r_[np.nan, np.full(24, 0.0002)],
    }
    steps = {"time_usec": np.array([40_000, 240_000, 440_000])}
    for k in (2, 12, 22):
        sitl["answer_latency_s"][k] = 0.0015  # what a step costs the answer
    rows = control_instants(sitl, steps)
    assert np.flatnonzero(rows).tolist() == [1, 11, 21]  # rows after the handshake row 0
    lat = realtime_latency(sitl, steps)
    assert lat["realtime_latency_control_instants_ms"]["p99"] == pytest.approx(1.5)
    # the grid of Ts would have counted the held states at 0, 200 and 400 ms as control instants
    assert lat["realtime_latency_held_command_ms"]["p99"] == pytest.approx(0.2)


@pytest.mark.slow
def test_the_bare_real_time_peer_answers_states_sent_on_the_wall_clock():
    # 1 s of states every 20 ms, each echoed at once: one latency per state sent; one that missed
    # its period (a loaded machine) is counted as such, not as a latency.
    lat = bare_realtime_latency_ms(1.0, 0.02)
    assert lat["states"] == 50 and lat["unanswered_in_period"] <= 5
    assert lat["p50"] > 0.0 and np.isfinite(lat["max"])
