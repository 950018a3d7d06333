"""State and disturbance estimation: what every controller acts on (the report's section 5, extended).

Each subsystem gets the model

    [x; d]+ = [[A, B_d], [0, 1]] [x; d] + [B; 0] v,     y = [C_m, 0] [x; d]

with C_m the rows of the subsystem's states that the autopilot measures (all of them by default:
the autopilot receives the full 12-state). The disturbance d is there only where the
configuration asks for one (`B_d` given; see the state filter below): B_d = B models a disturbance on the
input (the course's rotor bias: exactly d = bias on z); B_d = the velocity column models a
constant force per unit mass (wind) on x or y, which is what makes a wind force offset-free there.
Without d the same class is a plain state filter over the subsystem's states.

Two estimators of the same model: a Kalman filter (filterpy's KalmanFilter, predict with the
previous command, update with the new measurement) and the report's Luenberger observer in its
predictor form with poles placed by scipy.signal.place_poles.

The state filter. With measurement noise (`[noise]`, or `estimator.measurement_std`), every
controller acts on a filtered state instead of the raw measurement:

- the linear MPCs and the PID (`LinearStateFilter`): one Kalman filter per subsystem over all of
  its states and its d, on the hover linearisation the
  linear MPC plans with; the four together are exactly the linearised full model at hover (its
  Jacobians are block-diagonal in the subsystems, and the rotor combinations orthogonal). Input:
  the subsystem inputs of the last command.
- the NMPC (`NonlinearStateFilter`): an extended Kalman filter on the NMPC's own prediction model
  (RK4 over Ts of the nonlinear course model, its exact Jacobian), input the last rotor command
  plus the estimated bias.

Every filter carries a constant disturbance d where [estimator] filter_disturbance_on says (all four
subsystems by default; the NMPC's a common rotor bias), whether or not its controller plans with
it: a filter that trusts its model and leaves out the course's rotor bias would drift metres off.
The z filter's prediction adds the vertical thrust the estimated tilt costs (a second-order term
the linear z model leaves out, and on the "MPC" path all of its one-step error).

Noise covariances: R = diag(measurement_std^2) per state group (rates, angles, velocities,
positions), by default the sitl's `[noise]` (a matched filter); Q = diag(process_std^2), the
one-step error of the model (`estimator.process_std`).

Every sensor sample, not one a period. The sitl sends its state at `sitl.state_rate_hz` (50 Hz),
ten samples a control period, and the filters take all of them (`observe` on the controllers:
the samples between control instants wait in `PendingSamples` and are filtered, in order and
under the command held over them, at the next step before its own measurement; `quadmpc
simulate` samples the plant at the same rate when the controller asks). Why: at one sample a
period, z is limited by information, not by the filter. On the "MPC" path the z error is a
ramp lag of 13.7 mm; the smallest z error any estimator reaches from one (v_z, z) sample a
period (2 cm noise, a constant unknown d of prior std 0.1: the exact model's Kalman filter
with Q = 0, the Cramer-Rao bound) is 6.2 mm RMS over the 40 s (4.9 mm even with d known), and the
plan passes it to the vehicle at the frequencies it has (it is low-pass: correlation 0.55 at
1 s), so the flight's z RMS is at least sqrt(13.7^2 + 6.2^2) = 15.0 mm, +10 %, whatever Q, gain
or weights. Ten samples a period divide that variance by ten: 2.2 mm measured (lmpc: 1.008x the
clean z RMS on average over seeds 1-6, against 1.11x at one sample a period even with d's walk
at 1e-9, 1.21x with seed 3 at the default). Between samples the
linear filters predict with the exact hold of the continuous model over the interval
(`SubsystemEstimator.sampled_model`), the EKF with its RK4 over the interval, and Q scaled by
interval / Ts (the model's error taken as white in continuous time). The Luenberger observer
(placed for Ts) takes one sample a period. With every measurement standard deviation
zero the state filter is bypassed (`state_filter = "auto"`): the controllers then act on the
measurement exactly as before (offset-free: its disturbance estimator with the scalar
`measurement_noise` tuning), so noise-free flights are unchanged to the bit.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from typing import Literal

import numpy as np
import scipy.linalg
import scipy.signal
from filterpy.kalman import ExtendedKalmanFilter, KalmanFilter

from quadmpc.config import Config
from quadmpc.linearisation import (
    SUBSYSTEM_SPECS,
    SUBSYSTEMS,
    DiscreteSubsystem,
    SubsystemName,
    decompose,
    linearise_at_hover,
    zero_order_hold,
)
from quadmpc.vehicle import N_STATES, FloatArray, VehicleParams

DisturbanceModel = Literal["input", "force"]
NoiseGroup = Literal["rate", "angle", "velocity", "position"]
NOISE_GROUPS: tuple[NoiseGroup, ...] = ("rate", "angle", "velocity", "position")
"""The state groups of `[noise]` and of the filter's covariances, in the 12-state's order (3 each)."""
ANGLE_STATES = (3, 4, 5)

CONVERGED_GAIN_CHANGE = 1e-13
"""A Kalman gain that moved less than this (relative to its largest entry) since the last update
has converged: the filter goes on with it held (`SubsystemEstimator._note_convergence`). About 450
ulps of a unit gain, and 20 times the rounding cycle the recursion settles into."""


def state_group(name: str) -> int:
    """The noise group (index into NOISE_GROUPS) of a subsystem state name."""
    if name.startswith("omega"):
        return 0
    if name in ("alpha", "beta", "gamma"):
        return 1
    if name.startswith("v_"):
        return 2
    return 3


def group_values(per_group: Sequence[float], names: Sequence[str]) -> FloatArray:
    """(len(names),) the value of each named state's group."""
    return np.array([float(per_group[state_group(n)]) for n in names])


