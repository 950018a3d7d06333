"""The NMPC's QP condensed onto its input steps, and solved by DAQP's dual active-set method.

The multiple-shooting QP of one SQP iteration (autopilot.control.nmpc.MultipleShootingQp) has the
state steps dx_0..dx_N and the input steps du_0..du_{N-1} as variables, tied by the linearised
dynamics dx_{k+1} = A_k dx_k + B_k du_k + c_k with dx_0 fixed. Eliminating the states leaves a
dense QP in du alone (4 N = 160 variables at N = 40), which an active-set method solves exactly,
in a number of iterations set by how many bounds change, where OSQP's ADMM needs thousands of
iterations on the same QP when the vehicle is far from hover (the recovery's righting steps).

Condensing, with the state trajectory dx = g + Gamma du (g: the free response from dx_0 and the
gaps c_k; Gamma[k] the map from du to dx_k, block lower triangular) and the stage cost
1/2 dx'Q_k dx + du'S_k dx + 1/2 du'R_k du + q_k'dx + r_k'du (S_k and the curvature part of Q_k,
R_k from the exact Hessian's blocks), costs O(N^2) small products by two recursions, never the
(12 N x 4 N) product Gamma'Q Gamma:

    P_N = Q_N,  P_k = Q_k + A_k' P_{k+1} A_k                  (the cost-to-go of a state step)
    lam_N = Q_N g_N + q_N,  lam_k = Q_k g_k + q_k + A_k' lam_{k+1}
    H[i, i] = R_i + B_i' P_{i+1} B_i
    H[i, j] = (S_i + B_i' P_{i+1} A_i) Gamma[i][:, j]          (i > j)
    f_i = r_i + S_i g_i + B_i' lam_{i+1}

The trust region on roll and pitch becomes rows of Gamma (general constraints); the input box
stays DAQP's simple bounds. The multipliers of the sparse QP (OSQP's sign convention: P z + q +
A' y = 0) are recovered by the adjoint recursion, so the exact Hessian's curvature and an OSQP
iteration after this one read the same y as after an OSQP solve.

Pure numerics: arrays in, arrays out.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Final, Literal

import daqp
import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

_DAQP_ACTIVE: Final = 1
"""DAQP's sense bit: the constraint is in the working set (a warm start)."""
_DAQP_LOWER: Final = 2
"""DAQP's sense bit: ... at its lower bound."""

CondensedStatus = Literal["solved", "infeasible", "failed"]


@dataclass(frozen=True)
class StageCosts:
    """The QP's cost, stage by stage, in the sparse QP's variables.

    state_hessian (N+1, 12, 12): Q_k (node 0's does not matter: dx_0 is fixed);
    cross (N, 4, 12): S_k, the term du_k' S_k dx_k (zero with Gauss-Newton);
    input_hessian (N, 4, 4): R_k; state_linear (N+1, 12): q_k; input_linear (N, 4): r_k.
    """

    state_hessian: FloatArray
    cross: FloatArray
    input_hessian: FloatArray
    state_linear: FloatArray
    input_linear: FloatArray


@dataclass(frozen=True)
class CondensedSolution:
    """One condensed solve: the steps, the sparse QP's multipliers, DAQP's working set."""

    status: CondensedStatus
    dx: FloatArray
    """(N+1, 12) state steps (dx_0 the fixed one)."""
    du: FloatArray
    """(N, 4) input steps."""
    y: FloatArray
    """The sparse QP's multipliers in its row order: dx_0's row, the N dynamics rows (12 each),
    the input box (4 N), the trust region (2 N)."""
    working_set: NDArray[np.int32]
    """DAQP's sense flags at the solution (bounds then trust rows): a warm start once shifted."""
    iterations: int
    detail: str = ""


_EXITFLAGS: Final = {
    -1: "infeasible",
    -2: "cycling",
    -3: "unbounded",
    -4: "iteration limit",
    -5: "not positive definite",
    -6: "overdetermined initial working set",
}


