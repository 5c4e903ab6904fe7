"""Compiled inner loops of the planner.

The saturated rollout, the heading profile and the trail are scalar recurrences
(each sample depends on the one before), so numpy cannot vectorise them; in the
interpreter the rollout cost about 6 us a sample, the largest part of a plan
cycle. The check of :func:`app.planning.patches.check_rollouts` (the shields, the
near field, the memory's distances and the verdicts,
:func:`check_rollouts_kernel`) is one pass, where about twenty array operations
cost a few microseconds each whatever their size; :func:`seen_add_kernel` merges a
frame's returns into the seen map, :func:`grow_cells_kernel` grows its cells by
the route's inflation, :func:`route_search_kernel` is the route's A* search
over them and :func:`in_sight_kernel` finds its aim, the farthest point in
straight sight; :func:`flown_kernel` rolls PX4's cascade forward over the queue
and a plan (:class:`app.planning.loop.FlownPath`). All are compiled ahead of their
first call (the signatures are given, and the machine code is cached beside the
module), allocate only their outputs and a few scratch arrays, and release the
GIL, so the setpoint streamer's thread runs while they do. The arithmetic is the interpreter's, operation for operation: IEEE
double precision with no reassociation or fused multiply-add (numba's default), so
the results are the same floats the Python loops gave. The route search replaced
scipy's Dijkstra, not a Python loop: its routes are as short, but of several
equally short ones it may take another.

Inputs are checked by the callers (:meth:`app.planning.patches.RolloutEngine.rollout`,
:func:`app.planning.patches.follow_yaw`, :func:`app.planning.patches.check_rollouts`);
these functions trust them.
"""

from __future__ import annotations

import math

import numba
import numpy as np
from numba import float64, int8, int64, types

from app.perception.kernels import CHECK_INPUT_TYPES, P_COVER, P_P_WC, P_PSI, P_R_SW, P_R_WC, check_into, nearest_d2_near

__all__ = [
    "rollout_kernel",
    "rollouts_kernel",
    "follow_yaw_kernel",
    "trail_pick_kernel",
    "keep_kernel",
    "rollout_verdicts_kernel",
    "s_curve_kernel",
    "seen_distance_kernel",
    "stop_reach_kernel",
    "stoppable_kernel",
    "check_rollouts_kernel",
    "seen_add_kernel",
    "route_search_kernel",
    "grow_cells_kernel",
    "flown_kernel",
]

_vec = float64[::1]
_mat = float64[:, ::1]
# inputs: any layout, writable or not
_in_vec = types.Array(float64, 1, "A", readonly=True)
_in_mat = types.Array(float64, 2, "A", readonly=True)


@numba.njit(cache=True, nogil=True)
def _rollout_into(p0, v0, ref, gains, a0, n, limits, P, V, A):  # type: ignore[no-untyped-def]
    """The loop of :func:`rollout_kernel`: the states (n + 1, 3) written into ``P``, ``V``, ``A``."""
    T, a_max, v_max, vz_max, j_max = limits[0], limits[1], limits[2], limits[3], limits[4]
    drag, budget, onset = limits[5], limits[6], limits[7]
    budget2 = budget * budget
    onset_on = onset == onset
    dd_max = onset * T if onset_on else math.inf
    keep = 1.0 - drag * T
    kpx, kpy, kpz = gains[0, 0], gains[0, 1], gains[0, 2]
    kvx, kvy, kvz = gains[1, 0], gains[1, 1], gains[1, 2]
    rx, ry, rz = ref[0], ref[1], ref[2]
    px, py, pz = p0[0], p0[1], p0[2]
    vx, vy, vz = v0[0], v0[1], v0[2]
    pax, pay, paz = a0[0], a0[1], a0[2]
    jerk = j_max == j_max
    da_max = j_max * T if jerk else math.inf
    half_T2 = 0.5 * T * T
    a_max2 = a_max * a_max
    dv_max = a_max * T
    v_max2 = v_max * v_max
    P[0, 0], P[0, 1], P[0, 2] = px, py, pz
    V[0, 0], V[0, 1], V[0, 2] = vx, vy, vz
    for k in range(n + 1):
        # u = -K (x - x_ref), per axis (K is block diagonal)
        ax = -kpx * (px - rx) - kvx * vx
        ay = -kpy * (py - ry) - kvy * vy
        az = -kpz * (pz - rz) - kvz * vz
        a2 = ax * ax + ay * ay + az * az
        if a2 > a_max2:
            s = a_max / math.sqrt(a2)
            ax *= s
            ay *= s
            az *= s
        if jerk:
            # approach the speed limit with the horizontal acceleration along the
            # velocity tapering at j_max / 2 (a_par <= sqrt(j_max (v_max - |v|))),
            # so reaching v_max is no step of the acceleration either
            h = math.sqrt(vx * vx + vy * vy)
            if h > 1e-9:
                a_par = (ax * vx + ay * vy) / h
                room = v_max - h
                cap = math.sqrt(j_max * room) if room > 0.0 else 0.0  # half j_max: slack for the slew
                if a_par > cap:
                    cut = (a_par - cap) / h
                    ax -= cut * vx
                    ay -= cut * vy
        # the thrust budget: the horizontal thrust acceleration a + drag v the
        # autopilot must produce stays within budget; scale a toward zero (its
        # direction kept) to the budget's edge, or, where even a = 0 is beyond it
        # (a start faster than the budget holds), project a + drag v onto the edge
        bx = ax + drag * vx
        by = ay + drag * vy
        if bx * bx + by * by > budget2:
            qa = ax * ax + ay * ay
            qb = drag * (ax * vx + ay * vy)
            qc = drag * drag * (vx * vx + vy * vy) - budget2
            if qc < 0.0:
                s = (-qb + math.sqrt(qb * qb - qa * qc)) / qa
                ax *= s
                ay *= s
            else:
                s = budget / math.sqrt(bx * bx + by * by)
                ax = bx * s - drag * vx
                ay = by * s - drag * vy
        if pax == pax:  # a previous command is known: slew at j_max
            dx, dy, dz = ax - pax, ay - pay, az - paz
            d2 = dx * dx + dy * dy + dz * dz
            if d2 > da_max * da_max:
                s = da_max / math.sqrt(d2)
                ax, ay, az = pax + dx * s, pay + dy * s, paz + dz * s
            if onset_on:
                # the thrust demand's change, (a - a_prev) + drag a_prev T, within
                # onset T: a in the disc of radius onset T about a_prev (1 - drag T)
                cx, cy = pax * keep, pay * keep
                dx, dy = ax - cx, ay - cy
                d2 = dx * dx + dy * dy
                if d2 > dd_max * dd_max:
                    s = dd_max / math.sqrt(d2)
                    ax, ay = cx + dx * s, cy + dy * s
        nvx = vx + ax * T
        nvy = vy + ay * T
        nvz = vz + az * T
        h2 = nvx * nvx + nvy * nvy
        if h2 > v_max2 or nvz > vz_max or nvz < -vz_max:
            # project the next velocity onto the admissible set, then keep the change
            # within a_max T (it already is when v was admissible: projection onto a
            # convex set is non-expansive)
            if h2 > v_max2:
                s = v_max / math.sqrt(h2)
                nvx *= s
                nvy *= s
            nvz = vz_max if nvz > vz_max else (-vz_max if nvz < -vz_max else nvz)
            dx, dy, dz = nvx - vx, nvy - vy, nvz - vz
            d2 = dx * dx + dy * dy + dz * dz
            if d2 > dv_max * dv_max:
                s = dv_max / math.sqrt(d2)
                dx *= s
                dy *= s
                dz *= s
            ax, ay, az = dx / T, dy / T, dz / T
            nvx, nvy, nvz = vx + dx, vy + dy, vz + dz
        A[k, 0], A[k, 1], A[k, 2] = ax, ay, az
        pax, pay, paz = ax, ay, az
        if k == n:
            break
        # exact ZOH step of the double integrator (eq. 4.4)
        px += vx * T + ax * half_T2
        py += vy * T + ay * half_T2
        pz += vz * T + az * half_T2
        vx, vy, vz = nvx, nvy, nvz
        P[k + 1, 0], P[k + 1, 1], P[k + 1, 2] = px, py, pz
        V[k + 1, 0], V[k + 1, 1], V[k + 1, 2] = vx, vy, vz


