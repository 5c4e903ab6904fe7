"""Escape-point search (thesis section 3.3).

From a query point whose shield collides, candidate points are laid out in the world
y-z plane ``plane_ahead_m`` ahead of it, at distances ``d_l, 2 d_l, ...`` up to
``reach_m`` along 4 directions (up, down, left, right) or 8 (plus the diagonals, at the
same distances along unit diagonals). All candidates are checked in one batch (their
shields overlap heavily, which the checker's per-frame table makes cheap) and the
closest FREE one wins; equal distances are resolved in the order of
:class:`EscapeDirection` (up, down, left, right, then the diagonals).
"""

from __future__ import annotations

import enum
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from app.config import EscapeConfig
from app.errors import PerceptionError
from app.perception.camera import DepthFrame
from app.perception.collision import CollisionChecker, CollisionState

__all__ = ["EscapeDirection", "EscapeResult", "escape_candidates", "find_escape"]


class EscapeDirection(enum.IntEnum):
    """Search directions in the world y-z plane (y left, z up)."""

    UP = 0
    DOWN = 1
    LEFT = 2
    RIGHT = 3
    UP_LEFT = 4
    UP_RIGHT = 5
    DOWN_LEFT = 6
    DOWN_RIGHT = 7


_S = np.sqrt(0.5)
# unit (dy, dz) of each EscapeDirection, in F_W
_DIRS_YZ = np.array(
    [[0.0, 1.0], [0.0, -1.0], [1.0, 0.0], [-1.0, 0.0], [_S, _S], [-_S, _S], [_S, -_S], [-_S, -_S]]
)


@dataclass(frozen=True)
class EscapeResult:
    """The escape point found.

    Attributes
    ----------
    point_W : (3,) float
        Escape point in F_W, metres (its shield is FREE in the frame searched).
    direction : EscapeDirection
        Direction it lies in from the collision point.
    distance_m : float
        Its distance in the search plane from the collision point, a multiple of d_l.
    checked : int
        Candidates checked to find it.
    """

    point_W: NDArray[np.float64]
    direction: EscapeDirection
    distance_m: float
    checked: int


def escape_candidates(q_collision_W: ArrayLike, cfg: EscapeConfig) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64]]:
    """All candidate points of a search, in the order they are preferred.

    Parameters
    ----------
    q_collision_W : (3,) float
        The colliding point in F_W, metres.
    cfg : EscapeConfig
        Directions (4 or 8), step d_l, reach and the plane offset.

    Returns
    -------
    points_W : (K * D, 3) float
        Candidates, nearest ring first, metres in F_W.
    directions : (K * D,) int
        :class:`EscapeDirection` of each.
    distances_m : (K * D,) float
        In-plane distance of each from the collision point.
    """
    q = np.asarray(q_collision_W, dtype=float)
    if q.shape != (3,) or not np.isfinite(q).all():
        raise PerceptionError(f"q_collision_W must be a finite 3-vector, got {q!r}")
    n_steps = int(np.floor(cfg.reach_m / cfg.step_m + 1e-9))
    if n_steps < 1:
        raise PerceptionError(f"escape reach_m {cfg.reach_m} is shorter than one step_m {cfg.step_m}")
    n_dirs = cfg.directions
    dist = cfg.step_m * np.repeat(np.arange(1, n_steps + 1, dtype=float), n_dirs)
    dirs = np.tile(np.arange(n_dirs), n_steps)
    pts = np.empty((dist.size, 3))
    pts[:, 0] = q[0] + cfg.plane_ahead_m
    pts[:, 1] = q[1] + dist * _DIRS_YZ[dirs, 0]
    pts[:, 2] = q[2] + dist * _DIRS_YZ[dirs, 1]
    return pts, dirs, dist


def find_escape(
    checker: CollisionChecker, frame: DepthFrame, q_collision_W: ArrayLike, cfg: EscapeConfig
) -> EscapeResult | None:
    """The closest FREE escape point around a colliding point, or None within reach.

    Parameters
    ----------
    checker : CollisionChecker
    frame : DepthFrame
        The frame in which ``q_collision_W`` collides.
    q_collision_W : (3,) float
        The colliding point in F_W, metres.
    cfg : EscapeConfig

    Returns
    -------
    EscapeResult or None
        None when no candidate within ``reach_m`` is FREE (OUT_OF_VIEW candidates do
        not count: the camera cannot vouch for them).
    """
    pts, dirs, dist = escape_candidates(q_collision_W, cfg)
    states = checker.check(frame, pts)
    free = np.flatnonzero(states == CollisionState.FREE)
    if free.size == 0:
        return None
    k = int(free[0])
    return EscapeResult(
        point_W=pts[k].copy(), direction=EscapeDirection(int(dirs[k])), distance_m=float(dist[k]), checked=int(pts.shape[0])
    )
