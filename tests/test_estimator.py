"""The offset-free estimators: the Kalman filter and the report's observer on the augmented model."""

from __future__ import annotations

import numpy as np
import pytest

from autopilot.control.estimator import (
    SubsystemEstimator,
    augmented_model,
    check_detectable,
    disturbance_input_matrix,
    measured_indices,
)
from autopilot.control.linear_mpc import make_lmpc, make_offset_free
from quadmpc.config import load_config
from quadmpc.launch.closed_loop import run_closed_loop
from quadmpc.linearisation import decompose
from quadmpc.vehicle import I_Z, VehicleParams

SYSTEMS = decompose(VehicleParams())


def _run_linear(est: SubsystemEstimator, name: str, d: float, steps: int, B_d=None, rng=None, sigma=0.0):
    """The subsystem's own linear model with disturbance d and a fixed input sequence."""
    s = SYSTEMS[name]
    B_d = s.B if B_d is None else B_d
    x = np.zeros(s.n_states)
    v_prev = 0.0
    estimates = []
    for k in range(steps):
        y = x + (rng.normal(0, sigma, s.n_states) if rng is not None else 0.0)
        estimates.append(est.update(y, v_prev))
        v = 0.05 * np.sin(0.3 * k)
        x = s.A @ x + s.B[:, 0] * v + B_d[:, 0] * d
        v_prev = v
    return estimates


@pytest.mark.parametrize("kind", ["kalman", "luenberger"])
def test_disturbance_estimate_converges_on_the_linear_model(kind):
    s = SYSTEMS["z"]
    est = SubsystemEstimator(s, s.B, kind=kind, observer_poles=(0.0, 0.05, 0.1))
    estimates = _run_linear(est, "z", -0.1, 40)
    assert estimates[-1].disturbance == pytest.approx(-0.1, abs=1e-6)


def test_observer_poles_are_the_reports():
    s = SYSTEMS["z"]
    est = SubsystemEstimator(s, s.B, kind="luenberger", observer_poles=(0.0, 0.05, 0.1))
    eig = np.sort(np.linalg.eigvals(est.A_aug + est.L @ est.C_aug).real)
    np.testing.assert_allclose(eig, [0.0, 0.05, 0.1], atol=1e-8)


def test_kalman_gain_matches_the_steady_state_riccati_solution():
    """After many steps the filterpy gain equals the DARE (filter form) gain."""
    import scipy.linalg

    s = SYSTEMS["z"]
    est = SubsystemEstimator(
        s, s.B, kind="kalman", process_noise_state=1e-6, process_noise_disturbance=1e-4, measurement_noise=1e-6
    )
    _run_linear(est, "z", -0.1, 300)
    A, C = est.A_aug, est.C_aug
    P_prior = scipy.linalg.solve_discrete_are(A.T, C.T, est._q, est._r)
    K = P_prior @ C.T @ np.linalg.inv(C @ P_prior @ C.T + est._r)
    np.testing.assert_allclose(est._kf.K, K, rtol=1e-5, atol=1e-9)


def _full_updates(est: SubsystemEstimator) -> list[int]:
    """Count the estimator's full filterpy updates (covariance and gain recomputed), by step."""
    calls: list[int] = []
    kf = est._kf
    full = kf.update

    def counted(*args, **kwargs):
        calls.append(1)
        return full(*args, **kwargs)

    kf.update = counted
    return calls


