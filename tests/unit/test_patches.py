"""Receding-horizon rollouts: limits, ZOH consistency, convergence, collision verdicts."""

from __future__ import annotations

import numpy as np
import pytest

from app.config import CameraConfig, LimitsConfig, PlannerConfig, ShieldConfig
from app.perception.camera import CameraModel, DepthFrame
from app.perception.collision import CollisionChecker, CollisionState
from app.planning.lqr import LawMode, design
from app.planning.patches import RolloutEngine, check_rollout, near_field_depth_m

CFG = PlannerConfig()
ENGINE = RolloutEngine(CFG, design(CFG))
CAMERA = CameraModel.from_config(CameraConfig(width_px=320, height_px=180))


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

    level = near_field_depth_m(CAMERA, ShieldConfig(), np.eye(3))
    pitched = near_field_depth_m(CAMERA, ShieldConfig(), rotation_zxy(0.0, np.radians(10), 0.0))
    assert level == pytest.approx(max(0.35 / 1.0, (0.25 + 0.02) / (90 / CAMERA.fy_px)), rel=1e-6)
    assert pitched > level


def test_a_sideways_move_in_the_near_field_is_never_skipped_as_blind() -> None:
    checker = CollisionChecker(CAMERA, ShieldConfig())
    r = ENGINE.rollout(LawMode.ESCAPE, 0.0, (0.0, 0, 1.5), (0, 0, 0), (0.0, 1.0, 1.5))
    v = check_rollout(checker, _wall_frame(8.0), r)
    assert v.state is CollisionState.OUT_OF_VIEW
    assert np.all(np.abs(r.p_W[: v.blind, 1]) <= 0.5 * ShieldConfig().psi_y_m)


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
    # 1.5 m at 0.6 m/s with 0.6 s ramps: 1.5 / 0.6 + 0.6 = 3.1 s
    assert len(tr) == 155
    np.testing.assert_array_equal(tr.yaw_rad, 0.25)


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
    free = RolloutEngine(PlannerConfig(limits=LimitsConfig(j_max_m_s3=None)), design(CFG))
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
