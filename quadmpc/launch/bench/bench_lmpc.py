"""Benchmark: one control step of the linear MPC (targets + four subsystem QPs), the estimator, and
the whole offset-free step, against the same problems written in CVXPY + OSQP (DPP-style).

The inputs are replayed from one flight: the "MPC" path with the course's bias -0.1 flown by the
offset-free controller on the nonlinear plant. Every contender sees the same sequence of measured
states and references. Times are wall time around each call (Python overhead included), medians
and p99 in microseconds.

Contenders: the controller with each nominal-QP solver (the hand-written dual active set, DAQP,
OSQP; no solver runs when the LQR plan is feasible) and each with that shortcut off (a QP solved
for every subsystem at every step); the offset-free step (the default solver) adds the
estimators. They are replayed interleaved, so a change in the machine's load hits them alike.

Per QP: the QPs that the hand-written active set solves in the lmpc replay (the shortcut on),
recorded with the warm working set it was given, are solved again, interleaved, by the
hand-written method (that warm set), DAQP warm-started from the same set and DAQP cold; each call
timed from Python (DAQP: update of the bounds and sense flags, solve, the final check).

The peer is the textbook way to write the report's problems: per subsystem a CVXPY target
problem (minimise u_s^2 s.t. steady state, C x_s = r, bounds) and an MPC problem over (X, U) with
the same horizon, weights, bounds and terminal set, parameters only in affine places so CVXPY
canonicalises once, solved by OSQP (same tolerances, warm-started).

    python -m quadmpc.launch.bench.bench_lmpc [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time
from collections.abc import Iterator
from contextlib import contextmanager
from typing import Any

import numpy as np

from autopilot.control.dual_active_set import DaqpLeastNormQp, IntArray, LeastNormPolytopeQp
from autopilot.control.linear_mpc import LinearMpcController
from quadmpc.config import Config, load_config
from quadmpc.launch.closed_loop import run_closed_loop
from quadmpc.linearisation import SUBSYSTEMS, SubsystemName, subsystem_state
from quadmpc.scenarios import Reference
from quadmpc.vehicle import FloatArray


@contextmanager
def osqp_notices_silenced() -> Iterator[None]:
    """The process's standard output (file descriptor 1) sent to /dev/null meanwhile.

    OSQP 1.0's C library prints "Polishing not needed - no active set detected at optimal point"
    on every polished solve that ends with no active constraint, whatever its `verbose` setting
    (the print is not behind it): 6,864 lines in one run of this benchmark. Python's own output
    is flushed first and comes back whole afterwards."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "wb") as sink:
            os.dup2(sink.fileno(), 1)
        yield
    finally:
        sys.stdout.flush()
        os.dup2(saved, 1)
        os.close(saved)


def _stats(samples_s: list[float], cpu_s: list[float] | None = None) -> dict[str, float]:
    """Median, p99 and max of wall times (and of the thread's CPU times: what the machine's other
    load, which preempts this process, does not add)."""
    a = np.asarray(samples_s) * 1e6
    out = {
        "median_us": float(np.median(a)),
        "p99_us": float(np.percentile(a, 99)),
        "max_us": float(a.max()),
        "n": int(len(a)),
    }
    if cpu_s is not None:
        c = np.asarray(cpu_s) * 1e6
        out |= {
            "cpu_median_us": float(np.median(c)),
            "cpu_p99_us": float(np.percentile(c, 99)),
            "cpu_max_us": float(c.max()),
        }
    return out


QpRecord = tuple[SubsystemName, FloatArray, FloatArray, IntArray | None, FloatArray | None]
"""(subsystem, lower, upper, warm rows, warm signs): one QP handed to the active-set solver."""


class _RecordingQp(LeastNormPolytopeQp):
    """A controller's hand-written solver (its state shared, not copied) that logs every QP."""

    def __init__(self, inner: LeastNormPolytopeQp, name: SubsystemName, log: list[QpRecord]) -> None:
        self.__dict__.update(inner.__dict__)
        self._name, self._log = name, log

    def solve(
        self,
        lower: FloatArray,
        upper: FloatArray,
        warm_rows: IntArray | None = None,
        warm_signs: FloatArray | None = None,
    ) -> Any:
        self._log.append((self._name, np.array(lower), np.array(upper), warm_rows, warm_signs))
        return super().solve(lower, upper, warm_rows, warm_signs)


