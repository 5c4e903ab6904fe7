"""Depth-image-space perception (thesis chapter 3): pure numpy in, numpy out.

Public API for users who bring their own planner::

    from app.perception import CameraModel, DepthFrame, CollisionChecker, CollisionState

    checker = CollisionChecker(camera, shield_cfg)
    states = checker.check(frame, patch_W)        # (N,) int8 CollisionState values
    k = first_collision(states)                   # None if the patch is clear
"""

from app.perception.camera import CameraModel, DepthFrame
from app.perception.collision import (
    CollisionChecker,
    CollisionState,
    PreparedFrame,
    effective_depth,
    first_collision,
)
from app.perception.escape import EscapeDirection, EscapeResult, find_escape
from app.perception.gates import GateDetection, detect_gate
from app.perception.reference import reference_check, reference_check_point

__all__ = [
    "CameraModel",
    "DepthFrame",
    "CollisionChecker",
    "CollisionState",
    "PreparedFrame",
    "effective_depth",
    "first_collision",
    "EscapeDirection",
    "EscapeResult",
    "find_escape",
    "GateDetection",
    "detect_gate",
    "reference_check",
    "reference_check_point",
]
