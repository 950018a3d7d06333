"""The linear MPC controller: four subsystem MPCs merged into rotor commands.

`lmpc` feeds each subsystem MPC the measured state; `offset-free` first runs each configured
subsystem's state-and-disturbance estimator and gives the MPC (target and QP) the estimates.
With measurement noise (the state filter of autopilot/control/estimator.py on) both act on the
state filter's estimate instead: every subsystem's states filtered by a Kalman filter on the
subsystem model the MPC plans with (with d on the offset-free controller's disturbance
subsystems), predicted with the subsystem input of the last command.

The MPCs plan |alpha|, |beta| <= tilt_max_rad - tilt_margin_rad (config.mpc). The linear
subsystem models leave out the couplings between the axes (yaw turning the lateral axes, the
gyroscopic terms, the thrust change under a vertical command); on the nonlinear plant a plan that
rides the bound and brakes at full input to stop there overshoots it by up to 0.93e-3 rad
(measured in regulation with all four axes moving, no margin; 0 on the single-axis step and the
"MPC" path). The default margin 1.5e-3 rad covers that with 0.6e-3 to spare: the plant then holds
0.035 rad at every step (worst 0.0344 in regulation, 0.0335 on the path).

With the state filter on, the true tilt also differs from the estimated one: the planned bound is
tightened further by mpc.tilt_estimate_sigmas standard deviations of the filter's steady-state
a-priori tilt error (`tilt_estimate_margin`; the derivation is in that field's documentation).
"""

from __future__ import annotations

import copy
import dataclasses
import math
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from filterpy.kalman import KalmanFilter

from autopilot.control.dual_active_set import SenseFlags
from autopilot.control.estimator import (
    LinearStateFilter,
    PendingSamples,
    SubsystemEstimator,
    disturbance_input_matrix,
    filter_noise,
    full_state_values,
    subsystem_estimator,
)
from autopilot.control.protocol import MARGIN_TOLERANCE, ControlStep, FeedbackLaw, StepStatus, settled
from autopilot.control.subsystem_mpc import (
    SolverSettings,
    SubsystemMpc,
    SubsystemStep,
    WorkingSet,
    design_subsystem_mpc,
)
from quadmpc.config import Config
from quadmpc.linearisation import SUBSYSTEM_SPECS, SUBSYSTEMS, SubsystemName, decompose
from quadmpc.scenarios import Reference
from quadmpc.vehicle import I_GAMMA, N_STATES, FloatArray, hover_trim

FEEDBACK_RADIUS = full_state_values([0.05, 0.01, 0.05, 0.05])
"""How far (rates rad/s, angles rad, velocities m/s, positions m) the measured state may be from
the predicted one for the prepared feedback law to answer. Inside it the law's own margins decide
(exact: the QPs' optimality conditions); the radius keeps the law away from what they leave out
(the terminal scale lambda and the yaw's unwrapping are not affine). It is wider than what the
link itself quantises (HIL_STATE's positions to 1e-7 deg, about 1 cm; velocities to 1 cm/s)."""
FEEDBACK_PROBE = 1e-5
"""The finite difference of the law's gain (state units). Inside an affine region a difference
is exact up to rounding: 1e-16 / 1e-5 relative, answers equal to the step's to 1e-12 measured."""


@dataclass(frozen=True)
class QuickSubsystem:
    """One subsystem's QP at the coming control instant, prepared: where its lower bounds, upper
    bounds and the input's part without c sit in the law's stacked affine values, and the
    solver's warm start (the active set at the prediction)."""

    mpc: SubsystemMpc
    lower: slice
    upper: slice
    free: int
    warm: WorkingSet
    sense: SenseFlags
    """`warm` as DAQP's sense flags, set up once."""
    margins: slice | None = None
    """Where this QP's optimality margins sit in the stacked values (None: the prediction is on the
    border of its affine region, so the QP is always solved)."""
    affine_input: int | None = None
    """Where the subsystem's input as an affine law of the state sits: its answer where its own
    margins hold (the subsystems are separate QPs: one's active set changing leaves the others')."""


