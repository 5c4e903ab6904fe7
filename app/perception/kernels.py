"""Compiled inner loops of the perception core.

- :func:`check_kernel`: the per-shield loop of
  :meth:`app.perception.collision.CollisionChecker.check` (below);
- :func:`reach_tables_kernel`: the per-frame reach image and its range-minimum
  tables (:meth:`~app.perception.collision.CollisionChecker.prepare`);
- :func:`block_returns_kernel`: the block medians and their rays of
  :func:`app.perception.memory.frame_returns`;
- :func:`cell_keys_kernel`, :func:`nearest_within_kernel`: the point memory's
  nearest-return search (:meth:`app.perception.memory.PointMemory.distance`);
- :func:`memory_add_kernel`: a frame's returns merged into the point memory, one a
  voxel, with the search grid of its radius
  (:meth:`~app.perception.memory.PointMemory.add_returns`);
- :func:`margin_kernel`, :func:`rank_kernel`, :func:`escape_pick_kernel`: the
  escape search's margins, ranking, and walk along the ranking that checks a
  candidate only when it is needed (:mod:`app.perception.escape`).

:func:`check_into`, :func:`check_rows` and :func:`nearest_d2_near` are the check's and
the search's loops for other compiled loops to call (the escape walk, the
planner's fused rollout check :func:`app.planning.kernels.check_rollouts_kernel`).

A plan cycle checks a few hundred shields; vectorised over them, numpy spent most of
its time in per-call overhead (about a hundred array operations a batch, each a few
microseconds whatever its size). This loop decides one shield at a time with the
stages documented in :mod:`app.perception.collision`:

1. the view volume: OUT_OF_VIEW unless all four projected corners are in the image
   and within the trusted range of optical depth;
2. FREE when the minimum of the reach image over the blocks covering the quad's
   bounding box clears the shield's threshold (a few look-ups in the 2-D sparse
   table of square runs, :func:`block_min`);
3. row by row: each pixel row of the quad is one interval of pixel centres (grown by
   the pixel margin for the outer set, shrunk for the inner one), whose minimum the
   row tables give in two look-ups; it stops at the first row that proves COLLISION;
4. shields within floating-point noise of a tie, or seen by a camera looking across
   world x, pixel by pixel with the reference's own test.

Each is compiled ahead of its first call (signature given, machine code cached
beside the module) and releases the GIL. The check's answer is the
reference's (:mod:`app.perception.reference`), point for point: the property tests
check it; the others give the floats and picks of the numpy code they replaced
(the tests compare them with it).
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import float32, float64, int8, int64, types

__all__ = [
    "check_kernel",
    "reach_tables_kernel",
    "depth_policy_kernel",
    "hole_work_kernel",
    "hole_fill_kernel",
    "block_returns_kernel",
    "block_points_kernel",
    "cell_keys_kernel",
    "nearest_within_kernel",
    "CHECK_INPUT_TYPES",
    "ROW_BLOCK_PX",
    "row_min",
    "block_min",
    "check_into",
    "check_rows",
    "escape_pick_kernel",
    "memory_add_kernel",
    "margin_kernel",
    "rank_kernel",
    "nearest_d2_near",
    "P_R_SW",
    "P_A_CW",
    "P_B_C",
    "P_R_WC",
    "P_P_WC",
    "P_SIGN",
    "P_PSI",
    "P_CAM",
    "P_COVER",
    "N_PARAMS",
    "cover_extent",
]

# layout of the float parameter vector (built once per prepared frame)
P_R_SW = 0  # (3, 3) row-major: F_W -> F_S
P_A_CW = 9  # (3, 3): F_S -> F_C rotation
P_B_C = 18  # (3,): F_S -> F_C translation
P_R_WC = 21  # (3, 3): camera orientation in F_S
P_P_WC = 30  # (3,): camera origin in F_S
P_SIGN = 33  # sign of the optical axis' F_S-x component
P_PSI = 34  # psi_x, psi_y, psi_z
P_CAM = 37  # fx, fy, cx, cy, min_range, max_range, rel_eps, px_eps
P_COVER = 45  # cover radius of the widened shield (0: the thesis's square)
N_PARAMS = 46

_FREE, _COLLISION, _OUT_OF_VIEW = 0, 1, 2


def _in(dtype: types.Type, ndim: int) -> types.Array:
    """An input array type of any layout, writable or not (e.g. a frame decoded in place)."""
    return types.Array(dtype, ndim, "A", readonly=True)


# the types of what follows the points in a call of check_kernel (the prepared
# frame's parameters, tables, reach image and depth, the pixel coordinates, log2, the block side)
CHECK_INPUT_TYPES = (
    _in(float64, 1),
    _in(float32, 3),
    _in(float32, 3),
    _in(float32, 2),
    _in(float32, 2),
    _in(float64, 1),
    _in(float64, 1),
    _in(int64, 1),
    int64,
)


@numba.njit(types.UniTuple(float64, 2)(float64, float64, float64, float64, float64), cache=True, nogil=True)
def cover_extent(h, l, psi_x, psi, r):  # type: ignore[no-untyped-def]
    """Side extents (lo, hi) of a widened shield along one of its axes, about its point.

    In the plane of the shield's normal and that axis, with the camera at the origin,
    the point at depth ``h`` and offset ``l``: the shield at depth ``h + psi_x``, of
    half size ``psi``, is widened until the two faces of the camera's view through it
    are tangent to (or clear of) the circle of radius ``r`` about the point. A face
    through the camera and a shield edge contains the other axis, so the sphere is
    inside the view when its circle is inside in both planes. The tangents leave the
    camera at atan2(l, h) +- asin(r / d), d the point's distance; (NaN, NaN) when the
    circle reaches the camera's plane or surrounds the camera (no finite shield shows
    it whole).
    """
    d2 = h * h + l * l
    if not (h > 0.0 and d2 > r * r):
        return math.nan, math.nan
    ta = l / h
    tb = r / math.sqrt(d2 - r * r)
    p = ta * tb
    if not (p < 1.0 and p > -1.0):
        return math.nan, math.nan
    hs = h + psi_x
    hi = max(psi, hs * (ta + tb) / (1.0 - p) - l)
    lo = min(-psi, hs * (ta - tb) / (1.0 + p) - l)
    return lo, hi


# pixels a block of the row tables (:func:`reach_tables_kernel`, whose tournament has
# three rounds, and :func:`row_min`)
ROW_BLOCK_PX = 8


@numba.njit(cache=True, nogil=True)
def row_min(reach, row_table, log2, i, j0, j1):  # type: ignore[no-untyped-def]
    """Minimum of ``reach[i, j0 : j1 + 1]`` (``j0 <= j1``), from the row tables of :func:`reach_tables_kernel`.

    The ends short of whole blocks of ``ROW_BLOCK_PX`` pixels are read from the row
    itself (a few contiguous pixels), the whole blocks between them in two look-ups
    of the sparse table over the row's blocks; an interval within two blocks is
    read whole.
    """
    b0 = j0 // ROW_BLOCK_PX
    b1 = j1 // ROW_BLOCK_PX
    m = math.inf
    if b1 - b0 <= 1:
        for j in range(j0, j1 + 1):
            m = min(m, reach[i, j])
        return m
    for j in range(j0, (b0 + 1) * ROW_BLOCK_PX):
        m = min(m, reach[i, j])
    for j in range(b1 * ROW_BLOCK_PX, j1 + 1):
        m = min(m, reach[i, j])
    k = log2[b1 - b0 - 1]
    return min(m, row_table[k, b0 + 1, i], row_table[k, b1 - (1 << k), i])


@numba.njit(cache=True, nogil=True)
def block_min(table, log2, bi0, bi1, bj0, bj1):  # type: ignore[no-untyped-def]
    """Minimum of the reach image over the blocks ``[bi0, bi1] x [bj0, bj1]``, from the 2-D table of :func:`reach_tables_kernel`.

    The table holds the square runs, ``table[k]`` of ``2**k`` by ``2**k`` blocks. The
    runs of the rectangle's short side, ``2**k`` with k its floor(log2), are read at
    both ends of that side and along the long one, stepped by their own length, the
    last step flush with its end: four look-ups for a square, two a step for
    another. Every run read lies inside the rectangle, so the minimum is of exactly
    its blocks.
    """
    ky = log2[bi1 - bi0 + 1]
    kx = log2[bj1 - bj0 + 1]
    k = min(ky, kx)
    w = 1 << k
    wide = kx > ky
    # the long side's run starts, stepped by w, and the short side's two ends
    s, last = (bj0, bj1 - w + 1) if wide else (bi0, bi1 - w + 1)
    e0, e1 = (bi0, bi1 - w + 1) if wide else (bj0, bj1 - w + 1)
    m = np.float32(np.inf)
    while True:
        s = min(s, last)
        if wide:
            m = min(m, min(table[k, e0, s], table[k, e1, s]))
        else:
            m = min(m, min(table[k, s, e0], table[k, s, e1]))
        if s == last:
            return m
        s += w


@numba.njit(cache=True, nogil=True, error_model="numpy")
def check_rows(q_W, rows, prm, table, row_table, reach, depth, x_r, y_r, log2, block_px, out, until_collision=False):  # type: ignore[no-untyped-def]
    """:func:`check_kernel` of the rows ``rows`` of ``q_W`` into the same rows of ``out`` (N,) int8.

    For the compiled loops that check points in passes of their own. With
    ``until_collision`` the rows are checked in order and the first COLLISION ends
    the pass (the rows after it are left as they were).
    """
    H, W = depth.shape
    fx, fy, cx, cy = prm[P_CAM], prm[P_CAM + 1], prm[P_CAM + 2], prm[P_CAM + 3]
    min_r, max_r = prm[P_CAM + 4], prm[P_CAM + 5]
    rel_eps, px_eps = prm[P_CAM + 6], prm[P_CAM + 7]
    psi_x, psi_y, psi_z = prm[P_PSI], prm[P_PSI + 1], prm[P_PSI + 2]
    cover = prm[P_COVER]
    sign = prm[P_SIGN]
    a = prm[P_A_CW : P_A_CW + 9]
    o0, o1, o2 = prm[P_P_WC], prm[P_P_WC + 1], prm[P_P_WC + 2]
    # shield centre offset in F_C: b_C + A_CW e_x psi_x; corner offsets A_CW (0, y, z)
    # for y in (y_lo, y_hi), z in (z_lo, z_hi): +-psi for the thesis's square, per point
    # for a widened one
    c0 = np.empty(3)
    corner = np.empty((4, 3))
    y_lo, y_hi, z_lo, z_hi = -psi_y, psi_y, -psi_z, psi_z
    for r in range(3):
        c0[r] = prm[P_B_C + r] + a[3 * r] * psi_x
        corner[0, r] = a[3 * r + 1] * y_hi + a[3 * r + 2] * z_hi
        corner[1, r] = a[3 * r + 1] * y_lo + a[3 * r + 2] * z_hi
        corner[2, r] = a[3 * r + 1] * y_lo + a[3 * r + 2] * z_lo
        corner[3, r] = a[3 * r + 1] * y_hi + a[3 * r + 2] * z_lo
    u = np.empty(4)
    v = np.empty(4)
    eu = np.empty(4)
    ev = np.empty(4)
    qs = np.empty(3)
    for ii in range(rows.shape[0]):
        m = rows[ii]
        out[m] = _OUT_OF_VIEW
        # into the shield frame
        for r in range(3):
            qs[r] = (
                prm[P_R_SW + 3 * r] * q_W[m, 0] + prm[P_R_SW + 3 * r + 1] * q_W[m, 1] + prm[P_R_SW + 3 * r + 2] * q_W[m, 2]
            )
        cc0 = a[0] * qs[0] + a[1] * qs[1] + a[2] * qs[2] + c0[0]
        cc1 = a[3] * qs[0] + a[4] * qs[1] + a[5] * qs[2] + c0[1]
        cc2 = a[6] * qs[0] + a[7] * qs[1] + a[8] * qs[2] + c0[2]
        if cover > 0.0:
            y_lo, y_hi = cover_extent(qs[0] - o0, qs[1] - o1, psi_x, psi_y, cover)
            z_lo, z_hi = cover_extent(qs[0] - o0, qs[2] - o2, psi_x, psi_z, cover)
            if not (y_lo == y_lo and z_lo == z_lo):
                continue  # OUT_OF_VIEW: no shield shows the body whole
            for r in range(3):
                corner[0, r] = a[3 * r + 1] * y_hi + a[3 * r + 2] * z_hi
                corner[1, r] = a[3 * r + 1] * y_lo + a[3 * r + 2] * z_hi
                corner[2, r] = a[3 * r + 1] * y_lo + a[3 * r + 2] * z_lo
                corner[3, r] = a[3 * r + 1] * y_hi + a[3 * r + 2] * z_lo
        # 1. the view volume (NaN fails every comparison)
        ok = True
        u_lo, u_hi, v_lo, v_hi = math.inf, -math.inf, math.inf, -math.inf
        for k in range(4):
            z = cc2 + corner[k, 2]
            if not (z >= min_r and z <= max_r):
                ok = False
                break
            u[k] = (cc0 + corner[k, 0]) / z * fx + cx
            v[k] = (cc1 + corner[k, 1]) / z * fy + cy
            if not (u[k] >= -0.5 and u[k] <= W - 0.5 and v[k] >= -0.5 and v[k] <= H - 0.5):
                ok = False
                break
            u_lo, u_hi = min(u_lo, u[k]), max(u_hi, u[k])
            v_lo, v_hi = min(v_lo, v[k]), max(v_hi, v[k])
        if not ok:
            continue
        # pixel centres in the quad's bounding box, grown by the pixel margin
        j0 = min(max(math.ceil(u_lo - px_eps), 0), W - 1)
        j1 = min(max(math.floor(u_hi + px_eps), 0), W - 1)
        i0 = min(max(math.ceil(v_lo - px_eps), 0), H - 1)
        i1 = min(max(math.floor(v_hi + px_eps), 0), H - 1)
        if j0 > j1 or i0 > i1:
            out[m] = _FREE  # covers no pixel centre
            continue
        thr = sign * (qs[0] + psi_x - prm[P_P_WC])
        res = -1
        if thr > 0.0:
            thr_hi = thr * (1.0 + rel_eps)
            thr_lo = thr * (1.0 - rel_eps)
            # 2. FREE on the blocks covering the bounding box
            mn = block_min(table, log2, i0 // block_px, i1 // block_px, j0 // block_px, j1 // block_px)
            if mn > thr_hi:
                out[m] = _FREE
                continue
            # 3. row by row
            for k in range(4):
                eu[k] = u[(k + 1) % 4] - u[k]
                ev[k] = v[(k + 1) % 4] - v[k]
            mo = math.inf
            mi = math.inf
            w1 = W - 1
            for i in range(i0, i1 + 1):
                vr = float(i)
                vq = min(max(vr, v_lo), v_hi)  # clamped into the quad's v-range (outer set)
                lo, hi = math.inf, -math.inf
                for k in range(4):
                    if ev[k] == 0.0:
                        if v[k] == vq:  # an edge along this row: its start (its end starts the next)
                            lo, hi = min(lo, u[k]), max(hi, u[k])
                        continue
                    t = (vq - v[k]) / ev[k]
                    if t >= 0.0 and t <= 1.0:
                        c = u[k] + t * eu[k]
                        lo, hi = min(lo, c), max(hi, c)
                inner = vr >= v_lo + px_eps and vr <= v_hi - px_eps
                jo0 = w1 + 1 if lo == math.inf else min(max(math.ceil(lo - px_eps), 0), w1 + 1)
                jo1 = -1 if hi == -math.inf else min(max(math.floor(hi + px_eps), -1), w1)
                if jo0 <= jo1:
                    mo = min(mo, row_min(reach, row_table, log2, i, jo0, jo1))
                if inner:
                    ji0 = w1 + 1 if lo == math.inf else min(max(math.ceil(lo + px_eps), 0), w1 + 1)
                    ji1 = -1 if hi == -math.inf else min(max(math.floor(hi - px_eps), -1), w1)
                    if ji0 <= ji1:
                        mi = min(mi, row_min(reach, row_table, log2, i, ji0, ji1))
                        if mi < thr_lo:
                            break
            if mi < thr_lo:
                res = _COLLISION
            elif mo > thr_hi:
                res = _FREE
        if res < 0:
            # 4. pixel by pixel on the bounding box grown by one pixel
            res = _FREE
            R = prm[P_R_WC : P_R_WC + 9]
            h = qs[0] + psi_x - o0
            for i in range(max(i0 - 1, 0), min(i1 + 1, H - 1) + 1):
                yr = y_r[i]
                for j in range(max(j0 - 1, 0), min(j1 + 1, W - 1) + 1):
                    xr = x_r[j]
                    ddx = R[0] * xr + R[1] * yr + R[2]
                    ddy = R[3] * xr + R[4] * yr + R[5]
                    ddz = R[6] * xr + R[7] * yr + R[8]
                    t = h / ddx  # optical depth of the hit (r_C has z = 1)
                    hy = o1 + t * ddy - qs[1]
                    hz = o2 + t * ddz - qs[2]
                    if t > 0 and y_lo <= hy <= y_hi and z_lo <= hz <= z_hi and not (depth[i, j] > t):
                        res = _COLLISION
                        break
                if res == _COLLISION:
                    break
        out[m] = res
        if until_collision and res == _COLLISION:
            return


@numba.njit(cache=True, nogil=True)
def check_into(q_W, prm, table, row_table, reach, depth, x_r, y_r, log2, block_px, out, until_collision=False):  # type: ignore[no-untyped-def]
    """:func:`check_kernel` into ``out`` (N,) int8, for the fused loops that call it."""
    check_rows(q_W, np.arange(q_W.shape[0]), prm, table, row_table, reach, depth, x_r, y_r, log2, block_px, out, until_collision)


@numba.njit(int8[::1](_in(float64, 2), *CHECK_INPUT_TYPES), cache=True, nogil=True, error_model="numpy")
def check_kernel(q_W, prm, table, row_table, reach, depth, x_r, y_r, log2, block_px):  # type: ignore[no-untyped-def]
    """P(q) (0 FREE, 1 COLLISION, 2 OUT_OF_VIEW) of each row of ``q_W`` (N, 3) in F_W.

    ``prm``: the parameter vector (offsets ``P_*``); ``table``, ``row_table``: the
    prepared frame's sparse tables of the reach image; ``depth``: its effective depth;
    ``x_r``, ``y_r``: the normalised image coordinates of the pixel columns and rows;
    ``log2``: floor(log2(k)) for k >= 1.
    """
    out = np.empty(q_W.shape[0], dtype=np.int8)
    check_into(q_W, prm, table, row_table, reach, depth, x_r, y_r, log2, block_px, out)
    return out


@numba.njit(cache=True, nogil=True, inline="always")
def _far(x, min_range):  # type: ignore[no-untyped-def]
    """A depth pixel as a float, NaN and values below ``min_range`` as +inf."""
    v = float(x)
    return v if v >= min_range else math.inf


@numba.njit(cache=True, nogil=True, inline="always")
def _median9(p0, p1, p2, p3, p4, p5, p6, p7, p8):  # type: ignore[no-untyped-def]
    """The 5th smallest of nine values, by the 19 compare-exchanges of Paeth's median network."""
    p1, p2 = min(p1, p2), max(p1, p2)
    p4, p5 = min(p4, p5), max(p4, p5)
    p7, p8 = min(p7, p8), max(p7, p8)
    p0, p1 = min(p0, p1), max(p0, p1)
    p3, p4 = min(p3, p4), max(p3, p4)
    p6, p7 = min(p6, p7), max(p6, p7)
    p1, p2 = min(p1, p2), max(p1, p2)
    p4, p5 = min(p4, p5), max(p4, p5)
    p7, p8 = min(p7, p8), max(p7, p8)
    p0, p3 = min(p0, p3), max(p0, p3)
    p5, p8 = min(p5, p8), max(p5, p8)
    p4, p7 = min(p4, p7), max(p4, p7)
    p3, p6 = min(p3, p6), max(p3, p6)
    p1, p4 = min(p1, p4), max(p1, p4)
    p2, p5 = min(p2, p5), max(p2, p5)
    p4, p7 = min(p4, p7), max(p4, p7)
    p4, p2 = min(p4, p2), max(p4, p2)
    p6, p4 = min(p6, p4), max(p6, p4)
    p4, p2 = min(p4, p2), max(p4, p2)
    return p4


