"""The NMPC (autopilot/nmpc.py): its prediction model, its QP, its fallbacks, and its flights.

Independent answers: quadmpc.vehicle's scalar dynamics and Jacobians, the RK4 on it, central finite
differences, CVXPY (Clarabel) on the same QP, a block-by-block dense assembly of the constraint
matrix, the closed-form overshoot of a 4th-order Butterworth loop, and the linear MPC.
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
import scipy.signal

from autopilot.control.nmpc import (
    CURVED_STATES,
    NonlinearMpc,
    make_nmpc_controller,
    prediction,
    prediction_and_jacobians,
    rk4_jacobian_pattern,
)
from quadmpc.config import Config, ConfigError, NmpcSettings, build_section
from quadmpc.integration import rk4_step as reference_rk4_step
from quadmpc.integration import rk4_steps_gradient
from quadmpc.launch.closed_loop import run_closed_loop
from quadmpc.metrics import wrap_angle
from quadmpc.scenarios import Reference, make_scenario
from quadmpc.vehicle import (
    I_ALPHA,
    I_BETA,
    I_GAMMA,
    I_X,
    I_Y,
    I_Z,
    VEL,
    VehicleParams,
    batched_dynamics,
    dynamics,
    hover_trim,
    jacobians,
)

PARAMS = VehicleParams()
TS = 0.2


def random_points(seed: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    """States with large angles and rates, and rotor commands strictly inside the bounds."""
    rng = np.random.default_rng(seed)
    x = rng.normal(scale=[1, 1, 1, 2, 2, 2, 3, 3, 3, 5, 5, 5], size=(m, 12))
    u = rng.uniform(0.05, 1.45, size=(m, 4))
    return x, u


# ---------------------------------------------------------------- the prediction model


def test_batched_dynamics_equal_the_vehicle_model() -> None:
    x, u = random_points(1, 20)
    f, dfdx, dfdu = batched_dynamics(PARAMS, x, u)
    for i in range(len(x)):
        a, b = jacobians(PARAMS, x[i], u[i])
        np.testing.assert_allclose(f[i], dynamics(PARAMS, x[i], u[i]), rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(dfdx[i], a, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(dfdu[i], b, rtol=1e-12, atol=1e-12)


def test_a_rotor_on_its_bound_keeps_its_inward_sensitivity() -> None:
    """vehicle.jacobians zeroes a clipped rotor; the prediction model must not (the QP bounds u)."""
    x = np.zeros(12)
    u = np.array([0.0, 0.7, 0.7, 0.7])
    _, _, dfdu = batched_dynamics(PARAMS, x[None], u[None])
    _, b_vehicle = jacobians(PARAMS, x, u)
    assert np.all(b_vehicle[:, 0] == 0.0)
    forward = (dynamics(PARAMS, x, u + np.array([1e-6, 0, 0, 0])) - dynamics(PARAMS, x, u)) / 1e-6
    np.testing.assert_allclose(dfdu[0][:, 0], forward, atol=1e-6)


@pytest.mark.parametrize("substeps", [1, 3])
def test_rk4_step_equals_sitl_rk4(substeps: int) -> None:
    x, u = random_points(2, 6)
    x_next = prediction(PARAMS, x, u, TS, substeps)
    x_next_j, _, _ = prediction_and_jacobians(PARAMS, x, u, TS, substeps)
    for i in range(len(x)):
        expected = x[i]
        for _ in range(substeps):
            expected = reference_rk4_step(lambda s, v: dynamics(PARAMS, s, v), expected, u[i], TS / substeps)
        np.testing.assert_allclose(x_next[i], expected, rtol=1e-12, atol=1e-12)
        np.testing.assert_allclose(x_next_j[i], expected, rtol=1e-12, atol=1e-12)


@pytest.mark.parametrize("substeps", [1, 2])
def test_rk4_jacobians_equal_central_differences(substeps: int) -> None:
    x, u = random_points(3, 8)
    _, a, b = prediction_and_jacobians(PARAMS, x, u, TS, substeps)
    h = 1e-6
    for j in range(12):
        e = np.zeros(12)
        e[j] = h
        fd = (prediction(PARAMS, x + e, u, TS, substeps) - prediction(PARAMS, x - e, u, TS, substeps)) / (2 * h)
        np.testing.assert_allclose(a[:, :, j], fd, rtol=1e-6, atol=1e-7)
    for j in range(4):
        e = np.zeros(4)
        e[j] = h
        fd = (prediction(PARAMS, x, u + e, TS, substeps) - prediction(PARAMS, x, u - e, TS, substeps)) / (2 * h)
        np.testing.assert_allclose(b[:, :, j], fd, rtol=1e-6, atol=1e-7)


@pytest.mark.parametrize("substeps", [1, 3])
def test_rk4_gradient_equals_central_differences_of_the_weighted_end_state(substeps: int) -> None:
    """Reverse mode through the RK4 (the NMPC's curvature) against differences of w . F itself."""
    x, u = random_points(4, 8)
    weights = np.random.default_rng(5).normal(size=(8, 12))
    g_x, g_u = rk4_steps_gradient(lambda s, v: batched_dynamics(PARAMS, s, v), x, u, TS, substeps, weights)

    def weighted(xx: np.ndarray, uu: np.ndarray) -> np.ndarray:
        return np.sum(weights * prediction(PARAMS, xx, uu, TS, substeps), axis=1)

    h = 1e-6
    for j in range(12):
        e = np.zeros(12)
        e[j] = h
        fd = (weighted(x + e, u) - weighted(x - e, u)) / (2 * h)
        np.testing.assert_allclose(g_x[:, j], fd, rtol=1e-6, atol=1e-6)
    for j in range(4):
        e = np.zeros(4)
        e[j] = h
        fd = (weighted(x, u + e) - weighted(x, u - e)) / (2 * h)
        np.testing.assert_allclose(g_u[:, j], fd, rtol=1e-6, atol=1e-6)


def test_jacobian_pattern_covers_every_nonzero() -> None:
    pattern_a, pattern_b = rk4_jacobian_pattern(PARAMS)
    x, u = random_points(4, 50)
    _, a, b = prediction_and_jacobians(PARAMS, x, u, TS)
    assert not np.any((np.abs(a) > 0) & ~pattern_a[None])
    assert not np.any((np.abs(b) > 0) & ~pattern_b[None])
    # Yaw drives nothing but itself; positions drive nothing but themselves.
    assert pattern_a[:, I_GAMMA].sum() == 1 and pattern_a[:, I_X].sum() == 1


# ---------------------------------------------------------------- the QP


def dense_constraint_matrix(qp, a_step: np.ndarray, b_step: np.ndarray) -> np.ndarray:
    """The multiple-shooting constraint matrix assembled block by block (row layout of the docstring)."""
    n = qp.horizon
    dense = np.zeros((qp.n_con, qp.n_var))
    dense[:12, :12] = np.eye(12)
    for k in range(n):
        rows = slice(12 * (k + 1), 12 * (k + 2))
        dense[rows, 12 * (k + 1) : 12 * (k + 2)] = np.eye(12)
        dense[rows, 12 * k : 12 * (k + 1)] = -a_step[k]
        dense[rows, qp.n_x + 4 * k : qp.n_x + 4 * (k + 1)] = -b_step[k]
    base = 12 * (n + 1)
    dense[base : base + 4 * n, qp.n_x :] = np.eye(4 * n)
    for k in range(n):
        dense[base + 4 * n + 2 * k, 12 * (k + 1) + I_ALPHA] = 1.0
        dense[base + 4 * n + 2 * k + 1, 12 * (k + 1) + I_BETA] = 1.0
    return dense


def mid_flight_linearisation(controller: NonlinearMpc):
    """A nontrivial point: the step scenario flown 1 s, then the next QP's data."""
    scenario = make_scenario("step")
    x = scenario.initial_state.copy()
    for k in range(5):
        step = controller.step(k * TS, x, scenario.reference(k * TS))
        x = prediction(PARAMS, x[None], step.rotor_command[None], TS, 4)[0]
    plan = controller._shifted(controller._plan, 1)
    x_next, a_step, b_step = prediction_and_jacobians(PARAMS, plan.x[:-1], plan.u, TS)
    target = controller._reference_state(scenario.reference(1.0), x)
    q, lo, hi = controller.qp.vectors(plan.x, plan.u, x_next, x, target)
    return a_step, b_step, q, lo, hi


def test_constraint_matrix_matches_a_dense_block_assembly() -> None:
    controller = NonlinearMpc(PARAMS, NmpcSettings(horizon=6))
    a_step, b_step, *_ = mid_flight_linearisation(controller)
    sparse = controller.qp.constraint_matrix(controller.qp.constraint_values(a_step, b_step)).toarray()
    np.testing.assert_array_equal(sparse, dense_constraint_matrix(controller.qp, a_step, b_step))


def test_qp_solution_matches_cvxpy() -> None:
    cp = pytest.importorskip("cvxpy")
    import osqp

    settings = NmpcSettings(eps_abs=1e-8, eps_rel=1e-8, max_iter=100000)
    controller = NonlinearMpc(PARAMS, settings)
    a_step, b_step, q, lo, hi = mid_flight_linearisation(controller)
    qp = controller.qp
    a_matrix = qp.constraint_matrix(qp.constraint_values(a_step, b_step))
    solver = osqp.OSQP()
    solver.setup(qp.P, q, a_matrix, lo, hi, eps_abs=1e-8, eps_rel=1e-8, max_iter=100000, polishing=True, verbose=False)
    ours = solver.solve(raise_error=False)
    assert ours.info.status_val == osqp.SolverStatus.OSQP_SOLVED

    p_full = qp.P.toarray()
    p_full = np.triu(p_full) + np.triu(p_full, 1).T
    z = cp.Variable(qp.n_var)
    dense_a = dense_constraint_matrix(qp, a_step, b_step)
    problem = cp.Problem(
        cp.Minimize(0.5 * cp.quad_form(z, cp.psd_wrap(p_full)) + q @ z), [dense_a @ z >= lo, dense_a @ z <= hi]
    )
    problem.solve(solver=cp.CLARABEL)
    assert problem.status == "optimal"
    du_ours = ours.x[qp.n_x :]
    du_ref = z.value[qp.n_x :]
    np.testing.assert_allclose(du_ours, du_ref, atol=1e-4)
    np.testing.assert_allclose(ours.info.obj_val, problem.value, rtol=1e-6)


def test_exact_hessian_blocks_are_convex_and_act_only_on_curved_variables() -> None:
    controller = NonlinearMpc(PARAMS, NmpcSettings(hessian="exact"))
    scenario = make_scenario("recover-inverted")
    controller.step(0.0, scenario.initial_state, scenario.reference(0.0))
    plan = controller._plan
    _, a_step, b_step = prediction_and_jacobians(PARAMS, plan.x[:-1], plan.u, TS)
    curvature = controller._lagrangian_curvature(plan.x, plan.u, a_step, b_step, plan.y)
    assert curvature is not None and curvature.shape == (40, len(CURVED_STATES) + 4, len(CURVED_STATES) + 4)
    total = curvature + controller.qp.base_curved_block[None]
    rounding = 1e-10 * np.max(np.abs(total))
    assert np.min(np.linalg.eigvalsh(total)) >= controller.settings.regularisation - rounding
    # Inverted and turning, the curvature is far from zero: this is what Gauss-Newton leaves out.
    assert np.max(np.abs(curvature)) > 1.0


# ---------------------------------------------------------------- robustness


@pytest.mark.parametrize("qp_solver", ["daqp", "osqp"])
def test_failed_qp_falls_back_to_shifted_plan_then_hover(qp_solver: str) -> None:
    controller = NonlinearMpc(PARAMS, NmpcSettings(max_shifted_steps=2, qp_solver=qp_solver))
    scenario = make_scenario("step")
    x = scenario.initial_state
    first = controller.step(0.0, x, scenario.reference(0.0))
    assert first.status == "optimal"
    planned_inputs = controller._plan.u.copy()
    # A DAQP and an OSQP that can never finish (DAQP's failure goes to OSQP): every later QP fails.
    controller._condensed.max_iter = 0
    controller._osqp.update_settings(max_iter=1)
    controller.settings = dataclasses.replace(controller.settings, max_inexact_primal_residual=0.0)
    statuses, commands = [], []
    for k in range(1, 5):
        step = controller.step(k * TS, x, scenario.reference(k * TS))
        statuses.append(step.status)
        commands.append(step.rotor_command)
        assert controller.last_failure is not None and "QP status" in controller.last_failure
    assert statuses == ["shifted", "shifted", "hover", "hover"]
    # The previous solution shifted: its second input, then its third.
    np.testing.assert_allclose(commands[0], planned_inputs[1])
    np.testing.assert_allclose(commands[1], planned_inputs[2])
    np.testing.assert_allclose(commands[2], hover_trim(PARAMS))


def test_bad_measurement_never_raises() -> None:
    controller = NonlinearMpc(PARAMS)
    ref = Reference(np.zeros(3), 0.0)
    for bad in (np.full(12, np.nan), np.zeros(5), np.full(12, np.inf)):
        step = controller.step(0.0, bad, ref)
        assert step.status == "hover"
        assert np.all((step.rotor_command >= 0) & (step.rotor_command <= 1.5))
    good = controller.step(0.0, np.zeros(12), ref)
    assert good.status == "optimal"
    after = controller.step(TS, np.full(12, np.nan), ref)
    assert after.status == "shifted"


def test_yaw_reference_aims_at_the_nearest_turn() -> None:
    controller = NonlinearMpc(PARAMS)
    x = np.zeros(12)
    x[I_GAMMA] = 2 * math.pi - 0.1
    target = controller._reference_state(Reference(np.zeros(3), 0.0), x)
    assert target[I_GAMMA] == pytest.approx(2 * math.pi)
    plain = NonlinearMpc(PARAMS, NmpcSettings(yaw_wrap="none"))
    assert plain._reference_state(Reference(np.zeros(3), 0.0), x)[I_GAMMA] == 0.0


def test_a_wrapped_yaw_measurement_changes_nothing() -> None:
    """Yaw near pi measured as +pi-e then -pi+e (as MAVLink wraps it): the same commands as unwrapped."""
    ref = Reference(np.array([1.0, 0.0, 0.5]), math.pi)
    wrapped, unwrapped = NonlinearMpc(PARAMS), NonlinearMpc(PARAMS)
    x = np.zeros(12)
    x[I_GAMMA] = math.pi - 0.01
    x[2] = 0.05  # turning through pi
    for k in range(8):
        measured = x.copy()
        measured[I_GAMMA] = float(wrap_angle(x[I_GAMMA]))
        a = wrapped.step(k * TS, measured, ref)
        b = unwrapped.step(k * TS, x, ref)
        np.testing.assert_allclose(a.rotor_command, b.rotor_command, atol=1e-6)
        x = prediction(PARAMS, x[None], b.rotor_command[None], TS, 4)[0]
    assert x[I_GAMMA] > math.pi  # it really crossed the wrap


def test_settings_are_validated_by_name() -> None:
    with pytest.raises(ConfigError, match="nmpc.hessian"):
        build_section(NmpcSettings, {"hessian": "newton"}, "nmpc")
    with pytest.raises(ConfigError, match="nmpc.trust_region_rad"):
        build_section(NmpcSettings, {"trust_region_rad": 0.0}, "nmpc")


# ---------------------------------------------------------------- flights on the nonlinear plant


def settling_time_s(t: np.ndarray, value: np.ndarray, target: float, band: float) -> float:
    outside = np.nonzero(np.abs(value - target) > band)[0]
    if len(outside) == 0:
        return 0.0
    return float(t[outside[-1] + 1]) if outside[-1] + 1 < len(t) else math.inf


def butterworth4_overshoot() -> float:
    """Step overshoot of a 4th-order Butterworth loop: what LQ optimal control of a chain of four
    integrators with a cost on its output only gives, for any input weight."""
    b, a = scipy.signal.butter(4, 1.0, analog=True)
    _, y = scipy.signal.step((b, a), T=np.linspace(0, 30, 30001))
    return float(y.max() - 1.0)


def assert_commands_in_bounds(record) -> None:
    assert np.all(record.rotor_command >= 0.0) and np.all(record.rotor_command <= 1.5)


@pytest.mark.slow
def test_step_with_the_authors_penalty_settles_fast_without_overshoot() -> None:
    """The issue's step test, on the report's own formulation (the authors' r (sum u)^2)."""
    config = Config().replace("nmpc", input_penalty="total-thrust")
    record = run_closed_loop(config, "step", "nmpc", duration_s=10.0)
    assert_commands_in_bounds(record)
    assert all(s == "optimal" for s in record.status)
    for axis in range(3):
        position = record.state[:, I_X + axis]
        assert settling_time_s(record.t_s, position, 2.0, 0.05) <= 7.0
        assert (position.max() - 2.0) / 2.0 < 0.10
    tilt = np.degrees(np.max(np.abs(record.state[:, [I_ALPHA, I_BETA]])))
    assert tilt > 2.0


def test_step_with_the_default_penalty_settles_within_7_s_and_overshoots_like_butterworth() -> None:
    """With r |u - u_s|^2 and weights on position only, x and y are LQ loops of four integrators:
    their overshoot is the 4th-order Butterworth 10.8 %, whatever r. So the issue's < 10 % cannot
    hold for this penalty; z (two integrators) overshoots little."""
    record = run_closed_loop(Config(), "step", "nmpc", duration_s=10.0)
    assert_commands_in_bounds(record)
    assert all(s == "optimal" for s in record.status)
    expected = butterworth4_overshoot()
    assert expected == pytest.approx(0.108, abs=0.001)
    for axis in range(3):
        position = record.state[:, I_X + axis]
        assert settling_time_s(record.t_s, position, 2.0, 0.05) <= 7.0
        overshoot = (position.max() - 2.0) / 2.0
        if axis < 2:
            assert overshoot == pytest.approx(expected, abs=0.005)
        else:
            assert overshoot < 0.05
    tilt = np.degrees(np.max(np.abs(record.state[:, [I_ALPHA, I_BETA]])))
    assert tilt > 2.0


@pytest.mark.slow
def test_recovers_from_upside_down() -> None:
    record = run_closed_loop(Config(), "recover-inverted", "nmpc", duration_s=30.0)
    assert_commands_in_bounds(record)
    assert all(s == "optimal" for s in record.status), set(record.status)
    assert np.all(np.isfinite(record.state))
    # The README: "falls 113 m, upright and hovering at the origin from 23 s". Measured with
    # `quadmpc simulate --controller nmpc --scenario recover-inverted --bias 0 --json` and its record
    # (DAQP, the cold start spread over 6 steps): lowest z -112.82 m; hovering by the test's
    # measure from 22.8 s on; from 25 s within 1.8 cm, tilt under 0.31 degrees. On OSQP with the
    # cold start in one step (the method before): -112.80 m, from 23 s.
    assert -np.min(record.state[:, I_Z]) == pytest.approx(113.0, abs=0.5)
    roll = np.abs(wrap_angle(record.state[:, I_ALPHA]))
    pitch = np.abs(wrap_angle(record.state[:, I_BETA]))
    speed = np.linalg.norm(record.state[:, VEL], axis=1)
    distance = np.linalg.norm(record.state[:, [I_X, I_Y, I_Z]], axis=1)
    hovering_at_origin = (distance < 0.1) & (roll < math.radians(2)) & (pitch < math.radians(2)) & (speed < 0.2)
    from_23 = record.t_s >= 23.0 - 1e-9
    assert np.all(hovering_at_origin[from_23]), record.t_s[from_23 & ~hovering_at_origin]
    assert not hovering_at_origin[np.searchsorted(record.t_s, 22.0 - 1e-9)]  # not yet a second before
    assert np.max(np.abs(record.state[from_23][:, [I_X, I_Y, I_Z]])) < 0.1  # x and y too, not only z
    assert np.max(np.abs(record.state[-1, [I_X, I_Y, I_Z]])) < 0.01  # and still closing in at 29.8 s


def test_gauss_newton_alone_stays_stuck_upside_down_from_a_naive_guess() -> None:
    """Why the cold guess matters: linearised at the inverted hover, rolling looks useless."""
    controller = NonlinearMpc(PARAMS, NmpcSettings(hessian="gauss-newton"))
    x = make_scenario("recover-inverted").initial_state
    plan = controller._cold_guess(x, controller._reference_state(Reference(np.zeros(3), 0.0), x))
    naive = dataclasses.replace(plan, x=np.tile(x, (41, 1)), u=np.tile(controller.u_trim, (40, 1)))
    for _ in range(5):
        outcome = controller._sqp_iteration(naive, x, np.zeros(12), naive.y, exact_hessian=False)
        assert not isinstance(outcome, str)
        naive = outcome[0]
    assert np.allclose(naive.x[:, I_ALPHA], math.pi, atol=1e-6)
    assert np.allclose(naive.u, 0.0, atol=1e-3)  # rotors off: falling is its best plan


def test_factory_builds_from_config() -> None:
    config = Config().replace("nmpc", horizon=10)
    controller = make_nmpc_controller(config)
    assert controller.name == "nmpc" and controller.qp.horizon == 10
    step = controller.step(0.0, np.zeros(12), Reference(np.zeros(3), 0.0))
    assert step.predicted_states is not None and step.predicted_states.shape == (11, 12)
    np.testing.assert_allclose(step.rotor_command, hover_trim(PARAMS), atol=1e-3)
    assert step.predicted_states[-1, I_Z] == pytest.approx(0.0, abs=1e-3)


def test_nmpc_tracks_the_mpc_path_better_than_the_linear_mpc() -> None:
    """The "MPC" letters on the nonlinear plant, same config, same plant: the NMPC's RMS position
    error is lower than the linear MPC's (no 2 degree tilt bound, no linearisation error)."""
    config = Config()
    nmpc = run_closed_loop(config, "mpc-path", "nmpc")
    lmpc = run_closed_loop(config, "mpc-path", "lmpc")
    assert_commands_in_bounds(nmpc)
    assert all(s == "optimal" for s in nmpc.status)

    def rms(record) -> float:
        error = record.state[:, I_X : I_Z + 1] - record.reference[:, :3]
        return float(np.sqrt(np.mean(np.sum(error**2, axis=1))))

    assert rms(nmpc) < rms(lmpc)
    # The NMPC uses its larger tilt: beyond the linear MPC's 2 degree bound.
    assert np.degrees(np.max(np.abs(nmpc.state[:, [I_ALPHA, I_BETA]]))) > 2.0


def test_offset_free_nmpc_removes_the_course_bias_offset() -> None:
    """Bias -0.1 on every rotor (the course's offset-free deliverable): without the estimate the
    NMPC hovers low; with the z subsystem's Kalman filter it learns d = -0.1 and the offset goes."""
    biased = Config().replace("disturbance", rotor_bias=-0.1)
    plain = run_closed_loop(biased, "step", "nmpc", duration_s=10.0)
    offset_free = run_closed_loop(biased.replace("nmpc", offset_free=True), "step", "nmpc", duration_s=10.0)
    assert abs(plain.state[-1, I_Z] - 2.0) > 0.05
    assert abs(offset_free.state[-1, I_Z] - 2.0) < 0.005
    assert offset_free.disturbance_estimate[-1, 2] == pytest.approx(-0.1, abs=0.005)
    assert_commands_in_bounds(offset_free)
    assert all(s == "optimal" for s in offset_free.status)
