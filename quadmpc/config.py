"""Typed configuration: dataclasses with the course's values as defaults, loaded from TOML.

Every section of the TOML file maps to one dataclass below; every key to one field. Unknown
sections or keys, wrong types and out-of-range values stop the start with a `ConfigError`
whose message names the field and its range (`mpc.horizon: must be in [1, 400], got 100000`).

Ranges. Every number that sizes memory or time (horizons, rates, iteration caps, timeouts) and
every physical quantity (weights, noise, tolerances, the vehicle) has a range, declared with
`bounded` on its field and checked by the section's `validate()` (`check_bounds`) before
anything is built from it: `config_from_dict` validates every section before it returns, so
no controller, plant or array sized by a value exists until the value passed. The ranges are
generous for real use (usually 10x or more the course's value) and keep memory and time
finite; each field's docstring says why its range ends where it does.
"""

from __future__ import annotations

import dataclasses
import math
import re
import tomllib
import types
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

from quadmpc.vehicle import ExternalLoads, VehicleParams

T = TypeVar("T")


class ConfigError(ValueError):
    """A configuration value is missing, of the wrong type, or out of range."""


CONTROLLER_NAME = re.compile(r"^[A-Za-z0-9_.-]+(:[A-Za-z_]\w*)?$")
"""The form of a controller's name: a registered name, or package.module:factory."""


# ---------------------------------------------------------------- ranges


@dataclass(frozen=True)
class Bounds:
    """The range of a number (of each element of a tuple of numbers)."""

    lo: float
    hi: float
    lo_open: bool = False
    hi_open: bool = False

    def __str__(self) -> str:
        return f"{'(' if self.lo_open else '['}{_number(self.lo)}, {_number(self.hi)}{')' if self.hi_open else ']'}"

    def below(self, value: float) -> bool:
        return value <= self.lo if self.lo_open else value < self.lo

    def above(self, value: float) -> bool:
        return value >= self.hi if self.hi_open else value > self.hi


BOUNDS = "bounds"
"""The key of a field's `Bounds` in its dataclass metadata."""


def bounded(default: T, lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False) -> T:
    """A dataclass field with a default and a range (closed unless said open), checked by
    `check_bounds`; on a tuple of numbers the range applies to every element."""
    return field(default=default, metadata={BOUNDS: Bounds(lo, hi, lo_open, hi_open)})


def field_bounds(cls: type) -> dict[str, Bounds]:
    """The ranges of a settings class's fields (those declared with `bounded`)."""
    return {f.name: f.metadata[BOUNDS] for f in dataclasses.fields(cls) if BOUNDS in f.metadata}


def check_bounds(settings: object) -> None:
    """Raise ValueError naming the first field of `settings` outside its range (`bounded`).

    Below the range: ``horizon: must be >= 1 (range [1, 400]), got 0``; above it:
    ``horizon: must be in [1, 400], got 100000``; not finite: ``... must be a finite number``."""
    for f in dataclasses.fields(settings):  # type: ignore[arg-type]
        bounds = f.metadata.get(BOUNDS)
        if bounds is None:
            continue
        value = getattr(settings, f.name)
        each = "every element " if isinstance(value, tuple) else ""
        for v in value if isinstance(value, tuple) else (value,):
            if isinstance(v, bool) or not isinstance(v, (int, float)):
                raise ValueError(f"{f.name}: {each}must be a number in {bounds}, got {value!r}")
            if not math.isfinite(v):
                raise ValueError(f"{f.name}: {each}must be a finite number in {bounds}, got {value!r}")
            if bounds.below(v):
                rule = f"{'>' if bounds.lo_open else '>='} {_number(bounds.lo)}"
                raise ValueError(f"{f.name}: {each}must be {rule} (range {bounds}), got {value!r}")
            if bounds.above(v):
                raise ValueError(f"{f.name}: {each}must be in {bounds}, got {value!r}")


def _number(x: float) -> str:
    """400, 0.035, 1e6, 1e-12: a range's ends as a person writes them."""
    if float(x).is_integer() and abs(x) < 2**63:
        digits = str(int(x))
        if len(digits) > 6 and digits.rstrip("0") == "1":
            return f"1e{len(digits) - 1}"
        return digits
    mantissa, _, exponent = f"{x:g}".partition("e")
    return mantissa + (f"e{int(exponent)}" if exponent else "")


MAX_HORIZON = 400
"""mpc.horizon and nmpc.horizon: 10x the course's 40 (see MpcSettings.horizon)."""
MAX_RATE_HZ = 10_000.0
"""The physics rates: 40x the course's 250 Hz (see PlantSettings.physics_rate_hz)."""
MAX_NMPC_RK4_STAGES = 4000
"""nmpc.horizon * nmpc.rk4_substeps: the RK4 steps of one prediction (100x the course's 40)."""


# ---------------------------------------------------------------- the sections


@dataclass(frozen=True)
class SensorNoise:
    """Gaussian noise the plant adds to what is measured (standard deviations, per state group).

    White by default (the course's); each group may also drift (a bias random walk) and be
    correlated in time (a first-order Gauss-Markov process), both off by default, so the course's
    flights are unchanged. The state filter ([estimator]) models the white part only.

    The upper ends are far beyond any real sensor (a MEMS gyro: ~1e-3 rad/s; GNSS: ~1 m); past
    them the measurement is mostly noise and the estimator's output meaningless."""

    seed: int = bounded(0, 0, 2**63 - 1)
    """Seed of the noise generator, so a noisy run can be repeated. [0, 2**63 - 1]: numpy refuses
    negative seeds; TOML integers end at 2**63 - 1."""
    rate_rad_s: float = bounded(0.0, 0.0, 10.0)
    """[0, 10] rad/s."""
    angle_rad: float = bounded(0.0, 0.0, 1.0)
    """[0, 1] rad: 1 rad of attitude noise is 30x the 0.035 rad tilt bound."""
    velocity_m_s: float = bounded(0.0, 0.0, 10.0)
    """[0, 10] m/s."""
    position_m: float = bounded(0.0, 0.0, 10.0)
    """[0, 10] m."""
    rate_bias_walk: float = bounded(0.0, 0.0, 10.0)
    """Random walk of a slowly drifting bias added to the body-rate measurements (rad/s per
    sqrt(s)): b += walk sqrt(dt) N(0, 1) between measurements, from b = 0. 0: no bias (the
    course's noise). A MEMS gyro's bias instability is ~1e-4 rad/s per sqrt(s). [0, 10]."""
    angle_bias_walk: float = bounded(0.0, 0.0, 1.0)
    """Bias random walk of the angle measurements (rad per sqrt(s)). [0, 1], as angle_rad."""
    velocity_bias_walk: float = bounded(0.0, 0.0, 10.0)
    """Bias random walk of the velocity measurements (m/s per sqrt(s)). [0, 10]."""
    position_bias_walk: float = bounded(0.0, 0.0, 10.0)
    """Bias random walk of the position measurements (m per sqrt(s)); GNSS drifts by ~0.1 m per
    minute. [0, 10]."""
    rate_correlation_s: float = bounded(0.0, 0.0, 3600.0)
    """Correlation time of the rate noise (s): first-order Gauss-Markov noise
    n_k = exp(-dt/tau) n_{k-1} + sigma sqrt(1 - exp(-2 dt/tau)) N(0, 1), stationary with the
    standard deviation rate_rad_s; 0: white (the course's). [0, 3600] s."""
    angle_correlation_s: float = bounded(0.0, 0.0, 3600.0)
    """Correlation time of the angle noise (s); 0: white. [0, 3600] s."""
    velocity_correlation_s: float = bounded(0.0, 0.0, 3600.0)
    """Correlation time of the velocity noise (s); 0: white. [0, 3600] s."""
    position_correlation_s: float = bounded(0.0, 0.0, 3600.0)
    """Correlation time of the position noise (s); GNSS errors wander over ~10 s to minutes; 0:
    white. [0, 3600] s."""

    def validate(self) -> None:
        check_bounds(self)


