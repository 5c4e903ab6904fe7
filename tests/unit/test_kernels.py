"""The compiled inner loops: any input layout, read-only buffers, and no compiling in flight.

What the loops compute is tested where it is used (test_patches, test_collision, the
collision oracle's property tests, test_point_memory); these tests pin the interface.
"""

from __future__ import annotations

import numpy as np
import pytest

from app.config import CameraConfig, LimitsConfig, PlannerConfig, ShieldConfig
from app.perception.camera import CameraModel, DepthFrame
from app.perception.collision import CollisionChecker
from app.perception.kernels import (
    block_min,
    block_points_kernel,
    block_returns_kernel,
    cell_keys_kernel,
    check_kernel,
    depth_policy_kernel,
    escape_pick_kernel,
    hole_fill_kernel,
    hole_work_kernel,
    memory_add_kernel,
    nearest_within_kernel,
    ROW_BLOCK_PX,
    rank_kernel,
    reach_tables_kernel,
    row_min,
)
from app.perception.memory import frame_returns
from app.planning.kernels import (
    check_rollouts_kernel,
    follow_yaw_kernel,
    grow_cells_kernel,
    keep_kernel,
    rollout_kernel,
    rollout_verdicts_kernel,
    route_search_kernel,
    seen_add_kernel,
    stop_reach_kernel,
    stoppable_kernel,
    trail_pick_kernel,
)
from app.planning.lqr import LawMode, design
from app.planning.patches import RolloutEngine, follow_yaw, stop_fits, stop_limits

CAMERA = CameraModel.from_config(CameraConfig(width_px=160, height_px=90))


def _pole_frame(writable: bool) -> DepthFrame:
    """A wall 4 m ahead with a pole 2 m ahead left of centre, in a buffer like a decoded message."""
    depth = np.full((CAMERA.height_px, CAMERA.width_px), 4.0, dtype=np.float32)
    depth[:, 50:62] = 2.0
    depth[10:20, 100:110] = np.nan  # a hole
    buf = bytearray(depth.tobytes())
    arr = np.frombuffer(bytes(buf) if not writable else buf, dtype=np.float32).reshape(depth.shape)
    assert arr.flags.writeable is writable
    return DepthFrame(arr, 0.0, np.eye(3), np.array([0.0, 0.0, 1.5]), CAMERA)


def test_a_read_only_depth_buffer_is_checked_and_remembered_like_a_writable_one() -> None:
    ro, rw = _pole_frame(False), _pole_frame(True)
    q = np.stack([np.linspace(0.0, 3.5, 40), np.linspace(-1.0, 1.0, 40), np.full(40, 1.5)], axis=1)
    a = CollisionChecker(CAMERA, ShieldConfig()).check(ro, q)
    b = CollisionChecker(CAMERA, ShieldConfig()).check(rw, q)
    np.testing.assert_array_equal(a, b)
    assert 0 in a.tolist() and 1 in a.tolist()  # the scene has free and colliding shields
    for x, y in zip(frame_returns(ro, 40, 3.0), frame_returns(rw, 40, 3.0)):
        np.testing.assert_array_equal(x, y)


def test_strided_and_read_only_query_points_give_the_contiguous_answer() -> None:
    frame = _pole_frame(True)
    checker = CollisionChecker(CAMERA, ShieldConfig())
    q = np.stack([np.linspace(0.0, 3.5, 80), np.linspace(-1.0, 1.0, 80), np.full(80, 1.5)], axis=1)
    strided = np.asfortranarray(q)[::2]
    strided.flags.writeable = False
    np.testing.assert_array_equal(checker.check(frame, strided), checker.check(frame, np.ascontiguousarray(q[::2])))


def test_rollout_and_headings_accept_views_and_read_only_arrays() -> None:
    cfg = PlannerConfig()
    engine = RolloutEngine(cfg, design(cfg))
    base = np.array([[0.0, 0.0, 1.5], [1.0, 0.2, 0.0], [20.0, 3.0, 1.5]])
    ro = base.copy()
    ro.flags.writeable = False
    a = engine.rollout(LawMode.GOAL, 0.0, ro[0], ro[1], ro[2], a0_W=np.zeros(3))
    b = engine.rollout(LawMode.GOAL, 0.0, base[0].tolist(), base[1].tolist(), base[2].tolist(), a0_W=[0.0, 0.0, 0.0])
    np.testing.assert_array_equal(a.p_W, b.p_W)
    v = a.v_W[::3]
    v.flags.writeable = False
    np.testing.assert_array_equal(follow_yaw(v, 0.0, 0.3, 1.0, 0.02), follow_yaw(v.copy(), 0.0, 0.3, 1.0, 0.02))