def full_state_values(per_group: Sequence[float]) -> FloatArray:
    """(12,) each group's value repeated over its three states."""
    return np.repeat(np.asarray(per_group, dtype=float), 3)


def disturbance_input_matrix(params: VehicleParams, system: DiscreteSubsystem, model: DisturbanceModel) -> FloatArray:
    """(n, 1) B_d: `input` gives B (d in the subsystem's input units); `force` gives the
    zero-order-hold column of a constant acceleration d (m/s^2) on the subsystem's velocity."""
    if model == "input":
        return system.B.copy()
    names = system.spec.state_names
    velocity = [i for i, s in enumerate(names) if s.startswith("v_")]
    if not velocity:
        raise ValueError(f"estimator: subsystem {system.spec.name} has no velocity state for a force disturbance")
    idx = np.asarray(system.spec.state_indices)
    A_c = linearise_at_hover(params).A[np.ix_(idx, idx)]
    e = np.zeros((len(idx), 1))
    e[velocity[0], 0] = 1.0
    _, B_d = zero_order_hold(A_c, e, system.sample_time_s)
    return B_d


def augmented_model(
    system: DiscreteSubsystem, B_d: FloatArray | None, measured: tuple[int, ...]
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """(A_aug, B_aug, C_aug) of [x; d] with C_d = 0, measuring the subsystem states `measured`
    (of x alone, the subsystem's own (A, B, C_m), when B_d is None)."""
    n = system.n_states
    if B_d is None:
        A_aug, B_aug = system.A.copy(), system.B.copy()
    else:
        A_aug = np.block([[system.A, B_d.reshape(n, 1)], [np.zeros((1, n)), np.ones((1, 1))]])
        B_aug = np.vstack([system.B, np.zeros((1, 1))])
    C_aug = np.zeros((len(measured), A_aug.shape[0]))
    for row, i in enumerate(measured):
        C_aug[row, i] = 1.0
    return A_aug, B_aug, C_aug


def check_detectable(A_aug: FloatArray, C_aug: FloatArray, what: str) -> None:
    """Raise ValueError unless (C_aug, A_aug) is detectable (PBH rank test at every |lambda| >= 1).

    At lambda = 1 this is the offset-free condition rank [[I - A, -B_d], [C, C_d]] = n + n_d.
    """
    m = A_aug.shape[0]
    for lam in np.linalg.eigvals(A_aug):
        if abs(lam) >= 1.0 - 1e-9:
            pbh = np.vstack([lam * np.eye(m) - A_aug, C_aug])
            rank = np.linalg.matrix_rank(pbh, tol=1e-9)
            if rank < m:
                raise ValueError(
                    f"estimator: the augmented model of {what} is not detectable "
                    f"(rank [lambda I - A_aug; C_aug] = {rank} < {m} at lambda = {lam.real:.3g}): "
                    "measure more of its states or remove its disturbance"
                )


@dataclass(frozen=True)
class Estimate:
    """The estimator's account at one step."""

    state: FloatArray
    """(n,) the subsystem state estimate."""
    disturbance: float
    """d_hat, in the units of the disturbance model (input units, or m/s^2 for a force); 0 without d."""
    state_std: FloatArray | None = None
    """(n,) standard deviations of the state estimate: the square roots of the Kalman filter's
    posterior covariance diagonal (the Luenberger observer's steady-state error covariance)."""
    disturbance_std: float = math.nan
    """The standard deviation of d_hat (NaN without d)."""
    innovation: FloatArray | None = None
    """(n,) y - C x_prior on the measured states (the Luenberger observer: on the previous
    measurement, which its predictor form uses), NaN on the others and on the first step."""


def _per_state(value: float | Sequence[float], n: int, what: str) -> FloatArray:
    """A scalar or (n,) sequence as (n,) floats."""
    arr = np.full(n, float(value)) if np.isscalar(value) else np.asarray(value, dtype=float).reshape(-1)  # type: ignore[arg-type]
    if arr.shape != (n,):
        raise ValueError(f"estimator: {what} must be one value or {n}, got {len(arr)}")
    return arr


class SubsystemEstimator:
    """Estimates [x; d] (or x alone) of one subsystem each control step. Pure: time enters only as steps.

    The variances may be one value for every state (the offset-free tuning of the course) or one
    per subsystem state (the state filter's, from the noise groups)."""

    def __init__(
        self,
        system: DiscreteSubsystem,
        B_d: FloatArray | None,
        kind: Literal["kalman", "luenberger"] = "kalman",
        measured: tuple[int, ...] | None = None,
        process_noise_state: float | Sequence[float] = 1e-6,
        process_noise_disturbance: float = 1e-4,
        measurement_noise: float | Sequence[float] = 1e-6,
        initial_disturbance_variance: float = 1e-2,
        observer_poles: tuple[float, ...] | None = None,
    ) -> None:
        n = system.n_states
        self.system = system
        self.n = n
        self.has_disturbance = B_d is not None
        self.n_aug = n + (1 if self.has_disturbance else 0)
        self.kind = kind
        self.measured = tuple(range(n)) if measured is None else tuple(measured)
        if not self.measured:
            raise ValueError(f"estimator: subsystem {system.spec.name} measures none of its states")
        self.A_aug, self.B_aug, self.C_aug = augmented_model(system, B_d, self.measured)
        names = [system.spec.state_names[i] for i in self.measured]
        check_detectable(self.A_aug, self.C_aug, f"subsystem {system.spec.name} measuring {', '.join(names)}")
        q_state = _per_state(process_noise_state, n, "process_noise_state")
        r_state = _per_state(measurement_noise, n, "measurement_noise")
        d_part = [process_noise_disturbance] if self.has_disturbance else []
        self._q = np.diag(np.concatenate([q_state, d_part]))
        self._r = np.diag(r_state[list(self.measured)])
        p0_d = [initial_disturbance_variance] if self.has_disturbance else []
        self._p0 = np.diag(np.concatenate([r_state, p0_d]))
        self.L: FloatArray | None = None
        if kind == "luenberger":
            poles = np.asarray(
                observer_poles if observer_poles is not None else np.linspace(0.0, 0.1, self.n_aug), dtype=float
            )
            if len(poles) != self.n_aug:
                raise ValueError(
                    f"estimator: subsystem {system.spec.name} needs {self.n_aug} observer poles, got {len(poles)}"
                )
            # place_poles gives K with eig(A' - C' K) = poles; the report's form is A + L C, L = -K'.
            placed = scipy.signal.place_poles(self.A_aug.T, self.C_aug.T, poles)
            self.L = -placed.gain_matrix.T
        elif kind != "kalman":
            raise ValueError(f"estimator: kind must be kalman or luenberger, got {kind!r}")
        self._steady: tuple[FloatArray, FloatArray] | None = None
        self._sampled: dict[int, tuple[FloatArray, FloatArray, FloatArray]] = {}
        self.reset()

    @property
    def takes_samples_between_steps(self) -> bool:
        """Whether `update` takes a measurement at any interval (the Kalman filter: its model is
        resampled); the Luenberger observer's poles are placed for Ts, so it takes one a period."""
        return self.kind == "kalman"

    def sampled_model(self, interval_s: float) -> tuple[FloatArray, FloatArray, FloatArray]:
        """(F, B, Q) of [x; d] over `interval_s` with the input held: the exact zero-order hold of
        the continuous model the Ts model samples, and Q scaled by interval_s / Ts.

        The continuous model is the matrix logarithm of the Ts model's ZOH block
        [[A_aug, B_aug], [0, 1]] (every subsystem is a chain of integrators at hover, all of its
        eigenvalues 1, so the logarithm is exact up to rounding and real). Q: the model's one-step
        error is taken as white in continuous time, so its variance grows with the interval
        (over Ts it is Q, the configured one-period error)."""
        ts = self.system.sample_time_s
        key = round(interval_s * 1e9)
        if key not in self._sampled:
            m = self.n_aug
            block = np.eye(m + 1)
            block[:m, :m] = self.A_aug
            block[:m, m:] = self.B_aug
            generator = np.real(scipy.linalg.logm(block)) / ts
            phi = scipy.linalg.expm(generator * interval_s)
            self._sampled[key] = (phi[:m, :m], phi[:m, m:], self._q * (interval_s / ts))
        return self._sampled[key]

    STEP_STATE = ("_started", "_last_measurement", "_xa", "_kf", "_previous_gain", "_held_std")
    """What an update writes for the next (the Kalman filter's own state among it): saved and
    restored around the trial steps that prepare a feedback law (autopilot/control/linear_mpc.py)."""

    def reset(self) -> None:
        """Forget the estimate; the next update starts from its measurement and d = 0."""
        self._started = False
        self._last_measurement: FloatArray | None = None
        self._xa = np.zeros(self.n_aug)
        self._previous_gain: FloatArray | None = None
        self._held_std: FloatArray | None = None
        """Once the Kalman gain has converged, the standard deviations of the covariance held with
        it (the filter then runs steady-state); None before."""
        if self.kind == "kalman":
            kf = KalmanFilter(dim_x=self.n_aug, dim_z=len(self.measured), dim_u=1)
            kf.F = self.A_aug.copy()
            kf.B = self.B_aug.copy()
            kf.H = self.C_aug.copy()
            kf.Q = self._q.copy()
            kf.R = self._r.copy()
            kf.P = self._p0.copy()
            self._kf = kf

    def continue_from(self, previous: SubsystemEstimator) -> bool:
        """Start from `previous`'s estimate and, for a Kalman filter, its covariance (the new
        noise settings then take over from there): a retuned copy of the same subsystem
        estimator. Nothing is taken (False) from another subsystem, another augmented state
        (with d / without), other measured states, or an estimator that has not started."""
        if (
            previous.system.spec.name != self.system.spec.name
            or previous.n_aug != self.n_aug
            or previous.measured != self.measured
            or not previous._started
        ):
            return False
        self._started = True
        self._xa = previous._xa.copy()
        last = previous._last_measurement
        self._last_measurement = None if last is None else last.copy()
        if self.kind == "kalman":
            self._kf.x = self._xa.reshape(-1, 1).copy()
            if previous.kind == "kalman":
                self._kf.P = previous._kf.P.copy()
            self._previous_gain, self._held_std = None, None  # the new noise settings converge anew
        return True

    def steady_state_covariance(self) -> tuple[FloatArray, FloatArray]:
        """(prior, posterior) steady-state error covariance of [x; d].

        Kalman: the prior P- solves the filter DARE P- = A (P- - P- C'(C P- C' + R)^-1 C P-) A' + Q,
        the posterior is (I - K C) P-. Luenberger (predictor form, e+ = (A + L C) e - L v - w):
        P solves the Lyapunov equation P = (A + L C) P (A + L C)' + L R L' + Q, prior and posterior
        alike. A zero measurement variance is taken as 1e-18 (the DARE needs R > 0)."""
        if self._steady is None:
            A, C, Q = self.A_aug, self.C_aug, self._q
            R = self._r + 1e-18 * np.eye(self._r.shape[0])
            if self.kind == "kalman":
                prior = scipy.linalg.solve_discrete_are(A.T, C.T, Q, R)
                K = prior @ C.T @ np.linalg.inv(C @ prior @ C.T + R)
                posterior = (np.eye(self.n_aug) - K @ C) @ prior
            else:
                assert self.L is not None
                closed = A + self.L @ C
                prior = scipy.linalg.solve_discrete_lyapunov(closed, self.L @ R @ self.L.T + Q)
                posterior = prior
            self._steady = (0.5 * (prior + prior.T), 0.5 * (posterior + posterior.T))
        return self._steady

    def _innovation(self, residual: FloatArray) -> FloatArray:
        if len(self.measured) == self.n:
            return residual  # every state measured (a copy already)
        out = np.full(self.n, np.nan)
        out[list(self.measured)] = residual
        return out

    def _estimate(self, std: FloatArray, innovation: FloatArray) -> Estimate:
        """`std`: of [x; d], from the covariance's diagonal (`_std`)."""
        return Estimate(
            state=self._xa[: self.n].copy(),
            disturbance=float(self._xa[self.n]) if self.has_disturbance else 0.0,
            state_std=std[: self.n].copy(),
            disturbance_std=float(std[self.n]) if self.has_disturbance else math.nan,
            innovation=innovation,
        )

    def _note_convergence(self, gain: FloatArray | None, covariance: FloatArray) -> None:
        """After a full Kalman update with the Ts model (`gain`; None: another interval's, which
        moves the covariance off its fixed point): converged once the gain stopped moving.

        The filter is time-invariant over Ts, so its covariance recursion does not depend on the
        measurements and converges to the DARE's fixed point (the offset-free z filter in 15
        steps); from then on filterpy's steady-state predict and update (x alone, with the gain
        held) give the same estimate without the covariance products and the inverse. "Stopped
        moving": within CONVERGED_GAIN_CHANGE of the last gain, relative to its largest entry;
        at the fixed point the recursion only cycles through rounding (5e-15 on a gain of 1).
        The covariance is then held too, and with it its standard deviations."""
        last, self._previous_gain, self._held_std = self._previous_gain, None, None
        if gain is None:
            return
        self._previous_gain = gain.copy()
        if last is not None and np.max(np.abs(gain - last)) <= CONVERGED_GAIN_CHANGE * np.max(np.abs(gain)):
            self._held_std = _std(covariance)

    def update(
        self,
        measured_state: FloatArray,
        previous_input: float,
        known_drift: FloatArray | None = None,
        interval_s: float | None = None,
    ) -> Estimate:
        """The estimate at this step from the subsystem's measured states (n,) and the input v
        applied since the previous measurement (ignored on the first call). `known_drift` (n,)
        is added to the prediction: what the model leaves out but the caller knows (the z axis's
        thrust lost to tilt). `interval_s`: the time since the previous measurement when that is
        not Ts (a sample between control instants; the Kalman filter only, see
        `takes_samples_between_steps`)."""
        y = np.asarray(measured_state, dtype=float)[list(self.measured)]
        if not self._started:
            self._started = True
            start = np.zeros(self.n_aug)
            start[list(self.measured)] = y
            self._xa = start
            if self.kind == "kalman":
                self._kf.x = start.reshape(-1, 1).copy()
            self._last_measurement = y
            covariance = self._p0 if self.kind == "kalman" else self.steady_state_covariance()[1]
            return self._estimate(_std(covariance), np.full(self.n, np.nan))
        u = np.array([[float(previous_input)]])
        if interval_s is not None and not self.takes_samples_between_steps:
            raise ValueError(f"estimator: the {self.kind} observer takes one measurement a period")
        if self.kind == "kalman":
            kf = self._kf
            held = self._held_std if interval_s is None else None
            if held is not None:
                kf.predict_steadystate(u=u)
            elif interval_s is None:
                kf.predict(u=u)
            else:
                F, B, Q = self.sampled_model(interval_s)
                kf.predict(u=u, B=B, F=F, Q=Q)
            if known_drift is not None:
                kf.x[: self.n, 0] += known_drift
            if held is not None:
                kf.update_steadystate(y.reshape(-1, 1))
            else:
                kf.update(y.reshape(-1, 1))
                self._note_convergence(kf.K if interval_s is None else None, kf.P)
            self._xa = kf.x[:, 0].copy()
            residual = kf.y[:, 0].copy()
            std = held if held is not None else _std(kf.P)
        else:
            # The report's predictor: x_k = A x_{k-1} + B u_{k-1} + L (C x_{k-1} - y_{k-1}).
            xa, last = self._xa, self._last_measurement
            assert last is not None and self.L is not None  # set by the first update, with _started
            residual = last - self.C_aug @ xa
            self._xa = self.A_aug @ xa + self.B_aug[:, 0] * u[0, 0] + self.L @ (self.C_aug @ xa - last)
            if known_drift is not None:
                self._xa[: self.n] += known_drift
            std = _std(self.steady_state_covariance()[1])
        self._last_measurement = y
        return self._estimate(std, self._innovation(residual))


def _std(covariance: FloatArray) -> FloatArray:
    """The standard deviations on a covariance's diagonal (a rounding-negative variance as 0)."""
    return np.sqrt(np.maximum(np.diag(covariance), 0.0))


def measured_indices(system: DiscreteSubsystem, unmeasured: tuple[str, ...]) -> tuple[int, ...]:
    """The subsystem's state indices the estimator uses, leaving out the named states."""
    return tuple(i for i, name in enumerate(system.spec.state_names) if name not in set(unmeasured))


def known_state_names() -> tuple[str, ...]:
    """Every subsystem state name (for validating configuration)."""
    return tuple(name for spec in SUBSYSTEM_SPECS.values() for name in spec.state_names)


# ---------------------------------------------------------------- the state filter


@dataclass(frozen=True)
class FilterNoise:
    """The state filter's noise model, per group (rate, angle, velocity, position)."""

    measurement_std: tuple[float, float, float, float]
    """R = diag(std^2): the sensors' white noise (rad/s, rad, m/s, m)."""
    process_std: tuple[float, float, float, float]
    """Q = diag(std^2): the model's one-step error per control period."""


def filter_noise(config: Config) -> FilterNoise | None:
    """The state filter's noise model from `[estimator]` and `[noise]`, or None when the filter is
    off: `state_filter = "off"`, or "auto" with every measurement standard deviation zero (the
    controllers then act on the measurement, unchanged)."""
    est = config.estimator
    if est.state_filter == "off":
        return None
    if est.measurement_std is not None:
        std = tuple(float(v) for v in est.measurement_std)
    else:
        noise = config.noise
        std = (noise.rate_rad_s, noise.angle_rad, noise.velocity_m_s, noise.position_m)
    if est.state_filter == "auto" and not any(std):
        return None
    return FilterNoise(measurement_std=(std[0], std[1], std[2], std[3]), process_std=est.process_std)


@dataclass(frozen=True)
class StateEstimate:
    """The state filter's account at one control step, in the 12 course-frame states."""

    state: FloatArray
    """(12,) the state the controller acts on."""
    std: FloatArray
    """(12,) standard deviations of `state` (the filter's covariance diagonal; NaN where unfiltered)."""
    innovation: FloatArray
    """(12,) measurement minus prediction (NaN where unfiltered or on the first step)."""
    disturbance: dict[str, float] = field(default_factory=dict)
    """d_hat of each subsystem that has one."""
    disturbance_std: dict[str, float] = field(default_factory=dict)


def subsystem_estimator(
    config: Config,
    system: DiscreteSubsystem,
    noise: FilterNoise | None,
    B_d: FloatArray | None,
    observer_poles: tuple[float, ...] | None = None,
) -> SubsystemEstimator:
    """One subsystem's estimator from the configuration: with the state filter's covariances per
    state group when `noise` is given, else the offset-free estimator's scalar tuning (only with d)."""
    est = config.estimator
    measured = measured_indices(system, est.unmeasured)
    if noise is None:
        return SubsystemEstimator(
            system,
            B_d,
            kind=est.kind,
            measured=measured,
            process_noise_state=est.process_noise_state,
            process_noise_disturbance=est.process_noise_disturbance,
            measurement_noise=est.measurement_noise,
            initial_disturbance_variance=est.initial_disturbance_variance,
            observer_poles=observer_poles,
        )
    names = system.spec.state_names
    return SubsystemEstimator(
        system,
        B_d,
        # The configured kind for a disturbance the controller plans with (it has observer
        # poles); the Kalman filter otherwise (the observer's poles are the disturbance models').
        kind=est.kind if B_d is not None and observer_poles is not None else "kalman",
        measured=measured,
        process_noise_state=tuple(group_values(noise.process_std, names) ** 2),
        process_noise_disturbance=est.disturbance_process_std**2,
        measurement_noise=tuple(group_values(noise.measurement_std, names) ** 2),
        initial_disturbance_variance=est.initial_disturbance_variance,
        observer_poles=observer_poles if B_d is not None else None,
    )


class LinearStateFilter:
    """The four subsystem estimators over the 12-state: the hover linearisation as a filter.

    `estimators` holds those that run (with the state filter off: only the offset-free controller's
    disturbance subsystems); the other subsystems' states pass through as measured."""

    def __init__(
        self, estimators: dict[SubsystemName, SubsystemEstimator], params: VehicleParams | None = None
    ) -> None:
        self.estimators = estimators
        self.params = params
        """With the vehicle's parameters the z filter's prediction adds the thrust lost to tilt."""
        self.reset()

    STEP_STATE = ("_last_state", "_last_sample_s", "_sampled_between")
    """What an update writes for the next, besides the estimators' own (see SubsystemEstimator)."""

    def reset(self) -> None:
        for estimator in self.estimators.values():
            estimator.reset()
        self._last_state: FloatArray | None = None
        self._last_sample_s: float | None = None
        """When the last measurement was taken (None before the first, or when the caller gives no times)."""
        self._sampled_between = False
        """Whether a sample between control instants came since the last control-instant update."""

    def continue_from(self, previous: LinearStateFilter) -> bool:
        """Each subsystem estimator continues from `previous`'s of the same subsystem where they
        fit (`SubsystemEstimator.continue_from`); True if any did."""
        taken = False
        for name, estimator in self.estimators.items():
            old = previous.estimators.get(name)
            if old is not None and estimator.continue_from(old):
                taken = True
        if taken:
            self._last_state = None if previous._last_state is None else previous._last_state.copy()
            self._last_sample_s = previous._last_sample_s
            self._sampled_between = previous._sampled_between
        return taken

    @property
    def takes_samples_between_steps(self) -> bool:
        """Whether `observe` uses anything: at least one filter runs and every running one is a
        Kalman filter (the Luenberger observer takes one measurement a period)."""
        return bool(self.estimators) and all(e.takes_samples_between_steps for e in self.estimators.values())

    def observe(self, t_s: float, measured_state: FloatArray, previous_inputs: dict[SubsystemName, float]) -> None:
        """Take a sensor sample between control instants, at t_s, under the inputs held since the
        last command. Ignored before the first control-instant update, when out of order, or when
        a filter cannot take it (`takes_samples_between_steps`)."""
        last = self._last_sample_s
        if not self.takes_samples_between_steps or last is None or not t_s > last:
            return
        self._filter(measured_state, previous_inputs, t_s - last)
        self._last_sample_s = t_s
        self._sampled_between = True

    def _thrust_loss(
        self, z: SubsystemEstimator, previous_input: float, interval_s: float | None = None
    ) -> FloatArray | None:
        """(v_z, z) drift over one period from the vertical thrust the last estimated tilt costs:
        a = F (1 - cos(alpha) cos(beta)) / m with F the collective thrust of the last command.
        The linear z model leaves this second-order term out; on the "MPC" path it is the whole of
        the z model's one-step error (1.2e-3 m/s rms), and a filter that trusts its model
        (process_std on v_z below that) would otherwise drift with it."""
        p, last = self.params, self._last_state
        if p is None or last is None or not np.isfinite(last[[3, 4]]).all():
            return None
        thrust = 4.0 * p.thrust_gain * (p.mass_kg * p.gravity_m_s2 / (4.0 * p.thrust_gain) + previous_input)
        loss = thrust * (1.0 - math.cos(last[3]) * math.cos(last[4])) / p.mass_kg
        ts = z.system.sample_time_s if interval_s is None else interval_s
        return np.array([-loss * ts, -0.5 * loss * ts * ts])

    def thrust_loss_as_input(self, state: FloatArray, previous_input: float) -> float:
        """The z input (rotor command units, as d) equivalent to the vertical thrust the tilt of
        `state` costs: -(u_hover + v) (1 - cos(alpha) cos(beta)), since the z model's input v
        adds 4 k_F v of thrust. The filter predicts with this loss as a known drift, so its d holds
        the rotor bias alone; the offset-free MPC plans with both, as it plans with the lumped d of
        its noise-free estimator (which absorbs the loss). 0 without the vehicle's parameters."""
        p = self.params
        if p is None or not np.isfinite(state[[3, 4]]).all():
            return 0.0
        hover = p.mass_kg * p.gravity_m_s2 / (4.0 * p.thrust_gain)
        return -(hover + previous_input) * (1.0 - math.cos(state[3]) * math.cos(state[4]))

    def update(
        self, measured_state: FloatArray, previous_inputs: dict[SubsystemName, float], t_s: float | None = None
    ) -> StateEstimate:
        """The estimate from the 12-state measurement and the subsystem inputs v of the last command.
        A subsystem whose measured states are not all finite passes them through (and its filter
        is not updated), so the controller sees the bad measurement and holds. `t_s`, the time of
        the measurement, is needed only with samples between control instants (`observe`): the
        filter then predicts over the time since the last of them, else over Ts."""
        interval = None
        if self._sampled_between and t_s is not None and self._last_sample_s is not None:
            interval = t_s - self._last_sample_s
        estimate = self._filter(measured_state, previous_inputs, interval)
        self._last_sample_s = t_s
        self._sampled_between = False
        return estimate

    def _filter(
        self, measured_state: FloatArray, previous_inputs: dict[SubsystemName, float], interval_s: float | None
    ) -> StateEstimate:
        """One measurement through every filter, `interval_s` after the last (None: Ts)."""
        x = np.asarray(measured_state, dtype=float)
        state = x.copy()
        std = np.full(N_STATES, np.nan)
        innovation = np.full(N_STATES, np.nan)
        disturbance: dict[str, float] = {}
        disturbance_std: dict[str, float] = {}
        for name in SUBSYSTEMS:
            estimator = self.estimators.get(name)
            if estimator is None:
                continue
            idx = list(SUBSYSTEM_SPECS[name].state_indices)
            d_hat, d_std = 0.0, math.nan
            if np.isfinite(x[idx]).all():
                drift = self._thrust_loss(estimator, previous_inputs[name], interval_s) if name == "z" else None
                est = estimator.update(x[idx], previous_inputs[name], drift, interval_s)
                state[idx] = est.state
                if est.state_std is not None:
                    std[idx] = est.state_std
                if est.innovation is not None:
                    innovation[idx] = est.innovation
                d_hat, d_std = est.disturbance, est.disturbance_std
            if estimator.has_disturbance:
                disturbance[name] = d_hat
                disturbance_std[name] = d_std
        self._last_state = state.copy()
        return StateEstimate(state, std, innovation, disturbance, disturbance_std)


def full_state_filter(config: Config) -> LinearStateFilter | None:
    """The state filter of a controller without a model of its own (the PID): the four subsystem
    Kalman filters on the hover linearisation at config.autopilot.sample_time_s, with d on
    [estimator] filter_disturbance_on; None when the state filter is off (no noise)."""
    noise = filter_noise(config)
    if noise is None:
        return None
    est = config.estimator
    systems = decompose(config.vehicle, config.autopilot.sample_time_s)
    estimators: dict[SubsystemName, SubsystemEstimator] = {}
    for name in SUBSYSTEMS:
        B_d = None
        if name in est.filter_disturbance_on:
            model = est.lateral_disturbance if name in ("x", "y") else "input"
            B_d = disturbance_input_matrix(config.vehicle, systems[name], model)
        estimators[name] = subsystem_estimator(config, systems[name], noise, B_d)
    return LinearStateFilter(estimators, config.vehicle)


def wrap_angles(residual: FloatArray) -> FloatArray:
    """A 12-state difference with its roll, pitch and yaw wrapped to [-pi, pi)."""
    out = np.array(residual, dtype=float, copy=True)
    out[list(ANGLE_STATES)] = np.mod(out[list(ANGLE_STATES)] + math.pi, 2.0 * math.pi) - math.pi
    return out


Transition = Callable[[FloatArray, FloatArray], tuple[FloatArray, FloatArray, FloatArray]]
"""(x (12,), u (4,)) -> (x_next (12,), dx_next/dx (12, 12), dx_next/du (12, 4)): one control
period of a model with the rotor thrust u held."""


class _ModelEkf(ExtendedKalmanFilter):  # filterpy ships no types: its classes are Any here
    """filterpy's EKF predicting with a nonlinear model: predict_x sets x and the Jacobian F.

    The state is the 12-state, then (with `rotor_bias`) a common rotor bias b that the plant adds
    to every rotor command (the course's disturbance): the model applies clip(u + b)."""

    x: FloatArray
    F: FloatArray
    Q: FloatArray

    def __init__(self, transition: Transition, rotor_bias: bool, rotor_bounds: tuple[float, float]) -> None:
        dim = N_STATES + (1 if rotor_bias else 0)
        super().__init__(dim_x=dim, dim_z=N_STATES)
        self._transition = transition
        self._rotor_bias = rotor_bias
        self._bounds = rotor_bounds

    def predict_over(self, u: FloatArray, transition: Transition, Q: FloatArray) -> None:
        """One predict with another model and process noise (a sample between control instants);
        the filter's own come back after it."""
        own, own_q = self._transition, self.Q
        self._transition, self.Q = transition, Q
        try:
            self.predict(u=u)
        finally:
            self._transition, self.Q = own, own_q

    def predict_x(self, u: FloatArray) -> None:
        x: FloatArray = np.asarray(self.x, dtype=np.float64)
        command: FloatArray = np.asarray(u, dtype=np.float64)
        bias = float(x[N_STATES]) if self._rotor_bias else 0.0
        lo, hi = self._bounds
        applied = np.clip(command + bias, lo, hi)
        x_next, A, B = self._transition(x[:N_STATES], applied)
        if not self._rotor_bias:
            self.x = x_next
            self.F = A
            return
        inside = ((command + bias > lo) & (command + bias < hi)).astype(float)  # clipped rotors ignore b
        F = np.eye(N_STATES + 1)
        F[:N_STATES, :N_STATES] = A
        F[:N_STATES, N_STATES] = B @ inside
        self.x = np.concatenate([x_next, [bias]])
        self.F = F


def _measures_the_state(x: FloatArray) -> FloatArray:
    """H of the EKF: the 12-state measured, the bias not."""
    return np.eye(N_STATES, len(x))


def _measurement(x: FloatArray) -> FloatArray:
    return np.asarray(x, dtype=float)[:N_STATES]


class NonlinearStateFilter:
    """An extended Kalman filter over the 12-state (filterpy's ExtendedKalmanFilter): predict with
    a nonlinear model and its Jacobian (the NMPC's RK4 over Ts), update with the full measurement;
    optionally with a common rotor bias as a 13th state (a random walk of std
    `disturbance_process_std` a period, prior variance `initial_disturbance_variance`).

    Angle innovations are wrapped, so a measured yaw wrapped to (-pi, pi] (MAVLink) leaves the
    estimate continuous."""

    def __init__(
        self,
        transition: Transition,
        noise: FilterNoise,
        rotor_bounds: tuple[float, float],
        rotor_bias: bool = False,
        disturbance_process_std: float = 1e-5,
        initial_disturbance_variance: float = 1e-2,
        transition_over: Callable[[float], Transition] | None = None,
        period_s: float = 0.2,
    ) -> None:
        self.transition = transition
        self.transition_over = transition_over
        """The model over a given interval (for samples between control instants); None: the
        filter takes one measurement a period, with `transition`."""
        self.period_s = period_s
        """The control period `transition` predicts over (Q is the error over it)."""
        self.noise = noise
        self.rotor_bias = rotor_bias
        self.rotor_bounds = rotor_bounds
        q = full_state_values(noise.process_std) ** 2
        p0 = full_state_values(noise.measurement_std) ** 2 + q
        if rotor_bias:
            q = np.append(q, disturbance_process_std**2)
            p0 = np.append(p0, initial_disturbance_variance)
        self._q = np.diag(q)
        self._p0 = np.diag(p0)
        self._r = np.diag(full_state_values(noise.measurement_std) ** 2)
        self.reset()

    def reset(self) -> None:
        """Forget the estimate; the next update starts from its measurement (and b = 0)."""
        self._started = False
        ekf = _ModelEkf(self.transition, self.rotor_bias, self.rotor_bounds)
        ekf.Q = self._q.copy()
        ekf.R = self._r.copy()
        self._ekf = ekf
        self._last_sample_s: float | None = None
        self._sampled_between = False

    @property
    def takes_samples_between_steps(self) -> bool:
        """Whether `observe` uses anything (a model over any interval was given)."""
        return self.transition_over is not None

    def observe(self, t_s: float, measured_state: FloatArray, previous_command: FloatArray | None) -> None:
        """Take a sensor sample between control instants, at t_s, under the command held since the
        last step. Ignored before the first update, without a command, or when out of order."""
        last = self._last_sample_s
        y = np.asarray(measured_state, dtype=float).reshape(N_STATES)
        if (
            self.transition_over is None
            or not self._started
            or previous_command is None
            or last is None
            or not t_s > last
            or not np.all(np.isfinite(y))
        ):
            return
        self._predict_and_correct(y, previous_command, t_s - last)
        self._last_sample_s = t_s
        self._sampled_between = True

    def _predict_and_correct(self, y: FloatArray, command: FloatArray, interval_s: float | None) -> FloatArray:
        """One EKF predict (over Ts, or interval_s with Q scaled to it as in
        SubsystemEstimator.sampled_model) and update; returns the innovation."""
        ekf = self._ekf
        if interval_s is None:
            ekf.predict(u=np.asarray(command, dtype=float))
        else:
            assert self.transition_over is not None  # interval_s is only set with it
            q = self._q * (interval_s / self.period_s)
            ekf.predict_over(np.asarray(command, dtype=float), self.transition_over(interval_s), q)
        ekf.update(y, _measures_the_state, _measurement, residual=lambda a, b: wrap_angles(a - b))
        return np.asarray(ekf.y, dtype=float).copy()

    def update(
        self, measured_state: FloatArray, previous_command: FloatArray | None, t_s: float | None = None
    ) -> StateEstimate:
        """The estimate from the measurement and the rotor command of the last period (None: start
        again from the measurement, as on the first call). `t_s` (the measurement's time) is
        needed only with samples between control instants (`observe`)."""
        y = np.asarray(measured_state, dtype=float).reshape(N_STATES)
        ekf = self._ekf
        if not self._started or previous_command is None:
            self._started = True
            ekf.x = np.concatenate([y, [0.0]]) if self.rotor_bias else y.copy()
            ekf.P = self._p0.copy()
            innovation = np.full(N_STATES, np.nan)
        else:
            interval = None
            if self._sampled_between and t_s is not None and self._last_sample_s is not None:
                interval = t_s - self._last_sample_s
            innovation = self._predict_and_correct(y, previous_command, interval)
        self._last_sample_s = t_s
        self._sampled_between = False
        x = np.asarray(ekf.x, dtype=float)
        std = np.sqrt(np.maximum(np.diag(ekf.P), 0.0))
        disturbance = {"z": float(x[N_STATES])} if self.rotor_bias else {}
        disturbance_std = {"z": float(std[N_STATES])} if self.rotor_bias else {}
        return StateEstimate(x[:N_STATES].copy(), std[:N_STATES].copy(), innovation, disturbance, disturbance_std)


class PendingSamples:
    """Sensor samples taken between control instants, kept until the next control step filters
    them (in time order, before that step's own measurement).

    A controller's `observe` only appends here and its `step` takes them, so a step interrupted
    by the real-time shell's alarm (whose stand-in answers, and hands over, the states arriving
    while that step still solves) never loses a sample: the take swaps the list in one
    assignment, and a sample that arrives after the step's own measurement (a late solve) waits
    for the step after."""

    def __init__(self) -> None:
        self._samples: list[tuple[float, FloatArray]] = []

    def add(self, t_s: float, measured_state: FloatArray) -> None:
        self._samples.append((float(t_s), np.array(measured_state, dtype=float).reshape(N_STATES)))

    def take(self, before_s: float) -> list[tuple[float, FloatArray]]:
        """The samples taken before `before_s`, oldest first; later ones stay for the next take."""
        samples, self._samples = self._samples, []
        earlier = [s for s in samples if s[0] < before_s]
        later = [s for s in samples if s[0] >= before_s]
        if later:
            self._samples = later + self._samples
        return sorted(earlier, key=lambda s: s[0])

    def clear(self) -> None:
        self._samples = []