class CondensedQp:
    """The condensed QP of a horizon of N stages with n_x states and n_u inputs, on one DAQP workspace.

    `trust_states`: the state indices whose steps are bounded by the trust region at nodes 1..N
    (the sparse QP's rows, in its order: node by node, these states in turn).
    """

    def __init__(
        self,
        horizon: int,
        n_x: int,
        n_u: int,
        trust_states: tuple[int, ...],
        primal_tolerance: float = 1e-9,
        max_iter: int | None = None,
    ) -> None:
        self.horizon, self.n_x, self.n_u = horizon, n_x, n_u
        self.trust_states = np.asarray(trust_states, dtype=np.intp)
        self.n_var = n_u * horizon
        self.n_trust = len(trust_states) * horizon
        self.n_con = self.n_var + self.n_trust
        self.primal_tolerance = float(primal_tolerance)
        self.max_iter = int(max_iter) if max_iter is not None else 4 * self.n_con + 10
        # Node k's state step as an affine map of du: [g_k | Gamma[k]] (Gamma[0] = 0).
        self._response = np.zeros((horizon + 1, n_x, 1 + self.n_var))

    def cold_working_set(self) -> NDArray[np.int32]:
        return np.zeros(self.n_con, dtype=np.int32)

    def shifted_working_set(self, working_set: NDArray[np.int32], steps: int) -> NDArray[np.int32]:
        """The working set of a plan moved `steps` stages on: each stage's flags from `steps`
        stages later, the new tail stages inactive."""
        n, nu, nt = self.horizon, self.n_u, len(self.trust_states)
        steps = min(max(steps, 0), n)
        bounds = working_set[: self.n_var].reshape(n, nu)
        trust = working_set[self.n_var :].reshape(n, nt)
        shifted = np.zeros_like(working_set)
        shifted[: nu * (n - steps)] = bounds[steps:].ravel()
        shifted[self.n_var : self.n_var + nt * (n - steps)] = trust[steps:].ravel()
        return shifted

    def solve(
        self,
        a: FloatArray,
        b: FloatArray,
        gaps: FloatArray,
        dx0: FloatArray,
        costs: StageCosts,
        du_lower: FloatArray,
        du_upper: FloatArray,
        trust_radius: float,
        working_set: NDArray[np.int32] | None = None,
    ) -> CondensedSolution:
        """The QP along the linearisation a (N, 12, 12), b (N, 12, 4), gaps c (N, 12), from dx_0.

        Bounds du_lower <= du <= du_upper (N, 4), |dx_k[trust_states]| <= trust_radius at nodes
        1..N. Warm-started from `working_set` (DAQP sense flags), repeated cold if that fails.
        Never raises on a bad QP: its status says what happened.
        """
        n, nx, nu = self.horizon, self.n_x, self.n_u
        # Column 0 of `response` is g, the free response; columns 1.. are Gamma (zero from column
        # 1 + n_u k on at node k, so only the filled part is multiplied): one product a node.
        response = self._response
        response[0, :, 0] = dx0
        for k in range(n):
            width = 1 + nu * k
            np.matmul(a[k], response[k, :, :width], out=response[k + 1, :, :width])
            response[k + 1, :, 0] += gaps[k]
            response[k + 1, :, width : width + nu] = b[k]
        g = response[:, :, 0]
        gamma = response[:, :, 1:]

        # The cost-to-go P_k and the adjoint lam_k, backwards (P_{N+1} = 0, lam_{N+1} = 0).
        q_hess = costs.state_hessian
        state_grad = np.einsum("kab,kb->ka", q_hess, g) + costs.state_linear
        cost_to_go = np.empty((n + 1, nx, nx))
        adjoint = np.empty((n + 1, nx))
        cost_to_go[n] = q_hess[n]
        adjoint[n] = state_grad[n]
        for i in range(n - 1, 0, -1):
            a_t = a[i].T
            cost_to_go[i] = q_hess[i] + a_t @ cost_to_go[i + 1] @ a[i]
            adjoint[i] = state_grad[i] + a_t @ adjoint[i + 1]
        b_t = b.transpose(0, 2, 1)
        bp = np.matmul(b_t, cost_to_go[1:])  # B_i' P_{i+1}
        diag_blocks = costs.input_hessian + np.matmul(bp, b)
        couplings = costs.cross + np.matmul(bp, a)  # S_i + B_i' P_{i+1} A_i
        f = (
            costs.input_linear + np.einsum("iab,ib->ia", costs.cross, g[:n]) + np.einsum("iab,ib->ia", b_t, adjoint[1:])
        ).ravel()

        # Block row i of H left of its diagonal: couplings_i Gamma[i] (Gamma[i] is zero right of it).
        lower = np.matmul(couplings, gamma[:n]).reshape(self.n_var, self.n_var)
        hessian = lower + lower.T
        blocks = hessian.reshape(n, nu, n, nu)
        stage = np.arange(n)
        blocks[stage, :, stage, :] = 0.5 * (diag_blocks + diag_blocks.transpose(0, 2, 1))

        trust_rows = gamma[1:, self.trust_states, :].reshape(self.n_trust, self.n_var)
        free_trust = g[1:, self.trust_states].ravel()
        upper = np.concatenate([du_upper.ravel(), trust_radius - free_trust])
        lower_b = np.concatenate([du_lower.ravel(), -trust_radius - free_trust])
        sense = self.cold_working_set() if working_set is None else working_set.astype(np.int32, copy=True)

        x, lam_qp, flag, iterations = self._daqp(hessian, f, trust_rows, upper, lower_b, sense)
        if flag != 1 and working_set is not None and np.any(working_set):
            x, lam_qp, flag, more = self._daqp(hessian, f, trust_rows, upper, lower_b, self.cold_working_set())
            iterations += more
        zero_dx, zero_du = np.zeros((n + 1, nx)), np.zeros((n, nu))
        if flag != 1:
            status: CondensedStatus = "infeasible" if flag == -1 else "failed"
            return CondensedSolution(
                status,
                zero_dx,
                zero_du,
                np.zeros(nx * (n + 1) + self.n_con),
                self.cold_working_set(),
                iterations,
                f"DAQP exit flag {flag}: {_EXITFLAGS.get(flag, 'unknown')}",
            )
        du = x.reshape(n, nu)
        dx = g + gamma @ x
        y = self._multipliers(a, costs, dx, du, lam_qp)
        active = lam_qp != 0.0
        working = np.where(active, _DAQP_ACTIVE + _DAQP_LOWER * (lam_qp < 0.0), 0).astype(np.int32)
        return CondensedSolution("solved", dx, du, y, working, iterations)

    def _daqp(
        self,
        hessian: FloatArray,
        f: FloatArray,
        rows: FloatArray,
        upper: FloatArray,
        lower: FloatArray,
        sense: NDArray[np.int32],
    ) -> tuple[FloatArray, FloatArray, int, int]:
        """(x, multipliers, DAQP's exit flag, iterations).

        Through DAQP's one-shot `solve`: the Hessian changes every iteration, and a workspace's
        `update` with a new H and A measured 20x slower here (6.7 ms against 0.33 ms at 160
        variables and 80 rows) than setting up afresh. Its own transform to the least-distance
        problem stays too: made by LAPACK instead (Cholesky, triangular inverse, DAQP handed the
        LDP), the QPs of a flight took 0.62-0.70 ms against DAQP's 0.39-0.40 (path, step; faster
        only on the recovery's, 0.83 against 1.44)."""
        x, _, exitflag, info = daqp.solve(
            hessian, f, rows, upper, lower, sense, primal_tol=self.primal_tolerance, iter_limit=self.max_iter
        )
        return np.asarray(x, dtype=float), np.asarray(info["lam"], dtype=float), int(exitflag), int(info["iterations"])

    def _multipliers(
        self, a: FloatArray, costs: StageCosts, dx: FloatArray, du: FloatArray, lam_qp: FloatArray
    ) -> FloatArray:
        """The sparse QP's y from the condensed solution: stationarity in dx_m, backwards,

        y_m = A_m' y_{m+1} - (Q_m dx_m + S_m' du_m + q_m) - E' y_trust_m, y_{N+1} = 0, S_N = 0,
        with node 0's P entry carrying the sparse QP's extra 1 on dx_0 (its row fixes dx_0)."""
        n, nx = self.horizon, self.n_x
        nt = len(self.trust_states)
        y_bounds = lam_qp[: self.n_var]
        y_trust = lam_qp[self.n_var :].reshape(n, nt)
        grad = np.einsum("kab,kb->ka", costs.state_hessian, dx) + costs.state_linear
        grad[:n] += np.einsum("kba,kb->ka", costs.cross, du)
        grad[0] += dx[0]
        grad[1:, self.trust_states] += y_trust
        y_nodes = np.empty((n + 1, nx))
        y_nodes[n] = -grad[n]
        for m in range(n - 1, -1, -1):
            y_nodes[m] = a[m].T @ y_nodes[m + 1] - grad[m]
        return np.concatenate([y_nodes.ravel(), y_bounds, y_trust.ravel()])
