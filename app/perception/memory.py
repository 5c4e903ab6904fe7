"""A short memory of the points the camera has seen, for what it no longer sees.

The shield check of :mod:`app.perception.collision` certifies free space inside the
pyramid from the camera to each shield square. Close to the vehicle that pyramid is
narrow: an obstacle beside the vehicle, seen a second ago from further back, is
outside the field of view now, and a rollout that turns or slides toward it is FREE
in the current image while the body sweeps through it. The thesis flies only what the
current frame shows; this memory keeps the returns of the last ``keep_s`` seconds of
frames that were planned with, one point per ``voxel_m`` cube, in F_W, and a rollout
sample nearer than ``radius_m`` to any of them is a collision (see
:func:`app.planning.patches.check_rollouts`).

A memory is a value: :meth:`PointMemory.add` returns a new one, so the planner's
step stays pure. Poses are the frames' own (the vehicle's estimate at capture): on a
real vehicle the memory is as good as the estimate's drift over ``keep_s``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from functools import cached_property

import numpy as np
from numpy.typing import ArrayLike, NDArray

from app.errors import PerceptionError
from app.perception.camera import DepthFrame
from app.perception.kernels import block_points_kernel, cell_keys_kernel, memory_add_kernel, nearest_within_kernel

__all__ = ["PointMemory", "first_intrusion", "frame_returns"]

# a search grid's cubes are larger than its bound by far more than rounding
_GRID_GROWTH = 1.0 + 1e-6
# voxel keys packed into one int64: 21 bits a component (+-1e6 voxels: +-100 km at 0.1 m)
_BITS = 21
_OFFSET = 1 << (_BITS - 1)
# no depths given: every return is added
_ALL = np.empty(0)
_ALL.flags.writeable = False


@dataclass(frozen=True, eq=False)
class PointMemory:
    """Points seen in recent frames, one per voxel, with the stamp of the newest sighting.

    Attributes
    ----------
    keep_s : float
        Frames older than this (from the newest) are forgotten, seconds.
    voxel_m : float
        Edge of the cubes points are merged in, metres.
    columns : int
        The image is cut into square blocks, this many across; each block's median
        depth is one point, on its centre pixel's ray.
    max_range_m : float
        Returns farther than this (optical depth) are not kept, metres.
    radius_m : float
        A trajectory sample nearer than this to a kept point is a collision, metres.
    points_W : (N, 3) ndarray
    stamps_s : (N,) ndarray
    """

    keep_s: float = 3.0
    voxel_m: float = 0.1
    columns: int = 80
    max_range_m: float = 3.0
    radius_m: float = 0.25
    points_W: NDArray[np.float64] = field(default_factory=lambda: np.empty((0, 3)))
    stamps_s: NDArray[np.float64] = field(default_factory=lambda: np.empty(0))

    def __post_init__(self) -> None:
        positive = (self.keep_s, self.voxel_m, self.max_range_m, self.radius_m)
        if not (all(x > 0 for x in positive) and self.columns >= 1):
            raise PerceptionError("point memory needs keep_s, voxel_m, max_range_m, radius_m > 0 and columns >= 1")

    def __len__(self) -> int:
        return int(self.points_W.shape[0])

    def add(self, frame: DepthFrame) -> "PointMemory":
        """This memory with ``frame``'s valid returns added and stale ones dropped."""
        return self.add_returns(frame_returns(frame, self.columns, self.max_range_m)[0], frame.stamp_s)

    def add_returns(
        self, new: NDArray[np.float64], stamp_s: float, depth_m: NDArray[np.float64] | None = None
    ) -> "PointMemory":
        """This memory with the returns ``new`` (N, 3, F_W, metres) of a frame at ``stamp_s`` added.

        ``new`` is what :func:`frame_returns` gives for this memory's ``columns``;
        with their optical depths ``depth_m`` (N,), metres, only those at most
        ``max_range_m`` are added (without, all of them). Returns older than
        ``keep_s`` before ``stamp_s`` are dropped.
        """
        t = float(stamp_s)
        if not math.isfinite(t):
            raise PerceptionError(f"frame stamp must be finite, got {stamp_s!r}")
        pts = np.asarray(new, dtype=np.float64)
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise PerceptionError(f"returns must be an (N, 3) array, got shape {pts.shape}")
        depth = _ALL if depth_m is None else np.asarray(depth_m, dtype=np.float64)
        if depth_m is not None and depth.shape != (pts.shape[0],):
            raise PerceptionError(f"depth_m must hold one depth per return ({pts.shape[0]}), got shape {depth.shape}")
        # the first of each voxel, the new frame's points first, so the newest stays;
        # and the search grid of the radius (:meth:`grid`), merged in the same pass
        cell = self.radius_m * _GRID_GROWTH
        keys, order, cubes = self._index
        kept, stamps, keys, order, cubes, grid_pts, ok = memory_add_kernel(
            pts, depth, self.max_range_m, self.points_W, self.stamps_s, keys, order, cubes, t, self.keep_s, self.voxel_m, cell
        )
        if not ok:
            raise PerceptionError("point memory: a return lies too far from the origin to index")
        # a new value with the settings checked already: no second validation
        out = object.__new__(PointMemory)
        out.__dict__.update({name: self.__dict__[name] for name in _SETTINGS})
        out.__dict__.update(points_W=kept, stamps_s=stamps, _index=(keys, order, cubes))
        out._grids[float(self.radius_m)] = (cell, grid_pts, cubes)
        return out

    @cached_property
    def _index(self) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.int64]]:
        """(voxel keys, the radius grid's order, its cube keys) of the points, what :meth:`add_returns` merges with.

        A memory made by :meth:`add_returns` carries it; one given its points gets it
        here.
        """
        p = self.points_W
        if p.shape[0] == 0:
            return _NO_INDEX
        k = np.floor(p / self.voxel_m) + _OFFSET
        if not (float(k.min()) >= 0.0 and float(k.max()) < float(1 << _BITS)):
            raise PerceptionError("point memory: a kept point lies too far from the origin to index")
        k = k.astype(np.int64)
        keys = (k[:, 0] << (2 * _BITS)) | (k[:, 1] << _BITS) | k[:, 2]
        cubes = cell_keys_kernel(p, self.radius_m * _GRID_GROWTH)
        order = np.argsort(cubes, kind="stable")
        return keys, order, cubes[order]

    @cached_property
    def _grids(self) -> dict[float, tuple[float, NDArray[np.float64], NDArray[np.int64]]]:
        # per search bound: (cube side, points sorted by cube, their cube keys)
        return {}

    def grid(self, upper_m: float) -> tuple[float, NDArray[np.float64], NDArray[np.int64]]:
        """(cube side, points sorted by cube, their cube keys) of the search within ``upper_m``.

        The cubes are larger than the bound by far more than rounding, so a point
        nearer than it is never more than one cube away on any axis
        (:func:`app.perception.kernels.nearest_within_kernel`). Built once per memory
        and bound.
        """
        upper = float(upper_m)
        grid = self._grids.get(upper)
        if grid is None:
            cell = upper * _GRID_GROWTH
            keys = cell_keys_kernel(self.points_W, cell)
            order = np.argsort(keys, kind="stable")
            grid = self._grids[upper] = (cell, np.ascontiguousarray(self.points_W[order]), keys[order])
        return grid

    def distance(self, q_W: ArrayLike, upper_m: float) -> NDArray[np.float64]:
        """Distance (M,) from each query point (M, 3) to the nearest point kept, metres.

        ``inf`` where none is nearer than ``upper_m`` (the search stops there). The
        points are hashed into cubes a little larger than ``upper_m`` (once per
        memory and bound), so a query looks at the 27 cubes around its own.
        """
        q = np.asarray(q_W, dtype=float)
        if q.ndim != 2 or q.shape[1] != 3 or not np.isfinite(q).all():
            raise PerceptionError(f"q_W must be a finite (M, 3) array, got shape {q.shape}")
        upper = float(upper_m)
        if not upper > 0:
            raise PerceptionError(f"upper_m must be > 0, got {upper_m!r}")
        if len(self) == 0 or q.shape[0] == 0:
            return np.full(q.shape[0], np.inf)
        cell, pts, keys = self.grid(upper)
        return nearest_within_kernel(q, pts, keys, cell, upper)


