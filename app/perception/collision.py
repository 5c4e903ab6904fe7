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
(:meth:`CollisionChecker.prepare`, a few ms at 640x360): the reach image, a 2-D sparse
table of its minima over ``block_px`` blocks and 1-D sparse tables along each row.
Per shield, vectorised over all N points:

1. O(1) certificates: FREE when the minimum over the blocks covering the quad's
   bounding box clears the threshold; COLLISION when the minimum over whole blocks of
   a rectangle inscribed in the quad does not;
2. the rest row by row, each pixel row of the quad being one interval of pixel centres
   whose minimum is two look-ups;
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
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from app.config import ShieldConfig, ShieldFacing
from app.errors import DepthFrameError, PerceptionError
from app.frames import euler_zxy_from_R, rot_z
from app.perception.camera import CameraModel, DepthFrame

__all__ = [
    "CollisionState",
    "CollisionChecker",
    "PreparedFrame",
    "effective_depth",
    "first_collision",
    "shield_corners_W",
    "shield_rotation_WS",
    "shield_view_state",
]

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
    d = np.asarray(depth_m, dtype=np.float32)
    with np.errstate(invalid="ignore"):
        hole = ~(d > 0.0)  # NaN, 0, negative, -inf
        too_near = d < camera.min_range_m  # False for NaN
        beyond = d > camera.max_range_m
    out = d.copy()
    out[too_near] = 0.0  # obstacle at the lens (includes the holes, overwritten below)
    out[beyond] = np.inf
    if hole.any():
        if hole_fill_px > 0:
            work = out.copy()
            work[hole] = np.inf
            # +inf of free rays must stay distinguishable from "no valid neighbour"
            far = np.float32(np.finfo(np.float32).max)
            work[beyond] = far
            k = 2 * hole_fill_px + 1
            filled = cv2.erode(
                work,
                np.ones((k, k), np.uint8),
                borderType=cv2.BORDER_CONSTANT,
                borderValue=float("inf"),
            )
            fill = filled[hole]
            fill[np.isinf(fill)] = 0.0  # no valid neighbour: obstacle at the lens
            fill[fill == far] = np.inf
            out[hole] = fill
        else:
            out[hole] = 0.0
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


