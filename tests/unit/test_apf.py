"""APF baseline: repelled by a wall, drawn to the goal, behind the planner protocol."""

from __future__ import annotations

import math

import numpy as np
import pytest
from pydantic import ValidationError

from app.config import ApfConfig, CameraConfig, PlannerConfig, PlannerKind, ShieldConfig
from app.perception.camera import CameraModel, DepthFrame
from app.planning import make_planner
from app.planning.apf import ApfPlanner, apf_force, obstacle_points_W
from app.planning.hybrid import HybridPlanner
from app.planning.protocol import DiscardReason, Goal, Outcome, PatchDiscarded
from app.planning.trajectory import Trajectory
from app.state import VehicleState

CAMERA = CameraModel.from_config(CameraConfig(width_px=320, height_px=180))


def _frame(p_W, wall_x=None, wall_y_min=-np.inf, floor=False) -> DepthFrame:
    """Depth of a wall x = wall_x (only where y >= wall_y_min) and/or the floor z = 0."""
    p = np.asarray(p_W, float)
    R_WC, o = CAMERA.camera_pose_W(np.eye(3), p)
    d = CAMERA.pixel_rays() @ R_WC.T
    depth = np.full(d.shape[:2], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        if wall_x is not None:
            t = (wall_x - o[0]) / d[..., 0]
            hit = (t > 0) & (o[1] + t * d[..., 1] >= wall_y_min)
            depth = np.where(hit, np.minimum(depth, t), depth)
        if floor:
            t = -o[2] / d[..., 2]
            depth = np.where(t > 0, np.minimum(depth, t), depth)
    return DepthFrame(depth.astype(np.float32), 0.0, np.eye(3), p, CAMERA)


def test_force_of_one_obstacle_point_is_the_khatib_gradient() -> None:
    p, o = np.array([0.0, 0.0, 0.0]), np.array([[1.0, 0.0, 0.0]])
    F_att, F_rep = apf_force(p, np.array([4.0, 3.0, 0.0]), o, zeta=0.5, eta=2.0, rho_0_m=2.0)
    np.testing.assert_allclose(F_att, [2.0, 1.5, 0.0])
    # eta (1/rho - 1/rho_0) / rho^2 along (p - o) / rho, rho = 1
    np.testing.assert_allclose(F_rep, [-2.0 * (1.0 - 0.5), 0.0, 0.0])
    _, F_far = apf_force(p, np.zeros(3), np.array([[2.5, 0, 0]]), 1.0, 1.0, 2.0)
    np.testing.assert_array_equal(F_far, 0.0)  # beyond rho_0: no push


@pytest.mark.parametrize("dist_m, expected", [(0.5, 0.5 * 2.0), (1.0, 2.0), (4.0, 2.0), (20.0, 2.0)])
def test_attraction_is_quadratic_within_d_star_and_conic_beyond(dist_m, expected) -> None:
    # zeta = 2, d* = 1: |F_att| = zeta d inside, zeta d* (bounded, continuous) outside
    goal = np.array([dist_m * 0.6, dist_m * 0.8, 0.0])
    F_att, _ = apf_force(np.zeros(3), goal, np.empty((0, 3)), zeta=2.0, eta=1.0, rho_0_m=2.0, d_star_m=1.0)
    assert np.linalg.norm(F_att) == pytest.approx(expected)
    np.testing.assert_allclose(F_att / np.linalg.norm(F_att), [0.6, 0.8, 0.0])


def test_scan_points_of_a_wall_lie_on_the_wall_one_per_column() -> None:
    pts = obstacle_points_W(_frame((0, 0, 1.5), wall_x=3.0), z_W_m=1.5, band_m=0.5, columns=32)
    assert len(pts) == 32
    np.testing.assert_allclose(pts[:, 0], 3.0, atol=1e-4)
    assert np.all(np.abs(pts[:, 2] - 1.5) <= 0.5)
    # one point per column, spread across the 90 deg view (|y| up to about x)
    assert np.all(np.diff(pts[:, 1]) < 0)  # image columns run right to left in F_W
    assert pts[0, 1] > 2.5 and pts[-1, 1] < -2.5
    assert len(obstacle_points_W(_frame((0, 0, 1.5)), 1.5, 0.5)) == 0  # nothing in range


def test_the_floor_is_not_an_obstacle_of_the_flight_level_scan() -> None:
    frame = _frame((0, 0, 1.5), floor=True)
    assert len(obstacle_points_W(frame, z_W_m=1.5, band_m=0.5)) == 0
    # ... but it is one for a scan at its own height
    low = obstacle_points_W(frame, z_W_m=0.0, band_m=0.5)
    assert len(low) > 0 and np.all(np.abs(low[:, 2]) <= 0.5)


def test_free_space_waypoint_is_one_step_toward_the_goal() -> None:
    pl = ApfPlanner(PlannerConfig(), CAMERA, ShieldConfig())
    p = np.array([0.0, 0.0, 1.5])
    w = pl.waypoint(p, Goal(10.0, 2.0, 1.5), _frame(p))
    d = np.array([10.0, 2.0, 0.0])
    np.testing.assert_allclose(w - p, ApfConfig().step_m * d / np.linalg.norm(d), atol=1e-9)


def test_waypoint_near_the_goal_lands_on_it() -> None:
    pl = ApfPlanner(PlannerConfig(), CAMERA, ShieldConfig())
    p = np.array([9.8, 0.05, 1.5])
    np.testing.assert_allclose(pl.waypoint(p, Goal(10.0, 0.0, 1.5), _frame(p)), [10.0, 0.0, 1.5])


def test_waypoint_stops_on_the_goal_plane_when_aimed_past_it() -> None:
    pl = ApfPlanner(PlannerConfig(), CAMERA, ShieldConfig())
    p = np.array([19.5, 1.0, 1.5])
    w = pl.waypoint(p, Goal(20.0, 0.0, 1.5), _frame(p))
    assert w[0] == pytest.approx(20.0)
    assert w[1] < p[1]  # still toward the aim point


@pytest.mark.parametrize("limit_deg", [15.0, 20.0])
def test_waypoint_heading_from_rest_is_limited_to_the_checkable_cone(limit_deg) -> None:
    pl = ApfPlanner(PlannerConfig(apf=ApfConfig(max_heading_deg=limit_deg)), CAMERA, ShieldConfig())
    p = np.array([0.0, 0.0, 1.5])
    w = pl.waypoint(p, Goal(2.0, -10.0, 1.5), _frame(p))  # the goal far to the right
    assert math.degrees(math.atan2(w[1] - p[1], w[0] - p[0])) == pytest.approx(-limit_deg)
    assert np.linalg.norm(w - p) == pytest.approx(ApfConfig().step_m, rel=1e-3)


def test_waypoint_from_a_queued_end_ahead_turns_more_but_stays_in_the_cone_of_the_vehicle() -> None:
    pl = ApfPlanner(PlannerConfig(), CAMERA, ShieldConfig())
    frame = _frame((0.0, 0.0, 1.5))  # captured at the vehicle
    p0 = np.array([0.8, 0.0, 1.5])  # the queued end, ahead of it
    w = pl.waypoint(p0, Goal(10.0, 10.0, 1.5), frame)
    heading = math.degrees(math.atan2(w[1] - p0[1], w[0] - p0[0]))
    bearing = math.degrees(math.atan2(w[1] - frame.p_WB_W[1], w[0] - frame.p_WB_W[0]))
    assert heading > ApfConfig().max_heading_deg + 1.0
    assert bearing == pytest.approx(ApfConfig().max_heading_deg, abs=1e-6)


def test_a_close_wall_repels_and_a_far_one_does_not() -> None:
    pl = ApfPlanner(PlannerConfig(), CAMERA, ShieldConfig())
    p = np.array([0.0, 0.0, 1.5])
    goal = Goal(10.0, 0.0, 1.5)
    F_near = pl.force(p, goal, _frame(p, wall_x=0.8))
    assert F_near[0] < 0.0  # pushed back from the wall, harder than the goal pulls
    F_far = pl.force(p, goal, _frame(p, wall_x=6.0))  # beyond rho_0: only the goal
    np.testing.assert_allclose(F_far, [ApfConfig().zeta * ApfConfig().d_star_m, 0.0, 0.0], atol=1e-12)


def test_an_obstacle_on_the_left_turns_the_waypoint_right() -> None:
    pl = ApfPlanner(PlannerConfig(), CAMERA, ShieldConfig())
    p = np.array([0.0, 0.0, 1.5])
    frame = _frame(p, wall_x=1.2, wall_y_min=0.1)  # a wall from just left of the path
    w = pl.waypoint(p, Goal(10.0, 0.0, 1.5), frame)
    assert w[1] < -0.2
    assert w[0] > p[0]


@pytest.mark.parametrize(
    "shield, reason",
    [
        (ShieldConfig(cover_radius_m=0.0), DiscardReason.COLLISION),  # the thesis's square
        # widened: the way on leaves 20 deg off the heading, and the body beside the
        # near field's box cannot be seen whole before the wall is reached
        (ShieldConfig(), DiscardReason.OUT_OF_VIEW),
    ],
)
def test_apf_planner_discards_a_waypoint_into_a_wall(shield: ShieldConfig, reason: DiscardReason) -> None:
    pl = ApfPlanner(PlannerConfig(), CAMERA, shield)
    p = np.array([0.0, 0.0, 1.5])
    goal = Goal(10.0, 0.0, 1.5)
    st = pl.initial_state(VehicleState(0.0, p), goal)
    st, patch, events = pl.step(st, VehicleState(0.0, p), _frame(p, wall_x=1.2), None)
    assert patch is None and st.outcome is Outcome.RUNNING
    assert [e.reason for e in events if isinstance(e, PatchDiscarded)] == [reason]


def test_apf_planner_flies_to_the_goal_plane_in_free_space() -> None:
    pl = ApfPlanner(PlannerConfig(), CAMERA, ShieldConfig())
    goal = Goal(3.0, 0.0, 1.5)
    p = np.array([0.0, 0.0, 1.5])
    st = pl.initial_state(VehicleState(0.0, p), goal)
    queue: Trajectory | None = None
    t, n_patches = 0.0, 0
    while t < 30 and st.outcome is Outcome.RUNNING:
        v = np.zeros(3)
        if queue is not None:
            i = min(int(np.searchsorted(queue.t_s, t)), len(queue) - 1)
            p, v = queue.p_W[i], queue.v_W[i]
        qe = None if queue is None or queue.t_s[-1] < t else queue.end()
        st, patch, _ = pl.step(st, VehicleState(t, p.copy(), v.copy()), _frame(p), qe)
        if patch is not None:
            n_patches += 1
            assert len(patch) <= pl.n_waypoint  # one waypoint period (2 Hz)
            queue = patch if qe is None else Trajectory.concat([queue, patch])
        t += 1 / 30
    assert st.outcome is Outcome.SUCCESS
    assert abs(p[0] - 3.0) <= PlannerConfig().goal_tolerance_m
    assert n_patches >= 3


@pytest.mark.parametrize("field, value", [("max_heading_deg", 90.0), ("max_heading_deg", 0.0), ("d_star_m", 0.0)])
def test_apf_config_rejects_a_heading_limit_or_d_star_out_of_range(field, value) -> None:
    with pytest.raises(ValidationError, match=field):
        ApfConfig.model_validate({field: value})


@pytest.mark.parametrize("kind, cls", [(PlannerKind.APF, ApfPlanner), (PlannerKind.HYBRID, HybridPlanner)])
def test_make_planner_follows_the_mission_planner_kind(kind, cls) -> None:
    assert isinstance(make_planner(PlannerConfig(kind=kind), CAMERA, ShieldConfig()), cls)


def test_make_planner_builds_apf_even_from_an_unvalidated_kind_string() -> None:
    # model_copy(update=...) skips validation: the kind arrives as a plain string
    from app.errors import PlanningError

    camera = CameraModel.from_config(CameraConfig())
    cfg = PlannerConfig().model_copy(update={"kind": "apf"})
    assert isinstance(make_planner(cfg, camera, ShieldConfig()), ApfPlanner)
    with pytest.raises(PlanningError, match="unknown planner kind"):
        make_planner(PlannerConfig().model_copy(update={"kind": "rrt"}), camera, ShieldConfig())
