"""`quadmpc report LOG [--json]`: the metrics of a flight, from its log alone.

The flight metrics are `quadmpc.metrics.summary` of the log read back as a FlightRecord, so
they are the very numbers `quadmpc fly --json` prints for the same flight (the real-time factor
excepted: from the log it is estimated from the samples' send times). Added from the log:
constraint violations counted per step, solve-time percentiles (the controller step's wall
time and the solver's own account), fallbacks by law, and the telemetry's own health (gaps
by cause, malformed samples, logger runs, services coming and going).

A log of several vehicles (a fleet: `quadmpc fly --vehicles N`) is reported per vehicle and for the
fleet unless `--vehicle` names one: the fleet's worst RMS error, its smallest separation (the
`sitl_world` table: when and between whom), its near misses and collisions (`sitl_event`), the
deadline misses of all, and every service that went down.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from typing import Any

import numpy as np

PERCENTILES = (50, 90, 95, 99)


def add_arguments(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("log", metavar="LOG", help="flight log (SQLite) written by the ground station")
    parser.add_argument(
        "--vehicle", type=int, metavar="N", help="the vehicle to report (default: the one, or every one and the fleet)"
    )
    parser.add_argument(
        "--config", metavar="FILE", help="TOML configuration for the bounds judged (tilt, rotors, inputs)"
    )
    parser.add_argument("--json", action="store_true", help="print one JSON object")


def _percentiles_ms(seconds: np.ndarray) -> dict[str, float]:
    ms = np.asarray(seconds, dtype=float) * 1e3
    ms = ms[np.isfinite(ms)]
    if ms.size == 0:
        return {**{f"p{p}": math.nan for p in PERCENTILES}, "max": math.nan}
    return {**{f"p{p}": float(np.percentile(ms, p)) for p in PERCENTILES}, "max": float(np.max(ms))}


def flight_report(log: str, vehicle: int | None = None, config: Any = None) -> dict[str, Any]:
    """The report of one vehicle's flight in `log`: the summary of `fly --json` plus what the log adds."""
    import sqlite3

    from ground_station.flight_log import connect_read_only, read_flight_record, telemetry_health
    from quadmpc.config import Config
    from quadmpc.metrics import summary
    from quadmpc.vehicle import I_ALPHA, I_BETA

    config = config or Config()
    record = read_flight_record(log, vehicle)
    vehicle_id = vehicle
    if vehicle_id is None:
        from ground_station.flight_log import vehicles_in_log

        conn = connect_read_only(log)
        try:
            vehicle_id = vehicles_in_log(conn)[0]
        finally:
            conn.close()
    out = summary(record, config.mpc.tilt_max_rad)
    out["vehicle"] = vehicle_id

    tilt = np.max(np.abs(record.state[:, [I_ALPHA, I_BETA]]), axis=1)
    rotor = record.rotor_command
    params = config.vehicle
    tol = 1e-9  # a command exactly on its bound is inside it
    boxes = {"x": config.mpc.input_x, "y": config.mpc.input_y, "z": config.mpc.input_z, "yaw": config.mpc.input_yaw}
    inputs = record.subsystem_inputs if record.subsystem_inputs is not None else np.full((record.n_steps, 4), np.nan)
    input_violations = {}
    for j, (axis, (lo, hi)) in enumerate(boxes.items()):
        v = inputs[:, j]
        input_violations[axis] = int(np.sum(np.isfinite(v) & ((v < lo - tol) | (v > hi + tol))))
    out["constraint_violations"] = {
        "tilt_max_rad": config.mpc.tilt_max_rad,
        "tilt_steps": int(np.sum(tilt > config.mpc.tilt_max_rad + tol)),
        "max_tilt_violation_rad": out["max_tilt_violation_rad"],
        "rotor_bounds": [params.rotor_min, params.rotor_max],
        "rotor_steps": int(np.sum(np.any((rotor < params.rotor_min - tol) | (rotor > params.rotor_max + tol), axis=1))),
        "input_box_steps": input_violations,
    }

    conn = connect_read_only(log)
    try:
        (publisher,) = conn.execute(
            "SELECT publisher FROM autopilot_control WHERE vehicle = ? ORDER BY id DESC LIMIT 1", (vehicle_id,)
        ).fetchone()
        solver = [
            r[0]
            for r in conn.execute(
                "SELECT solve_time_s FROM autopilot_control WHERE vehicle = ? AND publisher = ?",
                (vehicle_id, publisher),
            )
        ]
        missed = conn.execute(
            "SELECT COALESCE(SUM(deadline_missed), 0) FROM autopilot_control WHERE vehicle = ? AND publisher = ?",
            (vehicle_id, publisher),
        ).fetchone()[0]
        budget = conn.execute(
            "SELECT budget_overruns, worst_overrun_s, feedback_answers, feedback_mismatches FROM autopilot_status"
            " WHERE vehicle = ? AND publisher = ? ORDER BY id DESC LIMIT 1",
            (vehicle_id, publisher),
        ).fetchone()
    except sqlite3.DatabaseError as exc:
        raise ValueError(f"{log}: {exc}") from None
    finally:
        conn.close()
    out["step_ms"] = _percentiles_ms(record.solve_time_s)
    out["solver_ms"] = _percentiles_ms(np.array([math.nan if s is None else s for s in solver], dtype=float))
    out["deadline_misses"] = int(missed)
    out["budget_overruns"] = int(budget[0] or 0) if budget else 0
    out["worst_overrun_ms"] = float(budget[1] or 0.0) * 1e3 if budget else 0.0
    # NULL in a log from before the status carried them: none counted then.
    out["feedback_answers"] = int(budget[2] or 0) if budget else 0
    out["feedback_mismatches"] = int(budget[3] or 0) if budget else 0
    by_law: dict[str, int] = {}
    for s in record.status:
        if s != "optimal":
            by_law[s] = by_law.get(s, 0) + 1
    out["fallbacks_by_law"] = by_law

    health = telemetry_health(log, vehicle_id)
    out["telemetry"] = {
        "gaps": health["gaps"],
        "missing_samples": health["missing_samples"],
        "gaps_by_cause": health["gaps_by_cause"],
        "gap_list": health["gap_list"],
        "malformed": health["malformed"],
        "logger_runs": len(health["logger_runs"]),
        "logger_killed": sum(1 for r in health["logger_runs"] if r["stopped_unix_s"] is None),
        "service_events": health["service_events"],
        "rows": health["rows"],
        "steps_without_truth": int(record.extra.get("steps_without_truth", 0)),
        "steps_without_reference": int(record.extra.get("steps_without_reference", 0)),
    }
    return out


