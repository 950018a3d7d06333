"""The flight software without the wire: mode, armed state, reference source, control schedule.

`Autopilot` runs the controller at Ts on the states it is given and says what the rotors should
do. It has no sockets or clocks: simulated time arrives with each state, so the MAVLink side
drives it (`arm`, `disarm`, `fly_reference`) and tests drive it in-process.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

from autopilot.control.protocol import Controller, ControlStep, FeedbackLaw
from quadmpc.scenarios import Reference
from quadmpc.vehicle import N_ROTORS, FloatArray

ReferenceSource = Callable[[float], Reference]
"""Simulated time (s) -> reference."""


@dataclass(frozen=True)
class Decision:
    """What the autopilot answers to one state."""

    rotor_command: FloatArray
    armed: bool
    step: ControlStep | None
    """The control step taken at this state (None between control instants and while disarmed)."""
    reference: Reference | None
    feedback_error: float = math.nan
    """The command came from the prepared feedback law (answered before the step ran): how far it
    was from the step's own command (max over the rotors); NaN when the step answered itself."""


class Autopilot:
    """Mode, armed state, reference and the control schedule around one Controller.

    States arrive with their simulated time in integer microseconds; a control step is taken at the
    first state at or after each control instant (every Ts from the first state flown), and its
    command is held until the next one.
    """

    def __init__(self, controller: Controller, sample_time_s: float, hover_command: FloatArray) -> None:
        self.controller = controller
        self.sample_time_us = int(round(sample_time_s * 1e6))
        self.hover_command = np.asarray(hover_command, dtype=float)
        self.armed = False
        self.mode = "standby"
        self.reference_source: ReferenceSource | None = None
        self.command = np.zeros(N_ROTORS)
        self.next_control_us: int | None = None
        self.resets = 0
        self._law: tuple[Controller, ReferenceSource, Reference, FeedbackLaw] | None = None
        """The feedback law prepared for the next control instant, the controller it is of, and
        the reference source and reference it was prepared with."""
        self._answered: tuple[int, FloatArray, Reference] | None = None
        """The control instant the law answered (time, command, reference): its step is still to run."""

    def arm(self) -> None:
        if not self.armed:
            self.armed = True
            self.next_control_us = None
            self._law = None

    def disarm(self) -> None:
        self.armed = False
        self.mode = "standby"
        self.command = np.zeros(N_ROTORS)

    def fly_reference(self, source: ReferenceSource, mode: str = "mission") -> None:
        """Track `source` from the next state on (it replaces any previous reference)."""
        self.reference_source = source
        self.mode = mode
        self.next_control_us = None
        self._law = None

    def reset(self) -> None:
        """Forget the controller's history and the schedule (after a simulator restart)."""
        self.controller.reset()
        self.next_control_us = None
        self._law = self._answered = None
        self.command = self.hover_command.copy() if self.armed else np.zeros(N_ROTORS)
        self.resets += 1

    def control_due(self, time_usec: int) -> bool:
        """Whether on_state at time_usec takes a control step (else it answers held_command())."""
        return (
            self.armed
            and self.reference_source is not None
            and (self.next_control_us is None or time_usec >= self.next_control_us)
        )

    def held_command(self) -> FloatArray:
        """What on_state answers between control instants (zeros while disarmed)."""
        return self.command if self.armed else np.zeros(N_ROTORS)

    def observe(self, time_usec: int, measured_state: FloatArray) -> None:
        """A state between control instants (answered with held_command()): given to the
        controller's state filter when it takes such samples (`observe`; with noise), so the
        estimate uses every sensor sample, not one a period."""
        if not self.armed or self.reference_source is None:
            return
        observe = getattr(self.controller, "observe", None)
        if observe is not None and getattr(self.controller, "takes_samples_between_steps", False):
            observe(time_usec * 1e-6, measured_state)

    def prepare_next(self) -> None:
        """After a control instant's answer (real time): let the controller prepare the next
        instant's feedback law (`prepare_feedback`, when it offers one). Anything going wrong
        only means no law: the next step then answers itself."""
        self._law = None
        prepare = getattr(self.controller, "prepare_feedback", None)
        if prepare is None or not self.armed or self.reference_source is None or self.next_control_us is None:
            return
        t_us = self.next_control_us
        source = self.reference_source
        try:
            reference = source(t_us * 1e-6)
            law = prepare(t_us, reference)
        except Exception:  # noqa: BLE001 - a plug-in's failing preparation costs its law, not the flight
            return
        if isinstance(law, FeedbackLaw):
            self._law = (self.controller, source, reference, law)

    def answer_from_law(self, time_usec: int, measured_state: FloatArray) -> FloatArray | None:
        """At a control instant: the prepared law's command for this state, when it applies
        (same controller, instant and reference, the state within its radius). It is then the
        command held from now on, and `on_state` at this time runs the step after the answer."""
        prepared, self._law = self._law, None
        if prepared is None or prepared[0] is not self.controller or not self.control_due(time_usec):
            return None
        _, source, reference, law = prepared
        if source is not self.reference_source:
            # A reference source is a function of time: the same one gives the same reference
            # at the same instant (no need to compute it again), another may not.
            assert self.reference_source is not None  # control_due
            reference = self.reference_source(time_usec * 1e-6)
            if not np.array_equal(reference.as_vector(), law.reference):
                return None
        command = law.command_for(time_usec, measured_state)
        if command is None:
            return None
        self.command = command
        self.next_control_us = time_usec + self.sample_time_us
        self._answered = (time_usec, command, reference)
        return command

    def on_state(self, time_usec: int, measured_state: FloatArray) -> Decision:
        """The command to answer a state measured at time_usec (us of simulated time)."""
        answered, self._answered = self._answered, None
        if answered is not None and answered[0] == time_usec and self.armed:
            # The law answered this instant: the step runs now, for the controller's own history
            # (estimates, warm starts) and as the check of the answer; its command is not flown.
            _, command, reference = answered
            step = self.controller.step(time_usec * 1e-6, measured_state, reference)
            error = float(np.max(np.abs(np.asarray(step.rotor_command, dtype=float) - command)))
            return Decision(command, True, step, reference, feedback_error=error)
        if not self.armed or self.reference_source is None:
            return Decision(np.zeros(N_ROTORS) if not self.armed else self.command, self.armed, None, None)
        if self.next_control_us is not None and time_usec < self.next_control_us:
            return Decision(self.command, True, None, None)
        t_s = time_usec * 1e-6
        reference = self.reference_source(t_s)
        step = self.controller.step(t_s, measured_state, reference)
        self.command = np.asarray(step.rotor_command, dtype=float).copy()
        self.next_control_us = time_usec + self.sample_time_us
        return Decision(self.command, True, step, reference)
