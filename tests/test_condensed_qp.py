"""The NMPC's condensed QP on DAQP (autopilot/control/condensed_qp.py) and the cold start spread over steps.

Independent answers: OSQP at a tight tolerance with polishing on the sparse multiple-shooting QP
(the states kept as variables, the dynamics as equality rows), the NMPC flown on that sparse QP,
and the NMPC's own iteration counts.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import numpy as np
import pytest

from autopilot.control.condensed_qp import CondensedQp, StageCosts
from autopilot.control.nmpc import NonlinearMpc, prediction_and_jacobians
from quadmpc.config import Config, ConfigError, NmpcSettings, build_section
from quadmpc.launch.closed_loop import run_closed_loop
from quadmpc.scenarios import make_scenario
from quadmpc.vehicle import I_ALPHA, I_BETA, I_X, I_Z, VehicleParams

PARAMS = VehicleParams()
TS = 0.2


def inverted_qp(curved: bool):
    """The QP of the recovery's second SQP iteration: upside down, rotors saturated over most of
    the horizon, the trust region holding, the curvature (exact Hessian) large."""
    controller = NonlinearMpc(PARAMS, NmpcSettings(qp_solver="osqp", cold_start_step_iterations=1))
    scenario = make_scenario("recover-inverted")
    x0 = scenario.initial_state
    controller.step(0.0, x0, scenario.reference(0.0))
    plan = controller._plan
    x_next, a_step, b_step = prediction_and_jacobians(PARAMS, plan.x[:-1], plan.u, TS)
    target = controller._reference_state(scenario.reference(0.0), x0)
    q, lo, hi = controller.qp.vectors(plan.x, plan.u, x_next, x0, target)
    curvature = controller._lagrangian_curvature(plan.x, plan.u, a_step, b_step, plan.y) if curved else None
    return controller, plan, x0, x_next, a_step, b_step, q, lo, hi, curvature


def sparse_matrices(controller, a_step, b_step, curvature):
    """The sparse QP's P (full, symmetric) and A, dense."""
    qp = controller.qp
    p = qp.P.copy()
    p.data = qp.hessian_values(curvature)
    full = p.toarray()
    return np.triu(full) + np.triu(full, 1).T, qp.constraint_matrix(qp.constraint_values(a_step, b_step)).toarray()


def sparse_answer(controller, a_step, b_step, q, lo, hi, curvature):
    """Clarabel (an interior-point method, through CVXPY) on the sparse QP: OSQP does not reach
    1e-10 on it in 400,000 iterations, which is why the NMPC condenses it."""
    cp = pytest.importorskip("cvxpy")
    p_full, a_full = sparse_matrices(controller, a_step, b_step, curvature)
    eq = lo == hi
    z = cp.Variable(controller.qp.n_var)
    problem = cp.Problem(
        cp.Minimize(0.5 * cp.quad_form(z, cp.psd_wrap(p_full)) + q @ z),
        [a_full[eq] @ z == lo[eq], a_full[~eq] @ z >= lo[~eq], a_full[~eq] @ z <= hi[~eq]],
    )
    problem.solve(solver=cp.CLARABEL, tol_gap_abs=1e-12, tol_gap_rel=1e-12, tol_feas=1e-12)
    assert problem.status == "optimal"
    return z.value, problem.value


@dataclass(frozen=True)
class Condensed:
    dx: np.ndarray
    du: np.ndarray
    y: np.ndarray
    working_set: np.ndarray
    iterations: int


def condensed_answer(controller, plan, x0, x_next, a_step, b_step, q, lo, hi, curvature, working_set=None):
    """The NMPC's own condensed step on this QP (as its SQP iteration calls it), in the sparse
    QP's variables."""
    warm = dataclasses.replace(plan, working_set=working_set)
    answer = controller._condensed_step(warm, x_next, a_step, b_step, x0, q, lo, hi, curvature)
    assert answer is not None, controller.last_qp_failure
    n, n_x = controller.settings.horizon, controller.qp.n_x
    dx, du = answer.dz[:n_x].reshape(n + 1, 12), answer.dz[n_x:].reshape(n, 4)
    return Condensed(dx, du, answer.y, answer.working_set, answer.iterations)