@dataclass(frozen=True)
class PlantSettings:
    """How the closed loop integrates the nonlinear plant."""

    integrator: Literal["rk45", "rk4"] = "rk45"
    """rk45: adaptive Dormand-Prince per control period (the course's ode45); rk4: fixed steps."""
    physics_rate_hz: float = bounded(250.0, 1.0, MAX_RATE_HZ)
    """RK4 step rate (the sitl always uses RK4 at this rate). [1, 1e4] Hz: an RK4 step costs about
    3 us, so 10 kHz (40x the course's 250 Hz) is ~35 ms of physics per simulated second and, with
    autopilot.sample_time_s <= 1 s, at most 1e4 steps per control period; 1e9 Hz was an hour a
    simulated second."""
    rtol: float = bounded(1e-3, 1e-10, 0.1)
    """RK45 relative tolerance (the course's ode45 default). [1e-10, 0.1]: RK45's step count grows
    as rtol^(-1/5), so 1e-10 takes ~25x the steps of 1e-3; below ~1e-13 float64 cannot meet it."""
    atol: float = bounded(1e-6, 1e-14, 1.0)
    """RK45 absolute tolerance (the course's ode45 default). [1e-14, 1]: as rtol, in the states'
    units (1e-14 m is far below float64's resolution of a position of metres)."""

    def validate(self) -> None:
        check_bounds(self)


