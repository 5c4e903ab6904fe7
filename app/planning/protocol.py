"""The planner slot: the interface the hybrid planner and the APF baseline share.

A planner is a pure transition::

    state, patch, events = planner.step(state, vehicle_state, frame, queue_end)

with no clock of its own: time comes from ``vehicle_state.stamp_s``. ``queue_end`` is
the last sample already queued for the streamer (or ``None`` when the queue is
empty); a patch starts one T_s after it, and the caller appends it to the queue as
it is. The patch returned is exactly the trajectory that was collision-checked.

The same planner object is driven by the real-time supervisor (app/runtime/) and
by the lockstep simulator (app/sim/lockstep.py).
"""

from __future__ import annotations

from dataclasses import dataclass
from enum import Enum
from typing import Generic, Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray

from app.config import ObstacleFieldMission
from app.perception.camera import DepthFrame
from app.planning.trajectory import Trajectory, TrajectorySample
from app.state import VehicleState

__all__ = [
    "Goal",
    "Mode",
    "Outcome",
    "DiscardReason",
    "StuckReason",
    "Event",
    "ModeSwitch",
    "CollisionPredicted",
    "PatchDiscarded",
    "GoalReached",
    "TailQueued",
    "Stuck",
    "Planner",
    "stuck_reason",
]


@dataclass(frozen=True)
class Goal:
    """The goal of an obstacle-field flight: the plane x = x_m, aimed at (y_m, z_m).

    The plane is approached from smaller x (the mission puts it ahead of the start),
    so a vehicle that has crossed it has reached it (:meth:`reached`).

    Attributes
    ----------
    x_m : float
        The goal plane x = x_g in F_W, metres.
    y_m : float
        Lateral aim point on the plane, metres.
    z_m : float
        Altitude of the aim point (cruise altitude), metres.
    """

    x_m: float
    y_m: float = 0.0
    z_m: float = 1.5

    @property
    def p_W(self) -> NDArray[np.float64]:
        """(3,) the aim point on the goal plane, metres."""
        return np.array([self.x_m, self.y_m, self.z_m])

    def reached(self, x_m: NDArray[np.float64] | float, tolerance_m: float) -> NDArray[np.bool_] | bool:
        """On or past the goal plane: ``x >= x_g - tolerance_m`` (elementwise for arrays).

        Past it counts: a vehicle that overshot the plane and stopped beyond it has
        crossed it, and flying back to ``|x - x_g| <= tolerance`` would be backwards,
        out of the forward camera's view.
        """
        if isinstance(x_m, np.ndarray):
            return x_m >= self.x_m - tolerance_m
        return bool(x_m >= self.x_m - tolerance_m)

    @classmethod
    def from_mission(cls, mission: ObstacleFieldMission) -> "Goal":
        return cls(mission.goal_x_m, mission.goal_y_m, mission.cruise_altitude_m)


class Mode(Enum):
    """Discrete locations L of the hybrid automaton (section 4.2)."""

    GOAL = "goal"
    ESCAPE = "escape"
    DONE = "done"


class Outcome(Enum):
    """How a planner run stands (rotorpy-style exit status)."""

    RUNNING = "running"
    SUCCESS = "success"
    STUCK = "stuck"


class DiscardReason(Enum):
    """Why a rollout produced no patch."""

    OUT_OF_VIEW = "out_of_view"  # a sample's shield left the image (section 4.1)
    COLLISION = "collision"  # predicted collision in a mode with no way out
    NO_ESCAPE = "no_escape"  # the escape search found no free point
    NO_FRAME = "no_frame"  # no depth frame to check against yet


class StuckReason(Enum):
    """The failure of thesis Fig. 5.13, as it was detected."""

    NO_ADMISSIBLE_PATCH = "no_admissible_patch"
    NO_PROGRESS = "no_progress"


@dataclass(frozen=True, eq=False)
class Event:
    """Something the planner did or saw; ``stamp_s`` is the step's time, seconds."""

    stamp_s: float


