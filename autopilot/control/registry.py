"""The one registry of controllers: name -> factory, with the configuration section it reads.

Everything that lists controllers derives from here: the command line's `--controller` help, the
validation of `autopilot.controller`, the `MPC_CONTROLLER` MAVLink parameter, `simulate`, `fly`
and the design figures. Three sources, in this order:

1. the built-ins below (adding one is a new file plus one line in `BUILT_IN`);
2. installed packages' entry points in the group `quadmpc.controllers`
   (`name = "package.module:factory"`);
3. `package.module:factory` given as the controller's name, found on the Python path.

A factory takes the validated `Config` and returns an object that follows `Controller`
(`autopilot.control.protocol`). `build_controller` turns every way a plug-in can be broken (it
does not import, it is not callable, it raises, it returns something that is not a controller, its
trial step raises or returns NaN) into a `ControllerError` that names it, at start; in flight,
`GuardedController` turns a failing step into a hover command with the reason.
"""

from __future__ import annotations

import dataclasses
import importlib
import importlib.metadata
import inspect
import os
import re
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Final

import numpy as np

from autopilot.control.protocol import Controller, ControlStep, hover_step
from quadmpc.config import Config, ConfigError
from quadmpc.scenarios import Reference
from quadmpc.vehicle import I_Z, N_ROTORS, N_STATES, FloatArray, hover_trim

ControllerFactory = Callable[[Config], Controller]
DesignFigures = Callable[[Config, str | Path], list[Path]]

ENTRY_POINT_GROUP: Final = "quadmpc.controllers"
_FACTORY_PATH = re.compile(r"^[A-Za-z_][\w.]*:[A-Za-z_]\w*$")


class ControllerError(ConfigError):
    """A controller cannot be found, built, or fails its trial step; the message names it."""


@dataclass(frozen=True)
class ControllerSpec:
    """One registered controller."""

    name: str
    """What `--controller`, `autopilot.controller` and the flight log call it."""
    factory: str
    """`module:attribute` of its factory, imported only when this controller is built."""
    settings: str
    """The configuration section(s) it reads, for the documentation and error messages."""
    summary: str
    design_figures: str | None = None
    """`module:attribute` of a function (config, out_dir) -> figure paths drawn from the design itself."""
    refuses: tuple[tuple[str, str], ...] = ()
    """(scenario, reason) pairs: scenarios this controller declines to fly, and why."""
    trial_step: bool = False
    """Take one step at hover when built (and reset after), so a broken step fails at start.
    Plug-ins get it; the built-ins are tested, and a trial would perturb their warm starts."""
    source: str = "built-in"


BUILT_IN: Final[tuple[ControllerSpec, ...]] = (
    ControllerSpec(
        "lmpc",
        "autopilot.control.linear_mpc:make_lmpc",
        "mpc",
        "the course's linear MPC: four subsystem QPs, LQR terminal cost, invariant terminal set",
        design_figures="autopilot.control.design_figures:write_design_figures",
    ),
    ControllerSpec(
        "offset-free",
        "autopilot.control.linear_mpc:make_offset_free",
        "mpc, estimator",
        "the linear MPC with a Kalman disturbance estimator: no offset under a constant rotor bias",
        design_figures="autopilot.control.design_figures:write_design_figures",
    ),
    ControllerSpec(
        "nmpc",
        "autopilot.control.nmpc:make_nmpc_controller",
        "nmpc",
        "nonlinear MPC on the full 12-state model (one RTI per step): recovers from upside down",
    ),
    ControllerSpec(
        "pid",
        "autopilot.control.pid:make_pid_controller",
        "controllers.pid",
        "PX4's cascade: position P, velocity PID, attitude P, body-rate PID",
        refuses=(
            (
                "recover-inverted",
                "the cascade's attitude loop is designed about level flight; upside down, at its 0.2 rad/s"
                " rate limit, the half-turn takes about 15 s of full thrust toward the ground (fly nmpc)",
            ),
        ),
    ),
)


