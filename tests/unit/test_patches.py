"""Receding-horizon rollouts: limits, ZOH consistency, convergence, collision verdicts."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.config import CameraConfig, LimitsConfig, PlannerConfig, ShieldConfig, ShieldFacing
from app.errors import PerceptionError, PlanningError
from app.perception.camera import CameraModel, DepthFrame
from app.perception.collision import CollisionChecker, CollisionState, near_field_depth_m
from app.perception.memory import PointMemory
from app.planning.lqr import LawMode, design
from app.planning.patches import RolloutEngine, check_rollout, check_rollouts, stop_along, stop_fits, stop_reach
from app.planning.trajectory import Trajectory

CFG = PlannerConfig()
ENGINE = RolloutEngine(CFG, design(CFG))
CAMERA = CameraModel.from_config(CameraConfig(width_px=320, height_px=180))
CHECKER = CollisionChecker(CAMERA, ShieldConfig())


def _wall_frame(x_wall: float, p_W=(0.0, 0.0, 1.5)) -> DepthFrame:
    """Level camera at p_W facing a wall x = x_wall: depth = distance / ray_z."""
    p = np.asarray(p_W, float)
    R_WC, o = CAMERA.camera_pose_W(np.eye(3), p)
    rays_W = CAMERA.pixel_rays() @ R_WC.T
    depth = ((x_wall - o[0]) / rays_W[..., 0]).astype(np.float32)
    return DepthFrame(depth, 0.0, np.eye(3), p, CAMERA)


START = [
    ((0, 0, 1.5), (0, 0, 0), (20, 0, 1.5)),
    ((0, 0, 1.5), (1.5, 0, 0), (0, 8, 6)),
    ((2, -1, 3), (-1, 1, -0.8), (-10, 4, 0.5)),
    ((0, 0, 1.5), (3, 0, 2), (5, 0, 1.5)),  # faster than allowed at the start
]


@pytest.mark.parametrize("mode", list(LawMode))
@pytest.mark.parametrize("p0, v0, ref", START)
def test_rollouts_respect_the_acceleration_and_speed_limits(mode, p0, v0, ref) -> None:
    r = ENGINE.rollout(mode, 0.0, p0, v0, ref, n_steps=400)
    lim = CFG.limits
    assert np.all(np.linalg.norm(r.a_W, axis=1) <= lim.a_max_m_s2 + 1e-9)
    admissible_start = np.hypot(*v0[:2]) <= lim.v_max_m_s and abs(v0[2]) <= lim.v_z_max_m_s
    first = 0 if admissible_start else 100  # an over-speed start is braked at a_max first
    assert np.all(np.hypot(r.v_W[first:, 0], r.v_W[first:, 1]) <= lim.v_max_m_s + 1e-9)
    assert np.all(np.abs(r.v_W[first:, 2]) <= lim.v_z_max_m_s + 1e-9)


@pytest.mark.parametrize("p0, v0, ref", START)
def test_samples_are_consistent_with_the_zoh_double_integrator(p0, v0, ref) -> None:
    r = ENGINE.rollout(LawMode.GOAL, 3.0, p0, v0, ref)
    T = CFG.t_s_s
    np.testing.assert_allclose(r.p_W[1:], r.p_W[:-1] + r.v_W[:-1] * T + r.a_W[:-1] * T**2 / 2, atol=1e-12)
    np.testing.assert_allclose(r.v_W[1:], r.v_W[:-1] + r.a_W[:-1] * T, atol=1e-12)
    np.testing.assert_allclose(r.t_s, 3.0 + T * np.arange(len(r)))
    assert len(r) == ENGINE.n_h + ENGINE.n_safety + 1


@pytest.mark.parametrize("mode", list(LawMode))
def test_rollouts_converge_to_the_reference_at_rest(mode) -> None:
    r = ENGINE.rollout(mode, 0.0, (0, 0, 1.5), (1.5, 0, 0), (12, -3, 2.5), n_steps=3000)
    np.testing.assert_allclose(r.p_W[-1], [12, -3, 2.5], atol=1e-3)
    assert np.linalg.norm(r.v_W[-1]) < 1e-3


def test_unsaturated_rollout_is_the_linear_closed_loop() -> None:
    law = ENGINE.law(LawMode.ESCAPE)
    x0 = np.array([0.05, 0.02, -0.03, 0.0, 0.01, -0.02])  # small: no limit is reached
    r = ENGINE.rollout(LawMode.ESCAPE, 0.0, x0[0::2], x0[1::2], np.zeros(3), n_steps=50)
    x = x0.copy()
    for k in range(51):
        np.testing.assert_allclose(r.p_W[k], x[0::2], atol=1e-12)
        np.testing.assert_allclose(r.v_W[k], x[1::2], atol=1e-12)
        np.testing.assert_allclose(r.a_W[k], -law.K @ x, atol=1e-9)
        x = law.A_cl @ x


def test_a_far_goal_is_approached_at_the_speed_limit_not_at_the_lqr_acceleration() -> None:
    r = ENGINE.rollout(LawMode.GOAL, 0.0, (0, 0, 1.5), (0, 0, 0), (20, 0, 1.5))
    assert np.linalg.norm(r.a_W[0]) == pytest.approx(CFG.limits.a_max_m_s2)
    assert r.v_W[-1, 0] == pytest.approx(CFG.limits.v_max_m_s)


def test_patch_keeps_samples_after_the_queued_start() -> None:
    r = ENGINE.rollout(LawMode.GOAL, 10.0, (0, 0, 1.5), (1, 0, 0), (20, 0, 1.5))
    patch = r.patch(ENGINE.n_h, 0.0)
    assert len(patch) == ENGINE.n_h
    assert patch.t_s[0] == pytest.approx(10.0 + CFG.t_s_s)
    assert patch.t_s[-1] == pytest.approx(10.0 + CFG.t_h_s)
    np.testing.assert_array_equal(patch.p_W, r.p_W[1 : ENGINE.n_h + 1])


def test_other_limits_are_honoured() -> None:
    cfg = PlannerConfig(limits=LimitsConfig(v_max_m_s=0.5, a_max_m_s2=0.5, v_z_max_m_s=0.2))
    eng = RolloutEngine(cfg, design(cfg))
    r = eng.rollout(LawMode.ESCAPE, 0.0, (0, 0, 1), (0, 0, 0), (5, 5, 5), n_steps=500)
    assert np.hypot(r.v_W[:, 0], r.v_W[:, 1]).max() == pytest.approx(0.5)
    assert np.abs(r.v_W[:, 2]).max() == pytest.approx(0.2)
    assert np.linalg.norm(r.a_W, axis=1).max() <= 0.5 + 1e-9


def test_wall_beyond_the_horizon_is_free_from_hover() -> None:
    checker = CollisionChecker(CAMERA, ShieldConfig())
    r = ENGINE.rollout(LawMode.GOAL, 0.0, (0, 0, 1.5), (0, 0, 0), (20, 0, 1.5))
    v = check_rollout(checker, _wall_frame(8.0), r)
    assert v.state is CollisionState.FREE and v.index is None
    # the first samples are in the near field: out of view whatever the scene, skipped
    assert v.blind > 0 and np.all(v.states[: v.blind] == CollisionState.OUT_OF_VIEW)


def test_wall_within_the_horizon_collides_where_the_shield_reaches_it() -> None:
    shield = ShieldConfig()
    checker = CollisionChecker(CAMERA, shield)
    r = ENGINE.rollout(LawMode.GOAL, 0.0, (0.5, 0, 1.5), (1.5, 0, 0), (20, 0, 1.5))
    x_wall = 2.5
    v = check_rollout(checker, _wall_frame(x_wall), r)
    assert v.state is CollisionState.COLLISION
    # hand answer: the first sample whose shield plane x + psi_x is at or past the wall
    expected = int(np.flatnonzero(r.p_W[:, 0] + shield.psi_x_m >= x_wall)[0])
    assert abs(v.index - expected) <= 1


def test_lateral_rollout_leaves_the_view() -> None:
    checker = CollisionChecker(CAMERA, ShieldConfig())
    r = ENGINE.rollout(LawMode.ESCAPE, 0.0, (0.3, 0, 1.5), (0, 0, 0), (0.3, 4, 1.5))
    assert check_rollout(checker, _wall_frame(8.0), r).state is CollisionState.OUT_OF_VIEW


def test_near_field_grows_with_pitch() -> None:
    from app.frames import rotation_zxy

    square = ShieldConfig(cover_radius_m=0.0)
    level = near_field_depth_m(CAMERA, square, np.eye(3))
    pitched = near_field_depth_m(CAMERA, square, rotation_zxy(0.0, np.radians(10), 0.0))
    assert level == pytest.approx(max(0.35 / 1.0, (0.25 + 0.02) / (90 / CAMERA.fy_px)), rel=1e-6)
    assert pitched > level
    # widened: the body sphere (0.17 m, centre 0.02 m below the lens) inside the
    # vertical half view a, the shield 0.25 m beyond its centre
    a = np.arctan(90 / CAMERA.fy_px)
    body = ShieldConfig(cover_radius_m=0.17)
    widened = near_field_depth_m(CAMERA, body, np.eye(3))
    assert widened == pytest.approx(0.25 + (0.17 + 0.02 * np.cos(a)) / np.sin(a), rel=1e-6)
    assert near_field_depth_m(CAMERA, body, rotation_zxy(0.0, np.radians(10), 0.0)) > widened > level
    # the default sphere, the body and 5 cm beside it, reaches farther
    assert near_field_depth_m(CAMERA, ShieldConfig(), np.eye(3)) == pytest.approx(0.25 + (0.22 + 0.02 * np.cos(a)) / np.sin(a), rel=1e-6)


def test_the_near_field_of_a_widened_shield_reaches_farther_off_the_axis() -> None:
    frame = _wall_frame(8.0)
    c = CAMERA.camera_pose_W(np.eye(3), frame.p_WB_W)[1]
    square = CollisionChecker(CAMERA, ShieldConfig(cover_radius_m=0.0))
    widened = CollisionChecker(CAMERA, ShieldConfig())
    n_sq = near_field_depth_m(CAMERA, ShieldConfig(cover_radius_m=0.0), np.eye(3))
    n_wd = near_field_depth_m(CAMERA, ShieldConfig(), np.eye(3))
    # straight ahead of the body (0.02 m below the lens): the point's shield plane
    # against the near field depth
    dz = frame.p_WB_W[2] - c[2]
    ahead = c + np.array([[d - 0.25, 0.0, dz] for d in (n_sq - 0.01, n_sq + 0.01, n_wd - 0.01, n_wd + 0.01)])
    assert square.near_field(frame, ahead).tolist() == [True, False, False, False]
    assert widened.near_field(frame, ahead).tolist() == [True, True, True, False]
    # 0.7 m deep, 35 deg aside: beyond the straight-ahead near field, yet the body
    # sphere meets the 45 deg edge of the view (0.7 sin 45 - 0.49 cos 45 < 0.17)
    side = c + np.array([[0.7, 0.7 * np.tan(np.radians(35.0)), 0.0]])
    assert widened.near_field(frame, side).tolist() == [True]
    assert square.near_field(frame, side).tolist() == [False]
    # where it is not near, the widened shield of a point in view is in view
    q = c + np.column_stack([np.linspace(0.3, 3.0, 400), np.linspace(-1.0, 1.0, 400) ** 3, np.zeros(400)])
    far = ~widened.near_field(frame, q)
    in_front = np.abs(q[:, 1] - c[1]) < 0.5 * (q[:, 0] - c[0])  # well inside the 45 deg view
    assert (widened.check(frame, q[far & in_front]) != CollisionState.OUT_OF_VIEW).all()


def test_a_sideways_move_in_the_near_field_is_never_skipped_as_blind() -> None:
    checker = CollisionChecker(CAMERA, ShieldConfig())
    r = ENGINE.rollout(LawMode.ESCAPE, 0.0, (0.0, 0, 1.5), (0, 0, 0), (0.0, 1.0, 1.5))
    v = check_rollout(checker, _wall_frame(8.0), r)
    assert v.state is CollisionState.OUT_OF_VIEW
    assert np.all(np.abs(r.p_W[: v.blind, 1]) <= 0.5 * ShieldConfig().psi_y_m)


def test_a_move_behind_the_camera_is_never_skipped_as_blind() -> None:
    # straight back along the camera axis: within half a shield sideways all the way,
    # yet behind where the camera looks (a yaw scan can leave the camera facing away
    # from the way on)
    checker = CollisionChecker(CAMERA, ShieldConfig())
    r = ENGINE.rollout(LawMode.ESCAPE, 0.0, (0.0, 0, 1.5), (0, 0, 0), (-2.0, 0.0, 1.5))
    v = check_rollout(checker, _wall_frame(8.0), r)
    assert v.state is CollisionState.OUT_OF_VIEW
    assert np.all(r.p_W[: v.blind, 0] >= -0.5 * ShieldConfig().psi_x_m)


def test_near_field_kind_tells_the_depth_near_field_from_the_sphere_beside_the_edge() -> None:
    from app.perception.collision import NEAR_DEPTH, NEAR_NONE, NEAR_SPHERE

    frame = _wall_frame(8.0)
    c = CAMERA.camera_pose_W(np.eye(3), frame.p_WB_W)[1]
    widened = CollisionChecker(CAMERA, ShieldConfig())
    square = CollisionChecker(CAMERA, ShieldConfig(cover_radius_m=0.0))
    n_wd = near_field_depth_m(CAMERA, ShieldConfig(), np.eye(3))
    dz = frame.p_WB_W[2] - c[2]
    q = c + np.array(
        [
            [n_wd - 0.25 - 0.01, 0.0, dz],  # straight ahead, the plane just inside the near field
            [n_wd - 0.25 + 0.01, 0.0, dz],  # just beyond it
            [0.7, 0.7 * np.tan(np.radians(35.0)), 0.0],  # beyond it, 35 deg aside: the sphere meets the edge
            [2.0, 0.0, 0.0],
        ]
    )
    assert widened.near_field_kind(frame, q).tolist() == [NEAR_DEPTH, NEAR_NONE, NEAR_SPHERE, NEAR_NONE]
    np.testing.assert_array_equal(widened.near_field(frame, q), widened.near_field_kind(frame, q) != NEAR_NONE)
    # the thesis's square has no sphere: its near field is the depth alone
    assert NEAR_SPHERE not in square.near_field_kind(frame, q).tolist()


def test_a_creep_blind_all_the_way_beside_the_view_is_out_of_view() -> None:
    from app.perception.collision import NEAR_DEPTH, NEAR_SPHERE

    # from rest just ahead of the lens, 0.15 m forward and 0.16 m aside: within half a
    # shield of the start all the way, every sample in the near field, none seen; the
    # samples past the near field's depth are near only because their body sphere
    # meets the view's edge, on a side no frame has shown (the body sphere alone, 0.17 m)
    checker = CollisionChecker(CAMERA, ShieldConfig(cover_radius_m=0.17))
    frame = _wall_frame(8.0)
    r = ENGINE.rollout(LawMode.ESCAPE, 0.0, (0.4, 0.12, 1.5), (0, 0, 0), (0.55, 0.28, 1.5))
    kind = checker.near_field_kind(frame, r.p_W)
    assert kind[0] == NEAR_DEPTH and kind[-1] == NEAR_SPHERE
    v = check_rollout(checker, frame, r)
    assert v.blind == len(r)
    assert v.state is CollisionState.OUT_OF_VIEW
    assert v.index == int(np.argmax(kind == NEAR_SPHERE))
    # the same creep kept inside the near field's depth is the vehicle's immediate
    # surroundings, checked through from earlier frames: flown
    r = ENGINE.rollout(LawMode.ESCAPE, 0.0, (0.2, 0.0, 1.5), (0, 0, 0), (0.35, 0.15, 1.5))
    assert (checker.near_field_kind(frame, r.p_W) == NEAR_DEPTH).all()
    v = check_rollout(checker, frame, r)
    assert (v.state, v.blind) == (CollisionState.FREE, len(r))


def test_a_tilted_camera_does_not_stretch_the_near_field_ahead() -> None:
    from app.frames import rotation_zxy

    # pitched nose down by the half vertical field of view (hard acceleration): the
    # way ahead at the vehicle's height is above the view at every depth, and the
    # tilted view's own near field would reach every depth. The near field is that
    # of a view tilted by half as much, so a rollout straight ahead is out of view
    # where it leaves it, never flown blind for metres
    half_v = math.atan((CAMERA.height_px / 2) / CAMERA.fy_px)
    p = np.array([0.0, 0.0, 1.5])
    R_WB = rotation_zxy(0.0, half_v + math.radians(1.0), 0.0)
    R_WC, _ = CAMERA.camera_pose_W(R_WB, p)
    assert R_WC[0, 2] > 0.5 and R_WC[2, 2] < 0.0  # looking ahead and down
    depth = np.full((CAMERA.height_px, CAMERA.width_px), 8.0, np.float32)
    frame = DepthFrame(depth, 0.0, R_WB, p, CAMERA)
    checker = CollisionChecker(CAMERA, ShieldConfig())
    r = ENGINE.rollout(LawMode.GOAL, 0.0, (0.0, 0, 1.5), (3.0, 0, 0), (20.0, 0.0, 1.5))
    assert r.p_W[-1, 0] > 2.5
    assert near_field_depth_m(CAMERA, ShieldConfig(), R_WB) > r.p_W[-1, 0] + 1.0
    half = rotation_zxy(0.0, 0.5 * half_v, 0.0)
    bound = near_field_depth_m(CAMERA, ShieldConfig(), half)
    assert bound < 1.5
    near = checker.near_field(frame, r.p_W)
    assert near[0] and not near[-1]
    v = check_rollout(checker, frame, r)
    assert v.state is CollisionState.OUT_OF_VIEW
    assert r.p_W[v.index, 0] < bound + 0.1  # the first sample past the near field
    # tilted by less than half, the near field is the tilted view's own
    R_WB = rotation_zxy(0.0, 0.4 * half_v, 0.0)
    frame = DepthFrame(depth, 0.0, R_WB, p, CAMERA)
    n = near_field_depth_m(CAMERA, ShieldConfig(), R_WB)
    c = CAMERA.camera_pose_W(R_WB, p)[1]
    axis = CAMERA.camera_pose_W(R_WB, p)[0][:, 2]
    # points straight ahead at the lens's height, their shield planes either side of it
    q = np.array([[c[0] + (n + e) / axis[0] - 0.25, c[1], c[2]] for e in (-0.02, 0.02)])
    assert checker.near_field(frame, q).tolist() == [True, False]


def test_retrace_follows_the_polyline_rest_to_rest_within_the_limits() -> None:
    from app.planning.patches import retrace

    path = np.array([[0.0, 0.0, 1.5], [-1.0, 0.0, 1.5], [-1.0, -0.5, 1.5]])
    tr = retrace(path, 3.0, 0.02, 0.6, 1.0, 0.25)
    np.testing.assert_allclose(tr.t_s, 3.0 + 0.02 * np.arange(1, len(tr) + 1))
    np.testing.assert_allclose(tr.p_W[-1], path[-1], atol=1e-12)
    np.testing.assert_allclose(tr.v_W[-1], 0.0, atol=1e-12)
    # on one of the two segments at every sample
    on_first = (np.abs(tr.p_W[:, 1]) < 1e-12) & (tr.p_W[:, 0] <= 1e-12) & (tr.p_W[:, 0] >= -1.0 - 1e-12)
    on_second = np.abs(tr.p_W[:, 0] + 1.0) < 1e-12
    assert np.all(on_first | on_second)
    assert np.linalg.norm(tr.v_W, axis=1).max() <= 0.6 + 1e-9
    assert np.abs(np.diff(np.linalg.norm(tr.v_W, axis=1))).max() <= 1.0 * 0.02 + 1e-9
    # the 90 degree corner is flown from rest to rest: 1 m at 0.6 m/s with 0.6 s
    # ramps takes 1 / 0.6 + 0.6 = 2.27 s (114 samples), then 0.5 m 1.43 s (72)
    assert len(tr) == 114 + 72
    np.testing.assert_allclose(tr.p_W[113], path[1], atol=1e-12)
    np.testing.assert_allclose(tr.v_W[113], 0.0, atol=1e-12)
    np.testing.assert_array_equal(tr.yaw_rad, 0.25)


def test_retrace_flies_through_a_gentle_turn_and_stops_at_a_reversal() -> None:
    from app.planning.patches import retrace

    # a 10 degree turn is flown at speed: one trapezoid over the 2 m
    bend = math.radians(10.0)
    path = np.array([[0.0, 0.0, 1.5], [1.0, 0.0, 1.5], [1.0 + math.cos(bend), math.sin(bend), 1.5]])
    tr = retrace(path, 0.0, 0.02, 0.6, 1.0, 0.0)
    assert len(tr) == math.ceil((2.0 / 0.6 + 0.6) / 0.02 - 1e-9)
    # at cruise speed between the ramps (0.6 s each, 30 samples), corner included
    np.testing.assert_allclose(np.linalg.norm(tr.v_W[31:-31], axis=1), 0.6, atol=1e-9)
    # a hairpin (out and back along the same line) stops at its tip and never
    # runs past it: the autopilot is never asked to reverse at speed
    hairpin = np.array([[0.0, 0.0, 1.5], [1.0, 0.0, 1.5], [0.0, 0.2, 1.5]])
    tr = retrace(hairpin, 0.0, 0.02, 0.6, 1.0, 0.0)
    assert tr.p_W[:, 0].max() <= 1.0 + 1e-12
    tip = int(np.argmax(tr.p_W[:, 0]))
    np.testing.assert_allclose(tr.v_W[tip], 0.0, atol=1e-12)
    assert np.abs(np.diff(tr.v_W, axis=0)).max() <= 1.0 * 0.02 + 1e-9


def test_retrace_refuses_a_bad_corner_angle() -> None:
    from app.errors import PlanningError
    from app.planning.patches import retrace

    with pytest.raises(PlanningError, match="corner_deg"):
        retrace([[0.0, 0.0, 1.5], [1.0, 0.0, 1.5]], 0.0, 0.02, 0.6, 1.0, 0.0, corner_deg=0.0)


def test_untangle_cuts_the_loop_of_a_trail_that_went_on_and_came_back() -> None:
    from app.planning.patches import untangle

    # out along x to 1 m at 0.1 m spacing, back to 0.5 m 0.05 m aside, then off in y
    out = np.array([[0.1 * k, 0.0, 1.5] for k in range(11)])
    back = np.array([[1.0 - 0.1 * k, 0.05, 1.5] for k in range(1, 6)])
    off = np.array([[0.5, 0.05 + 0.1 * k, 1.5] for k in range(1, 6)])
    P = np.vstack([out, back, off])
    q = untangle(P, 0.15)
    assert q[0] == 0 and q[-1] == len(P) - 1
    assert np.all(np.diff(q) > 0)
    kept = P[q]
    # the excursion past x = 0.6 is gone, and no chord is longer than the radius
    assert kept[:, 0].max() <= 0.6 + 1e-9
    assert np.linalg.norm(np.diff(kept, axis=0), axis=1).max() <= 0.15 + 1e-9
    # a straight trail keeps its vertices at the trail step
    np.testing.assert_array_equal(untangle(out, 0.15), np.arange(11))


def test_untangle_refuses_bad_input() -> None:
    from app.errors import PlanningError
    from app.planning.patches import untangle

    with pytest.raises(PlanningError, match="radius_m"):
        untangle([[0.0, 0.0, 0.0]], 0.0)
    with pytest.raises(PlanningError, match="path_W"):
        untangle([[0.0, np.nan, 0.0]], 0.1)


def test_retrace_refuses_a_path_without_length() -> None:
    from app.errors import PlanningError
    from app.planning.patches import retrace

    with pytest.raises(PlanningError):
        retrace([[1.0, 0.0, 1.5], [1.0, 0.0, 1.5]], 0.0, 0.02, 0.6, 1.0, 0.0)


# ---------------------------------------------------------------- heading


def test_follow_yaw_turns_toward_the_velocity_at_the_rate_limit_and_holds_at_rest() -> None:
    from app.planning.patches import follow_yaw

    v = np.zeros((80, 3))
    v[1:60, 1] = 1.0  # moving along +y (heading pi/2) ...
    # ... then at rest: the heading holds
    yaw = follow_yaw(v, 0.0, 0.3, np.radians(90.0), 0.02)
    step = np.radians(90.0) * 0.02
    assert yaw[0] == 0.0
    assert np.all(np.abs(np.diff(yaw)) <= step + 1e-12)
    np.testing.assert_allclose(yaw[1:26], step * np.arange(1, 26))  # turning, rate-limited
    assert yaw[50] == pytest.approx(np.pi / 2)  # 90 deg at 90 deg/s: 50 steps of 20 ms
    np.testing.assert_allclose(yaw[50:], np.pi / 2)


def test_turn_in_place_holds_the_position_at_rest_and_ends_at_the_target_heading() -> None:
    from app.planning.patches import turn_in_place

    p = np.array([1.0, 2.0, 1.5])
    tr = turn_in_place(p, 3.0, 0.02, np.radians(170.0), np.radians(-170.0), np.radians(90.0), 0.3)
    np.testing.assert_allclose(tr.p_W, np.tile(p, (len(tr), 1)))
    assert not tr.v_W.any() and not tr.a_W.any()
    assert tr.t_s[0] == pytest.approx(3.02)
    assert tr.yaw_rad[-1] == pytest.approx(np.radians(190.0))  # the short way, through 180 deg
    assert np.all(np.abs(np.diff(tr.yaw_rad)) <= np.radians(90.0) * 0.02 + 1e-12)
    assert tr.t_s[-1] - tr.t_s[0] >= 20.0 / 90.0 + 0.3 - 0.05


def test_the_commanded_acceleration_slews_at_the_jerk_limit_from_the_queued_one() -> None:
    j_max = CFG.limits.j_max_m_s3
    assert j_max is not None
    T = CFG.t_s_s
    a0 = np.array([0.0, 1.0, 0.0])  # the queued end was turning left
    r = ENGINE.rollout(LawMode.ESCAPE, 0.0, (0, 0, 1.5), (1.0, 0.5, 0), (1.0, -3.0, 1.5), a0_W=a0)
    steps = np.linalg.norm(np.diff(np.vstack([a0, r.a_W]), axis=0), axis=1)
    assert np.hypot(r.v_W[:, 0], r.v_W[:, 1]).max() == pytest.approx(CFG.limits.v_max_m_s)  # it reaches v_max
    # the slew holds up to the speed limit's projection, which turning at v_max adds a little to
    assert np.all(steps[:60] <= j_max * T + 1e-9)
    assert steps.max() <= 1.2 * j_max * T
    # the LQR alone would jump to the acceleration limit at once
    free = RolloutEngine(PlannerConfig(limits=LimitsConfig(j_max_m_s3=None, onset_jerk_m_s3=None)), design(CFG))
    r_free = free.rollout(LawMode.ESCAPE, 0.0, (0, 0, 1.5), (1.0, 0.5, 0), (1.0, -3.0, 1.5), a0_W=a0)
    assert np.linalg.norm(r_free.a_W[0] - a0) > 10 * j_max * T


def test_without_a_queued_acceleration_the_first_command_is_free_then_slewed() -> None:
    r = ENGINE.rollout(LawMode.GOAL, 0.0, (0, 0, 1.5), (0, 0, 0), (20, 0, 1.5))
    assert np.linalg.norm(r.a_W[0]) == pytest.approx(CFG.limits.a_max_m_s2)
    r0 = ENGINE.rollout(LawMode.GOAL, 0.0, (0, 0, 1.5), (0, 0, 0), (20, 0, 1.5), a0_W=np.zeros(3))
    assert np.linalg.norm(r0.a_W[0]) == pytest.approx(CFG.limits.j_max_m_s3 * CFG.t_s_s)


def test_a_queued_acceleration_must_be_finite() -> None:
    from app.errors import PlanningError

    with pytest.raises(PlanningError, match="a0_W"):
        ENGINE.rollout(LawMode.GOAL, 0.0, (0, 0, 1.5), (0, 0, 0), (20, 0, 1.5), a0_W=(np.nan, 0, 0))


# a fast plan: the sweep's limits at 6 m/s (a_max scaled to its cap)
FAST = LimitsConfig(v_max_m_s=6.0, a_max_m_s2=5.0)
FAST_ENGINE = RolloutEngine(PlannerConfig(limits=FAST), design(CFG))


def _demand(r, drag: float) -> np.ndarray:
    """The horizontal thrust demand a + drag v of each sample (N, 2), m/s^2."""
    return r.a_W[:, :2] + drag * r.v_W[:, :2]


@pytest.mark.parametrize("v0", [(0.0, 0.0, 0.0), (4.0, 0.0, 0.0), (5.5, 1.0, 0.0)])
def test_a_fast_rollout_asks_no_more_thrust_than_the_tilt_budget(v0) -> None:
    budget = FAST.thrust_budget_m_s2()
    assert budget == pytest.approx(9.80665 * math.tan(math.radians(35.0)))
    r = FAST_ENGINE.rollout(LawMode.ESCAPE, 0.0, (0, 0, 1.5), v0, (40.0, 5.0, 1.5), n_steps=300)
    assert np.all(np.linalg.norm(_demand(r, FAST.drag_per_s), axis=1) <= budget + 1e-9)
    assert np.hypot(*r.v_W[-1, :2]) > 5.5  # it still gets to speed
    # with no jerk limit (whose taper near v_max also eases the demand) the budget
    # alone holds it; without the budget the plan accelerates on at a_max into the drag
    for tilt, holds in ((35.0, True), (None, False)):
        lim = FAST.model_copy(update={"j_max_m_s3": None, "onset_jerk_m_s3": None, "tilt_max_deg": tilt})
        eng = RolloutEngine(PlannerConfig(limits=lim), design(CFG))
        r = eng.rollout(LawMode.ESCAPE, 0.0, (0, 0, 1.5), v0, (40.0, 5.0, 1.5), n_steps=300)
        peak = float(np.max(np.linalg.norm(_demand(r, FAST.drag_per_s), axis=1)))
        assert (peak <= budget + 1e-9) if holds else (peak > budget + 2.0)


def test_a_start_faster_than_the_budget_holds_is_brought_within_it() -> None:
    # 7.5 m/s against 1 /s of drag needs more than the 6.87 m/s^2 budget even unaccelerated
    r = FAST_ENGINE.rollout(LawMode.GOAL, 0.0, (0, 0, 1.5), (7.5, 0, 0), (40.0, 0, 1.5), a0_W=None)
    d = np.linalg.norm(_demand(r, FAST.drag_per_s), axis=1)
    assert d[0] <= FAST.thrust_budget_m_s2() + 1e-9
    assert r.v_W[-1, 0] < 6.0 + 1e-9


def test_the_thrust_demand_changes_no_faster_than_the_onset_limit() -> None:
    T = CFG.t_s_s
    onset = FAST.onset_jerk_m_s3
    r = FAST_ENGINE.rollout(LawMode.ESCAPE, 0.0, (0, 0, 1.5), (0, 0, 0), (40.0, 5.0, 1.5), n_steps=300, a0_W=(0, 0, 0))
    # the demand's change a step: (a_k - a_k-1) + drag (v_k - v_k-1); before the speed
    # limit's projection, which only ever takes acceleration away
    rate = np.linalg.norm(np.diff(_demand(r, FAST.drag_per_s), axis=0), axis=1) / T
    below = np.hypot(r.v_W[1:, 0], r.v_W[1:, 1]) < FAST.v_max_m_s - 0.05
    assert np.all(rate[below] <= onset + 1e-6)
    assert np.max(rate[below]) > 0.9 * onset  # and the limit is what paces it
    loose = RolloutEngine(PlannerConfig(limits=FAST.model_copy(update={"onset_jerk_m_s3": None})), design(CFG))
    r_loose = loose.rollout(LawMode.ESCAPE, 0.0, (0, 0, 1.5), (0, 0, 0), (40.0, 5.0, 1.5), n_steps=300, a0_W=(0, 0, 0))
    rate_loose = np.linalg.norm(np.diff(_demand(r_loose, FAST.drag_per_s), axis=0), axis=1) / T
    assert np.max(rate_loose) > onset + 1.0


def test_at_the_default_limits_neither_budget_binds() -> None:
    loose = CFG.limits.model_copy(update={"tilt_max_deg": None, "onset_jerk_m_s3": None})
    plain = RolloutEngine(PlannerConfig(limits=loose), design(CFG))
    for p0, v0, ref in START:
        for mode in LawMode:
            a = ENGINE.rollout(mode, 0.0, p0, v0, ref, n_steps=200, a0_W=(0, 0, 0))
            b = plain.rollout(mode, 0.0, p0, v0, ref, n_steps=200, a0_W=(0, 0, 0))
            np.testing.assert_array_equal(a.p_W, b.p_W)
            np.testing.assert_array_equal(a.a_W, b.a_W)


# --------------------------------------------------------------------------- stop_along


def _path(speed: float = 1.5, n: int = 46, curve: float = 0.2) -> Trajectory:
    """A checked tail: moving at ``speed`` along x, curving toward +y, from the queued end."""
    T = CFG.t_s_s
    t = 5.0 + T * np.arange(n)
    tau = t - t[0]
    p = np.stack([speed * tau, curve * tau**2, np.full(n, 1.5)], axis=1)
    v = np.stack([np.full(n, speed), 2 * curve * tau, np.zeros(n)], axis=1)
    a = np.stack([np.zeros(n), np.full(n, 2 * curve), np.zeros(n)], axis=1)
    return Trajectory(t, p, v, a, np.full(n, 0.3))


def _off_polyline(q: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Distance of each point q (M, 3) to the polyline P (N, 3)."""
    a, b = P[:-1], P[1:]
    ab = b - a
    w = np.clip(np.einsum("mkj,kj->mk", q[:, None, :] - a[None], ab) / np.einsum("kj,kj->k", ab, ab), 0, 1)
    c = a[None] + w[..., None] * ab[None]
    return np.min(np.linalg.norm(q[:, None, :] - c, axis=2), axis=1)