@numba.njit(
    types.Tuple((_vec, _mat, _mat, _mat))(float64, _in_vec, _in_vec, _in_vec, _in_mat, _in_vec, int64, _in_vec),
    cache=True,
    nogil=True,
)
def rollout_kernel(t0, p0, v0, ref, gains, a0, n, limits):  # type: ignore[no-untyped-def]
    """(t, P, V, A): times (n + 1,) ``t0 + k T`` and states (n + 1, 3) of the saturated
    closed loop from (p0, v0) toward ``ref``.

    ``gains`` (2, 3): the per-axis position and velocity gains of the block-diagonal
    law. ``a0``: the acceleration the start was reached with, NaN where unknown (the
    first command is then free of the jerk limit). ``limits``: (T, a_max, v_max,
    v_z_max, j_max, drag, budget, onset), j_max and onset NaN for none, budget inf
    for none. The loop is the one documented in
    :meth:`app.planning.patches.RolloutEngine.rollout`. (Few arguments: the call's
    type dispatch costs about a microsecond an argument.)
    """
    t = np.empty(n + 1)
    for k in range(n + 1):
        t[k] = t0 + limits[0] * float(k)
    P = np.empty((n + 1, 3))
    V = np.empty((n + 1, 3))
    A = np.empty((n + 1, 3))
    _rollout_into(p0, v0, ref, gains, a0, n, limits, P, V, A)
    return t, P, V, A


@numba.njit(
    types.Tuple((_vec, types.Array(float64, 3, "C"), types.Array(float64, 3, "C"), types.Array(float64, 3, "C")))(
        float64, _in_vec, _in_vec, _in_mat, _in_mat, _in_vec, int64, _in_vec
    ),
    cache=True,
    nogil=True,
)
def rollouts_kernel(t0, p0, v0, refs, gains, a0, n, limits):  # type: ignore[no-untyped-def]
    """:func:`rollout_kernel` toward each row of ``refs`` (M, 3) from the same start, in one call.

    (t, P, V, A): the times (n + 1,), shared, and the states (M, n + 1, 3). Each
    rollout is :func:`rollout_kernel`'s, float for float.
    """
    t = np.empty(n + 1)
    for k in range(n + 1):
        t[k] = t0 + limits[0] * float(k)
    m = refs.shape[0]
    P = np.empty((m, n + 1, 3))
    V = np.empty((m, n + 1, 3))
    A = np.empty((m, n + 1, 3))
    for i in range(m):
        _rollout_into(p0, v0, refs[i], gains, a0, n, limits, P[i], V[i], A[i])
    return t, P, V, A


@numba.njit(float64[::1](_in_mat, float64, float64, float64), cache=True, nogil=True)
def follow_yaw_kernel(v, yaw0, v2_min, step):  # type: ignore[no-untyped-def]
    """Headings turning toward each sample's horizontal velocity by at most ``step``.

    See :func:`app.planning.patches.follow_yaw`; ``v2_min`` is the squared follow speed.
    """
    n = v.shape[0]
    out = np.empty(n)
    yaw = yaw0
    for k in range(n):
        vx, vy = v[k, 0], v[k, 1]
        if k and vx * vx + vy * vy > v2_min:
            a = math.atan2(vy, vx) - yaw
            d = math.atan2(math.sin(a), math.cos(a))
            yaw += max(-step, min(step, d))
        out[k] = yaw
    return out


@numba.njit(
    types.Tuple((int64, numba.boolean))(
        _in_mat, _in_mat, int64, float64, numba.boolean, float64, _in_vec, float64, numba.boolean, float64, float64, float64, float64
    ),
    cache=True,
    nogil=True,
)
def keep_kernel(p, v, n_h, stop2, escape, x_min, ref, tol2, passing, e0, e1, w0, w1):  # type: ignore[no-untyped-def]
    """(samples to keep, whether the checked tail is held) of :meth:`app.planning.hybrid.HybridPlanner._keep`.

    Over a rollout's samples 1 .. ``n_h`` (``p``, ``v``: all its positions and
    velocities): T_h, cut at the first sample slower than ``sqrt(stop2)`` where the
    exit guard holds (GOAL: ``x >= x_min``; ESCAPE: within ``sqrt(tol2)`` of
    ``ref``), the tail held after a full T_h; in ESCAPE with ``passing``, cut at the
    first kept sample past the escape point (``(x - e0) w0 + (y - e1) w1 >= 0``,
    ``w`` the unit direction on), the tail held.
    """
    n = min(n_h, p.shape[0] - 1)
    keep = n
    for k in range(1, n + 1):
        if v[k, 0] * v[k, 0] + v[k, 1] * v[k, 1] + v[k, 2] * v[k, 2] <= stop2:
            if escape:
                dx, dy, dz = p[k, 0] - ref[0], p[k, 1] - ref[1], p[k, 2] - ref[2]
                there = dx * dx + dy * dy + dz * dz <= tol2
            else:
                there = p[k, 0] >= x_min
            if there:
                keep = k
                break
    if escape and passing:
        for k in range(1, keep + 1):
            if (p[k, 0] - e0) * w0 + (p[k, 1] - e1) * w1 >= 0.0:
                return k, True
    return keep, keep == n_h


