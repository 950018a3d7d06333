"""One linear MPC for one subsystem (x, y, z or yaw): the report's problem 13 in delta form.

With dx = x - x_s and du = u - u_s around the steady-state target (x_s, u_s):

    minimise   sum_{k<N} dx_k' Q dx_k + R du_k^2 + dx_N' P dx_N
    subject to dx_{k+1} = A dx_k + B du_k,  dx_0 = x - x_s
               u_min <= u_s + du_k <= u_max                  k = 0..N-1
               |tilt(x_s + dx_k)| <= tilt_max                k = 1..N (never the initial state)
               dx_N in lambda X_f

P is the DARE solution and X_f the maximal positively invariant set of the LQR closed loop
inside the constraints around the origin. When the target moves the input box (a disturbance
makes u_s != 0), X_f is scaled by the largest lambda <= 1 that keeps it inside the shifted box:
a scaled invariant set of a linear loop is still invariant, so the terminal ingredients stay valid.

How it is solved, and why it is fast:
- The QP is condensed around the LQR law (du_k = K dx_k + c_k, the N corrections c are the only
  variables; see SubsystemMpc) and set up once; a step only changes the row bounds, which are
  affine in dx_0 and the target. Its Hessian is a multiple of the identity and its gradient is
  zero, so the QP is the least-norm point of a polytope.
- Before any solver runs the step checks, with one small matrix-vector product, whether c = 0
  (the LQR plan, the unconstrained optimum because P solves the DARE) satisfies every
  constraint. If it does, it *is* the QP's solution.
- Otherwise a dual active-set method solves it, warm-started from the previous working set
  shifted by one step (usually already optimal), exactly on its active set: DAQP (the default,
  `qp_solver="daqp"`, one workspace per subsystem set up once with the fixed rows, the bounds and
  the warm set written into it each step) or the hand-written Goldfarb-Idnani method of
  autopilot/dual_active_set.py (`"active-set"`, one Cholesky factorisation of at most N x N when
  the shifted set is optimal). If it does not converge in `active_set_max_iter` working-set
  changes or its final check fails, OSQP (set up once, polished) solves the same QP and the
  step's `solver` says "osqp-fallback". If it proves the QP infeasible, it solves it again with
  the state bounds beyond step 1 widened by `active_set_feasibility_tol` (1e-6: a QP infeasible
  by a measurement quantum is feasible to OSQP's eps_abs too); infeasible again, the soft QP
  runs. `qp_solver="osqp"` uses OSQP every time. On the QPs of the "MPC" path replay DAQP and the
  hand-written method agree to 1.3e-13; DAQP's tail is 5x shorter (`quadmpc bench lmpc`).
- A tilt bound of step 1 that no input in the box can meet is moved to what the full input
  reaches (see `_reachable_first_state_rows`): the common case of a quantum-infeasible QP, solved
  exactly instead of by a fallback.
- Fallback chain, never raising: nominal QP -> soft QP (OSQP; no terminal set, the state
  constraints relaxed by one slack per row with an exact L1 penalty) -> saturated LQR. The step
  says which law and which solver were used.

The tilt bound given to `design_subsystem_mpc` is the one planned with; the controller
(autopilot/linear_mpc.py) passes tilt_max_rad - tilt_margin_rad so the nonlinear plant, which the
linear model predicts imperfectly, stays within tilt_max_rad.
"""

from __future__ import annotations

import functools
import math
import time
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np
import osqp
import scipy.sparse as sp

from autopilot.control.dual_active_set import DaqpLeastNormQp, IntArray, LeastNormPolytopeQp, SenseFlags
from autopilot.control.steady_state_target import SteadyStateTarget, Target
from autopilot.control.terminal_set import Polytope, lqr_gain, lqr_terminal_set
from quadmpc.linearisation import DiscreteSubsystem
from quadmpc.vehicle import FloatArray

SubsystemLaw = Literal["optimal", "soft", "lqr"]
_INF = 1e30
_SOLVED = (osqp.SolverStatus.OSQP_SOLVED,)
_SOFT_ACCEPTED = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)

WorkingSet = tuple[tuple[int, ...], tuple[float, ...]]
"""A QP's active rows and their signs (+1 held at the lower bound, -1 at the upper), comparable."""