@dataclass(frozen=True)
class LinearFeedbackLaw(FeedbackLaw):
    """The linear MPC's law: where its active sets change, the QPs are solved at the instant with
    everything else of the step prepared (estimator, targets and bounds are affine in the state),
    one active-set solve per subsystem from the active set at the prediction."""

    quick: tuple[QuickSubsystem, ...] = ()
    qp_rows: FloatArray = field(default_factory=lambda: np.zeros((0, N_STATES)))
    """Every subsystem's QP bounds and free input part, stacked: value(x) = qp_rows x + qp_offsets."""
    qp_offsets: FloatArray = field(default_factory=lambda: np.zeros(0))
    trim: FloatArray = field(default_factory=lambda: np.zeros(0))
    rotor_map: FloatArray = field(default_factory=lambda: np.zeros((0, 0)))

    def solved_command(self, measured_state: FloatArray) -> FloatArray | None:
        values = self.qp_rows @ measured_state
        values += self.qp_offsets
        inputs = [0.0] * len(self.quick)
        for k, q in enumerate(self.quick):
            if q.margins is not None and q.affine_input is not None:
                held = values[q.margins]
                if held.size == 0 or held.min() >= -MARGIN_TOLERANCE:
                    inputs[k] = float(values[q.affine_input])  # this QP's active set still holds
                    continue
            v = q.mpc.quick_input(values[q.lower], values[q.upper], float(values[q.free]), q.warm, q.sense)
            if v is None:
                return None
            inputs[k] = v
        return self.trim + self.rotor_map @ inputs


def _slope(probed: Any, there: Any) -> Any:
    """(probed - there) / FEEDBACK_PROBE, and 0 where either is infinite: a side without a bound
    (or a never-met margin, -inf) is that at every state."""
    now, then = np.asarray(probed, dtype=float), np.asarray(there, dtype=float)
    finite = np.isfinite(now) & np.isfinite(then)
    return np.subtract(now, then, out=np.zeros(now.shape), where=finite) / FEEDBACK_PROBE


def _copied(value: Any) -> Any:
    """A copy of one saved step-state value that the trial steps cannot write into."""
    if isinstance(value, KalmanFilter):  # its attributes are rebound by predict/update, x written in place
        kf = copy.copy(value)
        kf.x, kf.P = value.x.copy(), value.P.copy()
        return kf
    if isinstance(value, dict):
        return dict(value)
    if isinstance(value, np.ndarray):
        return value.copy()
    return value  # numbers, None, and frozen results: never written into


def _saved_step_state(parts: list[Any]) -> list[dict[str, Any]]:
    """Each part's STEP_STATE attributes (those it has), copied."""
    return [{n: _copied(vars(p)[n]) for n in type(p).STEP_STATE if n in vars(p)} for p in parts]


def _restore_step_state(parts: list[Any], saved: list[dict[str, Any]]) -> None:
    for part, values in zip(parts, saved, strict=True):
        for name in type(part).STEP_STATE:
            if name in values:
                setattr(part, name, _copied(values[name]))
            else:
                vars(part).pop(name, None)


_SEVERITY: dict[str, int] = {"optimal": 0, "soft": 1, "lqr": 2, "shifted": 3, "hover": 4}
_REFERENCE_INDEX: dict[SubsystemName, int] = {"x": 0, "y": 1, "z": 2}


