"""Integrators of x_dot = f(x, u) with the input held constant over the step."""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import scipy.integrate

from quadmpc.vehicle import FloatArray

Dynamics = Callable[[FloatArray, FloatArray], FloatArray]
"""f(x, u) -> x_dot."""


def rk4_step(f: Dynamics, x: FloatArray, u: FloatArray, dt_s: float) -> FloatArray:
    """One classical Runge-Kutta 4 step of length dt_s."""
    k1 = f(x, u)
    k2 = f(x + 0.5 * dt_s * k1, u)
    k3 = f(x + 0.5 * dt_s * k2, u)
    k4 = f(x + dt_s * k3, u)
    return x + (dt_s / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def rk4_interval(f: Dynamics, x: FloatArray, u: FloatArray, duration_s: float, rate_hz: float) -> FloatArray:
    """Integrate over duration_s with fixed RK4 substeps at (at least) rate_hz."""
    n_steps = max(1, int(np.ceil(duration_s * rate_hz - 1e-9)))
    dt = duration_s / n_steps
    for _ in range(n_steps):
        x = rk4_step(f, x, u, dt)
    return x


def rk45_interval(f: Dynamics, x: FloatArray, u: FloatArray, duration_s: float,
                  rtol: float = 1e-3, atol: float = 1e-6) -> FloatArray:
    """Adaptive Dormand-Prince 4(5) over duration_s (the course's ode45, same default tolerances)."""
    solution = scipy.integrate.solve_ivp(lambda _t, s: f(s, u), (0.0, duration_s), x,
                                         method="RK45", rtol=rtol, atol=atol)
    if not solution.success:
        raise FloatingPointError(f"RK45 failed: {solution.message}")
    return solution.y[:, -1]