@numba.njit(int64[::1](_in_mat, _in_vec, float64), cache=True, nogil=True)
def trail_pick_kernel(p, last, step2):  # type: ignore[no-untyped-def]
    """Indices of the points of ``p`` (N, 3) each at least sqrt(``step2``) from the one picked before.

    ``last`` is the point before the first (NaN: none, the first is picked).
    """
    n = p.shape[0]
    out = np.empty(n, dtype=np.int64)
    m = 0
    lx, ly, lz = last[0], last[1], last[2]
    have = lx == lx
    for k in range(n):
        x, y, z = p[k, 0], p[k, 1], p[k, 2]
        if have:
            dx, dy, dz = x - lx, y - ly, z - lz
            if dx * dx + dy * dy + dz * dz < step2:
                continue
        out[m] = k
        m += 1
        lx, ly, lz = x, y, z
        have = True
    return out[:m]


@numba.njit(cache=True, nogil=True)
def rollout_verdicts(states, near, off, off0, d_mem, lengths, prm):  # type: ignore[no-untyped-def]
    """:func:`rollout_verdicts_kernel`, for the fused check that calls it."""
    hx, hy, hz, r_mem = prm[0], prm[1], prm[2], prm[3]
    use_mem = d_mem.shape[0] > 0
    out = np.empty((lengths.shape[0], 4), dtype=np.int64)
    s = 0
    for m in range(lengths.shape[0]):
        n = lengths[m]
        blind = n
        for k in range(n):
            a = s + k
            ahead = (off[a, 0] >= -hx and abs(off[a, 1]) <= hy and abs(off[a, 2]) <= hz) or (
                off0[a, 0] >= -hx and abs(off0[a, 1]) <= hy and abs(off0[a, 2]) <= hz
            )
            if not (states[a] == 2 and near[a] != 0 and ahead):
                blind = k
                break
        i = n
        for k in range(blind, n):
            if states[s + k] != 0:
                i = k
                break
        if blind == n:
            for k in range(n):
                if near[s + k] == 2:
                    i = k
                    break
        j = n
        if use_mem:
            lim = min(r_mem, d_mem[s])
            for k in range(1, n):
                if d_mem[s + k] < lim:
                    j = k
                    break
        if j < i:
            out[m, 0], out[m, 1], out[m, 3] = 1, j, 1
        elif i < n:
            out[m, 0], out[m, 1], out[m, 3] = states[s + i], i, 0
        else:
            out[m, 0], out[m, 1], out[m, 3] = 0, -1, 0
        out[m, 2] = blind
        s += n
    return out


@numba.njit(
    int64[:, ::1](
        types.Array(int8, 1, "A", readonly=True),
        types.Array(int8, 1, "A", readonly=True),
        _in_mat,
        _in_mat,
        _in_vec,
        types.Array(int64, 1, "A", readonly=True),
        _in_vec,
    ),
    cache=True,
    nogil=True,
)
def rollout_verdicts_kernel(states, near, off, off0, d_mem, lengths, prm):  # type: ignore[no-untyped-def]
    """Per rollout (its samples consecutive, ``lengths`` of them): (state, index, blind, remembered).

    The rule of :func:`app.planning.patches.check_rollouts`: a leading sample is blind
    (skipped) while it is OUT_OF_VIEW (2), in the camera's near field (``near`` 1 or
    2, :meth:`app.perception.collision.CollisionChecker.near_field_kind`) and within
    the half-shield box ahead of the capture point (``off``) or of the rollout's start
    (``off0``); the first later sample that is not FREE (0) decides, unless a sample
    comes too near a remembered return first (``d_mem``: distances to it, empty for
    no memory). A rollout blind all the way that has a sample near only by its body
    sphere (``near`` 2, beside the view's edge) is OUT_OF_VIEW at the first such
    sample: nothing of it was seen. ``prm``: (half psi_x, half psi_y, half psi_z,
    memory radius). ``index`` is -1 for FREE.
    """
    return rollout_verdicts(states, near, off, off0, d_mem, lengths, prm)


@numba.njit(
    types.Tuple((_vec, _vec, _vec))(float64, float64, float64, float64, float64, float64, float64),
    cache=True,
    nogil=True,
)
def s_curve_kernel(v0, a0, T, a_lim, j, drag, onset):  # type: ignore[no-untyped-def]
    """(arc lengths, speeds, accelerations) of the S-curve stop of :func:`app.planning.patches._s_curve`.

    Each acceleration is the one applied to reach its sample (the caller shifts them
    to the one applied from it). ``j`` and ``onset`` may be inf (no limit).
    """
    cap = 256
    ss = np.empty(cap)
    vs = np.empty(cap)
    ap = np.empty(cap)
    m = 0
    s, v = 0.0, v0
    a = min(max(a0, -a_lim), a_lim)
    for _ in range(100_000):
        if v <= 1e-9:
            break
        if a < 0.0 and v <= a * a / (2.0 * j) + 1e-12:
            a = min(0.0, a + j * T)  # ease off
        else:
            # no faster than the autopilot follows: once braking, the thrust demand
            # a + drag v changes by ramp + drag |a|, within onset
            ramp = min(j, onset + drag * min(a, 0.0))
            if ramp > 0.0:
                a = max(-a_lim, a - ramp * T)
        landing = v + a * T <= 1e-9
        if landing:
            a = -v / T  # the last step lands at rest (exactly: v + a T may round above 0)
        s += v * T + 0.5 * a * T * T
        v = 0.0 if landing else v + a * T
        if m == cap:
            cap *= 2
            ss2, vs2, ap2 = np.empty(cap), np.empty(cap), np.empty(cap)
            ss2[:m], vs2[:m], ap2[:m] = ss[:m], vs[:m], ap[:m]
            ss, vs, ap = ss2, vs2, ap2
        ss[m], vs[m], ap[m] = s, v, a
        m += 1
    return ss[:m].copy(), vs[:m].copy(), ap[:m].copy()