@dataclass(frozen=True)
class SolverSettings:
    """How the subsystem QPs are solved: a dual active-set method, with OSQP as its fallback."""

    qp_solver: Literal["active-set", "daqp", "osqp"] = "daqp"
    """daqp: the dual active-set method in DAQP (one workspace per subsystem, set up once);
    active-set: the same (Goldfarb-Idnani) hand-written in autopilot/dual_active_set.py; both
    warm-started from the previous working set shifted by one step and exact on their active set,
    OSQP running only if they do not converge; osqp: OSQP for the nominal QP every time. The
    active_set_* settings below apply to both active-set solvers (for DAQP: its primal_tol and
    iter_limit)."""
    active_set_tolerance: float = 1e-9
    """Bound violation the active-set solution may have, as a distance in c (a row's violation
    divided by the row's norm)."""
    active_set_max_iter: int = 400
    """Working-set changes per solve before the active-set method gives up and OSQP runs."""
    active_set_feasibility_tol: float = 1e-6
    """A QP the active-set method proves infeasible is solved again with its state rows beyond step
    1 and its terminal rows widened by this (rad on tilt rows), as OSQP accepts a violation of its
    eps_abs; only if that is infeasible too does the soft QP run. (Step 1 is never widened: an
    unreachable step-1 bound is moved exactly, so the widening cannot ratchet from step to step.)"""

    eps_abs: float = 1e-4
    """ADMM tolerance before the polish (the polish makes the answer exact on its active set)."""
    eps_rel: float = 1e-4
    refine_eps: float = 1e-7
    """Tolerance the solve continues to when the polish fails."""
    max_iter: int = 4000
    check_termination: int = 5
    """OSQP checks convergence every this many iterations (its default 25 wastes iterations on
    small warm-started problems)."""
    polishing: bool = True
    """Polish the ADMM solution on its active set: exact answers when a constraint is active."""
    explicit_shortcut: bool = True
    """Skip the solver when the unconstrained (LQR) optimum is feasible: it is then the QP optimum."""
    shift_warm_start: bool = True
    """Warm-start from the previous plan shifted by one step (else OSQP's last iterate)."""


@dataclass(frozen=True)
class SubsystemStep:
    """What one subsystem MPC decided at one step."""

    input: float
    """v, the subsystem input to apply (inside its box)."""
    status: SubsystemLaw
    """optimal: the nominal QP's optimum; soft: the soft QP; lqr: the saturated LQR."""
    iterations: int
    """Solver iterations summed over the QPs solved this step: working-set changes of the active-set
    method plus OSQP's iterations (0 when no solver ran)."""
    solve_time_s: float
    """The solvers' own time summed over the QPs solved this step: the active-set call timed
    around itself, OSQP's solve + polish by its own clock."""
    explicit: bool
    """True when the unconstrained optimum was feasible and used without running a solver."""
    target: Target
    predicted_states: FloatArray
    """(N + 1, n) predicted subsystem states (absolute, deviation-from-hover coordinates)."""
    predicted_inputs: FloatArray
    """(N,) predicted subsystem inputs."""
    detail: str = ""
    """Why a fallback happened (solver status, target infeasibility)."""
    solver: str = ""
    """What produced the plan: explicit (the LQR plan was feasible), active-set, daqp, osqp,
    osqp-fallback (OSQP after the active-set method or DAQP did not converge), or none."""


@dataclass(frozen=True)
class SubsystemMpcDesign:
    """The offline part of a subsystem MPC: gains, terminal ingredients, condensed matrices."""

    system: DiscreteSubsystem
    Q: FloatArray
    R: float
    horizon: int
    input_min: float
    input_max: float
    tilt_max: float | None
    K: FloatArray
    """(1, n) LQR gain, u = K x."""
    P: FloatArray
    """(n, n) DARE solution, the terminal cost."""
    terminal_set: Polytope | None
    B_P_B: float
    """B' P B: the Hessian of the prestabilised QP is 2 (R + B' P B) I."""
    state_rows: FloatArray = field(repr=False)
    """(s, n) state constraint rows (s = 0 or 2): state_rows x <= tilt bounds."""


def _condensed(A: FloatArray, B: FloatArray, N: int) -> tuple[FloatArray, FloatArray]:
    """Phi ((N+1) n, n) and Gamma ((N+1) n, N) with X = Phi dx_0 + Gamma U, X = [dx_0 .. dx_N]."""
    n = A.shape[0]
    Phi = np.zeros(((N + 1) * n, n))
    Gam = np.zeros(((N + 1) * n, N))
    power = np.eye(n)
    for k in range(N + 1):
        Phi[k * n : (k + 1) * n] = power
        power = A @ power
    for k in range(1, N + 1):
        for j in range(k):
            Gam[k * n : (k + 1) * n, j] = (Phi[(k - 1 - j) * n : (k - j) * n] @ B)[:, 0]
    return Phi, Gam


@functools.lru_cache(maxsize=32)
def _cached_terminal_set(
    A_bytes: bytes,
    B_bytes: bytes,
    K_bytes: bytes,
    n: int,
    state_rows_bytes: bytes,
    tilt_max: float,
    input_min: float,
    input_max: float,
) -> Polytope:
    # The LP iteration takes ~0.1 s per subsystem; controllers are rebuilt often in tests.
    A = np.frombuffer(A_bytes).reshape(n, n)
    B = np.frombuffer(B_bytes).reshape(n, 1)
    K = np.frombuffer(K_bytes).reshape(1, n)
    rows = np.frombuffer(state_rows_bytes).reshape(-1, n)
    return lqr_terminal_set(A, B, K, rows, np.full(rows.shape[0], tilt_max), input_min, input_max)