@pytest.mark.parametrize("curved", [False, True], ids=["gauss-newton", "exact-hessian"])
def test_condensed_solution_equals_the_sparse_qp(curved: bool) -> None:
    controller, plan, x0, x_next, a_step, b_step, q, lo, hi, curvature = inverted_qp(curved)
    if curved:
        assert curvature is not None and np.max(np.abs(curvature)) > 1.0
    ours = condensed_answer(controller, plan, x0, x_next, a_step, b_step, q, lo, hi, curvature)
    z_ref, cost_ref = sparse_answer(controller, a_step, b_step, q, lo, hi, curvature)
    qp, n = controller.qp, controller.settings.horizon
    du_ref = z_ref[qp.n_x :].reshape(n, 4)
    dx_ref = z_ref[: qp.n_x].reshape(n + 1, 12)
    # A hard QP: many saturated rotors (the input box), the trust region on roll and pitch.
    n_bounds = 4 * n
    assert np.count_nonzero(ours.working_set[:n_bounds]) > 40
    assert np.count_nonzero(ours.working_set[n_bounds:]) >= 1
    np.testing.assert_allclose(ours.du, du_ref, atol=1e-6)
    np.testing.assert_allclose(ours.dx, dx_ref, atol=1e-6 * (1 + np.abs(dx_ref).max()))
    p_full, a_full = sparse_matrices(controller, a_step, b_step, curvature)
    z = np.concatenate([ours.dx.ravel(), ours.du.ravel()])
    assert 0.5 * z @ p_full @ z + q @ z == pytest.approx(cost_ref, rel=1e-8, abs=1e-8)
    # The multipliers, in the sparse QP's layout and OSQP's sign: its KKT conditions hold.
    # Stationarity P z + q + A'y = 0 ...
    residual = p_full @ z + q + a_full.T @ ours.y
    assert np.max(np.abs(residual)) < 1e-6 * (1 + np.max(np.abs(q)))
    # ... and complementarity: y < 0 only at a lower bound, y > 0 only at an upper one.
    rows = a_full @ z
    inequality = lo != hi
    tight = 1e-7 * (1 + np.abs(rows))
    big = 1e-8 * (1 + np.max(np.abs(ours.y)))
    assert np.all((ours.y[inequality] > -big) | (rows[inequality] - lo[inequality] < tight[inequality]))
    assert np.all((ours.y[inequality] < big) | (hi[inequality] - rows[inequality] < tight[inequality]))


def test_a_warm_start_from_the_answer_takes_no_more_iterations_and_gives_the_same_answer() -> None:
    controller, plan, x0, x_next, a_step, b_step, q, lo, hi, curvature = inverted_qp(True)
    cold = condensed_answer(controller, plan, x0, x_next, a_step, b_step, q, lo, hi, curvature)
    warm = condensed_answer(controller, plan, x0, x_next, a_step, b_step, q, lo, hi, curvature, cold.working_set)
    assert cold.iterations > 50  # the cold start adds its bounds one at a time
    assert warm.iterations <= 2
    np.testing.assert_allclose(warm.du, cold.du, atol=1e-9)


def test_shifted_working_set_moves_each_stage_one_on() -> None:
    qp = CondensedQp(horizon=3, n_x=12, n_u=4, trust_states=(I_ALPHA, I_BETA))
    bounds = np.array([[1, 0, 3, 0], [0, 1, 0, 0], [3, 3, 0, 1]], dtype=np.int32)
    trust = np.array([[1, 0], [0, 3], [1, 1]], dtype=np.int32)
    working = np.concatenate([bounds.ravel(), trust.ravel()])
    shifted = qp.shifted_working_set(working, 1)
    np.testing.assert_array_equal(shifted[:12].reshape(3, 4), [[0, 1, 0, 0], [3, 3, 0, 1], [0, 0, 0, 0]])
    np.testing.assert_array_equal(shifted[12:].reshape(3, 2), [[0, 3], [1, 1], [0, 0]])
    assert not np.any(qp.shifted_working_set(working, 5))


def test_a_daqp_failure_is_solved_by_osqp_and_counted() -> None:
    scenario = make_scenario("step")
    failing, twin = NonlinearMpc(PARAMS, NmpcSettings()), NonlinearMpc(PARAMS, NmpcSettings())
    x = scenario.initial_state
    for controller in (failing, twin):
        assert controller.step(0.0, x, scenario.reference(0.0)).status == "optimal"
    assert failing.qp_fallbacks == 0
    x = prediction_and_jacobians(PARAMS, x[None], twin._last_command[None], TS, 4)[0][0]
    # A DAQP that may take no iteration fails every QP that has a constraint to add.
    failing._condensed.max_iter = 0
    step = failing.step(TS, x, scenario.reference(TS))
    assert step.status == "optimal"
    assert failing.qp_fallbacks == 1 and "iteration limit" in (failing.last_qp_failure or "")
    # OSQP's answer to the same QP: DAQP's own, to OSQP's tolerance.
    expected = twin.step(TS, x, scenario.reference(TS))
    assert twin.qp_fallbacks == 0
    np.testing.assert_allclose(step.rotor_command, expected.rotor_command, atol=5e-3)
    assert step.iterations > 10  # ADMM iterations, not DAQP's handful


