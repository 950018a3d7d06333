"""A dual active-set solver (Goldfarb-Idnani) for the least-norm point of a polytope.

    minimise   1/2 |c|^2
    subject to lower <= A c <= upper            (A fixed, the bounds new each solve)

This is the subsystem MPC's QP: with the inputs written as corrections to the LQR law, the
Hessian is a multiple of the identity and the gradient is zero, so the QP is the projection of
the origin onto the feasible polytope (see autopilot/subsystem_mpc.py). A scaled Hessian h I
has the same minimiser; only the multipliers scale by h.

The method (D. Goldfarb and A. Idnani, "A numerically stable dual method for solving strictly
convex quadratic programs", Math. Programming 27, 1983) starts from a dual-feasible point, the
minimiser over a working set W of constraints held as equalities with multipliers >= 0, and adds
the most violated constraint, taking partial steps that drop constraints whose multiplier would
turn negative, until no constraint is violated. Each iteration keeps the primal objective
increasing, so it ends in a finite number of steps, at the exact optimum of its active set.

Written in terms of the Gram matrix G = A A' of the rows scaled to unit norm (computed once):
every quantity the iteration needs is a row value A c, a block of G and a triangular solve with
the Cholesky factor of the working block G_WW, which is extended by one row when a constraint is
added and refactorised when one is dropped. The factor does not depend on which side of a row
is active, so the sides only enter the signs of the multipliers, u = sigma * G_WW^-1 b_W.

Warm start: the previous working set (in an MPC, shifted by one step). Rows dependent on the
ones before them are dropped (a shifted set can be dependent: the shift removes the first
variable), its equality-constrained minimiser is computed, and rows with negative multipliers
are dropped (the most negative first) until the rest are >= 0: a valid dual-feasible start,
from which the dual iteration finishes the job. In a closed loop the shifted set is usually
already optimal and the solve is one Cholesky factorisation. The most-violated choice of the
constraint to add beat "earliest in the horizon first" on the "MPC" path replay (276 against 486
working-set changes on the x subsystem).

`DaqpLeastNormQp` solves the same QP with DAQP (D. Arnstrom, A. Bemporad and D. Axehill, "A dual
active-set solver for embedded quadratic programming using recursive LDL' updates", IEEE TAC 67,
2022), the maintained C implementation of this method for MPC's least-distance problems, behind the
same interface: one workspace set up once with the fixed A, the bounds and the warm working set
written into it each solve.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import numpy as np
from numpy.typing import NDArray
from scipy.linalg import lapack

from quadmpc.vehicle import FloatArray

IntArray = NDArray[np.intp]
"""Row indices (numpy's default integer)."""
SenseFlags = NDArray[np.int32]
"""DAQP's per-row working-set flags."""
ActiveSetStatus = Literal["solved", "infeasible", "max_iter", "inaccurate"]


def row_norms(A: FloatArray) -> FloatArray:
    """The Euclidean norm of each row of a constraint matrix; ValueError for a matrix that is not
    finite or has a zero row (a constraint that constrains nothing)."""
    if A.ndim != 2 or not np.isfinite(A).all():
        raise ValueError("A must be a finite matrix")
    norm = np.sqrt(np.einsum("ij,ij->i", A, A))
    if np.any(norm == 0.0):
        raise ValueError("A has a zero row")
    return norm


@dataclass(frozen=True)
class ActiveSetResult:
    """The outcome of one solve."""

    x: FloatArray
    """(n,) the minimiser c; zeros when infeasible; the last working set's point for max_iter
    and inaccurate (not to be used)."""
    status: ActiveSetStatus
    """solved: optimal to `tolerance`; infeasible: the constraints have no common point;
    max_iter: the iteration cap was reached; inaccurate: the final check failed (numerics)."""
    iterations: int
    """Constraints added or dropped (the warm-start factorisation counts as one)."""
    active_rows: IntArray
    """(k,) int indices of the rows in the final working set."""
    active_signs: FloatArray
    """(k,) +1 where the row is held at its lower bound, -1 at its upper bound."""
    multipliers: FloatArray
    """(k,) multipliers of the working rows for the Hessian I, in the caller's row units (>= 0):
    x = A[active_rows]' (active_signs * multipliers)."""
    max_violation: float
    """Largest bound violation of A c as a distance: in row units divided by the row's norm
    (<= tolerance when solved)."""
    detail: str = ""
    """What the solver said beyond the status (DAQP: its exit flag when not solved)."""


class LeastNormPolytopeQp:
    """min 1/2 |c|^2 s.t. lower <= A c <= upper, for a fixed A (m, n) and bounds given per solve.

    Built once per A (the Gram matrix is formed here); `solve` allocates only small arrays and
    never raises for finite or infinite bounds: an empty polytope is reported as infeasible.
    """

    def __init__(
        self, A: FloatArray, tolerance: float = 1e-9, max_iter: int | None = None, dependence_tol: float = 1e-10
    ) -> None:
        """`tolerance`: allowed bound violation, as a distance (row values of unit-norm rows), and
        multiplier sign error; `max_iter`: working-set changes before giving up (default 4 m + 10);
        `dependence_tol`: a row whose squared component outside the span of the working rows is
        below this fraction of its squared norm counts as dependent on them."""
        A = np.asarray(A, dtype=float)
        self.m, self.n = A.shape
        self.inv_norm = 1.0 / row_norms(A)
        self.A = np.ascontiguousarray(A * self.inv_norm[:, None])  # unit-norm rows
        self.G = self.A @ self.A.T
        self.tolerance = float(tolerance)
        self.max_iter = int(max_iter) if max_iter is not None else 4 * self.m + 10
        self.dependence_tol = float(dependence_tol)

    def _factor(self, idx: IntArray) -> FloatArray | None:
        """Lower Cholesky factor of G_WW, or None when the working rows are (nearly) dependent."""
        L, info = lapack.dpotrf(self.G.take(idx, 0).take(idx, 1), lower=1, clean=1)
        if info != 0 or L.diagonal().min() ** 2 < self.dependence_tol:
            return None
        return L

    def _factor_or_pivot(self, idx: IntArray) -> tuple[FloatArray | None, int]:
        """(L, -1) as `_factor`, or (None, j) with j the first row dependent on those before it."""
        L, info = lapack.dpotrf(self.G.take(idx, 0).take(idx, 1), lower=1, clean=1)
        small = L.diagonal() ** 2 < self.dependence_tol
        if info != 0:
            # dpotrf stops at the first non-positive pivot (info is 1-based); earlier pivots are valid.
            first = info - 1
            earlier = np.flatnonzero(small[:first])
            return None, int(earlier[0]) if len(earlier) else first
        if small.any():
            return None, int(np.flatnonzero(small)[0])
        return L, -1

    def solve(
        self,
        lower: FloatArray,
        upper: FloatArray,
        warm_rows: IntArray | None = None,
        warm_signs: FloatArray | None = None,
    ) -> ActiveSetResult:
        """The minimiser for these bounds (-inf/inf allowed), warm-started from a working set
        (row indices and +1 = at the lower bound, -1 = at the upper bound); an unusable warm set
        (out of range, repeated or dependent rows, an infinite bound) means a cold start."""
        lower = np.asarray(lower, dtype=float) * self.inv_norm
        upper = np.asarray(upper, dtype=float) * self.inv_norm
        bounds = np.concatenate((lower, upper))  # row i at its lower bound: i; at its upper: m + i
        tol = self.tolerance
        iterations = 0
        # The working set lives in fixed buffers (k rows used): it never exceeds n independent rows.
        cap = self.n + 1
        idx_buf = np.zeros(cap, dtype=int)
        s_buf = np.zeros(cap)
        u_buf = np.zeros(cap)
        k = 0
        x, v, L = np.zeros(self.n), np.zeros(self.m), np.zeros((0, 0))
        if warm_rows is not None and 0 < len(warm_rows) <= self.n:
            idx = np.asarray(warm_rows, dtype=int)
            s = np.where(np.asarray(warm_signs, dtype=float) > 0, 1.0, -1.0)
            if idx.min() >= 0 and idx.max() < self.m:
                k = len(idx)
                idx_buf[:k], s_buf[:k] = idx, s
        # Warm start: the working rows held at their bounds; a row with a negative multiplier
        # leaves (the most negative first) until the point is dual feasible.
        while k:
            iterations += 1
            idx, s = idx_buf[:k], s_buf[:k]
            factor, j = self._factor_or_pivot(idx)
            if factor is None:
                # A dependent set (a shifted set can be: the shift removes the first variable):
                # the row whose pivot vanished leaves.
                idx_buf[j : k - 1] = idx_buf[j + 1 : k].copy()
                s_buf[j : k - 1] = s_buf[j + 1 : k].copy()
                k -= 1
                continue
            b = bounds.take(idx + (s < 0) * self.m)
            if not np.isfinite(b.sum()):
                k = 0
                break
            w, _ = lapack.dpotrs(factor, b, lower=1)  # G_WW w = b, u = sigma w
            u = s * w
            j = int(u.argmin())
            if u[j] >= 0.0:
                L = factor
                u_buf[:k] = u
                x = w @ self.A.take(idx, 0)
                v = self.A @ x
                break
            idx_buf[j : k - 1] = idx_buf[j + 1 : k].copy()
            s_buf[j : k - 1] = s_buf[j + 1 : k].copy()
            k -= 1
        if not k:
            L = np.zeros((0, 0))
        active = np.zeros(self.m, dtype=bool)
        active[idx_buf[:k]] = True
        changed = False

        while True:
            excess = np.maximum(lower - v, v - upper)  # distance outside each row's band
            excess[active] = -np.inf  # working rows sit on their bounds up to rounding
            p = int(excess.argmax())
            if not excess[p] > tol:
                distance = max(0.0, float(excess[p]))
                break
            sp = 1.0 if lower[p] - v[p] >= v[p] - upper[p] else -1.0
            target = lower[p] if sp > 0 else upper[p]
            u_p = 0.0
            changed = True
            # Add p, dropping working rows whose multiplier would go negative on the way.
            while True:
                iterations += 1
                if iterations > self.max_iter:
                    return self._finish(idx_buf[:k], s_buf[:k], lower, upper, iterations, "max_iter")
                Gp = self.G[p]
                idx, s, u = idx_buf[:k], s_buf[:k], u_buf[:k]
                if k:
                    ell, _ = lapack.dtrtrs(L, Gp.take(idx), lower=1)
                    rho, _ = lapack.dtrtrs(L, ell, lower=1, trans=1)  # G_WW^-1 G_Wp
                    z_rows = Gp - self.G.take(idx, 1) @ rho  # A z / sigma_p
                    zn = 1.0 - float(ell @ ell)  # |z|^2: n_p's part outside the working span
                    r = (sp * s) * rho  # the multipliers' rate of change
                    ratios = np.divide(u, r, out=np.full(k, np.inf), where=r > 0.0)
                    j = int(ratios.argmin())
                    partial = float(ratios[j])
                else:
                    z_rows, zn, partial = Gp, 1.0, np.inf
                # sigma_p (A c)_p moves at |z|^2 per unit step towards the bound it must reach.
                full = sp * (target - v[p]) / zn if zn > self.dependence_tol else np.inf
                if full == np.inf and partial == np.inf:
                    return self._finish(idx, s, lower, upper, iterations, "infeasible")
                t = min(full, partial)
                if full < np.inf:
                    v = v + (t * sp) * z_rows  # the primal step (z is zero when n_p is in the span)
                if k:
                    u -= t * r  # in place: u is a view of u_buf
                u_p += t
                if t == full:
                    grown = np.zeros((k + 1, k + 1))
                    grown[:k, :k] = L
                    if k:
                        grown[k, :k] = ell
                    grown[k, k] = np.sqrt(zn)
                    L = grown
                    idx_buf[k], s_buf[k], u_buf[k] = p, sp, u_p
                    k += 1
                    active[p] = True
                    break
                # A partial step: row j leaves the working set, then p is tried again.
                active[idx_buf[j]] = False
                idx_buf[j : k - 1] = idx_buf[j + 1 : k].copy()
                s_buf[j : k - 1] = s_buf[j + 1 : k].copy()
                u_buf[j : k - 1] = u_buf[j + 1 : k].copy()
                k -= 1
                np.maximum(u_buf[:k], 0.0, out=u_buf[:k])  # rounding only: the ratio test keeps them >= 0
                if k:
                    factor = self._factor(idx_buf[:k])
                    if factor is None:
                        return self._finish(idx_buf[:k], s_buf[:k], lower, upper, iterations, "inaccurate")
                    L = factor
                else:
                    L = np.zeros((0, 0))
        idx, s = idx_buf[:k].copy(), s_buf[:k].copy()
        if not changed:
            # The warm set was optimal: its point came from a fresh factorisation (multipliers
            # checked >= 0 above) and the rows outside it are within `tolerance`.
            return ActiveSetResult(
                x=x,
                status="solved",
                iterations=iterations,
                active_rows=idx,
                active_signs=s,
                multipliers=u_buf[:k] * self.inv_norm.take(idx),
                max_violation=distance,
            )
        return self._finish(idx, s, lower, upper, iterations, "solved")

    def _finish(
        self,
        idx: IntArray,
        s: FloatArray,
        lower: FloatArray,
        upper: FloatArray,
        iterations: int,
        status: ActiveSetStatus,
    ) -> ActiveSetResult:
        """Recompute the point of the working set from scratch (no drift) and check it."""
        if not len(idx):
            return self._result(
                np.zeros(self.n), np.zeros(self.m), np.zeros(0), idx, s, lower, upper, iterations, status
            )
        L = self._factor(idx)
        b = np.where(s > 0, lower.take(idx), upper.take(idx))
        if L is None or not np.isfinite(b.sum()):
            return self._result(
                np.zeros(self.n),
                np.zeros(self.m),
                np.zeros(len(idx)),
                idx,
                s,
                lower,
                upper,
                iterations,
                "inaccurate" if status == "solved" else status,
            )
        w, _ = lapack.dpotrs(L, b, lower=1)
        x = w @ self.A.take(idx, 0)
        return self._result(x, self.A @ x, s * w, idx, s, lower, upper, iterations, status)

    def _result(
        self,
        x: FloatArray,
        v: FloatArray,
        u: FloatArray,
        idx: IntArray,
        s: FloatArray,
        lower: FloatArray,
        upper: FloatArray,
        iterations: int,
        status: ActiveSetStatus,
    ) -> ActiveSetResult:
        """Check the point and report it; multipliers back in the caller's row units."""
        distance = float(max(0.0, (lower - v).max(), (v - upper).max()))
        if status == "solved":
            scale = max(1.0, float(np.abs(u).max())) if len(u) else 1.0
            if distance > 10 * self.tolerance or (len(u) and float(u.min()) < -self.tolerance * scale):
                status = "inaccurate"
        if status == "infeasible":
            x = np.zeros(self.n)
        return ActiveSetResult(
            x=x,
            status=status,
            iterations=iterations,
            active_rows=idx,
            active_signs=s,
            multipliers=u * self.inv_norm.take(idx),
            max_violation=distance,
        )


_DAQP_LOWER = 2
"""DAQP's sense flags: bit 1 (value 1) marks a row active (a warm start), bit 2 (value 2) says at
its lower bound: 1 = active at the upper bound, 3 = active at the lower bound."""
_DAQP_EXITFLAGS = {
    -1: "infeasible",
    -2: "cycling",
    -3: "unbounded",
    -4: "iteration limit",
    -5: "nonconvex",
    -6: "overdetermined initial working set",
}


class DaqpLeastNormQp:
    """`LeastNormPolytopeQp`'s problem and interface, solved by DAQP.

    The workspace is set up once with H = I (a scaled Hessian has the same minimiser), f = 0 and
    the fixed A; a solve writes the bounds and the warm working set (DAQP's `sense` flags: 1 = the
    row held at its upper bound, 3 = at its lower bound) into it with `update`, which reuses its
    memory. DAQP normalises the rows of its least-distance problem, and with H = I its variables
    are c itself, so its `primal_tol` is a distance in c, as `tolerance` is for the hand-written
    method. A warm-started solve that fails is repeated cold (a warm start never turns a solvable
    QP into a failure). The answer is checked against the bounds as `LeastNormPolytopeQp` checks
    its own (a safety net: an answer outside them is not reported solved). Bounds that cross are
    refused by `update` itself (exit flag -1: infeasible); its flag is checked before `solve`, whose
    answer is then meaningless.
    """

    def __init__(self, A: FloatArray, tolerance: float = 1e-9, max_iter: int | None = None) -> None:
        """`tolerance`: DAQP's primal_tol (a distance in c, see above) and the final check's scale;
        `max_iter`: DAQP's iteration limit (constraints added or dropped; default 4 m + 10)."""
        A = np.ascontiguousarray(A, dtype=float)
        self.m, self.n = A.shape
        self.A = A
        self.inv_norm = 1.0 / row_norms(A)
        self.tolerance = float(tolerance)
        self.max_iter = int(max_iter) if max_iter is not None else 4 * self.m + 10
        self._sense = np.zeros(self.m, dtype=np.int32)
        self._no_rows = np.zeros(0, dtype=np.intp)
        import daqp  # here: the hand-written method needs no DAQP

        self._model = daqp.Model()
        exitflag, _ = self._model.setup(
            np.eye(self.n), np.zeros(self.n), A, np.ones(self.m), -np.ones(self.m), self._sense
        )
        if exitflag < 0:
            raise ValueError(f"DAQP setup failed (exit flag {exitflag})")
        self._model.settings = {"primal_tol": self.tolerance, "iter_limit": self.max_iter}

    def _run(self, lower: FloatArray, upper: FloatArray) -> tuple[FloatArray, int, FloatArray, int]:
        """One DAQP solve from the sense flags in self._sense: (x, exit flag, lam, iterations)."""
        flag = self._model.update(bupper=upper, blower=lower, sense=self._sense)
        if flag < 0:
            return np.zeros(self.n), int(flag), np.zeros(self.m), 0
        x, _, exitflag, info = self._model.solve()
        return x, int(exitflag), info["lam"], int(info["iterations"])

    def sense_flags(self, rows: IntArray, signs: FloatArray) -> SenseFlags:
        """A working set (rows, +1 at the lower bound, -1 at the upper) as DAQP's sense flags."""
        sense = np.zeros(self.m, dtype=np.int32)
        if len(rows) and 0 <= rows.min() and rows.max() < self.m:
            sense[rows] = np.sign(signs) + _DAQP_LOWER
        return sense

    def solve_from(self, lower: FloatArray, upper: FloatArray, sense: SenseFlags) -> tuple[FloatArray, str]:
        """The lean solve of a feedback law's instant: from `sense` (`sense_flags`; DAQP may
        write its final working set into it, so it serves one solve), DAQP's own exit flag as
        the only check (the full step that follows the answer checks the answer again).
        (c, "solved" | "infeasible" | "failed")."""
        flag = self._model.update(bupper=upper, blower=lower, sense=sense)
        if flag < 0:
            return np.zeros(self.n), "infeasible" if flag == -1 else "failed"
        x, _, exitflag, _ = self._model.solve()
        if exitflag == 1:
            return x, "solved"
        return x, "infeasible" if exitflag == -1 else "failed"

    def solve(
        self,
        lower: FloatArray,
        upper: FloatArray,
        warm_rows: IntArray | None = None,
        warm_signs: FloatArray | None = None,
    ) -> ActiveSetResult:
        """As `LeastNormPolytopeQp.solve`: the minimiser for these bounds (-inf/inf allowed),
        warm-started from a working set (row indices, +1 = at the lower bound, -1 = at the upper
        bound); rows out of range mean a cold start. Never raises."""
        lower = np.asarray(lower, dtype=float)
        upper = np.asarray(upper, dtype=float)
        sense = self._sense
        sense.fill(0)
        warm = False
        if warm_rows is not None and warm_signs is not None and len(warm_rows):
            rows = np.asarray(warm_rows)
            if 0 <= rows.min() and rows.max() < self.m:
                # +1 (at the lower bound) -> 3, -1 (at the upper bound) -> 1 (0 -> 2: not active)
                sense[rows] = np.sign(warm_signs) + _DAQP_LOWER
                warm = True
        x, exitflag, lam, iterations = self._run(lower, upper)
        if exitflag < 0 and warm:
            sense.fill(0)
            x, exitflag, lam, its = self._run(lower, upper)
            iterations += its
        status: ActiveSetStatus = "solved"
        detail = ""
        if exitflag != 1:
            status = "infeasible" if exitflag == -1 else "max_iter" if exitflag == -4 else "inaccurate"
            detail = f"DAQP exit flag {exitflag}: {_DAQP_EXITFLAGS.get(exitflag, 'unknown')}"
            x = np.zeros(self.n)
        v = self.A @ x
        excess = np.maximum(lower - v, v - upper)
        excess *= self.inv_norm
        distance = float(excess.max())
        if status == "solved" and not distance <= 10 * self.tolerance:  # NaN too
            status, detail = "inaccurate", f"DAQP answer outside its bounds by {distance:.3g}"
            x = np.zeros(self.n)
        distance = max(distance, 0.0)
        # The final working set: the rows with a multiplier (none when not solved: DAQP's lam is
        # then no working set to warm-start from). H x + A' lam = 0: lam < 0 at a lower bound.
        idx = np.flatnonzero(lam) if status == "solved" else self._no_rows
        multipliers = lam.take(idx)
        return ActiveSetResult(
            x=x,
            status=status,
            iterations=iterations,
            active_rows=idx,
            active_signs=-np.sign(multipliers),
            multipliers=np.abs(multipliers),
            max_violation=distance,
            detail=detail,
        )