@dataclass(frozen=True)
class MpcSettings:
    """The four subsystem MPCs (course-model.md, "The report's tuning")."""

    horizon: int = bounded(40, 1, MAX_HORIZON)
    """N. [1, 400]: the condensed QP is N x N per subsystem with ~4N constraint rows, built with
    dense N-step predictions; N = 400 (10x the course's 40) builds in ~6 s and ~0.5 GB, while
    N = 100000 asked numpy for 298 GiB."""
    q_x: tuple[float, ...] = bounded((1.0, 1.0, 10.0, 50.0), 0.0, 1e6)
    """State weights of the x subsystem (omega_y, beta, v_x, x). Each in [0, 1e6] (as every state
    weight here): with r >= 1e-6 the QP's Hessian keeps a condition number within float64's
    reach; 1e6 is 2e4x the course's largest weight, 50."""
    q_y: tuple[float, ...] = bounded((1.0, 1.0, 10.0, 50.0), 0.0, 1e6)
    """State weights of the y subsystem (omega_x, alpha, v_y, y). Each in [0, 1e6]."""
    q_z: tuple[float, ...] = bounded((1.0, 10.0), 0.0, 1e6)
    """State weights of the z subsystem (v_z, z). Each in [0, 1e6]."""
    q_yaw: tuple[float, ...] = bounded((1.0, 1.0), 0.0, 1e6)
    """State weights of the yaw subsystem (omega_z, gamma). Each in [0, 1e6]."""
    r: float = bounded(1.0, 0.0, 1e6, lo_open=True)
    """Input weight, the same on every subsystem. (0, 1e6]: > 0 keeps the QP strictly convex;
    at 1e6 (1e6x the course's 1) the inputs barely move."""
    tilt_max_rad: float = 0.035
    """|alpha|, |beta| bound that keeps the linearisation valid (about 2 degrees)."""
    tilt_margin_rad: float = 1.5e-3
    """The MPC plans |alpha|, |beta| <= tilt_max_rad - tilt_margin_rad, so that the nonlinear plant,
    which the linear subsystem models predict imperfectly, stays within tilt_max_rad. Measured
    without margin: the worst closed-loop tilt past the planned bound is 0.93e-3 rad (regulation,
    all four axes at once: a 1.2e-3 rad/s pitch-rate prediction error while the plan brakes at full
    input to stop at the bound), about the same for margins up to 1e-3; 1.5e-3 leaves 0.6e-3 rad."""
    tilt_estimate_sigmas: float = bounded(3.0, 0.0, 10.0)
    """k of the tilt bound's tightening for the estimation error. With the state filter on
    ([estimator] state_filter), the MPCs plan |alpha|, |beta| <= tilt_max_rad - tilt_margin_rad -
    k sigma, where sigma is the steady-state a-priori standard deviation of the x (beta) and y
    (alpha) subsystem filters' tilt estimate: the square root of the tilt's diagonal entry of the
    P- that solves the filter's Riccati equation (P- = A P+ A' + Q, P+ = (I - K C) P-). Why the
    prior: the plan bounds the tilt predicted from the estimate at steps 1..N, and the true tilt
    one period ahead differs from that prediction by the one-step prediction error, whose
    covariance is P- (the estimate's own error propagated, plus the model's Q). A Gaussian error
    exceeds k sigma with probability 0.13 % for k = 3; the plan rides the bound on few steps, so
    the true vehicle stays within tilt_max_rad. With the course's noise ([noise] rate 2e-3 rad/s,
    angle 2e-3 rad, velocity and position 2 cm) and the default process_std, sigma = 7.5e-4 rad:
    margin 2.26e-3 rad on top of tilt_margin_rad, a planned bound of 0.0312 rad. The P- is that
    of one sample a period: the filters also take the sitl's samples in between (ten a period at
    50 Hz), which makes the true error smaller, so the margin is an upper bound (the noisy "MPC"
    path tilts at most 0.0326 to 0.0339 rad over seeds 1 to 5). A QP the filter's
    correction made infeasible (the plan rode the bound braking at full input) is solved with
    its bounds beyond step 1 widened by up to this margin instead of the soft fallback (by the
    active-set solvers, qp_solver daqp or active-set; with osqp the soft QP runs). The
    state filter off (no noise): no tightening.
    [0, 10]: 10 sigma is already far in the tail."""
    input_x: tuple[float, float] = (-0.3, 0.3)
    input_y: tuple[float, float] = (-0.3, 0.3)
    input_z: tuple[float, float] = (-0.2, 0.3)
    input_yaw: tuple[float, float] = (-0.2, 0.2)
    soft_penalty: float = bounded(1e6, 1.0, 1e10)
    """Exact-penalty weight on state-constraint slack in the soft fallback QP. It must exceed the
    tilt rows' multipliers to keep them: from 10 m off (an infeasible start) 1e5 did not (the plan
    tilted to 0.0545 rad), 1e6 and 1e7 keep the planned bound. [1, 1e10]: above 1e10 the slack
    term leaves the tracking cost (weights ~1) fewer than 6 of float64's 16 digits."""
    terminal_set: bool = True
    """Constrain the last predicted state to the (scaled) maximal invariant set of the LQR loop."""
    eps_abs: float = bounded(1e-4, 1e-12, 1.0)
    """OSQP absolute tolerance before polishing (the polish makes the answer exact on its active set).
    [1e-12, 1]: OSQP cannot converge much below 1e-12 in float64 and would run to max_iter."""
    eps_rel: float = bounded(1e-4, 1e-12, 1.0)
    """OSQP relative tolerance before polishing. [1e-12, 1], as eps_abs."""
    refine_eps: float = bounded(1e-7, 1e-12, 1e-2)
    """Tolerance a solve continues to when OSQP's polish fails. [1e-12, 1e-2], as eps_abs."""
    check_termination: int = bounded(5, 1, 10_000)
    """OSQP checks convergence every this many iterations (its default 25 wastes iterations here).
    [1, 1e4]: a check interval past max_iter's range would never check."""
    polishing: bool = True
    """OSQP polishing on the detected active set."""
    explicit_shortcut: bool = True
    """Skip OSQP when the LQR plan satisfies every constraint: it is then the QP's exact optimum."""
    max_iter: int = bounded(4000, 1, 100_000)
    """OSQP iteration cap per solve. [1, 1e5]: 25x the default; it bounds the time of a solve that
    does not converge (~1e5 sparse back-solves, seconds at N = 400)."""
    qp_solver: Literal["active-set", "daqp", "osqp"] = "daqp"
    """The nominal QP's solver: daqp (DAQP's dual active-set method, warm-started from the shifted
    working set, exact on its active set, the active_set_* settings its tolerance and iteration
    limit, OSQP only if it fails; p99 per path QP 5x below the hand-written method's, `quadmpc
    bench lmpc`), active-set (the same method hand-written in autopilot/dual_active_set.py) or
    osqp (OSQP every time)."""
    active_set_tolerance: float = bounded(1e-9, 0.0, 1e-3, lo_open=True, hi_open=True)
    """Bound violation (as a distance in the QP's variables) the active-set solution may have.
    (0, 1e-3): a looser tolerance than 1e-3 rad is a violation of the tilt bound itself."""
    active_set_max_iter: int = bounded(400, 1, 10_000)
    """Working-set changes per solve before the active-set method gives up and OSQP runs. [1, 1e4]:
    each change is an O(N^2) update, so 1e4 at N = 400 stays within seconds (25x the default)."""
    active_set_feasibility_tol: float = bounded(1e-6, 0.0, 1e-3, hi_open=True)
    """A QP the active-set method proves infeasible is solved again with the tilt bounds beyond
    step 1 and the terminal rows widened by this (rad on tilt rows), as OSQP accepts a violation
    of eps_abs (through MAVLink a plan riding the bound leaves the next QP infeasible by ~1e-9 rad);
    infeasible again, the soft QP runs. 0: off. [0, 1e-3): as active_set_tolerance."""

    def validate(self) -> None:
        check_bounds(self)
        for name, n in (("q_x", 4), ("q_y", 4), ("q_z", 2), ("q_yaw", 2)):
            q = getattr(self, name)
            _require(len(q) == n and all(w >= 0 for w in q), name, f"must be {n} weights >= 0", q)
        _require(0 < self.tilt_max_rad < math.pi / 2, "tilt_max_rad", "must be in (0, pi/2)", self.tilt_max_rad)
        _require(
            0 <= self.tilt_margin_rad < self.tilt_max_rad,
            "tilt_margin_rad",
            "must be >= 0 and below tilt_max_rad",
            self.tilt_margin_rad,
        )
        for name in ("input_x", "input_y", "input_z", "input_yaw"):
            lo, hi = getattr(self, name)
            _require(lo < 0 < hi, name, "must be (min < 0, max > 0)", (lo, hi))
        _require(self.qp_solver in ("active-set", "daqp", "osqp"), "qp_solver", "unknown QP solver", self.qp_solver)


