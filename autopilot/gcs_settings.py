"""Settings of the ground-control side of the autopilot: failsafes, takeoff altitude, signing.

A separate dataclass for now; it is meant to become the `[gcs]` section of quadmpc/config.py
(Config.gcs), validated the same way (`validate()` raises ValueError naming the field).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

FailsafeAction = Literal["hold", "land", "return"]
FAILSAFE_ACTIONS: tuple[FailsafeAction, ...] = ("hold", "land", "return")


def _require(ok: bool, name: str, rule: str, value: object) -> None:
    if not ok:
        raise ValueError(f"{name}: {rule}, got {value!r}")


@dataclass(frozen=True)
class GcsSettings:
    """What the ground-control and API links do, and what the vehicle does when they fail."""

    gcs_loss_action: FailsafeAction = "hold"
    """What the vehicle does, armed and in the air, when the GCS heartbeat stops (PX4 NAV_DLL_ACT)."""
    gcs_loss_timeout_s: float = 5.0
    """Wall time without any GCS heartbeat, after one was heard, that counts as loss (PX4 COM_DL_LOSS_T)."""
    offboard_loss_timeout_s: float = 1.0
    """Time without a SET_POSITION_TARGET_LOCAL_NED in offboard after which the vehicle holds (COM_OF_LOSS_T)."""
    sim_loss_timeout_s: float = 1.0
    """Wall time without a simulator state message that is reported as simulator link loss."""
    takeoff_alt_m: float = 2.5
    """Takeoff altitude above home when the command gives none (PX4 MIS_TAKEOFF_ALT)."""
    return_alt_m: float = 2.5
    """Return to launch climbs to at least this altitude above home before flying home."""
    horizontal_speed_m_s: float = 1.0
    """Speed at which position references move toward a goto, mission or return target."""
    climb_speed_m_s: float = 1.0
    descent_speed_m_s: float = 0.7
    acceptance_radius_m: float = 0.3
    """A goto or mission waypoint is reached within this distance (3-D)."""
    landed_alt_m: float = 0.1
    """Height above home below which, slow, the vehicle counts as on the ground."""
    landed_speed_m_s: float = 0.2
    touchdown_time_s: float = 1.0
    """Landing ends (disarm) after this long on the ground."""
    heartbeat_rate_hz: float = 1.0
    signing_key_file: str = ""
    """A file holding the 32-byte MAVLink 2 signing key (64 hex digits, or raw bytes); empty: none."""
    signing_key_env: str = "QUADMPC_MAVLINK_KEY"
    """An environment variable holding the key as 64 hex digits (used when no file is set)."""
    preload_mpc_path: bool = True
    """Start with the course's "MPC" letters stored as the vehicle's mission."""

    def validate(self) -> None:
        _require(self.gcs_loss_action in FAILSAFE_ACTIONS, "gcs_loss_action",
                 "must be hold, land or return", self.gcs_loss_action)
        for name in ("gcs_loss_timeout_s", "offboard_loss_timeout_s", "sim_loss_timeout_s",
                     "horizontal_speed_m_s", "climb_speed_m_s", "descent_speed_m_s",
                     "acceptance_radius_m", "landed_alt_m", "landed_speed_m_s", "touchdown_time_s",
                     "heartbeat_rate_hz"):
            value = getattr(self, name)
            _require(math.isfinite(value) and value > 0, name, "must be > 0", value)
        _require(math.isfinite(self.takeoff_alt_m) and 0.5 <= self.takeoff_alt_m <= 100.0,
                 "takeoff_alt_m", "must be in [0.5, 100] m", self.takeoff_alt_m)
        _require(math.isfinite(self.return_alt_m) and 0.5 <= self.return_alt_m <= 100.0,
                 "return_alt_m", "must be in [0.5, 100] m", self.return_alt_m)