def test_a_stop_keeps_to_the_checked_path_and_ends_at_rest_within_the_limits() -> None:
    path = _path()
    st = stop_along(path, 2.0, 4.0)
    T = CFG.t_s_s
    np.testing.assert_allclose(st.t_s, path.t_s[0] + T * np.arange(1, len(st) + 1))
    assert np.max(_off_polyline(st.p_W, path.p_W)) < 1e-9  # every position was checked
    assert np.all(st.v_W[-1] == 0.0) and np.all(st.a_W[-1] == 0.0)
    speed = np.linalg.norm(st.v_W, axis=1)
    assert np.all(np.diff(speed) <= 1e-12)  # slows down, never speeds up (a0 along the path is 0)
    a_along = np.einsum("ij,ij->i", st.a_W[:-1], st.v_W[:-1] / np.maximum(speed[:-1, None], 1e-12))
    assert np.all(a_along >= -2.0 - 1e-9)
    assert np.all(np.abs(np.diff(a_along[:-1])) <= 4.0 * T + 1e-9)  # the ramp, before the last step
    # from 1.5 m/s: about v^2 / 2a plus the ramp's share, well within the 1.35 m tail
    arc = np.sum(np.linalg.norm(np.diff(np.vstack([path.p_W[:1], st.p_W]), axis=0), axis=1))
    assert 1.5**2 / 4.0 < arc < 1.5**2 / 4.0 + 1.5 * 0.5
    assert np.all(st.yaw_rad == 0.3)


