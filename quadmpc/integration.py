"""The project's one Runge-Kutta 4, for x_dot = f(x, u) with the input held over the step.

`rk4_step` is the only place the method is written (and `rk4_steps_gradient` its adjoint, the
stages backwards). The simulator (sitl/integrators.py) applies
it to quadmpc.vehicle.dynamics on one state; the NMPC (autopilot/control/nmpc.py) to
quadmpc.vehicle.batched_derivative on a batch of states, and, through `rk4_steps_with_jacobians`,
to the model together with its variational equations, which gives the exact Jacobians of the
discrete map (RK4 commutes with differentiation: the tangent integrated by the same RK4 is the
derivative of the RK4 step). sitl's fused scalar RK4 is this same step written out on floats.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import Any, Protocol, TypeVar

import numpy as np

from quadmpc.vehicle import FloatArray


class _Vector(Protocol):
    """What rk4_step needs of a state: a sum and a product with a float (numpy arrays, _Tangent)."""

    def __add__(self, other: Any, /) -> Any: ...
    def __rmul__(self, scalar: float, /) -> Any: ...


State = TypeVar("State", bound=_Vector)

Derivative = Callable[[FloatArray, FloatArray], FloatArray]
"""f(x, u) -> x_dot, on one state (n,) or a batch (..., n)."""
DerivativeAndJacobians = Callable[[FloatArray, FloatArray], tuple[FloatArray, FloatArray, FloatArray]]
"""(x, u) -> (f (..., n), df/dx (..., n, n), df/du (..., n, m))."""


def rk4_step(f: Callable[[State, FloatArray], State], x: State, u: FloatArray, dt_s: float) -> State:
    """One classical Runge-Kutta 4 step of length dt_s with u held: the project's only RK4."""
    k1 = f(x, u)
    k2 = f(x + 0.5 * dt_s * k1, u)
    k3 = f(x + 0.5 * dt_s * k2, u)
    k4 = f(x + dt_s * k3, u)
    return x + (dt_s / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)


def steps_for_rate(duration_s: float, rate_hz: float) -> int:
    """The number of equal steps over duration_s that is at least rate_hz (and at least one)."""
    return max(1, math.ceil(duration_s * rate_hz - 1e-9))


def rk4_steps(
    f: Callable[[State, FloatArray], State], x: State, u: FloatArray, duration_s: float, n_steps: int
) -> State:
    """n_steps rk4_steps of duration_s / n_steps with u held."""
    dt = duration_s / n_steps
    for _ in range(n_steps):
        x = rk4_step(f, x, u, dt)
    return x


class _Tangent:
    """A state with its sensitivities, (x, d x / d(x0, u)): the vector rk4_step integrates for the
    variational equations. Only the linear operations rk4_step uses; each on both parts."""

    __slots__ = ("sensitivity", "x")

    def __init__(self, x: FloatArray, sensitivity: FloatArray) -> None:
        self.x, self.sensitivity = x, sensitivity

    def __add__(self, other: _Tangent) -> _Tangent:
        return _Tangent(self.x + other.x, self.sensitivity + other.sensitivity)

    def __rmul__(self, scalar: float) -> _Tangent:
        return _Tangent(scalar * self.x, scalar * self.sensitivity)


def rk4_steps_with_jacobians(
    f_and_jacobians: DerivativeAndJacobians, x: FloatArray, u: FloatArray, duration_s: float, n_steps: int
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """rk4_steps and its exact Jacobians: (x_end (..., n), dx_end/dx (..., n, n), dx_end/du (..., n, m)).

    rk4_steps of the state with its sensitivities S = d x / d(x0, u) (..., n, n + m) under the
    variational equations dS/dt = A S + [0 | B] (A, B the Jacobians at the stage point): each
    stage's tangent goes through the stage point, so this is the chain rule through the four
    stages (not a finite difference), equal to it to rounding.
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    n = x.shape[-1]
    seed = np.zeros((*x.shape, n + u.shape[-1]))
    seed[..., :n] = np.eye(n)

    def variational(z: _Tangent, v: FloatArray) -> _Tangent:
        f, a, b = f_and_jacobians(z.x, v)
        tangent = a @ z.sensitivity
        tangent[..., n:] += b
        return _Tangent(f, tangent)

    end = rk4_steps(variational, _Tangent(x, seed), u, duration_s, n_steps)
    return end.x, end.sensitivity[..., :n].copy(), end.sensitivity[..., n:].copy()


def rk4_steps_gradient(
    f_and_jacobians: DerivativeAndJacobians,
    x: FloatArray,
    u: FloatArray,
    duration_s: float,
    n_steps: int,
    weights: FloatArray,
) -> tuple[FloatArray, FloatArray]:
    """The gradient of weights . x_end over (x0, u) for rk4_steps: (d/dx0 (..., n), d/du (..., m)).

    Reverse mode through rk4_step's four stages (its adjoint: the stages written backwards, each
    stage's Jacobians at its own point, as rk4_steps_with_jacobians' tangent takes them): equal to
    weights' [dx_end/dx0, dx_end/du] to rounding, without carrying the (n, n + m) sensitivities
    through the stages, for when only a weighted sum of the end state is wanted (the NMPC's
    Lagrangian, weighted by its multipliers, at many points).
    """
    x = np.asarray(x, dtype=float)
    u = np.asarray(u, dtype=float)
    dt = duration_s / n_steps
    tape = []
    for _ in range(n_steps):
        k1, a1, b1 = f_and_jacobians(x, u)
        k2, a2, b2 = f_and_jacobians(x + 0.5 * dt * k1, u)
        k3, a3, b3 = f_and_jacobians(x + 0.5 * dt * k2, u)
        k4, a4, b4 = f_and_jacobians(x + dt * k3, u)
        tape.append(((a1, b1), (a2, b2), (a3, b3), (a4, b4)))
        x = x + (dt / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)

    def transposed(jacobian: FloatArray, v: FloatArray) -> FloatArray:
        return np.einsum("...ij,...i->...j", jacobian, v)

    x_bar = np.array(weights, dtype=float)
    u_bar = np.zeros(u.shape)
    for stages in reversed(tape):
        # x_end = x + dt/6 (k1 + 2 k2 + 2 k3 + k4); k_i = f(z_i) with z_1 = x, z_2 = x + dt/2 k_1,
        # z_3 = x + dt/2 k_2, z_4 = x + dt k_3: the weights of the k_i, then each stage backwards.
        k_bar = [dt / 6.0 * x_bar, dt / 3.0 * x_bar, dt / 3.0 * x_bar, dt / 6.0 * x_bar]
        into_previous = (0.5 * dt, 0.5 * dt, dt)  # z_{i+1} = x + c_i k_i
        total = x_bar.copy()
        for i in (3, 2, 1, 0):
            a, b = stages[i]
            z_bar = transposed(a, k_bar[i])
            u_bar += transposed(b, k_bar[i])
            total += z_bar
            if i:
                k_bar[i - 1] = k_bar[i - 1] + into_previous[i - 1] * z_bar
        x_bar = total
    return x_bar, u_bar
