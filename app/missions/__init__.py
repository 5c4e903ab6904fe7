"""Missions: pure state machines, observation in, commands out (no asyncio, no I/O).

:func:`make_mission` builds the mission a config names; the executor then drives it
with :meth:`Mission.step` (see :mod:`app.missions.base` for the commands).
"""

from __future__ import annotations

from typing import Any

from app.config import FigureEightMission, ObstacleFieldMission, SquareGatesMission
from app.errors import ConfigError
from app.missions.base import (
    Arm,
    Command,
    Event,
    Finish,
    Hold,
    Land,
    Mission,
    Observation,
    Outcome,
    Phase,
    Queue,
    QueueSample,
    StartOffboard,
    Takeoff,
)

__all__ = [
    "Arm",
    "Command",
    "Event",
    "Finish",
    "Hold",
    "Land",
    "Mission",
    "Observation",
    "Outcome",
    "Phase",
    "Queue",
    "QueueSample",
    "StartOffboard",
    "Takeoff",
    "make_mission",
]


def make_mission(cfg: Any) -> Mission[Any]:
    """The mission state machine for ``cfg`` (chosen by ``cfg.mission``).

    Parameters
    ----------
    cfg : FigureEightMission | SquareGatesMission | ObstacleFieldMission
        A validated mission config (:func:`app.config.load_mission`).

    Raises
    ------
    ConfigError
        ``cfg`` is not a mission config.
    """
    if isinstance(cfg, FigureEightMission):
        from app.missions.figure_eight import FigureEight

        return FigureEight(cfg)
    if isinstance(cfg, SquareGatesMission):
        from app.missions.square_gates import SquareGates

        return SquareGates(cfg)
    if isinstance(cfg, ObstacleFieldMission):
        from app.missions.obstacle_field import ObstacleField

        return ObstacleField(cfg)
    raise ConfigError(f"not a mission config: {type(cfg).__name__}")
