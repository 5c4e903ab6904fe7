"""Escape-point search of thesis section 3.3."""

from __future__ import annotations

import numpy as np
import pytest
from depth_scenes import Box, Wall, make_frame, render_depth

from app.config import EscapeConfig
from app.errors import PerceptionError
from app.perception import CollisionChecker, CollisionState, EscapeDirection, find_escape
from app.perception.escape import escape_candidates, free_with_margin, pick_free, rank_candidates
from app.perception.reference import reference_check

P0 = np.array([0.0, 0.0, 1.5])
THESIS = EscapeConfig.thesis()


def _thesis(**update) -> EscapeConfig:
    return THESIS.model_copy(update=update)


def test_candidates_step_outward_in_a_plane_ahead_of_the_collision_point() -> None:
    cfg = _thesis(directions=4, step_m=0.5, reach_m=1.0, plane_ahead_m=0.3)
    pts, dirs, dist = escape_candidates(np.array([2.0, 0.0, 1.5]), cfg)
    np.testing.assert_allclose(
        pts,
        [[2.3, 0, 2.0], [2.3, 0, 1.0], [2.3, 0.5, 1.5], [2.3, -0.5, 1.5], [2.3, 0, 2.5], [2.3, 0, 0.5], [2.3, 1.0, 1.5], [2.3, -1.0, 1.5]],
    )
    assert dirs.tolist() == [0, 1, 2, 3] * 2
    np.testing.assert_allclose(dist, [0.5] * 4 + [1.0] * 4)
    pts8, dirs8, _ = escape_candidates(np.array([2.0, 0.0, 1.5]), cfg.model_copy(update={"directions": 8}))
    assert len(pts8) == 16 and dirs8[4] == EscapeDirection.UP_LEFT
    np.testing.assert_allclose(np.linalg.norm(pts8[:8, 1:] - [0.0, 1.5], axis=1), 0.5)


def test_escape_goes_left_past_the_edge_of_a_wall_that_blocks_everything_else(small_camera, shield) -> None:
    # a box wall 3 m ahead from y = -4 (right) to y = 0.6 (left), floor to 6 m
    wall = Box((3.1, -1.7, 3.0), (0.2, 4.6, 6.0))
    frame = make_frame(small_camera, render_depth(small_camera, np.eye(3), P0, [wall, Wall(11.0)]))
    checker = CollisionChecker(small_camera, shield)
    q = np.array([2.8, 0.0, 1.5])
    assert checker.check_point(frame, q) == CollisionState.COLLISION
    cfg = _thesis(step_m=0.25, reach_m=2.0, plane_ahead_m=0.0)
    res = find_escape(checker, frame, q, cfg)
    assert res is not None and res.direction == EscapeDirection.LEFT
    # the closest: its shield's right edge (y - 0.35) clears the wall's left edge (0.6)
    assert res.point_W[1] - shield.psi_y_m >= 0.6 - 1e-9
    assert res.point_W[1] - cfg.step_m - shield.psi_y_m < 0.6
    assert res.distance_m == pytest.approx(res.point_W[1])
    assert 1 <= res.checked <= 4 * 8  # in ranking order, until the first FREE one


@pytest.mark.parametrize("directions", [4, 8])
def test_escape_returns_the_first_free_candidate_by_distance_then_direction(small_camera, shield, directions) -> None:
    objs = [Box((3.0, 0.0, 1.5), (0.3, 1.2, 0.9)), Box((3.2, -0.9, 2.4), (0.3, 0.8, 0.8)), Wall(9.0)]
    frame = make_frame(small_camera, render_depth(small_camera, np.eye(3), P0, objs))
    checker = CollisionChecker(small_camera, shield)
    cfg = _thesis(directions=directions, step_m=0.2, reach_m=1.6, plane_ahead_m=0.2)
    q = np.array([2.7, 0.0, 1.5])
    res = find_escape(checker, frame, q, cfg)
    pts, dirs, dist = escape_candidates(q, cfg)
    ref = reference_check(frame, pts, shield)
    k = int(np.flatnonzero(ref == CollisionState.FREE)[0])
    assert res is not None
    np.testing.assert_allclose(res.point_W, pts[k])
    assert (res.direction, res.distance_m) == (dirs[k], dist[k])


def test_no_escape_within_reach_returns_none(small_camera, shield) -> None:
    frame = make_frame(small_camera, render_depth(small_camera, np.eye(3), P0, [Wall(2.0)]))
    checker = CollisionChecker(small_camera, shield)
    assert find_escape(checker, frame, np.array([2.0, 0.0, 1.5]), EscapeConfig(reach_m=1.0)) is None


