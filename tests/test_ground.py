"""The ground plane of ground-station sessions (sitl/ground.py), on the real plant."""

from __future__ import annotations

import numpy as np
import pytest

from quadmpc.config import PlantSettings
from quadmpc.vehicle import I_ALPHA, I_VX, I_VZ, I_Z, N_STATES, VehicleParams, hover_trim
from sitl.ground import ground_contact
from sitl.plant import Plant

DT = 0.02


def settle(plant: Plant, command: np.ndarray, seconds: float) -> list[bool]:
    contacts = []
    for _ in range(int(round(seconds / DT))):
        plant.advance(command, DT)
        plant.state, on_ground = ground_contact(plant.state)
        contacts.append(on_ground)
    return contacts


def make_plant(z0: float = 0.0) -> Plant:
    x0 = np.zeros(N_STATES)
    x0[I_Z] = z0
    return Plant(VehicleParams(), x0, settings=PlantSettings(integrator="rk4"))


def test_resting_vehicle_stays_on_the_ground_with_motors_off_or_below_hover():
    params = VehicleParams()
    for thrust in (0.0, 0.9 * hover_trim(params)):
        plant = make_plant()
        contacts = settle(plant, np.full(4, thrust), 2.0)
        assert all(contacts)
        assert plant.state[I_Z] == 0.0 and plant.state[I_VZ] == 0.0


def test_thrust_above_weight_lifts_off_with_the_free_flight_acceleration():
    params = VehicleParams()
    plant = make_plant()
    u = np.full(4, 1.2 * hover_trim(params))
    accel = plant.acceleration_world(u)[2]
    assert accel > 0
    contacts = settle(plant, u, 1.0)
    assert not contacts[-1]
    # Free flight from rest: z = a t^2 / 2 (the first step leaves the ground at once).
    assert plant.state[I_Z] == pytest.approx(0.5 * accel * 1.0**2, rel=1e-3)


def test_touchdown_stops_the_fall_and_levels_the_vehicle():
    plant = make_plant(z0=2.0)
    plant.state[I_ALPHA] = 0.02
    plant.state[I_VX] = 0.5
    contacts = settle(plant, np.zeros(4), 2.0)
    assert not contacts[0] and contacts[-1]
    np.testing.assert_allclose(plant.state[6:12], [0, 0, 0, plant.state[9], plant.state[10], 0.0])
    assert plant.state[I_ALPHA] == 0.0
    # It fell for sqrt(2 h / g) s before touching down.
    first_contact = contacts.index(True) * DT
    assert first_contact == pytest.approx(np.sqrt(2 * 2.0 / 9.81), abs=2 * DT)


def test_above_the_ground_the_state_is_untouched():
    x = np.arange(12, dtype=float) * 0.1
    x[I_Z] = 0.5
    out = ground_contact(x)
    assert not out.on_ground
    np.testing.assert_array_equal(out.state, x)
    with pytest.raises(ValueError):
        ground_contact(np.zeros(3))
