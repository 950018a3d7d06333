"""The `quadmpc` command: one entry point that launches or runs each part.

Each subcommand lives with the part it runs (`sitl.cli`, `autopilot.cli`, `ground_station.cli`,
`quadmpc.fly`, `quadmpc.simulate`, `bench.runner`); each of those modules offers
`add_arguments(parser)` and `run(args) -> int` and imports its heavy dependencies inside `run`.
"""

from __future__ import annotations

import argparse
import importlib
import sys
from collections.abc import Sequence
from typing import Any

from quadmpc.config import Config, ConfigError, config_from_dict, load_config_table

# subcommand -> (module, help)
SUBCOMMANDS: dict[str, tuple[str, str]] = {
    "fly": ("quadmpc.fly", "start sitl, autopilot and ground station on loopback and fly a scenario"),
    "sitl": ("sitl.cli", "run the simulator alone"),
    "autopilot": ("autopilot.cli", "run the autopilot alone"),
    "ground-station": ("ground_station.cli", "run the ground station (logger) alone"),
    "simulate": ("quadmpc.simulate", "fly a scenario in one process, no network"),
    "report": ("ground_station.report_cli", "metrics of a flight log"),
    "plot": ("ground_station.plot_cli", "figures of a flight log, as PNG"),
    "bench": ("bench.runner", "the benchmark suite"),
}

CONTROLLERS = ("lmpc", "offset-free", "nmpc")
SCENARIO_CHOICES = ("mpc-path", "regulation", "step", "hover", "recover-inverted")


def _parse_target(text: str) -> tuple[float, float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--target: expected X,Y,Z,YAW numbers, got {text!r}") from None
    if len(values) != 4:
        raise argparse.ArgumentTypeError(f"--target: expected four numbers X,Y,Z,YAW, got {text!r}")
    return values  # type: ignore[return-value]


def _parse_home(text: str) -> tuple[float, float, float]:
    try:
        values = tuple(float(v) for v in text.split(","))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--home: expected LAT,LON,ALT_M numbers, got {text!r}") from None
    if len(values) != 3:
        raise argparse.ArgumentTypeError(f"--home: expected three numbers LAT,LON,ALT_M, got {text!r}")
    return values  # type: ignore[return-value]


def add_flight_options(parser: argparse.ArgumentParser, scenario_default: str | None = "mpc-path") -> None:
    """The common options of ARCHITECTURE.md for commands that fly (fly, simulate, sitl, autopilot)."""
    parser.add_argument("--config", metavar="FILE", help="TOML configuration (the course's values by default)")
    parser.add_argument("--controller", choices=CONTROLLERS, help="controller (default offset-free)")
    parser.add_argument("--scenario", choices=SCENARIO_CHOICES, default=scenario_default,
                        help=f"scenario (default {scenario_default})")
    parser.add_argument("--target", type=_parse_target, metavar="X,Y,Z,YAW", help="reference of the step scenario")
    parser.add_argument("--bias", type=float, help="added to all four rotor commands (default -0.1, as the course)")
    parser.add_argument("--duration", type=float, metavar="S", help="flight length in seconds (the scenario's by default)")
    parser.add_argument("--clock", choices=("lockstep", "realtime"), default="lockstep", help="simulated clock (default lockstep with --scenario; sitl and autopilot alone without one: realtime)")
    parser.add_argument("--speed", type=float, default=1.0, metavar="X", help="real-time speed factor")
    parser.add_argument("--vehicle", type=int, metavar="N", help="MAVLink system id and Zenoh vehicle name (default 1)")
    parser.add_argument("--home", type=_parse_home, metavar="LAT,LON,ALT_M", help="home position (46.5191,6.5668,400.0)")
    parser.add_argument("--log", metavar="PATH", help="flight log (SQLite)")
    parser.add_argument("--out", metavar="DIR", help="folder for figures")
    parser.add_argument("--json", action="store_true", help="print the summary as one JSON object, last line")


def add_zenoh_options(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--zenoh-connect", action="append", default=[], metavar="ENDPOINT",
                        help="Zenoh endpoint to connect to (repeatable), e.g. tcp/127.0.0.1:7447")
    parser.add_argument("--zenoh-listen", action="append", default=[], metavar="ENDPOINT",
                        help="Zenoh endpoint to listen on (repeatable)")
    parser.add_argument("--zenoh-mode", choices=("peer", "client"), help="Zenoh session mode (default peer)")


# The default bias of the main job is the course's -0.1 (the report's final linear deliverable).
DEFAULT_BIAS = -0.1


def config_from_args(args: argparse.Namespace) -> Config:
    """The configuration file (or defaults) with the command-line overrides applied, validated as one.

    Command-line values win over the file; the file wins over the defaults. The rotor bias of the
    flying commands defaults to the course's -0.1 unless the file or `--bias` says otherwise.
    """
    table = load_config_table(getattr(args, "config", None))

    def put(section: str, key: str, value: Any) -> None:
        section_table = table.setdefault(section, {})
        if not isinstance(section_table, dict):
            raise ConfigError(f"{section}: must be a table")
        section_table[key] = value

    if getattr(args, "controller", None):
        put("autopilot", "controller", args.controller)
    if hasattr(args, "bias"):
        if args.bias is not None:
            put("disturbance", "rotor_bias", args.bias)
        elif "rotor_bias" not in table.get("disturbance", {}):
            put("disturbance", "rotor_bias", DEFAULT_BIAS)
    if getattr(args, "vehicle", None) is not None:
        put("link", "system_id", args.vehicle)
    if getattr(args, "home", None) is not None:
        put("link", "home", list(args.home))
    if getattr(args, "zenoh_mode", None):
        put("zenoh", "mode", args.zenoh_mode)
    if getattr(args, "zenoh_connect", None):
        put("zenoh", "connect", list(args.zenoh_connect))
    if getattr(args, "zenoh_listen", None):
        put("zenoh", "listen", list(args.zenoh_listen))
    return config_from_dict(table)


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="quadmpc", description="MAVLink SITL stack for MPC of quadcopters")
    sub = parser.add_subparsers(dest="command", metavar="COMMAND")
    for name, (module_name, help_text) in SUBCOMMANDS.items():
        sub_parser = sub.add_parser(name, help=help_text, description=help_text)
        try:
            module = importlib.import_module(module_name)
        except ModuleNotFoundError as exc:
            if exc.name and module_name.startswith(exc.name):
                sub_parser.set_defaults(_missing=module_name)
                continue
            raise
        module.add_arguments(sub_parser)
        sub_parser.set_defaults(_run=module.run)
    return parser


def main(argv: Sequence[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    if args.command is None:
        parser.print_help()
        return 2
    if getattr(args, "_missing", None):
        print(f"quadmpc {args.command}: not built yet ({args._missing} is missing)", file=sys.stderr)
        return 3
    try:
        return int(args._run(args) or 0)
    except ConfigError as exc:
        print(f"quadmpc {args.command}: configuration error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"quadmpc {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
