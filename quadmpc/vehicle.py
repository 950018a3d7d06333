"""The course quadcopter: parameters, rotor mixing, 12-state dynamics and their Jacobians.

State (course frame: world ENU, z up; body FLU; SI units), in this order::

    x = [omega_x, omega_y, omega_z,   # body rates (rad/s)
         alpha, beta, gamma,          # roll, pitch, yaw (rad); theta_dot = omega
         v_x, v_y, v_z,               # world velocity (m/s)
         p_x, p_y, p_z]               # world position (m)

Input: the four rotor thrust commands u_i, each clipped to [u_min, u_max] before use.
The attitude is R = Rx(alpha) Ry(beta) Rz(gamma) (body to world), so the thrust direction
R e_z = [sin(beta), -sin(alpha) cos(beta), cos(alpha) cos(beta)] does not depend on yaw.

The equations are written once, in `rate_and_velocity_derivatives`, whose arithmetic works on
Python floats (the simulator's scalar hot path: `dynamics`, sitl's fused RK4, the hover trim) and
on numpy arrays of one shape (`batched_derivative`, `batched_dynamics`: the NMPC's prediction model
at a batch of points, shape (..., 12) and (..., 4)). Their analytic Jacobians are written once too,
in `_batched_jacobians`; `jacobians` is that applied to one row.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from functools import lru_cache
from typing import Any, Final, overload

import numpy as np
from numpy.typing import NDArray

FloatArray = NDArray[np.float64]

N_STATES: Final = 12
N_ROTORS: Final = 4

# Index slices into the 12-state vector.
OMEGA: Final = slice(0, 3)
THETA: Final = slice(3, 6)
VEL: Final = slice(6, 9)
POS: Final = slice(9, 12)
I_ALPHA, I_BETA, I_GAMMA = 3, 4, 5
I_VX, I_VY, I_VZ = 6, 7, 8
I_X, I_Y, I_Z = 9, 10, 11


@dataclass(frozen=True)
class VehicleParams:
    """The course vehicle (course-model.md). Every field may be overridden from TOML `[vehicle]`."""

    mass_kg: float = 8.0
    """Mass m."""
    gravity_m_s2: float = 9.81
    """Gravity g, along -z of the world frame."""
    inertia_kg_m2: tuple[float, float, float] = (10.0, 10.0, 15.0)
    """Principal moments of inertia (the inertia matrix is diagonal in the body frame)."""
    thrust_gain: float = 28.0
    """k_F: body thrust per unit rotor command."""
    arm_length_m: float = 0.2
    """L: distance from the centre of mass to each rotor."""
    moment_gain: float = 11.0
    """k_M: yaw moment per unit rotor command (signs alternate between rotor pairs)."""
    rotor_min: float = 0.0
    """Lower bound of each rotor command."""
    rotor_max: float = 1.5
    """Upper bound of each rotor command."""

    def validate(self) -> None:
        """Raise ValueError naming the first field that is out of range.

        The ranges span every multirotor worth simulating and keep the model's numbers finite:
        mass_kg [0.01, 1000] (10 g to a tonne), gravity_m_s2 [0.1, 100] (the Moon's 1.6 and
        Jupiter's 24.8 inside), each of inertia_kg_m2 [1e-6, 1e4], thrust_gain and moment_gain
        [1e-3, 1e4], arm_length_m [1e-3, 10]; 0 <= rotor_min < rotor_max <= 1e3. Across fields:
        hover, m g / (4 k_F) on every rotor, must lie in [rotor_min, rotor_max], or the vehicle
        has no hover trim (every controller is built around it).
        """
        ranges = {
            "mass_kg": (0.01, 1000.0),
            "gravity_m_s2": (0.1, 100.0),
            "inertia_kg_m2": (1e-6, 1e4),
            "thrust_gain": (1e-3, 1e4),
            "arm_length_m": (1e-3, 10.0),
            "moment_gain": (1e-3, 1e4),
        }
        for name, (lo, hi) in ranges.items():
            value = getattr(self, name)
            for v in value if isinstance(value, tuple) else (value,):
                if not (np.isfinite(v) and lo <= v <= hi):
                    raise ValueError(f"{name}: must be in [{lo:g}, {hi:g}], got {value!r}")
        if len(self.inertia_kg_m2) != 3:
            raise ValueError(f"inertia_kg_m2: must be three positive numbers, got {self.inertia_kg_m2!r}")
        if (
            not (np.isfinite(self.rotor_min) and np.isfinite(self.rotor_max))
            or self.rotor_min < 0
            or self.rotor_max <= self.rotor_min
            or self.rotor_max > 1e3
        ):
            raise ValueError(
                f"rotor_max: must exceed rotor_min >= 0 and be <= 1000, got [{self.rotor_min}, {self.rotor_max}]"
            )
        hover = self.mass_kg * self.gravity_m_s2 / (4 * self.thrust_gain)
        if not self.rotor_min <= hover <= self.rotor_max:
            side = "rotor_max" if hover > self.rotor_max else "rotor_min"
            raise ValueError(
                f"{side}: hover needs mass_kg * gravity_m_s2 / (4 thrust_gain) = {hover:.6g} on every rotor, "
                f"outside [rotor_min, rotor_max] = [{self.rotor_min}, {self.rotor_max}]"
            )

    @property
    def inertia(self) -> FloatArray:
        return np.diag(np.asarray(self.inertia_kg_m2, dtype=float))

    @property
    def mixing(self) -> FloatArray:
        """K: v = [F, M_alpha, M_beta, M_gamma] = K u (course-model.md, yaw row alternating)."""
        kf, kfl, km = self.thrust_gain, self.thrust_gain * self.arm_length_m, self.moment_gain
        return np.array(
            [
                [kf, kf, kf, kf],
                [0.0, kfl, 0.0, -kfl],
                [-kfl, 0.0, kfl, 0.0],
                [km, -km, km, -km],
            ]
        )


@dataclass(frozen=True)
class ExternalLoads:
    """What the plant adds on top of the nominal model (the controllers do not know these)."""

    rotor_bias: float = 0.0
    """Added to every rotor command before clipping (the course's bias, e.g. -0.1)."""
    mass_change_kg: float = 0.0
    """The plant's mass is mass_kg + mass_change_kg (a payload)."""
    force_world_n: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """A constant external force in the world frame (wind), in newtons."""
    moment_body_nm: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """A constant external body moment (an offset centre of gravity), in newton metres."""


NO_LOADS: Final = ExternalLoads()


def thrust_direction(alpha: float, beta: float) -> FloatArray:
    """R e_z for R = Rx(alpha) Ry(beta) Rz(gamma): the body z axis in world coordinates."""
    sa, ca, sb, cb = np.sin(alpha), np.cos(alpha), np.sin(beta), np.cos(beta)
    return np.array([sb, -sa * cb, ca * cb])


def clip_rotors(params: VehicleParams, u: FloatArray) -> FloatArray:
    """The model's input saturation."""
    return np.clip(u, params.rotor_min, params.rotor_max)


Wrench = tuple[float, float, float, float]
"""(F, M_alpha, M_beta, M_gamma) in newtons and newton metres."""


@lru_cache(maxsize=64)
def _model_constants(params: VehicleParams) -> tuple[tuple[float, ...], tuple[float, float, float]]:
    """The mixing matrix (row-major) and the inertia, as Python floats for the scalar hot path."""
    ix, iy, iz = (float(i) for i in params.inertia_kg_m2)
    return tuple(float(k) for k in params.mixing.ravel()), (ix, iy, iz)


def rotor_wrench(params: VehicleParams, u: FloatArray, loads: ExternalLoads = NO_LOADS) -> Wrench:
    """(F, M_alpha, M_beta, M_gamma) of rotor commands u: bias added, clipped, mixed (K u), plus
    the external body moment. Constant over a control period, so integrators form it once."""
    mixing, _inertia = _model_constants(params)
    lo, hi, bias = params.rotor_min, params.rotor_max, loads.rotor_bias
    u_list = u.tolist() if isinstance(u, np.ndarray) else [float(v) for v in u]
    u1, u2, u3, u4 = [min(max(v + bias, lo), hi) for v in u_list]
    return (
        mixing[0] * u1 + mixing[1] * u2 + mixing[2] * u3 + mixing[3] * u4,
        mixing[4] * u1 + mixing[5] * u2 + mixing[6] * u3 + mixing[7] * u4 + loads.moment_body_nm[0],
        mixing[8] * u1 + mixing[9] * u2 + mixing[10] * u3 + mixing[11] * u4 + loads.moment_body_nm[1],
        mixing[12] * u1 + mixing[13] * u2 + mixing[14] * u3 + mixing[15] * u4 + loads.moment_body_nm[2],
    )


RigidBody = tuple[float, float, float, float, float, float, float, float]
"""(I_x, I_y, I_z, mass, g, F_x, F_y, F_z) of the plant, as floats for the scalar hot path."""


def rigid_body(params: VehicleParams, loads: ExternalLoads = NO_LOADS) -> RigidBody:
    """The constants rate_and_velocity_derivatives needs, formed once per interval by integrators."""
    _mixing, (ix, iy, iz) = _model_constants(params)
    fx, fy, fz = loads.force_world_n
    return (ix, iy, iz, params.mass_kg + loads.mass_change_kg, params.gravity_m_s2, float(fx), float(fy), float(fz))


Derivatives = tuple[float, float, float, float, float, float]
"""(omega_dot_x, omega_dot_y, omega_dot_z, v_dot_x, v_dot_y, v_dot_z)."""
ArrayDerivatives = tuple[FloatArray, FloatArray, FloatArray, FloatArray, FloatArray, FloatArray]
ArrayFunction = Callable[[FloatArray], FloatArray]


@overload
def rate_and_velocity_derivatives(
    body: RigidBody, wrench: Wrench, wx: float, wy: float, wz: float, alpha: float, beta: float
) -> Derivatives: ...


@overload
def rate_and_velocity_derivatives(
    body: RigidBody,
    wrench: tuple[FloatArray, FloatArray, FloatArray, FloatArray],
    wx: FloatArray,
    wy: FloatArray,
    wz: FloatArray,
    alpha: FloatArray,
    beta: FloatArray,
    sin: ArrayFunction,
    cos: ArrayFunction,
) -> ArrayDerivatives: ...


def rate_and_velocity_derivatives(
    body: RigidBody,
    wrench: Any,
    wx: Any,
    wy: Any,
    wz: Any,
    alpha: Any,
    beta: Any,
    sin: Callable[[Any], Any] = math.sin,
    cos: Callable[[Any], Any] = math.cos,
) -> Any:
    """(omega_dot, v_dot) of the course model: the only place its equations are written.

    omega_dot = I^-1 (M - omega x I omega) with I diagonal; v_dot = (F R e_z + F_ext) / m - g e_z.
    (theta_dot = omega and p_dot = v complete f.) The arithmetic is the same on Python floats
    (the default math.sin and math.cos: the simulator evaluates this 20 times per state period,
    and numpy's per-call cost on 3-vectors is ten times the arithmetic) and on numpy arrays of one
    shape with np.sin and np.cos (batched_derivative and batched_dynamics, for the NMPC).
    """
    ix, iy, iz, mass, g, fx, fy, fz = body
    thrust, mx, my, mz = wrench
    sa, ca, sb, cb = sin(alpha), cos(alpha), sin(beta), cos(beta)
    return (
        (mx - (iz - iy) * wy * wz) / ix,
        (my - (ix - iz) * wz * wx) / iy,
        (mz - (iy - ix) * wx * wy) / iz,
        (thrust * sb + fx) / mass,
        (-thrust * sa * cb + fy) / mass,
        (thrust * ca * cb + fz) / mass - g,
    )


def dynamics(params: VehicleParams, x: FloatArray, u: FloatArray, loads: ExternalLoads = NO_LOADS) -> FloatArray:
    """x_dot = f(x, u) of the course model; u is clipped (after adding the bias) inside."""
    wx, wy, wz, alpha, beta, _gamma, vx, vy, vz = (x.tolist() if isinstance(x, np.ndarray) else list(x))[:9]
    d = rate_and_velocity_derivatives(
        rigid_body(params, loads), rotor_wrench(params, u, loads), wx, wy, wz, alpha, beta
    )
    return np.array([d[0], d[1], d[2], wx, wy, wz, d[3], d[4], d[5], vx, vy, vz])


@lru_cache(maxsize=64)
def _array_constants(params: VehicleParams) -> tuple[FloatArray, FloatArray]:
    """K and the rate rows of df/du, K[1:] / I (both read-only), for the batched form."""
    mixing = params.mixing
    rate_rows = mixing[1:] / np.asarray(params.inertia_kg_m2, dtype=float)[:, None]
    mixing.setflags(write=False)
    rate_rows.setflags(write=False)
    return mixing, rate_rows


def batched_wrench(params: VehicleParams, u: FloatArray, loads: ExternalLoads = NO_LOADS) -> FloatArray:
    """(F, M_alpha, M_beta, M_gamma) = K (u + bias) + M_ext at a batch of rotor commands u (..., 4).

    Unlike rotor_wrench, the commands are not clipped: the NMPC keeps its own inside the bounds,
    and a rotor on a bound keeps its (one-sided, inward) sensitivity in batched_dynamics.
    """
    u = np.asarray(u, dtype=float)
    if loads.rotor_bias:
        u = u + loads.rotor_bias
    wrench = u @ _array_constants(params)[0].T
    if any(loads.moment_body_nm):
        wrench = wrench + np.array([0.0, *loads.moment_body_nm])
    return wrench


def _batched_derivative(params: VehicleParams, x: FloatArray, wrench: FloatArray, loads: ExternalLoads) -> FloatArray:
    """f at a batch of states x (..., 12) under wrenches (..., 4): rate_and_velocity_derivatives on arrays."""
    d = rate_and_velocity_derivatives(
        rigid_body(params, loads),
        (wrench[..., 0], wrench[..., 1], wrench[..., 2], wrench[..., 3]),
        x[..., 0],
        x[..., 1],
        x[..., 2],
        x[..., I_ALPHA],
        x[..., I_BETA],
        np.sin,
        np.cos,
    )
    f = np.empty(x.shape)
    f[..., 0], f[..., 1], f[..., 2] = d[0], d[1], d[2]
    f[..., THETA] = x[..., OMEGA]
    f[..., 6], f[..., 7], f[..., 8] = d[3], d[4], d[5]
    f[..., POS] = x[..., VEL]
    return f


def batched_derivative(
    params: VehicleParams, x: FloatArray, u: FloatArray, loads: ExternalLoads = NO_LOADS
) -> FloatArray:
    """f(x, u) at a batch of points: x (..., 12), u (..., 4) rotor commands, not clipped -> (..., 12).

    The equations of rate_and_velocity_derivatives on arrays; equal to dynamics point by point
    for commands (plus bias) inside the bounds.
    """
    x = np.asarray(x, dtype=float)
    return _batched_derivative(params, x, batched_wrench(params, u, loads), loads)


def _batched_jacobians(
    params: VehicleParams, x: FloatArray, thrust: FloatArray, loads: ExternalLoads
) -> tuple[FloatArray, FloatArray]:
    """The analytic df/dx (..., 12, 12) and df/du (..., 12, 4) at states x (..., 12) and collective
    thrusts F (...): the derivatives of rate_and_velocity_derivatives (and of theta_dot = omega,
    p_dot = v), the only place they are written; df/du is df/d(F, M) times the mixing K."""
    _mixing, (ix, iy, iz) = _model_constants(params)
    mixing, rate_rows = _array_constants(params)
    mass = params.mass_kg + loads.mass_change_kg
    wx, wy, wz = x[..., 0], x[..., 1], x[..., 2]
    sa, ca = np.sin(x[..., I_ALPHA]), np.cos(x[..., I_ALPHA])
    sb, cb = np.sin(x[..., I_BETA]), np.cos(x[..., I_BETA])
    batch = x.shape[:-1]

    dfdx = np.zeros((*batch, N_STATES, N_STATES))
    # d/d omega of -I^-1 (omega x I omega), written out for a diagonal inertia.
    dfdx[..., 0, 1] = -(iz - iy) * wz / ix
    dfdx[..., 0, 2] = -(iz - iy) * wy / ix
    dfdx[..., 1, 0] = -(ix - iz) * wz / iy
    dfdx[..., 1, 2] = -(ix - iz) * wx / iy
    dfdx[..., 2, 0] = -(iy - ix) * wy / iz
    dfdx[..., 2, 1] = -(iy - ix) * wx / iz
    dfdx[..., 3, 0] = dfdx[..., 4, 1] = dfdx[..., 5, 2] = 1.0  # theta_dot = omega
    # d/d(alpha, beta) of F R e_z / m.
    scale = thrust / mass
    dfdx[..., 7, I_ALPHA] = -scale * ca * cb
    dfdx[..., 8, I_ALPHA] = -scale * sa * cb
    dfdx[..., 6, I_BETA] = scale * cb
    dfdx[..., 7, I_BETA] = scale * sa * sb
    dfdx[..., 8, I_BETA] = -scale * ca * sb
    dfdx[..., 9, 6] = dfdx[..., 10, 7] = dfdx[..., 11, 8] = 1.0  # p_dot = v

    dfdu = np.zeros((*batch, N_STATES, N_ROTORS))
    dfdu[..., OMEGA, :] = rate_rows
    direction = np.stack([sb, -sa * cb, ca * cb], axis=-1)  # R e_z, (..., 3)
    dfdu[..., VEL, :] = direction[..., :, None] * mixing[0] / mass
    return dfdx, dfdu


def batched_dynamics(
    params: VehicleParams, x: FloatArray, u: FloatArray, loads: ExternalLoads = NO_LOADS
) -> tuple[FloatArray, FloatArray, FloatArray]:
    """f(x, u), df/dx and df/du at a batch of points: x (..., 12), u (..., 4) rotor commands.

    Returns f (..., 12), df/dx (..., 12, 12), df/du (..., 12, 4). The commands are not clipped
    (the NMPC's QP keeps them inside the bounds): equal to dynamics and jacobians for commands
    strictly inside the bounds; unlike jacobians, a command on a bound keeps its (one-sided,
    inward) sensitivity, so a rotor that the QP put at 0 is not seen as useless.
    """
    x = np.asarray(x, dtype=float)
    wrench = batched_wrench(params, u, loads)
    f = _batched_derivative(params, x, wrench, loads)
    dfdx, dfdu = _batched_jacobians(params, x, wrench[..., 0], loads)
    return f, dfdx, dfdu


def jacobians(
    params: VehicleParams, x: FloatArray, u: FloatArray, loads: ExternalLoads = NO_LOADS
) -> tuple[FloatArray, FloatArray]:
    """Analytic (df/dx, df/du) of dynamics at (x, u): the batched Jacobians applied to one row,
    at the wrench dynamics applies (bias added, clipped). A clipped rotor has zero input sensitivity."""
    u_raw = np.asarray(u, dtype=float) + loads.rotor_bias
    active = ((u_raw > params.rotor_min) & (u_raw < params.rotor_max)).astype(float)
    thrust = rotor_wrench(params, np.asarray(u, dtype=float), loads)[0]
    dfdx, dfdu = _batched_jacobians(params, np.asarray(x, dtype=float)[None], np.array([thrust]), loads)
    return dfdx[0], dfdu[0] * active[None, :]


def hover_trim(params: VehicleParams) -> FloatArray:
    """The rotor commands that hold x = 0 still, found by solving f(0, u) = 0.

    Solved rather than typed in so that a changed mass, gain or arm moves it. For the course
    vehicle it is m g / (4 k_F) = 0.70071 on every rotor.
    """
    guess = np.full(N_ROTORS, 0.5 * (params.rotor_min + params.rotor_max))
    body = rigid_body(params)

    def residual(u: FloatArray) -> FloatArray:
        # f(0, u) through the model's own equations, unclipped so that the root is not hidden by
        # the saturation's flat region; the other components of f vanish at x = 0 by themselves.
        thrust, mx, my, mz = (params.mixing @ u).tolist()
        d = rate_and_velocity_derivatives(body, (thrust, mx, my, mz), 0.0, 0.0, 0.0, 0.0, 0.0)
        return np.array([d[0], d[1], d[2], d[5]])

    import scipy.optimize  # here: 0.8 s of import that the processes not linearising (sitl, ground station) skip

    solution = scipy.optimize.root(residual, guess, tol=1e-14)
    if not solution.success:
        raise ValueError(f"no hover trim for these vehicle parameters: {solution.message}")
    u_s = np.asarray(solution.x, dtype=float)
    if np.any(u_s < params.rotor_min) or np.any(u_s > params.rotor_max):
        raise ValueError(f"hover needs rotor commands {u_s} outside [{params.rotor_min}, {params.rotor_max}]")
    return u_s