class CvxpyLinearMpc:
    """The four subsystem targets and MPCs in CVXPY + OSQP, DPP-style (the peer)."""

    def __init__(self, controller: LinearMpcController) -> None:
        import cvxpy as cp

        self.cp = cp
        self.parts = {}
        for name in SUBSYSTEMS:
            mpc = controller.mpcs[name]
            d = mpc.design
            s = d.system
            n, N = s.n_states, d.horizon
            r = cp.Parameter()
            xs, us = cp.Variable(n), cp.Variable()
            target_cons = [xs == s.A @ xs + s.B[:, 0] * us, s.C[0] @ xs == r, us >= d.input_min, us <= d.input_max]
            if d.tilt_max is not None:
                target_cons.append(cp.abs(xs[s.spec.constrained_state]) <= d.tilt_max)
            target = cp.Problem(cp.Minimize(cp.square(us)), target_cons)
            dx0, xs_p, us_p = cp.Parameter(n), cp.Parameter(n), cp.Parameter()
            X, U = cp.Variable((N + 1, n)), cp.Variable(N)
            cons = [
                X[0] == dx0,
                X[1:].T == s.A @ X[:-1].T + s.B @ cp.reshape(U, (1, N), order="F"),
                U + us_p >= d.input_min,
                U + us_p <= d.input_max,
            ]
            if d.tilt_max is not None:
                c = s.spec.constrained_state
                cons += [X[1:, c] + xs_p[c] <= d.tilt_max, X[1:, c] + xs_p[c] >= -d.tilt_max]
            if d.terminal_set is not None:
                cons.append(d.terminal_set.H @ X[N] <= d.terminal_set.h)
            cost = sum(cp.quad_form(X[k], d.Q) for k in range(N)) + d.R * cp.sum_squares(U)
            cost += cp.quad_form(X[N], d.P)
            problem = cp.Problem(cp.Minimize(cost), cons)
            # cvxpy's compute_once decorator types is_dcp as taking no argument (it takes dpp).
            assert problem.is_dcp(dpp=True) and target.is_dcp(dpp=True)  # type: ignore[call-arg]
            self.parts[name] = (r, xs, us, target, dx0, xs_p, us_p, U, problem, s.spec)

    def step(self, x12: FloatArray, reference: Reference) -> dict[str, float]:
        out: dict[str, float] = {}
        for name, (r, xs, us, target, dx0, xs_p, us_p, U, problem, spec) in self.parts.items():
            r.value = float(reference.yaw_rad if name == "yaw" else reference.position_m["xyz".index(name)])
            target.solve(solver="OSQP", warm_start=True, eps_abs=1e-6, eps_rel=1e-6, verbose=False)
            xs_value, us_value = xs.value, us.value
            if xs_value is None or us_value is None:  # cvxpy leaves None when the solve failed
                raise RuntimeError(f"cvxpy target {name}: {target.status}")
            xs_p.value, us_p.value = xs_value, float(us_value)
            dx0.value = subsystem_state(x12, spec) - xs_value
            problem.solve(
                solver="OSQP", warm_start=True, eps_abs=1e-4, eps_rel=1e-4, polishing=True, max_iter=4000, verbose=False
            )
            U_value = U.value
            if U_value is None:
                raise RuntimeError(f"cvxpy MPC {name}: {problem.status}")
            out[name] = float(us_value + U_value[0])
        return out


def _replay(
    controller: LinearMpcController, states: list[FloatArray], references: list[Reference]
) -> tuple[list[float], list[float]]:
    """Wall and CPU time of each step."""
    controller.reset()
    wall, cpu = [], []
    for k, (x, ref) in enumerate(zip(states, references)):
        tic, cpu_tic = time.perf_counter(), time.thread_time()
        controller.step(0.2 * k, x, ref)
        cpu.append(time.thread_time() - cpu_tic)
        wall.append(time.perf_counter() - tic)
    return wall, cpu


def _path_qps(controller: LinearMpcController, states: list[FloatArray], references: list[Reference]) -> list[QpRecord]:
    """The QPs the hand-written active set solves over the replay, with their warm sets."""
    log: list[QpRecord] = []
    saved = {name: mpc._active_set for name, mpc in controller.mpcs.items()}
    try:
        for name, mpc in controller.mpcs.items():
            solver = mpc._active_set
            assert isinstance(solver, LeastNormPolytopeQp)
            mpc._active_set = _RecordingQp(solver, name, log)
        controller.reset()
        for k, (x, ref) in enumerate(zip(states, references)):
            controller.step(0.2 * k, x, ref)
    finally:
        for name, solver in saved.items():
            controller.mpcs[name]._active_set = solver
    return log