def world_report(log: str) -> dict[str, Any]:
    """The fleet's world in `log`: the smallest separation (when, which pair), the near misses,
    collisions and other events of the sitl (empty for a log without a world)."""
    import sqlite3

    from ground_station.flight_log import connect_read_only

    out: dict[str, Any] = {"min_separation_m": math.nan, "near_misses": 0, "collisions": 0, "events": []}
    conn = connect_read_only(log)
    try:
        tables = {n for (n,) in conn.execute("SELECT name FROM sqlite_master WHERE type = 'table'")}
        if "sitl_world" in tables:
            row = conn.execute(
                "SELECT min_separation_m, closest_a, closest_b, t_s FROM sitl_world"
                " WHERE min_separation_m IS NOT NULL ORDER BY min_separation_m LIMIT 1"
            ).fetchone()
            if row is not None:
                out["min_separation_m"] = float(row[0])
                out["min_separation_vehicles"] = [int(row[1]), int(row[2])]
                out["min_separation_t_s"] = float(row[3])
            worlds = conn.execute("SELECT COUNT(DISTINCT vehicle) FROM sitl_world").fetchone()[0]
            out["worlds"] = int(worlds)
        if "sitl_event" in tables:
            events = conn.execute(
                "SELECT vehicle, t_s, kind, other, distance_m, text FROM sitl_event ORDER BY t_s, id"
            ).fetchall()
            out["events"] = [
                {"vehicle": v, "t_s": t, "kind": k, "other": o, "distance_m": d, "text": x}
                for v, t, k, o, d, x in events
            ]
            out["near_misses"] = sum(1 for e in events if e[2] == "near-miss")
            out["collisions"] = sum(1 for e in events if e[2] == "collision")
    except sqlite3.DatabaseError as exc:
        raise ValueError(f"{log}: {exc}") from None
    finally:
        conn.close()
    return out


def _in_flight(log: str, downs: list[dict[str, Any]]) -> list[dict[str, Any]]:
    """Each service's going down, marked `in_flight` when it came before the end of the world (the
    first sitl to leave), with the simulated time `t_s` its vehicle's truth had reached by then."""
    from ground_station.flight_log import connect_read_only

    ends = [d["time_unix_s"] for d in downs if d["service"] == "sitl"]
    end = min(ends) if ends else float("inf")
    conn = connect_read_only(log)
    try:
        for d in downs:
            d["in_flight"] = d["service"] != "sitl" and d["time_unix_s"] < end - 0.05
            row = conn.execute(
                "SELECT t_s FROM sitl_truth WHERE vehicle = ? AND sent_unix_s <= ? ORDER BY id DESC LIMIT 1",
                (d["vehicle"], d["time_unix_s"]),
            ).fetchone()
            d["t_s"] = float(row[0]) if row else math.nan
    finally:
        conn.close()
    return downs