def _entry_point_specs() -> list[ControllerSpec]:
    specs = []
    for ep in importlib.metadata.entry_points(group=ENTRY_POINT_GROUP):
        dist = getattr(ep, "dist", None)
        where = f"entry point of {dist.name}" if dist is not None else "entry point"
        specs.append(
            ControllerSpec(
                ep.name, ep.value, f"controllers.{ep.name}", f"plug-in ({ep.value})", trial_step=True, source=where
            )
        )
    return sorted(specs, key=lambda s: s.name)


def registered() -> dict[str, ControllerSpec]:
    """Every controller known by name: the built-ins, then installed plug-ins (a plug-in cannot
    take a built-in's name)."""
    specs = {s.name: s for s in BUILT_IN}
    for spec in _entry_point_specs():
        specs.setdefault(spec.name, spec)
    return specs


def controller_names() -> tuple[str, ...]:
    """The registered names in registry order (the `MPC_CONTROLLER` parameter's index order)."""
    return tuple(registered())


def resolve(name: str) -> ControllerSpec:
    """The spec of a registered name, or of a `package.module:factory` path; ControllerError else."""
    specs = registered()
    if name in specs:
        return specs[name]
    if _FACTORY_PATH.match(name):
        return ControllerSpec(
            name,
            name,
            f"controllers.{name.rsplit(':', 1)[1]}",
            f"plug-in ({name})",
            trial_step=True,
            source="command line",
        )
    raise ControllerError(
        f"autopilot.controller: unknown controller {name!r}; choose one of "
        f"{', '.join(specs)} or give package.module:factory"
    )


def load_attribute(path: str, what: str) -> object:
    """`module:attribute` imported; ControllerError naming `what` when it is not there.

    The current folder is searched last, so `--controller my_controller:make` finds
    my_controller.py where the command runs (the `quadmpc` script's own path does not hold it)."""
    module_name, _, attribute = path.partition(":")
    if os.getcwd() not in sys.path:
        sys.path.append(os.getcwd())
    try:
        module = importlib.import_module(module_name)
    except Exception as exc:  # noqa: BLE001 - any import failure of a plug-in is the user's to read
        raise ControllerError(f"controller {what}: cannot import {module_name!r}: {type(exc).__name__}: {exc}") from exc
    try:
        return getattr(module, attribute)
    except AttributeError:
        raise ControllerError(f"controller {what}: module {module_name!r} has no {attribute!r}") from None


def _check_protocol(name: str, controller: object) -> Controller:
    for method in ("step", "reset"):
        if not callable(getattr(controller, method, None)):
            raise ControllerError(
                f"controller {name}: its factory returned {type(controller).__name__},"
                f" which has no {method}() (see the Controller protocol)"
            )
    try:
        params = list(inspect.signature(controller.step).parameters)  # type: ignore[attr-defined]
    except (TypeError, ValueError):
        params = []
    if len(params) != 3:
        raise ControllerError(
            f"controller {name}: step must take (t_s, measured_state, reference), it takes ({', '.join(params)})"
        )
    return controller  # type: ignore[return-value]


def check_command(step: object, where: str) -> str:
    """Why a step's result cannot be flown ('' when it can)."""
    if not isinstance(step, ControlStep):
        return f"{where} returned {type(step).__name__}, not a ControlStep"
    command = np.asarray(step.rotor_command, dtype=float)
    if command.shape != (N_ROTORS,):
        return f"{where} returned a rotor command of shape {command.shape}, not ({N_ROTORS},)"
    if not np.all(np.isfinite(command)):
        return f"{where} returned a non-finite rotor command {command.tolist()}"
    return ""


def check_available(name: str) -> ControllerSpec:
    """At start, before anything flies: the controller exists and its factory imports."""
    spec = resolve(name)
    if not callable(load_attribute(spec.factory, name)):
        raise ControllerError(f"controller {name}: {spec.factory} is not callable")
    return spec


def check_scenario(name: str, scenario: str) -> None:
    """ControllerError with the controller's own reason when it declines `scenario`."""
    reason = dict(resolve(name).refuses).get(scenario)
    if reason is not None:
        raise ControllerError(f"controller {name} does not fly {scenario}: {reason}")