def design_subsystem_mpc(
    system: DiscreteSubsystem,
    Q: FloatArray,
    R: float,
    horizon: int,
    input_min: float,
    input_max: float,
    tilt_max: float | None,
    use_terminal_set: bool = True,
) -> SubsystemMpcDesign:
    """LQR gain, DARE terminal cost and (optionally) the maximal invariant terminal set."""
    A, B = system.A, system.B
    n = system.n_states
    Q = np.asarray(Q, dtype=float)
    K, P = lqr_gain(A, B, Q, np.array([[float(R)]]))
    c = system.spec.constrained_state
    if c is not None and tilt_max is not None:
        e = np.zeros(n)
        e[c] = 1.0
        state_rows = np.vstack([e, -e])
    else:
        state_rows = np.zeros((0, n))
        tilt_max = None
    terminal = None
    if use_terminal_set:
        terminal = _cached_terminal_set(
            np.ascontiguousarray(A).tobytes(),
            np.ascontiguousarray(B).tobytes(),
            np.ascontiguousarray(K).tobytes(),
            n,
            np.ascontiguousarray(state_rows).tobytes(),
            float(tilt_max or 0.0),
            float(input_min),
            float(input_max),
        )
    return SubsystemMpcDesign(
        system=system,
        Q=Q,
        R=float(R),
        horizon=int(horizon),
        input_min=float(input_min),
        input_max=float(input_max),
        tilt_max=tilt_max,
        K=K,
        P=P,
        terminal_set=terminal,
        B_P_B=float((B.T @ P @ B)[0, 0]),
        state_rows=state_rows,
    )


def paired_rows(H: FloatArray, h: FloatArray) -> tuple[FloatArray, FloatArray, FloatArray]:
    """Rewrite one-sided rows H x <= h as two-sided rows lower <= G x <= upper.

    A row whose negation is also present becomes one row with both bounds, which halves the
    rows of a symmetric polytope (and OSQP's work per iteration). Returns (G, lower, upper);
    an unpaired row has lower = -inf.
    """
    H = np.atleast_2d(np.asarray(H, dtype=float))
    h = np.ravel(np.asarray(h, dtype=float))
    used = np.zeros(len(h), dtype=bool)
    rows, lower, upper = [], [], []
    for i in range(len(h)):
        if used[i]:
            continue
        used[i] = True
        match = [j for j in range(i + 1, len(h)) if not used[j] and np.allclose(H[j], -H[i], atol=1e-12)]
        rows.append(H[i])
        upper.append(h[i])
        if match:
            used[match[0]] = True
            lower.append(-h[match[0]])
        else:
            lower.append(-np.inf)
    n = H.shape[1]
    return (np.array(rows).reshape(-1, n), np.array(lower), np.array(upper))