def test_a_path_too_short_to_stop_on_is_stopped_on_harder() -> None:
    long = stop_along(_path(), 2.0, 4.0)
    path = _path(n=16)  # 0.3 s: 0.45 m, less than the 0.9 m a 2 m/s^2 stop takes
    st = stop_along(path, 2.0, 4.0)
    # on the path, then straight on along its last direction
    ext = np.vstack([path.p_W, path.p_W[-1] + 10.0 * (path.p_W[-1] - path.p_W[-2])])
    assert np.max(_off_polyline(st.p_W, ext)) < 1e-9
    assert np.all(st.v_W[-1] == 0.0)
    a = np.linalg.norm(st.a_W, axis=1)
    assert 2.0 < a.max() <= 3.0 * 2.0 + 1e-9
    arc = lambda tr, p0: np.sum(np.linalg.norm(np.diff(np.vstack([p0, tr.p_W]), axis=0), axis=1))
    assert arc(st, path.p_W[:1]) < 0.8 * arc(long, path.p_W[:1])


def test_the_latest_stop_flies_the_path_as_it_is_until_the_stop_just_fits() -> None:
    path = _path()
    now = stop_along(path, 2.0, 4.0)
    late = stop_along(path, 2.0, 4.0, latest=True)
    assert np.max(_off_polyline(late.p_W, path.p_W)) < 1e-9
    assert np.all(late.v_W[-1] == 0.0)
    # the first samples are the path's own, at speed, then the same S-curve
    m = min(len(late), len(path) - 1)
    k = int(np.flatnonzero(np.any(late.v_W[:m] != path.v_W[1 : m + 1], axis=1))[0])
    assert k > 5
    np.testing.assert_allclose(late.p_W[:k], path.p_W[1 : k + 1])
    # it ends further along than the stop at once, and on the path (the stop fits)
    assert late.p_W[-1, 0] > now.p_W[-1, 0] + 0.2
    assert late.p_W[-1, 0] <= path.p_W[-1, 0] + 1e-9


