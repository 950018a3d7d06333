"""Build a controller by name from the configuration: the one place names map to classes."""

from __future__ import annotations

from typing import Final

from autopilot.controller import Controller
from quadmpc.config import Config

CONTROLLER_NAMES: Final = ("lmpc", "offset-free", "nmpc")


def make_controller(name: str, config: Config) -> Controller:
    """The controller called `name` (lmpc, offset-free or nmpc), built from `config`.

    Raises ValueError with a clear message for an unknown name or a configuration the
    controller refuses (for example a non-detectable disturbance model).
    """
    if name in ("lmpc", "offset-free"):
        from autopilot.linear_mpc import make_linear_controller

        return make_linear_controller(config, offset_free=(name == "offset-free"))
    if name == "nmpc":
        from autopilot.nmpc import make_nmpc_controller

        return make_nmpc_controller(config)
    raise ValueError(f"controller: unknown controller {name!r}; choose one of {', '.join(CONTROLLER_NAMES)}")