def test_escape_rejects_a_reach_shorter_than_one_step_and_bad_points(small_camera, shield) -> None:
    frame = make_frame(small_camera, render_depth(small_camera, np.eye(3), P0, [Wall(2.0)]))
    checker = CollisionChecker(small_camera, shield)
    with pytest.raises(PerceptionError, match="shorter than one step"):
        find_escape(checker, frame, np.array([2.0, 0.0, 1.5]), EscapeConfig(step_m=0.5, reach_m=0.3))
    with pytest.raises(PerceptionError):
        find_escape(checker, frame, np.array([2.0, np.inf, 1.5]), EscapeConfig())


def test_further_planes_repeat_the_layout_plane_step_apart() -> None:
    cfg = _thesis(step_m=0.5, reach_m=1.0, plane_ahead_m=0.3, planes=3, plane_step_m=0.5)
    pts, dirs, dist = escape_candidates(np.array([2.0, 0.0, 1.5]), cfg)
    one, _, _ = escape_candidates(np.array([2.0, 0.0, 1.5]), cfg.model_copy(update={"planes": 1}))
    assert len(pts) == 3 * len(one)
    for k in range(3):
        block = pts[k * len(one) : (k + 1) * len(one)]
        np.testing.assert_allclose(block[:, 1:], one[:, 1:])
        np.testing.assert_allclose(block[:, 0], 2.3 + 0.5 * k)
    assert dirs.tolist() == [0, 1, 2, 3] * 6
    np.testing.assert_allclose(dist, ([0.5] * 4 + [1.0] * 4) * 3)


def test_margin_needs_the_next_ring_and_the_next_plane_free() -> None:
    cfg = _thesis(step_m=0.5, reach_m=1.5, planes=2, margin_steps=1, margin_planes=1)
    free, hit = CollisionState.FREE, CollisionState.COLLISION
    states = np.full((2, 3, 4), free, dtype=np.int8)  # (plane, ring, direction)
    states[0, 1, 0] = hit  # UP, ring 2, plane 1: blocks ring 1 of plane 1 too
    states[1, 0, 2] = hit  # LEFT, ring 1, plane 2: blocks LEFT ring 1 of plane 1
    ok = free_with_margin(states.reshape(-1), cfg).reshape(2, 3, 4)
    assert not ok[0, 0, 0] and not ok[0, 1, 0] and not ok[0, 2, 0]  # outer ring: no margin checked
    assert not ok[0, 0, 2] and ok[0, 0, 1] and ok[0, 0, 3] and ok[0, 1, 2]
    assert not ok[1].any()  # the last plane has no plane beyond it
    no_margin = free_with_margin(states.reshape(-1), cfg.model_copy(update={"margin_steps": 0, "margin_planes": 0}))
    np.testing.assert_array_equal(no_margin, states.reshape(-1) == free)


