"""The layout rules of ARCHITECTURE.md, checked on the source: who may import whom, no `utils`."""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SERVICES = ("sitl", "autopilot", "ground_station")
# The launchers in quadmpc/ that tie the parts together (like the `quadmpc` command itself).
LAUNCHERS = {"cli.py", "closed_loop.py", "simulate.py", "fly.py"}


def imported_top_levels(path: Path) -> set[str]:
    tree = ast.parse(path.read_text(), filename=str(path))
    names: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            names.update(alias.name.split(".")[0] for alias in node.names)
        elif isinstance(node, ast.ImportFrom) and node.module and node.level == 0:
            names.add(node.module.split(".")[0])
    return names


@pytest.mark.parametrize("service", SERVICES)
def test_services_never_import_each_other(service: str) -> None:
    others = set(SERVICES) - {service}
    for path in (ROOT / service).rglob("*.py"):
        crossing = imported_top_levels(path) & others
        assert not crossing, f"{path.relative_to(ROOT)} imports {crossing}"


def test_shared_package_imports_services_only_in_launchers() -> None:
    for path in (ROOT / "quadmpc").rglob("*.py"):
        if path.name in LAUNCHERS:
            continue
        crossing = imported_top_levels(path) & set(SERVICES)
        assert not crossing, f"{path.relative_to(ROOT)} imports {crossing}"


def test_no_utils_modules() -> None:
    offenders = [p for p in ROOT.rglob("*.py") if p.stem in ("utils", "util", "helpers", "misc")
                 and ".venv" not in p.parts]
    assert not offenders, offenders


def test_every_controller_has_the_same_signature() -> None:
    """rotorpy's rule: one small signature for every controller, pinned by a test."""
    import inspect

    import numpy as np

    from autopilot.controller import ControlStep
    from autopilot.controllers import CONTROLLER_NAMES, make_controller
    from quadmpc.config import load_config
    from quadmpc.scenarios import make_scenario

    config = load_config(None)
    scenario = make_scenario("hover")
    for name in CONTROLLER_NAMES:
        controller = make_controller(name, config)
        params = list(inspect.signature(controller.step).parameters)
        assert params == ["t_s", "measured_state", "reference"], (name, params)
        step = controller.step(0.0, scenario.initial_state, scenario.reference(0.0))
        assert isinstance(step, ControlStep)
        assert step.rotor_command.shape == (4,)
        assert np.all(step.rotor_command >= 0.0) and np.all(step.rotor_command <= 1.5)
        controller.reset()
