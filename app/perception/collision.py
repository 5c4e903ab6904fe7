"""Collision state P(q) of a query point from one depth image (thesis section 3.2).

The shield
----------
For a query point q in F_W the shield s(q) is the square in the world y-z plane at
``x = q_x + psi_x`` with half sizes ``psi_y`` (along y) and ``psi_z`` (along z). With
``ShieldConfig.facing = HEADING`` it is the same square in the shield frame F_S, F_W
turned about z by the yaw psi (eq. 2.1) of the pose the frame was captured at:
normal ``n = R_WS e_x``, at ``q + psi_x n``, half sizes along ``R_WS e_y`` and z
(:func:`shield_rotation_WS`; F_S = F_W for WORLD_X). It is moved into the camera frame with the pose the frame was captured at
(:meth:`CameraModel.world_to_camera`) and projected with eq. 3.1; its image is a convex
quadrilateral for any pose that keeps it in front of the camera.

The widened shield
------------------
The square checks the rays from the camera through it, up to its plane. For a point
straight ahead those rays enclose the body around the point, but for a point far off
the optical axis, seen obliquely, they pass on the inner side of it: the outer side of
the body is in rays the square never checks, and an obstacle there passes. With
``ShieldConfig.cover_radius_m`` = r > 0 each point's square is widened, side by side,
to a rectangle ``y in [y_lo, y_hi], z in [z_lo, z_hi]`` about the point in F_S, just
enough that the camera's view through it (the pyramid from the camera to it) contains
the sphere of radius r about the point (:func:`shield_extents`). Each face of that
pyramid contains one axis of the shield, so it is a tangent condition in a plane: in
the plane of F_S's x and y, with the point at depth h and offset l from the camera,
``y_hi = max(psi_y, (h + psi_x) tan(atan2(l, h) + asin(r / d)) - l)`` (d the distance)
and likewise below and along z. When no finite shield shows the sphere whole (it
reaches the camera's plane) the point is OUT_OF_VIEW. With the default sizes and the
body's 0.17 m the square already contains the sphere beyond about 0.6 m ahead of the
camera; the default r, 0.22 m (the body and 5 cm beside it for the autopilot's
tracking), widens it sideways within about 0.55 m and vertically within about 1.9 m,
by 3 cm at 1 m. r = 0 is the thesis's square. Everything below speaks of "the
square" for that rectangle.

Definition (the one the dense reference in :mod:`app.perception.reference` reads
literally, and the one this module computes exactly):

* ``OUT_OF_VIEW`` if any corner of the shield lies outside the trusted view volume:
  optical depth ``z_C`` outside ``[min_range_m, max_range_m]`` (behind the camera, too
  near to be measured, or beyond the trusted range) or projected outside the image
  area ``u in [-0.5, W - 0.5], v in [-0.5, H - 0.5]``. The volume is convex, so the
  four corners decide for the whole square.
* A pixel is *covered* when the ray through its centre hits the shield square
  (boundary included); equivalently its centre lies in the projected quadrilateral.
  ``z_T(r)`` is the optical depth of that hit point: it varies across the shield when
  the vehicle is tilted or yawed, and is used exactly, pixel by pixel.
* ``FREE`` iff every covered pixel has ``D(r) > z_T(r)``; ``COLLISION`` otherwise.
  A shield that covers no pixel centre at all (smaller than a pixel) is vacuously FREE;
  with the thesis's shield sizes and a 12 m range this cannot occur.

Depth policy (``effective_depth``)
----------------------------------
* NaN, 0, negative values and -inf are *holes* (stereo matching failures). A hole takes
  the smallest valid depth among the pixels within ``ShieldConfig.hole_fill_px`` (a min
  filter, so a hole in a wall gets the wall's depth, never the depth behind it); a hole
  with no valid pixel in that window is an obstacle at the lens (depth 0). So holes can
  never make a wall look free.
* ``0 < D < min_range_m`` is a *too-near* return: something is closer than the camera
  can measure. It is an obstacle at the lens (depth 0) and also fills neighbouring holes.
* ``D > max_range_m`` (and +inf) means nothing was seen within the trusted range: the
  ray is free up to it (stored as +inf). Shields beyond the range are OUT_OF_VIEW, so
  such a pixel never vouches for space the camera did not observe.

The fast path
-------------
The tilted, pixel-varying comparison ``D(r) > z_T(r)`` is rewritten exactly as one
threshold per shield: the shield is the plane ``x = x_s`` of F_S, and the ray of pixel r
reaches x ``p_WC_x + D(r) g(r)`` in F_S (``g`` the F_S-x component of the ray), so the
pixel is clear iff that reach exceeds ``x_s`` (see :class:`PreparedFrame`). Per frame
(:meth:`CollisionChecker.prepare`, one pass over the image): the reach image, a 2-D
sparse table of its minima over the square runs of its ``block_px`` blocks, and 1-D
sparse tables over each row's blocks of 8 pixels.
Per shield, in one compiled pass over the N points (:mod:`app.perception.kernels`):

1. a certificate from four look-ups (a few more for a box that is not square):
   FREE when the minimum over the blocks covering the quad's bounding box clears the
   threshold;
2. the rest row by row, each pixel row of the quad being one interval of pixel centres
   whose minimum is two look-ups and the few pixels at its ends short of whole
   blocks (stopping at the first row that proves COLLISION);
3. shields within floating-point noise (relative 1e-6) of a tie, or seen by a camera
   looking across world x, pixel by pixel with the reference's own test.

The answer is exact, equal to :mod:`app.perception.reference` point for point (the
property tests check this on random poses, cameras, scenes and corrupted depth); no
stage is conservative. Note the thesis's shield lies in the world y-z plane: a vehicle
yawed near 90 degrees sees it edge-on, where it covers few or no pixel centres (and
counts FREE): a yawing vehicle must use the HEADING shield, which always faces it.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from app.config import ShieldConfig, ShieldFacing
from app.errors import DepthFrameError, PerceptionError
from app.frames import euler_zxy_from_R, rot_z
from app.perception.camera import CameraModel, DepthFrame
from app.perception.kernels import (
    N_PARAMS,
    P_A_CW,
    P_B_C,
    P_CAM,
    P_COVER,
    P_P_WC,
    P_PSI,
    P_R_SW,
    P_R_WC,
    P_SIGN,
    ROW_BLOCK_PX,
    check_kernel,
    cover_extent,
    depth_policy_kernel,
    hole_fill_kernel,
    hole_work_kernel,
    reach_tables_kernel,
)

__all__ = [
    "CollisionState",
    "CollisionChecker",
    "NEAR_DEPTH",
    "NEAR_NONE",
    "NEAR_SPHERE",
    "PreparedFrame",
    "View",
    "effective_depth",
    "first_collision",
    "near_field_depth_m",
    "shield_corners_W",
    "shield_extents",
    "shield_rotation_WS",
    "shield_view_state",
]

# :meth:`CollisionChecker.near_field_kind`: not near, near by the depth of the square's
# plane, near only by the body sphere beside the view's edge
NEAR_NONE, NEAR_DEPTH, NEAR_SPHERE = 0, 1, 2

# the near field's edge angles are at least this fraction of the level body's
_NEAR_TILT_FRACTION = 0.5

# relative margin of the certificates: a shield is decided without its pixels only when
# the depth comparison holds by more than floating-point noise
_REL_EPS = 1e-6
# pixel margin for "this image point is inside the projected quad"
_PX_EPS = 1e-6


# numpy reduces a short last axis slowly; these fold it with elementwise ufuncs
def _fold_last(f: np.ufunc, a: NDArray) -> NDArray:
    out = f(a[..., 0], a[..., 1])
    for k in range(2, a.shape[-1]):
        f(out, a[..., k], out=out)
    return out


class CollisionState(enum.IntEnum):
    """P(q): the collision state of a query point (stored as int8 in batch results)."""

    FREE = 0
    COLLISION = 1
    OUT_OF_VIEW = 2


def first_collision(states: ArrayLike) -> int | None:
    """Index of the first COLLISION in a batch result, or None if there is none.

    Parameters
    ----------
    states : (N,) int array
        :class:`CollisionState` values, as returned by :meth:`CollisionChecker.check`.
    """
    s = np.asarray(states)
    if s.ndim != 1:
        raise PerceptionError(f"states must be a 1-D array, got shape {s.shape}")
    idx = np.flatnonzero(s == CollisionState.COLLISION)
    return int(idx[0]) if idx.size else None


def effective_depth(depth_m: NDArray[np.float32], camera: CameraModel, hole_fill_px: int) -> NDArray[np.float32]:
    """Apply the depth policy of this module (holes, too-near, beyond range).

    Parameters
    ----------
    depth_m : (H, W) float32
        Raw depth along optical z, metres; holes as NaN or 0.
    camera : CameraModel
        Gives ``min_range_m`` and ``max_range_m``.
    hole_fill_px : int
        Radius in pixels of the min filter that fills holes (0: holes are obstacles).

    Returns
    -------
    (H, W) float32
        Depth in metres to compare against shield depths: 0 for obstacles at the lens,
        +inf for rays free up to the trusted range.
    """
    d = np.ascontiguousarray(depth_m, dtype=np.float32)
    if d.ndim != 2:
        raise PerceptionError(f"depth image must be 2-D, got shape {d.shape}")
    out, holes = depth_policy_kernel(d, np.float32(camera.min_range_m), np.float32(camera.max_range_m))
    if holes and hole_fill_px > 0:
        # +inf of free rays must stay distinguishable from "no valid neighbour"
        far = np.float32(np.finfo(np.float32).max)
        work = hole_work_kernel(d, out, far)
        k = 2 * hole_fill_px + 1
        filled = cv2.erode(
            work,
            np.ones((k, k), np.uint8),
            borderType=cv2.BORDER_CONSTANT,
            borderValue=float("inf"),
        )
        hole_fill_kernel(out, work, filled, far)
    return out


def shield_rotation_WS(shield: ShieldConfig, R_WB: ArrayLike) -> NDArray[np.float64]:
    """Orientation R_WS of the shield frame F_S in F_W for a frame captured at ``R_WB``.

    Identity for ``ShieldFacing.WORLD_X`` (the thesis); ``R_z(psi)`` with psi the yaw
    of eq. 2.1 of ``R_WB`` for ``ShieldFacing.HEADING``.

    Parameters
    ----------
    shield : ShieldConfig
    R_WB : (3, 3) float
        Body attitude at capture.

    Returns
    -------
    (3, 3) float
        Rotation F_S -> F_W; the shield square lies in the y-z plane of F_S.
    """
    if shield.facing is ShieldFacing.WORLD_X:
        return np.eye(3)
    if shield.facing is ShieldFacing.HEADING:
        return rot_z(euler_zxy_from_R(R_WB)[2])
    raise PerceptionError(f"unknown shield facing {shield.facing!r}")


def shield_extents(
    q_W: NDArray[np.float64], shield: ShieldConfig, R_WS: NDArray[np.float64], p_WC_W: NDArray[np.float64]
) -> NDArray[np.float64]:
    """Side extents of s(q) about q, along the shield frame's y and z axes.

    ``(-psi_y, psi_y, -psi_z, psi_z)`` for the thesis's square; with
    ``shield.cover_radius_m`` > 0, widened per point until the view from the camera
    at ``p_WC_W`` through the shield contains the sphere of that radius about q
    (:func:`app.perception.kernels.cover_extent`), NaN where no shield can.

    Parameters
    ----------
    q_W : (N, 3) float
        Query points in F_W, metres.
    R_WS : (3, 3) float
        Shield frame (:func:`shield_rotation_WS`).
    p_WC_W : (3,) float
        Camera origin in F_W at capture, metres.

    Returns
    -------
    (N, 4) float
        ``y_lo, y_hi, z_lo, z_hi`` in metres.
    """
    q = np.asarray(q_W, dtype=float).reshape(-1, 3)
    out = np.tile([-shield.psi_y_m, shield.psi_y_m, -shield.psi_z_m, shield.psi_z_m], (q.shape[0], 1))
    r = shield.cover_radius_m
    if r > 0.0:
        rel_S = (q - np.asarray(p_WC_W, dtype=float)) @ np.asarray(R_WS, dtype=float)
        for i, (h, ly, lz) in enumerate(rel_S.tolist()):
            out[i, :2] = cover_extent(h, ly, shield.psi_x_m, shield.psi_y_m, r)
            out[i, 2:] = cover_extent(h, lz, shield.psi_x_m, shield.psi_z_m, r)
    return out


def shield_corners_W(
    q_W: NDArray[np.float64],
    shield: ShieldConfig,
    R_WS: NDArray[np.float64] | None = None,
    p_WC_W: NDArray[np.float64] | None = None,
) -> NDArray[np.float64]:
    """The four corners of s(q) in F_W, in order around the square.

    Parameters
    ----------
    q_W : (N, 3) float
        Query points in F_W, metres.
    R_WS : (3, 3) float, optional
        Shield frame (:func:`shield_rotation_WS`); identity (the thesis) by default.
    p_WC_W : (3,) float, optional
        Camera origin at capture, which a widened shield (``cover_radius_m`` > 0)
        needs (:func:`shield_extents`); without it the thesis's square.

    Returns
    -------
    (N, 4, 3) float
        Corners (left-top, right-top, right-bottom, left-bottom as seen from behind),
        metres in F_W; NaN where a widened shield cannot show the body whole.
    """
    q = np.asarray(q_W, dtype=float)
    R = np.eye(3) if R_WS is None else np.asarray(R_WS, dtype=float)
    if p_WC_W is None:
        shield = shield.model_copy(update={"cover_radius_m": 0.0})
        p_WC_W = np.zeros(3)
    e = shield_extents(q, shield, R, p_WC_W)  # (N, 4): y_lo, y_hi, z_lo, z_hi
    offs_S = np.empty((q.shape[0], 4, 3))
    offs_S[..., 0] = shield.psi_x_m
    offs_S[:, :, 1] = e[:, [1, 0, 0, 1]]
    offs_S[:, :, 2] = e[:, [3, 3, 2, 2]]
    return q[:, None, :] + offs_S @ R.T


def shield_view_state(
    corners_C: NDArray[np.float64], camera: CameraModel
) -> tuple[NDArray[np.bool_], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Which shields lie inside the trusted view volume, and their projected corners.

    Parameters
    ----------
    corners_C : (N, 4, 3) float
        Shield corners in F_C, metres.

    Returns
    -------
    in_view : (N,) bool
        All four corners within ``[min_range_m, max_range_m]`` in optical depth and
        projected inside the image area.
    u, v : (N, 4) float
        Projected corners in pixels (eq. 3.1); meaningless where not ``in_view``.
    lo, hi : (3, N) float
        Minimum and maximum over the corners of u, v and z_C.
    """
    uvz = np.empty((3,) + corners_C.shape[:2])
    z = corners_C[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        np.divide(corners_C[..., 0], z, out=uvz[0])
        np.divide(corners_C[..., 1], z, out=uvz[1])
    uvz[0] *= camera.fx_px  # eq. 3.1
    uvz[0] += camera.cx_px
    uvz[1] *= camera.fy_px
    uvz[1] += camera.cy_px
    uvz[2] = z
    lo = _fold_last(np.minimum, uvz)
    hi = _fold_last(np.maximum, uvz)
    bound_lo = np.array([-0.5, -0.5, camera.min_range_m])[:, None]
    bound_hi = np.array([camera.width_px - 0.5, camera.height_px - 0.5, camera.max_range_m])[:, None]
    with np.errstate(invalid="ignore"):
        ok = (lo >= bound_lo) & (hi <= bound_hi)  # (3, N); NaN fails
    in_view = ok[0] & ok[1] & ok[2]
    return in_view, uvz[0], uvz[1], lo, hi


def near_field_depth_m(camera: CameraModel, shield: ShieldConfig, R_WB: NDArray[np.float64]) -> float:
    """Optical depth nearer than which the shield around the vehicle cannot be seen whole.

    For a shield straight ahead of the body (its centre on the body's y and z), the
    camera sees it whole only beyond ``(psi + |camera offset|) / tan(half fov - tilt)``
    along each image axis, where the tilt is the angle between the optical axis and
    F_W's x axis (pitch for the vertical, yaw for the horizontal) at capture; a widened
    shield (``cover_radius_m``) only where the body sphere lies inside the view. Nearer,
    every such shield is OUT_OF_VIEW whatever the scene, so the first samples of a
    rollout that starts at the vehicle (hover, take-off) always are.

    Parameters
    ----------
    camera : CameraModel
    shield : ShieldConfig
    R_WB : (3, 3) ndarray
        Body attitude at capture.

    Returns
    -------
    float
        Depth along the optical axis, metres.
    """
    return _near_depth(camera, shield, _view_edges(camera, shield, R_WB), shield.cover_radius_m)


def _near_depth(camera: CameraModel, shield: ShieldConfig, edges: tuple[float, float], r: float) -> float:
    """:func:`near_field_depth_m` for the view edges ``edges`` and the cover radius ``r``."""
    ang_h, ang_v = edges
    off = camera.p_BC_B
    near = max(
        (shield.psi_y_m + abs(off[1])) / math.tan(ang_h),
        (shield.psi_z_m + abs(off[2])) / math.tan(ang_v),
        camera.min_range_m,
    )
    if r > 0.0:
        # a widened shield shows the body sphere whole once the sphere is inside the
        # view's edge at angle a: its centre, |offset| aside, at depth h with
        # h sin a - |offset| cos a >= r; the shield plane lies psi_x beyond
        for a, o in ((ang_h, abs(off[1])), (ang_v, abs(off[2]))):
            near = max(near, shield.psi_x_m + (r + o * math.cos(a)) / math.sin(a))
    return float(near)


def _view_edges(
    camera: CameraModel, shield: ShieldConfig, R_WB: NDArray[np.float64], R_WS: NDArray[np.float64] | None = None
) -> tuple[float, float]:
    """Angles (horizontal, vertical) of the view's nearer edges from the shield's normal.

    The half fields of view less the optical axis' azimuth and elevation against the
    shield frame's x axis (F_S, :func:`shield_rotation_WS`, or ``R_WS`` when the
    caller has it) at capture. A camera tilted by more than its half field of view
    sees no shield straight ahead at any depth: a sliver is kept so the bounds stay
    finite.
    """
    R_WC, _ = camera.camera_pose_W(R_WB, np.zeros(3))
    axis_W = (shield_rotation_WS(shield, R_WB) if R_WS is None else R_WS).T @ R_WC[:, 2]
    elevation = abs(math.asin(max(-1.0, min(1.0, float(axis_W[2])))))
    azimuth = abs(math.atan2(float(axis_W[1]), float(axis_W[0])))
    half_h = math.atan((camera.width_px / 2.0) / camera.fx_px)
    half_v = math.atan((camera.height_px / 2.0) / camera.fy_px)
    return max(half_h - azimuth, 0.05), max(half_v - elevation, 0.05)


@dataclass(frozen=True, eq=False)
class PreparedFrame:
    """Per-frame precomputation of :class:`CollisionChecker` (build with ``prepare``).

    Everything here is in the shield frame F_S (:func:`shield_rotation_WS`; F_W for
    the thesis's shield): "world x" below is F_S's x. The key quantity is the image
    ``X`` of world-x reach: for pixel r with ray
    ``r_C = (x, y, 1)`` and effective depth D(r), the hit point lies at world
    ``x = p_WC_x + D(r) g(r)`` with ``g(r) = (R_WC @ r_C)_x``. A shield plane at world
    ``x_s`` is hit along that ray at optical depth ``z_T(r) = h / g(r)`` with
    ``h = x_s - p_WC_x``, so ``D(r) > z_T(r)`` is ``D(r) g(r) > h`` whenever g(r) > 0
    (for every covered pixel g has the sign of h). With ``sign`` the sign of the optical
    axis' world-x component, ``X = sign * D * g`` turns the tilted, pixel-varying test
    of the definition into one threshold per shield, ``min X over covered pixels >
    sign * h``: exact for any roll, pitch and yaw.

    Attributes
    ----------
    frame : DepthFrame
        The frame it was built from.
    depth_eff_m : (H, W) float32
        Depth after the policy of :func:`effective_depth`, metres.
    reach_m : (H, W) float32
        ``X`` above, metres (+inf for free rays, -inf where the ray does not advance
        along ``sign`` * world x, so that such pixels never certify anything).
    sign : float
        +1.0 or -1.0.
    R_SW : (3, 3) float
        F_W -> F_S rotation; query points enter as ``R_SW @ q_W``.
    R_WS : (3, 3) float
        Its inverse, :func:`shield_rotation_WS` of the capture attitude.
    view_edges_rad : (float, float)
        Angles of the view's nearer edges from the shield's normal, horizontal and
        vertical (the half fields of view less the axis' azimuth and elevation).
    near_edges_rad : (float, float)
        ``view_edges_rad``, each at least half the level body's (the camera's mount
        alone tilting it): the edges of the near field of
        :meth:`CollisionChecker.near_field`.
    near_edges_depth_m : float
        :func:`near_field_depth_m` for those edges.
    A_CW : (3, 3) float
        Shield-frame-to-camera rotation, ``p_C = A_CW @ p_S + b_C``.
    b_C : (3,) float
        Translation of that map, metres.
    R_WC : (3, 3) float
        Camera orientation in F_S (for per-pixel rays).
    p_WC_W : (3,) float
        Camera origin in F_S, metres.
    block_px : int
        Side of the blocks of the 2-D sparse table.
    table : (L, Hb, Wb) float32
        ``table[k, i, j]``: minimum of ``reach_m`` over the square of blocks
        ``[i, i + 2**k) x [j, j + 2**k)`` (:func:`~app.perception.kernels.block_min`
        reads it). 0.4 MB at 640x360.
    row_table : (LR, Wr, H) float32
        ``row_table[k, c, i]``: minimum of ``reach_m[i]`` over its blocks ``c .. c +
        2**k - 1`` of ``ROW_BLOCK_PX`` (8) pixels, column-major for memory locality
        of the row queries (:func:`~app.perception.kernels.row_min` reads the ends
        short of whole blocks from ``reach_m`` itself). A twelfth of the size of a
        table over single pixels: 0.8 MB at 640x360.
    params : (N_PARAMS,) float
        The above poses, the shield and the camera packed for the compiled check
        (layout: the ``P_*`` offsets of :mod:`app.perception.kernels`).
    """

    frame: DepthFrame
    depth_eff_m: NDArray[np.float32]
    reach_m: NDArray[np.float32]
    sign: float
    R_SW: NDArray[np.float64]
    R_WS: NDArray[np.float64]
    view_edges_rad: tuple[float, float]
    near_edges_rad: tuple[float, float]
    near_edges_depth_m: float
    A_CW: NDArray[np.float64]
    b_C: NDArray[np.float64]
    R_WC: NDArray[np.float64]
    p_WC_W: NDArray[np.float64]
    block_px: int
    table: NDArray[np.float32]
    row_table: NDArray[np.float32]
    params: NDArray[np.float64]


class CollisionChecker:
    """Exact, fast P(q) for batches of query points against one depth frame.

    Parameters
    ----------
    camera : CameraModel
        The camera the frames come from (intrinsics, range, mount).
    shield : ShieldConfig
        Shield sizes psi and the hole-fill radius.
    block_px : int
        Block side of the per-frame 2-D range-minimum table; a speed knob only, it
        does not change any result.

    Notes
    -----
    ``check`` keeps the last prepared frame, so calling it many times with the same
    :class:`DepthFrame` object costs the per-frame precomputation once. An instance is
    not thread-safe.

    Per shield, in a compiled loop (:mod:`app.perception.kernels`), three stages
    decide, each exact:

    1. a certificate on the 2-D block table (a few look-ups): FREE when the minimum of
       ``reach_m`` over the blocks covering the quad's bounding box exceeds the
       shield's threshold;
    2. the rest row by row: each pixel row of the quad is one interval of pixel
       centres, whose minimum the row tables and at most 14 pixels at its ends
       give (O(rows) per shield);
    3. shields within floating-point noise of a tie (relative 1e-6), or seen by a
       camera looking across world x, are tested pixel by pixel like the reference.
    """

    def __init__(self, camera: CameraModel, shield: ShieldConfig, block_px: int = 4) -> None:
        if block_px < 1:
            raise PerceptionError("block_px must be >= 1")
        self.camera = camera
        self.shield = shield
        self.block_px = int(block_px)
        self._last: PreparedFrame | None = None
        self._x_r = (np.arange(camera.width_px, dtype=float) - camera.cx_px) / camera.fx_px
        self._y_r = (np.arange(camera.height_px, dtype=float) - camera.cy_px) / camera.fy_px
        # floor(log2(k)) for every span a sparse-table query can have (k <= the image side)
        self._log2 = np.zeros(max(camera.width_px, camera.height_px) + 1, dtype=np.int64)
        self._log2[1:] = np.floor(np.log2(np.arange(1, self._log2.size))).astype(np.int64)
        c = camera
        self._cam_params = np.array(
            [c.fx_px, c.fy_px, c.cx_px, c.cy_px, c.min_range_m, c.max_range_m, _REL_EPS, _PX_EPS]
        )
        # the near field's edges are never less than this (half the level body's: the
        # camera's mount alone tilting it, the same for every heading)
        level = _view_edges(camera, shield, np.eye(3))
        self._near_edge_floor = (_NEAR_TILT_FRACTION * level[0], _NEAR_TILT_FRACTION * level[1])

    # ------------------------------------------------------------------ per frame

    def _check_camera(self, frame: DepthFrame) -> None:
        a, b = self.camera, frame.camera
        if a is b:
            return
        same = (
            (a.width_px, a.height_px, a.fx_px, a.fy_px, a.cx_px, a.cy_px, a.min_range_m, a.max_range_m)
            == (b.width_px, b.height_px, b.fx_px, b.fy_px, b.cx_px, b.cy_px, b.min_range_m, b.max_range_m)
            and np.array_equal(a.R_CB, b.R_CB)
            and np.array_equal(a.p_BC_B, b.p_BC_B)
        )
        if not same:
            raise DepthFrameError("depth frame comes from a different camera than the collision checker's")

    def prepare(self, frame: DepthFrame) -> PreparedFrame:
        """Per-frame precomputation (cached: the same frame object is prepared once)."""
        last = self._last
        if last is not None and last.frame is frame:
            return last
        self._check_camera(frame)
        cam = self.camera
        d_eff = effective_depth(frame.depth_m, cam, self.shield.hole_fill_px)
        # work in the shield frame F_S: the pose turned by R_SW (identity: the thesis)
        R_WS = shield_rotation_WS(self.shield, frame.R_WB)
        R_SW = R_WS.T
        R_WB = R_SW @ frame.R_WB
        p_WB = R_SW @ frame.p_WB_W
        A_CW = cam.R_CB @ R_WB.T
        b_C = -(cam.R_CB @ (R_WB.T @ p_WB + cam.p_BC_B))
        R_WC, p_WC_W = cam.camera_pose_W(R_WB, p_WB)
        sign = 1.0 if R_WC[0, 2] >= 0.0 else -1.0
        # g(r): world-x component of R_WC @ (x, y, 1), separable in x and y; the reach
        # image d_eff * g (-inf where g <= 0: never covered by a shield this table
        # serves), the minima of its bsz x bsz blocks (the border beyond the image
        # +inf) in a 2-D sparse table, and the row tables
        bsz = self.block_px
        h, w = d_eff.shape
        hb, wb = -(-h // bsz), -(-w // bsz)
        reach, table, row_table = reach_tables_kernel(
            d_eff,
            self._x_r,
            self._y_r,
            sign * R_WC[0, 0],
            sign * R_WC[0, 1],
            sign * R_WC[0, 2],
            bsz,
            int(np.log2(hb)) + 1,
            int(np.log2(wb)) + 1,
            int(np.log2(-(-w // ROW_BLOCK_PX))) + 1,
        )
        sh = self.shield
        params = np.empty(N_PARAMS)
        params[P_R_SW : P_R_SW + 9] = R_SW.ravel()
        params[P_A_CW : P_A_CW + 9] = A_CW.ravel()
        params[P_B_C : P_B_C + 3] = b_C
        params[P_R_WC : P_R_WC + 9] = R_WC.ravel()
        params[P_P_WC : P_P_WC + 3] = p_WC_W
        params[P_SIGN] = sign
        params[P_PSI : P_PSI + 3] = (sh.psi_x_m, sh.psi_y_m, sh.psi_z_m)
        params[P_CAM : P_CAM + 8] = self._cam_params
        params[P_COVER] = sh.cover_radius_m
        edges = _view_edges(cam, self.shield, frame.R_WB, R_WS)
        # the near field's edges: a tilt beyond half the level view's counts as half
        lo_h, lo_v = self._near_edge_floor
        near_edges = (max(edges[0], lo_h), max(edges[1], lo_v))
        prepared = PreparedFrame(
            frame=frame,
            depth_eff_m=d_eff,
            reach_m=reach,
            sign=sign,
            R_SW=R_SW,
            R_WS=R_WS,
            view_edges_rad=edges,
            near_edges_rad=near_edges,
            near_edges_depth_m=_near_depth(cam, self.shield, near_edges, self.shield.cover_radius_m),
            A_CW=A_CW,
            b_C=b_C,
            R_WC=R_WC,
            p_WC_W=p_WC_W,
            block_px=bsz,
            table=table,
            row_table=row_table,
            params=params,
        )
        self._last = prepared
        return prepared

    # ------------------------------------------------------------------ queries

    def check_point(self, frame: DepthFrame, q_W: ArrayLike) -> CollisionState:
        """P(q) of one point ``q_W`` (3,) in F_W, metres."""
        q = np.asarray(q_W, dtype=float)
        if q.shape != (3,):
            raise PerceptionError(f"q_W must be a 3-vector, got shape {q.shape}")
        return CollisionState(int(self.check(frame, q[None, :])[0]))

    def near_field(self, frame: DepthFrame, q_W: ArrayLike) -> NDArray[np.bool_]:
        """Which points lie in the camera's near field of ``frame``, where no shield is seen whole.

        A point is near when its square's plane is nearer than
        :func:`near_field_depth_m`, or, for a widened shield, when its body sphere is
        too near the camera for its offset to lie inside the view: at depth h and
        offset o from the camera along an axis of the shield frame,
        ``h sin a - |o| cos a < r`` for the view's edge angle a on that axis. Straight
        ahead of the body the two agree; off the axis the second reaches farther, as
        the sphere meets the view's edge sooner. :meth:`near_field_kind` tells the two
        apart.

        The edge angles are the view's at capture, but never less than half the level
        body's (``PreparedFrame.near_edges_rad``): a body tilted in flight (pitched to
        accelerate or brake, rolled in a turn) narrows the view on one side, and at a
        tilt of the half field of view the near field would reach every depth, so that
        a rollout straight ahead would be flown blind through space no frame has
        shown. Beyond the bounded near field such points are out of view, not near.

        Parameters
        ----------
        frame : DepthFrame
        q_W : (N, 3) float
            Points in F_W, metres.

        Returns
        -------
        (N,) bool
        """
        return self.near_field_kind(frame, q_W) != NEAR_NONE

    def near_field_kind(self, frame: DepthFrame, q_W: ArrayLike) -> NDArray[np.int8]:
        """Why each point is in the near field (:meth:`near_field`), as int8 codes.

        :data:`NEAR_DEPTH` (1) when its square's plane is nearer than
        :func:`near_field_depth_m` (for the near field's edges): the vehicle's
        immediate surroundings ahead of the camera, too close for any shield there to
        be shown. :data:`NEAR_SPHERE` (2) when only its body sphere is too near the
        camera for its offset: a point off the axis, beyond that depth, whose body the
        view cannot hold whole (the side it lies towards may be in no frame).
        :data:`NEAR_NONE` (0) otherwise.
        """
        q = np.asarray(q_W, dtype=float).reshape(-1, 3)
        pf = self.prepare(frame)
        sh = self.shield
        rel = q @ pf.R_WS - pf.p_WC_W  # in F_S, from the camera
        # optical depth of the square's plane, q + psi_x along the shield's normal
        z = rel @ pf.R_WC[:, 2] + sh.psi_x_m * pf.R_WC[0, 2]
        kind = np.where(z < pf.near_edges_depth_m, NEAR_DEPTH, NEAR_NONE).astype(np.int8)
        r = sh.cover_radius_m
        if r > 0.0:
            a_h, a_v = pf.near_edges_rad
            h = rel[:, 0]
            sphere = h * math.sin(a_h) - np.abs(rel[:, 1]) * math.cos(a_h) < r
            sphere |= h * math.sin(a_v) - np.abs(rel[:, 2]) * math.cos(a_v) < r
            kind[sphere & (kind == NEAR_NONE)] = NEAR_SPHERE
        return kind

    def check(self, frame: DepthFrame, q_W: ArrayLike) -> NDArray[np.int8]:
        """P(q) for a batch of query points.

        Parameters
        ----------
        frame : DepthFrame
            Depth image and the pose it was captured at.
        q_W : (N, 3) float
            Query points in F_W, metres (a trajectory patch, escape candidates, ...).

        Returns
        -------
        (N,) int8
            :class:`CollisionState` values.
        """
        q = np.asarray(q_W, dtype=float)
        if q.ndim != 2 or q.shape[1] != 3:
            raise PerceptionError(f"q_W must have shape (N, 3), got {q.shape}")
        if not np.isfinite(q).all():
            raise PerceptionError("q_W contains NaN or inf")
        return check_kernel(q, *self.kernel_inputs(frame))

    def view(self, frame: DepthFrame) -> "View":
        """``frame``, prepared, kept as a :class:`View` for the checks of later frames."""
        return View(float(frame.stamp_s), self, self.kernel_inputs(frame))

    def kernel_inputs(self, frame: DepthFrame) -> tuple[Any, ...]:
        """The arguments after the points of :func:`~app.perception.kernels.check_kernel` for ``frame``.

        For the compiled loops that check points in a pass of their own
        (:func:`app.planning.patches.check_rollouts`).
        """
        pf = self.prepare(frame)
        return (pf.params, pf.table, pf.row_table, pf.reach_m, pf.depth_eff_m, self._x_r, self._y_r, self._log2, pf.block_px)


@dataclass(frozen=True, eq=False)
class View:
    """An earlier frame, prepared, kept for the space it showed free (:meth:`CollisionChecker.view`).

    The world is taken to be static over a view's life, as the point memory takes it
    (:mod:`app.perception.memory`): space a frame showed FREE, the whole pyramid from
    its camera to the shield, stays free. A rollout sample the current frame cannot
    show (OUT_OF_VIEW: above the view of a camera pitched down by the drag at cruise,
    or beside it in a turn) that an earlier view showed FREE counts FREE
    (:func:`app.planning.patches.check_rollouts`). A COLLISION in an earlier view
    proves nothing now (the obstacle between that camera and the sample may have
    been passed), so a view only ever turns OUT_OF_VIEW into FREE.

    Attributes
    ----------
    stamp_s : float
        The frame's capture time, seconds.
    checker : CollisionChecker
        The checker that prepared it; a view is used only with the same one.
    inputs : tuple
        Its :meth:`CollisionChecker.kernel_inputs`: about 3.1 MB at 640x360 (the
        reach image, its tables and the depth), 0.7 MB at 320x180.
    """

    stamp_s: float
    checker: CollisionChecker
    inputs: tuple[Any, ...]

    def check(self, q_W: NDArray[np.float64]) -> NDArray[np.int8]:
        """P(q) (0 FREE, 1 COLLISION, 2 OUT_OF_VIEW) of each finite row of ``q_W`` (N, 3) in this view."""
        return check_kernel(q_W, *self.inputs)
