"""The one seam every controller plugs into: (time, measured state, reference) in, ControlStep out.

A controller is built by a factory `factory(config: Config) -> Controller` (registered in
`autopilot.control.registry`), and then only ever asked two things:

- `step(t_s, measured_state, reference) -> ControlStep`: at each control instant (every
  `config.autopilot.sample_time_s`), the rotor commands to hold until the next one, from the state
  measured at `t_s` (12 course-frame states, see `quadmpc.vehicle`) and the reference (x, y, z,
  yaw) to track. The command is four rotor thrusts in [0, 1.5] (the course's units).
- `reset()`: forget all history (warm starts, estimates), as after a simulator restart.

Optionally, `fallback_command(t_s, measured_state, reference) -> (4,) rotor commands`: a quick
state-feedback law (no solver; pure, since it may run while a step is solving) that the autopilot
flies in real time when a step runs past its budget and there is no plan left to shift. Without
it the fallback is hover thrust.

Optionally, `prepare_feedback(time_usec, reference) -> FeedbackLaw | None` (`PreparesFeedback`):
the feedback phase of the real-time iteration scheme. Right after a step (off the answer's path)
the controller prepares the next control instant's command as an affine law of the state it will
measure then; when that state arrives the autopilot answers with the law at once (a 4 x 12 product)
and runs the full step after the answer has left. Real time only, and only when the controller
offers it (the linear MPCs do).

A step may report, besides the command: which law it used (`status`), solver iterations and time,
the state it acted on (`state_estimate`, with its standard deviations `estimate_std` and the
filter's `innovation` where a state filter runs), a disturbance estimate, a target state and its
predicted trajectory. All of it is optional and is logged and plotted when present.

A controller is a pure object: no sockets, clocks or threads. The solve time it reports is the
solver's own account; the service shell measures wall time around `step` itself.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal, Protocol

import numpy as np

from quadmpc.scenarios import Reference
from quadmpc.vehicle import FloatArray

StepStatus = Literal["optimal", "soft", "lqr", "shifted", "hover"]
"""Which law produced the command: the nominal QP, the soft-constrained QP, the saturated LQR,
the previous NMPC solution shifted, or the hover thrust."""


@dataclass(frozen=True)
class ControlStep:
    """What one control step decided, and how."""

    rotor_command: FloatArray
    """(4,) rotor thrust commands, inside the rotor bounds."""
    status: StepStatus
    """The worst (most degraded) law used by any part of the step."""
    iterations: int
    """Solver iterations summed over every QP solved in this step."""
    solve_time_s: float
    """Solver time summed over every QP solved in this step (the solver's own account)."""
    subsystem_inputs: dict[str, float] = field(default_factory=dict)
    """Linear MPC: the scalar input v of each subsystem (x, y, z, yaw)."""
    subsystem_status: dict[str, StepStatus] = field(default_factory=dict)
    """Linear MPC: the law used by each subsystem."""
    state_estimate: FloatArray | None = None
    """(12,) the state the controller acted on (the estimate where there is an estimator)."""
    disturbance_estimate: dict[str, float] = field(default_factory=dict)
    """Offset-free: the estimated constant input disturbance d of each subsystem that has one."""
    estimate_std: FloatArray | None = None
    """(12,) standard deviations of `state_estimate` (the state filter's covariance diagonal;
    NaN where a state is not filtered; None without a filter: the measurement was used)."""
    innovation: FloatArray | None = None
    """(12,) the filter's innovation, measurement minus prediction (NaN where none)."""
    disturbance_std: dict[str, float] = field(default_factory=dict)
    """The standard deviation of each disturbance estimate in `disturbance_estimate`."""
    target_state: FloatArray | None = None
    """(12,) the steady-state target x_s (linear MPC) or the reference state (NMPC)."""
    predicted_states: FloatArray | None = None
    """(N + 1, 12) the predicted trajectory over the horizon, in absolute course-frame states."""
    predicted_commands: FloatArray | None = None
    """(N, 4) the rotor commands planned over the horizon, the first being `rotor_command`: what
    the autopilot flies, shifted, when a later step misses its deadline."""
    deadline_fallback: bool = False
    """The controller's step ran past its real-time budget; this command is the fallback flown."""
    fault: str = ""
    """Why the controller's own law did not run (its step raised, returned NaN, ...): '' when it did."""

    @property
    def fallback(self) -> bool:
        return self.status != "optimal"


MARGIN_TOLERANCE = 1e-9
"""A `FeedbackLaw` margin this far below 0 still counts as met (a held row's multiplier or a
slack at rounding's scale: the solvers' own tolerance is 1e-9)."""


@dataclass(frozen=True)
class FeedbackLaw:
    """The command of one coming control instant as an affine law of the state measured then:
    command + gain (x - state), for states within `radius` of `state` (per state, absolute) and
    the reference it was prepared for. Inside the region of the state space where the controller
    is itself affine (for a linear MPC: the same active set, no saturation) it is the step's own
    command, to rounding; the autopilot checks every answer against the full step that follows."""

    time_usec: int
    """The control instant it is for (simulated us)."""
    reference: FloatArray
    """[x, y, z, yaw] it was prepared for: another reference at that instant means another law."""
    state: FloatArray
    """(12,) the predicted state the law is expanded around."""
    command: FloatArray
    """(4,) the command at `state`."""
    gain: FloatArray
    """(4, 12) d command / d state there."""
    radius: FloatArray
    """(12,) how far from `state` the law is trusted, per state (beyond: the full step answers)."""
    rotor_bounds: tuple[float, float]
    """A command reaching a rotor bound is the full step's to make (the clip is not affine)."""
    margin: FloatArray
    """(k,) the conditions under which the law is the step's answer, at `state`: all of
    margin + margin_gain (x - state) >= 0 (for a linear MPC: its QPs' KKT conditions on the
    active sets found at `state`: slacks of the other rows, multipliers of the held ones)."""
    margin_gain: FloatArray
    """(k, 12) their gain."""
    _rows: FloatArray = field(init=False, repr=False)
    _offsets: FloatArray = field(init=False, repr=False)
    _box: tuple[int, int, int] = field(init=False, repr=False)

    def __post_init__(self) -> None:
        # Every condition as one affine row set of the measured state itself, so that answering
        # is one product, one sum and one min (at a control instant each numpy call costs tens of
        # microseconds on a cold CPU): the command, the margins, the radius on both sides
        # (r -/+ (x - state) >= 0) and the rotor bounds (the command strictly inside: the clip is
        # not affine). Offsets are the values at x = 0: value(x) = rows x + offsets.
        n = len(self.state)
        lo, hi = self.rotor_bounds
        eye = np.eye(n)
        rows = np.vstack([self.gain, self.margin_gain, -eye, eye, self.gain, -self.gain])
        at_state = np.concatenate(
            [self.command, self.margin, self.radius, self.radius, self.command - lo, hi - self.command]
        )
        object.__setattr__(self, "_rows", rows)
        object.__setattr__(self, "_offsets", at_state - rows @ self.state)
        margins = len(self.command) + len(self.margin)
        object.__setattr__(self, "_box", (len(self.command), margins, margins + 2 * n))

    def command_for(self, time_usec: int, measured_state: FloatArray) -> FloatArray | None:
        """The law's command for this state (a float array of 12) at this instant, or None when it
        does not apply here. The reference is the caller's to check (`reference`)."""
        if time_usec != self.time_usec:
            return None
        values = self._rows @ measured_state
        values += self._offsets
        n_command, n_margin, n_radius = self._box
        if values[n_command:].min() >= -MARGIN_TOLERANCE:  # NaN: False
            return values[:n_command]
        if not values[n_margin:n_radius].min() >= 0.0:
            return None  # beyond the radius (or NaN)
        command = self.solved_command(measured_state)  # another active set there: another affine law
        lo, hi = self.rotor_bounds
        if command is None or not (command.min() > lo and command.max() < hi):
            return None
        return command

    def solved_command(self, measured_state: FloatArray) -> FloatArray | None:
        """Where the margins do not hold: a controller's quicker exact answer, if it has one (the
        linear MPC re-solves its QPs with the rest of the step prepared); here none."""
        return None


class Controller(Protocol):
    """Every controller has this signature; tests pin it for all of them."""

    name: str
    """The registered name (as the flight log records it)."""

    def step(self, t_s: float, measured_state: FloatArray, reference: Reference) -> ControlStep:
        """Decide the rotor commands for the next control period, from the state measured at t_s."""
        ...

    def reset(self) -> None:
        """Forget all history (warm starts, estimates), as after a simulator restart."""
        ...


class SampleObserver(Protocol):
    """What a controller may add to `Controller` to filter the sensor samples between its control
    instants (the built-ins do with measurement noise). Optional: the autopilot core and `quadmpc
    simulate` look for it with getattr; a controller without it sees one state a period."""

    @property
    def takes_samples_between_steps(self) -> bool:
        """Whether `observe` is worth calling (checked once a flight by `quadmpc simulate`, which
        then samples the plant at the sitl's state rate)."""
        ...

    def observe(self, t_s: float, measured_state: FloatArray) -> None:
        """A state measured at t_s between control instants (the command of the last step held).
        It must only be kept for the next `step` (never fail, never block): in real time the
        step may still be solving in another thread."""
        ...


class PreparesFeedback(Protocol):
    """What a controller may add to `Controller` so that a control instant is answered before its
    step (real time; see `FeedbackLaw`). Optional: the autopilot core looks for it with getattr."""

    def prepare_feedback(self, time_usec: int, reference: Reference) -> FeedbackLaw | None:
        """Right after a step: the law for the next control instant at time_usec (simulated us),
        whose reference will be `reference`; None when there is none to give. It may run trial
        steps, but must leave the controller's next step as if it had not been called."""
        ...


class ContinuesFrom(Protocol):
    """What a controller may add to `Controller` so that a retune does not forget what the vehicle
    has learned. Optional: the autopilot looks for it with getattr when it swaps in a controller
    rebuilt from changed parameters (PARAM_SET) and hands it the one flying until then."""

    def continue_from(self, previous: object) -> bool:
        """Take over `previous`'s state estimate (e.g. the rotor bias its disturbance estimator
        has converged on) where it fits this controller; True if anything was taken. A fresh
        estimator would start from d = 0 and fly the bias uncompensated until it converged again
        (at a large measurement variance, seconds: the vehicle sinks). `previous` may be wrapped
        (see `settled`) and of another kind: take nothing then."""
        ...


def settled(controller: object) -> object | None:
    """The controller inside its wrappers (each wrapper keeps it as `inner`: the guard, the real-
    time budget), or None while a wrapper still runs one of its steps in the background (its state
    is being written: nothing can be taken from it now)."""
    while True:
        if getattr(controller, "busy", False):
            return None
        inner = vars(controller).get("inner") if hasattr(controller, "__dict__") else None
        if inner is None:
            return controller
        controller = inner


def hand_over(new: Controller, previous: Controller) -> bool:
    """Let `new`, about to fly in place of `previous`, continue from what `previous` knows (when
    `new` offers `continue_from`). True if it took anything."""
    take = getattr(new, "continue_from", None)
    if take is None or new is previous:
        return False
    try:
        return bool(take(previous))
    except Exception:  # noqa: BLE001 - a plug-in's failing hand-over leaves it starting fresh
        return False


def hover_step(u_s: FloatArray, state: FloatArray | None = None) -> ControlStep:
    """The last-resort command: hover thrust on every rotor."""
    return ControlStep(
        rotor_command=np.array(u_s, dtype=float), status="hover", iterations=0, solve_time_s=0.0, state_estimate=state
    )
