"""`quadmpc autopilot` / `python -m autopilot`: the flight software alone, connecting to a simulator on UDP."""

from __future__ import annotations

import argparse
import sys

from quadmpc.cli import add_flight_options, add_zenoh_options, config_from_args


def add_arguments(parser: argparse.ArgumentParser) -> None:
    # No scenario by default: without --scenario the autopilot waits disarmed for a ground station.
    add_flight_options(parser, scenario_default=None)
    add_zenoh_options(parser)
    parser.add_argument("--sim-host", metavar="ADDR", help="simulator address (default 127.0.0.1)")
    parser.add_argument("--sim-port", type=int, metavar="PORT", help="simulator UDP port (default 4560)")
    parser.add_argument("--no-telemetry", action="store_true", help="do not publish telemetry on Zenoh")
    parser.add_argument("--record", metavar="PATH", help="write every control step (.npz) at exit")


def run(args: argparse.Namespace) -> int:
    from autopilot.service import AutopilotOptions, run_autopilot

    config = config_from_args(args)
    options = AutopilotOptions(
        scenario=args.scenario, target=args.target, lockstep=(args.clock == "lockstep"),
        sim_host=args.sim_host or config.link.sim_host,
        sim_port=config.link.sim_port if args.sim_port is None else args.sim_port,
        record_path=args.record, telemetry=not args.no_telemetry)
    try:
        return run_autopilot(config, options)
    except (OSError, ValueError) as exc:
        print(f"quadmpc autopilot: {exc}", file=sys.stderr)
        return 2
