"""A map of what the flight has seen, and the shortest way over it to the goal plane.

The escape search of section 3.3 is local: it looks for a way round the obstacle in
front, in the current frame. In front of a cluster of obstacles whose gaps are about
the shield's width it finds nothing, or gaps that lead into pockets, frame after
frame (the stuck case of thesis Fig. 5.13, which more directions and planes, a yaw
scan and back-outs make rarer but do not remove). Here every depth return near the
goal's altitude is kept for the whole flight in a 2-D grid (:class:`SeenMap`), and
:func:`find_route` finds the shortest 8-connected way from the vehicle to the goal
plane x = x_g around the seen returns grown by ``inflate_m``, counting unseen space as
free (the optimistic assumption of D* and of PX4-Avoidance's global planner). The
GOAL law then aims at the route's aim point: the goal itself when the straight line
to it is clear over the grid, else the farthest point of the route, up to
``lookahead_m`` along it, that is in straight sight of the vehicle. Everything flown
is still checked against the depth image and the point memory: the route only
chooses where the GOAL law goes.

The grid spans the vehicle and the goal and ``margin_m`` around them, so a route
never leaves that box. The shortest way is an A* search from the vehicle's cell
that leaves the grid through any free cell of the goal plane x = x_g, at
``lateral_weight`` times that cell's distance from the goal line, so the route ends
where on the plane is cheapest (:func:`app.planning.kernels.route_search_kernel`,
compiled). Written by hand, not :func:`scipy.sparse.csgraph.dijkstra`: that has
no target to stop at, so it found every cell's distance from the plane, on a sparse
matrix of the grid built at each search (8-14 ms over the 38,400 cells of a 32 m x
12 m grid, the largest single cost of a plan cycle in flight); the search toward
one start expands only the cells that can lie on a shortest way.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from typing import ClassVar

import numpy as np
from numpy.typing import NDArray
from scipy import ndimage

from app.config import RouteConfig
from app.errors import PlanningError
from app.planning.kernels import (
    grow_cells_kernel,
    in_sight_kernel,
    route_search_kernel,
    seen_add_kernel,
    seen_distance_kernel,
    segment_clear,
)

__all__ = ["Route", "SeenMap", "climb_limited", "find_route"]

# cell keys packed into one int64: 31 bits a component (+-1e9 cells)
_BITS = 31
_OFFSET = 1 << (_BITS - 1)
# no depths given: every return is mapped
_ALL = np.empty(0)
_ALL.flags.writeable = False
# at most this many cells in the route's grid (a 60 m x 60 m box at 0.1 m)
_MAX_CELLS = 360_000


@dataclass(frozen=True, eq=False)
class SeenMap:
    """The grid cells in which a return near the mapped altitude has been seen.

    A value: :meth:`add` returns a new map.

    Attributes
    ----------
    cell_m : float
        Edge of the square cells, metres.
    z_m : float
        The altitude mapped (the goal's), metres in F_W.
    band_m : float
        Returns within this of ``z_m`` are mapped, metres.
    keys : (N,) int64 ndarray
        The occupied cells, packed and sorted.
    """

    cell_m: float
    z_m: float
    band_m: float
    keys: NDArray[np.int64] = field(default_factory=lambda: np.empty(0, dtype=np.int64))

    # how a cell's indices are packed into a key (for the compiled searches)
    KEY_BITS: ClassVar[int] = _BITS
    KEY_OFFSET: ClassVar[int] = _OFFSET

    def __post_init__(self) -> None:
        if not (self.cell_m > 0 and self.band_m > 0 and math.isfinite(self.z_m)):
            raise PlanningError("seen map needs cell_m > 0, band_m > 0 and a finite altitude")

    def __len__(self) -> int:
        return int(self.keys.shape[0])

    def add(
        self, points_W: NDArray[np.float64], depth_m: NDArray[np.float64] | None = None, max_depth_m: float = math.inf
    ) -> "SeenMap":
        """This map with the returns ``points_W`` (N, 3, metres in F_W) in the band added.

        With their optical depths ``depth_m`` (N,), metres, only those at most
        ``max_depth_m`` are (without, all of them).
        """
        p = np.asarray(points_W, dtype=float).reshape(-1, 3)
        depth = _ALL if depth_m is None else np.asarray(depth_m, dtype=float)
        if depth_m is not None and depth.shape != (p.shape[0],):
            raise PlanningError(f"depth_m must hold one depth per return ({p.shape[0]}), got shape {depth.shape}")
        merged, ok = seen_add_kernel(p, depth, float(max_depth_m), self.keys, self.cell_m, self.z_m, self.band_m, _BITS, _OFFSET)
        if not ok:
            raise PlanningError("seen map: a return lies too far from the origin to index")
        if merged.shape[0] == self.keys.shape[0]:
            return self
        return replace(self, keys=merged)

    def distance_xy(self, q_W: NDArray[np.float64], upper_m: float) -> NDArray[np.float64]:
        """Horizontal distance (M,) from each point (M, 3) to the nearest occupied cell's centre, metres.

        ``inf`` where no cell centre is nearer than ``upper_m``, and for points outside
        the mapped band (``|z - z_m| > band_m``): the map says nothing there. Each
        point looks up the cells of the square of half side ``upper_m`` around it in
        the sorted keys, a row of the square a search (compiled,
        :func:`app.planning.kernels.seen_distance_kernel`).
        """
        q = np.ascontiguousarray(np.asarray(q_W, dtype=float).reshape(-1, 3))
        if not upper_m > 0:
            raise PlanningError(f"upper_m must be > 0, got {upper_m!r}")
        if not np.isfinite(q).all():
            raise PlanningError("seen map: query points must be finite")
        return seen_distance_kernel(q, self.keys, self.cell_m, self.z_m, self.band_m, float(upper_m), _BITS, _OFFSET)

    def cells(self) -> NDArray[np.int64]:
        """The occupied cells as (N, 2) indices ``floor(xy / cell_m)``."""
        return np.stack([(self.keys >> _BITS) - _OFFSET, (self.keys & ((1 << _BITS) - 1)) - _OFFSET], axis=1)


@dataclass(frozen=True, eq=False)
class Route:
    """The way found to the goal plane.

    Attributes
    ----------
    path_W : (M, 2) ndarray
        From the vehicle to the goal plane, x-y in F_W, metres (one point a cell).
    length_m : float
        The route's length plus its lateral cost on the plane, metres.
    aim_W : (3,) ndarray
        Where the GOAL law aims, metres in F_W: at the goal's altitude, or as near
        to it as ``max_climb_deg`` from the start allows.
    direct : bool
        The goal is in straight sight: the aim is the goal.
    """

    path_W: NDArray[np.float64]
    length_m: float
    aim_W: NDArray[np.float64]
    direct: bool


def find_route(
    seen: SeenMap,
    p_W: NDArray[np.float64],
    goal_W: NDArray[np.float64],
    cfg: RouteConfig,
) -> Route | None:
    """The shortest way from ``p_W`` to the goal plane x = ``goal_W[0]`` around ``seen``.

    Parameters
    ----------
    seen : SeenMap
    p_W : (3,) ndarray
        Where the route starts (the planned state), metres in F_W.
    goal_W : (3,) ndarray
        The goal aim point; its x is the goal plane, its y the goal line, metres.
    cfg : RouteConfig

    Returns
    -------
    Route or None
        None when no free way to the plane is left in the grid (the caller aims at
        the goal). A start inside a grown return starts from the nearest free cell.
    """
    c = float(seen.cell_m)
    p = np.asarray(p_W, dtype=float)[:2]
    g = np.asarray(goal_W, dtype=float)
    m = float(cfg.margin_m)
    x0, x1 = min(p[0], g[0]) - m, max(p[0], g[0]) + m
    y0, y1 = min(p[1], g[1]) - m, max(p[1], g[1]) + m
    nx, ny = int(math.ceil((x1 - x0) / c)), int(math.ceil((y1 - y0) / c))
    if nx * ny > _MAX_CELLS:
        raise PlanningError(
            f"route grid of {nx} x {ny} cells is too large: the vehicle is {abs(p[0] - g[0]):.0f} m from the goal; "
            "raise planner.route.cell_m"
        )
    if len(seen):
        ij = seen.cells()
        jj = ij[:, 0] - int(math.floor(x0 / c))
        ii = ij[:, 1] - int(math.floor(y0 / c))
        # the grid's cells are offset from the map's by x0 mod c: at most one cell, within the inflation
        inside = (ii >= 0) & (ii < ny) & (jj >= 0) & (jj < nx)
        blocked = grow_cells_kernel(ii[inside], jj[inside], ny, nx, c, float(cfg.inflate_m))
    else:
        blocked = np.zeros((ny, nx), dtype=bool)
    free = ~blocked
    if not free.any():
        return None

    def cell_of(xy: NDArray[np.float64]) -> tuple[int, int]:
        j = min(max(int(math.floor((xy[0] - x0) / c)), 0), nx - 1)
        i = min(max(int(math.floor((xy[1] - y0) / c)), 0), ny - 1)
        return i, j

    si, sj = cell_of(p)
    if blocked[si, sj]:
        # inside a grown return (the shield check allows closer than the inflation):
        # start from the nearest free cell
        _, (ni, nj) = ndimage.distance_transform_edt(blocked, return_indices=True)
        si, sj = int(ni[si, sj]), int(nj[si, sj])
    # the goal plane: the first column whose centre is at or past x_g, left from
    # each free cell at its lateral cost (at least 1e-9, as when those cells were
    # joined by edges of a sparse matrix, where a zero weight is no edge)
    jg = min(max(int(math.ceil((g[0] - x0) / c - 0.5)), 0), nx - 1)
    yc = y0 + (np.arange(ny) + 0.5) * c
    exit_cost = np.where(free[:, jg], 1e-9 + cfg.lateral_weight * np.abs(yc - g[1]), np.inf)
    total, cells = route_search_kernel(free, si, sj, jg, exit_cost, c)
    if not math.isfinite(total):
        return None
    path = np.stack([x0 + (cells % nx + 0.5) * c, y0 + (cells // nx + 0.5) * c], axis=1)
    path = np.vstack([p, path])
    length = total + float(np.hypot(*(path[1] - p)))

    skip = cfg.inflate_m + c
    goal_xy = g[:2]
    if segment_clear(blocked, x0, y0, c, float(p[0]), float(p[1]), float(goal_xy[0]), float(goal_xy[1]), skip):
        aim, direct = goal_xy, True
    else:
        # the farthest point of the route, up to lookahead_m along it, in straight sight
        along = np.concatenate([[0.0], np.cumsum(np.hypot(*np.diff(path, axis=0).T))])
        k_end = int(np.searchsorted(along, cfg.lookahead_m, side="right"))
        last = in_sight_kernel(blocked, x0, y0, c, p, path, k_end, skip)
        aim, direct = path[min(last, len(path) - 1)], False
    # why the climb is limited: a vehicle that escaped low toward an aim a metre
    # ahead at the goal's altitude asks rollouts steeper than the camera's vertical
    # field of view; they are all OUT_OF_VIEW, and it stays blocked where it is
    return Route(
        path_W=path,
        length_m=length,
        aim_W=climb_limited(np.asarray(p_W, dtype=float), np.array([aim[0], aim[1], g[2]]), cfg.max_climb_deg),
        direct=direct,
    )


def climb_limited(p_W: NDArray[np.float64], aim_W: NDArray[np.float64], max_climb_deg: float) -> NDArray[np.float64]:
    """``aim_W`` with its altitude moved toward ``p_W``'s until it is no steeper than ``max_climb_deg`` from it."""
    rise = float(np.hypot(aim_W[0] - p_W[0], aim_W[1] - p_W[1])) * math.tan(math.radians(max_climb_deg))
    z0 = float(p_W[2])
    return np.array([aim_W[0], aim_W[1], z0 + float(np.clip(aim_W[2] - z0, -rise, rise))])