@dataclass(frozen=True)
class EstimatorSettings:
    """The disturbance estimator of the offset-free controller.

    The Kalman variances are each in [1e-12, 1e4] (units squared): 16 decades around the course's
    values (1e-6 to 1e-2) that float64's covariance updates resolve; beyond them the gain is 0 or 1
    to machine precision and the filter ignores the model or the measurement."""

    kind: Literal["kalman", "luenberger"] = "kalman"
    """kalman: filterpy Kalman filter; luenberger: the report's pole-placement observer."""
    disturbance_on: tuple[str, ...] = ("z",)
    """Subsystems that carry a constant input disturbance d in their model (any of x, y, z, yaw)."""
    process_noise_state: float = bounded(1e-6, 1e-12, 1e4)
    """Kalman Q on the subsystem states (per step, in the states' units squared). [1e-12, 1e4]."""
    process_noise_disturbance: float = bounded(1e-4, 1e-12, 1e4)
    """Kalman Q on d (per step): larger tracks a changing disturbance faster. [1e-12, 1e4]."""
    measurement_noise: float = bounded(1e-6, 1e-12, 1e4)
    """Kalman R on each measured state (units squared). [1e-12, 1e4]."""
    initial_disturbance_variance: float = bounded(1e-2, 1e-12, 1e4)
    """Kalman prior variance of d (d starts at 0; the course's bias is -0.1). [1e-12, 1e4]."""
    state_filter: Literal["auto", "on", "off"] = "auto"
    """The state filter every controller acts through (autopilot/control/estimator.py): a Kalman
    filter over all of each subsystem's states on the linear MPCs' and the PID's hover model (with
    d where the offset-free controller has one), an extended Kalman filter on the NMPC's own model.
    auto: on when any of measurement_std (by default [noise]'s) is > 0, else bypassed, so a
    noise-free flight is the same to the bit as without a filter; on: always (a zero variance
    then makes the filter return that measurement); off: the controllers act on the measurement
    (offset-free through its disturbance estimator with the scalar tuning above)."""
    measurement_std: tuple[float, float, float, float] | None = None
    """The state filter's R = diag(std^2): the measurement noise of body rates (rad/s), angles
    (rad), velocities (m/s) and positions (m). Unset: [noise]'s rate_rad_s, angle_rad,
    velocity_m_s, position_m, so the filter matches the sitl's white noise. Each in [0, 10], as
    [noise]. With the state filter on it replaces measurement_noise in every subsystem filter."""
    process_std: tuple[float, float, float, float] = bounded((3e-4, 3e-5, 3e-5, 3e-6), 1e-9, 10.0)
    """The state filter's Q = diag(std^2): the model's one-step error over a control period on the
    rates (rad/s), angles (rad), velocities (m/s), positions (m). Measured on the clean flights
    (truth vs the subsystem model one period ahead with the applied input, the z axis's thrust
    lost to tilt added as the filter does): on the "MPC" path the lateral chains predict within
    3e-5 m/s and 3e-6 m; in regulation (yaw turning the lateral axes, which the subsystems leave
    out) 4e-4 rad/s, 4e-5 rad, 6.5e-3 m/s, 6.5e-4 m. The default is the path's (the filter
    trusts the model: with the course's noise the position estimate is 2-3x better than the
    measurement) and still flies regulation within 1 % of its clean RMS. Larger follows the
    measurement more (less filtering), smaller trusts the model more (lag where it is wrong).
    Each in [1e-9, 10]: > 0 keeps the filter's Riccati equation well posed. With the state
    filter on it replaces process_noise_state."""
    filter_disturbance_on: tuple[str, ...] = ("x", "y", "z", "yaw")
    """Subsystems whose state filter carries a constant disturbance d (as the offset-free model:
    lateral_disturbance on x and y, an input disturbance on z and yaw), whichever the controller.
    A filter whose model leaves out a constant rotor bias or wind drifts with it (the lmpc under
    the course's -0.1 bias and trusting its model: metres off in z); with d its estimate stays
    unbiased. Only the offset-free controller plans with d, on disturbance_on. The NMPC's filter
    carries a common rotor bias whenever z is listed."""
    disturbance_process_std: float = bounded(1e-5, 1e-9, 10.0)
    """The state filter's Q on each d (std per control period, in d's units: 1e-5 is a rotor
    bias that may wander by 1e-5 per period, and a filter that follows a step in d over about
    two minutes). With the state filter on it replaces process_noise_disturbance: tuned for
    noise-free measurements, that one (1e-2 a period) passes the measurement noise into d and
    z. Between samples it is scaled to their interval (a random walk). Measured with the course's
    noise on the "MPC" path (seed 3, every sensor sample filtered): lmpc z RMS 0.0145 at 1e-3,
    0.0144 at 1e-4, 0.0142 at 1e-5 and 1e-6 (clean 0.0137; 0.0140 without d, which a rotor bias
    then drives metres off). Below 1e-5 the z estimate still improves (2.2 mm RMS at 1e-5, 1.8
    at 1e-6) but the flight does not, on average over seeds: what d costs is its prior (the
    bias is unknown), not its walk. [1e-9, 10]."""
    lateral_disturbance: Literal["force", "input"] = "force"
    """How x and y model d. force: a constant acceleration on v_x / v_y (m/s^2; wind), which
    makes a wind force offset-free; input: B_d = B, like z and yaw (a moment, in input units)."""
    unmeasured: tuple[str, ...] = ()
    """Subsystem states the estimator does not use (state names such as "v_z"); a choice that
    makes an augmented model undetectable is refused at start."""
    observer_poles: tuple[float, ...] = (0.0, 0.05, 0.1)
    """Luenberger poles of the augmented z model (the report's choice)."""
    observer_poles_lateral: tuple[float, ...] = (0.0, 0.05, 0.1, 0.15, 0.2)
    """Luenberger poles of the augmented x and y models (5 states)."""
    observer_poles_yaw: tuple[float, ...] = (0.0, 0.05, 0.1)
    """Luenberger poles of the augmented yaw model."""

    def validate(self) -> None:
        check_bounds(self)
        _require(self.kind in ("kalman", "luenberger"), "kind", "must be kalman or luenberger", self.kind)
        for name in self.disturbance_on:
            _require(name in ("x", "y", "z", "yaw"), "disturbance_on", "must list x, y, z or yaw", self.disturbance_on)
        for name in self.filter_disturbance_on:
            _require(
                name in ("x", "y", "z", "yaw"),
                "filter_disturbance_on",
                "must list x, y, z or yaw",
                self.filter_disturbance_on,
            )
        _require(
            self.lateral_disturbance in ("force", "input"),
            "lateral_disturbance",
            "must be force or input",
            self.lateral_disturbance,
        )
        from quadmpc.linearisation import SUBSYSTEM_SPECS

        names = {n for spec in SUBSYSTEM_SPECS.values() for n in spec.state_names}
        for name in self.unmeasured:
            _require(
                name in names, "unmeasured", f"must name subsystem states ({', '.join(sorted(names))})", self.unmeasured
            )
        _require(
            self.state_filter in ("auto", "on", "off"), "state_filter", "must be auto, on or off", self.state_filter
        )
        if self.measurement_std is not None:
            _require(
                len(self.measurement_std) == 4 and all(0.0 <= v <= 10.0 for v in self.measurement_std),
                "measurement_std",
                "must be 4 standard deviations in [0, 10] (rate, angle, velocity, position)",
                self.measurement_std,
            )
        for field_name, count in (("observer_poles", 3), ("observer_poles_lateral", 5), ("observer_poles_yaw", 3)):
            poles = getattr(self, field_name)
            _require(
                len(poles) == count and all(abs(p) < 1 for p in poles),
                field_name,
                f"must be {count} poles inside the unit circle",
                poles,
            )