# the fields that are settings (the rest are the points and their stamps)
_SETTINGS = tuple(f.name for f in fields(PointMemory) if f.name not in ("points_W", "stamps_s"))


def _no_keys() -> NDArray[np.int64]:
    a = np.empty(0, dtype=np.int64)
    a.flags.writeable = False
    return a


_NO_INDEX = (_no_keys(), _no_keys(), _no_keys())


def frame_returns(
    frame: DepthFrame, columns: int, max_range_m: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """One return per image block of ``frame``: points (N, 3) in F_W and optical depths (N,), metres.

    The image is cut into square blocks, ``columns`` across; each block's point is
    the median of a 3 x 3 lattice of its pixels (holes, invalid and too-near pixels
    as far) on its centre pixel's ray, kept when that optical depth is at most
    ``max_range_m`` (and the camera's range).
    """
    cam = frame.camera
    b = max(1, cam.width_px // columns)  # block edge, pixels
    h, w = cam.height_px // b, cam.width_px // b
    if h == 0 or w == 0:
        raise PerceptionError(f"{columns} columns do not fit a {cam.width_px}x{cam.height_px} image")
    # the median of a lattice, which no single wild pixel moves and which cuts the
    # stereo noise by about 2.4
    g = max(1, b // 3) if b >= 3 else 0
    R_WC, p_WC_W = cam.camera_pose_W(frame.R_WB, frame.p_WB_W)
    return block_points_kernel(
        np.asarray(frame.depth_m, dtype=np.float32),
        b,
        h,
        w,
        g,
        b // 2 - g,
        float(cam.min_range_m),
        float(min(cam.max_range_m, max_range_m)),
        float(cam.fx_px),
        float(cam.fy_px),
        float(cam.cx_px),
        float(cam.cy_px),
        np.asarray(R_WC, dtype=np.float64),
        np.asarray(p_WC_W, dtype=np.float64),
    )


def first_intrusion(d_m: NDArray[np.float64], radius_m: float) -> int | None:
    """Index of the first sample of a path that comes too near a remembered point.

    ``d_m`` (N,) holds each sample's distance to the nearest kept point
    (:meth:`PointMemory.distance`); sample k >= 1 intrudes when it is nearer than
    ``radius_m`` and nearer than sample 0 is (a path that starts close to an obstacle
    may still move away from it). None when none does.
    """
    hit = np.flatnonzero(d_m[1:] < min(radius_m, float(d_m[0]))) + 1
    return int(hit[0]) if hit.size else None