def test_rollout_verdicts_need_a_checked_free_sample_after_a_blind_run_beside_the_view() -> None:
    # three rollouts of three samples, all OUT_OF_VIEW and inside the blind box except
    # where said; near: 1 by depth, 2 by the sphere beside the view's edge
    states = np.array([2, 2, 2, 2, 2, 2, 2, 2, 0], dtype=np.int8)
    near = np.array([1, 1, 1, 1, 2, 2, 1, 2, 0], dtype=np.int8)
    off = np.zeros((9, 3))
    lengths = np.array([3, 3, 3], dtype=np.int64)
    prm = np.array([0.125, 0.175, 0.125, 0.0])
    out = rollout_verdicts_kernel(states, near, off, off, np.zeros(0), lengths, prm)
    # blind by depth all the way: FREE; blind beside the view all the way: OUT_OF_VIEW
    # at its first such sample; blind beside the view, then checked FREE: FREE
    assert out.tolist() == [[0, -1, 3, 0], [2, 1, 3, 0], [0, -1, 2, 0]]


# what follows the points in a call of check_kernel (and of the loops that check)
_CHECK_INPUTS = (
    np.zeros(46),
    np.zeros((1, 1, 1), np.float32),
    np.zeros((1, 1, 1), np.float32),
    np.zeros((1, 1), np.float32),
    np.zeros((1, 1), np.float32),
    np.zeros(1),
    np.zeros(1),
    np.zeros(2, np.int64),
    1,
)


@pytest.mark.parametrize(
    "kernel, args",
    [
        (rollout_kernel, (0.0, np.zeros(3, np.float32), np.zeros(3), np.zeros(3), np.zeros((2, 3)), np.zeros(3), 5, np.ones(5))),
        (follow_yaw_kernel, (np.zeros((4, 3), np.float32), 0.0, 0.1, 0.1)),
        (trail_pick_kernel, (np.zeros((4, 3), np.float32), np.zeros(3), 0.01)),
        (block_returns_kernel, (np.zeros((9, 9)), 3, 3, 3, 1, 0, 0.1, 3.0, 1.0, 1.0, 0.0, 0.0)),
        (keep_kernel, (np.zeros((3, 3), np.float32), np.zeros((3, 3)), 2, 0.01, False, 1.0, np.zeros(3), 0.01, False, 0.0, 0.0, 1.0, 0.0)),
        (block_points_kernel, (np.zeros((9, 9), np.float32), 3, 3, 3, 1, 0, 0.1, 3.0, 1.0, 1.0, 0.0, 0.0, np.eye(3, dtype=np.float32), np.zeros(3))),
        (cell_keys_kernel, (np.zeros((2, 3), np.float32), 0.25)),
        (reach_tables_kernel, (np.zeros((4, 4)), np.zeros(4), np.zeros(4), 0.0, 0.0, 1.0, 2, 2, 2, 3)),
        (nearest_within_kernel, (np.zeros((2, 3)), np.zeros((2, 3)), np.zeros(2), 0.3, 0.25)),
        (memory_add_kernel, (np.zeros((2, 3), np.float32), np.zeros(0), 3.0, np.zeros((0, 3)), np.zeros(0), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int64), 0.0, 3.0, 0.1, 0.25)),
        (escape_pick_kernel, (np.zeros((2, 3), np.float32), np.arange(2), 1, 1, 2, 1, 0, 0, *_CHECK_INPUTS)),
        (rank_kernel, (np.zeros((2, 3), np.float32), np.zeros(2), 1.0, 0.0, 1.5, np.zeros((0, 3)), 0.36)),
        (seen_add_kernel, (np.zeros((2, 3)), np.zeros(0), 3.0, np.zeros(2), 0.1, 1.5, 0.4, 31, 1 << 30)),
        (
            check_rollouts_kernel,
            (np.zeros((1, 3), np.float32), np.array([1]), *_CHECK_INPUTS, np.zeros(20), np.zeros((0, 3)), np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0, np.int8), False),
        ),
        (
            rollout_verdicts_kernel,
            (np.zeros(3, np.int64), np.zeros(3), np.zeros((3, 3)), np.zeros((3, 3)), np.zeros(0), np.array([3]), np.zeros(5)),
        ),
        (check_kernel, (np.zeros((1, 3), np.float32), *_CHECK_INPUTS)),
        (stoppable_kernel, (np.zeros((3, 3), np.float32), np.zeros((3, 3)), np.zeros((3, 3)), 1, 0.02, 1.0, 1.0, 1.0, 1.0)),
        (stop_reach_kernel, (np.zeros((3, 3), np.float32), np.zeros((3, 3)), np.zeros((3, 3)), 1, 0.02, 1.0, 1.0, 1.0, 1.0)),
        (route_search_kernel, (np.ones((2, 2)), 0, 0, 1, np.zeros(2), 0.1)),
        (grow_cells_kernel, (np.zeros(1), np.zeros(1), 2, 2, 0.1, 0.4)),
        (depth_policy_kernel, (np.zeros((2, 2)), 0.1, 12.0)),
        (hole_work_kernel, (np.zeros((2, 2)), np.zeros((2, 2), np.float32), 1.0)),
        (hole_fill_kernel, (np.zeros((2, 2), np.float32), np.zeros((2, 2)), np.zeros((2, 2), np.float32), 1.0)),
    ],
)
def test_kernels_are_compiled_ahead_and_never_compile_for_other_types_in_flight(kernel, args) -> None:
    # one signature, compiled at import; a call with another dtype is refused, not
    # compiled (which would stop the process for seconds mid-flight)
    assert len(kernel.signatures) == 1
    with pytest.raises(TypeError, match="No matching definition"):
        kernel(*args)