@dataclass(frozen=True)
class NmpcSettings:
    """The nonlinear MPC over the full model (the report's section 6)."""

    horizon: int = bounded(40, 1, MAX_HORIZON)
    """N. [1, 400]: the SQP's sparse QP has 16 N variables and N dynamics Jacobian blocks; N = 400
    (10x the course's 40) builds in ~3 s and ~0.4 GB and takes ~130 ms a step."""
    q_position: tuple[float, float, float] = bounded((2.0, 2.0, 30.0), 0.0, 1e6)
    """Each in [0, 1e6], as the linear MPC's state weights (the QP's conditioning)."""
    q_yaw: float = bounded(1.0, 0.0, 1e6)
    """[0, 1e6]."""
    r: float = bounded(4.0, 0.0, 1e6, lo_open=True)
    """(0, 1e6]: > 0 keeps the QP strictly convex in the inputs."""
    input_penalty: Literal["deviation", "total-thrust"] = "deviation"
    """deviation: r |u - u_s|^2; total-thrust: the authors' r (u1+u2+u3+u4)^2 (pulls thrust low at the
    end of the horizon; leaves the moments unpenalised, which makes the QP ill-conditioned for OSQP)."""
    terminal_weight: float = bounded(1.0, 0.0, 1e4)
    """The state cost on the last node x_N, as a multiple of the stage weights (0 = the authors' sum over
    i = 0..N-1, where x_0 is given; 1 = a plain sum over x_1..x_N). [0, 1e4]: the QP's conditioning."""
    sqp_iterations: int = bounded(1, 1, 50)
    """SQP iterations per control step (1 = real-time iteration). [1, 50]: each is a QP solve and a
    linearisation (2-15 ms at N = 40), so 50 stays well within seconds a step."""
    max_sqp_iterations: int = bounded(1, 1, 50)
    """Up to this many iterations while the input step |du|_inf exceeds sqp_step_tolerance (1 = a pure
    real-time iteration; more converge transients within the step at a higher p99). [1, 50]."""
    sqp_step_tolerance: float = bounded(0.02, 0.0, 10.0)
    """|du|_inf (rotor command units) below which an iteration counts as converged. [0, 10]: the
    commands span 1.5."""
    cold_start_iterations: int = bounded(30, 1, 500)
    """Iterations allowed on the first step (no previous solution to shift). [1, 500]: the first
    step's time (500 iterations at N = 40: seconds)."""
    cold_start_step_iterations: int = bounded(2, 1, 500)
    """Of those, at most this many in one control step when the cold start runs on the exact
    Hessian (see exact_hessian_tilt_rad): one that has not converged by then flies its iterate
    (as every real-time iteration does) and goes on in the next steps from it, shifted. (A cold
    start on Gauss-Newton, 2 ms an iteration, converges within its first step: flying its early
    iterates overshoots a step with the authors' input penalty.) Bounds a step's time: the recovery from upside down
    takes 10-15 iterations of 5-15 ms; spread 2 a step, it falls and settles as when converged in
    its first step (112.8 m against 112.7 m, at the origin from 22.8 s against 23.0 s). [1, 500];
    cold_start_iterations (or more) converges within the first step."""
    cold_start_turn_s: float = bounded(4.0, 0.0, 600.0, lo_open=True)
    """The cold-start guess turns roll and pitch to upright (nearest 2 pi multiple) over this time.
    (0, 600] s."""
    hessian: Literal["auto", "gauss-newton", "exact"] = "auto"
    """gauss-newton: the cost Hessian (P constant); exact: plus the dynamics' curvature weighted by the
    QP multipliers, convexified per stage (P updated; about 2-4 ms more per iteration); auto: exact on
    a cold start from beyond exact_hessian_tilt_rad and after an iteration whose input step exceeded
    exact_hessian_step, else Gauss-Newton."""
    exact_hessian_tilt_rad: float = bounded(0.5, 0.0, math.pi)
    """A cold start from a tilt (from upright, in radians) of this or more begins from the righting
    trajectory and (auto) uses the exact Hessian throughout; one from nearer upright begins from
    the hover linearisation flown by its LQR law and runs Gauss-Newton, which converges there in
    a few iterations at a third of the cost. [0, pi]: 0 = every cold start as from upside down."""
    exact_hessian_step: float = bounded(0.3, 0.0, 10.0)
    """auto: |du|_inf (rotor command units) above which the next iteration uses the exact Hessian.
    [0, 10]: the commands span 1.5."""
    rk4_substeps: int = bounded(1, 1, 50)
    """RK4 steps per Ts in the prediction model (1 = the report's RK4 over Ts). [1, 50], and
    horizon * rk4_substeps <= 4000: the prediction and its Jacobians cost one RK4 step each per
    iteration (100x the course's 40)."""
    regularisation: float = bounded(1e-4, 0.0, 1e3, lo_open=True)
    """Levenberg-Marquardt weight on |dz|^2 added to the Gauss-Newton Hessian (keeps P positive definite).
    (0, 1e3]: above, it dwarfs the cost and the iterates stop moving."""
    trust_region_rad: float = bounded(0.5, 0.0, 3.2, lo_open=True)
    """Largest roll or pitch change of the trajectory in one SQP step (a box trust region). (0, 3.2]
    rad: half a turn is no region at all."""
    offset_free: bool = False
    """Estimate a common rotor bias with the z subsystem's filter of [estimator] and predict with it
    (u + d applied), so a bias such as the course's -0.1 leaves no offset in z."""
    bias_tilt_limit_rad: float = 0.5
    """offset_free: the bias filter (a linear model at hover) runs only while roll and pitch are within this."""
    max_bias: float = 0.5
    """offset_free: the bias estimate is clipped to +-max_bias (rotor command units)."""
    yaw_wrap: Literal["nearest", "none"] = "nearest"
    """nearest: aim at the copy of the yaw reference (mod 2 pi) nearest the measured yaw; none: as given."""
    divergence_bound: float = bounded(1e4, 1.0, 1e12)
    """An iterate with any predicted state beyond this (SI units) counts as diverged. [1, 1e12]:
    its squares stay finite in the cost."""
    divergence_growth: float = bounded(10.0, 1.0, 1e6, lo_open=True)
    """Within one control step, an input step growing by this factor counts as diverging. (1, 1e6]."""
    max_shifted_steps: int = bounded(10, 0, 1000)
    """Consecutive failed steps flown on the previous solution shifted before the hover thrust.
    [0, 1000]: a plan shifted further than its horizon holds its last input."""
    eps_abs: float = bounded(1e-4, 1e-12, 1.0)
    """OSQP absolute tolerance. [1e-12, 1]: OSQP cannot converge much below 1e-12 in float64."""
    eps_rel: float = bounded(1e-4, 1e-12, 1.0)
    """OSQP relative tolerance. [1e-12, 1]."""
    max_iter: int = bounded(2000, 1, 100_000)
    """OSQP iteration cap per QP. [1, 1e5]: it bounds the time of a QP that does not converge."""
    check_termination: int = bounded(10, 0, 10_000)
    """OSQP checks convergence every this many iterations (0: only at max_iter). [0, 1e4]."""
    qp_solver: Literal["daqp", "osqp"] = "daqp"
    """daqp: each SQP iteration's QP condensed onto the input steps (160 variables at N = 40) and
    solved exactly by DAQP's dual active-set method, warm-started from the shifted working set,
    with OSQP on the sparse QP as the fallback when DAQP fails; osqp: the sparse multiple-shooting
    QP on OSQP alone (eps_abs, eps_rel, max_iter, check_termination apply to it)."""
    max_inexact_primal_residual: float = bounded(1e-2, 0.0, 1e3)
    """A QP stopped at max_iter is still used as an SQP step when its primal residual is below this.
    [0, 1e3]."""

    def validate(self) -> None:
        check_bounds(self)
        _require(
            self.input_penalty in ("deviation", "total-thrust"),
            "input_penalty",
            "must be deviation or total-thrust",
            self.input_penalty,
        )
        _require(
            self.hessian in ("auto", "gauss-newton", "exact"),
            "hessian",
            "must be auto, gauss-newton or exact",
            self.hessian,
        )
        _require(
            0 < self.bias_tilt_limit_rad < math.pi / 2,
            "bias_tilt_limit_rad",
            "must be in (0, pi/2)",
            self.bias_tilt_limit_rad,
        )
        _require(0 < self.max_bias < 1.5, "max_bias", "must be in (0, 1.5)", self.max_bias)
        _require(self.yaw_wrap in ("nearest", "none"), "yaw_wrap", "must be nearest or none", self.yaw_wrap)
        _require(self.qp_solver in ("daqp", "osqp"), "qp_solver", "must be daqp or osqp", self.qp_solver)
        _require(
            self.horizon * self.rk4_substeps <= MAX_NMPC_RK4_STAGES,
            "rk4_substeps",
            f"horizon * rk4_substeps must be <= {MAX_NMPC_RK4_STAGES} (RK4 steps of one prediction; "
            f"horizon is {self.horizon})",
            self.rk4_substeps,
        )


