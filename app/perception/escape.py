"""Escape-point search (thesis section 3.3).

From a query point whose shield collides, candidate points are laid out in the world
y-z plane ``plane_ahead_m`` ahead of it, at distances ``d_l, 2 d_l, ...`` up to
``reach_m`` along 4 directions (up, down, left, right) or 8 (plus the diagonals, at the
same distances along unit diagonals). All candidates are checked in one batch (their
shields overlap heavily, which the checker's per-frame table makes cheap) and the
closest FREE one wins; equal distances are resolved in the order of
:class:`EscapeDirection` (up, down, left, right, then the diagonals). That is the
thesis's search (``EscapeConfig.thesis()``).

Extensions, each off in the thesis preset:

* ``planes`` > 1 repeats the layout in further planes, ``plane_step_m`` apart: a point
  further ahead is reached with more forward and less sideways motion, which keeps the
  path in the camera's view when the vehicle is already close to the obstacle;
* ``goal_line_weight`` w ranks candidates by ``d + w * e`` with ``e`` the in-plane
  distance from the goal line (y = y_g, z = z_g), so that, of two ways around an
  obstacle, the one back toward the goal is tried first;
* ``margin_steps`` m admits a FREE candidate only when the m candidates beyond it
  (same plane and direction) are FREE too: the escape point then has ``m d_l`` of
  free space on its far side, and a pass that was only just clear in one frame does
  not become a collision, and a stop in front of the obstacle, in the next;
  ``margin_planes`` likewise asks for the same candidate in the next planes, free
  space ahead of the point for the autopilot's overshoot when it stops there;
* remembered escape points (``memory``, the ones whose path failed) push candidates
  within ``memory_radius_m`` of them behind all others: the search does not lead back
  into the pocket it just left.

Ties keep the order of the layout: nearer plane first, then distance, then direction.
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
from app.perception.kernels import escape_pick_kernel, margin_kernel, rank_kernel

__all__ = ["EscapeDirection", "EscapeLayout", "EscapeResult", "escape_candidates", "free_with_margin", "pick_free", "rank_candidates", "find_escape"]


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


_NO_POINTS = np.empty((0, 3))
_NO_POINTS.flags.writeable = False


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
        Candidates whose shields were checked to find it (the search checks them
        in the order of the ranking, and stops once it has what it needs).
    """

    point_W: NDArray[np.float64]
    direction: EscapeDirection
    distance_m: float
    checked: int


def escape_candidates(q_collision_W: ArrayLike, cfg: EscapeConfig) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64]]:
    """All candidate points of a search, in layout order.

    Parameters
    ----------
    q_collision_W : (3,) float
        The colliding point in F_W, metres.
    cfg : EscapeConfig
        Directions (4 or 8), step d_l, reach, the plane offset and the planes.

    Returns
    -------
    points_W : (P * K * D, 3) float
        Candidates, metres in F_W: plane by plane (nearest first), in each plane ring
        by ring (nearest first), in each ring in :class:`EscapeDirection` order.
    directions : (P * K * D,) int
        :class:`EscapeDirection` of each.
    distances_m : (P * K * D,) float
        In-plane distance of each from the collision point.
    """
    q = np.asarray(q_collision_W, dtype=float)
    if q.shape != (3,) or not np.isfinite(q).all():
        raise PerceptionError(f"q_collision_W must be a finite 3-vector, got {q!r}")
    return EscapeLayout.of(cfg).candidates(q)


