"""Plug-in controllers for the real-time tests over UDP (tests/test_autopilot_status.py,
tests/test_feedback_law.py): hover thrust, with the step at 1.0 s taking 0.3 s, past the
control period (0.2 s) and its 50 ms budget; the second also prepares a feedback law whose
command is 0.01 above hover, so its answers are told apart from its steps'."""

from __future__ import annotations

import time

import numpy as np

from autopilot.control.protocol import ControlStep, FeedbackLaw
from quadmpc.config import Config
from quadmpc.scenarios import Reference
from quadmpc.vehicle import FloatArray, hover_trim

SLOW_AT_S = 1.0
SLEEP_S = 0.3


class SlowAtOneSecond:
    name = "slow"

    def __init__(self, config: Config) -> None:
        self.hover = np.full(4, hover_trim(config.vehicle))

    def step(self, t_s: float, measured_state: FloatArray, reference: Reference) -> ControlStep:
        if abs(t_s - SLOW_AT_S) < 1e-6:
            time.sleep(SLEEP_S)
        return ControlStep(rotor_command=self.hover, status="optimal", iterations=0, solve_time_s=0.0)

    def reset(self) -> None:
        pass


class SlowBehindItsLaw(SlowAtOneSecond):
    name = "slow-law"

    def prepare_feedback(self, time_usec: int, reference: Reference) -> FeedbackLaw:
        return FeedbackLaw(
            time_usec=time_usec,
            reference=reference.as_vector(),
            state=np.zeros(12),
            command=self.hover + 0.01,
            gain=np.zeros((4, 12)),
            radius=np.full(12, 100.0),
            rotor_bounds=(0.0, 1.5),
            margin=np.zeros(0),
            margin_gain=np.zeros((0, 12)),
        )


def make_slow(config: Config) -> SlowAtOneSecond:
    return SlowAtOneSecond(config)


def make_slow_with_law(config: Config) -> SlowBehindItsLaw:
    return SlowBehindItsLaw(config)