def small_qp(input_curvature: float):
    """A two-stage QP with the identity dynamics, the input cost `input_curvature` I and a
    linear cost of one on every input; box |du| <= 10, no trust region to speak of."""
    n = 2
    qp = CondensedQp(horizon=n, n_x=12, n_u=4, trust_states=(I_ALPHA, I_BETA))
    costs = StageCosts(
        state_hessian=np.zeros((n + 1, 12, 12)),
        cross=np.zeros((n, 4, 12)),
        input_hessian=np.tile(input_curvature * np.eye(4), (n, 1, 1)),
        state_linear=np.zeros((n + 1, 12)),
        input_linear=np.ones((n, 4)),
    )
    a, b, gaps = np.tile(np.eye(12), (n, 1, 1)), np.zeros((n, 12, 4)), np.zeros((n, 12))
    return qp.solve(a, b, gaps, np.zeros(12), costs, np.full((n, 4), -10.0), np.full((n, 4), 10.0), 1e3)


def test_a_small_qp_is_answered_exactly_and_a_hessian_not_positive_definite_refused() -> None:
    # min 1/2 r du^2 + du over |du| <= 10: du = -1/r inside the box, the bound at r = 0.05.
    inside, bound = small_qp(2.0), small_qp(0.05)
    assert inside.status == bound.status == "solved"
    np.testing.assert_allclose(inside.du, -0.5, atol=1e-12)
    np.testing.assert_allclose(bound.du, -10.0, atol=1e-12)
    # The box's multipliers, in the sparse QP's sign: the lower bound pushes up by 1 - 0.05 * 10.
    np.testing.assert_allclose(bound.y[-8 - 4 : -4], -0.5, atol=1e-12)
    assert np.all(inside.y == 0.0)
    refused = small_qp(-1.0)  # concave: DAQP's method needs H = R'R
    assert refused.status == "failed" and "not positive definite" in refused.detail


def test_qp_solver_is_validated_by_name() -> None:
    with pytest.raises(ConfigError, match="nmpc.qp_solver"):
        build_section(NmpcSettings, {"qp_solver": "qpoases"}, "nmpc")
    with pytest.raises(ConfigError, match="nmpc.cold_start_step_iterations"):
        build_section(NmpcSettings, {"cold_start_step_iterations": 0}, "nmpc")


def test_the_step_flight_on_daqp_equals_the_flight_on_osqp() -> None:
    """The same controller on the two QP methods: OSQP stops at its 1e-4 tolerance, DAQP solves
    exactly, so the flights agree to that tolerance, not to the bit."""
    records = {
        solver: run_closed_loop(Config().replace("nmpc", qp_solver=solver), "step", "nmpc", duration_s=10.0)
        for solver in ("daqp", "osqp")
    }
    daqp, sparse = records["daqp"], records["osqp"]
    assert all(s == "optimal" for s in daqp.status)
    np.testing.assert_allclose(daqp.state[:, I_X : I_Z + 1], sparse.state[:, I_X : I_Z + 1], atol=2e-3)
    np.testing.assert_allclose(daqp.rotor_command, sparse.rotor_command, atol=2e-3)


# ---------------------------------------------------------------- the cold start over several steps


def test_a_cold_start_goes_on_over_steps_a_few_iterations_each() -> None:
    settings = NmpcSettings(cold_start_step_iterations=3)
    controller = NonlinearMpc(PARAMS, settings)
    scenario = make_scenario("recover-inverted")
    x = scenario.initial_state.copy()
    iterations, exact = [], []
    original = controller._sqp_iteration

    def counted(plan, measured, target, warm_y, exact_hessian):
        exact.append(exact_hessian)
        return original(plan, measured, target, warm_y, exact_hessian)

    controller._sqp_iteration = counted  # type: ignore[method-assign]
    for k in range(15):
        t = k * TS
        exact.clear()
        step = controller.step(t, x, scenario.reference(t))
        assert step.status == "optimal" and step.predicted_commands is not None
        iterations.append(len(exact))
        if controller.cold_start_steps and k < controller.cold_start_steps:
            assert all(exact)  # the cold start's iterations keep the curvature, over every step
        x = prediction_and_jacobians(PARAMS, x[None], step.rotor_command[None], TS, 4)[0][0]
    spread = controller.cold_start_steps
    # Upside down the cold start needs more than 3 iterations: it spans several steps, 3 each
    # until the last ...
    assert spread >= 3 and iterations[: spread - 1] == [3] * (spread - 1) and 1 <= iterations[spread - 1] <= 3
    # ... and then the real-time iteration runs as always: one iteration a step.
    assert iterations[spread:] == [1] * (15 - spread)


def test_a_cold_start_allowed_every_iteration_in_one_step_converges_there() -> None:
    controller = NonlinearMpc(PARAMS, NmpcSettings(cold_start_step_iterations=30))
    scenario = make_scenario("recover-inverted")
    step = controller.step(0.0, scenario.initial_state, scenario.reference(0.0))
    assert step.status == "optimal" and controller.cold_start_steps == 1 and step.iterations > 0
    assert controller._cold_iterations_left == 0