@numba.njit(cache=True, nogil=True)
def seen_distance_one(x, y, z, keys, cell, z_m, band, upper, bits, offset):  # type: ignore[no-untyped-def]
    """:func:`seen_distance_kernel` of one point (x, y, z)."""
    if abs(z - z_m) > band:
        return np.inf
    n = keys.shape[0]
    r = int(math.ceil(upper / cell))
    bx = int(math.floor(x / cell)) + offset
    by = int(math.floor(y / cell)) + offset
    best = np.inf
    for dx in range(-r, r + 1):
        # a row of the square is a run of consecutive keys: one search, then a scan
        kx = bx + dx
        first = (kx << bits) | (by - r)
        last = (kx << bits) | (by + r)
        p = np.searchsorted(keys, first)
        while p < n and keys[p] <= last:
            ky = keys[p] - (kx << bits)
            d = math.hypot((kx - offset + 0.5) * cell - x, (ky - offset + 0.5) * cell - y)
            if d < best:
                best = d
            p += 1
    return best if best < upper else np.inf


@numba.njit(
    float64[::1](_in_mat, types.Array(int64, 1, "C", readonly=True), float64, float64, float64, float64, int64, int64),
    cache=True,
    nogil=True,
)
def seen_distance_kernel(q, keys, cell, z_m, band, upper, bits, offset):  # type: ignore[no-untyped-def]
    """Horizontal distance from each point of ``q`` (M, 3) to the nearest occupied cell's centre.

    See :meth:`app.planning.route.SeenMap.distance_xy`: ``keys`` sorted, each
    ``(ix + offset) << bits | (iy + offset)``; inf beyond ``upper`` or outside the band.
    """
    m = q.shape[0]
    out = np.full(m, np.inf)
    if keys.shape[0] == 0:
        return out
    for i in range(m):
        out[i] = seen_distance_one(q[i, 0], q[i, 1], q[i, 2], keys, cell, z_m, band, upper, bits, offset)
    return out


@numba.njit(
    types.Tuple((float64, float64))(_in_mat, _in_mat, _in_mat, int64, float64, float64, float64, float64, float64),
    cache=True,
    nogil=True,
)
def stop_reach_kernel(P, V, A, i, T, a_lim, j, drag, onset):  # type: ignore[no-untyped-def]
    """(length of the S-curve stop from sample ``i``, length of the polyline ``P[i:]``), metres.

    ``P``, ``V``, ``A`` (N, 3): a path's positions, velocities and accelerations. The
    stop (:func:`s_curve_kernel`, deceleration ``a_lim``, ramp ``j``, the ``drag``
    and the ``onset``; ``j`` and ``onset`` may be inf) starts from the velocity and
    acceleration of sample ``i`` along the direction of the first segment after it
    longer than 1e-9 m; the lengths are summed in order, as
    :func:`app.planning.patches._polyline`'s cumulative sum does. (0, 0) when no
    segment is that long (a path that does not move: nothing to stop along).
    """
    u0 = u1 = u2 = math.nan
    length = 0.0
    for k in range(i, P.shape[0] - 1):
        dx, dy, dz = P[k + 1, 0] - P[k, 0], P[k + 1, 1] - P[k, 1], P[k + 1, 2] - P[k, 2]
        seg = math.sqrt(dx * dx + dy * dy + dz * dz)
        if seg > 1e-9:
            if not math.isfinite(u0):
                u0, u1, u2 = dx / seg, dy / seg, dz / seg
            length += seg
    if not math.isfinite(u0):
        return 0.0, 0.0
    v0 = (V[i, 0] * u0 + V[i, 1] * u1) + V[i, 2] * u2
    a0 = (A[i, 0] * u0 + A[i, 1] * u1) + A[i, 2] * u2
    ss, _, _ = s_curve_kernel(max(0.0, v0), a0, T, a_lim, j, drag, onset)
    return (ss[-1] if ss.shape[0] else 0.0), length


@numba.njit(cache=True, nogil=True)
def _stop_fits_at(P, V, A, i, T, a_lim, j, drag, onset):  # type: ignore[no-untyped-def]
    """:func:`app.planning.patches.stop_fits` from sample ``i``, with the stop's limits given.

    From the last sample a stop fits only at rest (nothing is left to stop on).
    """
    if i == P.shape[0] - 1:
        return not (V[i, 0] != 0.0 or V[i, 1] != 0.0 or V[i, 2] != 0.0)
    stop_m, rest_m = stop_reach_kernel(P, V, A, i, T, a_lim, j, drag, onset)
    return stop_m <= rest_m


@numba.njit(
    int64(_in_mat, _in_mat, _in_mat, int64, float64, float64, float64, float64, float64),
    cache=True,
    nogil=True,
)
def stoppable_kernel(P, V, A, keep, T, a_lim, j, drag, onset):  # type: ignore[no-untyped-def]
    """:meth:`app.planning.hybrid.HybridPlanner._stoppable`: ``keep`` cut back to the last sample a stop fits from.

    ``P``, ``V``, ``A`` (N, 3): a rollout's positions, velocities and accelerations;
    the stop is :func:`app.planning.patches.stop_fits`'s, with its boosted
    deceleration ``a_lim``, ramp ``j``, the ``drag`` and the ``onset`` (``j`` and
    ``onset`` may be inf). ``keep`` itself when the stop fits from it; else the
    largest sample in 1 .. keep - 1 it fits from, found by bisection (the stop
    grows and the rest shrinks along the rollout); ``keep`` when none does.
    """
    if _stop_fits_at(P, V, A, keep, T, a_lim, j, drag, onset):
        return keep
    lo, hi, best = 1, keep - 1, keep
    while lo <= hi:
        mid = (lo + hi) // 2
        if _stop_fits_at(P, V, A, mid, T, a_lim, j, drag, onset):
            best, lo = mid, mid + 1
        else:
            hi = mid - 1
    return best


# layout of the parameter vector of :func:`check_rollouts_kernel`
F_P_WB = 0  # (3,): the vehicle's position at capture, F_W
F_NEAR_DEPTH = 3  # the near field's depth (``PreparedFrame.near_edges_depth_m``)
F_NEAR_EDGES = 4  # sin, cos of the near field's horizontal and vertical edge angles
F_HALF_PSI = 8  # (3,): half the shield's psi_x, psi_y, psi_z
F_R_MEM = 11  # the point memory's radius
F_USE_MEM = 12  # 1: a point memory is consulted
F_MEM_CELL = 13  # the side of its grid's cubes
F_USE_SEEN = 14  # 1: the seen map is consulted too
F_SEEN = 15  # the seen map's cell, altitude, band, key bits and key offset
N_F_PARAMS = 20