def test_a_stop_from_rest_is_one_sample_at_rest() -> None:
    path = _path(speed=0.0, curve=0.0)
    st = stop_along(path, 2.0, 4.0)
    assert len(st) == 1 and np.all(st.v_W == 0.0)
    np.testing.assert_allclose(st.p_W[0], path.p_W[0])


def test_a_fast_stop_ramps_its_deceleration_within_the_onset_limit() -> None:
    T = CFG.t_s_s
    path = _path(speed=5.0, n=200, curve=0.0)
    shape = {"drag_per_s": 1.0, "onset_jerk_m_s3": 6.0, "budget_m_s2": 6.87}
    st = stop_along(path, 5.0, 4.0, **shape)
    speed = np.linalg.norm(st.v_W, axis=1)
    a_along = st.a_W[:, 0]
    demand = a_along + 1.0 * speed  # along x: a + drag v
    rate = np.abs(np.diff(demand[:-2])) / T  # (the last steps land at rest)
    assert np.all(rate <= 6.0 + 1e-6)
    assert np.max(np.abs(np.diff(a_along[:-1]))) / T > 3.0  # it does ramp
    assert np.all(st.v_W[-1] == 0.0) and st.p_W[-1, 0] <= path.p_W[-1, 0] + 1e-9
    # the plain S-curve ramps at j_max whatever the drag adds
    plain = stop_along(path, 5.0, 4.0)
    plain_demand = plain.a_W[:, 0] + np.linalg.norm(plain.v_W, axis=1)
    assert np.max(np.abs(np.diff(plain_demand[:-2]))) / T > 6.0 + 1.0


