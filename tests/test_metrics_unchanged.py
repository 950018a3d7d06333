"""Every controller on every scenario flies exactly as it did when tests/data/metrics_before_layers.json
was recorded (`quadmpc simulate --json`, the CLI defaults: rotor bias -0.1).

A refactoring of the model, the integrators or the controllers must leave these numbers alone up
to floating-point noise (1e-9, absolute plus relative), with two exceptions, the flights from
upside down, whose falls amplify a rounding-level change: the NMPC's recovery falls 127 m through
a sequence of SQP solves that turns one in the model into parts in a thousand (on the recorded
code itself, moving the initial roll pi by one ulp moves rms_error_m.x by 5.1e-3 abs+rel), and
the linear MPC's 4.9 km fall turns DAQP's 6.7e-16 difference from the hand-written solver in the
first z answer into 8e-7 (one ulp of the initial roll moves the same metrics by 1.6e-7 to 9e-7).
Those two are held to their CHAOTIC tolerance, their step and fallback counts exactly.

The NMPC was recorded on the sparse QP with OSQP and its cold start in one step; it now condenses
its QP for DAQP, spreads a long cold start over steps and starts from near upright on
Gauss-Newton by default (a different method, not a
refactoring: the DAQP flights are held to the OSQP ones in tests/test_condensed_qp.py), so its
recorded flights are flown with RECORDED_NMPC, the settings that reproduce the recorded method.
"""

from __future__ import annotations

import json
import math
from pathlib import Path
from typing import Any

import pytest

from quadmpc.config import config_from_dict
from quadmpc.launch.closed_loop import run_closed_loop
from quadmpc.metrics import summary

RECORDED = json.loads((Path(__file__).parent / "data" / "metrics_before_layers.json").read_text())["simulate"]
CONTROLLERS = ("lmpc", "offset-free", "nmpc")
TOLERANCE = 1e-9
CHAOTIC: dict[tuple[str, str], float] = {("nmpc", "recover-inverted"): 2e-2, ("lmpc", "recover-inverted"): 1e-5}
"""Flights in which floating-point noise grows, and their tolerance (see the module docstring)."""
COUNTS = frozenset({"steps", "fallbacks", "duration_s"})
RECORDED_NMPC: dict[str, Any] = {"qp_solver": "osqp", "cold_start_step_iterations": 30, "exact_hessian_tilt_rad": 0.0}
"""The NMPC settings the recording was made with (today's defaults: DAQP, 3 iterations a step,
Gauss-Newton for a cold start from near upright)."""


def flatten(data: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """{"rms_error_m": {"x": 1.0}} -> {"rms_error_m.x": 1.0}: the recorded file's keys."""
    flat: dict[str, Any] = {}
    for key, value in data.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            flat.update(flatten(value, f"{name}."))
        else:
            flat[name] = value
    return flat


def cases() -> list[Any]:
    """(controller, scenario) pairs; none takes more than a few seconds, so none is marked slow."""
    return [
        pytest.param(controller, scenario, id=f"{controller}-{scenario}")
        for controller in CONTROLLERS
        for scenario in sorted(RECORDED[controller])
    ]


def test_every_controller_and_scenario_is_recorded() -> None:
    assert set(RECORDED) == set(CONTROLLERS)
    for controller in CONTROLLERS:
        assert RECORDED[controller], controller


@pytest.mark.parametrize(("controller", "scenario"), cases())
def test_metrics_equal_the_recording(controller: str, scenario: str) -> None:
    config = config_from_dict({"disturbance": {"rotor_bias": -0.1}, "nmpc": RECORDED_NMPC})
    record = run_closed_loop(config, scenario, controller)
    measured = flatten(summary(record, config.mpc.tilt_max_rad))
    expected = RECORDED[controller][scenario]
    chaotic = (controller, scenario) in CHAOTIC
    differing = {}
    for key, value in expected.items():
        assert key in measured, f"{controller}/{scenario}: no metric {key!r}"
        got = measured[key]
        if isinstance(value, float) and math.isnan(value):
            same = isinstance(got, float) and math.isnan(got)
        else:
            tolerance = CHAOTIC[(controller, scenario)] if chaotic and key not in COUNTS else TOLERANCE
            same = abs(got - value) <= tolerance * (1.0 + abs(value))
        if not same:
            differing[key] = (value, got)
    assert not differing, f"{controller}/{scenario}: recorded vs now {differing}"