def _per_qp(controller: LinearMpcController, qps: list[QpRecord], repeats: int) -> dict[str, Any]:
    """Each recorded QP by the hand-written method (its warm set), DAQP warm (the same) and cold,
    each on a solver of its own, the order rotated from repeat to repeat (no one always runs on
    the caches its predecessor warmed with the same data)."""
    settings = controller.mpcs["x"].solver
    tol, cap = settings.active_set_tolerance, settings.active_set_max_iter
    rows_of = {name: m.qp_rows for name, m in controller.mpcs.items()}
    solvers: dict[str, dict[SubsystemName, LeastNormPolytopeQp | DaqpLeastNormQp]] = {
        "active_set": {name: LeastNormPolytopeQp(A, tolerance=tol, max_iter=cap) for name, A in rows_of.items()},
        "daqp_warm": {name: DaqpLeastNormQp(A, tolerance=tol, max_iter=cap) for name, A in rows_of.items()},
        "daqp_cold": {name: DaqpLeastNormQp(A, tolerance=tol, max_iter=cap) for name, A in rows_of.items()},
    }
    keys = list(solvers)
    times: dict[str, list[float]] = {key: [] for key in keys}
    cpu: dict[str, list[float]] = {key: [] for key in keys}
    iterations: dict[str, list[int]] = {key: [] for key in keys}
    difference = {"daqp_warm": 0.0, "daqp_cold": 0.0}
    unsolved = {key: 0 for key in keys}
    for repeat in range(repeats):
        order = keys[repeat % 3 :] + keys[: repeat % 3]
        for name, lower, upper, rows, signs in qps:
            answers = {}
            for key in order:
                warm = (None, None) if key == "daqp_cold" else (rows, signs)
                solver = solvers[key][name]
                tic, cpu_tic = time.perf_counter(), time.thread_time()
                res = solver.solve(lower, upper, *warm)
                cpu[key].append(time.thread_time() - cpu_tic)
                times[key].append(time.perf_counter() - tic)
                iterations[key].append(res.iterations)
                unsolved[key] += res.status != "solved"
                answers[key] = res.x
            for key in difference:
                difference[key] = max(difference[key], float(np.abs(answers[key] - answers["active_set"]).max()))
    out: dict[str, Any] = {key: _stats(t, cpu[key]) for key, t in times.items()}
    for key in times:
        out[key]["iterations_median"] = float(np.median(iterations[key]))
        out[key]["iterations_max"] = int(max(iterations[key]))
        out[key]["not_solved"] = unsolved[key]
    out["largest_answer_difference_vs_active_set"] = difference
    out["qps"] = len(qps)
    return out


