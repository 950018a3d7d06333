"""The simulated world: vehicle physics, integrators, disturbances, sensor noise, the HIL link."""