@dataclass(frozen=True, eq=False)
class EscapeLayout:
    """Where a search's candidates lie about the colliding point (:func:`escape_candidates`).

    The same for every search of one configuration: a planner builds it once and
    adds the colliding point (:meth:`candidates`). The arrays are read-only.

    Attributes
    ----------
    offsets_W : (P * K * D, 3) ndarray
        Each candidate's offset from the colliding point, metres in F_W.
    directions : (P * K * D,) int ndarray
    distances_m : (P * K * D,) ndarray
        In-plane distances from the colliding point, metres.
    """

    offsets_W: NDArray[np.float64]
    directions: NDArray[np.int64]
    distances_m: NDArray[np.float64]

    @classmethod
    def of(cls, cfg: EscapeConfig) -> "EscapeLayout":
        """The layout of ``cfg``'s planes, rings and directions."""
        n_steps = int(np.floor(cfg.reach_m / cfg.step_m + 1e-9))
        if n_steps < 1:
            raise PerceptionError(f"escape reach_m {cfg.reach_m} is shorter than one step_m {cfg.step_m}")
        n_dirs = cfg.directions
        ring = cfg.step_m * np.repeat(np.arange(1, n_steps + 1, dtype=float), n_dirs)
        ring_dirs = np.tile(np.arange(n_dirs), n_steps)
        ahead = cfg.plane_ahead_m + cfg.plane_step_m * np.arange(cfg.planes, dtype=float)
        dist = np.tile(ring, cfg.planes)
        dirs = np.tile(ring_dirs, cfg.planes)
        offsets = np.empty((dist.size, 3))
        offsets[:, 0] = np.repeat(ahead, ring.size)
        offsets[:, 1] = dist * _DIRS_YZ[dirs, 0]
        offsets[:, 2] = dist * _DIRS_YZ[dirs, 1]
        for arr in (offsets, dirs, dist):
            arr.flags.writeable = False
        return cls(offsets, dirs, dist)

    def candidates(self, q_collision_W: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.int64], NDArray[np.float64]]:
        """(points, directions, distances) about the finite colliding point ``q_collision_W`` (3,), as :func:`escape_candidates`."""
        return q_collision_W + self.offsets_W, self.directions.copy(), self.distances_m.copy()


def free_with_margin(states: NDArray[np.int8], cfg: EscapeConfig) -> NDArray[np.bool_]:
    """Which candidates are usable: FREE, and so are their margins.

    The margin of a candidate is the ``margin_steps`` candidates beyond it (same plane
    and direction) and the same candidate in the ``margin_planes`` planes after its
    own.

    Parameters
    ----------
    states : (P * K * D,) int8
        :class:`CollisionState` of the candidates of :func:`escape_candidates`, in
        their layout order.
    cfg : EscapeConfig
        The layout (planes, reach, step, directions) and the margins.

    Returns
    -------
    (P * K * D,) bool
        Candidates whose margin would lie outside the layout are never usable with a
        margin: what lies there was not checked.
    """
    n_steps = int(np.floor(cfg.reach_m / cfg.step_m + 1e-9))
    st = np.asarray(states)
    if st.shape != (cfg.planes * n_steps * cfg.directions,):
        raise PerceptionError(f"states must be one per candidate ({cfg.planes * n_steps * cfg.directions}), got shape {st.shape}")
    return margin_kernel(st.astype(np.int8, copy=False), cfg.planes, n_steps, cfg.directions, cfg.margin_steps, cfg.margin_planes)


def rank_candidates(
    points_W: NDArray[np.float64],
    distances_m: NDArray[np.float64],
    cfg: EscapeConfig,
    goal_yz_m: ArrayLike | None = None,
    memory_W: NDArray[np.float64] | None = None,
) -> NDArray[np.int64]:
    """The order in which candidates are preferred (a permutation of their indices).

    Parameters
    ----------
    points_W : (N, 3) float
        Candidates from :func:`escape_candidates`, metres in F_W.
    distances_m : (N,) float
        Their in-plane distances from the collision point, metres.
    cfg : EscapeConfig
        ``goal_line_weight`` and ``memory_radius_m``.
    goal_yz_m : (2,) float, optional
        The goal line (y_g, z_g) in F_W, metres; without it, or with a zero weight,
        the closest candidate comes first (the thesis).
    memory_W : (M, 3) float, optional
        Escape points to stay away from, metres in F_W.

    Returns
    -------
    (N,) int
        Candidate indices, best first; a stable sort, so ties keep the layout order.
    """
    pts = np.asarray(points_W, dtype=float)
    dist = np.asarray(distances_m, dtype=float)
    if pts.ndim != 2 or pts.shape[1] != 3 or dist.shape != (pts.shape[0],):
        raise PerceptionError(f"points_W (N, 3) and distances_m (N,) must match, got {pts.shape} and {dist.shape}")
    weight, g_y, g_z = 0.0, 0.0, 0.0
    if goal_yz_m is not None and cfg.goal_line_weight > 0.0:
        g = np.asarray(goal_yz_m, dtype=float)
        if g.shape != (2,) or not np.isfinite(g).all():
            raise PerceptionError(f"goal_yz_m must be a finite 2-vector, got {goal_yz_m!r}")
        weight, g_y, g_z = float(cfg.goal_line_weight), float(g[0]), float(g[1])
    m = _NO_POINTS if memory_W is None or not len(memory_W) else np.asarray(memory_W, dtype=float).reshape(-1, 3)
    # a candidate near a remembered point goes behind every one that is not, in their
    # own order; rounding: equal distances computed along different paths must tie exactly
    return rank_kernel(pts, dist, weight, g_y, g_z, m, float(cfg.memory_radius_m) ** 2)