@dataclass(frozen=True)
class AutopilotSettings:
    """The flight software around the controllers."""

    controller: str = "offset-free"
    """A registered controller (lmpc, offset-free, nmpc, pid, or an installed plug-in's name) or a
    `package.module:factory` path. The registry (autopilot.control.registry) checks that it exists
    when the controller is built at start."""
    sample_time_s: float = bounded(0.2, 1e-3, 1.0)
    """Ts, the control period (the course's 0.2 s). [1 ms, 1 s]: every period solves the QPs, so
    1 kHz is the fastest MPC loop there is (a simulated second is then 1000 solves); above 1 s the
    controllers' models, discretised over Ts, no longer describe the vehicle in between."""
    step_budget: float = bounded(0.25, 0.01, 0.9)
    """The controller's budget per step in real time, as a fraction of Ts (0.25: 50 ms at the
    course's 0.2 s). A step still solving at its budget is not waited for: the autopilot answers
    with the previous plan shifted (or hover thrust) and reports a deadline miss, so an answer
    never leaves late because of the solver. At most 0.9: the answer also needs its way back.
    In lockstep the simulator waits for every step, so no budget applies there (and a flight is
    the same on any machine)."""
    feedback_law: bool = True
    """Real time: answer a control instant from the feedback law the controller prepared after
    its previous step (the real-time iteration's feedback phase: the predicted state's command
    and its gain, a 4 x 12 product when the state arrives), then run the full step after the
    answer has left, for the controller's history and as the answer's check (`quadmpc bench
    link` compares both ways). Only controllers that offer a law (the linear MPCs) and states
    near the prediction use it; otherwise the step answers as before. Lockstep never does."""
    answer_grace_s: float = bounded(0.001, 0.0, 0.01)
    """Real time: after a control instant's answer has left, the autopilot waits this long before
    the work that follows it (the step after a feedback law's answer, the record, telemetry, the
    next law). On a machine where the simulator shares the autopilot's CPU or core (a 2-vCPU VM's
    hyperthreads; the kernel also wakes the receiver on the sender's CPU), work right after the
    send slows the simulator reading the answer: `quadmpc bench link` measured the control
    instants' p99 at 2.3-2.6 ms with 1 ms against 5.4-6.6 ms with none in the same runs. The
    next state is a state period away (20 ms at 50 Hz), so nothing waits for it. [0, 10 ms]; 0:
    no wait. Lockstep never waits (the simulator is waiting for the autopilot there)."""
    realtime_priority: int = bounded(0, 0, 99)
    """Real time: the control loop's thread runs SCHED_FIFO at this priority where the OS allows it
    (Linux with CAP_SYS_NICE; elsewhere the autopilot says so once and runs as any process); 0: off,
    the default. As PX4 schedules its control loops on Linux (10 is a good value): on a machine
    shared with other work a state otherwise waits for a time slice (`quadmpc bench link` flies
    both: p99 of the answer latency 3-5 ms instead of under 1 ms on held-command states). Off by
    default because a simulation shares its machine with its user's other work: the loop sleeps
    in select between states, but a step past its budget (an NMPC's cold start, a plug-in's slow
    solve) goes on solving at that priority and holds a core from every ordinary process until it
    returns. Lockstep runs flat out and never takes it. [0, 99], Linux's range."""

    def validate(self) -> None:
        check_bounds(self)
        _require(
            bool(CONTROLLER_NAME.match(self.controller)),
            "controller",
            "must be a controller name or package.module:factory",
            self.controller,
        )


