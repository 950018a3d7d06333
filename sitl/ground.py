"""The ground plane, for ground-station sessions: a pure contact model applied after each physics step.

The course's world has no ground (its scenarios start in the air and may pass below z = 0);
a ground-station session needs one, so takeoff and landing are physical: the vehicle rests on
the plane z = ground_z until its thrust lifts it, and a touchdown stops it.

The model is the simplest that gives those facts: inelastic, with friction that holds the vehicle
still, and landing legs that keep it level. After an integration step that ends at or below
the plane while moving down (or resting), the state is put on the plane with zero velocity,
zero body rates and zero roll and pitch (yaw kept). A step that ends above the plane is free
flight, untouched.
"""

from __future__ import annotations

from typing import NamedTuple

import numpy as np

from quadmpc.vehicle import I_ALPHA, I_BETA, I_VZ, I_Z, N_STATES, OMEGA, VEL, FloatArray


class GroundContact(NamedTuple):
    state: FloatArray
    """(12,) the state after the ground's reaction (a copy)."""
    on_ground: bool
    """True while the vehicle rests on the ground (the landed state the sitl reports)."""


def ground_contact(state: FloatArray, ground_z_m: float = 0.0) -> GroundContact:
    """The state after contact with the plane z = ground_z_m (course frame, z up, m)."""
    x = np.array(state, dtype=float, copy=True)
    if x.shape != (N_STATES,):
        raise ValueError(f"ground_contact: expected a 12-state, got shape {x.shape}")
    if x[I_Z] > ground_z_m:
        return GroundContact(x, False)
    x[I_Z] = ground_z_m
    if x[I_VZ] > 0.0:
        # Leaving the ground this very step (thrust exceeds weight): keep the upward motion.
        return GroundContact(x, False)
    x[VEL] = 0.0
    x[OMEGA] = 0.0
    x[I_ALPHA] = 0.0
    x[I_BETA] = 0.0
    return GroundContact(x, True)