@dataclass(frozen=True, eq=False)
class ModeSwitch(Event):
    """A jump of the automaton, with the Lyapunov values at the switching state.

    Attributes
    ----------
    source, target : Mode
    x_s : (6,) ndarray
        Switching state ``[x, x', y, y', z, z']`` in F_W (the planned state the jump
        happens at, i.e. the start of the next patch).
    v_source, v_target : float
        ``V_i(x_s) = e_i^T P_i e_i`` of the law left and the law entered, each in its
        own error coordinates ``e_i = x_s - x_ref_i`` (before and after the reset).
        Zero for the DONE location, which has no continuous dynamics.
    delta_v : float
        ``V_1(x_s) - V_2(x_s)`` (eq. 4.13): ``v_source - v_target``.
    reference_W : (3,) ndarray
        The position reference after the reset R (goal aim point or escape point).
    """

    source: Mode
    target: Mode
    x_s: NDArray[np.float64]
    v_source: float
    v_target: float
    delta_v: float
    reference_W: NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class CollisionPredicted(Event):
    """A rollout sample whose shield hits an obstacle.

    Attributes
    ----------
    mode : Mode
    index : int
        Sample index in the rollout (0 is the queued end state).
    q_W : (3,) ndarray
        The colliding rollout position, metres.
    flown : bool
        The rollout itself is clear: the path the vehicle is predicted to fly
        along it hits (``planner.flown``).
    """

    mode: Mode
    index: int
    q_W: NDArray[np.float64]
    flown: bool = False


@dataclass(frozen=True, eq=False)
class PatchDiscarded(Event):
    """A rollout that produced no patch, and why."""

    mode: Mode
    reason: DiscardReason


@dataclass(frozen=True, eq=False)
class TailQueued(Event):
    """No admissible new rollout; a stop along the checked T_safety tail of the last one was queued.

    Attributes
    ----------
    mode : Mode
    samples : int
        Length of the stop queued.
    """

    mode: Mode
    samples: int


@dataclass(frozen=True, eq=False)
class GoalReached(Event):
    """The planned state reached the goal plane at about zero velocity."""

    p_W: NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class Stuck(Event):
    """No admissible patch, or no progress, for ``stuck_timeout_s``."""

    reason: StuckReason
    since_s: float


S = TypeVar("S")


class Planner(Protocol, Generic[S]):
    """What a supervisor or a lockstep simulator needs from a planner."""

    def initial_state(self, vehicle_state: VehicleState, goal: Goal) -> S:
        """The planner state for a flight starting now toward ``goal``."""
        ...

    def step(
        self,
        state: S,
        vehicle_state: VehicleState,
        frame: DepthFrame | None,
        queue_end: TrajectorySample | None,
    ) -> tuple[S, Trajectory | None, tuple[Event, ...]]:
        """One planning cycle.

        Parameters
        ----------
        state : planner state
            From :meth:`initial_state` or the previous step.
        vehicle_state : VehicleState
            Latest telemetry; ``stamp_s`` is "now".
        frame : DepthFrame or None
            Latest depth frame (its pose is the pose at capture).
        queue_end : TrajectorySample or None
            Last sample already queued for the streamer, or None if the queue is
            empty (the patch then starts from the vehicle's state).

        Returns
        -------
        state
            The next planner state (``state.outcome`` tells RUNNING/SUCCESS/STUCK).
        patch : Trajectory or None
            The checked patch to append to the queue, or None (nothing needed now,
            or nothing admissible: the streamer keeps flying what it has, then holds).
        events : tuple of Event
        """
        ...


def stuck_reason(
    now_s: float, last_ok_s: float, last_progress_s: float, timeout_s: float
) -> tuple[StuckReason, float] | None:
    """Whether a planner is stuck (thesis Fig. 5.13), and since when.

    Parameters
    ----------
    now_s : float
        Current time, seconds.
    last_ok_s : float
        Last time the plan ahead was admissible, seconds.
    last_progress_s : float
        Last time the vehicle got ``goal_tolerance_m`` closer to the goal, seconds.
    timeout_s : float
        ``stuck_timeout_s``.

    Returns
    -------
    (StuckReason, since_s) or None
    """
    if now_s - last_ok_s >= timeout_s:
        return StuckReason.NO_ADMISSIBLE_PATCH, last_ok_s
    if now_s - last_progress_s >= timeout_s:
        return StuckReason.NO_PROGRESS, last_progress_s
    return None