def test_a_boosted_stop_decelerates_no_harder_than_the_budget() -> None:
    path = _path(speed=3.0, n=16, curve=0.0)  # 0.45 m: far too short to stop on
    st = stop_along(path, 3.0, 4.0, max_boost=3.0, budget_m_s2=4.0)
    assert np.max(np.abs(st.a_W[:, 0])) <= 4.0 + 1e-9
    assert np.all(st.v_W[-1] == 0.0)
    assert st.p_W[-1, 0] > path.p_W[-1, 0]  # overrun, in the plan: not hidden by a harder stop
    hard = stop_along(path, 3.0, 4.0, max_boost=3.0)
    assert np.max(np.abs(hard.a_W[:, 0])) > 5.0


@pytest.mark.parametrize(
    "kw", [{"drag_per_s": -0.1}, {"onset_jerk_m_s3": 0.0}, {"budget_m_s2": 0.0}, {"budget_m_s2": math.nan}]
)
def test_stop_along_refuses_a_bad_autopilot_shape(kw) -> None:
    with pytest.raises(PlanningError, match="drag_per_s"):
        stop_along(_path(), 2.0, 4.0, **kw)


@pytest.mark.parametrize("kw", [{"a_max_m_s2": 0.0}, {"j_max_m_s3": -1.0}, {"max_boost": 0.5}])
def test_stop_along_refuses_bad_limits(kw) -> None:
    args = {"a_max_m_s2": 2.0, "j_max_m_s3": 4.0} | kw
    with pytest.raises(PlanningError):
        stop_along(_path(), **args)
    with pytest.raises(PlanningError, match="2 samples"):
        stop_along(_path().slice(0, 1), 2.0)