_in_i64 = types.Array(int64, 1, "A", readonly=True)


@numba.njit(
    types.Tuple((int8[::1], int64[:, ::1], numba.boolean))(
        _in_mat,
        _in_i64,
        *CHECK_INPUT_TYPES,
        _in_vec,
        _in_mat,
        _in_i64,
        types.Array(int64, 1, "C", readonly=True),
        types.Array(int8, 1, "A", readonly=True),
        numba.boolean,
    ),
    cache=True,
    nogil=True,
    error_model="numpy",
)
def check_rollouts_kernel(p, lengths, prm, table, row_table, reach, depth, x_r, y_r, log2, block_px, fprm, mem_pts, mem_keys, seen_keys, states_in, until_free):  # type: ignore[no-untyped-def]
    """(per-sample states, per-rollout verdicts) of :func:`app.planning.patches.check_rollouts`, in one pass.

    ``p`` (M, 3): the rollouts' samples, consecutive, ``lengths`` of them each. The
    states are :func:`app.perception.kernels.check_kernel`'s (``prm`` to
    ``block_px`` its arguments), checked in order up to a rollout's first
    COLLISION (no later sample can decide; they stay -1); for each sample, in the
    same loop, the near field's kind
    (:meth:`app.perception.collision.CollisionChecker.near_field_kind`) and its
    offsets in the shield frame from the capture point and from its rollout's start
    (the matrix products summed in index order, where numpy's BLAS may round the
    last bit otherwise). The verdicts are :func:`rollout_verdicts_kernel`'s: with a
    memory (``fprm``, offsets ``F_*``) each rollout's samples are searched for the
    nearest remembered return (``mem_pts`` sorted by their cube ``mem_keys``,
    :meth:`app.perception.memory.PointMemory.grid`), lowered to the seen map's
    (``seen_keys``, :meth:`app.planning.route.SeenMap.distance_xy`) in the near
    field and at the start, only up to the sample at which the image decides: a
    remembered return beyond it cannot change the verdict. ``states_in``, when it
    holds a state per sample, replaces the image's states (the frame's, with what
    earlier views showed FREE, :func:`app.planning.patches.check_rollouts`); empty,
    the states are checked. With ``until_free`` the rollouts are decided in order and
    the first FREE one ends the pass: those after it keep the verdict -1 (not
    checked) and unchecked states (a caller that takes the first FREE rollout needs
    no more). The last output is False (and the others empty) when a sample is not
    finite.
    """
    m_all = p.shape[0]
    for a in range(m_all):
        if not (math.isfinite(p[a, 0]) and math.isfinite(p[a, 1]) and math.isfinite(p[a, 2])):
            return np.empty(0, dtype=np.int8), np.empty((0, 4), dtype=np.int64), False
    states = np.full(m_all, -1, dtype=np.int8)
    near = np.zeros(m_all, dtype=np.int8)
    off = np.empty((m_all, 3))
    off0 = np.empty((m_all, 3))
    psi_x = prm[P_PSI]
    cover = prm[P_COVER]
    o0, o1, o2 = prm[P_P_WC], prm[P_P_WC + 1], prm[P_P_WC + 2]
    c0, c1, c2 = prm[P_R_WC + 2], prm[P_R_WC + 5], prm[P_R_WC + 8]  # the optical axis in F_S
    near_depth = fprm[F_NEAR_DEPTH]
    sin_h, cos_h = fprm[F_NEAR_EDGES], fprm[F_NEAR_EDGES + 1]
    sin_v, cos_v = fprm[F_NEAR_EDGES + 2], fprm[F_NEAR_EDGES + 3]
    b0, b1, b2 = fprm[F_P_WB], fprm[F_P_WB + 1], fprm[F_P_WB + 2]
    R = prm[P_R_SW : P_R_SW + 9]
    r_mem = fprm[F_R_MEM]
    vprm = np.empty(4)
    vprm[0], vprm[1], vprm[2], vprm[3] = fprm[F_HALF_PSI], fprm[F_HALF_PSI + 1], fprm[F_HALF_PSI + 2], r_mem
    use_mem = fprm[F_USE_MEM] > 0.0
    cell, r2 = fprm[F_MEM_CELL], r_mem * r_mem
    use_seen = fprm[F_USE_SEEN] > 0.0
    s_cell, z_m, band = fprm[F_SEEN], fprm[F_SEEN + 1], fprm[F_SEEN + 2]
    bits, offset = int64(fprm[F_SEEN + 3]), int64(fprm[F_SEEN + 4])
    no_mem = np.empty(0)
    runs = np.empty(12, dtype=np.int64)
    out = np.full((lengths.shape[0], 4), -1, dtype=np.int64)
    out[:, 2] = 0
    out[:, 3] = 0
    start = 0
    for m in range(lengths.shape[0]):
        n = lengths[m]
        stop = start + n
        if states_in.shape[0] > 0:
            states[start:stop] = states_in[start:stop]
        else:
            # up to the first COLLISION: no sample after it can decide
            check_into(p[start:stop], prm, table, row_table, reach, depth, x_r, y_r, log2, block_px, states[start:stop], True)
        s0, s1, s2 = p[start, 0], p[start, 1], p[start, 2]
        for a in range(start, stop):
            q0, q1, q2 = p[a, 0], p[a, 1], p[a, 2]
            # into F_S, from the camera
            r0 = q0 * R[0] + q1 * R[1] + q2 * R[2] - o0
            r1 = q0 * R[3] + q1 * R[4] + q2 * R[5] - o1
            r2_ = q0 * R[6] + q1 * R[7] + q2 * R[8] - o2
            # optical depth of the square's plane
            z = (r0 * c0 + r1 * c1 + r2_ * c2) + psi_x * c0
            if z < near_depth:
                near[a] = 1
            elif cover > 0.0 and (r0 * sin_h - abs(r1) * cos_h < cover or r0 * sin_v - abs(r2_) * cos_v < cover):
                near[a] = 2
            d0, d1, d2 = q0 - b0, q1 - b1, q2 - b2
            off[a, 0] = d0 * R[0] + d1 * R[1] + d2 * R[2]
            off[a, 1] = d0 * R[3] + d1 * R[4] + d2 * R[5]
            off[a, 2] = d0 * R[6] + d1 * R[7] + d2 * R[8]
            e0, e1, e2 = q0 - s0, q1 - s1, q2 - s2
            off0[a, 0] = e0 * R[0] + e1 * R[1] + e2 * R[2]
            off0[a, 1] = e0 * R[3] + e1 * R[4] + e2 * R[5]
            off0[a, 2] = e0 * R[6] + e1 * R[7] + e2 * R[8]
        # the image's verdict first; a remembered return decides only before the
        # image does, so the memory is searched up to there (the rule of rollout_verdicts)
        v = rollout_verdicts(states[start:stop], near[start:stop], off[start:stop], off0[start:stop], no_mem, lengths[m : m + 1], vprm)
        out[m, 0], out[m, 1], out[m, 2], out[m, 3] = v[0, 0], v[0, 1], v[0, 2], v[0, 3]
        if use_mem:
            i = n if out[m, 1] < 0 else out[m, 1]
            lim = 0.0
            runs[:] = -1
            for k in range(i):
                a = start + k
                best = nearest_d2_near(p[a, 0], p[a, 1], p[a, 2], mem_pts, mem_keys, cell, runs)
                d = math.sqrt(best) if best < r2 else math.inf
                if use_seen and (near[a] != 0 or k == 0):
                    # the near field (and the start, the rule's reference) against
                    # everything seen near the cruise altitude since take-off
                    ds = seen_distance_one(p[a, 0], p[a, 1], p[a, 2], seen_keys, s_cell, z_m, band, r_mem, bits, offset)
                    if ds < d:
                        d = ds
                if k == 0:
                    lim = min(r_mem, d)
                elif d < lim:
                    out[m, 0], out[m, 1], out[m, 3] = 1, k, 1
                    break
        start = stop
        if until_free and out[m, 0] == 0:
            break
    return states, out, True


