"""A stand-in for the sitl and autopilot on Zenoh: real publishers, a synthetic flight in closed form.

Run as a process (``python tests/telemetry_source.py --connect EP ...``) so the tests exercise
real sessions in separate processes. The flight: truth at `--state-rate` Hz, and at every
control instant (period `--ts`) the autopilot's five topics, with values that are closed-form
functions of time, so a test can recompute every metric independently (`synthetic_record`).
"""

from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))

from quadmpc.config import ZenohSettings  # noqa: E402
from quadmpc.flight_record import FlightRecord  # noqa: E402
from quadmpc.telemetry import TelemetryPublisher  # noqa: E402

STATUSES = ("optimal", "optimal", "optimal", "soft", "optimal", "lqr", "optimal")


def truth_state(t_s: float) -> np.ndarray:
    """The synthetic vehicle's true state at t (a slow spiral with a little tilt)."""
    x = np.zeros(12)
    x[0:3] = [0.01 * np.cos(t_s), -0.02 * np.sin(t_s), 0.005]
    x[3:6] = [0.02 * np.sin(0.7 * t_s), -0.03 * np.cos(0.5 * t_s), 0.1 * t_s]
    x[6:9] = [np.cos(t_s), -np.sin(t_s), 0.1]
    x[9:12] = [np.sin(t_s), np.cos(t_s) - 1.0, 0.1 * t_s]
    return x


def reference_at(t_s: float) -> tuple[np.ndarray, float]:
    return np.array([np.sin(t_s) + 0.05, np.cos(t_s) - 1.0, 0.1 * t_s - 0.02 * t_s**2]), 0.1 * t_s - 0.01


def control_at(k: int, t_s: float) -> dict:
    rotor = 0.70071 + 0.05 * np.array([np.sin(t_s), np.cos(t_s), -np.sin(t_s), 0.5])
    return {
        "rotor_command": rotor,
        "status": STATUSES[k % len(STATUSES)],
        "iterations": 10 + k % 5,
        "solve_time_s": 1e-3 * (1 + (k % 3)),
        "step_time_s": 2e-3 + 1e-4 * ((7 * k) % 11),
    }