def build_controller(name: str, config: Config) -> Controller:
    """The controller called `name`, built from `config` and guarded for flight.

    Raises ControllerError (a ConfigError: the commands print it and exit 2) for an unknown name, a
    plug-in that does not import or build, or a plug-in whose trial step at hover fails.
    """
    spec = resolve(name)
    factory = load_attribute(spec.factory, name)
    if not callable(factory):
        raise ControllerError(f"controller {name}: {spec.factory} is not callable")
    try:
        controller = factory(config)
    except ConfigError:
        raise
    except ValueError as exc:
        # The built-ins say what is wrong with the configuration this way (e.g. not detectable).
        raise ControllerError(f"controller {name}: {exc}") from exc
    except Exception as exc:  # noqa: BLE001 - a plug-in's factory may fail any way at all
        raise ControllerError(f"controller {name}: its factory raised {type(exc).__name__}: {exc}") from exc
    controller = _check_protocol(name, controller)
    if spec.trial_step:
        trial_step(name, controller, config)
    return GuardedController(controller, name, hover_command(config))


def hover_command(config: Config) -> FloatArray:
    return np.full(N_ROTORS, hover_trim(config.vehicle))


def trial_step(name: str, controller: Controller, config: Config) -> None:
    """The step every built controller takes before it flies (1 m up, at rest), then its reset:
    ControllerError if it fails. It also moves a step's one-time costs (first calls into its
    solvers' libraries) out of the flight."""
    hover = np.zeros(N_STATES)
    hover[I_Z] = 1.0  # 1 m up, at rest: a state every controller must be able to answer
    reference = Reference(position_m=np.array([0.0, 0.0, 1.0]), yaw_rad=0.0)
    try:
        step = controller.step(0.0, hover, reference)
    except Exception as exc:  # noqa: BLE001
        raise ControllerError(f"controller {name}: its trial step at hover raised {type(exc).__name__}: {exc}") from exc
    problem = check_command(step, "its trial step at hover")
    if problem:
        raise ControllerError(f"controller {name}: {problem}")
    try:
        controller.reset()
    except Exception as exc:  # noqa: BLE001
        raise ControllerError(f"controller {name}: reset() raised {type(exc).__name__}: {exc}") from exc


class GuardedController:
    """A controller whose every step can be flown: an exception, a NaN or a wrong shape becomes the
    hover command (status "hover") with the reason in `ControlStep.fault`; commands are clipped to
    the rotors' range. A healthy step passes through unchanged (the same object)."""

    def __init__(self, inner: Controller, name: str, hover: FloatArray, rotor_max: float = 1.5) -> None:
        self.inner = inner
        self.name = name
        self.hover = np.asarray(hover, dtype=float)
        self.rotor_max = rotor_max
        self.faults = 0

    def step(self, t_s: float, measured_state: FloatArray, reference: Reference) -> ControlStep:
        try:
            step = self.inner.step(t_s, measured_state, reference)
        except Exception as exc:  # noqa: BLE001 - in flight, a controller's failure is a fallback
            return self._fault(f"step raised {type(exc).__name__}: {exc}", measured_state)
        problem = check_command(step, "step")
        if problem:
            return self._fault(problem, measured_state)
        command = step.rotor_command
        if np.any(command < 0.0) or np.any(command > self.rotor_max):
            return dataclasses.replace(step, rotor_command=np.clip(command, 0.0, self.rotor_max))
        return step

    def _fault(self, reason: str, measured_state: FloatArray) -> ControlStep:
        self.faults += 1
        fallback = hover_step(self.hover, np.asarray(measured_state, dtype=float))
        return dataclasses.replace(fallback, fault=f"controller {self.name}: {reason}")

    def reset(self) -> None:
        self.inner.reset()

    def __getattr__(self, attribute: str) -> object:
        # Design figures, benchmarks and tests reach the built-ins' own attributes through the guard.
        return getattr(self.inner, attribute)


def design_figures(name: str) -> DesignFigures | None:
    """The function drawing the named controller's design figures, if it has any."""
    spec = resolve(name)
    if spec.design_figures is None:
        return None
    return load_attribute(spec.design_figures, name)  # type: ignore[return-value]
