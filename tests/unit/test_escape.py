"""Escape-point search of thesis section 3.3."""

from __future__ import annotations

import numpy as np
import pytest
from conftest import Box, Wall, make_frame, render_depth

from app.config import EscapeConfig
from app.errors import PerceptionError
from app.perception import CollisionChecker, CollisionState, EscapeDirection, find_escape
from app.perception.escape import escape_candidates
from app.perception.reference import reference_check

P0 = np.array([0.0, 0.0, 1.5])


def test_candidates_step_outward_in_a_plane_ahead_of_the_collision_point() -> None:
    cfg = EscapeConfig(directions=4, step_m=0.5, reach_m=1.0, plane_ahead_m=0.3)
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
    cfg = EscapeConfig(step_m=0.25, reach_m=2.0, plane_ahead_m=0.0)
    res = find_escape(checker, frame, q, cfg)
    assert res is not None and res.direction == EscapeDirection.LEFT
    # the closest: its shield's right edge (y - 0.35) clears the wall's left edge (0.6)
    assert res.point_W[1] - shield.psi_y_m >= 0.6 - 1e-9
    assert res.point_W[1] - cfg.step_m - shield.psi_y_m < 0.6
    assert res.distance_m == pytest.approx(res.point_W[1])
    assert res.checked == 4 * 8


@pytest.mark.parametrize("directions", [4, 8])
def test_escape_returns_the_first_free_candidate_by_distance_then_direction(small_camera, shield, directions) -> None:
    objs = [Box((3.0, 0.0, 1.5), (0.3, 1.2, 0.9)), Box((3.2, -0.9, 2.4), (0.3, 0.8, 0.8)), Wall(9.0)]
    frame = make_frame(small_camera, render_depth(small_camera, np.eye(3), P0, objs))
    checker = CollisionChecker(small_camera, shield)
    cfg = EscapeConfig(directions=directions, step_m=0.2, reach_m=1.6, plane_ahead_m=0.2)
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
