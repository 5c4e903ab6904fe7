"""APF baseline: repelled by a wall, drawn to the goal, behind the planner protocol."""

from __future__ import annotations

import numpy as np
import pytest

from app.config import ApfConfig, CameraConfig, PlannerConfig, PlannerKind, ShieldConfig
from app.perception.camera import CameraModel, DepthFrame
from app.planning import make_planner
from app.planning.apf import ApfPlanner, apf_force, obstacle_points_W
from app.planning.hybrid import HybridPlanner
from app.planning.protocol import Goal, Outcome
from app.planning.trajectory import Trajectory
from app.state import VehicleState

CAMERA = CameraModel.from_config(CameraConfig(width_px=320, height_px=180))


def _frame(p_W, wall_x=None) -> DepthFrame:
    p = np.asarray(p_W, float)
    R_WC, o = CAMERA.camera_pose_W(np.eye(3), p)
    d = CAMERA.pixel_rays() @ R_WC.T
    depth = np.full(d.shape[:2], np.inf)
    if wall_x is not None:
        depth = (wall_x - o[0]) / d[..., 0]
    return DepthFrame(depth.astype(np.float32), 0.0, np.eye(3), p, CAMERA)


def test_force_of_one_obstacle_point_is_the_khatib_gradient() -> None:
    p, o = np.array([0.0, 0.0, 0.0]), np.array([[1.0, 0.0, 0.0]])
    F_att, F_rep = apf_force(p, np.array([4.0, 3.0, 0.0]), o, zeta=0.5, eta=2.0, rho_0_m=2.0)
    np.testing.assert_allclose(F_att, [2.0, 1.5, 0.0])
    # eta (1/rho - 1/rho_0) / rho^2 along (p - o) / rho, rho = 1
    np.testing.assert_allclose(F_rep, [-2.0 * (1.0 - 0.5), 0.0, 0.0])
    _, F_far = apf_force(p, np.zeros(3), np.array([[2.5, 0, 0]]), 1.0, 1.0, 2.0)
    np.testing.assert_array_equal(F_far, 0.0)  # beyond rho_0: no push


def test_obstacle_points_of_a_wall_lie_on_the_wall() -> None:
    pts = obstacle_points_W(_frame((0, 0, 1.5), wall_x=3.0))
    assert len(pts) > 100
    np.testing.assert_allclose(pts[:, 0], 3.0, atol=1e-4)
    assert len(obstacle_points_W(_frame((0, 0, 1.5)))) == 0  # nothing in range


def test_free_space_waypoint_is_one_step_toward_the_goal() -> None:
    pl = ApfPlanner(PlannerConfig(), CAMERA, ShieldConfig())
    p = np.array([0.0, 0.0, 1.5])
    w = pl.waypoint(p, Goal(10.0, 2.0, 1.5), _frame(p))
    d = np.array([10.0, 2.0, 0.0])
    np.testing.assert_allclose(w - p, 0.5 * d / np.linalg.norm(d))


def test_waypoint_near_the_goal_lands_on_it() -> None:
    pl = ApfPlanner(PlannerConfig(), CAMERA, ShieldConfig())
    p = np.array([9.8, 0.1, 1.5])
    np.testing.assert_allclose(pl.waypoint(p, Goal(10.0, 0.0, 1.5), _frame(p)), [10.0, 0.0, 1.5])


def test_a_close_wall_repels_and_a_far_one_does_not() -> None:
    pl = ApfPlanner(PlannerConfig(apf=ApfConfig(eta=1.0, rho_0_m=2.0)), CAMERA, ShieldConfig())
    p = np.array([0.0, 0.0, 1.5])
    goal = Goal(3.0, 0.0, 1.5)
    near = pl.waypoint(p, goal, _frame(p, wall_x=0.8))
    assert near[0] < p[0]  # pushed back from the wall
    far = pl.waypoint(p, goal, _frame(p, wall_x=6.0))
    assert far[0] > p[0]  # beyond rho_0 the goal wins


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


@pytest.mark.parametrize("kind, cls", [(PlannerKind.APF, ApfPlanner), (PlannerKind.HYBRID, HybridPlanner)])
def test_make_planner_follows_the_mission_planner_kind(kind, cls) -> None:
    assert isinstance(make_planner(PlannerConfig(kind=kind), CAMERA, ShieldConfig()), cls)


def test_make_planner_builds_apf_even_from_an_unvalidated_kind_string() -> None:
    # model_copy(update=...) skips validation: the kind arrives as a plain string
    from app.config import CameraConfig, PlannerConfig, ShieldConfig
    from app.errors import PlanningError
    from app.perception.camera import CameraModel
    from app.planning import ApfPlanner, make_planner

    camera = CameraModel.from_config(CameraConfig())
    cfg = PlannerConfig().model_copy(update={"kind": "apf"})
    assert isinstance(make_planner(cfg, camera, ShieldConfig()), ApfPlanner)
    with pytest.raises(PlanningError, match="unknown planner kind"):
        make_planner(PlannerConfig().model_copy(update={"kind": "rrt"}), camera, ShieldConfig())