@dataclass(frozen=True)
class SitlSettings:
    """The simulator process."""

    physics_rate_hz: float = bounded(250.0, 1.0, MAX_RATE_HZ)
    """RK4 physics rate. [1, 1e4] Hz, as plant.physics_rate_hz (~35 ms of physics per simulated
    second at the top), and at least state_rate_hz (one physics step per state at the least)."""
    state_rate_hz: float = bounded(50.0, 1.0, 1000.0)
    """HIL_STATE rate (simulated time). [1, 1000] Hz: every state is a MAVLink message, an autopilot
    answer and a logged telemetry sample; 1 kHz is 20x the course's 50 Hz. It is also the sensor
    rate: with noise the state filter takes every sample (`quadmpc simulate` then measures the
    plant at this rate, round(Ts x rate) samples a period)."""
    esc_timeout_s: float = bounded(0.5, 1e-3, 60.0)
    """With no valid actuator message for this long (simulated time in realtime, wall time in
    lockstep), the motors stop. [1 ms, 60 s]: a vehicle without commands for a minute has crashed."""
    resend_timeout_s: float = bounded(0.05, 1e-3, 10.0)
    """Lockstep: re-send the state when no answer came within this wall time. [1 ms, 10 s]."""
    autopilot_wait_s: float = bounded(30.0, 0.1, 3600.0)
    """Lockstep: give up with an error when no autopilot answered within this wall time.
    [0.1 s, 1 h]: a run waits at most an hour for a missing autopilot."""
    ground_station_wait_s: float = bounded(0.0, 0.0, 3600.0)
    """Before the flight, wait up to this wall time for a subscriber to every vehicle's truth (a
    ground station logging), then fly anyway, saying so; 0: do not wait (the default). A lockstep
    flight is over in a fraction of a second, so a log that joins after it starts loses its start:
    docker-compose starts its services and router in any order and sets this. [0, 1 h]."""
    cpu_wakeup_latency_us: int = bounded(0, -1, 100000)
    """Real time: while the sitl runs, the kernel is asked (Linux's PM QoS, /dev/cpu_dma_latency;
    root only) to keep every CPU out of idle states slower to wake from than this; -1: ask
    nothing. Each state wakes a sleeping autopilot, and on a virtual machine's deep idle a quiet
    machine answered worse than a loaded one: control instants p99 4-6 ms, no fleet of even one
    vehicle with its state -> actuator p99 under 5 ms; at 0, ten (`quadmpc bench fleet`).
    cyclictest asks the same by default. Machine-wide and costs power, so it is held only for a
    real-time flight and withdrawn when the sitl exits; lockstep never asks. [-1, 100000]."""
    realtime_priority: int = bounded(0, 0, 99)
    """Real time: the simulator's loop runs SCHED_FIFO at this priority where the OS allows it
    (as autopilot.realtime_priority; 0: off, the default), so its clock and its account of the autopilot's
    deadlines are not the victims of other work's time slices. Lockstep never takes it. [0, 99]."""

    def validate(self) -> None:
        check_bounds(self)
        _require(
            self.state_rate_hz <= self.physics_rate_hz,
            "state_rate_hz",
            "must not exceed physics_rate_hz",
            self.state_rate_hz,
        )


@dataclass(frozen=True)
class LinkSettings:
    """MAVLink endpoints (all loopback by default) and the home position."""

    system_id: int = 1
    sim_host: str = "127.0.0.1"
    sim_port: int = 4560
    gcs_host: str = "127.0.0.1"
    gcs_port: int = 14550
    api_host: str = "127.0.0.1"
    api_port: int = 14540
    home: tuple[float, float, float] = (46.5191, 6.5668, 400.0)
    """Latitude (deg), longitude (deg), altitude AMSL (m) of the course frame's origin."""

    def validate(self) -> None:
        _require(1 <= self.system_id <= 255, "system_id", "must be in 1..255", self.system_id)
        for name in ("sim_port", "gcs_port", "api_port"):
            _require(0 <= getattr(self, name) <= 65535, name, "must be a UDP port", getattr(self, name))
        lat, lon, _alt = self.home
        _require(-90 < lat < 90 and -180 <= lon <= 180, "home", "must be a valid lat, lon, alt", self.home)


@dataclass(frozen=True)
class ZenohSettings:
    """Telemetry transport. Defaults never leave loopback: explicit endpoints, no multicast scouting."""

    mode: Literal["peer", "client"] = "peer"
    connect: tuple[str, ...] = ()
    listen: tuple[str, ...] = ()

    def validate(self) -> None:
        _require(self.mode in ("peer", "client"), "mode", "must be peer or client", self.mode)


FailsafeAction = Literal["hold", "land", "return"]
FAILSAFE_ACTIONS: tuple[FailsafeAction, ...] = ("hold", "land", "return")


@dataclass(frozen=True)
class GcsSettings:
    """[gcs]: what the ground-control and API links do, and what the vehicle does when they fail.

    The timeouts end at an hour (a link silent that long is lost by any standard) and start where
    the loop can still tell silence from a message in transit; speeds and distances are those a
    multirotor flies (PX4's own parameter ranges are narrower)."""

    gcs_loss_action: FailsafeAction = "hold"
    """What the vehicle does, armed and in the air, when the GCS heartbeat stops (PX4 NAV_DLL_ACT)."""
    gcs_loss_timeout_s: float = bounded(5.0, 0.1, 3600.0)
    """Wall time without any GCS heartbeat, after one was heard, that counts as loss (PX4 COM_DL_LOSS_T).
    [0.1 s, 1 h]."""
    offboard_loss_timeout_s: float = bounded(1.0, 0.01, 3600.0)
    """Time without a SET_POSITION_TARGET_LOCAL_NED in offboard after which the vehicle holds (COM_OF_LOSS_T).
    [10 ms, 1 h]."""
    sim_loss_timeout_s: float = bounded(1.0, 0.01, 3600.0)
    """Wall time without a simulator state message that is reported as simulator link loss. [10 ms, 1 h]."""
    takeoff_alt_m: float = bounded(2.5, 0.5, 100.0)
    """Takeoff altitude above home when the command gives none (PX4 MIS_TAKEOFF_ALT). [0.5, 100] m."""
    return_alt_m: float = bounded(2.5, 0.5, 100.0)
    """Return to launch climbs to at least this altitude above home before flying home. [0.5, 100] m."""
    horizontal_speed_m_s: float = bounded(1.0, 0.0, 50.0, lo_open=True)
    """Speed at which position references move toward a goto, mission or return target. (0, 50] m/s."""
    climb_speed_m_s: float = bounded(1.0, 0.0, 20.0, lo_open=True)
    """(0, 20] m/s."""
    descent_speed_m_s: float = bounded(0.7, 0.0, 20.0, lo_open=True)
    """(0, 20] m/s."""
    acceptance_radius_m: float = bounded(0.3, 0.0, 100.0, lo_open=True)
    """A goto or mission waypoint is reached within this distance (3-D). (0, 100] m."""
    landed_alt_m: float = bounded(0.1, 0.0, 10.0, lo_open=True)
    """Height above home below which, slow, the vehicle counts as on the ground. (0, 10] m."""
    landed_speed_m_s: float = bounded(0.2, 0.0, 10.0, lo_open=True)
    """(0, 10] m/s."""
    touchdown_time_s: float = bounded(1.0, 0.0, 600.0, lo_open=True)
    """Landing ends (disarm) after this long on the ground. (0, 600] s."""
    heartbeat_rate_hz: float = bounded(1.0, 0.1, 50.0)
    """[0.1, 50] Hz: a HEARTBEAT goes to every link at this rate (50x PX4's 1 Hz at the top)."""
    signing_key_file: str = ""
    """A file holding the 32-byte MAVLink 2 signing key (64 hex digits, or raw bytes); empty: none."""
    signing_key_env: str = "QUADMPC_MAVLINK_KEY"
    """An environment variable holding the key as 64 hex digits (used when no file is set)."""
    preload_mpc_path: bool = True
    """Start with the course's "MPC" letters stored as the vehicle's mission."""

    def validate(self) -> None:
        check_bounds(self)
        _require(
            self.gcs_loss_action in FAILSAFE_ACTIONS,
            "gcs_loss_action",
            "must be hold, land or return",
            self.gcs_loss_action,
        )