def test_a_cold_start_from_near_upright_runs_gauss_newton() -> None:
    """From hover (the step scenario) the curvature is left out of the cold start (it costs two
    thirds of an exact iteration, and Gauss-Newton converges there as fast); from upside down it
    is in from the first iteration with multipliers to weight it."""
    for scenario_name, expected in (("step", False), ("recover-inverted", True)):
        controller = NonlinearMpc(PARAMS, NmpcSettings())
        exact: list[bool] = []
        original = controller._sqp_iteration

        def counted(plan, measured, target, warm_y, exact_hessian, original=original, exact=exact):
            exact.append(exact_hessian)
            return original(plan, measured, target, warm_y, exact_hessian)

        controller._sqp_iteration = counted  # type: ignore[method-assign]
        scenario = make_scenario(scenario_name)
        step = controller.step(0.0, scenario.initial_state, scenario.reference(0.0))
        # From upside down 2 exact iterations a step; from hover Gauss-Newton to convergence.
        assert step.status == "optimal" and exact == [expected] * (2 if expected else len(exact)), scenario_name
        assert controller.cold_start_steps == 1 and (controller._cold_iterations_left > 0) == expected
    # The recorded method: every cold start exact.
    controller = NonlinearMpc(PARAMS, NmpcSettings(exact_hessian_tilt_rad=0.0))
    controller.step(0.0, make_scenario("step").initial_state, make_scenario("step").reference(0.0))
    assert controller._cold_exact


@pytest.mark.parametrize(("scenario_name", "held_iterations"), [("step", 4), ("mpc-path", 2), ("regulation", 3)])
def test_the_near_upright_cold_start_flies_the_hover_lqr_law_and_converges_sooner(scenario_name, held_iterations):
    """The near-upright cold guess is the hover linearisation flown by its LQR law: a trajectory
    that heads for the target, where the measured state held at hover thrust (the authors' guess)
    does not. Gauss-Newton converges from it in one iteration fewer, to the same first command
    (the peer: the held guess, converged by the same iterations to the same tolerance)."""
    scenario = make_scenario(scenario_name)
    x0, reference = scenario.initial_state, scenario.reference(0.0)

    def first_step(held=False):
        controller = NonlinearMpc(PARAMS, NmpcSettings())
        if held:  # the peer: the authors' guess, the measured state held at hover thrust
            controller._near_upright_guess = lambda measured, target: controller._held_guess(measured)  # type: ignore[method-assign]
        iterations: list[float] = []
        original = controller._sqp_iteration

        def counted(*args, original=original):
            outcome = original(*args)
            iterations.append(outcome[1])
            return outcome

        controller._sqp_iteration = counted  # type: ignore[method-assign]
        return controller, controller.step(0.0, x0, reference), iterations

    controller, ours, our_steps = first_step()
    _, peer, peer_steps = first_step(held=True)
    assert ours.status == peer.status == "optimal"
    assert len(peer_steps) == held_iterations and len(our_steps) == held_iterations - 1, (our_steps, peer_steps)
    np.testing.assert_allclose(ours.rotor_command, peer.rotor_command, atol=2e-3)
    # The guess itself: it starts at the measured state and heads for the target.
    target = controller._reference_state(reference, x0)
    guess = controller._near_upright_guess(x0, target)
    assert np.array_equal(guess.x[0], x0)
    position = [I_X, I_X + 1, I_Z]
    assert np.linalg.norm(guess.x[-1, position] - target[position]) < 0.5 * np.linalg.norm(
        x0[position] - target[position]
    )


def test_without_a_hover_lqr_law_the_near_upright_cold_start_begins_from_the_held_state(monkeypatch) -> None:
    """Should the Riccati equation have no stabilising solution, the NMPC still builds and flies:
    its near-upright guess is then the measured state held at hover thrust."""

    def no_solution(*args, **kwargs):
        raise np.linalg.LinAlgError("no stabilising solution")

    monkeypatch.setattr("autopilot.control.nmpc.scipy.linalg.solve_discrete_are", no_solution)
    controller = NonlinearMpc(PARAMS, NmpcSettings())
    assert controller._hover_law is None
    scenario = make_scenario("step")
    x0 = scenario.initial_state
    guess = controller._near_upright_guess(x0, controller._reference_state(scenario.reference(0.0), x0))
    np.testing.assert_array_equal(guess.x, np.tile(x0, (41, 1)))
    np.testing.assert_array_equal(guess.u, np.tile(controller.u_trim, (40, 1)))
    assert controller.step(0.0, x0, scenario.reference(0.0)).status == "optimal"