@pytest.mark.parametrize("seed", range(6))
def test_a_block_return_is_the_fifth_smallest_of_its_lattice_holes_and_near_pixels_far(seed) -> None:
    rng = np.random.default_rng(seed)
    h, w, b, g, first = 9, 16, 4, 1, 1
    values = [0.05, 0.5, 1.0, 1.0, 2.5, np.nan, 9.0]
    depth = (rng.choice(values, (h * b, w * b)) if seed % 2 else rng.uniform(0.0, 6.0, (h * b, w * b))).astype(np.float32)
    _, dz = block_returns_kernel(depth, b, h, w, g, first, 0.1, 4.0, 320.0, 320.0, 31.5, 17.5)
    want = []
    for i in range(h):
        for j in range(w):
            lattice = [float(depth[i * b + first + g * r, j * b + first + g * c]) for r in range(3) for c in range(3)]
            want.append(sorted(x if x >= 0.1 else np.inf for x in lattice)[4])
    want = np.array(want)
    np.testing.assert_array_equal(dz, want[want <= 4.0])


@pytest.mark.parametrize("shape", [(7, 53), (3, 8), (2, 5), (4, 64)])
def test_a_row_minimum_from_the_row_tables_is_the_minimum_of_the_pixels(shape) -> None:
    # every interval of a few rows: within a block, across two, across many, and
    # into a short last block; the tables' floats are the reach image's own
    h, w = shape
    rng = np.random.default_rng(w)
    d = rng.uniform(0.2, 12.0, shape).astype(np.float32)
    d[rng.random(shape) < 0.2] = np.inf
    x_r, y_r = rng.normal(0.0, 0.5, w), rng.normal(0.0, 0.5, h)
    hb, wb = -(-h // 2), -(-w // 2)
    lr = int(np.log2(-(-w // ROW_BLOCK_PX))) + 1
    reach, _, rows = reach_tables_kernel(d, x_r, y_r, 0.2, -0.1, 0.05, 2, int(np.log2(hb)) + 1, int(np.log2(wb)) + 1, lr)
    assert rows.shape == (lr, -(-w // ROW_BLOCK_PX), h)
    assert np.isneginf(reach).any() and np.isfinite(reach).any()
    log2 = np.zeros(w + 1, dtype=np.int64)
    log2[1:] = np.floor(np.log2(np.arange(1, w + 1)))
    for i in range(h):
        for j0 in range(w):
            for j1 in range(j0, w):
                assert row_min(reach, rows, log2, i, j0, j1) == reach[i, j0 : j1 + 1].min()


def _reach_tables(shape, block, seed):
    h, w = shape
    rng = np.random.default_rng(seed)
    d = rng.uniform(0.2, 12.0, shape).astype(np.float32)
    d[rng.random(shape) < 0.2] = np.inf
    d[rng.random(shape) < 0.05] = 0.0
    x_r, y_r = rng.normal(0.0, 0.5, w), rng.normal(0.0, 0.5, h)
    hb, wb = -(-h // block), -(-w // block)
    ly, lx = int(np.log2(hb)) + 1, int(np.log2(wb)) + 1
    lr = int(np.log2(-(-w // ROW_BLOCK_PX))) + 1
    reach, table, rows = reach_tables_kernel(d, x_r, y_r, 0.2, -0.1, 0.05, block, ly, lx, lr)
    # each block's minimum, the border beyond the image +inf
    blocks = np.full((hb, wb), np.inf, dtype=np.float32)
    for bi in range(hb):
        for bj in range(wb):
            blocks[bi, bj] = reach[bi * block : (bi + 1) * block, bj * block : (bj + 1) * block].min()
    return reach, table, blocks, ly, lx


@pytest.mark.parametrize("shape, block", [((36, 64), 4), ((13, 50), 3), ((50, 9), 2), ((7, 7), 4), ((90, 160), 4)])
def test_the_2d_table_holds_the_minima_of_its_square_runs(shape, block) -> None:
    reach, table, blocks, ly, lx = _reach_tables(shape, block, sum(shape))
    hb, wb = blocks.shape
    assert table.shape == (min(ly, lx), hb, wb)
    assert np.isneginf(reach).any() and np.isfinite(reach).any()
    padded = np.full((2 * hb, 2 * wb), np.inf, dtype=np.float32)
    padded[:hb, :wb] = blocks
    for k in range(table.shape[0]):
        for bi in range(hb):
            for bj in range(wb):
                assert table[k, bi, bj] == padded[bi : bi + (1 << k), bj : bj + (1 << k)].min(), (k, bi, bj)


@pytest.mark.parametrize("shape, block", [((36, 64), 4), ((13, 50), 3), ((50, 9), 2), ((90, 160), 4)])
def test_a_block_minimum_from_the_2d_table_is_the_minimum_over_the_blocks(shape, block) -> None:
    # every rectangle of blocks: square, wide and tall ones (walked in steps), single
    # rows and columns, and those ending at the border
    reach, table, blocks, _, _ = _reach_tables(shape, block, 7 * sum(shape))
    hb, wb = blocks.shape
    log2 = np.zeros(max(shape) + 1, dtype=np.int64)
    log2[1:] = np.floor(np.log2(np.arange(1, max(shape) + 1)))
    step = 1 if hb * wb <= 900 else 7
    for bi0 in range(0, hb, step):
        for bi1 in range(bi0, hb):
            for bj0 in range(0, wb, step):
                for bj1 in range(bj0, wb, 1 if step == 1 else 3):
                    got = block_min(table, log2, bi0, bi1, bj0, bj1)
                    assert got == blocks[bi0 : bi1 + 1, bj0 : bj1 + 1].min(), (bi0, bi1, bj0, bj1)


def test_block_points_are_the_block_rays_turned_and_moved_into_the_world() -> None:
    rng = np.random.default_rng(5)
    depth = rng.uniform(0.05, 6.0, (36, 64)).astype(np.float32)
    depth[rng.random(depth.shape) < 0.1] = np.nan
    R, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    p = np.array([3.0, -1.0, 1.5])
    args = (depth, 4, 9, 16, 1, 1, 0.1, 4.0, 40.0, 40.0, 31.5, 17.5)
    rays, dz = block_returns_kernel(*args)
    pts, dz2 = block_points_kernel(*args, R, p)
    assert rays.shape[0] > 20
    np.testing.assert_array_equal(dz, dz2)
    np.testing.assert_allclose(pts, p + rays @ R.T, rtol=0.0, atol=1e-12)


def _keep_by_arrays(p, v, n_h, stop2, escape, x_min, ref, tol2, passing, e, w):
    """The rule of keep_kernel in array operations."""
    q, u = p[1 : n_h + 1], v[1 : n_h + 1]
    slow = np.einsum("ij,ij->i", u, u) <= stop2
    there = np.einsum("ij,ij->i", q - ref, q - ref) <= tol2 if escape else q[:, 0] >= x_min
    hits = np.flatnonzero(slow & there)
    keep = int(hits[0]) + 1 if hits.size else n_h
    if escape and passing:
        past = np.flatnonzero((q[:keep, :2] - e) @ w >= 0.0)
        if past.size:
            return int(past[0]) + 1, True
    return keep, keep == n_h


@pytest.mark.parametrize("seed", range(40))
def test_the_kept_samples_follow_the_guards_and_the_passing_plane(seed) -> None:
    rng = np.random.default_rng(seed)
    n, n_h = 96, 50
    p = np.cumsum(rng.normal(0.0, 0.05, (n, 3)), axis=0)
    v = rng.normal(0.0, 0.2, (n, 3)) * rng.choice([0.1, 1.0, 5.0], (n, 1))
    ref = p[rng.integers(1, n_h)] + rng.normal(0.0, 0.05, 3)
    e = p[rng.integers(0, 10), :2]
    w = rng.normal(size=2)
    w /= np.linalg.norm(w)
    for escape in (False, True):
        for passing in (False, True):
            x_min = float(p[rng.integers(1, n), 0])
            got = keep_kernel(p, v, n_h, 0.05**2 * 25, escape, x_min, ref, 0.1**2, passing, e[0], e[1], w[0], w[1])
            want = _keep_by_arrays(p, v, n_h, 0.05**2 * 25, escape, x_min, ref, 0.1**2, passing, e, w)
            assert (int(got[0]), bool(got[1])) == want


def _stoppable_by_stop_fits(rollout, limits, keep) -> int:
    """The cut of :meth:`HybridPlanner._stoppable` as it was written over :func:`stop_fits`."""
    if stop_fits(rollout, limits, keep):
        return keep
    lo, hi, best = 1, keep - 1, keep
    while lo <= hi:
        mid = (lo + hi) // 2
        if stop_fits(rollout, limits, mid):
            best, lo = mid, mid + 1
        else:
            hi = mid - 1
    return best


@pytest.mark.parametrize("limits", [LimitsConfig(), LimitsConfig(v_max_m_s=5.0, a_max_m_s2=5.0), LimitsConfig(j_max_m_s3=None, onset_jerk_m_s3=None, tilt_max_deg=None)])
def test_the_stoppable_cut_is_the_bisection_over_stop_fits(limits) -> None:
    # rollouts of both laws from starts at speed and accelerating, toward references
    # near and far: the compiled cut equals the bisection over stop_fits at every keep
    cfg = PlannerConfig(limits=limits)
    engine = RolloutEngine(cfg, design(cfg))
    rng = np.random.default_rng(7)
    T = cfg.t_s_s
    cuts = set()
    for _ in range(60):
        v0 = rng.normal(0.0, 1.0, 3) * limits.v_max_m_s
        a0 = rng.normal(0.0, 1.0, 3) * limits.a_max_m_s2 * 0.5
        ref = rng.normal(0.0, 4.0, 3)
        mode = LawMode.GOAL if rng.random() < 0.5 else LawMode.ESCAPE
        r = engine.rollout(mode, 0.0, np.zeros(3), v0, ref, a0_W=a0)
        for keep in (1, engine.n_h, len(r) - 2, len(r) - 1, int(rng.integers(1, len(r)))):
            got = int(stoppable_kernel(r.p_W, r.v_W, r.a_W, keep, T, *stop_limits(limits)))
            assert got == _stoppable_by_stop_fits(r, limits, keep)
            cuts.add(got < keep)
    assert cuts == {True, False}  # both a cut and none happened
