"""quadmpc: what the sitl, the autopilot and the ground station share, and the `quadmpc` command."""

__version__ = "0.1.0"