@numba.njit(
    types.Tuple((int64[::1], numba.boolean))(
        _in_mat, _in_vec, float64, types.Array(int64, 1, "A", readonly=True), float64, float64, float64, int64, int64
    ),
    cache=True,
    nogil=True,
)
def seen_add_kernel(p, depth, max_depth, keys, cell, z_m, band, bits, offset):  # type: ignore[no-untyped-def]
    """(keys, ok): the sorted distinct cell keys of ``keys`` and of the points ``p`` (N, 3) within ``band`` of ``z_m``.

    Only points whose optical ``depth`` (N,) is at most ``max_depth`` count (all of
    them when ``depth`` is empty).
    What :meth:`app.planning.route.SeenMap.add` keeps (``np.union1d`` of the two).
    While ``keys`` are sorted and distinct (as this leaves them), only the new keys
    not among them are sorted, and the two merged. ``ok`` is False when a point
    lies too far from the origin to index (or is NaN).
    """
    n = p.shape[0]
    distinct = True
    for i in range(1, keys.shape[0]):
        if keys[i] <= keys[i - 1]:
            distinct = False
            break
    new = np.empty(n, dtype=np.int64)
    m = 0
    lim = float(1 << bits)
    for i in range(n):
        if not (abs(p[i, 2] - z_m) <= band) or (depth.shape[0] > 0 and not depth[i] <= max_depth):
            continue
        fx = math.floor(p[i, 0] / cell) + offset
        fy = math.floor(p[i, 1] / cell) + offset
        if not (fx >= 0.0 and fx < lim and fy >= 0.0 and fy < lim):
            return keys.copy(), False
        key = (int64(fx) << bits) | int64(fy)
        if distinct and keys.shape[0] > 0:
            # most returns fall in cells already mapped: only the others are merged
            at = np.searchsorted(keys, key)
            if at < keys.shape[0] and keys[at] == key:
                continue
        new[m] = key
        m += 1
    if m == 0 and distinct:
        return keys.copy(), True
    new = np.sort(new[:m])
    if not distinct:
        both = np.empty(keys.shape[0] + m, dtype=np.int64)
        both[: keys.shape[0]] = keys
        both[keys.shape[0] :] = new
        new = np.sort(both)
        m = new.shape[0]
        old = np.empty(0, dtype=np.int64)
    else:
        old = keys
    out = np.empty(old.shape[0] + m, dtype=np.int64)
    a, b, k = 0, 0, 0
    while a < m or b < old.shape[0]:
        if b >= old.shape[0] or (a < m and new[a] < old[b]):
            key = new[a]
            a += 1
        else:
            key = old[b]
            b += 1
        if k == 0 or out[k - 1] != key:
            out[k] = key
            k += 1
    return out[:k].copy(), True


@numba.njit(cache=True, nogil=True)
def _grow(keys, nodes, cap):  # type: ignore[no-untyped-def]
    """The heap's arrays (keys (n, 2), nodes (n,)) copied into arrays of ``cap`` entries."""
    k2 = np.empty((cap, 2), dtype=np.float64)
    n2 = np.empty(cap, dtype=np.int64)
    k2[: keys.shape[0]] = keys
    n2[: nodes.shape[0]] = nodes
    return k2, n2


@numba.njit(cache=True, nogil=True)
def _less(a0, a1, an, b0, b1, bn):  # type: ignore[no-untyped-def]
    """Whether the heap entry (a0, a1, an) comes before (b0, b1, bn): by the first key, the second, the node."""
    if a0 != b0:
        return a0 < b0
    if a1 != b1:
        return a1 < b1
    return an < bn


@numba.njit(cache=True, nogil=True)
def _heap_push(keys, nodes, size, k0, k1, node):  # type: ignore[no-untyped-def]
    """Push the entry (k0, k1, node) on the binary min-heap of the first ``size`` entries; the new size."""
    k = size
    while k > 0:
        up = (k - 1) >> 1
        if not _less(k0, k1, node, keys[up, 0], keys[up, 1], nodes[up]):
            break
        keys[k, 0], keys[k, 1], nodes[k] = keys[up, 0], keys[up, 1], nodes[up]
        k = up
    keys[k, 0], keys[k, 1], nodes[k] = k0, k1, node
    return size + 1


