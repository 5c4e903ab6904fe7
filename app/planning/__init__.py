"""Planning core (thesis chapter 4): pure, no clocks, no I/O.

``make_planner`` picks the planner a mission asks for (``planner.kind``); both
implement :class:`app.planning.protocol.Planner`::

    planner = make_planner(mission.planner, CameraModel.from_config(mission.vehicle.camera),
                           mission.vehicle.shield)
    state = planner.initial_state(vehicle_state, Goal.from_mission(mission))
    state, patch, events = planner.step(state, vehicle_state, frame, queue_end)
"""

from __future__ import annotations

from app.errors import PlanningError
from app.config import PlannerConfig, PlannerKind, ShieldConfig
from app.perception.camera import CameraModel
from app.planning.apf import ApfPlanner
from app.planning.hybrid import HybridPlanner
from app.planning.protocol import Goal, Mode, Outcome, Planner
from app.planning.trajectory import Trajectory, TrajectorySample

__all__ = [
    "ApfPlanner",
    "Goal",
    "HybridPlanner",
    "Mode",
    "Outcome",
    "Planner",
    "Trajectory",
    "TrajectorySample",
    "make_planner",
]


def make_planner(
    cfg: PlannerConfig, camera: CameraModel, shield: ShieldConfig, yaw_rad: float = 0.0
) -> HybridPlanner | ApfPlanner:
    """The planner of ``cfg.kind`` (``hybrid`` or ``apf``).

    Raises
    ------
    PlanningError
        An unknown kind (e.g. from a config built without validation).
    """
    try:
        kind = PlannerKind(cfg.kind)
    except ValueError:
        raise PlanningError(f"unknown planner kind {cfg.kind!r} (hybrid or apf)") from None
    if kind is PlannerKind.APF:
        return ApfPlanner(cfg, camera, shield, yaw_rad)
    return HybridPlanner(cfg, camera, shield, yaw_rad)
