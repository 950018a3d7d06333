"""Benchmark: the NMPC's real-time iteration (DAQP on the condensed QP) against its own earlier
method (OSQP on the sparse QP) and the report authors' NMPC (CasADi Opti + IPOPT).

Every controller flies the same scenarios on the same nonlinear plant (quadmpc.launch.closed_loop's Plant,
RK45 per Ts as the course does), with the same OCP: N = 40, RK4 over Ts, 0 <= u_i <= 1.5, the
report's weights on x, y, z, yaw and the same input penalty, cost on x_1..x_N. The peer is the
authors' formulation: CasADi Opti (MX), multiple shooting, IPOPT at tol 1e-3, warm-started from
its previous solution shifted. Time per control step is wall time around `step` (everything the
controller does: linearisation, QP set-up and solve), median and p99; tracking error is the RMS
of the 3-D position error over the run.

CasADi is only this benchmark's peer (the `bench` extra; left out when not installed); the product
never imports it.

    python -m quadmpc.launch.bench.bench_nmpc [--quick]
"""

from __future__ import annotations

import argparse
import json
import math
import time
from typing import Any

import numpy as np

from autopilot.control.nmpc import NonlinearMpc
from autopilot.control.protocol import ControlStep, StepStatus
from autopilot.control.registry import trial_step
from quadmpc.config import Config, NmpcSettings
from quadmpc.scenarios import Reference, make_scenario
from quadmpc.vehicle import I_GAMMA, I_X, I_Y, I_Z, N_ROTORS, N_STATES, FloatArray, VehicleParams, hover_trim


class IpoptNmpc:
    """The authors' NMPC: CasADi Opti over (X, U), RK4 over Ts, IPOPT tol 1e-3, warm-started.

    `expand=True` hands IPOPT SX-expanded functions (faster; not what the authors did).
    """

    name = "nmpc-ipopt"

    def __init__(
        self,
        params: VehicleParams,
        settings: NmpcSettings,
        sample_time_s: float = 0.2,
        expand: bool = False,
        tol: float = 1e-3,
    ) -> None:
        import casadi as ca

        self.ca = ca
        n, ts = settings.horizon, sample_time_s
        self.horizon = n
        self.u_trim = hover_trim(params)
        inertia = np.asarray(params.inertia_kg_m2, dtype=float)
        mixing = params.mixing

        x = ca.MX.sym("x", N_STATES)
        u = ca.MX.sym("u", N_ROTORS)
        wrench = ca.mtimes(ca.DM(mixing), u)
        omega = x[0:3]
        alpha, beta = x[3], x[4]
        i_omega = ca.vertcat(inertia[0] * omega[0], inertia[1] * omega[1], inertia[2] * omega[2])
        omega_dot = (wrench[1:4] - ca.cross(omega, i_omega)) / ca.DM(inertia)
        direction = ca.vertcat(ca.sin(beta), -ca.sin(alpha) * ca.cos(beta), ca.cos(alpha) * ca.cos(beta))
        accel = wrench[0] * direction / params.mass_kg - ca.vertcat(0, 0, params.gravity_m_s2)
        f = ca.Function("f", [x, u], [ca.vertcat(omega_dot, omega, accel, x[6:9])])
        k1 = f(x, u)
        k2 = f(x + ts / 2 * k1, u)
        k3 = f(x + ts / 2 * k2, u)
        k4 = f(x + ts * k3, u)
        rk4 = ca.Function("F", [x, u], [x + ts / 6 * (k1 + 2 * k2 + 2 * k3 + k4)])
        if expand:
            rk4 = rk4.expand()
        self.rk4 = rk4

        opti = ca.Opti()
        X = opti.variable(N_STATES, n + 1)
        U = opti.variable(N_ROTORS, n)
        x0 = opti.parameter(N_STATES)
        ref = opti.parameter(4)
        qp = settings.q_position
        cost = 0
        for k in range(n):
            opti.subject_to(X[:, k + 1] == rk4(X[:, k], U[:, k]))
            xn = X[:, k + 1]
            cost += (
                qp[0] * (xn[I_X] - ref[0]) ** 2
                + qp[1] * (xn[I_Y] - ref[1]) ** 2
                + qp[2] * (xn[I_Z] - ref[2]) ** 2
                + settings.q_yaw * (xn[I_GAMMA] - ref[3]) ** 2
            )
            if settings.input_penalty == "deviation":
                cost += settings.r * ca.sumsqr(U[:, k] - ca.DM(self.u_trim))
            else:
                cost += settings.r * ca.sum1(U[:, k]) ** 2
        opti.subject_to(X[:, 0] == x0)
        opti.subject_to(opti.bounded(params.rotor_min, U, params.rotor_max))
        opti.minimize(cost)
        opti.solver("ipopt", {"expand": expand, "print_time": False}, {"tol": tol, "print_level": 0, "sb": "yes"})
        self.opti, self.X, self.U, self.x0, self.ref = opti, X, U, x0, ref
        self.reset()

    def reset(self) -> None:
        self._x_guess: FloatArray | None = None
        self._u_guess: FloatArray | None = None

    def step(self, t_s: float, measured_state: FloatArray, reference: Reference) -> ControlStep:
        opti, n = self.opti, self.horizon
        measured = np.asarray(measured_state, dtype=float)
        opti.set_value(self.x0, measured)
        opti.set_value(self.ref, reference.as_vector())
        if self._x_guess is None:
            opti.set_initial(self.X, np.tile(measured[:, None], (1, n + 1)))
            opti.set_initial(self.U, np.tile(self.u_trim[:, None], (1, n)))
        else:
            opti.set_initial(self.X, self._x_guess)
            opti.set_initial(self.U, self._u_guess)
        status: StepStatus
        try:
            sol = opti.solve()
            xs, us, status = np.asarray(sol.value(self.X)), np.asarray(sol.value(self.U)), "optimal"
        except RuntimeError:
            # IPOPT stopped early (iteration cap, restoration failure): use its last iterate, as the authors' loop did.
            xs, us, status = np.asarray(opti.debug.value(self.X)), np.asarray(opti.debug.value(self.U)), "shifted"
        stats = opti.stats()
        # Warm start: the solution shifted by one period, the tail repeated.
        self._x_guess = np.concatenate([xs[:, 1:], xs[:, -1:]], axis=1)
        self._u_guess = np.concatenate([us[:, 1:], us[:, -1:]], axis=1)
        command = np.clip(us[:, 0], 0.0, 1.5)
        return ControlStep(
            rotor_command=command,
            status=status,
            iterations=int(stats.get("iter_count", 0)),
            solve_time_s=float(stats.get("t_wall_total", 0.0)),
            predicted_states=xs.T.copy(),
        )