def fleet_report(log: str, config: Any = None) -> dict[str, Any]:
    """Every vehicle's `flight_report` and the fleet's: worst RMS, smallest separation, near misses,
    collisions, deadline misses, the services that went down."""
    from ground_station.flight_log import connect_read_only, vehicles_in_log

    conn = connect_read_only(log)
    try:
        ids = vehicles_in_log(conn)
    finally:
        conn.close()
    vehicles = [flight_report(log, v, config) for v in ids]
    fleet: dict[str, Any] = {"vehicles": len(vehicles)}
    if vehicles:
        worst = max(vehicles, key=lambda r: r["rms_position_error_m"])
        fleet["worst_rms_position_error_m"] = worst["rms_position_error_m"]
        fleet["worst_rms_vehicle"] = worst["vehicle"]
        fleet["worst_rms_error_m"] = {a: max(r["rms_error_m"][a] for r in vehicles) for a in ("x", "y", "z")}
        fleet["deadline_misses"] = sum(r["deadline_misses"] for r in vehicles)
        fleet["budget_overruns"] = sum(r["budget_overruns"] for r in vehicles)
        fleet["telemetry_gaps"] = sum(r["telemetry"]["gaps"] for r in vehicles)
        downs = [
            {"vehicle": r["vehicle"], **e}
            for r in vehicles
            for e in r["telemetry"]["service_events"]
            if e["event"] == "down"
        ]
        fleet["services_down"] = _in_flight(log, downs)
    fleet.update(world_report(log))
    return {"log": log, "vehicles": vehicles, "fleet": fleet}


def print_fleet_report(report: dict[str, Any], stream=sys.stdout) -> None:
    for r in report["vehicles"]:
        print(f"vehicle {r['vehicle']}:", file=stream)
        print_report({**r, "log": None}, stream)
    f = report["fleet"]
    lines = [f"fleet of {f['vehicles']} vehicles, log {report['log']}"]
    if "worst_rms_position_error_m" in f:
        lines.append(
            f"  worst RMS position error {f['worst_rms_position_error_m']:.4f} m (vehicle {f['worst_rms_vehicle']}),"
            " per axis x {x:.4f}, y {y:.4f}, z {z:.4f} m".format(**f["worst_rms_error_m"])
        )
        lines.append(f"  deadline misses {f['deadline_misses']}, telemetry gaps {f['telemetry_gaps']}")
    if math.isfinite(f["min_separation_m"]):
        a, b = f["min_separation_vehicles"]
        lines.append(
            f"  smallest separation {f['min_separation_m']:.3f} m (vehicles {a} and {b} at t ="
            f" {f['min_separation_t_s']:.2f} s); {f['near_misses']} near misses, {f['collisions']} collisions"
        )
    for e in f["events"]:
        lines.append(f"    vehicle {e['vehicle']}, t = {e['t_s']:.2f} s: {e['text']}")
    for e in f.get("services_down", []):
        if e["in_flight"]:
            lines.append(
                f"  the {e['service']} of vehicle {e['vehicle']} went down in flight, at about t = {e['t_s']:.2f} s"
            )
    print("\n".join(lines), file=stream)


def print_report(report: dict[str, Any], stream=sys.stdout) -> None:
    from quadmpc.metrics import print_summary

    print_summary(report, stream)
    cv = report["constraint_violations"]
    tel = report["telemetry"]
    step, solver = report["step_ms"], report["solver_ms"]
    lines = [
        "  controller step ms " + ", ".join(f"{k} {v:.3f}" for k, v in step.items()),
        "  solver ms          " + ", ".join(f"{k} {v:.3f}" for k, v in solver.items()),
        f"  deadline misses {report['deadline_misses']} (answers later than Ts); over budget"
        f" {report['budget_overruns']} (answered on time with a fallback; worst overrun"
        f" {report['worst_overrun_ms']:.1f} ms); fallbacks by law {report['fallbacks_by_law'] or 'none'}",
        f"  feedback law (real time only): {report['feedback_answers']} of {report['steps']} control instants"
        f" answered before their step, {report['feedback_mismatches']} off their step's command by more than 1e-6",
        f"  violations: tilt over {cv['tilt_max_rad']} rad on {cv['tilt_steps']} steps (max by "
        f"{cv['max_tilt_violation_rad']:.4f} rad), rotors out of {cv['rotor_bounds']} on {cv['rotor_steps']} steps, "
        f"input boxes {cv['input_box_steps']}",
        f"  telemetry: {tel['gaps']} gaps ({tel['missing_samples']} samples missing"
        + (
            ", " + ", ".join(f"{c}: {g['missing']}" for c, g in tel["gaps_by_cause"].items())
            if tel["gaps_by_cause"]
            else ""
        )
        + f"), {tel['malformed']} malformed, {tel['logger_runs']} logger runs ({tel['logger_killed']} killed), "
        f"{tel['steps_without_truth']} steps without truth",
    ]
    print("\n".join(lines), file=stream)


def run(args: argparse.Namespace) -> int:
    from ground_station.flight_log import FlightLogError, connect_read_only, vehicles_in_log
    from quadmpc.config import load_config

    config = load_config(args.config)
    try:
        several = False
        if args.vehicle is None:
            conn = connect_read_only(args.log)
            try:
                several = len(vehicles_in_log(conn)) > 1
            finally:
                conn.close()
        report = fleet_report(args.log, config) if several else flight_report(args.log, args.vehicle, config)
    except (FlightLogError, ValueError) as exc:
        print(f"quadmpc report: {exc}", file=sys.stderr)
        return 2
    if args.json:
        print(json.dumps(report))
    elif several:
        print_fleet_report(report)
    else:
        print_report(report)
    return 0