def test_a_converged_kalman_filter_holds_its_gain_and_estimates_as_the_full_recursion(monkeypatch):
    """Once its gain stopped moving the filter updates x alone; the estimates stay the full
    recursion's (its peer, never held) and the covariance is the DARE's posterior."""
    import scipy.linalg

    import autopilot.control.estimator as estimator_module

    s = SYSTEMS["z"]

    def make():
        return SubsystemEstimator(s, s.B, kind="kalman", process_noise_state=1e-6, measurement_noise=1e-6)

    held = make()
    held_calls = _full_updates(held)
    held_run = _run_linear(held, "z", -0.1, 120, rng=np.random.default_rng(3), sigma=1e-3)
    monkeypatch.setattr(estimator_module, "CONVERGED_GAIN_CHANGE", -1.0)  # never converged
    full = make()
    full_calls = _full_updates(full)
    full_run = _run_linear(full, "z", -0.1, 120, rng=np.random.default_rng(3), sigma=1e-3)

    assert len(full_calls) == 119  # every update after the first measurement
    assert 10 <= len(held_calls) <= 30  # converged in the first few seconds, then held
    for a, b in zip(held_run, full_run, strict=True):
        np.testing.assert_allclose(a.state, b.state, rtol=0, atol=1e-12)
        assert a.disturbance == pytest.approx(b.disturbance, abs=1e-12)
        np.testing.assert_allclose(a.state_std, b.state_std, rtol=1e-9)
    A, C, R = held.A_aug, held.C_aug, held._r
    prior = scipy.linalg.solve_discrete_are(A.T, C.T, held._q, R)
    posterior = prior - prior @ C.T @ np.linalg.inv(C @ prior @ C.T + R) @ C @ prior
    np.testing.assert_allclose(held._kf.P, posterior, rtol=1e-6, atol=1e-15)


def test_a_sample_at_another_interval_takes_the_filter_off_its_held_gain():
    """A measurement between control instants (another model, another covariance) is a full
    update, and the gain is held again only once it has converged anew."""
    s = SYSTEMS["z"]
    est = SubsystemEstimator(s, s.B, kind="kalman", process_noise_state=1e-6, measurement_noise=1e-6)
    _run_linear(est, "z", -0.1, 60)
    calls = _full_updates(est)
    est.update(np.zeros(2), 0.0)
    assert calls == []  # converged: held
    est.update(np.zeros(2), 0.0, interval_s=0.02)
    assert len(calls) == 1
    for _ in range(3):
        est.update(np.zeros(2), 0.0)
    assert len(calls) == 4  # the gain moved: full updates until it settles again


def test_force_disturbance_column_is_the_velocity_zoh():
    s = SYSTEMS["x"]
    B_d = disturbance_input_matrix(VehicleParams(), s, "force")
    # A constant acceleration d on v_x over Ts: v += d Ts, x += d Ts^2 / 2; no effect on the attitude.
    np.testing.assert_allclose(B_d[:, 0], [0.0, 0.0, 0.2, 0.02], atol=1e-12)


def test_undetectable_configuration_is_refused():
    s = SYSTEMS["z"]
    # Measuring only v_z: the position (an integrator) is not observable.
    with pytest.raises(ValueError, match="not detectable"):
        SubsystemEstimator(s, s.B, measured=(0,))
    A_aug, _B, C_aug = augmented_model(s, s.B, (0, 1))
    check_detectable(A_aug, C_aug, "z")  # the full measurement passes


def test_undetectable_configuration_stops_the_controller_at_start():
    config = load_config(None).replace("estimator", unmeasured=("z",))
    with pytest.raises(ValueError, match="subsystem z measuring v_z"):
        make_offset_free(config)
    make_lmpc(config)  # lmpc has no estimator to refuse


def test_measured_indices_leave_out_named_states():
    assert measured_indices(SYSTEMS["x"], ("v_x",)) == (0, 1, 3)


@pytest.mark.slow
def test_noisy_hover_estimate_is_unbiased():
    """With measurement noise the closed loop stays near hover and the mean of d_hat - d is
    within 3 standard errors of 0 (batch means, since successive estimates are correlated)."""
    config = (
        load_config(None)
        .replace("disturbance", rotor_bias=-0.1)
        .replace("noise", seed=7, position_m=0.01, velocity_m_s=0.01, angle_rad=0.001, rate_rad_s=0.001)
        .replace("estimator", measurement_noise=1e-4)
    )
    record = run_closed_loop(config, "hover", "offset-free", duration_s=400.0)
    settled = record.t_s >= 10.0
    error = record.disturbance_estimate[settled, 2] + 0.1
    batches = error[: len(error) // 40 * 40].reshape(40, -1).mean(axis=1)
    standard_error = batches.std(ddof=1) / np.sqrt(len(batches))
    assert abs(batches.mean()) < 3 * standard_error
    # Documented bound: with 1 cm position noise, |z| stays under 5 cm.
    assert np.max(np.abs(record.state[settled, I_Z])) < 0.05