# --------------------------------------------------------------------------- point memory


def test_a_remembered_obstacle_the_current_image_does_not_show_is_a_collision() -> None:
    r = ENGINE.rollout(LawMode.GOAL, 0.0, (0, 0, 1.5), (1.5, 0, 0), (20, 0, 1.5))
    now = _wall_frame(11.0)  # the current image: open space
    assert check_rollout(CHECKER, now, r).state is CollisionState.FREE
    seen = PointMemory().add(_wall_frame(1.2))  # an earlier frame saw a wall at 1.2 m
    v = check_rollout(CHECKER, now, r, seen)
    assert v.state is CollisionState.COLLISION and v.remembered
    # the first sample within min(psi_y, psi_z) of the wall
    r_mem = min(ShieldConfig().psi_y_m, ShieldConfig().psi_z_m)
    first = int(np.flatnonzero(r.p_W[:, 0] >= 1.2 - r_mem)[0])
    assert abs(v.index - first) <= 1
    # the same rollout in a batch, beside one that stays clear of it
    short = ENGINE.rollout(LawMode.GOAL, 0.0, (0, 0, 1.5), (0, 0, 0), (0.3, 0, 1.5))
    both = check_rollouts(CHECKER, now, [short, r], seen)
    assert both[0].state is CollisionState.FREE and both[1].remembered


def test_a_blind_creep_toward_an_obstacle_seen_long_ago_is_a_collision_on_the_seen_map() -> None:
    from app.planning.route import SeenMap

    # from rest, a creep kept inside the near field's depth: blind all the way, so
    # FREE on the image, and the 3 s point memory has forgotten the pillar beside it
    # (0.12 m left of where the creep ends); the flight's seen map still has it
    r = ENGINE.rollout(LawMode.ESCAPE, 0.0, (0.2, 0.0, 1.5), (0, 0, 0), (0.35, 0.15, 1.5))
    frame = _wall_frame(8.0)
    memory = PointMemory()  # empty: nothing seen in its last keep_s
    assert check_rollout(CHECKER, frame, r, memory).state is CollisionState.FREE
    pillar = np.array([[0.40, 0.30, 1.5], [0.45, 0.30, 1.6], [0.50, 0.32, 1.4]])
    seen_map = SeenMap(0.1, 1.5, 0.4).add(pillar)
    v = check_rollout(CHECKER, frame, r, memory, seen_map)
    assert v.blind == len(r) and v.state is CollisionState.COLLISION and v.remembered
    d_end = np.min(np.hypot(*(r.p_W[v.index, :2] - (np.floor(pillar[:, :2] / 0.1) + 0.5) * 0.1).T))
    assert d_end < memory.radius_m
    # the map is not held against samples the image checks: the same pillar 2 m
    # ahead of a fast rollout, where the current image shows open space
    far = SeenMap(0.1, 1.5, 0.4).add(pillar + [2.0, -0.3, 0.0])
    fast = ENGINE.rollout(LawMode.GOAL, 0.0, (0, 0, 1.5), (1.5, 0, 0), (20, 0, 1.5))
    assert check_rollout(CHECKER, _wall_frame(11.0), fast, memory, far).state is CollisionState.FREE
    # nor without a point memory (whose radius it uses), nor beside the band
    assert check_rollout(CHECKER, frame, r, None, seen_map).state is CollisionState.FREE
    high = SeenMap(0.1, 3.0, 0.4).add(pillar + [0.0, 0.0, 1.5])
    assert check_rollout(CHECKER, frame, r, memory, high).state is CollisionState.FREE


def test_the_seen_map_distance_is_horizontal_to_cell_centres_within_the_band() -> None:
    from app.planning.route import SeenMap

    m = SeenMap(0.1, 1.5, 0.4).add(np.array([[1.0, 0.0, 1.5], [1.05, 0.02, 1.6], [3.0, 3.0, 1.5]]))
    q = np.array([[1.2, 0.0, 1.5], [0.7, 0.0, 1.5], [1.0, 0.0, 2.5], [2.9, 2.95, 1.1]])
    d = m.distance_xy(q, 0.25)
    np.testing.assert_allclose(d[[0, 3]], [math.hypot(0.15, 0.05), math.hypot(0.15, 0.1)])
    assert math.isinf(d[1]) and math.isinf(d[2])  # beyond the bound; above the band
    assert np.all(np.isinf(SeenMap(0.1, 1.5, 0.4).distance_xy(q, 0.25)))
    with pytest.raises(PlanningError, match="upper_m"):
        m.distance_xy(q, 0.0)
    with pytest.raises(PlanningError, match="finite"):
        m.distance_xy(np.array([[np.nan, 0.0, 1.5]]), 0.25)


def test_a_rollout_moving_away_from_a_remembered_point_near_its_start_is_free() -> None:
    r = ENGINE.rollout(LawMode.GOAL, 0.0, (0, 0, 1.5), (0, 0, 0), (20, 0, 1.5))
    now = _wall_frame(11.0)
    # a wall 0.1 m behind the start (seen when the vehicle faced it)
    R, p = np.diag([-1.0, -1.0, 1.0]), np.array([1.1, 0.0, 1.5])  # facing -x
    _, o = CAMERA.camera_pose_W(R, p)
    depth = np.full((CAMERA.height_px, CAMERA.width_px), o[0] + 0.1, dtype=np.float32)
    seen = PointMemory().add(DepthFrame(depth, 0.0, R, p, CAMERA))
    assert seen.distance(r.p_W[:1], 1.0)[0] < 0.25
    assert check_rollout(CHECKER, now, r, seen).state is CollisionState.FREE