def find_escape(
    checker: CollisionChecker,
    frame: DepthFrame,
    q_collision_W: ArrayLike,
    cfg: EscapeConfig,
    goal_yz_m: ArrayLike | None = None,
    memory_W: NDArray[np.float64] | None = None,
) -> EscapeResult | None:
    """The best FREE escape point around a colliding point, or None within reach.

    Parameters
    ----------
    checker : CollisionChecker
    frame : DepthFrame
        The frame in which ``q_collision_W`` collides.
    q_collision_W : (3,) float
        The colliding point in F_W, metres.
    cfg : EscapeConfig
    goal_yz_m, memory_W : optional
        See :func:`rank_candidates`; without them the closest FREE candidate wins.

    Returns
    -------
    EscapeResult or None
        None when no candidate within ``reach_m`` is FREE with its margin
        (:func:`free_with_margin`; OUT_OF_VIEW candidates do not count: the camera
        cannot vouch for them).
    """
    pts, dirs, dist = escape_candidates(q_collision_W, cfg)
    order = rank_candidates(pts, dist, cfg, goal_yz_m, memory_W)
    free, checked = pick_free(checker, frame, pts, order, cfg, 1)
    if free.size == 0:
        return None
    k = int(free[0])
    return EscapeResult(point_W=pts[k].copy(), direction=EscapeDirection(int(dirs[k])), distance_m=float(dist[k]), checked=checked)


def pick_free(
    checker: CollisionChecker,
    frame: DepthFrame,
    points_W: NDArray[np.float64],
    order: NDArray[np.int64],
    cfg: EscapeConfig,
    count: int,
) -> tuple[NDArray[np.int64], int]:
    """The first ``count`` candidates in ``order`` that are FREE with their margins, and how many were checked.

    What ``order[free_with_margin(checker.check(frame, points_W), cfg)[order]][:count]``
    gives, but a candidate's shield is checked only when the walk along the ranking
    reaches it or a candidate whose margin holds it
    (:func:`app.perception.kernels.escape_pick_kernel`).

    Parameters
    ----------
    checker : CollisionChecker
    frame : DepthFrame
    points_W : (P * K * D, 3) float
        The candidates of :func:`escape_candidates`, metres in F_W.
    order : (P * K * D,) int
        Their ranking (:func:`rank_candidates`).
    cfg : EscapeConfig
        The layout and the margins.
    count : int
        How many to pick (>= 1).

    Returns
    -------
    (M,) int ndarray, int
        Candidate indices, best first (M <= ``count``; none when none is FREE with
        its margin), and the candidates whose shields were checked.
    """
    n_steps = int(np.floor(cfg.reach_m / cfg.step_m + 1e-9))
    n = cfg.planes * n_steps * cfg.directions
    pts = np.asarray(points_W, dtype=float)
    rank = np.asarray(order, dtype=np.int64)
    if pts.shape != (n, 3) or not np.isfinite(pts).all():
        raise PerceptionError(f"points_W must be the {n} finite candidates of the layout, got shape {pts.shape}")
    if count < 1:
        raise PerceptionError(f"count must be >= 1, got {count}")
    picks, checked = escape_pick_kernel(
        pts, rank.reshape(-1), int(count), cfg.planes, n_steps, cfg.directions, cfg.margin_steps, cfg.margin_planes, *checker.kernel_inputs(frame)
    )
    if checked < 0:
        raise PerceptionError(f"order must be a permutation of the {n} candidates")
    return picks, int(checked)
