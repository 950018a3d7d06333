"""Nonlinear MPC over the full 12-state course model (the report's section 6), as a real-time iteration.

The optimal control problem (the report's equation 24, with the stage cost on x_1 .. x_N)::

    min  sum_{k=1..N} (p_k - p_r)^T Qp (p_k - p_r) + q_yaw (gamma_k - gamma_r)^2 + sum_{k=0..N-1} l(u_k)
    s.t. x_{k+1} = F(x_k, u_k)      F = one (or a few) RK4 steps over Ts of quadmpc.vehicle.dynamics
         x_0 = measured state,      u_min <= u_k <= u_max on every rotor

with l(u) = r |u - u_s|^2 (default) or the authors' r (u1 + u2 + u3 + u4)^2.

It is solved by SQP on the multiple-shooting formulation: each iteration linearises F along the
current guess (analytic RK4 Jacobians, vectorised over the horizon) and solves one QP in the step
(dx_0..dx_N, du_0..du_{N-1}): by default condensed onto du (autopilot.control.condensed_qp) and
solved exactly by DAQP, warm-started from the shifted working set; where DAQP fails (or with
qp_solver = "osqp") the sparse QP on OSQP, whose sparsity pattern is built once; only the values
of A (the RK4 Jacobians), q, l, u (and P, see below) are updated. One iteration per control step
(a real-time iteration) from the previous solution shifted, warm-started with its shifted duals.

The Hessian is Gauss-Newton by default: the cost is quadratic, so that is the cost Hessian and P
is constant. Gauss-Newton drops the dynamics' curvature weighted by the multipliers, which is
harmless near a solution but not far from one, where the residuals (and multipliers) are large:
from upside down the full Gauss-Newton steps cycle between two plans and never close the gaps.
So (hessian = "auto") a cold start, and any iteration that follows an input step larger than
`exact_hessian_step`, adds that curvature, by finite differences of the analytic Jacobians over
(omega, alpha, beta, u), projected per stage onto the positive semidefinite cone. A box trust
region on the roll and pitch steps keeps each linearisation where sin and cos are near-linear.

Being inverted (roll = pi) is a legitimate state here (theta_dot = omega, R = Rx Ry Rz), but a
step linearised there is blind: dv_z/dalpha = -F sin(alpha) cos(beta) / m = 0, so rolling looks
useless and the symmetric "fall with the rotors off" trajectory is a stationary point (IPOPT,
started there, stays there too). A cold start from a large tilt therefore begins from a feasible
guess flown by a simple righting law (the nodes see a turning vehicle) and runs on the exact
Hessian, a few iterations a control step (cold_start_step_iterations: its 10-15 iterations would
not fit one step's budget), each step flying its iterate, until converged; one from near upright
begins from the hover linearisation flown by its LQR law (the gain computed at start) and converges
on Gauss-Newton in its first step.

Optionally (offset_free) a common rotor bias is estimated with the z subsystem's Kalman filter of
autopilot.control.estimator, and the model applies u + d.

With measurement noise ([noise], or [estimator] measurement_std) the NMPC acts on the state
filter's estimate: an extended Kalman filter on this very prediction model (RK4 over Ts and its
exact Jacobian), predicted with the last rotor command, with a common rotor bias as a state (so a
bias does not drive the estimate off; offset_free then takes its bias from this filter). Without
noise it is bypassed and the NMPC acts on the measurement, as before.

Never raises from `step`: a failed QP or a diverging iteration falls back to the previous solution
shifted, and after `max_shifted_steps` of those (or without any) to the hover thrust, reported in
ControlStep.status.
"""

from __future__ import annotations

import dataclasses
import math
import time
from dataclasses import dataclass
from typing import Final

import numpy as np
import osqp
import scipy.linalg
import scipy.sparse as sp
from numpy.typing import NDArray

from autopilot.control.condensed_qp import CondensedQp, StageCosts
from autopilot.control.estimator import (
    FilterNoise,
    NonlinearStateFilter,
    PendingSamples,
    StateEstimate,
    SubsystemEstimator,
    Transition,
    filter_noise,
)
from autopilot.control.protocol import ControlStep, StepStatus
from quadmpc.config import Config, EstimatorSettings, NmpcSettings
from quadmpc.integration import rk4_steps, rk4_steps_gradient, rk4_steps_with_jacobians
from quadmpc.linearisation import decompose
from quadmpc.scenarios import Reference
from quadmpc.vehicle import (
    I_ALPHA,
    I_BETA,
    I_GAMMA,
    I_VX,
    I_VZ,
    I_X,
    I_Y,
    I_Z,
    N_ROTORS,
    N_STATES,
    FloatArray,
    VehicleParams,
    batched_derivative,
    batched_dynamics,
    hover_trim,
    jacobians,
)

NX: Final = N_STATES
NU: Final = N_ROTORS
ANGLES: Final = (I_ALPHA, I_BETA, I_GAMMA)
CURVED_STATES: Final = (0, 1, 2, I_ALPHA, I_BETA)
"""The states F is nonlinear in (body rates and roll, pitch); F is linear in yaw, velocity and position."""
TWO_PI: Final = 2.0 * math.pi

# OSQP statuses whose primal solution is used as an SQP step.
_ACCEPTED_STATUS: Final = frozenset(
    {
        osqp.SolverStatus.OSQP_SOLVED,
        osqp.SolverStatus.OSQP_SOLVED_INACCURATE,
    }
)


# --------------------------------------------------------------------------------------------
# The prediction model: quadmpc.vehicle's batched model, discretised by quadmpc.integration's RK4.
# --------------------------------------------------------------------------------------------


def prediction(params: VehicleParams, x: FloatArray, u: FloatArray, h: float, substeps: int = 1) -> FloatArray:
    """F(x, u) alone (no Jacobians): `substeps` RK4 steps over h of the nominal model, x (M, 12), u (M, 4)."""
    return rk4_steps(lambda s, v: batched_derivative(params, s, v), x, u, h, substeps)