@dataclass(frozen=True)
class Config:
    """The whole configuration; each attribute is one TOML table."""

    vehicle: VehicleParams = field(default_factory=VehicleParams)
    disturbance: ExternalLoads = field(default_factory=ExternalLoads)
    noise: SensorNoise = field(default_factory=SensorNoise)
    plant: PlantSettings = field(default_factory=PlantSettings)
    mpc: MpcSettings = field(default_factory=MpcSettings)
    estimator: EstimatorSettings = field(default_factory=EstimatorSettings)
    nmpc: NmpcSettings = field(default_factory=NmpcSettings)
    autopilot: AutopilotSettings = field(default_factory=AutopilotSettings)
    sitl: SitlSettings = field(default_factory=SitlSettings)
    link: LinkSettings = field(default_factory=LinkSettings)
    zenoh: ZenohSettings = field(default_factory=ZenohSettings)
    gcs: GcsSettings = field(default_factory=GcsSettings)
    controllers: dict[str, dict[str, Any]] = field(default_factory=dict)
    """`[controllers.NAME]` tables: the settings of controllers that bring their own settings
    class (the PID baseline, plug-ins), kept as parsed here and validated by that class with
    `build_section` when the controller is built."""

    def controller_settings(self, cls: type[T], name: str) -> T:
        """The `[controllers.NAME]` table as `cls` (a dataclass), type-checked and validated."""
        return build_section(cls, dict(self.controllers.get(name, {})), f"controllers.{name}")

    def replace(self, section: str, **changes: Any) -> Config:
        """A copy with fields of one section changed, validated like a loaded file."""
        current = getattr(self, section)
        merged = {f.name: getattr(current, f.name) for f in dataclasses.fields(current)}
        merged.update(changes)
        return dataclasses.replace(self, **{section: build_section(type(current), merged, section)})


def _require(ok: bool, name: str, rule: str, value: object) -> None:
    if not ok:
        raise ValueError(f"{name}: {rule}, got {value!r}")


def _coerce(value: Any, hint: Any, where: str) -> Any:
    """Check `value` against a field's type hint, converting only what TOML cannot express."""
    origin = typing.get_origin(hint)
    if hint is float:
        if isinstance(value, bool) or not isinstance(value, (int, float)):
            raise ConfigError(f"{where}: must be a number, got {value!r}")
        if not math.isfinite(value):
            raise ConfigError(f"{where}: must be finite, got {value!r}")
        return float(value)
    if hint is int:
        if isinstance(value, bool) or not isinstance(value, int):
            raise ConfigError(f"{where}: must be an integer, got {value!r}")
        return value
    if hint is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{where}: must be true or false, got {value!r}")
        return value
    if hint is str:
        if not isinstance(value, str):
            raise ConfigError(f"{where}: must be a string, got {value!r}")
        return value
    if origin is Literal:
        allowed = typing.get_args(hint)
        if value not in allowed:
            raise ConfigError(f"{where}: must be one of {', '.join(map(str, allowed))}, got {value!r}")
        return value
    if origin is tuple:
        args = typing.get_args(hint)
        if not isinstance(value, (list, tuple)):
            raise ConfigError(f"{where}: must be a list, got {value!r}")
        if len(args) == 2 and args[1] is Ellipsis:
            return tuple(_coerce(v, args[0], f"{where}[{i}]") for i, v in enumerate(value))
        if len(value) != len(args):
            raise ConfigError(f"{where}: must have {len(args)} elements, got {value!r}")
        return tuple(_coerce(v, a, f"{where}[{i}]") for i, (v, a) in enumerate(zip(value, args)))
    if origin in (typing.Union, types.UnionType):
        members = [a for a in typing.get_args(hint) if a is not type(None)]
        if value is None:
            return None
        return _coerce(value, members[0], where)
    raise ConfigError(f"{where}: unsupported field type {hint!r}")


def build_section(cls: type, table: dict[str, Any], section: str) -> Any:
    """One section dataclass from a TOML table, type-checked and validated."""
    if not isinstance(table, dict):
        raise ConfigError(f"{section}: must be a table")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    for key in table:
        if key not in names:
            raise ConfigError(f"{section}.{key}: unknown setting (known: {', '.join(sorted(names))})")
    values = {key: _coerce(value, hints[key], f"{section}.{key}") for key, value in table.items()}
    obj = cls(**values)
    validate = getattr(obj, "validate", None)
    if validate is not None:
        try:
            validate()
        except ValueError as exc:
            raise ConfigError(f"{section}.{exc}") from None
    return obj


def config_from_dict(data: dict[str, Any]) -> Config:
    """A Config from parsed TOML; absent sections and keys take the course defaults."""
    sections = {f.name: f for f in dataclasses.fields(Config)}
    for key in data:
        if key not in sections:
            raise ConfigError(f"{key}: unknown section (known: {', '.join(sections)})")
    hints = typing.get_type_hints(Config)
    built: dict[str, Any] = {
        name: build_section(hints[name], data.get(name, {}), name) for name in sections if name != "controllers"
    }
    controllers = data.get("controllers", {})
    if not isinstance(controllers, dict) or not all(isinstance(v, dict) for v in controllers.values()):
        raise ConfigError("controllers: must hold one table per controller, [controllers.NAME]")
    return Config(**built, controllers={name: dict(table) for name, table in controllers.items()})


def load_config_table(path: str | Path | None) -> dict[str, Any]:
    """The parsed TOML of a configuration file (an empty table when `path` is None)."""
    if path is None:
        return {}
    try:
        with open(path, "rb") as handle:
            return tomllib.load(handle)
    except FileNotFoundError:
        raise ConfigError(f"config file {path}: not found") from None
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"config file {path}: not valid TOML ({exc})") from None


def load_config(path: str | Path | None) -> Config:
    """The configuration from a TOML file, or the defaults when `path` is None."""
    return config_from_dict(load_config_table(path))
