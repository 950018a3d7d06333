"""Benchmark: one control step of the linear MPC (targets + four subsystem QPs), the estimator, and
the whole offset-free step, against the same problems written in CVXPY + OSQP (DPP-style).

The inputs are replayed from one flight: the "MPC" path with the course's bias -0.1 flown by the
offset-free controller on the nonlinear plant. Every contender sees the same sequence of measured
states and references. Times are wall time around each call (Python overhead included), medians
and p99 in microseconds.

The peer is the textbook way to write the report's problems: per subsystem a CVXPY target
problem (minimise u_s^2 s.t. steady state, C x_s = r, bounds) and an MPC problem over (X, U) with
the same horizon, weights, bounds and terminal set, parameters only in affine places so CVXPY
canonicalises once, solved by OSQP (same tolerances, warm-started).

    python -m bench.bench_lmpc [--quick]
"""

from __future__ import annotations

import argparse
import json
import time
from typing import Any

import numpy as np

from autopilot.linear_mpc import LinearMpcController
from quadmpc.closed_loop import run_closed_loop
from quadmpc.config import Config, load_config
from quadmpc.linearisation import SUBSYSTEMS, subsystem_state
from quadmpc.scenarios import Reference


def _stats(samples_s: list[float]) -> dict[str, float]:
    a = np.asarray(samples_s) * 1e6
    return {"median_us": float(np.median(a)), "p99_us": float(np.percentile(a, 99)), "n": int(len(a))}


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
            cons = [X[0] == dx0, X[1:].T == s.A @ X[:-1].T + s.B @ cp.reshape(U, (1, N), order="F"),
                    U + us_p >= d.input_min, U + us_p <= d.input_max]
            if d.tilt_max is not None:
                c = s.spec.constrained_state
                cons += [X[1:, c] + xs_p[c] <= d.tilt_max, X[1:, c] + xs_p[c] >= -d.tilt_max]
            if d.terminal_set is not None:
                cons.append(d.terminal_set.H @ X[N] <= d.terminal_set.h)
            cost = sum(cp.quad_form(X[k], d.Q) for k in range(N)) + d.R * cp.sum_squares(U)
            cost += cp.quad_form(X[N], d.P)
            problem = cp.Problem(cp.Minimize(cost), cons)
            assert problem.is_dcp(dpp=True) and target.is_dcp(dpp=True)
            self.parts[name] = (r, xs, us, target, dx0, xs_p, us_p, U, problem, s.spec)

    def step(self, x12: np.ndarray, reference: Reference) -> dict[str, float]:
        out = {}
        for name, (r, xs, us, target, dx0, xs_p, us_p, U, problem, spec) in self.parts.items():
            r.value = float(reference.yaw_rad if name == "yaw" else reference.position_m["xyz".index(name)])
            target.solve(solver="OSQP", warm_start=True, eps_abs=1e-6, eps_rel=1e-6, verbose=False)
            xs_p.value, us_p.value = xs.value, float(us.value)
            dx0.value = subsystem_state(x12, spec) - xs.value
            problem.solve(solver="OSQP", warm_start=True, eps_abs=1e-4, eps_rel=1e-4, polishing=True,
                          max_iter=4000, verbose=False)
            out[name] = float(us.value + U.value[0])
        return out


def _replay(controller, states, references) -> list[float]:
    controller.reset()
    times = []
    for k, (x, ref) in enumerate(zip(states, references)):
        tic = time.perf_counter()
        controller.step(0.2 * k, x, ref)
        times.append(time.perf_counter() - tic)
    return times


def run(quick: bool = False, config: Config | None = None) -> dict[str, Any]:
    """Measure and print; returns the numbers as a dict."""
    config = config or load_config(None)
    biased = config.replace("disturbance", rotor_bias=-0.1)
    record = run_closed_loop(biased, "mpc-path", "offset-free")
    states = list(record.state)
    references = [Reference(r[:3].copy(), float(r[3])) for r in record.reference]
    repeats = 1 if quick else 5

    lmpc = LinearMpcController(config, offset_free=False)
    free = LinearMpcController(biased, offset_free=True)
    always_osqp = LinearMpcController(config.replace("mpc", explicit_shortcut=False), offset_free=False)
    lmpc_t, free_t, osqp_t = [], [], []
    for _ in range(repeats):
        lmpc_t += _replay(lmpc, states, references)
        free_t += _replay(free, states, references)
        osqp_t += _replay(always_osqp, states, references)

    # Estimator update alone (every configured subsystem), on the same measurements.
    est_t = []
    for _ in range(repeats):
        for e in free.estimators.values():
            e.reset()
        for x in states:
            tic = time.perf_counter()
            for name, e in free.estimators.items():
                e.update(subsystem_state(x, e.system.spec), 0.0)
            est_t.append(time.perf_counter() - tic)

    # How often each law ran in the lmpc replay.
    lmpc.reset()
    explicit = solved = 0
    for k, (x, ref) in enumerate(zip(states, references)):
        lmpc.step(0.2 * k, x, ref)
        for s in lmpc.last_subsystem_steps.values():
            explicit += s.explicit
            solved += (not s.explicit)

    peer = CvxpyLinearMpc(lmpc)
    peer_steps = 20 if quick else 100
    peer_t = []
    for x, ref in zip(states[:peer_steps], references[:peer_steps]):
        tic = time.perf_counter()
        peer.step(x, ref)
        peer_t.append(time.perf_counter() - tic)

    result = {
        "targets_and_four_qps": _stats(lmpc_t),
        "targets_and_four_qps_no_shortcut": _stats(osqp_t),
        "estimator_update": _stats(est_t),
        "offset_free_step": _stats(free_t),
        "cvxpy_osqp_dpp_step": _stats(peer_t),
        "subsystem_solves": {"explicit": explicit, "osqp": solved},
    }
    result["speedup_vs_cvxpy"] = result["cvxpy_osqp_dpp_step"]["median_us"] / result["targets_and_four_qps"]["median_us"]
    print("linear MPC, per control step over the 'MPC' path (bias -0.1), wall time in microseconds")
    for key in ("targets_and_four_qps", "targets_and_four_qps_no_shortcut", "estimator_update",
                "offset_free_step", "cvxpy_osqp_dpp_step"):
        s = result[key]
        print(f"  {key:34s} median {s['median_us']:10.1f}   p99 {s['p99_us']:10.1f}   (n={s['n']})")
    print(f"  subsystem steps solved explicitly {explicit}, by OSQP {solved}")
    print(f"  speed-up of the four QPs + targets over CVXPY + OSQP (DPP): {result['speedup_vs_cvxpy']:.1f}x")
    return result


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true")
    args = parser.parse_args()
    print(json.dumps(run(quick=args.quick)))


if __name__ == "__main__":
    main()