@pytest.mark.parametrize("seed", range(4))
def test_the_margin_is_the_and_of_the_shifted_layouts(seed) -> None:
    # the definition, one shifted copy of the layout per margin step and plane
    cfg = _thesis(step_m=0.25, reach_m=2.0, planes=3, margin_steps=seed % 3, margin_planes=seed // 2, directions=8)
    rng = np.random.default_rng(seed)
    states = rng.choice([0, 1, 2], size=(3, 8, 8), p=[0.8, 0.1, 0.1]).astype(np.int8)
    free = states == 0
    want = free.copy()
    for j in range(1, cfg.margin_steps + 1):
        want[:, : 8 - j] &= free[:, j:]
        want[:, 8 - j :] = False
    for j in range(1, cfg.margin_planes + 1):
        want[: 3 - j] &= free[j:]
        want[3 - j :] = False
    np.testing.assert_array_equal(free_with_margin(states.reshape(-1), cfg), want.reshape(-1))
    with pytest.raises(PerceptionError, match="one per candidate"):
        free_with_margin(states.reshape(-1)[:-1], cfg)


def test_ranking_prefers_the_way_back_toward_the_goal_line_and_avoids_remembered_points() -> None:
    cfg = _thesis(step_m=0.5, reach_m=1.0, goal_line_weight=0.5)
    q = np.array([2.0, 0.5, 1.5])  # left of the goal line y = 0
    pts, dirs, dist = escape_candidates(q, cfg)
    closest = rank_candidates(pts, dist, cfg)  # no goal given: the thesis's order
    np.testing.assert_array_equal(closest, np.arange(len(pts)))
    order = rank_candidates(pts, dist, cfg, goal_yz_m=(0.0, 1.5))
    assert dirs[order[0]] == EscapeDirection.RIGHT and pts[order[0], 1] == pytest.approx(0.0)
    # the same ring first, and LEFT (away from the line) last of that ring
    assert set(order[:4].tolist()) == {0, 1, 2, 3} and order[3] == 2
    mem = pts[order[:1]].copy()
    order_m = rank_candidates(pts, dist, cfg, goal_yz_m=(0.0, 1.5), memory_W=mem)
    assert order_m[0] == order[1] and order_m[-1] == order[0]


def test_find_escape_goes_toward_the_goal_line_when_both_sides_are_free(small_camera, shield) -> None:
    # a post straight ahead, a little left of the line: both sides are free
    frame = make_frame(small_camera, render_depth(small_camera, np.eye(3), P0, [Box((3.1, 0.2, 3.0), (0.2, 0.6, 6.0)), Wall(11.0)]))
    checker = CollisionChecker(small_camera, shield)
    q = np.array([2.8, 0.0, 1.5])
    cfg = EscapeConfig(step_m=0.25, reach_m=2.0, plane_ahead_m=0.0, planes=1, margin_planes=0)
    closest = find_escape(checker, frame, q, cfg)
    toward = find_escape(checker, frame, q, cfg, goal_yz_m=(-1.0, 1.5))
    assert closest is not None and toward is not None
    assert toward.point_W[1] < 0.0  # right, toward the goal line y = -1
    ref = reference_check(frame, toward.point_W[None, :], shield)
    assert ref[0] == CollisionState.FREE


@pytest.mark.parametrize("seed", range(8))
def test_picking_in_ranking_order_gives_the_first_free_candidates_of_the_whole_check(small_camera, shield, seed) -> None:
    rng = np.random.default_rng(seed)
    objs = [Box((rng.uniform(2.5, 4.0), rng.uniform(-1.5, 1.5), rng.uniform(0.5, 2.5)), tuple(rng.uniform(0.2, 1.2, 3))) for _ in range(6)]
    frame = make_frame(small_camera, render_depth(small_camera, np.eye(3), P0, objs + [Wall(9.0)]))
    checker = CollisionChecker(small_camera, shield)
    cfg = EscapeConfig(step_m=0.25, reach_m=2.0, planes=int(rng.integers(1, 4)), margin_steps=int(rng.integers(0, 3)), margin_planes=int(rng.integers(0, 2)))
    q = np.array([rng.uniform(2.3, 3.0), rng.uniform(-0.5, 0.5), 1.5])
    pts, _, dist = escape_candidates(q, cfg)
    order = rank_candidates(pts, dist, cfg, np.array([0.0, 1.5]), rng.uniform([2, -1, 1], [4, 1, 2], (2, 3)))
    whole = order[free_with_margin(checker.check(frame, pts), cfg)[order]]
    for count in (1, 3, 6, len(pts)):
        picks, checked = pick_free(checker, frame, pts, order, cfg, count)
        np.testing.assert_array_equal(picks, whole[:count])
        assert 1 <= checked <= len(pts)
    with pytest.raises(PerceptionError, match="permutation"):
        pick_free(checker, frame, pts, np.zeros_like(order), cfg, 1)
    with pytest.raises(PerceptionError, match="count"):
        pick_free(checker, frame, pts, order, cfg, 0)


def _ranked_by_numpy(points, dist, cfg, goal_yz, memory):
    """The ranking's definition, one array operation at a time."""
    score = np.asarray(dist, dtype=float).copy()
    if goal_yz is not None and cfg.goal_line_weight > 0.0:
        score += cfg.goal_line_weight * np.hypot(points[:, 1] - goal_yz[0], points[:, 2] - goal_yz[1])
    if memory is not None and len(memory):
        d2 = ((points[:, None, :] - memory[None, :, :]) ** 2).sum(axis=2).min(axis=1)
        score = score + np.where(d2 <= cfg.memory_radius_m**2, score.max() + 1.0, 0.0)
    return np.argsort(np.round(score, 9), kind="stable")


@pytest.mark.parametrize("seed", range(10))
def test_the_ranking_is_the_stable_order_of_its_rounded_scores(seed) -> None:
    rng = np.random.default_rng(seed)
    cfg = EscapeConfig(goal_line_weight=[0.0, 0.5, 2.0][seed % 3], memory_radius_m=0.6)
    q = rng.normal([2.5, 0.0, 1.5], [0.3, 1.0, 0.3])
    pts, _, dist = escape_candidates(q, cfg)
    memory = [None, np.empty((0, 3)), rng.normal(q, 1.0, (int(rng.integers(1, 6)), 3))][seed % 3 if seed < 9 else 2]
    goal = rng.normal([0.0, 1.5], 0.5) if seed % 2 else np.array([q[1], q[2]])  # on the goal line: ties
    np.testing.assert_array_equal(rank_candidates(pts, dist, cfg, goal, memory), _ranked_by_numpy(pts, dist, cfg, goal, memory))
    np.testing.assert_array_equal(rank_candidates(pts, dist, cfg), _ranked_by_numpy(pts, dist, cfg, None, None))
    with pytest.raises(PerceptionError, match="must match"):
        rank_candidates(pts, dist[:-1], cfg)