class LinearMpcController:
    """The Controller of autopilot/controller.py for `lmpc` and `offset-free`."""

    STEP_STATE = ("_last_input", "_last_yaw", "last_subsystem_steps", "_next_state")
    """What a step writes for the next, besides its filters' and MPCs' (see `prepare_feedback`)."""

    def __init__(self, config: Config, offset_free: bool) -> None:
        self.name = "offset-free" if offset_free else "lmpc"
        self.config = config
        mpc = config.mpc
        est = config.estimator
        Ts = config.autopilot.sample_time_s
        self.u_s = hover_trim(config.vehicle)
        self.systems = decompose(config.vehicle, Ts)
        self._state_index = {name: np.array(self.systems[name].spec.state_indices) for name in SUBSYSTEMS}
        self._rotor_map = np.column_stack(
            [np.asarray(SUBSYSTEM_SPECS[name].rotor_combination, dtype=float) for name in SUBSYSTEMS]
        )
        weights = {"x": mpc.q_x, "y": mpc.q_y, "z": mpc.q_z, "yaw": mpc.q_yaw}
        bounds = {"x": mpc.input_x, "y": mpc.input_y, "z": mpc.input_z, "yaw": mpc.input_yaw}
        solver = SolverSettings(
            eps_abs=mpc.eps_abs,
            eps_rel=mpc.eps_rel,
            refine_eps=mpc.refine_eps,
            max_iter=mpc.max_iter,
            check_termination=mpc.check_termination,
            polishing=mpc.polishing,
            explicit_shortcut=mpc.explicit_shortcut,
            qp_solver=mpc.qp_solver,
            active_set_tolerance=mpc.active_set_tolerance,
            active_set_max_iter=mpc.active_set_max_iter,
            active_set_feasibility_tol=mpc.active_set_feasibility_tol,
        )
        self.estimators: dict[SubsystemName, SubsystemEstimator] = {}
        self.mpcs: dict[SubsystemName, SubsystemMpc] = {}
        self.filter_noise = filter_noise(config)
        self._planned_disturbance: list[SubsystemName] = []
        self.tilt_estimate_margin: dict[SubsystemName, float] = {}
        """Per subsystem: how far the planned tilt bound is tightened for the estimation error
        (k sigma of the filter's steady-state a-priori tilt variance; 0 without a state filter)."""
        for name in SUBSYSTEMS:
            system = self.systems[name]
            B_d = None
            poles = None
            if offset_free and name in est.disturbance_on:
                model = est.lateral_disturbance if name in ("x", "y") else "input"
                B_d = disturbance_input_matrix(config.vehicle, system, model)
                poles = {
                    "x": est.observer_poles_lateral,
                    "y": est.observer_poles_lateral,
                    "z": est.observer_poles,
                    "yaw": est.observer_poles_yaw,
                }[name]
            filter_B_d = B_d
            if self.filter_noise is not None and B_d is None and name in est.filter_disturbance_on:
                # The filter's own d (not planned with): an unbiased estimate under a bias or wind.
                model = est.lateral_disturbance if name in ("x", "y") else "input"
                filter_B_d = disturbance_input_matrix(config.vehicle, system, model)
            if filter_B_d is not None or self.filter_noise is not None:
                self.estimators[name] = subsystem_estimator(config, system, self.filter_noise, filter_B_d, poles)
            if B_d is not None:
                self._planned_disturbance.append(name)
            margin = 0.0
            tilt = system.spec.constrained_state
            if self.filter_noise is not None and tilt is not None and name in self.estimators:
                prior, _ = self.estimators[name].steady_state_covariance()
                margin = mpc.tilt_estimate_sigmas * math.sqrt(max(float(prior[tilt, tilt]), 0.0))
            self.tilt_estimate_margin[name] = margin
            tilt_bound = mpc.tilt_max_rad - mpc.tilt_margin_rad - margin
            if tilt_bound <= 0.0:
                raise ValueError(
                    f"mpc.tilt_estimate_sigmas: the {name} subsystem's tilt bound tightened by"
                    f" {mpc.tilt_estimate_sigmas:g} sigma of its estimate ({margin:.3g} rad) leaves none of"
                    f" tilt_max_rad - tilt_margin_rad = {mpc.tilt_max_rad - mpc.tilt_margin_rad:.3g} rad:"
                    " less measurement noise, a smaller [estimator] process_std or fewer sigmas"
                )
            lo, hi = bounds[name]
            design = design_subsystem_mpc(
                system,
                np.diag(weights[name]),
                mpc.r,
                mpc.horizon,
                lo,
                hi,
                tilt_bound,
                use_terminal_set=mpc.terminal_set,
            )
            own_solver = solver
            if margin > solver.active_set_feasibility_tol:
                # Recursive feasibility under the filter's corrections: a plan riding the tightened
                # bound while braking at full input is infeasible after the next correction moved
                # the state (by up to 8e-4 rad at step 2 on the noisy "MPC" path). The active-set
                # retry may widen the bounds beyond step 1 by up to the estimation margin: those
                # steps plan within tilt_max_rad - tilt_margin_rad, never beyond.
                own_solver = dataclasses.replace(solver, active_set_feasibility_tol=margin)
            self.mpcs[name] = SubsystemMpc(design, own_solver, soft_penalty=mpc.soft_penalty, disturbance_input=B_d)
        self.state_filter = LinearStateFilter(
            self.estimators, config.vehicle if self.filter_noise is not None else None
        )
        self._pending = PendingSamples()
        self.reset()

    @property
    def takes_samples_between_steps(self) -> bool:
        """With the state filter on (Kalman filters only): the sensor samples between control
        instants are filtered too (`observe`); without noise there is nothing to filter."""
        return self.filter_noise is not None and self.state_filter.takes_samples_between_steps

    def observe(self, t_s: float, measured_state: FloatArray) -> None:
        """A sensor sample between control instants, filtered at the next step (ignored unless
        `takes_samples_between_steps`)."""
        if self.takes_samples_between_steps:
            self._pending.add(t_s, measured_state)

    def reset(self) -> None:
        """Forget warm starts, estimates and the last command."""
        for mpc in self.mpcs.values():
            mpc.reset()
        self.state_filter.reset()
        self._pending.clear()
        self._last_input: dict[SubsystemName, float] = {name: 0.0 for name in SUBSYSTEMS}
        self._last_yaw: float | None = None
        self.last_subsystem_steps: dict[SubsystemName, SubsystemStep] = {}
        self._next_state: FloatArray | None = None
        """The plan's prediction of the state at the next control instant (None: no plan)."""

    def continue_from(self, previous: object) -> bool:
        """A retune of the linear MPCs (`ContinuesFrom`): the state filter's estimates, the last
        command's subsystem inputs (the filters' next prediction) and the yaw unwrapping go on from
        the controller flying until now, when it is a linear MPC whose step is not running."""
        old = settled(previous)
        if not isinstance(old, LinearMpcController):
            return False
        if not self.state_filter.continue_from(old.state_filter):
            return False
        self._last_input = dict(old._last_input)
        self._last_yaw = old._last_yaw
        return True

    def step(self, t_s: float, measured_state: FloatArray, reference: Reference) -> ControlStep:
        """Rotor commands for the next period from the 12-state measured at t_s. Never raises."""
        for t_sample, sample in self._pending.take(t_s):
            # The samples since the last step, under its command, before this step's own.
            self.state_filter.observe(t_sample, self._unwrapped_yaw(sample, remember=False), self._last_input)
        x = self._unwrapped_yaw(np.array(measured_state, dtype=float).reshape(N_STATES))
        ref = np.asarray(reference.position_m, dtype=float)
        yaw_ref = float(reference.yaw_rad)
        if math.isfinite(yaw_ref) and math.isfinite(x[I_GAMMA]):
            # Turn the short way: take the reference 2 pi k nearest to the current yaw.
            yaw_ref += 2 * math.pi * round((x[I_GAMMA] - yaw_ref) / (2 * math.pi))

        inputs: dict[SubsystemName, float] = {}
        statuses: dict[str, StepStatus] = {}
        filtered = self.state_filter.update(x, self._last_input, t_s)
        estimate = filtered.state
        target = np.zeros(N_STATES)
        predicted = np.zeros((self.config.mpc.horizon + 1, N_STATES))
        planned = np.zeros((self.config.mpc.horizon, len(SUBSYSTEMS)))
        iterations, solve_time = 0, 0.0
        for name in SUBSYSTEMS:
            idx = self._state_index[name]
            xs = estimate[idx]
            d_hat = filtered.disturbance.get(name, 0.0) if name in self._planned_disturbance else 0.0
            if name == "z" and name in self._planned_disturbance and self.filter_noise is not None:
                # The filter's d is the rotor bias alone (it predicts the tilt's thrust loss as a
                # known drift); the plan needs the loss too, as the lumped d of the clean flight has it.
                d_hat += self.state_filter.thrust_loss_as_input(estimate, self._last_input["z"])
            r = yaw_ref if name == "yaw" else float(ref[_REFERENCE_INDEX[name]])
            result = self.mpcs[name].step(xs, r, d_hat)
            self.last_subsystem_steps[name] = result
            inputs[name] = result.input
            statuses[name] = result.status
            iterations += result.iterations
            solve_time += result.solve_time_s
            target[idx] = result.target.state
            predicted[:, idx] = result.predicted_states
            planned[:, SUBSYSTEMS.index(name)] = result.predicted_inputs
        worst = max(statuses.values(), key=lambda s: _SEVERITY[s])
        self._last_input = dict(inputs)
        self._next_state = predicted[1].copy() if worst == "optimal" else None
        vehicle = self.config.vehicle
        # merge_inputs' u = u_s + sum_k t_k v_k as one product with the rotor combinations as columns.
        v = np.array([inputs[name] for name in SUBSYSTEMS])
        # np.minimum(np.maximum()) is np.clip to the bit, at half its per-call cost on four numbers.
        rotors = np.minimum(np.maximum(self.u_s + self._rotor_map @ v, vehicle.rotor_min), vehicle.rotor_max)
        return ControlStep(
            rotor_command=rotors,
            status=worst,
            iterations=iterations,
            solve_time_s=solve_time,
            subsystem_inputs=dict(inputs.items()),  # items(): a dict keyed by str (dict is invariant in its key)
            subsystem_status=statuses,
            state_estimate=estimate,
            disturbance_estimate={n: filtered.disturbance[n] for n in self._planned_disturbance},
            estimate_std=filtered.std if self.estimators else None,
            innovation=filtered.innovation if self.estimators else None,
            disturbance_std={n: filtered.disturbance_std[n] for n in self._planned_disturbance},
            target_state=target,
            predicted_states=predicted,
            predicted_commands=np.minimum(
                np.maximum(self.u_s + planned @ self._rotor_map.T, vehicle.rotor_min), vehicle.rotor_max
            ),
        )

    def prepare_feedback(self, time_usec: int, reference: Reference) -> FeedbackLaw | None:
        """The next control instant's command as an affine law of the state measured then (the
        protocol's `FeedbackLaw`), expanded around the last plan's prediction of that state.

        Trial steps, each from this step's state (everything a step writes is saved and restored
        around them, so the flight's own next step is as if they never ran): one at the predicted
        state, then four with the k-th state of every subsystem moved by FEEDBACK_PROBE at once
        (the subsystems are separate problems: each input depends on its own states only), which
        give the 4 x 12 gain in five steps instead of thirteen. The same differences give the
        gain of every QP's optimality margins (`SubsystemMpc._optimality_margins`): the law
        answers a state only where they hold, that is where its active sets are still optimal
        and the law is the step's answer; elsewhere (and everywhere when a probe changed an active
        set: the prediction sits on the border of an affine region) it re-solves the QPs with
        their bounds prepared, which are affine in the state whatever the active set. None when
        there is no optimal plan to expand, with samples between steps (they would change the
        estimate first), or when a trial is not an exact solve everywhere."""
        x0 = self._next_state
        if x0 is None or self.takes_samples_between_steps:
            return None
        parts: list[Any] = [self, self.state_filter, *self.estimators.values(), *self.mpcs.values()]
        saved = _saved_step_state(parts)
        t_s = time_usec * 1e-6
        for mpc in self.mpcs.values():
            mpc.margins_wanted = True
        try:
            base = self.step(t_s, x0.copy(), reference)
            at_base = {name: mpc.last_margins for name, mpc in self.mpcs.items()}
            affine = {name: mpc.last_affine for name, mpc in self.mpcs.items()}
            if base.status != "optimal" or any(m is None for m in [*at_base.values(), *affine.values()]):
                return None
            border: set[str] = set()
            """The subsystems whose probe left the affine region: the prediction is on its border."""
            gain_v = np.zeros((len(SUBSYSTEMS), N_STATES))
            margin_gain = {name: np.zeros((len(m[1]), N_STATES)) for name, m in at_base.items() if m is not None}
            affine_gain = {
                name: [np.zeros((len(a[0]), N_STATES)), np.zeros((len(a[0]), N_STATES)), np.zeros(N_STATES)]
                for name, a in affine.items()
                if a is not None
            }
            for k in range(max(len(i) for i in self._state_index.values())):
                _restore_step_state(parts, saved)
                x = x0.copy()
                moved = {name: int(idx[k]) for name, idx in self._state_index.items() if k < len(idx)}
                x[list(moved.values())] += FEEDBACK_PROBE
                probe = self.step(t_s, x, reference)
                if probe.status != "optimal":
                    return None  # a probe's QP is not solved exactly: too near infeasibility
                for name, i in moved.items():
                    mpc = self.mpcs[name]
                    now, then = mpc.last_margins, at_base[name]
                    probed, there = mpc.last_affine, affine[name]
                    if now is None or probed is None or then is None or there is None:
                        return None
                    # The QP's bounds and the input's free part are affine in the state whatever the
                    # active set; the law's gain and margins only inside one affine region.
                    for j in range(3):
                        affine_gain[name][j][..., i] = _slope(probed[j], there[j])
                    if now[0] != then[0] or now[1].shape != then[1].shape:
                        border.add(name)  # a probe left the region: the prediction is on its border
                        continue
                    row = SUBSYSTEMS.index(name)
                    gain_v[row, i] = _slope(probe.subsystem_inputs[name], base.subsystem_inputs[name])
                    margin_gain[name][:, i] = _slope(now[1], then[1])
        finally:
            for mpc in self.mpcs.values():
                mpc.margins_wanted = False
            _restore_step_state(parts, saved)
        if border:
            # The affine law would be exact on one side only: every state goes to the re-solve,
            # which solves the bordering subsystems' QPs and answers the others by their own laws.
            margin, gain = np.array([-np.inf]), np.zeros((1, N_STATES))
        else:
            margin = np.concatenate([m[1] for m in at_base.values() if m is not None])
            gain = np.vstack(list(margin_gain.values()))
        quick, rows, values, start = [], [], [], 0
        for row, name in enumerate(SUBSYSTEMS):
            there, (lower_gain, upper_gain, free_gain) = affine[name], affine_gain[name]
            warm = at_base[name]
            assert there is not None and warm is not None  # checked above
            mpc = self.mpcs[name]
            m = len(there[0])
            rows += [lower_gain, upper_gain]
            values += [there[0], there[1]]
            rows.append(free_gain[None, :])
            values.append(np.array([there[2]]))
            margins, affine_input, end = None, None, start + 2 * m + 1
            if name not in border:
                k = len(warm[1])
                rows += [margin_gain[name], gain_v[row][None, :]]
                values += [warm[1], np.array([base.subsystem_inputs[name]])]
                margins, affine_input, end = slice(end, end + k), end + k, end + k + 1
            sense = mpc.warm_sense(warm[0])
            quick.append(
                QuickSubsystem(
                    mpc,
                    slice(start, start + m),
                    slice(start + m, start + 2 * m),
                    start + 2 * m,
                    warm[0],
                    sense,
                    margins,
                    affine_input,
                )
            )
            start = end
        qp_rows = np.vstack(rows)
        qp_offsets = np.concatenate(values) - qp_rows @ x0
        vehicle = self.config.vehicle
        return LinearFeedbackLaw(
            quick=tuple(quick),
            qp_rows=qp_rows,
            qp_offsets=qp_offsets,
            trim=self.u_s.copy(),
            rotor_map=self._rotor_map,
            time_usec=time_usec,
            reference=reference.as_vector(),
            state=x0.copy(),
            command=np.asarray(base.rotor_command, dtype=float),
            gain=self._rotor_map @ gain_v,
            radius=FEEDBACK_RADIUS,
            rotor_bounds=(vehicle.rotor_min, vehicle.rotor_max),
            margin=margin,
            margin_gain=gain,
        )

    def _unwrapped_yaw(self, x: FloatArray, remember: bool = True) -> FloatArray:
        """x with a wrapped yaw measurement (MAVLink's -pi..pi) unwrapped next to the last step's;
        `remember`: it becomes the last (the samples between steps unwrap next to the step's, as
        the filter may drop them)."""
        if self._last_yaw is not None and math.isfinite(x[I_GAMMA]):
            x[I_GAMMA] += 2 * math.pi * round((self._last_yaw - x[I_GAMMA]) / (2 * math.pi))
        if remember and math.isfinite(x[I_GAMMA]):
            self._last_yaw = float(x[I_GAMMA])
        return x


def make_lmpc(config: Config) -> LinearMpcController:
    """`lmpc`: the linear MPC on the measured state."""
    return LinearMpcController(config, offset_free=False)


def make_offset_free(config: Config) -> LinearMpcController:
    """`offset-free`: the linear MPC with the disturbance estimator. Raises ValueError (for example
    a non-detectable estimator configuration) at construction, never in `step`."""
    return LinearMpcController(config, offset_free=True)