def test_stop_reach_is_the_length_stop_along_flies() -> None:
    # the limits' unboosted stop: what stop_along flies, measured along the path
    # (a straight path, so that the stop's chords are its arc)
    lim = LimitsConfig(a_max_m_s2=2.0, j_max_m_s3=4.0, drag_per_s=0.0, onset_jerk_m_s3=None)
    path = _path(curve=0.0)
    stop_m, rest_m = stop_reach(path, lim, 0, max_boost=1.0)
    st = stop_along(path, 2.0, 4.0, max_boost=1.0)
    arc = np.sum(np.linalg.norm(np.diff(np.vstack([path.p_W[:1], st.p_W]), axis=0), axis=1))
    assert stop_m == pytest.approx(arc, abs=1e-9)
    assert rest_m == pytest.approx(np.sum(np.linalg.norm(np.diff(path.p_W, axis=0), axis=1)))
    assert stop_fits(path, lim, 0, max_boost=1.0) is (stop_m <= rest_m)
    # from the last sample: nothing left to stop on
    assert stop_reach(path, lim, len(path) - 1) == (math.inf, 0.0)


# --------------------------------------------------------------------------- the fused check


def _composed(checker, frame, rollouts, memory, seen_map):
    """The verdicts built from the public pieces one array operation at a time (the fused pass' definition)."""
    from app.planning.kernels import rollout_verdicts_kernel

    lengths = np.array([len(r) for r in rollouts], dtype=np.int64)
    p_all = np.concatenate([r.p_W for r in rollouts])
    states = checker.check(frame, p_all)
    near = checker.near_field_kind(frame, p_all)
    r_mem = memory.radius_m if memory is not None else 0.0
    d_mem = memory.distance(p_all, r_mem) if memory is not None else np.zeros(0)
    if memory is not None and seen_map is not None and len(seen_map):
        ask = near != 0
        ask[np.cumsum(lengths) - lengths] = True
        idx = np.flatnonzero(ask)
        d_mem[idx] = np.minimum(d_mem[idx], seen_map.distance_xy(p_all[idx], r_mem))
    R_WS = checker.prepare(frame).R_WS
    off = (p_all - frame.p_WB_W) @ R_WS
    off0 = (p_all - np.repeat(np.stack([r.p_W[0] for r in rollouts]), lengths, axis=0)) @ R_WS
    sh = checker.shield
    prm = np.array([0.5 * sh.psi_x_m, 0.5 * sh.psi_y_m, 0.5 * sh.psi_z_m, r_mem])
    return states, rollout_verdicts_kernel(states, near, off, off0, d_mem, lengths, prm)


@pytest.mark.parametrize("seed", range(12))
def test_the_fused_check_gives_the_verdicts_of_its_pieces(seed) -> None:
    from app.bench.planner import _scene, render_boxes
    from app.planning.route import SeenMap

    rng = np.random.default_rng(seed)
    shield = ShieldConfig(cover_radius_m=0.2 if seed % 2 else 0.0)
    checker = CollisionChecker(CAMERA, shield)
    p_W = np.array([0.0, 0.0, 1.5]) + rng.normal(0.0, 0.3, 3)
    yaw = rng.uniform(-0.3, 0.3)
    c, s = math.cos(yaw), math.sin(yaw)
    R_WB = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    depth = render_boxes(CAMERA, p_W, _scene(seed, seed % 3 == 0))
    frame = DepthFrame(depth, 1.0, R_WB, p_W, CAMERA)
    rollouts = []
    for _ in range(int(rng.integers(1, 6))):
        p0 = p_W + [rng.uniform(0.0, 1.5), rng.normal(0.0, 0.15), rng.normal(0.0, 0.1)]
        v0 = [rng.uniform(0.0, 1.5), rng.normal(0.0, 0.5), 0.0]
        ref = p0 + [rng.uniform(-1.0, 10.0), rng.normal(0.0, 2.0), rng.normal(0.0, 0.3)]
        rollouts.append(ENGINE.rollout(list(LawMode)[int(rng.integers(0, 2))], 0.0, p0, v0, ref))
    earlier = DepthFrame(render_boxes(CAMERA, p_W - [0.8, 0.0, 0.0], _scene(seed + 1, True)), 0.5, np.eye(3), p_W - [0.8, 0.0, 0.0], CAMERA)
    memory = PointMemory().add(earlier).add(frame)
    seen_map = SeenMap(0.1, float(p_W[2]), 0.4).add(np.concatenate([memory.points_W, rng.normal(p_W, 1.0, (50, 3))]))
    for mem, smap in ((None, None), (PointMemory(), None), (memory, None), (memory, seen_map), (PointMemory(), seen_map), (None, seen_map)):
        states, verdicts = _composed(checker, frame, rollouts, mem, smap)
        got = check_rollouts(checker, frame, rollouts, mem, smap)
        # each rollout's samples are checked up to its first COLLISION, no further
        for g, want in zip(got, np.split(states, np.cumsum([len(r) for r in rollouts])[:-1])):
            hit = np.flatnonzero(want == CollisionState.COLLISION)
            if hit.size:
                want = want.copy()
                want[hit[0] + 1 :] = -1
            np.testing.assert_array_equal(g.states, want)
        assert [[int(g.state), -1 if g.index is None else g.index, g.blind, int(g.remembered)] for g in got] == verdicts.tolist()


def test_the_fused_check_refuses_points_that_are_not_finite() -> None:
    from app.errors import PerceptionError

    r = ENGINE.rollout(LawMode.GOAL, 0.0, (0, 0, 1.5), (0, 0, 0), (20, 0, 1.5))
    r.p_W[5, 1] = np.nan
    with pytest.raises(PerceptionError, match="NaN or inf"):
        check_rollouts(CHECKER, _wall_frame(5.0), [r])


def test_a_batch_of_rollouts_from_one_start_equals_the_rollouts_one_by_one() -> None:
    refs = [np.array([3.0, y, 1.7]) for y in (-2.0, 0.0, 1.5)]
    batch = ENGINE.rollouts(LawMode.ESCAPE, 2.0, (0.3, 0.1, 1.5), (1.2, 0.0, 0.1), refs, a0_W=(0.5, 0.0, 0.0))
    for r, ref in zip(batch, refs):
        one = ENGINE.rollout(LawMode.ESCAPE, 2.0, (0.3, 0.1, 1.5), (1.2, 0.0, 0.1), ref, a0_W=(0.5, 0.0, 0.0))
        for a, b in ((r.t_s, one.t_s), (r.p_W, one.p_W), (r.v_W, one.v_W), (r.a_W, one.a_W), (r.reference_W, one.reference_W)):
            np.testing.assert_array_equal(a, b)
    assert ENGINE.rollouts(LawMode.GOAL, 0.0, (0, 0, 1.5), (0, 0, 0), []) == []
    with pytest.raises(PlanningError, match="reference_W"):
        ENGINE.rollouts(LawMode.GOAL, 0.0, (0, 0, 1.5), (0, 0, 0), [np.array([np.nan, 0.0, 0.0])])
    with pytest.raises(PlanningError, match="reference_W"):
        ENGINE.rollouts(LawMode.GOAL, 0.0, (0, 0, 1.5), (0, 0, 0), [np.array([3.0, 0.0, 1.5]), np.array([3.0, 0.0])])


# ------------------------------------------------------------------ earlier views