def fly_side_by_side(
    controllers: dict[str, Any], config: Config, scenario_name: str, duration_s: float | None = None
) -> dict[str, dict[str, Any]]:
    """Fly one scenario with every controller at once, each on its own copy of the course plant.

    The controllers take turns at every control step, so a change in the machine's load (other
    processes on the 2 cores) falls on all of them alike. Per controller: wall time per step
    (median, p99, max) and the RMS of the 3-D position error.
    """
    from sitl.plant import Plant

    scenario = make_scenario(scenario_name)
    ts = config.autopilot.sample_time_s
    duration = scenario.default_duration_s if duration_s is None else duration_s
    n_steps = int(math.ceil(duration / ts - 1e-9))
    plants = {
        name: Plant(config.vehicle, scenario.initial_state, config.disturbance, config.noise, config.plant)
        for name in controllers
    }
    times = {name: np.empty(n_steps) for name in controllers}
    states = {name: np.empty((n_steps, N_STATES)) for name in controllers}
    fallbacks = dict.fromkeys(controllers, 0)
    references = np.empty((n_steps, 3))
    # Each controller's trial step first, as `build_controller` gives every flown controller: a
    # first step's one-time costs belong to the start, as in flight, not to the cold start below.
    for name, controller in controllers.items():
        trial_step(name, controller, config)
    for k in range(n_steps):
        t = k * ts
        ref = scenario.reference(t)
        references[k] = ref.position_m
        for name, controller in controllers.items():
            plant = plants[name]
            states[name][k] = plant.state
            measured = plant.measure()
            tic = time.perf_counter()
            step = controller.step(t, measured, ref)
            times[name][k] = time.perf_counter() - tic
            fallbacks[name] += step.status != "optimal"
            plant.advance(step.rotor_command, ts)
    results = {}
    for name in controllers:
        err = states[name][:, [I_X, I_Y, I_Z]] - references
        ms = times[name] * 1e3
        results[name] = {
            "median_ms": float(np.median(ms)),
            "p99_ms": float(np.percentile(ms, 99)),
            "max_ms": float(ms.max()),
            # The first step is the cold start (no plan to shift): the steps after it apart.
            "p99_after_first_ms": float(np.percentile(ms[1:], 99)) if ms.size > 1 else float("nan"),
            "first_ms": float(ms[0]),
            "rms_position_error_m": float(np.sqrt(np.mean(np.sum(err**2, axis=1)))),
            "final_error_m": [float(v) for v in err[-1]],
            "max_tilt_deg": float(np.degrees(np.max(np.abs(states[name][:, 3:5])))),
            "final_abs_roll_deg": float(np.degrees(abs(math.remainder(states[name][-1, 3], 2 * math.pi)))),
            "fallbacks": int(fallbacks[name]),
            "steps": n_steps,
        }
    return results