class SubsystemMpc:
    """The online part: two OSQP problems (nominal and soft) built once, updated every step.

    The decision variables are not the inputs but their corrections to the LQR law,
    du_k = K dx_k + c_k. Because P solves the DARE, the cost is then exactly
    dx_0' P dx_0 + (R + B' P B) sum_k c_k^2: the Hessian is a multiple of the identity, the
    gradient is zero for every dx_0, and only the constraint bounds change from step to step.
    (The plain condensed Hessian in du has a condition number near 1e8 on the x subsystem.)

    OSQP runs at a moderate tolerance and polishes its answer on the active set it found, which
    makes the answer exact whenever the polish succeeds; when it does not, the same solve goes on
    at the tight tolerance from where it stopped.
    """

    def __init__(
        self,
        design: SubsystemMpcDesign,
        solver: SolverSettings = SolverSettings(),
        soft_penalty: float = 1e6,
        disturbance_input: FloatArray | None = None,
    ) -> None:
        self.design = design
        self.solver = solver
        sysm = design.system
        A, B = sysm.A, sysm.B
        n, N = sysm.n_states, design.horizon
        self.n, self.N = n, N
        n_state_rows = design.state_rows.shape[0]
        self.target_problem = SteadyStateTarget(
            A,
            B,
            sysm.C,
            design.input_min,
            design.input_max,
            state_rows=design.state_rows if n_state_rows else None,
            state_bounds=np.full(n_state_rows, design.tilt_max or 0.0),
            B_d=disturbance_input,
        )

        A_cl = A + B @ design.K
        # X = [dx_0 .. dx_N] = Phi dx_0 + Gam c;  U = [du_0 .. du_{N-1}] = Ku_x dx_0 + Ku_c c
        Phi, Gam = _condensed(A_cl, B, N)
        K_blocks = sp.block_diag([design.K] * N).toarray()
        self._Phi, self._Gam = Phi, Gam
        self._Ku_x = K_blocks @ Phi[: N * n]
        self._Ku_c = K_blocks @ Gam[: N * n] + np.eye(N)

        # QP rows in c and their dx_0 sensitivity: [inputs (N); state rows (k = 1..N); terminal].
        self._state_G: FloatArray
        self._state_G, _, _ = (
            paired_rows(design.state_rows, np.ones(n_state_rows)) if n_state_rows else (np.zeros((0, n)), None, None)
        )
        rows_c, rows_x = [self._Ku_c], [self._Ku_x]
        for k in range(1, N + 1):
            if self._state_G.shape[0]:
                rows_c.append(self._state_G @ Gam[k * n : (k + 1) * n])
                rows_x.append(self._state_G @ Phi[k * n : (k + 1) * n])
        term = design.terminal_set
        if term is not None:
            self._term_G, self._term_lo, self._term_hi = paired_rows(term.H, term.h)
            rows_c.append(self._term_G @ Gam[N * n :])
            rows_x.append(self._term_G @ Phi[N * n :])
        self._n_state = N * self._state_G.shape[0]
        self._n_term = 0 if term is None else self._term_G.shape[0]
        A_nom = np.vstack(rows_c)
        self._rows_x = np.vstack(rows_x)  # row values of the LQR plan (c = 0) per unit dx_0
        self._m = A_nom.shape[0]
        self._A_nom = A_nom
        hessian = 2.0 * float(design.R + design.B_P_B)
        # The step-1 state rows depend on c_0 alone (row N + j = g_j c_0); the first input row is c_0.
        first = A_nom[N : N + self._state_G.shape[0]]
        assert np.allclose(first[:, 1:], 0.0) and np.allclose(A_nom[0], np.eye(N)[0])
        self._first_state_gain = first[:, 0].copy()
        self._widening = np.ones(A_nom.shape[0])  # which rows the feasibility tolerance widens
        self._widening[: N + self._state_G.shape[0]] = 0.0
        self._active_set: LeastNormPolytopeQp | DaqpLeastNormQp = (
            DaqpLeastNormQp if solver.qp_solver == "daqp" else LeastNormPolytopeQp
        )(A_nom, tolerance=solver.active_set_tolerance, max_iter=solver.active_set_max_iter)
        self._shift_map = self._working_set_shift()
        self._nominal = osqp.OSQP()
        self._nominal.setup(
            sp.csc_matrix(hessian * np.eye(N)),
            np.zeros(N),
            sp.csc_matrix(A_nom),
            -np.full(self._m, _INF),
            np.full(self._m, _INF),
            **self._osqp_settings(),
        )

        # Soft QP: variables [c; s]. The terminal set is dropped (its cost stays): from far away it
        # is what makes the problem infeasible, and relaxing it competes with the tilt bound, which
        # matters more. Each state row gets its own slack, widening it on both sides, with an L1
        # penalty; the penalty is exact: when the nominal rows are feasible and the weight exceeds
        # their multipliers, the soft QP keeps them. (One slack for all rows, an L-infinity
        # relaxation, needs a weight above the *sum* of the multipliers, which OSQP then cannot
        # solve accurately.)
        self._slacks = ns = self._n_state
        e = np.eye(ns)
        state_rows = A_nom[N : N + ns]
        blocks = [
            np.hstack([A_nom[:N], np.zeros((N, ns))]),
            np.hstack([state_rows, -e]),  # row - s <= hi
            np.hstack([state_rows, e]),  # row + s >= lo
            np.hstack([np.zeros((ns, N)), e]),
        ]
        A_soft = np.vstack(blocks)
        P_soft = np.zeros((N + ns, N + ns))
        P_soft[:N, :N] = hessian * np.eye(N)
        # A quadratic term as large as the linear one: ADMM converges on it, the L1 part stays exact.
        P_soft[N:, N:] = 2.0 * float(soft_penalty) * np.eye(ns)
        self._soft_m = A_soft.shape[0]
        self._soft = osqp.OSQP()
        self._soft.setup(
            sp.csc_matrix(P_soft),
            np.concatenate([np.zeros(N), np.full(ns, float(soft_penalty))]),
            sp.csc_matrix(A_soft),
            -np.full(self._soft_m, _INF),
            np.full(self._soft_m, _INF),
            **self._osqp_settings(),
        )
        self._cached_target_key: Target | None = None
        self._target_key: tuple[float, ...] | None = None
        self._target_value: Target | None = None
        # One product gives the whole plan: [X; U] = plan_map [dx_0; c].
        self._plan_map = np.vstack([np.hstack([Phi, Gam]), np.hstack([self._Ku_x, self._Ku_c])])
        self._plan_map_x = np.ascontiguousarray(self._plan_map[:, :n])
        first_input = (N + 1) * n  # the plan's row of the first input (deviation from the target's)
        self._input_row_x = self._plan_map[first_input, :n].copy()
        self._input_row_c = self._plan_map[first_input, n:].copy()
        self._cached_bounds: tuple[FloatArray, FloatArray] | None = None
        self.margins_wanted = False
        """Whether a step records `last_margins` and `last_affine` (a feedback law is being prepared)."""
        self.last_affine: tuple[FloatArray, FloatArray, float] | None = None
        """The last recording step's QP bounds (lower, upper) and the input's part without c (the
        target's input plus the LQR plan's first input): affine in the state, for `quick_input`."""
        self.last_margins: tuple[WorkingSet, FloatArray] | None = None
        """The last step's working set and optimality margins (`_optimality_margins`);
        None when it did not record them, or its answer came from anything but an exact solve."""
        self.reset()

    def _osqp_settings(self) -> dict[str, Any]:
        return dict(
            verbose=False,
            eps_abs=self.solver.eps_abs,
            eps_rel=self.solver.eps_rel,
            max_iter=self.solver.max_iter,
            check_termination=self.solver.check_termination,
            polishing=self.solver.polishing,
            warm_starting=True,
        )

    def _working_set_shift(self) -> IntArray:
        """Row i of this step's plan -> the row that constrains the same thing one step later
        (-1: none), for warm-starting the active-set method: inputs and tilt rows move one step
        earlier, the terminal rows stay."""
        N = self.N
        per_step = self._state_G.shape[0]
        shift = np.full(self._m, -1, dtype=int)
        shift[1:N] = np.arange(N - 1)
        for j in range(1, N):  # state rows of step k = j + 1 become those of step j
            shift[N + j * per_step : N + (j + 1) * per_step] = N + (j - 1) * per_step + np.arange(per_step)
        start = N + self._n_state
        shift[start:] = np.arange(start, self._m)
        return shift

    STEP_STATE = (
        "_target_key",
        "_target_value",
        "_cached_target_key",
        "_cached_bounds",
        "_lam",
        "_last_working_set",
        "_last_nominal",
        "_last_soft",
        "_nominal_status",
    )
    """What a step writes for the steps after it (its caches and warm starts): saved and restored
    around the trial steps that prepare a feedback law (autopilot/control/linear_mpc.py). The
    solvers' workspaces are not in it: DAQP's working set is written from the warm start at every
    solve, and OSQP is warm-started explicitly from `_last_nominal` and `_last_soft`."""

    def reset(self) -> None:
        """Forget warm starts."""
        self._last_working_set: tuple[IntArray, FloatArray] | None = None
        self._last_nominal: tuple[FloatArray, FloatArray] | None = None
        self._last_soft: tuple[FloatArray, FloatArray] | None = None
        self._nominal.warm_start(x=np.zeros(self.N), y=np.zeros(self._m))
        self._soft.warm_start(x=np.zeros(self.N + self._slacks), y=np.zeros(self._soft_m))

    @property
    def qp_rows(self) -> FloatArray:
        """(m, N) the nominal QP's rows in c (inputs, state rows of steps 1..N, terminal rows):
        lower <= qp_rows c <= upper, for building another solver on the same QPs (the benchmark)."""
        return self._A_nom

    def warm_sense(self, warm: WorkingSet) -> SenseFlags:
        """A working set as DAQP's sense flags (for `quick_input`; empty for the hand-written method)."""
        if not isinstance(self._active_set, DaqpLeastNormQp):
            return np.zeros(0, dtype=np.int32)
        return self._active_set.sense_flags(np.asarray(warm[0], dtype=np.intp), np.asarray(warm[1], dtype=float))

    def quick_input(
        self, lower: FloatArray, upper: FloatArray, free: float, warm: WorkingSet, sense: SenseFlags
    ) -> float | None:
        """The input for these QP bounds and the input's part without c (`last_affine`): one solve
        of the active-set solver from `warm` (DAQP: from its `sense` flags, as `warm_sense` made
        them), no target, plan or bookkeeping: the feedback law's exact path where its active sets
        changed. None unless solved; pure but for the solver's workspace, which every solve
        rewrites."""
        qp = self._active_set
        tolerance = self.solver.active_set_feasibility_tol
        if isinstance(qp, DaqpLeastNormQp):
            c, status = qp.solve_from(lower, upper, sense)
            if status == "infeasible" and tolerance > 0.0:
                # As the step: infeasible by a rounding quantum, widened by as little as that.
                widen = self._widening * tolerance
                c, status = qp.solve_from(lower - widen, upper + widen, np.zeros_like(sense))
        else:
            rows, signs = np.asarray(warm[0], dtype=np.intp), np.asarray(warm[1], dtype=float)
            res = qp.solve(lower, upper, rows, signs)
            if res.status == "infeasible" and tolerance > 0.0:
                widen = self._widening * tolerance
                res = qp.solve(lower - widen, upper + widen, rows, signs)
            c, status = res.x, res.status
        if status != "solved":
            return None
        d = self.design
        return min(max(free + float(self._input_row_c @ c), d.input_min), d.input_max)

    def _optimality_margins(
        self,
        lo_c: FloatArray,
        hi_c: FloatArray,
        c: FloatArray,
        rows: IntArray,
        signs: FloatArray,
        lam: FloatArray,
        adjusted: bool,
    ) -> tuple[WorkingSet, FloatArray]:
        """The working set, and how far this QP's answer is from changing its active set: 2m numbers
        that are all >= 0 exactly when (c, the working set) satisfy the KKT conditions, each row's
        slack to its lower and to its upper bound, with the multiplier in place of the slack of a
        bound it is held at. Inside an affine region of the MPC they are affine in the state, so a feedback law
        can carry them (`prepare_feedback`). A margin of -inf where the law would not be exact: a
        terminal row held while lambda < 1 (lambda is a minimum of the target's margins, not
        affine in it), and where the step `adjusted` its bounds (a step-1 bound out of reach, a
        QP widened by its feasibility tolerance: not affine either)."""
        working_set = (tuple(rows.tolist()), tuple(signs.tolist()))
        if adjusted or (self._lam < 1.0 and np.any(rows >= self.N + self._n_state)):
            return working_set, np.array([-np.inf])  # never met: the QP is re-solved there
        v = self._A_nom @ c
        below, above = v - lo_c, hi_c - v
        lower = signs > 0
        below[rows[lower]] = lam[lower]
        above[rows[~lower]] = lam[~lower]
        return working_set, np.concatenate([below, above])

    @property
    def terminal_scale(self) -> float:
        """lambda of the last target: the terminal constraint is dx_N in lambda X_f."""
        return self._lam

    def _target_bounds(self, target: Target) -> tuple[FloatArray, FloatArray]:
        """Lower and upper bounds of the QP rows at dx_0 = 0 for this target.

        Cached: the target only changes when the reference or the disturbance estimate does.
        """
        if target is self._cached_target_key and self._cached_bounds is not None:
            return self._cached_bounds
        d = self.design
        N = self.N
        du_lo, du_hi = d.input_min - target.input, d.input_max - target.input
        lo, hi = [np.full(N, du_lo)], [np.full(N, du_hi)]
        # The largest lambda with lambda X_f inside the shifted constraints (X_f was built with
        # every right-hand side > 0 around the origin).
        lam = min(1.0, du_hi / d.input_max, du_lo / d.input_min)
        if self._n_state:
            tilt_max = d.tilt_max
            assert tilt_max is not None  # state rows exist only with a tilt bound (design_subsystem_mpc)
            at_target = self._state_G @ target.state
            lo.append(np.tile(-tilt_max - at_target, N))
            hi.append(np.tile(tilt_max - at_target, N))
            lam = min(lam, float(np.min(tilt_max - np.abs(at_target))) / tilt_max)
        lam = max(lam, 0.0)
        if self._n_term:
            # A one-sided row of X_f keeps its infinite side: at lambda = 0 (the target on an
            # input bound) 0 x inf would be NaN, and a NaN bound is no constraint a solver knows.
            for out, rows in ((lo, self._term_lo), (hi, self._term_hi)):
                scaled = rows.copy()
                finite = np.isfinite(rows)
                scaled[finite] *= lam
                out.append(scaled)
        self._lam = lam
        bounds = (np.concatenate(lo), np.concatenate(hi))
        self._cached_target_key, self._cached_bounds = target, bounds
        return bounds

    def _target(self, reference: float, disturbance: float | FloatArray) -> Target:
        """The steady-state target, reused while the reference and the disturbance stay the same
        (hover, regulation, the yaw and y parts of the "MPC" path). Raises ValueError when either
        is not finite."""
        if isinstance(disturbance, float):  # numpy's float64 too
            key: tuple[float, ...] = (float(reference), disturbance)
        else:
            key = (float(reference), *np.ravel(disturbance).tolist())
        if key != self._target_key:
            if not all(map(math.isfinite, key)):
                raise ValueError("non-finite reference or disturbance")
            self._target_key, self._target_value = key, self.target_problem.solve(reference, disturbance)
        target = self._target_value
        assert target is not None  # set together with _target_key, which is not None here
        return target

    def _reachable_first_state_rows(self, lo_c: FloatArray, hi_c: FloatArray, details: list[str]) -> None:
        """Move a state bound of step 1 that no input in the box can meet to the nearest value one
        can (in place), so the QP stays feasible.

        The state at step 1 depends on the first input alone: row N (+ j) is g_j c_0 and the first
        input row is c_0 itself. After a plan that rode the tilt bound while braking at full input,
        the next measurement can put that bound out of reach by a rounding or measurement quantum
        (1.7e-9 rad seen through MAVLink's float32 angles): the exact QP is infeasible, and the
        soft QP would be a needless fallback. The bound then becomes what the full input reaches,
        which is also what the soft QP's exact penalty would choose.
        """
        c_lo, c_hi = lo_c[0], hi_c[0]
        for j in range(self._state_G.shape[0]):
            row = self.N + j
            g = self._first_state_gain[j]
            reach_lo, reach_hi = sorted((g * c_lo, g * c_hi))
            if reach_hi < lo_c[row]:
                details.append(f"step-1 state bound out of reach by {lo_c[row] - reach_hi:.3g}: moved to it")
                lo_c[row] = reach_hi
            elif reach_lo > hi_c[row]:
                details.append(f"step-1 state bound out of reach by {reach_lo - hi_c[row]:.3g}: moved to it")
                hi_c[row] = reach_lo

    def step(self, state: FloatArray, reference: float, disturbance: float | FloatArray = 0.0) -> SubsystemStep:
        """The input for the measured or estimated subsystem state (n,) and the output reference
        (m or rad); `disturbance` is the estimated input disturbance d (input units). Never raises."""
        try:
            target = self._target(reference, disturbance)
            dx0 = np.asarray(state, dtype=float).reshape(self.n) - target.state
            if not np.isfinite(dx0).all():
                raise ValueError("non-finite state")
        except (ValueError, TypeError) as exc:
            return self._hold(f"bad input: {exc}")
        lo, hi = self._target_bounds(target)
        offsets = self._rows_x @ dx0  # the row values of the LQR plan (c = 0)
        lo_c, hi_c = lo - offsets, hi - offsets
        details: list[str] = []
        if self._n_state:
            self._reachable_first_state_rows(lo_c, hi_c, details)
        if self.margins_wanted:
            self.last_affine = (lo_c.copy(), hi_c.copy(), target.input + float(self._input_row_x @ dx0))

        self.last_margins = None
        if self.solver.explicit_shortcut and target.feasible and lo_c.max() <= 0.0 and hi_c.min() >= 0.0:
            self._last_working_set = None
            if self.margins_wanted:
                held, none = np.zeros(0, dtype=np.intp), np.zeros(0)
                self.last_margins = self._optimality_margins(
                    lo_c, hi_c, np.zeros(self.N), held, none, none, bool(details)
                )
            return self._result(
                target,
                dx0,
                np.zeros(self.N),
                "optimal",
                0,
                0.0,
                explicit=True,
                solver="explicit",
                detail="; ".join(details),
            )

        iterations, solve_time = 0, 0.0
        nominal_infeasible = False
        if not target.feasible:
            details.append(f"target: {target.reason}")
        elif self.solver.qp_solver != "osqp":
            name = self.solver.qp_solver
            tic = time.perf_counter()
            warm = self._last_working_set
            res_as = self._active_set.solve(lo_c, hi_c, *(warm if warm is not None else (None, None)))
            iterations += res_as.iterations
            if res_as.status == "infeasible" and self.solver.active_set_feasibility_tol > 0.0:
                # Infeasible by a rounding or measurement quantum (3.4e-9 rad on a step-2 tilt row
                # seen through MAVLink) is feasible to OSQP's eps_abs: widen as little as that.
                # Warm-started from the set the hand-written method ended on (DAQP reports none
                # when infeasible: from this step's warm start).
                widen = self._widening * self.solver.active_set_feasibility_tol
                again = (res_as.active_rows, res_as.active_signs) if name == "active-set" else warm
                res_as = self._active_set.solve(lo_c - widen, hi_c + widen, *(again or (None, None)))
                iterations += res_as.iterations
                if res_as.status == "solved":
                    details.append(
                        f"nominal QP infeasible by < {self.solver.active_set_feasibility_tol:g}: "
                        "state bounds beyond step 1 widened by that"
                    )
                nominal_infeasible = res_as.status == "infeasible"
            solve_time += time.perf_counter() - tic
            if res_as.status == "solved":
                shifted = self._shift_map[res_as.active_rows]
                keep = shifted >= 0
                self._last_working_set = (shifted[keep], res_as.active_signs[keep])
                if self.margins_wanted:
                    self.last_margins = self._optimality_margins(
                        lo_c,
                        hi_c,
                        res_as.x,
                        res_as.active_rows,
                        res_as.active_signs,
                        res_as.multipliers,
                        bool(details),
                    )
                return self._result(
                    target,
                    dx0,
                    res_as.x,
                    "optimal",
                    iterations,
                    solve_time,
                    solver=name,
                    detail="; ".join(details),
                )
            self._last_working_set = None
            why = f" ({res_as.detail})" if res_as.detail else ""
            details.append(f"nominal QP: {'active set' if name == 'active-set' else name} {res_as.status}{why}")
        if target.feasible and not nominal_infeasible:
            self._nominal.update(l=lo_c, u=hi_c)
            res, its, t = self._solve(self._nominal, self._last_nominal, self.N, accept=_SOLVED)
            iterations += its
            solve_time += t
            osqp_name = "osqp" if self.solver.qp_solver == "osqp" else "osqp-fallback"
            if res is not None:
                self._last_nominal = (res.x.copy(), res.y.copy())
                return self._result(
                    target, dx0, res.x, "optimal", iterations, solve_time, solver=osqp_name, detail="; ".join(details)
                )
            self._last_nominal = None
            details.append(f"nominal QP: {self._nominal_status}")

        s_lo, s_hi = [lo_c[: self.N]], [hi_c[: self.N]]
        if self._slacks:
            rows = slice(self.N, self.N + self._slacks)
            s_lo += [np.full(self._slacks, -_INF), lo_c[rows]]
            s_hi += [hi_c[rows], np.full(self._slacks, _INF)]
        s_lo.append(np.zeros(self._slacks))
        s_hi.append(np.full(self._slacks, _INF))
        self._soft.update(l=np.concatenate(s_lo), u=np.concatenate(s_hi))
        res, its, t = self._solve(self._soft, self._last_soft, self.N + self._slacks, accept=_SOFT_ACCEPTED)
        iterations += its
        solve_time += t
        if res is not None:
            self._last_soft = (res.x.copy(), res.y.copy())
            return self._result(
                target, dx0, res.x[: self.N], "soft", iterations, solve_time, detail="; ".join(details), solver="osqp"
            )
        self._last_soft = None
        details.append(f"soft QP: {self._nominal_status}")
        return self._result(
            target, dx0, np.zeros(self.N), "lqr", iterations, solve_time, detail="; ".join(details), solver="none"
        )

    def _solve(
        self, problem: osqp.OSQP, last: tuple[FloatArray, FloatArray] | None, n_var: int, accept: tuple[Any, ...]
    ) -> tuple[Any | None, int, float]:  # osqp's result (osqp ships no types)
        """Warm-start, solve, and refine when the polish failed. Returns (result or None, its, s)."""
        if self.solver.shift_warm_start:
            if last is None:
                problem.warm_start(x=np.zeros(n_var))
            else:
                # The previous plan shifted by one step (c_k -> c_{k+1}, then 0), duals as they were.
                x, y = last
                shifted = x.copy()
                shifted[: self.N - 1] = x[1 : self.N]
                shifted[self.N - 1] = 0.0
                problem.warm_start(x=shifted, y=y)
        res = problem.solve(raise_error=False)
        iterations = res.info.iter
        solve_time = res.info.solve_time + res.info.polish_time
        if (
            self.solver.polishing
            and res.info.status_val in accept
            and res.info.status_polish != 1
            and self.solver.refine_eps < self.solver.eps_abs
        ):
            # The polish could not confirm the active set: finish the ADMM at the tight tolerance.
            problem.update_settings(eps_abs=self.solver.refine_eps, eps_rel=self.solver.refine_eps)
            res = problem.solve(raise_error=False)
            problem.update_settings(eps_abs=self.solver.eps_abs, eps_rel=self.solver.eps_rel)
            iterations += res.info.iter
            solve_time += res.info.solve_time + res.info.polish_time
        self._nominal_status = res.info.status
        ok = res.info.status_val in accept and res.x is not None and np.all(np.isfinite(res.x))
        return (res if ok else None), iterations, solve_time

    def _hold(self, detail: str) -> SubsystemStep:
        """Zero input when the step got unusable input (a non-finite state or reference)."""
        N = self.N
        target = Target(state=np.zeros(self.n), input=0.0, feasible=False, reason=detail)
        return SubsystemStep(
            input=0.0,
            status="lqr",
            iterations=0,
            solve_time_s=0.0,
            explicit=False,
            target=target,
            predicted_states=np.zeros((N + 1, self.n)),
            predicted_inputs=np.zeros(N),
            detail=detail,
            solver="none",
        )

    def _result(
        self,
        target: Target,
        dx0: FloatArray,
        c: FloatArray,
        status: SubsystemLaw,
        iterations: int,
        solve_time: float,
        explicit: bool = False,
        detail: str = "",
        solver: str = "",
    ) -> SubsystemStep:
        d = self.design
        n_x = (self.N + 1) * self.n
        plan = self._plan_map_x @ dx0 if explicit else self._plan_map @ np.concatenate([dx0, c])
        U = plan[n_x:]
        if status == "lqr":
            U = np.clip(U, d.input_min - target.input, d.input_max - target.input)  # the saturated LQR
        v = min(max(target.input + float(U[0]), d.input_min), d.input_max)
        states = plan[:n_x].reshape(self.N + 1, self.n) + target.state
        return SubsystemStep(
            input=v,
            status=status,
            iterations=int(iterations),
            solve_time_s=float(solve_time),
            explicit=explicit,
            target=target,
            predicted_states=states,
            predicted_inputs=target.input + U,
            detail=detail,
            solver=solver,
        )