HEADING = ShieldConfig(facing=ShieldFacing.HEADING)


def _open_frame(checker: CollisionChecker, yaw: float, p_W, stamp: float, depth_m: float = 11.0) -> DepthFrame:
    """A level camera at ``p_W`` yawed by ``yaw`` (rad) before a wall ``depth_m`` ahead, at ``stamp``."""
    c, s = math.cos(yaw), math.sin(yaw)
    R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
    depth = np.full((CAMERA.height_px, CAMERA.width_px), depth_m, dtype=np.float32)
    return DepthFrame(depth, stamp, R, np.asarray(p_W, float), checker.camera)


def _sideways():
    # from hover, straight along +y: out of the view of a camera facing +x
    return ENGINE.rollout(LawMode.ESCAPE, 0.0, (0.3, 0, 1.5), (0, 0, 0), (0.3, 4, 1.5))


def test_a_rollout_out_of_view_through_space_an_earlier_view_showed_free_is_free() -> None:
    checker = CollisionChecker(CAMERA, HEADING)
    r = _sideways()
    now = _open_frame(checker, 0.0, (0, 0, 1.5), 1.0)
    alone = check_rollout(checker, now, r)
    assert alone.state is CollisionState.OUT_OF_VIEW and alone.recalled == 0
    # a second earlier the camera faced +y from behind the start, 11 m of open space ahead
    before = checker.view(_open_frame(checker, math.pi / 2, (0.3, -1.5, 1.5), 0.0))
    v = check_rollout(checker, now, r, views=[before])
    assert v.state is CollisionState.FREE and v.index is None
    assert v.recalled == int(np.sum(alone.states[alone.blind :] == CollisionState.OUT_OF_VIEW)) > 0
    assert v.blind == alone.blind and np.all(v.states[v.blind :] == CollisionState.FREE)
    # the frame's own states are what the view did not change
    assert np.array_equal(v.states[: v.blind], alone.states[: alone.blind])


def test_an_earlier_view_that_did_not_show_the_space_free_changes_nothing() -> None:
    checker = CollisionChecker(CAMERA, HEADING)
    r = _sideways()
    now = _open_frame(checker, 0.0, (0, 0, 1.5), 1.0)
    # a wall 0.5 m before the camera that faced +y: every sample beyond it is a COLLISION
    # there, which proves nothing now (the wall may have been passed): still out of view
    walled = checker.view(_open_frame(checker, math.pi / 2, (0.3, -1.5, 1.5), 0.0, depth_m=0.5))
    v = check_rollout(checker, now, r, views=[walled])
    assert v.state is CollisionState.OUT_OF_VIEW and v.recalled == 0
    # a view the frame is not newer than is not used: the same stamp, or a later one
    for stamp in (1.0, 2.0):
        later = checker.view(_open_frame(checker, math.pi / 2, (0.3, -1.5, 1.5), stamp))
        assert check_rollout(checker, now, r, views=[later]).state is CollisionState.OUT_OF_VIEW
    # and a view only serves the checker that prepared it
    other = CollisionChecker(CAMERA, HEADING)
    foreign = other.view(_open_frame(other, math.pi / 2, (0.3, -1.5, 1.5), 0.0))
    with pytest.raises(PerceptionError, match="checker that prepared it"):
        check_rollout(checker, now, r, views=[foreign])
    # ... even for a rollout the frame shows whole
    ahead = ENGINE.rollout(LawMode.GOAL, 0.0, (0, 0, 1.5), (1.5, 0, 0), (20, 0, 1.5))
    with pytest.raises(PerceptionError, match="checker that prepared it"):
        check_rollout(checker, now, ahead, views=[foreign])


def test_the_memory_still_decides_on_a_rollout_an_earlier_view_brought_into_sight() -> None:
    checker = CollisionChecker(CAMERA, HEADING)
    r = _sideways()
    now = _open_frame(checker, 0.0, (0, 0, 1.5), 1.0)
    before = checker.view(_open_frame(checker, math.pi / 2, (0.3, -1.5, 1.5), 0.0))
    # a return remembered on the way, 2 m along it: the first sample within the
    # memory's radius of it is the collision, as for a rollout the frame shows
    seen = PointMemory().add_returns(np.array([[0.3, 2.0, 1.5]]), 1.0)
    assert check_rollout(checker, now, r, seen).state is CollisionState.OUT_OF_VIEW  # left the view first
    v = check_rollout(checker, now, r, seen, views=[before])
    assert v.state is CollisionState.COLLISION and v.remembered
    assert v.index == int(np.flatnonzero(np.linalg.norm(r.p_W - [0.3, 2.0, 1.5], axis=1) < seen.radius_m)[0])
    # in a batch, beside a rollout the frame shows FREE, which the views leave alone
    ahead = ENGINE.rollout(LawMode.GOAL, 0.0, (0, 0, 1.5), (1.5, 0, 0), (20, 0, 1.5))
    both = check_rollouts(checker, now, [ahead, r], seen, views=[before])
    assert both[0].state is CollisionState.FREE and both[0].recalled == 0
    assert both[1].state is CollisionState.COLLISION and both[1].index == v.index


def test_a_check_until_free_ends_at_the_first_free_rollout_with_the_full_checks_verdicts() -> None:
    # toward the wall (COLLISION), up and away from the view (OUT_OF_VIEW), short of
    # it (FREE), and more after: the list ends at the first FREE one, verdict for
    # verdict and state for state what the full check says there
    frame = _wall_frame(2.0)
    refs = [(6.0, 0.0, 1.5), (0.3, 0.0, 9.0), (1.0, 0.0, 1.5), (6.0, 0.5, 1.5), (1.2, 0.2, 1.5)]
    rollouts = [ENGINE.rollout(LawMode.ESCAPE, 0.0, (0.0, 0.0, 1.5), (0.5, 0.0, 0.0), ref) for ref in refs]
    memory = PointMemory(3.0, 0.1, 40, 3.0, 0.3)
    full = check_rollouts(CHECKER, frame, rollouts, memory)
    first = next(i for i, v in enumerate(full) if v.state is CollisionState.FREE)
    assert first == 2 and {v.state for v in full[:first]} == {CollisionState.COLLISION, CollisionState.OUT_OF_VIEW}
    until = check_rollouts(CHECKER, frame, rollouts, memory, until_free=True)
    assert len(until) == first + 1
    for a, b in zip(until, full):
        assert (a.state, a.index, a.blind, a.remembered, a.recalled) == (b.state, b.index, b.blind, b.remembered, b.recalled)
        np.testing.assert_array_equal(a.states, b.states)
    # none FREE: every rollout is checked
    blocked = [rollouts[0], rollouts[3]]
    assert [v.state for v in check_rollouts(CHECKER, frame, blocked, until_free=True)] == [v.state for v in check_rollouts(CHECKER, frame, blocked)]


def test_same_point_is_numpys_allclose_for_finite_points() -> None:
    from app.planning.trajectory import same_point

    rng = np.random.default_rng(3)
    agree = {True: 0, False: 0}
    for _ in range(5000):
        a = rng.uniform(-30.0, 30.0, 3)
        atol = float(rng.choice([1e-9, 1e-6]))
        # off by up to a few times the tolerance, in some coordinates
        b = a + rng.choice([0.0, 1.0], 3) * rng.uniform(-3.0, 3.0, 3) * (atol + 1e-5 * np.abs(a))
        want = bool(np.allclose(a, b, atol=atol))
        assert same_point(a, b, atol) is want
        agree[want] += 1
    assert min(agree.values()) > 500  # both answers were asked for
    assert same_point([1.0, 2.0, 3.0], np.array([1.0, 2.0, 3.0]), 0.0)
    assert not same_point(np.array([1.0, np.nan, 3.0]), np.array([1.0, np.nan, 3.0]), 1.0)