OURS = "nmpc-rti-daqp"
"""The NMPC as it flies by default: the condensed QP on DAQP, the cold start 3 iterations a step."""


def nmpc_peers(config: Config) -> dict[str, Any]:
    """The NMPC's own methods, all in the base install: the default, the same QP method with the
    cold start in one step, and the method before (the sparse QP on OSQP, every cold start exact
    and in one step)."""
    ts = config.autopilot.sample_time_s
    one_step = {"cold_start_step_iterations": max(config.nmpc.cold_start_iterations, 1)}
    return {
        OURS: NonlinearMpc(config.vehicle, config.nmpc, ts),
        "nmpc-daqp-cold-in-one-step": NonlinearMpc(config.vehicle, config.replace("nmpc", **one_step).nmpc, ts),
        "nmpc-rti-osqp (before)": NonlinearMpc(
            config.vehicle, config.replace("nmpc", qp_solver="osqp", exact_hessian_tilt_rad=0.0, **one_step).nmpc, ts
        ),
    }


def ipopt_peers(config: Config, quick: bool) -> dict[str, Any]:
    """The authors' formulation on CasADi + IPOPT (the `bench` extra); none without CasADi."""
    try:
        import casadi  # noqa: F401
    except ImportError:
        print("(CasADi not installed: the IPOPT peers are left out; pip install -e '.[bench]' adds them)")
        return {}
    ts = config.autopilot.sample_time_s
    peers: dict[str, Any] = {"ipopt-mx (authors)": IpoptNmpc(config.vehicle, config.nmpc, ts, expand=False)}
    if not quick:
        peers["ipopt-sx-expanded"] = IpoptNmpc(config.vehicle, config.nmpc, ts, expand=True)
    return peers


def run(quick: bool = False) -> dict[str, Any]:
    """The NMPC's methods side by side, and CasADi + IPOPT (MX as the authors wrote it, and
    SX-expanded) when installed, in the same run on the same plants."""
    config = Config()
    # recover-inverted: the peer starts from the authors' guess (the measured state, hover thrust);
    # from it IPOPT stays at the inverted stationary point and falls (see autopilot/nmpc.py).
    scenarios = [("step", 10.0)] if quick else [("step", 10.0), ("mpc-path", 40.0), ("recover-inverted", 30.0)]
    peers = nmpc_peers(config) | ipopt_peers(config, quick)
    results: dict[str, Any] = {}
    for scenario, duration in scenarios:
        row = fly_side_by_side(peers, config, scenario, duration)
        ours = row[OURS]
        for name, other in row.items():
            if name == OURS:
                continue
            other["speedup_of_nmpc_median"] = other["median_ms"] / ours["median_ms"]
            other["speedup_of_nmpc_p99"] = other["p99_ms"] / ours["p99_ms"]
            other["speedup_of_nmpc_max"] = other["max_ms"] / ours["max_ms"]
            other["nmpc_error_ratio"] = ours["rms_position_error_m"] / other["rms_position_error_m"]
        ours["cold_start_steps"] = peers[OURS].cold_start_steps
        ours["qp_fallbacks"] = peers[OURS].qp_fallbacks
        results[scenario] = row
        print(
            f"== {scenario} ({duration:.0f} s, {ours['steps']} steps; the cold start took "
            f"{ours['cold_start_steps']} steps, DAQP failures solved by OSQP: {ours['qp_fallbacks']})"
        )
        for name, r in row.items():
            extra = ""
            if "speedup_of_nmpc_median" in r:
                extra = (
                    f"  ours is {r['speedup_of_nmpc_median']:.1f}x / {r['speedup_of_nmpc_p99']:.1f}x / "
                    f"{r['speedup_of_nmpc_max']:.1f}x faster (median / p99 / max), "
                    f"error ratio ours/peer {r['nmpc_error_ratio']:.3f}"
                )
            print(
                f"{name:27s} median {r['median_ms']:7.2f} ms  p99 {r['p99_ms']:7.2f} ms  max {r['max_ms']:7.2f} ms  "
                f"(first {r['first_ms']:6.2f} ms, p99 after it {r['p99_after_first_ms']:6.2f} ms)  "
                f"rms error {r['rms_position_error_m']:.4f} m  max tilt {r['max_tilt_deg']:.1f} deg  "
                f"final |roll| {r['final_abs_roll_deg']:.1f} deg  "
                f"fallbacks {r['fallbacks']}{extra}"
            )
    return results


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--quick", action="store_true", help="the step scenario only, MX peer only")
    parser.add_argument("--json", action="store_true", help="print the results as JSON at the end")
    args = parser.parse_args()
    results = run(quick=args.quick)
    if args.json:
        print(json.dumps(results))


if __name__ == "__main__":
    main()