def shield_corners_W(
    q_W: NDArray[np.float64], shield: ShieldConfig, R_WS: NDArray[np.float64] | None = None
) -> NDArray[np.float64]:
    """The four corners of s(q) in F_W, in order around the square.

    Parameters
    ----------
    q_W : (N, 3) float
        Query points in F_W, metres.
    R_WS : (3, 3) float, optional
        Shield frame (:func:`shield_rotation_WS`); identity (the thesis) by default.

    Returns
    -------
    (N, 4, 3) float
        Corners (left-top, right-top, right-bottom, left-bottom as seen from behind),
        metres in F_W.
    """
    q = np.asarray(q_W, dtype=float)
    R = np.eye(3) if R_WS is None else np.asarray(R_WS, dtype=float)
    offs = np.array(
        [
            [shield.psi_x_m, shield.psi_y_m, shield.psi_z_m],
            [shield.psi_x_m, -shield.psi_y_m, shield.psi_z_m],
            [shield.psi_x_m, -shield.psi_y_m, -shield.psi_z_m],
            [shield.psi_x_m, shield.psi_y_m, -shield.psi_z_m],
        ]
    )
    return q[:, None, :] + (offs @ R.T)[None, :, :]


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
    table : (LY, LX, Hb, Wb) float32
        ``table[ky, kx, i, j]``: minimum of ``reach_m`` over blocks
        ``[i, i + 2**ky) x [j, j + 2**kx)``.
    row_table : (LR, W, H) float32
        ``row_table[k, j, i]``: minimum of ``reach_m[i, j : j + 2**k]`` (column-major
        for memory locality of the row queries).
    """

    frame: DepthFrame
    depth_eff_m: NDArray[np.float32]
    reach_m: NDArray[np.float32]
    sign: float
    R_SW: NDArray[np.float64]
    A_CW: NDArray[np.float64]
    b_C: NDArray[np.float64]
    R_WC: NDArray[np.float64]
    p_WC_W: NDArray[np.float64]
    block_px: int
    table: NDArray[np.float32]
    row_table: NDArray[np.float32]


def _sparse_table(blocks: NDArray[np.float32]) -> NDArray[np.float32]:
    """2-D sparse table of range minima over a (Hb, Wb) array (+inf where undefined)."""
    hb, wb = blocks.shape
    ly = int(np.log2(hb)) + 1
    lx = int(np.log2(wb)) + 1
    t = np.full((ly, lx, hb, wb), np.inf, dtype=np.float32)
    t[0, 0] = blocks
    for kx in range(1, lx):
        s = 1 << (kx - 1)
        np.minimum(t[0, kx - 1, :, : wb - s], t[0, kx - 1, :, s:], out=t[0, kx, :, : wb - s])
    for ky in range(1, ly):
        s = 1 << (ky - 1)
        np.minimum(t[ky - 1, :, : hb - s, :], t[ky - 1, :, s:, :], out=t[ky, :, : hb - s, :])
    return t


def _row_sparse_table(img: NDArray[np.float32]) -> NDArray[np.float32]:
    """1-D sparse tables of range minima along each row of an (H, W) array.

    Stored column-major, ``t[k, j, i] = min(img[i, j : j + 2**k])``, so that the
    queries of one shield (consecutive rows, slowly moving ends) read neighbouring
    memory instead of one cache line per row.
    """
    h, w = img.shape
    lr = int(np.log2(w)) + 1
    t = np.empty((lr, w, h), dtype=np.float32)
    t[0] = img.T
    for k in range(1, lr):
        s = 1 << (k - 1)
        np.minimum(t[k - 1, : w - s], t[k - 1, s:], out=t[k, : w - s])
        t[k, w - s :] = np.inf
    return t


_LOG2 = np.zeros(4097, dtype=np.int64)
_LOG2[1:] = np.floor(np.log2(np.arange(1, 4097))).astype(np.int64)


def _range_min(
    table: NDArray[np.float32], i0: NDArray[np.int64], i1: NDArray[np.int64], j0: NDArray[np.int64], j1: NDArray[np.int64]
) -> NDArray[np.float32]:
    """Minimum over block rectangles ``[i0, i1] x [j0, j1]`` (inclusive, non-empty)."""
    _, lx, hb, wb = table.shape
    ky = _LOG2[i1 - i0 + 1]
    kx = _LOG2[j1 - j0 + 1]
    base = (ky * lx + kx) * (hb * wb)
    i1s = i1 - (1 << ky) + 1
    j1s = j1 - (1 << kx) + 1
    flat = table.reshape(-1)
    a = flat[base + i0 * wb + j0]
    b = flat[base + i0 * wb + j1s]
    c = flat[base + i1s * wb + j0]
    d = flat[base + i1s * wb + j1s]
    return np.minimum(np.minimum(a, b), np.minimum(c, d))


def _row_min(
    row_table: NDArray[np.float32], i: NDArray[np.int64], j0: NDArray[np.int64], j1: NDArray[np.int64]
) -> NDArray[np.float32]:
    """Minimum over row segments ``[j0, j1]`` of rows ``i``; +inf where ``j0 > j1``."""
    _, w, h = row_table.shape
    empty = j0 > j1
    j0 = np.where(empty, 0, j0)
    j1 = np.where(empty, 0, j1)
    k = _LOG2[j1 - j0 + 1]
    base = k * (h * w) + i
    flat = row_table.reshape(-1)
    m = np.minimum(flat[base + j0 * h], flat[base + (j1 - (1 << k) + 1) * h])
    return np.where(empty, np.float32(np.inf), m)


_NEXT = np.array([1, 2, 3, 0])


def _inside_quad(
    qu: NDArray[np.float64],
    qv: NDArray[np.float64],
    eu: NDArray[np.float64],
    ev: NDArray[np.float64],
    pu: NDArray[np.float64],
    pv: NDArray[np.float64],
) -> NDArray[np.bool_]:
    """Whether points (N, M) lie inside convex quads (N, 4) by more than ``_PX_EPS``.

    ``eu, ev`` (N, 4) are the quads' edges, vertex k to vertex k + 1.
    """
    area2 = _fold_last(np.add, qu * qv[:, _NEXT] - qu[:, _NEXT] * qv)
    sgn = np.sign(area2)[:, None, None]
    cross = eu[:, None, :] * (pv[:, :, None] - qv[:, None, :]) - ev[:, None, :] * (pu[:, :, None] - qu[:, None, :])
    return _fold_last(np.logical_and, sgn * cross > _PX_EPS * np.hypot(eu, ev)[:, None, :]) & (sgn[:, :, 0] != 0)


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

    Per shield, vectorised over the batch, three stages decide, each exact:

    1. certificates on the 2-D block table (O(1) each): FREE when the minimum of
       ``reach_m`` over the blocks covering the quad's bounding box exceeds the
       shield's threshold; COLLISION when the minimum over whole blocks inside a
       rectangle inscribed in the quad is below it;
    2. the rest row by row: each pixel row of the quad is one interval of pixel
       centres, whose minimum the row tables give in O(1) (O(rows) per shield);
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
        s = shield
        self._delta = np.array(
            [
                [0.0, s.psi_y_m, s.psi_z_m],
                [0.0, -s.psi_y_m, s.psi_z_m],
                [0.0, -s.psi_y_m, -s.psi_z_m],
                [0.0, s.psi_y_m, -s.psi_z_m],
            ]
        )
        self._x_r = (np.arange(camera.width_px, dtype=float) - camera.cx_px) / camera.fx_px
        self._y_r = (np.arange(camera.height_px, dtype=float) - camera.cy_px) / camera.fy_px
        self._px_max = np.array([[camera.width_px - 1], [camera.height_px - 1]])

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
        R_SW = shield_rotation_WS(self.shield, frame.R_WB).T
        R_WB = R_SW @ frame.R_WB
        p_WB = R_SW @ frame.p_WB_W
        A_CW = cam.R_CB @ R_WB.T
        b_C = -(cam.R_CB @ (R_WB.T @ p_WB + cam.p_BC_B))
        R_WC, p_WC_W = cam.camera_pose_W(R_WB, p_WB)
        sign = 1.0 if R_WC[0, 2] >= 0.0 else -1.0
        # g(r): world-x component of R_WC @ (x, y, 1), separable in x and y
        g = (sign * R_WC[0, 0]) * self._x_r[None, :] + ((sign * R_WC[0, 1]) * self._y_r + sign * R_WC[0, 2])[:, None]
        with np.errstate(invalid="ignore"):
            reach = d_eff * g
        reach[~(g > 0.0)] = -np.inf  # never covered by a shield this table serves
        reach = reach.astype(np.float32)
        bsz = self.block_px
        # block minima: a bsz x bsz min filter anchored at the block's corner, sampled
        # once per block (the border beyond the image counts as +inf)
        blocks = reach
        if bsz > 1:
            blocks = cv2.erode(reach, np.ones((bsz, bsz), np.uint8), anchor=(0, 0), borderType=cv2.BORDER_CONSTANT, borderValue=float("inf"))[::bsz, ::bsz]
        prepared = PreparedFrame(
            frame=frame,
            depth_eff_m=d_eff,
            reach_m=reach,
            sign=sign,
            R_SW=R_SW,
            A_CW=A_CW,
            b_C=b_C,
            R_WC=R_WC,
            p_WC_W=p_WC_W,
            block_px=bsz,
            table=_sparse_table(np.ascontiguousarray(blocks, dtype=np.float32)),
            row_table=_row_sparse_table(reach),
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
        pf = self.prepare(frame)
        q = q @ pf.R_SW.T  # into the shield frame
        out = np.full(q.shape[0], CollisionState.OUT_OF_VIEW, dtype=np.int8)
        if q.shape[0] == 0:
            return out
        cam = self.camera
        psi_x = self.shield.psi_x_m
        # shield centre in F_C, then the four corners by linearity
        c_C = q @ pf.A_CW.T + (pf.b_C + pf.A_CW[:, 0] * psi_x)
        corners_C = c_C[:, None, :] + (self._delta @ pf.A_CW.T)[None, :, :]
        in_view, u, v, lo, hi = shield_view_state(corners_C, cam)
        idx = np.flatnonzero(in_view)
        if idx.size == 0:
            return out
        m = idx.size
        u, v, lo, hi = u[idx], v[idx], lo[:, idx], hi[:, idx]
        # per-shield threshold on reach_m (see PreparedFrame)
        thr = pf.sign * (q[idx, 0] + psi_x - pf.p_WC_W[0])
        thr_hi = thr * (1.0 + _REL_EPS)
        thr_lo = thr * (1.0 - _REL_EPS)
        res = np.full(m, -1, dtype=np.int8)  # -1: undecided
        # pixel centres (integers) in the quad's bounding box, grown by the pixel margin
        top = self._px_max
        ji_0 = np.clip(np.ceil(lo[:2] - _PX_EPS), 0, top).astype(np.int64)  # (2, M): j0, i0
        ji_1 = np.clip(np.floor(hi[:2] + _PX_EPS), 0, top).astype(np.int64)
        empty = (ji_0[0] > ji_1[0]) | (ji_0[1] > ji_1[1])
        res[empty] = CollisionState.FREE  # covers no pixel centre
        across = thr <= 0.0  # the camera looks across world x: pixel by pixel
        # 1. certificates on whole blocks. FREE: the blocks covering the bounding box.
        bsz = pf.block_px
        b_out0 = ji_0 // bsz
        b_out1 = np.maximum(ji_1, ji_0) // bsz
        mn_out = _range_min(pf.table, b_out0[1], b_out1[1], b_out0[0], b_out1[0])
        res[(res < 0) & ~across & (mn_out > thr_hi)] = CollisionState.FREE
        eu = u[:, _NEXT] - u
        ev = v[:, _NEXT] - v
        # COLLISION: whole blocks inside a rectangle inside the quad: the middle two
        # corner coordinates on each axis, or that rectangle halved about the centre
        # when a rotated quad does not contain it
        k = np.flatnonzero((res < 0) & ~across)
        if k.size:
            uk, vk = u[k], v[k]
            srt = np.sort(np.stack([uk, vk]), axis=2)  # (2, K, 4)
            r0, r1 = srt[:, :, 1], srt[:, :, 2]  # (2, K)
            cen = 0.5 * (srt[:, :, 0] + srt[:, :, 3])
            h0, h1 = cen + 0.5 * (r0 - cen), cen + 0.5 * (r1 - cen)
            pu = np.stack([r0[0], r1[0], r1[0], r0[0], h0[0], h1[0], h1[0], h0[0]], axis=1)
            pv = np.stack([r0[1], r0[1], r1[1], r1[1], h0[1], h0[1], h1[1], h1[1]], axis=1)
            inside = _inside_quad(uk, vk, eu[k], ev[k], pu, pv)
            ok_full = _fold_last(np.logical_and, inside[:, :4])
            ok = ok_full | _fold_last(np.logical_and, inside[:, 4:])
            r0 = np.where(ok_full, r0, h0)
            r1 = np.where(ok_full, r1, h1)
            b_in0 = -(-np.ceil(r0).astype(np.int64) // bsz)  # whole blocks only
            b_in1 = (np.floor(r1).astype(np.int64) + 1) // bsz - 1
            ok &= (b_in0[0] <= b_in1[0]) & (b_in0[1] <= b_in1[1])
            b_in0 = np.where(ok, b_in0, 0)
            b_in1 = np.where(ok, b_in1, 0)
            mn_in = _range_min(pf.table, b_in0[1], b_in1[1], b_in0[0], b_in1[0])
            res[k[ok & (mn_in < thr_lo[k])]] = CollisionState.COLLISION
        # 2. row by row
        k = np.flatnonzero((res < 0) & ~across)
        if k.size:
            res[k] = self._rows(pf, u[k], v[k], eu[k], ev[k], lo[1, k], hi[1, k], ji_0[1, k], ji_1[1, k], thr_hi[k], thr_lo[k])
        # 3. ties and cross views, pixel by pixel
        for n in np.flatnonzero(res < 0):
            res[n] = self._exact(pf, q[idx[n]], int(ji_0[1, n]), int(ji_1[1, n]), int(ji_0[0, n]), int(ji_1[0, n]))
        out[idx] = res
        return out

    def _rows(
        self,
        pf: PreparedFrame,
        u: NDArray[np.float64],
        v: NDArray[np.float64],
        eu: NDArray[np.float64],
        ev: NDArray[np.float64],
        v_min: NDArray[np.float64],
        v_max: NDArray[np.float64],
        i0: NDArray[np.int64],
        i1: NDArray[np.int64],
        thr_hi: NDArray[np.float64],
        thr_lo: NDArray[np.float64],
    ) -> NDArray[np.int8]:
        """Row-interval decision for M shields: FREE, COLLISION or -1 (a tie).

        Row i of a convex quad holds the pixel centres ``[ceil(L), floor(R)]``, with L
        and R where the line v = i meets the quad's edges; the outer set is grown and
        the inner set shrunk by the pixel margin, so that either decision is sure.
        """
        n_rows = i1 - i0 + 1
        owner = np.repeat(np.arange(u.shape[0]), n_rows)
        starts = np.cumsum(n_rows) - n_rows
        row = np.arange(owner.size) + (i0 - starts)[owner]
        vr = row.astype(float)
        vmn, vmx = v_min[owner], v_max[owner]
        vq = np.clip(vr, vmn, vmx)[:, None]  # clamped into the quad's v-range (outer set)
        ua, va, dua, dva = u[owner], v[owner], eu[owner], ev[owner]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (vq - va) / dva
        hit = (t >= 0.0) & (t <= 1.0)  # False for edges along a row (t is NaN or inf)
        cross = ua + t * dua
        # an edge along this row contributes both ends (its start; its end is the
        # start of the next edge, which then meets the row at t = 0)
        flat = (dva == 0) & (va == vq)
        hit_or_flat = hit | flat
        cross = np.where(flat, ua, cross)
        lo = _fold_last(np.minimum, np.where(hit_or_flat, cross, np.inf))
        hi = _fold_last(np.maximum, np.where(hit_or_flat, cross, -np.inf))
        w1 = self.camera.width_px - 1
        inner_row = (vr >= vmn + _PX_EPS) & (vr <= vmx - _PX_EPS)
        with np.errstate(invalid="ignore"):
            jo0 = np.nan_to_num(np.ceil(lo - _PX_EPS), posinf=w1 + 1).clip(0, w1 + 1).astype(np.int64)
            jo1 = np.nan_to_num(np.floor(hi + _PX_EPS), neginf=-1).clip(-1, w1).astype(np.int64)
            ji0 = np.nan_to_num(np.ceil(lo + _PX_EPS), posinf=w1 + 1).clip(0, w1 + 1).astype(np.int64)
            ji1 = np.where(inner_row, np.nan_to_num(np.floor(hi - _PX_EPS), neginf=-1), -1).clip(-1, w1).astype(np.int64)
        mm = _row_min(pf.row_table, np.concatenate([row, row]), np.concatenate([jo0, ji0]), np.concatenate([jo1, ji1]))
        n = row.size
        mo = np.minimum.reduceat(mm[:n], starts)
        mi = np.minimum.reduceat(mm[n:], starts)
        out = np.full(u.shape[0], -1, dtype=np.int8)
        out[mo > thr_hi] = CollisionState.FREE
        out[mi < thr_lo] = CollisionState.COLLISION
        return out

    def _exact(self, pf: PreparedFrame, q: NDArray[np.float64], i0: int, i1: int, j0: int, j1: int) -> int:
        """Pixel-by-pixel P(q) on the shield's bounding box (grown by one pixel)."""
        cam = self.camera
        i0, j0 = max(i0 - 1, 0), max(j0 - 1, 0)
        i1, j1 = min(i1 + 1, cam.height_px - 1), min(j1 + 1, cam.width_px - 1)
        d = pf.depth_eff_m[i0 : i1 + 1, j0 : j1 + 1]
        sh = self.shield
        x_r = self._x_r[j0 : j1 + 1]
        y_r = self._y_r[i0 : i1 + 1]
        R, o = pf.R_WC, pf.p_WC_W
        # ray direction in F_W for r_C = (x, y, 1): R_WC @ r_C, separable in x and y
        dx = R[0, 0] * x_r[None, :] + R[0, 1] * y_r[:, None] + R[0, 2]
        dy = R[1, 0] * x_r[None, :] + R[1, 1] * y_r[:, None] + R[1, 2]
        dz = R[2, 0] * x_r[None, :] + R[2, 1] * y_r[:, None] + R[2, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = (q[0] + sh.psi_x_m - o[0]) / dx  # optical depth of the hit (r_C has z = 1)
            hy = o[1] + t * dy - q[1]
            hz = o[2] + t * dz - q[2]
            covered = (t > 0) & (np.abs(hy) <= sh.psi_y_m) & (np.abs(hz) <= sh.psi_z_m)
            hit = covered & ~(d > t)
        return CollisionState.COLLISION if hit.any() else CollisionState.FREE