@numba.njit(cache=True, nogil=True)
def _heap_pop(keys, nodes, size):  # type: ignore[no-untyped-def]
    """Remove the first entry of the heap (``size`` > 0); the new size (the entry is left at ``size - 1``)."""
    size -= 1
    k0, k1, node = keys[size, 0], keys[size, 1], nodes[size]
    t0, t1, top = keys[0, 0], keys[0, 1], nodes[0]
    k = 0
    while True:
        c = 2 * k + 1
        if c >= size:
            break
        if c + 1 < size and _less(keys[c + 1, 0], keys[c + 1, 1], nodes[c + 1], keys[c, 0], keys[c, 1], nodes[c]):
            c += 1
        if not _less(keys[c, 0], keys[c, 1], nodes[c], k0, k1, node):
            break
        keys[k, 0], keys[k, 1], nodes[k] = keys[c, 0], keys[c, 1], nodes[c]
        k = c
    if size > 0:
        keys[k, 0], keys[k, 1], nodes[k] = k0, k1, node
    keys[size, 0], keys[size, 1], nodes[size] = t0, t1, top
    return size


@numba.njit(
    types.Tuple((float64, int64[::1]))(types.Array(numba.boolean, 2, "C", readonly=True), int64, int64, int64, _in_vec, float64),
    cache=True,
    nogil=True,
)
def route_search_kernel(free, si, sj, jg, exit_cost, cell):  # type: ignore[no-untyped-def]
    """(length, cells): the shortest 8-connected way over the ``free`` cells (ny, nx) from (si, sj) out through column ``jg``.

    A step joins two free cells side by side (``cell`` long) or corner to corner
    (``cell`` sqrt 2), whatever their other neighbours. The way ends by leaving
    from a cell (i, jg) at ``exit_cost[i]`` (+inf: not there). ``cells`` are the
    flat indices ``i nx + j`` from the start to that cell; ``length`` includes the
    exit cost; (+inf, empty) when no way is left. A* with the distance to column
    ``jg`` in whole cells as its (consistent) estimate, so only the cells that
    could lie on a shortest way are expanded. Of cells of equal estimated length
    the one with more of its way behind it is expanded first, then the smaller
    index: of several shortest ways, the one found is the same on every machine.
    """
    ny, nx = free.shape
    n = ny * nx
    sink = n
    dist = np.full(n + 1, np.inf)
    pred = np.full(n + 1, -1, dtype=np.int64)
    done = np.zeros(n + 1, dtype=numba.boolean)
    cap = 8 * 1024
    hkeys = np.empty((cap, 2), dtype=np.float64)
    hnodes = np.empty(cap, dtype=np.int64)
    start = si * nx + sj
    dist[start] = 0.0
    h0 = abs(jg - sj) * cell
    size = _heap_push(hkeys, hnodes, 0, h0, h0, start)
    diag = cell * math.sqrt(2.0)
    while size > 0:
        size = _heap_pop(hkeys, hnodes, size)
        u = hnodes[size]
        if done[u]:
            continue
        done[u] = True
        if u == sink:
            break
        i, j = u // nx, u % nx
        du = dist[u]
        if j == jg and exit_cost[i] < np.inf:
            d = du + exit_cost[i]
            if d < dist[sink]:
                dist[sink], pred[sink] = d, u
                if size == cap:
                    cap *= 2
                    hkeys, hnodes = _grow(hkeys, hnodes, cap)
                size = _heap_push(hkeys, hnodes, size, d, 0.0, sink)
        for di in range(-1, 2):
            a = i + di
            if a < 0 or a >= ny:
                continue
            for dj in range(-1, 2):
                b = j + dj
                if (di == 0 and dj == 0) or b < 0 or b >= nx or not free[a, b]:
                    continue
                v = a * nx + b
                if done[v]:
                    continue
                d = du + (cell if di == 0 or dj == 0 else diag)
                if d < dist[v]:
                    dist[v], pred[v] = d, u
                    if size == cap:
                        cap *= 2
                        hkeys, hnodes = _grow(hkeys, hnodes, cap)
                    h = abs(jg - b) * cell
                    size = _heap_push(hkeys, hnodes, size, d + h, h, v)
    if not done[sink]:
        return np.inf, np.empty(0, dtype=np.int64)
    m = 0
    u = pred[sink]
    while u >= 0:
        m += 1
        u = pred[u]
    cells = np.empty(m, dtype=np.int64)
    u = pred[sink]
    for k in range(m - 1, -1, -1):
        cells[k] = u
        u = pred[u]
    return dist[sink], cells


@numba.njit(
    numba.boolean(types.Array(numba.boolean, 2, "C", readonly=True), float64, float64, float64, float64, float64, float64, float64, float64),
    cache=True,
    nogil=True,
)
def segment_clear(blocked, x0, y0, cell, ax, ay, bx, by, skip):  # type: ignore[no-untyped-def]
    """No ``blocked`` cell (ny, nx) on the segment a -> b (x-y, metres), past ``skip`` from a; outside the grid is clear.

    The segment is sampled every half cell from ``skip`` on, and at its end: the
    samples of ``np.arange(skip, n + cell / 2, cell / 2)`` as numpy computes them
    (its first two values, then the first plus i times their difference), capped
    at the length n. The grid's cell (i, j) spans x0 + j cell .. and y0 + i cell ..
    """
    dx, dy = bx - ax, by - ay
    n = np.hypot(dx, dy)
    if n <= skip:
        return True
    step = 0.5 * cell
    count = int(math.ceil((n + step - skip) / step))
    delta = (skip + step) - skip
    ny, nx = blocked.shape
    for k in range(count):
        s = min(skip + k * delta if k > 0 else skip, n)
        f = s / n
        j = int64(math.floor((ax + f * dx - x0) / cell))
        i = int64(math.floor((ay + f * dy - y0) / cell))
        if i >= 0 and i < ny and j >= 0 and j < nx and blocked[i, j]:
            return False
    return True


@numba.njit(
    int64(types.Array(numba.boolean, 2, "C", readonly=True), float64, float64, float64, _in_vec, _in_mat, int64, float64),
    cache=True,
    nogil=True,
)
def in_sight_kernel(blocked, x0, y0, cell, p, path, k_end, skip):  # type: ignore[no-untyped-def]
    """The last of the points ``path[1 .. k_end - 1]`` before the first that :func:`segment_clear` hides from ``p``; 1 when none.

    ``p`` (2,) and ``path`` (M, 2): x-y, metres. The loop of
    :func:`app.planning.route.find_route` that finds a route's aim.
    """
    last = 1
    for k in range(1, k_end):
        if not segment_clear(blocked, x0, y0, cell, p[0], p[1], path[k, 0], path[k, 1], skip):
            break
        last = k
    return last