def synthetic_record(n_steps: int, ts: float) -> FlightRecord:
    """The FlightRecord of the synthetic flight, computed directly (the independent answer)."""
    ts_us = round(ts * 1e6)
    t = np.array([k * ts_us * 1e-6 for k in range(n_steps)])  # as the source computes it
    controls = [control_at(k, tk) for k, tk in enumerate(t)]
    refs = [reference_at(tk) for tk in t]
    return FlightRecord(
        controller="synthetic",
        scenario="spiral",
        clock="lockstep",
        sample_time_s=ts,
        t_s=t,
        state=np.array([truth_state(tk) for tk in t]),
        estimate=np.array([truth_state(tk) + 1e-3 for tk in t]),  # as the source publishes it
        reference=np.array([[*p, yaw] for p, yaw in refs]),
        rotor_command=np.array([c["rotor_command"] for c in controls]),
        solve_time_s=np.array([c["step_time_s"] for c in controls]),
        iterations=np.array([c["iterations"] for c in controls], dtype=float),
        status=[c["status"] for c in controls],
        rotor_bias=-0.1,
    )


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser()
    parser.add_argument("--connect", action="append", default=[])
    parser.add_argument("--listen", action="append", default=[])
    parser.add_argument("--mode", default="peer")
    parser.add_argument("--vehicle", type=int, default=1)
    parser.add_argument("--steps", type=int, default=50, help="control steps")
    parser.add_argument("--ts", type=float, default=0.2)
    parser.add_argument("--state-rate", type=float, default=50.0)
    parser.add_argument("--speed", type=float, default=0.0, help="simulated s per wall s (0: flat out)")
    parser.add_argument("--wait-subscriber", type=float, default=10.0)
    parser.add_argument("--malformed", type=int, default=0, help="also put this many malformed samples")
    parser.add_argument("--skip", type=int, action="append", default=[], help="control step k not sent (loss)")
    parser.add_argument("--counters", help="write the publishers' counters here as JSON at the end")
    args = parser.parse_args(argv)

    settings = ZenohSettings(mode=args.mode, connect=tuple(args.connect), listen=tuple(args.listen))
    per_step = max(1, round(args.state_rate * args.ts))
    ts_us = round(args.ts * 1e6)
    with (
        TelemetryPublisher(settings, args.vehicle, "sitl", strict=True) as sitl,
        TelemetryPublisher(settings, args.vehicle, "autopilot", strict=True) as autopilot,
    ):
        if args.wait_subscriber > 0:
            if not (
                sitl.wait_for_subscribers(args.wait_subscriber) and autopilot.wait_for_subscribers(args.wait_subscriber)
            ):
                print("telemetry_source: no subscriber", file=sys.stderr)
                return 3
        print("telemetry_source: publishing", file=sys.stderr, flush=True)
        started = time.monotonic()
        for k in range(args.steps):
            for j in range(per_step):
                t_us = k * ts_us + round(j * ts_us / per_step)
                t = t_us * 1e-6  # the autopilot's own t_s = time_usec * 1e-6
                if args.speed > 0:
                    delay = started + t / args.speed - time.monotonic()
                    if delay > 0:
                        time.sleep(delay)
                sitl.publish(
                    "truth", {"time_usec": t_us, "t_s": t, "state": truth_state(t), "rotor_applied": np.full(4, 0.6)}
                )
                if j == 0:
                    if k in args.skip:
                        autopilot._seq["control"] += 1  # as if Zenoh had dropped it
                    else:
                        autopilot.publish(
                            "control",
                            {
                                "time_usec": t_us,
                                "t_s": t,
                                **control_at(k, t),
                                "subsystem_inputs": {"x": 0.01, "y": -0.01, "z": 0.0, "yaw": 0.0},
                                "subsystem_status": {"x": 0, "y": 0, "z": 1, "yaw": 0},
                                "deadline_missed": False,
                                "fallback": control_at(k, t)["status"] != "optimal",
                                "fault": "",
                            },
                        )
                    position, yaw = reference_at(t)
                    autopilot.publish(
                        "reference",
                        {"time_usec": t_us, "t_s": t, "position": position, "yaw": yaw, "target_state": np.zeros(12)},
                    )
                    autopilot.publish(
                        "estimate",
                        {
                            "time_usec": t_us,
                            "t_s": t,
                            "state": truth_state(t) + 1e-3,
                            "disturbance": {"z": -0.1},
                            "state_std": np.full(12, 1e-3),
                            "innovation": np.full(12, 1e-4),
                            "disturbance_std": {"z": 1e-3},
                        },
                    )
                    autopilot.publish(
                        "prediction", {"time_usec": t_us, "t_s": t, "states": np.tile(truth_state(t), (41, 1))}
                    )
                    autopilot.publish(
                        "status",
                        {
                            "time_usec": t_us,
                            "t_s": t,
                            "mode": "mission",
                            "armed": True,
                            "controller": "synthetic",
                            "scenario": "spiral",
                            "clock": "lockstep",
                            "sample_time_s": args.ts,
                            "link_ok": True,
                            "link_age_s": 0.0,
                            "states_received": k * per_step,
                            "actuators_sent": k,
                            "bad_packets": 0,
                            "deadline_misses": 0,
                            "budget_overruns": 0,
                            "worst_overrun_s": 0.0,
                            "feedback_answers": k,  # every instant but the first (as a real flight's law)
                            "feedback_mismatches": k // 7,  # made up, so the report's count is seen to be read
                            "telemetry_drops": autopilot.drops,
                        },
                    )
            if k == 0:
                sitl.publish(
                    "status",
                    {
                        "time_usec": 0,
                        "t_s": 0.0,
                        "scenario": "spiral",
                        "clock": "lockstep",
                        "rotor_bias": -0.1,
                        "physics_rate_hz": 250.0,
                        "state_rate_hz": args.state_rate,
                        "motors_running": True,
                        "states_sent": 0,
                        "actuators_received": 0,
                        "resends": 0,
                        "bad_packets": 0,
                        "telemetry_drops": 0,
                    },
                )
        for i in range(args.malformed):
            # straight on the session: the publisher itself only sends what the schema allows
            autopilot._session.put(f"quadmpc/{args.vehicle}/autopilot/control", b"not telemetry %d" % i)
        time.sleep(0.2)  # let the last samples leave before the tokens are withdrawn
    counters = {"sitl": sitl.counters(), "autopilot": autopilot.counters()}  # after close: all sent
    if args.counters:
        Path(args.counters).write_text(json.dumps(counters))
    return 0


if __name__ == "__main__":
    sys.exit(main())