def run(quick: bool = False, config: Config | None = None) -> dict[str, Any]:
    """Measure and print; returns the numbers as a dict."""
    with osqp_notices_silenced():  # the measurements; their report follows
        config = config or load_config(None)
        biased = config.replace("disturbance", rotor_bias=-0.1)
        record = run_closed_loop(biased, "mpc-path", "offset-free")
        states = list(record.state)
        references = [Reference(r[:3].copy(), float(r[3])) for r in record.reference]
        repeats = 1 if quick else 5

        def controller(qp_solver: str, shortcut: bool = True) -> LinearMpcController:
            return LinearMpcController(
                config.replace("mpc", qp_solver=qp_solver, explicit_shortcut=shortcut), offset_free=False
            )

        solvers_compared = ("active-set", "daqp", "osqp")
        contenders: dict[str, LinearMpcController] = {}
        for solver in solvers_compared:
            contenders[f"step_{solver.replace('-', '_')}"] = controller(solver)
        for solver in solvers_compared:
            contenders[f"step_{solver.replace('-', '_')}_no_shortcut"] = controller(solver, shortcut=False)
        free = LinearMpcController(biased, offset_free=True)
        contenders["offset_free_step"] = free
        times: dict[str, list[float]] = {key: [] for key in contenders}
        cpu_times: dict[str, list[float]] = {key: [] for key in contenders}
        for _ in range(repeats):
            for key, c in contenders.items():  # interleaved, so load changes hit all alike
                wall, cpu = _replay(c, states, references)
                times[key] += wall
                cpu_times[key] += cpu

        # Estimator update alone (every configured subsystem), on the same measurements.
        est_t = []
        for _ in range(repeats):
            for e in free.estimators.values():
                e.reset()
            for x in states:
                tic = time.perf_counter()
                for e in free.estimators.values():
                    e.update(subsystem_state(x, e.system.spec), 0.0)
                est_t.append(time.perf_counter() - tic)

        # The QPs the hand-written active set gets on the path, solved again one by one.
        qps = _path_qps(contenders["step_active_set"], states, references)
        per_qp = _per_qp(contenders["step_active_set"], qps, repeats=3 if quick else 10)

        # How often each solver ran, and how far the inputs are from OSQP's (every QP solved).
        by_solver = {s: contenders[f"step_{s.replace('-', '_')}"] for s in solvers_compared}
        no_shortcut = {s: contenders[f"step_{s.replace('-', '_')}_no_shortcut"] for s in solvers_compared}
        for c in (*by_solver.values(), *no_shortcut.values()):
            c.reset()
        solver_counts: dict[str, dict[str, int]] = {s: {} for s in solvers_compared}
        iterations: dict[str, list[int]] = {s: [] for s in solvers_compared}
        worst = {"active_set_vs_osqp": 0.0, "daqp_vs_osqp": 0.0, "daqp_vs_active_set": 0.0}
        for k, (x, ref) in enumerate(zip(states, references)):
            for s, c in by_solver.items():
                c.step(0.2 * k, x, ref)
                for sub in c.last_subsystem_steps.values():
                    solver_counts[s][sub.solver] = solver_counts[s].get(sub.solver, 0) + 1
                    if sub.solver == s:
                        iterations[s].append(sub.iterations)
            inputs = {s: c.step(0.2 * k, x, ref).subsystem_inputs for s, c in no_shortcut.items()}
            for key, (a, b) in {
                "active_set_vs_osqp": ("active-set", "osqp"),
                "daqp_vs_osqp": ("daqp", "osqp"),
                "daqp_vs_active_set": ("daqp", "active-set"),
            }.items():
                worst[key] = max(worst[key], max(abs(inputs[a][n] - inputs[b][n]) for n in inputs[a]))

        peer = CvxpyLinearMpc(by_solver["active-set"])
        peer_steps = 20 if quick else 100
        peer_t = []
        for x, ref in zip(states[:peer_steps], references[:peer_steps]):
            tic = time.perf_counter()
            peer.step(x, ref)
            peer_t.append(time.perf_counter() - tic)

        result: dict[str, Any] = {key: _stats(t, cpu_times[key]) for key, t in times.items()}
        result["default_qp_solver"] = config.mpc.qp_solver
        result["estimator_update"] = _stats(est_t)
        result["cvxpy_osqp_dpp_step"] = peer_stats = _stats(peer_t)
        result["per_qp"] = per_qp
        result["subsystem_solves"] = solver_counts
        result["solver_iterations"] = {
            s: {"median": float(np.median(its)) if its else 0.0, "max": int(max(its, default=0))}
            for s, its in iterations.items()
        }
        result["max_input_difference_no_shortcut"] = worst
        result["peer_over"] = {
            key: {
                "median": peer_stats["median_us"] / result[key]["median_us"],
                "p99": peer_stats["p99_us"] / result[key]["p99_us"],
            }
            for key in contenders
        }
        hand, ours = per_qp["active_set"], per_qp["daqp_warm"]
        result["daqp_ahead"] = {
            clock: all(
                ours[f"{prefix}{q}_us"] < hand[f"{prefix}{q}_us"]
                and result["step_daqp"][f"{prefix}{q}_us"] < result["step_active_set"][f"{prefix}{q}_us"]
                for q in ("median", "p99")
            )
            for clock, prefix in (("wall", ""), ("cpu", "cpu_"))
        }

    def cpu_columns(s: dict[str, float]) -> str:
        if "cpu_median_us" not in s:
            return ""
        return f"   cpu median {s['cpu_median_us']:7.1f} p99 {s['cpu_p99_us']:7.1f}"

    print("linear MPC, per control step over the 'MPC' path (bias -0.1), microseconds (wall; cpu: the thread's)")
    for key in (*contenders, "estimator_update", "cvxpy_osqp_dpp_step"):
        s = result[key]
        ratio = result["peer_over"].get(key)
        vs = f"   peer/this median {ratio['median']:5.0f}x p99 {ratio['p99']:5.0f}x" if ratio else ""
        print(
            f"  {key:28s} median {s['median_us']:8.1f} p99 {s['p99_us']:8.1f} max {s['max_us']:8.1f}"
            f"{cpu_columns(s)}{vs}"
        )
    print(f"  the {per_qp['qps']} path QPs of the hand-written active set, per QP:")
    for key in ("active_set", "daqp_warm", "daqp_cold"):
        s = per_qp[key]
        print(
            f"    {key:10s} median {s['median_us']:6.1f} p99 {s['p99_us']:6.1f} max {s['max_us']:7.1f}{cpu_columns(s)}"
            f"   iterations median {s['iterations_median']:.0f} max {s['iterations_max']}, not solved {s['not_solved']}"
        )
    diff = per_qp["largest_answer_difference_vs_active_set"]
    print(
        f"    largest answer difference vs the active set: warm {diff['daqp_warm']:.1e}, cold {diff['daqp_cold']:.1e}"
    )
    print(
        "  DAQP (warm) ahead of the hand-written active set on median and p99, per QP and per step: "
        f"wall {result['daqp_ahead']['wall']}, cpu {result['daqp_ahead']['cpu']}"
    )
    print(f"  subsystem steps by solver: {solver_counts}")
    print(f"  solver iterations (median, max): {result['solver_iterations']}")
    print("  largest input difference (no shortcut): " + ", ".join(f"{k} {v:.2e}" for k, v in worst.items()))
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    print(json.dumps(run(quick=args.quick)))


if __name__ == "__main__":
    main()