@numba.njit(
    types.Array(numba.boolean, 2, "C")(types.Array(int64, 1, "A", readonly=True), types.Array(int64, 1, "A", readonly=True), int64, int64, float64, float64),
    cache=True,
    nogil=True,
)
def grow_cells_kernel(ii, jj, ny, nx, cell, radius):  # type: ignore[no-untyped-def]
    """The (ny, nx) cells whose centre lies nearer than ``radius`` to the centre of an occupied cell (``ii``, ``jj``).

    The same cells as ``distance_transform_edt(~occupied) * cell < radius``: an offset
    (di, dj) in whole cells is within when ``sqrt(di^2 + dj^2) * cell < radius``, the
    same floats as the transform's distance times the cell. Each occupied cell
    stamps the offsets within, so the cost is the occupied cells', not the grid's.
    """
    out = np.zeros((ny, nx), dtype=numba.boolean)
    reach = int64(math.ceil(radius / cell)) + 1
    m = 0
    di_ = np.empty((2 * reach + 1) ** 2, dtype=np.int64)
    dj_ = np.empty((2 * reach + 1) ** 2, dtype=np.int64)
    for di in range(-reach, reach + 1):
        for dj in range(-reach, reach + 1):
            if math.sqrt(float(di * di) + float(dj * dj)) * cell < radius:
                di_[m], dj_[m] = di, dj
                m += 1
    for k in range(ii.shape[0]):
        i0, j0 = ii[k], jj[k]
        for t in range(m):
            a, b = i0 + di_[t], j0 + dj_[t]
            if 0 <= a < ny and 0 <= b < nx:
                out[a, b] = True
    return out


@numba.njit(
    types.Tuple((_mat, float64))(
        _in_vec, _in_vec, _in_mat, _in_mat, _in_mat, _in_mat, _in_mat, _in_mat, _in_mat, int64, float64, int64, _in_vec
    ),
    cache=True,
    nogil=True,
)
def flown_kernel(p0, v0, R, LP, LV, LA, P, V, A, k, carry, lag, prm):  # type: ignore[no-untyped-def]
    """(positions (n, 3), largest squared distance to ``P``): the vehicle flying a queue and a plan.

    The setpoints are the lead ``LP``, ``LV``, ``LA`` (m, 3) and then the plan ``P``,
    ``V``, ``A`` (n, 3), a period apart. The vehicle (position ``p0``, velocity
    ``v0``, attitude ``R``) is at setpoint ``k`` of that sequence after being
    carried ``carry`` seconds at its velocity; in each step the setpoint ``lag``
    before acts (the first one before the sequence starts). Row i of the result
    is the position at plan sample i (the start's for samples before ``k``).
    ``prm``: (T, k_p xy, k_v xy, k_d xy, k_p z, k_v z, drag, onset jerk,
    horizontal acceleration limit, attitude lag, gravity). The loop is the one
    documented in :class:`app.planning.loop.FlownPath`.
    """
    dt, kp_xy, kv_xy, kd_xy, kp_z, kv_z, drag, jerk, a_lim, tau, g = (
        prm[0], prm[1], prm[2], prm[3], prm[4], prm[5], prm[6], prm[7], prm[8], prm[9], prm[10]
    )
    m = LP.shape[0]
    n = P.shape[0]
    out = np.empty((n, 3))
    px, py, pz = p0[0] + v0[0] * carry, p0[1] + v0[1] * carry, p0[2] + v0[2] * carry
    vx, vy, vz = v0[0], v0[1], v0[2]
    up = max(R[2, 2], 0.1)
    ax, ay, az = g * R[0, 2] / up, g * R[1, 2] / up, drag * vz  # the thrust's acceleration
    cx, cy = ax, ay  # the slewed horizontal command
    lag_f = min(1.0, dt / tau)
    step = jerk * dt
    ff = 1.0 + kd_xy + tau * drag
    ffz = 1.0 + tau * drag
    dev = 0.0
    for i in range(min(k, m + n) - m):  # plan samples already past: where the vehicle is
        out[i, 0] = px
        out[i, 1] = py
        out[i, 2] = pz
    for c in range(k, m + n):
        if c >= m:
            i = c - m
            out[i, 0] = px
            out[i, 1] = py
            out[i, 2] = pz
        j = max(c - lag, 0)
        if j < m:
            spx, spy, spz = LP[j, 0], LP[j, 1], LP[j, 2]
            svx, svy, svz = LV[j, 0], LV[j, 1], LV[j, 2]
            sax, say, saz = LA[j, 0], LA[j, 1], LA[j, 2]
        else:
            j -= m
            spx, spy, spz = P[j, 0], P[j, 1], P[j, 2]
            svx, svy, svz = V[j, 0], V[j, 1], V[j, 2]
            sax, say, saz = A[j, 0], A[j, 1], A[j, 2]
        # position P, velocity PD (D on the measured acceleration), the loop model's
        # feed-forward of the plan's acceleration and of the drag
        mx = ax - drag * vx
        my = ay - drag * vy
        qx = ff * sax + drag * svx + kv_xy * (svx + kp_xy * (spx - px) - vx) - kd_xy * mx
        qy = ff * say + drag * svy + kv_xy * (svy + kp_xy * (spy - py) - vy) - kd_xy * my
        qz = ffz * saz + drag * svz + kv_z * (svz + kp_z * (spz - pz) - vz)
        # the horizontal command slews at the onset jerk and tilts no further than the limit
        dx = qx - cx
        dy = qy - cy
        dn = math.sqrt(dx * dx + dy * dy)
        if dn > step:
            dx *= step / dn
            dy *= step / dn
        cx += dx
        cy += dy
        h = math.sqrt(cx * cx + cy * cy)
        if h > a_lim:
            cx *= a_lim / h
            cy *= a_lim / h
        # the attitude follows with a first-order lag; the drag opposes the velocity
        ax += (cx - ax) * lag_f
        ay += (cy - ay) * lag_f
        az += (qz - az) * lag_f
        vx += (ax - drag * vx) * dt
        vy += (ay - drag * vy) * dt
        vz += (az - drag * vz) * dt
        px += vx * dt
        py += vy * dt
        pz += vz * dt
    for i in range(n):
        ex, ey, ez = out[i, 0] - P[i, 0], out[i, 1] - P[i, 1], out[i, 2] - P[i, 2]
        dev = max(dev, ex * ex + ey * ey + ez * ez)
    return out, dev
