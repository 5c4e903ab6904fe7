"""The vehicle's latest state as the application sees it, in F_W (pure data)."""

from __future__ import annotations

from dataclasses import dataclass, field
from enum import Enum

import numpy as np
from numpy.typing import NDArray

__all__ = ["FlightMode", "LandedState", "VehicleState"]


class FlightMode(str, Enum):
    """The autopilot's flight mode, as PX4 reports it in its heartbeat."""

    UNKNOWN = "unknown"
    READY = "ready"
    TAKEOFF = "takeoff"
    HOLD = "hold"
    MISSION = "mission"
    RETURN = "return"
    LAND = "land"
    OFFBOARD = "offboard"
    FOLLOW_ME = "follow_me"
    MANUAL = "manual"
    ALTCTL = "altctl"
    POSCTL = "posctl"
    ACRO = "acro"
    STABILIZED = "stabilized"
    RATTITUDE = "rattitude"


class LandedState(str, Enum):
    UNKNOWN = "unknown"
    ON_GROUND = "on_ground"
    IN_AIR = "in_air"
    TAKING_OFF = "taking_off"
    LANDING = "landing"


@dataclass(frozen=True, eq=False)
class VehicleState:
    """Latest vehicle state in F_W (x toward the goal, y left, z up).

    Attributes
    ----------
    stamp_s : float
        Time of the newest sample, seconds (monotonic clock of the receiver, or
        simulated time in lockstep).
    p_W : (3,) ndarray
        Position, metres.
    v_W : (3,) ndarray
        Velocity, m/s.
    R_WB : (3, 3) ndarray
        Attitude, body to world.
    """

    stamp_s: float = 0.0
    p_W: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    v_W: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    R_WB: NDArray[np.float64] = field(default_factory=lambda: np.eye(3))
    armed: bool = False
    flight_mode: FlightMode = FlightMode.UNKNOWN
    landed_state: LandedState = LandedState.UNKNOWN
    link_up: bool = False
    battery_fraction: float | None = None

    @property
    def yaw_rad(self) -> float:
        """Heading in F_W (counter-clockwise from x), radians."""
        return float(np.arctan2(self.R_WB[1, 0], self.R_WB[0, 0]))