@numba.njit(
    types.Tuple((float64[:, ::1], float64[::1]))(
        _in(float32, 2), int64, int64, int64, int64, int64, float64, float64, float64, float64, float64, float64
    ),
    cache=True,
    nogil=True,
)
def block_returns_kernel(depth, b, h, w, g, first, min_range, max_range, fx, fy, cx, cy):  # type: ignore[no-untyped-def]
    """Rays scaled to depth (N, 3) in F_C and optical depths (N,) of the blocks that return.

    Per block (i, j) of side ``b`` (row-major order), the median of its 3 x 3 pixel
    lattice ``(i b + first + g r, j b + first + g c)``, r, c in {0, 1, 2}, NaN and
    values below ``min_range`` counting as +inf; a block returns when that median is
    at most ``max_range``, on the ray of pixel ``(i b + b // 2, j b + b // 2)``. Used by
    :func:`app.perception.memory.frame_returns`.
    """
    med = np.empty((h, w))
    n = 0
    for i in range(h):
        r0, r1, r2 = i * b + first, i * b + first + g, i * b + first + 2 * g
        for j in range(w):
            c0, c1, c2 = j * b + first, j * b + first + g, j * b + first + 2 * g
            d = _median9(
                _far(depth[r0, c0], min_range),
                _far(depth[r0, c1], min_range),
                _far(depth[r0, c2], min_range),
                _far(depth[r1, c0], min_range),
                _far(depth[r1, c1], min_range),
                _far(depth[r1, c2], min_range),
                _far(depth[r2, c0], min_range),
                _far(depth[r2, c1], min_range),
                _far(depth[r2, c2], min_range),
            )
            med[i, j] = d
            if d <= max_range:
                n += 1
    rays = np.empty((n, 3))
    dz = np.empty(n)
    a = 0
    for i in range(h):
        yr = (float(b // 2 + b * i) - cy) / fy
        for j in range(w):
            d = med[i, j]
            if d <= max_range:
                xr = (float(b // 2 + b * j) - cx) / fx
                rays[a, 0] = xr * d
                rays[a, 1] = yr * d
                rays[a, 2] = d
                dz[a] = d
                a += 1
    return rays, dz


@numba.njit(
    types.Tuple((float64[:, ::1], float64[::1]))(
        _in(float32, 2),
        int64,
        int64,
        int64,
        int64,
        int64,
        float64,
        float64,
        float64,
        float64,
        float64,
        float64,
        _in(float64, 2),
        _in(float64, 1),
    ),
    cache=True,
    nogil=True,
)
def block_points_kernel(depth, b, h, w, g, first, min_range, max_range, fx, fy, cx, cy, R_WC, p_WC):  # type: ignore[no-untyped-def]
    """:func:`block_returns_kernel`'s returns as points (N, 3) in F_W: ``p_WC + R_WC r`` for each scaled ray r.

    One pass where the product and the sum were two array operations a frame
    (summed in index order; BLAS may round the last bit otherwise).
    """
    rays, dz = block_returns_kernel(depth, b, h, w, g, first, min_range, max_range, fx, fy, cx, cy)
    n = rays.shape[0]
    pts = np.empty((n, 3))
    for a in range(n):
        x, y, z = rays[a, 0], rays[a, 1], rays[a, 2]
        for r in range(3):
            pts[a, r] = p_WC[r] + (R_WC[r, 0] * x + R_WC[r, 1] * y + R_WC[r, 2] * z)
    return pts, dz


_KEY_BITS = 21
_KEY_OFFSET = 1 << (_KEY_BITS - 1)


@numba.njit(cache=True, nogil=True)
def _cube_keys(p, cell):  # type: ignore[no-untyped-def]
    """:func:`cell_keys_kernel`, for the loops that call it."""
    n = p.shape[0]
    out = np.empty(n, dtype=np.int64)
    for k in range(n):
        cx = int64(math.floor(p[k, 0] / cell)) + _KEY_OFFSET
        cy = int64(math.floor(p[k, 1] / cell)) + _KEY_OFFSET
        cz = int64(math.floor(p[k, 2] / cell)) + _KEY_OFFSET
        out[k] = (cx << (2 * _KEY_BITS)) | (cy << _KEY_BITS) | cz
    return out


@numba.njit(int64[::1](_in(float64, 2), float64), cache=True, nogil=True)
def cell_keys_kernel(p, cell):  # type: ignore[no-untyped-def]
    """Packed keys of the cubes of side ``cell`` that hold the points ``p`` (N, 3)."""
    return _cube_keys(p, cell)


@numba.njit(cache=True, nogil=True)
def nearest_d2_near(qx, qy, qz, pts, keys, cell, runs):  # type: ignore[no-untyped-def]
    """The squared distance from (qx, qy, qz) to the nearest of ``pts`` in the 27 cubes around its own.

    See :func:`nearest_within_kernel`; +inf when those cubes hold none. ``runs``
    (12,) int64, kept between the calls of one path (-1s to start): the
    cube of the last point and where each of the 9 columns of cubes around it
    starts in ``keys``. A point in the same cube as the one before (most samples
    of a rollout, a few centimetres apart, in cubes of a few decimetres) reuses
    them instead of searching the keys again; the points looked at, and so the
    distance, are the same.
    """
    cx = int64(math.floor(qx / cell)) + _KEY_OFFSET
    cy = int64(math.floor(qy / cell)) + _KEY_OFFSET
    cz = int64(math.floor(qz / cell)) + _KEY_OFFSET
    same = runs[0] == cx and runs[1] == cy and runs[2] == cz
    if not same:
        runs[0], runs[1], runs[2] = cx, cy, cz
    best = math.inf
    c = 3
    for dx in range(-1, 2):
        for dy in range(-1, 2):
            # the three cubes stacked along z are consecutive in key order
            column = ((cx + dx) << (2 * _KEY_BITS)) | ((cy + dy) << _KEY_BITS)
            last = column | (cz + 1)
            if same:
                i = runs[c]
            else:
                i = np.searchsorted(keys, column | (cz - 1))
                runs[c] = i
            c += 1
            while i < keys.shape[0] and keys[i] <= last:
                ex, ey, ez = pts[i, 0] - qx, pts[i, 1] - qy, pts[i, 2] - qz
                d2 = ex * ex + ey * ey + ez * ez
                if d2 < best:
                    best = d2
                i += 1
    return best


@numba.njit(float64[::1](_in(float64, 2), _in(float64, 2), _in(int64, 1), float64, float64), cache=True, nogil=True)
def nearest_within_kernel(q, pts, keys, cell, upper):  # type: ignore[no-untyped-def]
    """Distance from each query (M, 3) to the nearest of ``pts`` (N, 3), +inf unless < ``upper``.

    ``pts`` are sorted by their ``keys`` (:func:`cell_keys_kernel` with side ``cell``,
    which must exceed ``upper``: then every point nearer than ``upper`` lies in one of
    the 27 cubes around the query's, 9 stacks of 3 consecutive keys). The distance is ``sqrt`` of the sum of the
    squared differences, x, y, z in that order, compared squared, as
    scipy's cKDTree does.
    """
    m = q.shape[0]
    out = np.empty(m)
    upper2 = upper * upper
    runs = np.full(12, -1, dtype=np.int64)
    for a in range(m):
        best = nearest_d2_near(q[a, 0], q[a, 1], q[a, 2], pts, keys, cell, runs)
        out[a] = math.sqrt(best) if best < upper2 else math.inf
    return out


_in_image = types.Array(float32, 2, "C", readonly=True)


@numba.njit(types.Tuple((float32[:, ::1], int64))(_in_image, float32, float32), cache=True, nogil=True)
def depth_policy_kernel(d, min_r, max_r):  # type: ignore[no-untyped-def]
    """(out, holes) of :func:`app.perception.collision.effective_depth` before its hole filter.

    ``out``: 0 where ``d < min_r``, +inf where ``d > max_r``, ``d`` elsewhere, and 0
    at the ``holes`` (not ``d > 0``: NaN, 0, negative), which are counted. The
    comparisons are float32's, as numpy's of a float32 image with a Python float.
    Written as selects over the flat image, which the compiler vectorises.
    """
    out = np.empty(d.shape, dtype=np.float32)
    fd, fo = d.ravel(), out.ravel()
    zero, inf = np.float32(0.0), np.float32(np.inf)
    holes = 0
    for k in range(fd.shape[0]):
        v = fd[k]
        o = zero if v < min_r else v
        o = inf if v > max_r else o
        hole = not v > zero
        fo[k] = zero if hole else o
        holes += hole
    return out, holes


@numba.njit(float32[:, ::1](_in_image, _in_image, float32), cache=True, nogil=True)
def hole_work_kernel(d, out, far):  # type: ignore[no-untyped-def]
    """The image the hole filter erodes: ``out`` with +inf at the holes of ``d`` and ``far`` beyond range."""
    work = np.empty(d.shape, dtype=np.float32)
    fd, fo, fw = d.ravel(), out.ravel(), work.ravel()
    inf = np.float32(np.inf)
    for k in range(fd.shape[0]):
        o = fo[k]
        w = far if o == inf else o
        fw[k] = w if fd[k] > np.float32(0.0) else inf
    return work


@numba.njit(types.void(float32[:, ::1], _in_image, _in_image, float32), cache=True, nogil=True)
def hole_fill_kernel(out, work, filled, far):  # type: ignore[no-untyped-def]
    """Each hole of ``out`` (+inf in ``work``) from the eroded image ``filled``, in place.

    No valid neighbour (+inf) is an obstacle at the lens (0); ``far`` (only rays
    beyond range around it) is +inf.
    """
    fo, fw, ff = out.ravel(), work.ravel(), filled.ravel()
    zero, inf = np.float32(0.0), np.float32(np.inf)
    for k in range(fo.shape[0]):
        f = ff[k]
        g = zero if f == inf else (inf if f == far else f)
        fo[k] = g if fw[k] == inf else fo[k]


@numba.njit(
    types.Tuple((float32[:, ::1], float32[:, :, ::1], float32[:, :, ::1]))(
        _in(float32, 2), _in(float64, 1), _in(float64, 1), float64, float64, float64, int64, int64, int64, int64
    ),
    cache=True,
    nogil=True,
)
def reach_tables_kernel(d_eff, x_r, y_r, g_x, g_y, g_0, block_px, ly, lx, lr):  # type: ignore[no-untyped-def]
    """The per-frame arrays of :meth:`app.perception.collision.CollisionChecker.prepare`.

    ``reach = float32(d_eff * g)`` with ``g = g_x x_r[j] + (g_y y_r[i] + g_0)``,
    -inf where not g > 0; the 2-D sparse table (min(ly, lx), Hb, Wb) of its minima
    over the square runs of ``2**k`` by ``2**k`` blocks of ``block_px`` pixels (the
    border beyond the image +inf), for :func:`block_min`; and the column-major row
    tables (lr, Wr, H): the minima of each row's runs of ``2**k`` blocks of
    :data:`ROW_BLOCK_PX` pixels (a row's last block may be short), for
    :func:`row_min`; +inf where a run passes the row's end. The same floats as the
    array expressions they replace: one product and one rounding a pixel, and minima
    (each the leftmost of a tie, as a scan keeps it; ``d_eff``,
    :func:`~app.perception.collision.effective_depth`'s, holds no NaN).

    Every run shape of the 2-D table (ly x lx of them) was 3.2 MB a frame at 640x360,
    and writing it was most of the frame's preparation; the squares are 0.4 MB. The
    image is read in one pass, a pixel row at a time.
    """
    H, W = d_eff.shape
    reach = np.empty((H, W), dtype=np.float32)
    ninf = np.float32(-np.inf)
    pinf = np.float32(np.inf)
    b = block_px
    hb, wb = (H + b - 1) // b, (W + b - 1) // b
    # the square runs 2**k by 2**k blocks (k < min(ly, lx): every square that fits),
    # the blocks beyond the border +inf
    n_sq = min(ly, lx)
    table = np.empty((n_sq, hb, wb), dtype=np.float32)
    rb = ROW_BLOCK_PX
    nb = (W + rb - 1) // rb
    rows = np.empty((lr, nb, H), dtype=np.float32)
    nf = W // rb  # whole blocks of the row tables
    half = np.empty(4 * nf, dtype=np.float32)
    quarter = np.empty(2 * nf, dtype=np.float32)
    col = np.empty(W, dtype=np.float32)
    # one pass over the image, a pixel row at a time while it is in the cache: its
    # reach, its blocks of the row tables, and its block row's column minima
    for i in range(H):
        gi = g_y * y_r[i] + g_0
        r = reach[i]
        for j in range(W):
            g = g_x * x_r[j] + gi
            v = np.float32(float64(d_eff[i, j]) * g)
            r[j] = v if g > 0.0 else ninf
        # the row's blocks of 8 by a tournament of pairs in three rounds (ROW_BLOCK_PX
        # is 8), contiguous, which the compiler vectorises: the left of a tie wins, so
        # each block's minimum is the pixel a scan from its left would keep
        for j in range(4 * nf):
            x, y = r[2 * j], r[2 * j + 1]
            half[j] = y if y < x else x
        for j in range(2 * nf):
            x, y = half[2 * j], half[2 * j + 1]
            quarter[j] = y if y < x else x
        for c in range(nf):
            x, y = quarter[2 * c], quarter[2 * c + 1]
            rows[0, c, i] = y if y < x else x
        for c in range(nf, nb):  # a short last block
            m = pinf
            for j in range(c * rb, W):
                v = r[j]
                m = v if v < m else m
            rows[0, c, i] = m
        if i % b == 0:
            for j in range(W):
                col[j] = r[j]
        else:
            for j in range(W):
                v = r[j]
                col[j] = v if v < col[j] else col[j]
        if i % b == b - 1 or i == H - 1:
            # the block row is whole: each block's minimum of its column minima
            bi = i // b
            for bj in range(wb):
                j0 = bj * b
                m = col[j0]
                for j in range(j0 + 1, min(j0 + b, W)):
                    v = col[j]
                    m = v if v < m else m
                table[0, bi, bj] = m
    # each square from the one half its side: twice as wide (a scratch level), then
    # twice as tall
    wide = np.empty((hb, wb), dtype=np.float32)
    for k in range(1, n_sq):
        s = 1 << (k - 1)
        for bi in range(hb):
            for bj in range(wb - s):
                wide[bi, bj] = min(table[k - 1, bi, bj], table[k - 1, bi, bj + s])
            for bj in range(max(wb - s, 0), wb):
                wide[bi, bj] = table[k - 1, bi, bj]
        for bi in range(hb - s):
            for bj in range(wb):
                table[k, bi, bj] = min(wide[bi, bj], wide[bi + s, bj])
        for bi in range(max(hb - s, 0), hb):
            for bj in range(wb):
                table[k, bi, bj] = wide[bi, bj]
    for k in range(1, lr):
        s = 1 << (k - 1)
        for c in range(nb - s):
            for i in range(H):
                rows[k, c, i] = min(rows[k - 1, c, i], rows[k - 1, c + s, i])
        for c in range(max(nb - s, 0), nb):
            for i in range(H):
                rows[k, c, i] = np.inf
    return reach, table, rows


@numba.njit(cache=True, nogil=True)
def _voxel_keys(p, voxel):  # type: ignore[no-untyped-def]
    """(keys, ok): ``floor(p / voxel)`` packed as :meth:`app.perception.memory.PointMemory.add_returns` packs it.

    ``ok`` is False when a component falls outside the 21 bits (or is NaN).
    """
    n = p.shape[0]
    keys = np.empty(n, dtype=np.int64)
    lim = float(_KEY_OFFSET)
    for k in range(n):
        key = int64(0)
        for c in range(3):
            f = math.floor(p[k, c] / voxel)
            if not (f >= -lim and f < lim):
                return keys, False
            key = (key << _KEY_BITS) | (int64(f) + _KEY_OFFSET)
        keys[k] = key
    return keys, True


@numba.njit(cache=True, nogil=True)
def _first_of_each_key(keys, order):  # type: ignore[no-untyped-def]
    """The index of the first occurrence of each distinct key, in key order (``order`` sorts ``keys``)."""
    out = np.empty(order.shape[0], dtype=np.int64)
    m = 0
    i = 0
    while i < order.shape[0]:
        key = keys[order[i]]
        first = order[i]
        i += 1
        while i < order.shape[0] and keys[order[i]] == key:
            if order[i] < first:
                first = order[i]
            i += 1
        out[m] = first
        m += 1
    return out[:m]


@numba.njit(
    types.Tuple((float64[:, ::1], float64[::1], int64[::1], int64[::1], int64[::1], float64[:, ::1], numba.boolean))(
        _in(float64, 2),
        _in(float64, 1),
        float64,
        _in(float64, 2),
        _in(float64, 1),
        _in(int64, 1),
        _in(int64, 1),
        _in(int64, 1),
        float64,
        float64,
        float64,
        float64,
    ),
    cache=True,
    nogil=True,
)
def memory_add_kernel(returns, depth, max_depth, old_pts, old_stamps, old_keys, old_order, old_cubes, t, keep_s, voxel, cell):  # type: ignore[no-untyped-def]
    """(points, stamps, voxel keys, grid order, grid keys, grid points, ok) of :meth:`app.perception.memory.PointMemory.add_returns`.

    The returns (N, 3) seen at ``t`` whose optical ``depth`` (N,) is at most
    ``max_depth`` (all of them when ``depth`` is empty), and the kept points younger
    than ``keep_s``, one a voxel of side ``voxel``: the first of each voxel with the
    new ones first, in the order of the voxels' packed keys (what ``np.unique(key,
    return_index=True)`` picks). ``old_keys`` are the kept points' voxel keys; while
    they are in that order (as this leaves them), only the new points are sorted and
    the two merged. Then the search grid for cubes of side ``cell``
    (:meth:`~app.perception.memory.PointMemory.grid`): the indices of the points in
    the order of their cube keys (any order within a cube: the search takes the
    minimum), those keys, and the points in that order. The kept points' grid
    (``old_order``, ``old_cubes``, for the same ``cell``) is filtered and merged with
    the new points' sorted, so that no step sorts the whole memory. ``ok`` is False
    when a point lies too far from the origin to index.
    """
    n_new = 0
    for i in range(returns.shape[0]):
        if depth.shape[0] == 0 or depth[i] <= max_depth:
            n_new += 1
    new = np.empty((n_new, 3))
    j = 0
    for i in range(returns.shape[0]):
        if depth.shape[0] == 0 or depth[i] <= max_depth:
            new[j, 0], new[j, 1], new[j, 2] = returns[i, 0], returns[i, 1], returns[i, 2]
            j += 1
    k_new, ok = _voxel_keys(new, voxel)
    if not ok:
        e = np.empty(0, dtype=np.int64)
        return np.empty((0, 3)), np.empty(0), e, e, e, np.empty((0, 3)), False
    n_old = old_pts.shape[0]
    lim = t - keep_s
    sorted_old = True
    for i in range(1, n_old):
        if old_keys[i] <= old_keys[i - 1]:
            sorted_old = False
            break
    # the picks in voxel order: i >= 0 a new point, -1 - i a kept one
    if sorted_old:
        fn = _first_of_each_key(k_new, np.argsort(k_new))
        pick = np.empty(fn.shape[0] + n_old, dtype=np.int64)
        a, b, m = 0, 0, 0
        while b < n_old and not old_stamps[b] >= lim:
            b += 1
        while a < fn.shape[0] or b < n_old:
            if b >= n_old or (a < fn.shape[0] and k_new[fn[a]] <= old_keys[b]):
                if b < n_old and k_new[fn[a]] == old_keys[b]:
                    b += 1  # the newer sighting of that voxel stays
                pick[m] = fn[a]
                a += 1
            else:
                pick[m] = -1 - b
                b += 1
            m += 1
            while b < n_old and not old_stamps[b] >= lim:
                b += 1
        pick = pick[:m]
    else:
        n_young = 0
        for i in range(n_old):
            if old_stamps[i] >= lim:
                n_young += 1
        keys = np.empty(n_new + n_young, dtype=np.int64)
        src = np.empty(n_new + n_young, dtype=np.int64)
        keys[:n_new] = k_new
        for i in range(n_new):
            src[i] = i
        j = n_new
        for i in range(n_old):
            if old_stamps[i] >= lim:
                keys[j] = old_keys[i]
                src[j] = -1 - i
                j += 1
        first = _first_of_each_key(keys, np.argsort(keys))
        pick = np.empty(first.shape[0], dtype=np.int64)
        for i in range(first.shape[0]):
            pick[i] = src[first[i]]
    m = pick.shape[0]
    pts = np.empty((m, 3))
    stamps = np.empty(m)
    keys_out = np.empty(m, dtype=np.int64)
    old_to_out = np.full(n_old, -1, dtype=np.int64)
    n_fresh = 0
    for i in range(m):
        s = pick[i]
        if s >= 0:
            pts[i, 0], pts[i, 1], pts[i, 2] = new[s, 0], new[s, 1], new[s, 2]
            stamps[i] = t
            keys_out[i] = k_new[s]
            n_fresh += 1
        else:
            s = -1 - s
            pts[i, 0], pts[i, 1], pts[i, 2] = old_pts[s, 0], old_pts[s, 1], old_pts[s, 2]
            stamps[i] = old_stamps[s]
            keys_out[i] = old_keys[s]
            old_to_out[s] = i
    # the grid: the new points' cubes sorted, merged with the kept points' grid
    fresh = np.empty(n_fresh, dtype=np.int64)
    j = 0
    for i in range(m):
        if pick[i] >= 0:
            fresh[j] = i
            j += 1
    fk = _cube_keys(pts[fresh], cell)
    fo = np.argsort(fk)
    order = np.empty(m, dtype=np.int64)
    cubes = np.empty(m, dtype=np.int64)
    a, b, k = 0, 0, 0
    while b < old_order.shape[0] and old_to_out[old_order[b]] < 0:
        b += 1
    while a < n_fresh or b < old_order.shape[0]:
        if b >= old_order.shape[0] or (a < n_fresh and fk[fo[a]] <= old_cubes[b]):
            order[k], cubes[k] = fresh[fo[a]], fk[fo[a]]
            a += 1
        else:
            order[k], cubes[k] = old_to_out[old_order[b]], old_cubes[b]
            b += 1
            while b < old_order.shape[0] and old_to_out[old_order[b]] < 0:
                b += 1
        k += 1
    gpts = np.empty((m, 3))
    for i in range(m):
        s = order[i]
        gpts[i, 0], gpts[i, 1], gpts[i, 2] = pts[s, 0], pts[s, 1], pts[s, 2]
    return pts, stamps, keys_out, order, cubes, gpts, True


@numba.njit(cache=True, nogil=True, inline="always")
def _usable(states, p, k, d, steps, dirs, margin_steps, margin_planes):  # type: ignore[no-untyped-def]
    """Whether candidate (plane p, ring k, direction d) and its margin are FREE (0) in ``states``."""
    for j in range(margin_steps + 1):
        if states[(p * steps + k + j) * dirs + d] != 0:
            return False
    for j in range(1, margin_planes + 1):
        if states[((p + j) * steps + k) * dirs + d] != 0:
            return False
    return True


@numba.njit(
    numba.boolean[::1](types.Array(int8, 1, "A", readonly=True), int64, int64, int64, int64, int64),
    cache=True,
    nogil=True,
)
def margin_kernel(states, planes, steps, dirs, margin_steps, margin_planes):  # type: ignore[no-untyped-def]
    """Which escape candidates are FREE (0) with their margins (:func:`app.perception.escape.free_with_margin`).

    ``states`` in layout order (plane, ring, direction); a candidate's margin is the
    ``margin_steps`` rings beyond it in its plane and direction and the same
    candidate in the ``margin_planes`` planes after its own, all inside the layout.
    """
    out = np.zeros(planes * steps * dirs, dtype=np.bool_)
    for p in range(planes - margin_planes):
        for k in range(steps - margin_steps):
            for d in range(dirs):
                out[(p * steps + k) * dirs + d] = _usable(states, p, k, d, steps, dirs, margin_steps, margin_planes)
    return out


@numba.njit(
    types.Tuple((int64[::1], int64))(
        _in(float64, 2),
        _in(int64, 1),
        int64,
        int64,
        int64,
        int64,
        int64,
        int64,
        *CHECK_INPUT_TYPES,
    ),
    cache=True,
    nogil=True,
    error_model="numpy",
)
def escape_pick_kernel(
    pts, order, k_max, planes, steps, dirs, margin_steps, margin_planes, prm, table, row_table, reach, depth, x_r, y_r, log2, block_px
):  # type: ignore[no-untyped-def]
    """(the first ``k_max`` candidates in ``order`` FREE with their margins, candidates checked).

    ``pts`` (P * K * D, 3): an escape search's candidates in layout order
    (:func:`app.perception.escape.escape_candidates`), ``order`` their ranking
    (:func:`~app.perception.escape.rank_candidates`); a candidate's margin is as
    :func:`margin_kernel` has it. What ``order[margin_kernel(check_kernel(pts))[order]][:k_max]``
    gives, but a candidate is checked only when the walk along ``order`` needs it: a
    blocks of 16 of the ranking at a time, until enough are found.
    The rest of the arguments are :func:`check_kernel`'s. The count is -1 (and
    nothing picked) when ``order`` is not a permutation of the candidates.
    """
    n = pts.shape[0]
    seen = np.zeros(n, dtype=np.bool_)
    if order.shape[0] != n:
        return np.empty(0, dtype=np.int64), -1
    for a in range(n):
        c = order[a]
        if c < 0 or c >= n or seen[c]:
            return np.empty(0, dtype=np.int64), -1  # not a ranking of the candidates
        seen[c] = True
    states = np.full(n, -1, dtype=np.int8)
    picks = np.empty(k_max, dtype=np.int64)
    found = 0
    checked = 0
    need = np.empty(n, dtype=np.int64)
    block = 16  # candidates of the ranking whose cells are checked in one pass
    start = 0
    while start < n and found < k_max:
        stop = min(start + block, n)
        m = 0
        for a in range(start, stop):
            c = order[a]
            p, rest = c // (steps * dirs), c % (steps * dirs)
            k, d = rest // dirs, rest % dirs
            if p >= planes - margin_planes or k >= steps - margin_steps:
                continue  # its margin lies outside the layout: never usable
            for j in range(margin_steps + 1):
                cell = (p * steps + k + j) * dirs + d
                if states[cell] < 0:
                    states[cell] = 3  # queued
                    need[m] = cell
                    m += 1
            for j in range(1, margin_planes + 1):
                cell = ((p + j) * steps + k) * dirs + d
                if states[cell] < 0:
                    states[cell] = 3
                    need[m] = cell
                    m += 1
        if m:
            check_rows(pts, need[:m], prm, table, row_table, reach, depth, x_r, y_r, log2, block_px, states)
            checked += m
        for a in range(start, stop):
            c = order[a]
            p, rest = c // (steps * dirs), c % (steps * dirs)
            k, d = rest // dirs, rest % dirs
            if p >= planes - margin_planes or k >= steps - margin_steps:
                continue
            if _usable(states, p, k, d, steps, dirs, margin_steps, margin_planes):
                picks[found] = c
                found += 1
                if found == k_max:
                    break
        start = stop
    return picks[:found].copy(), checked


@numba.njit(
    int64[::1](_in(float64, 2), _in(float64, 1), float64, float64, float64, _in(float64, 2), float64),
    cache=True,
    nogil=True,
)
def rank_kernel(pts, dist, weight, g_y, g_z, memory, memory_r2):  # type: ignore[no-untyped-def]
    """The ranking of :func:`app.perception.escape.rank_candidates` (its floats, its stable order).

    ``weight`` 0 leaves out the goal line (``g_y``, ``g_z``); ``memory`` (M, 3) the
    points to stay away from (M may be 0), ``memory_r2`` the squared radius.
    """
    n = pts.shape[0]
    score = np.empty(n)
    for i in range(n):
        score[i] = dist[i]
        if weight > 0.0:
            score[i] = score[i] + weight * math.hypot(pts[i, 1] - g_y, pts[i, 2] - g_z)
    if memory.shape[0] > 0 and n > 0:
        top = score.max() + 1.0
        for i in range(n):
            near = False
            for m in range(memory.shape[0]):
                ex, ey, ez = pts[i, 0] - memory[m, 0], pts[i, 1] - memory[m, 1], pts[i, 2] - memory[m, 2]
                if ex * ex + ey * ey + ez * ez <= memory_r2:
                    near = True
                    break
            if near:
                score[i] = score[i] + top
    rounded = np.empty(n)
    np.round(score, 9, rounded)
    return np.argsort(rounded, kind="mergesort")