def prediction_and_jacobians(
    params: VehicleParams, x: FloatArray, u: FloatArray, h: float, substeps: int = 1
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """F(x, u): `substeps` classical RK4 steps over h with u held, and its exact Jacobians.

    x: (M, 12), u: (M, 4), taken as given (the QP keeps them inside the bounds). Returns
    x_next (M, 12), dF/dx (M, 12, 12), dF/du (M, 12, 4): the RK4 of quadmpc.integration on
    quadmpc.vehicle.batched_dynamics and its variational equations (the chain rule through the
    four stages, not a finite difference).
    """
    return rk4_steps_with_jacobians(lambda s, v: batched_dynamics(params, s, v), x, u, h, substeps)


def rk4_jacobian_pattern(params: VehicleParams, substeps: int = 1) -> tuple[FloatArray, FloatArray]:
    """Boolean (12, 12) and (12, 4) masks that contain every entry dF/dx, dF/du can ever fill.

    From the structure of the continuous Jacobians (quadmpc.vehicle.jacobians at generic points):
    dF/dx is a polynomial of degree <= 4 * substeps in the stage Jacobians, so its pattern is
    inside the reachability closure of df/dx; dF/du inside that closure times df/du.
    """
    rng = np.random.default_rng(0)
    ac = np.zeros((NX, NX), dtype=bool)
    bc = np.zeros((NX, NU), dtype=bool)
    span = params.rotor_max - params.rotor_min
    for _ in range(4):
        x = rng.uniform(-1.0, 1.0, NX)
        u = params.rotor_min + span * rng.uniform(0.2, 0.8, NU)
        a, b = jacobians(params, x, u)
        ac |= a != 0.0
        bc |= b != 0.0
    closure = np.eye(NX, dtype=bool)
    power = np.eye(NX, dtype=bool)
    for _ in range(4 * substeps):
        power = (power.astype(int) @ ac.astype(int)) > 0
        closure |= power
    return closure, (closure.astype(int) @ bc.astype(int)) > 0


# --------------------------------------------------------------------------------------------
# The multiple-shooting QP: structure built once, values updated per iteration.
# --------------------------------------------------------------------------------------------


@dataclass(frozen=True)
class QpData:
    """One Gauss-Newton QP in the step dz = (dx_0..dx_N, du_0..du_{N-1}): min 1/2 dz'P dz + q'dz, l <= A dz <= u."""

    P: sp.csc_matrix
    q: FloatArray
    A: sp.csc_matrix
    l: FloatArray
    u: FloatArray


class MultipleShootingQp:
    """The sparse QP of one Gauss-Newton iteration, with a fixed sparsity pattern.

    Rows of A: dx_0 = x_meas - xbar_0 (12), then dx_{k+1} - A_k dx_k - B_k du_k = F(xbar_k, ubar_k)
    - xbar_{k+1} (12 per stage), then the input box on du_k (4 per stage), then a trust region
    |d alpha_k|, |d beta_k| <= trust_region_rad at nodes 1..N: the model is nonlinear mostly in
    roll and pitch, and a step far beyond where sin and cos are near-linear misleads the next one.
    """

    def __init__(self, params: VehicleParams, settings: NmpcSettings, u_trim: FloatArray) -> None:
        n = settings.horizon
        self.horizon = n
        self.params = params
        self.settings = settings
        self.u_trim = np.asarray(u_trim, dtype=float)
        self.n_x = NX * (n + 1)
        self.n_var = self.n_x + NU * n
        # Trust-region rows: the roll and pitch steps at nodes 1..N (where the model bends).
        self.n_trust = 2 * n
        self.n_con = NX * (n + 1) + NU * n + self.n_trust
        self.pattern_a, self.pattern_b = rk4_jacobian_pattern(params, settings.rk4_substeps)
        self._ra, self._ca = np.nonzero(self.pattern_a)
        self._rb, self._cb = np.nonzero(self.pattern_b)

        self.q_state = np.zeros(NX)
        self.q_state[[I_X, I_Y, I_Z]] = settings.q_position
        self.q_state[I_GAMMA] = settings.q_yaw
        # Stage cost on nodes 1..N-1, times terminal_weight on node N; x_0 is given.
        self.node_weight = np.ones(n + 1)
        self.node_weight[0] = 0.0
        self.node_weight[n] = settings.terminal_weight
        self._build_hessian_pattern(self._hessian())
        self._build_constraint_pattern()

    # The constant Gauss-Newton Hessian (cost Hessian plus a Levenberg-Marquardt term), upper triangle.
    def _hessian(self) -> sp.csc_matrix:
        n, s = self.horizon, self.settings
        reg = s.regularisation
        self.state_weight = 2.0 * self.node_weight[:, None] * self.q_state[None, :] + reg
        """(N+1, 12): the diagonal of each node's state Hessian."""
        diag_x = self.state_weight.ravel().copy()
        diag_x[:NX] += 1.0  # dx_0 is fixed by its constraint
        self.deviation_weight = (2.0 * s.r + reg) * np.eye(NU)
        """The input Hessian of the default penalty r |u - u_s|^2 (whichever penalty flies)."""
        if s.input_penalty == "deviation":
            self.input_weight = self.deviation_weight
        else:
            self.input_weight = 2.0 * s.r * np.ones((NU, NU)) + reg * np.eye(NU)
        blocks = [sp.diags(diag_x), sp.block_diag([sp.csc_matrix(np.triu(self.input_weight))] * n)]
        return sp.csc_matrix(sp.triu(sp.block_diag(blocks), format="csc"))

    def stage_costs(self, q: FloatArray, curvature: FloatArray | None) -> StageCosts:
        """This QP's cost stage by stage (for the condensed QP): the diagonal state weights, the
        input weight and q, plus the curvature blocks (N, 9, 9) over (CURVED_STATES of x_k, u_k)."""
        n = self.horizon
        state_hessian = np.zeros((n + 1, NX, NX))
        idx = np.arange(NX)
        state_hessian[:, idx, idx] = self.state_weight
        cross = np.zeros((n, NU, NX))
        input_hessian = np.repeat(self.input_weight[None], n, axis=0)
        if curvature is not None:
            curved = np.asarray(CURVED_STATES)
            n_c = curved.size
            state_hessian[np.ix_(np.arange(n), curved, curved)] += curvature[:, :n_c, :n_c]
            cross[:, :, curved] = curvature[:, n_c:, :n_c]
            input_hessian = input_hessian + curvature[:, n_c:, n_c:]
        return StageCosts(
            state_hessian=state_hessian,
            cross=cross,
            input_hessian=input_hessian,
            state_linear=q[: self.n_x].reshape(n + 1, NX),
            input_linear=q[self.n_x :].reshape(n, NU),
        )

    def _build_hessian_pattern(self, base: sp.csc_matrix) -> None:
        """P's pattern: the constant cost Hessian plus, per stage, a dense block over CURVED_VARIABLES.

        The block holds the (convexified) curvature of the dynamics, used by the exact-Hessian
        option; with Gauss-Newton it stays zero and P is constant.
        """
        n = self.horizon
        stage = np.arange(n)[:, None]
        self.curved_indices = np.concatenate(
            [NX * stage + np.asarray(CURVED_STATES)[None, :], self.n_x + NU * stage + np.arange(NU)[None, :]], axis=1
        )
        iu, ju = np.triu_indices(self.curved_indices.shape[1])
        self._triu = (iu, ju)
        base_coo = base.tocoo()
        rows_c = self.curved_indices[:, iu].ravel()
        cols_c = self.curved_indices[:, ju].ravel()
        rows = np.concatenate([base_coo.row, rows_c])
        cols = np.concatenate([base_coo.col, cols_c])
        pattern = sp.csc_matrix((np.ones(rows.size), (rows, cols)), shape=(self.n_var, self.n_var))
        pattern.sum_duplicates()
        pattern.sort_indices()
        col_of_entry = np.repeat(np.arange(self.n_var), np.diff(pattern.indptr))
        keys = col_of_entry.astype(np.int64) * self.n_var + pattern.indices
        self._p_base_values = np.zeros(pattern.nnz)
        np.add.at(
            self._p_base_values,
            np.searchsorted(keys, base_coo.col.astype(np.int64) * self.n_var + base_coo.row),
            base_coo.data,
        )
        self._p_curved_positions = np.searchsorted(keys, cols_c.astype(np.int64) * self.n_var + rows_c)
        self._p_indices = pattern.indices.copy()
        self._p_indptr = pattern.indptr.copy()
        self.P = sp.csc_matrix(
            (self._p_base_values.copy(), self._p_indices.copy(), self._p_indptr.copy()), shape=(self.n_var, self.n_var)
        )
        # The cost's own Hessian on the curved variables of one stage (for the convexification).
        self.base_curved_block = base.toarray()[np.ix_(self.curved_indices[1], self.curved_indices[1])]
        self.base_curved_block = np.triu(self.base_curved_block) + np.triu(self.base_curved_block, 1).T

    def hessian_values(self, curvature: FloatArray | None) -> FloatArray:
        """P's data (CSC order): the cost Hessian plus the per-stage blocks (N, 9, 9), if any."""
        values = self._p_base_values.copy()
        if curvature is not None:
            iu, ju = self._triu
            values[self._p_curved_positions] += curvature[:, iu, ju].ravel()
        return values

    def _build_constraint_pattern(self) -> None:
        n = self.horizon
        rows: list[NDArray[np.integer]] = []
        cols: list[NDArray[np.integer]] = []
        vals: list[FloatArray] = []
        eye_x = np.arange(self.n_x)
        rows.append(eye_x)
        cols.append(eye_x)
        vals.append(np.ones(self.n_x))
        eye_u = np.arange(NU * n)
        rows.append(self.n_x + eye_u)
        cols.append(self.n_x + eye_u)
        vals.append(np.ones(NU * n))
        node = np.repeat(np.arange(1, n + 1), 2)
        angle = np.tile([I_ALPHA, I_BETA], n)
        rows.append(self.n_x + NU * n + np.arange(self.n_trust))
        cols.append(NX * node + angle)
        vals.append(np.ones(self.n_trust))
        n_fixed = self.n_x + NU * n + self.n_trust
        # Variable entries in (stage, A entries then B entries) order, matching `jacobian_values`.
        k = np.arange(n)[:, None]
        ra = NX * (k + 1) + self._ra[None, :]
        ca = NX * k + self._ca[None, :]
        rb = NX * (k + 1) + self._rb[None, :]
        cb = self.n_x + NU * k + self._cb[None, :]
        rows.append(np.concatenate([ra, rb], axis=1).ravel())
        cols.append(np.concatenate([ca, cb], axis=1).ravel())
        n_var_entries = n * (self._ra.size + self._rb.size)
        vals.append(np.zeros(n_var_entries))
        rows_all = np.concatenate(rows)
        cols_all = np.concatenate(cols)
        # Tag each COO entry with its index to learn where it lands in CSC order.
        tags = np.arange(rows_all.size, dtype=float) + 1.0
        tagged = sp.csc_matrix((tags, (rows_all, cols_all)), shape=(self.n_con, self.n_var))
        tagged.sort_indices()
        order = tagged.data.astype(np.int64) - 1
        if order.size != rows_all.size:
            raise AssertionError("the constraint pattern has duplicate entries")
        self._coo_values = np.concatenate(vals)
        self._n_fixed = n_fixed
        self._csc_from_coo = order
        self._a_indices = tagged.indices.copy()
        self._a_indptr = tagged.indptr.copy()

    def constraint_values(self, a_step: FloatArray, b_step: FloatArray) -> FloatArray:
        """The data array of A (CSC order) for the stage Jacobians (N, 12, 12), (N, 12, 4)."""
        variable = np.concatenate([-a_step[:, self._ra, self._ca], -b_step[:, self._rb, self._cb]], axis=1)
        self._coo_values[self._n_fixed :] = variable.ravel()
        return self._coo_values[self._csc_from_coo]

    def constraint_matrix(self, a_values: FloatArray) -> sp.csc_matrix:
        """A as a CSC matrix with the fixed pattern (explicit zeros kept)."""
        return sp.csc_matrix((a_values, self._a_indices.copy(), self._a_indptr.copy()), shape=(self.n_con, self.n_var))

    def vectors(
        self,
        x_bar: FloatArray,
        u_bar: FloatArray,
        x_next: FloatArray,
        x_measured: FloatArray,
        x_reference: FloatArray,
        input_bounds: tuple[float, float] | None = None,
    ) -> tuple[FloatArray, FloatArray, FloatArray]:
        """q, l, u of the QP linearised along (x_bar (N+1, 12), u_bar (N, 4)); x_next = F(x_bar_k, u_bar_k).

        `input_bounds` are the bounds on the rotor thrust the model applies (default: the rotor bounds).
        """
        s = self.settings
        q_x = 2.0 * self.node_weight[:, None] * self.q_state[None, :] * (x_bar - x_reference[None, :])
        if s.input_penalty == "deviation":
            q_u = 2.0 * s.r * (u_bar - self.u_trim[None, :])
        else:
            q_u = np.repeat(2.0 * s.r * u_bar.sum(axis=1, keepdims=True), NU, axis=1)
        q = np.concatenate([q_x.ravel(), q_u.ravel()])
        gaps = x_next - x_bar[1:]
        eq = np.concatenate([x_measured - x_bar[0], gaps.ravel()])
        u_min, u_max = input_bounds or (self.params.rotor_min, self.params.rotor_max)
        lo = (u_min - u_bar).ravel()
        hi = (u_max - u_bar).ravel()
        trust = np.full(self.n_trust, s.trust_region_rad)
        return q, np.concatenate([eq, lo, -trust]), np.concatenate([eq, hi, trust])


# --------------------------------------------------------------------------------------------
# The controller.
# --------------------------------------------------------------------------------------------


@dataclass
class _Plan:
    """A state and input trajectory over the horizon, and the QP duals that go with it."""

    x: FloatArray  # (N + 1, 12)
    u: FloatArray  # (N, 4)
    y: FloatArray | None
    working_set: NDArray[np.int32] | None = None
    """DAQP's working set on the condensed QP (qp_solver = "daqp"), a warm start once shifted."""


@dataclass(frozen=True)
class _QpAnswer:
    """One SQP iteration's QP solved: the step dz in the sparse QP's variables, its multipliers y,
    DAQP's working set (None from OSQP), the solver's iterations and seconds."""

    dz: FloatArray
    y: FloatArray
    working_set: NDArray[np.int32] | None
    iterations: int
    seconds: float


class NonlinearMpc:
    """The Controller named "nmpc": SQP real-time iteration on the multiple-shooting QP (DAQP, condensed; OSQP)."""

    name = "nmpc"

    def __init__(
        self,
        params: VehicleParams | None = None,
        settings: NmpcSettings | None = None,
        sample_time_s: float = 0.2,
        estimator_settings: EstimatorSettings | None = None,
        state_filter_noise: FilterNoise | None = None,
    ) -> None:
        self.params = params or VehicleParams()
        self.settings = settings or NmpcSettings()
        self.settings.validate()
        self.sample_time_s = float(sample_time_s)
        self.u_trim = hover_trim(self.params)
        self.qp = MultipleShootingQp(self.params, self.settings, self.u_trim)
        self._hover_law = self._hover_lqr()
        self._osqp = osqp.OSQP()
        zero_a = self.qp.constraint_values(
            np.zeros((self.settings.horizon, NX, NX)), np.zeros((self.settings.horizon, NX, NU))
        )
        q0 = np.zeros(self.qp.n_var)
        l0 = np.zeros(self.qp.n_con)
        self._osqp.setup(
            self.qp.P,
            q0,
            self.qp.constraint_matrix(zero_a),
            l0,
            l0.copy(),
            eps_abs=self.settings.eps_abs,
            eps_rel=self.settings.eps_rel,
            max_iter=self.settings.max_iter,
            check_termination=self.settings.check_termination,
            polishing=False,
            warm_starting=True,
            verbose=False,
        )
        self._p_is_base = True
        self._condensed = CondensedQp(self.settings.horizon, NX, NU, (I_ALPHA, I_BETA))
        self.qp_fallbacks = 0
        """SQP iterations whose condensed QP DAQP did not solve, solved by OSQP instead."""
        self.last_qp_failure: str | None = None
        """Why DAQP last failed (DAQP's exit flag)."""
        self._pending = PendingSamples()
        self._state_filter = self._make_state_filter(state_filter_noise, estimator_settings)
        self._bias_estimator = self._make_bias_estimator(estimator_settings) if self._state_filter is None else None
        self.last_failure: str | None = None
        """Why the last fallback happened (None after a nominal step)."""
        self.reset()

    def _make_state_filter(
        self, noise: FilterNoise | None, est: EstimatorSettings | None
    ) -> NonlinearStateFilter | None:
        """With measurement noise: the EKF on the prediction model itself (with the common rotor
        bias as a state when z is in [estimator] filter_disturbance_on, or when offset_free: the
        bias the model then applies is the filter's)."""
        if noise is None:
            return None
        est = est or EstimatorSettings()
        params, ts, substeps = self.params, self.sample_time_s, self.settings.rk4_substeps

        def transition_over(interval_s: float) -> Transition:
            def transition(x: FloatArray, u: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
                x_next, a, b = prediction_and_jacobians(params, x[None, :], u[None, :], interval_s, substeps)
                return x_next[0], a[0], b[0]

            return transition

        return NonlinearStateFilter(
            transition_over(ts),
            noise,
            (params.rotor_min, params.rotor_max),
            rotor_bias=self.settings.offset_free or "z" in est.filter_disturbance_on,
            disturbance_process_std=est.disturbance_process_std,
            initial_disturbance_variance=est.initial_disturbance_variance,
            # The sensor samples between control instants, over their own interval (the same RK4
            # steps per interval: a shorter interval only predicts more exactly).
            transition_over=transition_over,
            period_s=ts,
        )

    @property
    def takes_samples_between_steps(self) -> bool:
        """With the state filter on (noise): the sensor samples between control instants are
        filtered too (`observe`)."""
        return self._state_filter is not None and self._state_filter.takes_samples_between_steps

    def observe(self, t_s: float, measured_state: FloatArray) -> None:
        """A sensor sample between control instants, filtered at the next step."""
        if self.takes_samples_between_steps:
            self._pending.add(t_s, measured_state)

    def _make_bias_estimator(self, est: EstimatorSettings | None) -> SubsystemEstimator | None:
        if not self.settings.offset_free:
            return None
        est = est or EstimatorSettings()
        z = decompose(self.params, self.sample_time_s)["z"]
        return SubsystemEstimator(
            z,
            z.B.copy(),
            kind=est.kind,
            process_noise_state=est.process_noise_state,
            process_noise_disturbance=est.process_noise_disturbance,
            measurement_noise=est.measurement_noise,
            initial_disturbance_variance=est.initial_disturbance_variance,
            observer_poles=est.observer_poles,
        )

    def reset(self) -> None:
        """Forget the previous solution and the bias estimate: the next step starts cold."""
        self._plan: _Plan | None = None
        self._last_t: float | None = None
        self._far = False
        self._shifted_steps = 0
        self._cold_iterations_left = 0
        self._cold_exact = False
        self.cold_start_steps = 0
        """Steps the last cold start took to converge (its iterations spread over them)."""
        self._bias = 0.0
        self._bias_filter_running = False
        self._last_command: FloatArray | None = None
        self._filtered: StateEstimate | None = None
        if self._bias_estimator is not None:
            self._bias_estimator.reset()
        if self._state_filter is not None:
            self._state_filter.reset()
        self._pending.clear()

    # ---------------------------------------------------------------- the rotor bias

    def _applied_bounds(self) -> tuple[float, float]:
        """Bounds on the thrust the model applies, u + d: the command stays in the rotor bounds too."""
        p = self.params
        return max(p.rotor_min, p.rotor_min + self._bias), min(p.rotor_max, p.rotor_max + self._bias)

    def _command(self, applied: FloatArray) -> FloatArray:
        """The rotor command that applies `applied` once the plant adds the estimated bias."""
        return np.clip(applied - self._bias, self.params.rotor_min, self.params.rotor_max)

    def _disturbance_report(self) -> dict[str, float]:
        return {"z": self._bias} if self.settings.offset_free else {}

    def _filter_state(self, measured: FloatArray, t_s: float) -> FloatArray:
        """The state filter's estimate (the measurement itself without one); offset_free takes
        the filter's rotor bias."""
        if self._state_filter is None:
            return measured
        for t_sample, sample in self._pending.take(t_s):
            # The samples since the last step, under its command, before this step's own.
            self._state_filter.observe(t_sample, sample, self._last_command)
        self._filtered = self._state_filter.update(measured, self._last_command, t_s)
        if self.settings.offset_free and "z" in self._filtered.disturbance:
            self._bias = float(
                np.clip(self._filtered.disturbance["z"], -self.settings.max_bias, self.settings.max_bias)
            )
        return self._filtered.state

    def _with_filter_report(self, step: ControlStep) -> ControlStep:
        """The step with the state filter's standard deviations and innovation (as it is without one)."""
        f = self._filtered
        if f is None:
            return step
        std = {"z": f.disturbance_std["z"]} if self.settings.offset_free and "z" in f.disturbance_std else {}
        return dataclasses.replace(step, estimate_std=f.std.copy(), innovation=f.innovation.copy(), disturbance_std=std)

    def _update_bias(self, measured: FloatArray) -> None:
        """Offset-free: the common rotor bias from the z subsystem's Kalman filter (autopilot.control.estimator).

        Its model is the linear z subsystem at hover, so it only runs while the vehicle is near
        upright; tilted beyond `bias_tilt_limit_rad` the estimate is held and the filter restarts later.
        """
        estimator = self._bias_estimator
        if estimator is None:
            return
        upright = math.cos(measured[I_ALPHA]) * math.cos(measured[I_BETA])
        if upright < math.cos(self.settings.bias_tilt_limit_rad):
            estimator.reset()
            self._bias_filter_running = False
            return
        # The z subsystem's input is v = t_z . (u - u_s) / |t_z|^2 with t_z = (1, 1, 1, 1).
        previous = 0.0 if self._last_command is None else float(np.mean(self._last_command - self.u_trim))
        estimate = estimator.update(measured[[I_VZ, I_Z]], previous)
        # A (re)started filter's first answer is its prior d = 0, not news: keep the held estimate.
        if self._bias_filter_running and np.isfinite(estimate.disturbance):
            self._bias = float(np.clip(estimate.disturbance, -self.settings.max_bias, self.settings.max_bias))
        self._bias_filter_running = True

    # ---------------------------------------------------------------- guesses

    def _reference_state(self, reference: Reference, measured: FloatArray) -> FloatArray:
        target = np.zeros(NX)
        target[[I_X, I_Y, I_Z]] = reference.position_m
        yaw = float(reference.yaw_rad)
        if self.settings.yaw_wrap == "nearest":
            # The cost sees yaw as a number; the vehicle does not mind 2 pi: aim at the nearest copy.
            yaw += TWO_PI * round((measured[I_GAMMA] - yaw) / TWO_PI)
        target[I_GAMMA] = yaw
        return target

    def _cold_guess(self, measured: FloatArray, target: FloatArray) -> _Plan:
        """A feasible first guess: the prediction model flown by a simple righting law.

        The law turns roll and pitch to the nearest multiple of 2 pi (a tie at pi goes to 0) with
        a saturated PD moment, holds altitude with thrust only once the rotors point up, and
        damps the yaw rate. Linearised along it, the nodes see a turning vehicle, not the blind
        inverted point where rolling seems useless.
        """
        n, ts = self.settings.horizon, self.sample_time_s
        goal = self._righting_goal(measured, target)
        x = np.empty((n + 1, NX))
        u = np.empty((n, NU))
        x[0] = measured
        for k in range(n):
            u[k] = self._righting_command(x[k], goal)
            x[k + 1] = prediction(self.params, x[k : k + 1], u[k : k + 1], ts, self.settings.rk4_substeps)[0]
        return _Plan(x=x, u=u, y=None)

    def _hover_lqr(self) -> tuple[FloatArray, FloatArray, FloatArray] | None:
        """The prediction model linearised at hover (A, B over Ts) and the LQR gain of this NMPC's
        own stage cost on it, computed once at start for the near-upright cold guess. None when
        the Riccati equation has no stabilising solution (that guess is then the held state)."""
        hover = np.zeros((1, NX))
        _, a_all, b_all = prediction_and_jacobians(
            self.params, hover, self.u_trim[None, :], self.sample_time_s, self.settings.rk4_substeps
        )
        a, b = a_all[0], b_all[0]
        # The input cost as the default penalty's, r |u - u_s|^2, whichever penalty flies: the
        # authors' r (sum u)^2 leaves the moments free, and its LQR law's gains on them explode.
        q, r = np.diag(self.qp.state_weight[1]), self.qp.deviation_weight
        try:
            riccati = scipy.linalg.solve_discrete_are(a, b, q, r)
            gain = np.linalg.solve(r + b.T @ riccati @ b, b.T @ riccati @ a)
        except (np.linalg.LinAlgError, ValueError):
            return None
        return (a, b, gain) if np.all(np.isfinite(gain)) else None

    def _near_upright_guess(self, measured: FloatArray, target: FloatArray) -> _Plan:
        """The first guess of a cold start from near upright: the hover linearisation flown from
        the measured state to the target by its LQR law (`_hover_lqr`), the thrust kept in its
        bounds. Gauss-Newton converges from it one iteration sooner than from the measured state
        held at hover thrust (the authors' guess; measured: 3 iterations against 4 on the step, 1
        against 2 at the path's start, 2 against 3 on regulation, the same first command), and
        it costs 40 small products where the righting trajectory's RK4 steps take 4-5 ms."""
        if self._hover_law is None:
            return self._held_guess(measured)
        n = self.settings.horizon
        a, b, gain = self._hover_law
        lo, hi = self._applied_bounds()
        x = np.empty((n + 1, NX))
        u = np.empty((n, NU))
        x[0] = measured
        for k in range(n):
            u[k] = np.clip(self.u_trim - gain @ (x[k] - target), lo, hi)
            x[k + 1] = target + a @ (x[k] - target) + b @ (u[k] - self.u_trim)
        return _Plan(x=x, u=u, y=None)

    def _held_guess(self, measured: FloatArray) -> _Plan:
        """The measured state held at hover thrust over the horizon (the authors' first guess)."""
        n = self.settings.horizon
        return _Plan(x=np.tile(measured, (n + 1, 1)), u=np.tile(self.u_trim, (n, 1)), y=None)

    @staticmethod
    def _righting_goal(measured: FloatArray, target: FloatArray) -> FloatArray:
        """The target with roll and pitch at the nearest multiple of 2 pi (a tie at pi goes to 0)."""
        goal = target.copy()
        for i in (I_ALPHA, I_BETA):
            turns = math.floor(abs(measured[i]) / TWO_PI + 0.5 - 1e-9)
            goal[i] = math.copysign(TWO_PI * turns, measured[i])
        return goal

    def fallback_command(self, t_s: float, measured_state: FloatArray, reference: Reference) -> FloatArray:
        """The righting law's command at the measured state: what the vehicle flies while a step
        (a cold start, mostly) is still solving, with no plan to shift. The cold start is seeded
        with this very law, so the vehicle flies the start of the cold guess meanwhile. Pure: it
        reads only the parameters and the bias estimate, so it can run beside a solving step."""
        measured = np.asarray(measured_state, dtype=float)
        goal = self._righting_goal(measured, self._reference_state(reference, measured))
        return self._command(self._righting_command(measured, goal))

    def _righting_command(self, x: FloatArray, goal: FloatArray) -> FloatArray:
        """Rotor commands of the righting law at state x (only to seed the cold guess)."""
        p = self.params
        inertia = np.asarray(p.inertia_kg_m2, dtype=float)
        mixing = p.mixing
        # A PD on the angles with a natural period of about 8 s, saturated by the rotors.
        omega_n, zeta = 0.8, 0.8
        moments = inertia * (omega_n**2 * (goal[3:6] - x[3:6]) - 2.0 * zeta * omega_n * x[0:3])
        moments[2] = -inertia[2] * 1.0 * x[2]  # yaw: only damp its rate
        upright = math.cos(x[I_ALPHA]) * math.cos(x[I_BETA])
        if upright > 0.5:
            accel = p.gravity_m_s2 + 1.0 * (goal[I_Z] - x[I_Z]) - 2.0 * x[8]
            thrust = p.mass_kg * max(accel, 0.0) / upright
        else:
            thrust = 0.0  # upside down, thrust only pushes down
        differential = np.linalg.solve(mixing, np.concatenate([[0.0], moments]))
        span = p.rotor_max - p.rotor_min
        if np.ptp(differential) > span:  # keep the moments' direction, scale them down
            differential *= span / np.ptp(differential)
        # Moments first: the collective goes only where it leaves room for the differential part.
        lowest = p.rotor_min - float(differential.min())
        highest = p.rotor_max - float(differential.max())
        collective = min(max(thrust / (4.0 * p.thrust_gain), lowest), highest)
        return np.clip(collective + differential, p.rotor_min, p.rotor_max)

    def _shifted(self, plan: _Plan, steps: int) -> _Plan:
        """The plan moved `steps` control periods on, its tail held at the last input."""
        n = self.settings.horizon
        steps = min(steps, n)
        working = None if plan.working_set is None else self._condensed.shifted_working_set(plan.working_set, steps)
        if steps == 0:
            return _Plan(plan.x.copy(), plan.u.copy(), None if plan.y is None else plan.y.copy(), working)
        u = np.concatenate([plan.u[steps:], np.repeat(plan.u[-1:], steps, axis=0)])
        x = np.empty_like(plan.x)
        x[: n + 1 - steps] = plan.x[steps:]
        for k in range(n + 1 - steps, n + 1):
            # New tail nodes: drift on at constant velocity. Multiple shooting lets the next QP
            # close the small gap this leaves, for less than a quarter of the cost of an RK4 call.
            x[k] = x[k - 1]
            x[k, I_X : I_Z + 1] += self.sample_time_s * x[k - 1, I_VX : I_VZ + 1]
        y = None
        if plan.y is not None:
            y_dyn = plan.y[NX : NX * (n + 1)].reshape(n, NX)
            start_in = NX * (n + 1)
            y_in = plan.y[start_in : start_in + NU * n].reshape(n, NU)
            y_trust = plan.y[start_in + NU * n :].reshape(n, 2)
            # The multiplier of x_0's constraint is the costate at 0: the old costate at `steps`.
            y_init = plan.y[NX * steps : NX * (steps + 1)]
            y_dyn = np.concatenate([y_dyn[steps:], np.repeat(y_dyn[-1:], steps, axis=0)])
            y_in = np.concatenate([y_in[steps:], np.repeat(y_in[-1:], steps, axis=0)])
            y_trust = np.concatenate([y_trust[steps:], np.zeros((steps, 2))])
            y = np.concatenate([y_init, y_dyn.ravel(), y_in.ravel(), y_trust.ravel()])
        return _Plan(x=x, u=u, y=y, working_set=working)

    @staticmethod
    def _align_angles(plan: _Plan, measured: FloatArray) -> None:
        """Move the guess by whole turns so that its first node sits next to the measured angles.

        The model is 2 pi periodic in roll, pitch and yaw, so this changes nothing physical; it
        keeps a wrapped measurement (for example yaw from MAVLink) from looking like a 2 pi error.
        """
        for i in ANGLES:
            turns = round((measured[i] - plan.x[0, i]) / TWO_PI)
            if turns:
                plan.x[:, i] += TWO_PI * turns

    # ---------------------------------------------------------------- iteration

    def _sqp_iteration(
        self, plan: _Plan, measured: FloatArray, target: FloatArray, warm_y: FloatArray | None, exact_hessian: bool
    ) -> tuple[_Plan, float, int, float] | str:
        """One Gauss-Newton step from `plan`.

        Returns (new plan, |du|_inf, QP iterations, QP solve s) or a failure text."""
        s = self.settings
        bounds = self._applied_bounds()
        u_lin = np.clip(plan.u, *bounds)
        x_next, a_step, b_step = prediction_and_jacobians(
            self.params, plan.x[:-1], u_lin, self.sample_time_s, s.rk4_substeps
        )
        if not (np.all(np.isfinite(x_next)) and np.all(np.isfinite(a_step)) and np.all(np.isfinite(b_step))):
            return "non-finite linearisation"
        plan_lin = _Plan(plan.x, u_lin, plan.y, plan.working_set)
        q, lo, hi = self.qp.vectors(plan_lin.x, plan_lin.u, x_next, measured, target, bounds)
        curvature = None
        if exact_hessian and warm_y is not None:
            curvature = self._lagrangian_curvature(plan_lin.x, plan_lin.u, a_step, b_step, warm_y)
        solved: _QpAnswer | str | None = None
        if s.qp_solver == "daqp":
            solved = self._condensed_step(plan_lin, x_next, a_step, b_step, measured, q, lo, hi, curvature)
        if solved is None:
            solved = self._sparse_step(a_step, b_step, q, lo, hi, curvature, warm_y)
        if isinstance(solved, str):
            return solved
        if not np.all(np.isfinite(solved.dz)):
            return "non-finite QP solution"
        dx = solved.dz[: self.qp.n_x].reshape(s.horizon + 1, NX)
        du = solved.dz[self.qp.n_x :].reshape(s.horizon, NU)
        new = _Plan(x=plan_lin.x + dx, u=np.clip(plan_lin.u + du, *bounds), y=solved.y, working_set=solved.working_set)
        if np.max(np.abs(new.x)) > s.divergence_bound:
            return "predicted states beyond divergence_bound"
        return new, float(np.max(np.abs(du))), solved.iterations, solved.seconds

    def _condensed_step(
        self,
        plan: _Plan,
        x_next: FloatArray,
        a_step: FloatArray,
        b_step: FloatArray,
        measured: FloatArray,
        q: FloatArray,
        lo: FloatArray,
        hi: FloatArray,
        curvature: FloatArray | None,
    ) -> _QpAnswer | None:
        """The QP condensed and solved by DAQP, or None if DAQP failed (counted in qp_fallbacks;
        the sparse QP on OSQP then takes the iteration)."""
        n, n_eq = self.settings.horizon, self.qp.n_x
        tic = time.perf_counter()
        solution = self._condensed.solve(
            a_step,
            b_step,
            x_next - plan.x[1:],
            measured - plan.x[0],
            self.qp.stage_costs(q, curvature),
            lo[n_eq : n_eq + NU * n].reshape(n, NU),
            hi[n_eq : n_eq + NU * n].reshape(n, NU),
            self.settings.trust_region_rad,
            plan.working_set,
        )
        seconds = time.perf_counter() - tic
        if solution.status != "solved":
            self.qp_fallbacks += 1
            self.last_qp_failure = solution.detail
            return None
        dz = np.concatenate([solution.dx.ravel(), solution.du.ravel()])
        return _QpAnswer(dz, solution.y, solution.working_set, solution.iterations, seconds)

    def _sparse_step(
        self,
        a_step: FloatArray,
        b_step: FloatArray,
        q: FloatArray,
        lo: FloatArray,
        hi: FloatArray,
        curvature: FloatArray | None,
        warm_y: FloatArray | None,
    ) -> _QpAnswer | str:
        """The sparse multiple-shooting QP on OSQP, or a failure text."""
        s = self.settings
        updates = {"q": q, "l": lo, "u": hi, "Ax": self.qp.constraint_values(a_step, b_step)}
        if curvature is not None:
            updates["Px"] = self.qp.hessian_values(curvature)
            self._p_is_base = False
        elif not self._p_is_base:
            updates["Px"] = self.qp.hessian_values(None)
            self._p_is_base = True
        self._osqp.update(**updates)
        y0 = warm_y if warm_y is not None else np.zeros(self.qp.n_con)
        self._osqp.warm_start(x=np.zeros(self.qp.n_var), y=y0)
        result = self._osqp.solve(raise_error=False)
        info = result.info
        seconds = float(info.solve_time + info.update_time)
        inexact_ok = (
            info.status_val == osqp.SolverStatus.OSQP_MAX_ITER_REACHED
            and info.prim_res <= s.max_inexact_primal_residual
        )
        if info.status_val not in _ACCEPTED_STATUS and not inexact_ok:
            return f"QP status {info.status}"
        return _QpAnswer(
            np.asarray(result.x, dtype=float), np.array(result.y, dtype=float), None, int(info.iter), seconds
        )

    def _lagrangian_curvature(
        self, x_bar: FloatArray, u_bar: FloatArray, a_step: FloatArray, b_step: FloatArray, y: FloatArray
    ) -> FloatArray | None:
        """-sum_i y_i d2F_i/dw2 per stage over w = (omega, alpha, beta, u), convexified with the cost.

        The second derivatives are forward differences of the gradient of y'F, by reverse mode
        through the RK4 (quadmpc.integration.rk4_steps_gradient: the Jacobians are not formed),
        at the horizon and 9 perturbed copies of it, in one batched call. The block plus the cost's
        own block is projected onto the positive semidefinite cone (eigenvalues clipped at
        `regularisation`), so the QP stays convex. Returns what to add to P's base blocks, or None
        if not finite.
        """
        s, n = self.settings, self.settings.horizon
        y_dyn = y[NX : NX * (n + 1)].reshape(n, NX)
        n_c = len(CURVED_STATES) + NU
        eps = 1e-6
        # Copy 0 is the horizon itself, copy 1 + d is moved by eps along curved variable d.
        xs = np.repeat(x_bar[None, :-1], n_c + 1, axis=0)  # (10, N, 12)
        us = np.repeat(u_bar[None], n_c + 1, axis=0)  # (10, N, 4)
        for d, i in enumerate(CURVED_STATES):
            xs[1 + d, :, i] += eps
        for j in range(NU):
            us[1 + len(CURVED_STATES) + j, :, j] += eps
        weights = np.broadcast_to(y_dyn, (n_c + 1, n, NX)).reshape(-1, NX)
        g_x, g_u = rk4_steps_gradient(
            lambda v, w: batched_dynamics(self.params, v, w),
            xs.reshape(-1, NX),
            us.reshape(-1, NU),
            self.sample_time_s,
            s.rk4_substeps,
            weights,
        )
        g = np.concatenate([g_x[:, CURVED_STATES], g_u], axis=1).reshape(n_c + 1, n, n_c)
        g0, g_p = g[0], g[1:]  # (N, 9), (9, N, 9)
        hess = -np.transpose(g_p - g0[None], (1, 2, 0)) / eps  # (N, 9, 9): [k, j, d]
        hess = 0.5 * (hess + np.transpose(hess, (0, 2, 1)))
        if not np.all(np.isfinite(hess)):
            return None
        total = hess + self.qp.base_curved_block[None]
        w, v = np.linalg.eigh(total)
        w = np.maximum(w, s.regularisation)
        convex = np.einsum("kij,kj,klj->kil", v, w, v)
        return convex - self.qp.base_curved_block[None]

    def step(self, t_s: float, measured_state: FloatArray, reference: Reference) -> ControlStep:
        """Rotor commands for the next period from the state measured at t_s. Never raises."""
        self._filtered = None
        try:
            return self._with_filter_report(self._step(float(t_s), np.asarray(measured_state, dtype=float), reference))
        except Exception as exc:  # a control loop must get a command, whatever went wrong
            return self._fallback(f"{type(exc).__name__}: {exc}", None, None)

    def _step(self, t_s: float, measured: FloatArray, reference: Reference) -> ControlStep:
        s = self.settings
        if measured.shape != (NX,) or not np.all(np.isfinite(measured)):
            return self._fallback(f"measured state is not 12 finite numbers: {measured!r}", None, None)
        measured = self._filter_state(measured, t_s)
        self._update_bias(measured)
        target = self._reference_state(reference, measured)
        if not np.all(np.isfinite(target)):
            return self._fallback(f"reference is not finite: {reference!r}", measured, None)

        cold = self._plan is None or self._last_t is None or t_s < self._last_t
        if cold:
            self._cold_iterations_left = max(s.cold_start_iterations, s.sqp_iterations)
            self.cold_start_steps = 0
            tilt = math.acos(max(-1.0, min(1.0, math.cos(measured[I_ALPHA]) * math.cos(measured[I_BETA]))))
            self._cold_exact = tilt >= s.exact_hessian_tilt_rad
            plan = (
                self._cold_guess(measured, target) if self._cold_exact else self._near_upright_guess(measured, target)
            )
        else:
            assert self._plan is not None and self._last_t is not None
            periods = int(round((t_s - self._last_t) / self.sample_time_s))
            plan = self._shifted(self._plan, max(periods, 0))
        # A cold start on the exact Hessian goes on over as many steps as it needs, a few
        # iterations a step; one on Gauss-Newton (2 ms an iteration) converges in its first.
        starting = self._cold_iterations_left > 0
        if starting:
            exact_start = s.hessian == "exact" or (s.hessian == "auto" and self._cold_exact)
            per_step = s.cold_start_step_iterations if exact_start else self._cold_iterations_left
            max_iterations = min(self._cold_iterations_left, per_step)
        else:
            max_iterations = max(s.max_sqp_iterations, s.sqp_iterations)
        self._align_angles(plan, measured)
        self._last_t = t_s

        total_iter, total_time, done = 0, 0.0, 0
        accepted: _Plan | None = None
        previous_step = math.inf
        warm_y = plan.y
        failure: str | None = None
        converged = False
        while done < max_iterations:
            # Gauss-Newton neglects the dynamics' curvature weighted by the multipliers; far from a
            # solution that term decides convergence: from the first iteration of a cold start from
            # a large tilt (upside down), elsewhere after a large input step.
            far = self._cold_exact if starting else self._far
            exact = s.hessian == "exact" or (s.hessian == "auto" and far)
            outcome = self._sqp_iteration(accepted or plan, measured, target, warm_y, exact)
            if isinstance(outcome, str):
                failure = outcome
                break
            new, step_size, iters, seconds = outcome
            total_iter += iters
            total_time += seconds
            done += 1
            self._far = step_size > s.exact_hessian_step
            if done > 1 and step_size > s.divergence_growth * max(previous_step, s.sqp_step_tolerance):
                failure = f"diverging iteration (|du| {previous_step:.3g} -> {step_size:.3g})"
                break
            accepted, warm_y, previous_step = new, new.y, step_size
            if done >= s.sqp_iterations and step_size <= s.sqp_step_tolerance:
                converged = True
                break

        if accepted is None:
            self._cold_iterations_left = 0
            return self._fallback(failure or "no SQP iteration", measured, plan, total_iter, total_time)
        self._plan = accepted
        self._shifted_steps = 0
        self.last_failure = None
        if starting:
            # Not converged yet: the next steps go on from this iterate, flown meanwhile as every
            # real-time iteration's is (measured: as good as converging within the first step).
            self._cold_iterations_left = 0 if converged or failure is not None else self._cold_iterations_left - done
            self.cold_start_steps += 1
        command = self._command(accepted.u[0])
        self._last_command = command
        return ControlStep(
            rotor_command=command,
            status="optimal",
            iterations=total_iter,
            solve_time_s=total_time,
            state_estimate=measured.copy(),
            disturbance_estimate=self._disturbance_report(),
            target_state=target,
            predicted_states=accepted.x.copy(),
            predicted_commands=np.clip(accepted.u - self._bias, self.params.rotor_min, self.params.rotor_max),
        )

    def _fallback(
        self,
        why: str,
        measured: FloatArray | None,
        shifted_plan: _Plan | None,
        iterations: int = 0,
        seconds: float = 0.0,
    ) -> ControlStep:
        """The previous solution shifted while it lasts, then the hover thrust; never raises."""
        self.last_failure = why
        state = None if measured is None else measured.copy()
        if shifted_plan is None and self._plan is not None:
            try:
                shifted_plan = self._shifted(self._plan, 1)
            except Exception:
                shifted_plan = None
        usable = (
            shifted_plan is not None
            and self._plan is not None
            and self._shifted_steps < self.settings.max_shifted_steps
            and np.all(np.isfinite(shifted_plan.u))
        )
        if usable:
            assert shifted_plan is not None
            self._shifted_steps += 1
            shifted_plan.y = None  # the duals belonged to a failed QP
            shifted_plan.working_set = None
            self._plan = shifted_plan
            status: StepStatus = "shifted"
            command = self._command(shifted_plan.u[0])
            predicted = shifted_plan.x.copy()
        else:
            self._plan = None  # start cold when the next solve succeeds
            self._shifted_steps = 0
            status = "hover"
            command = self.u_trim.copy()
            predicted = None
        self._last_command = command
        return ControlStep(
            rotor_command=command,
            status=status,
            iterations=iterations,
            solve_time_s=seconds,
            state_estimate=state,
            disturbance_estimate=self._disturbance_report(),
            predicted_states=predicted,
        )


def make_nmpc_controller(config: Config) -> NonlinearMpc:
    """The NMPC of `config.nmpc` on `config.vehicle`, at the autopilot's sample time."""
    return NonlinearMpc(
        config.vehicle, config.nmpc, config.autopilot.sample_time_s, config.estimator, filter_noise(config)
    )
