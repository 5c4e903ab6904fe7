"""P(q) from a depth image: hand-made scenes, depth policy, batch API.

Every hand case runs both the fast checker and the dense reference, so the reference
(the oracle of tests/property/test_collision_oracle.py) is checked on its own here.
"""

from __future__ import annotations

import numpy as np
import pytest
from depth_scenes import Box, Wall, make_frame, render_depth

from app.config import ShieldConfig, ShieldFacing
from app.errors import DepthFrameError, PerceptionError
from app.frames import rotation_zxy
from app.perception import CollisionChecker, CollisionState, effective_depth, first_collision
from app.perception.camera import CameraModel
from app.perception.collision import shield_extents, shield_rotation_WS
from app.perception.reference import reference_check, reference_check_point

FREE, COLL, OOV = CollisionState.FREE, CollisionState.COLLISION, CollisionState.OUT_OF_VIEW
P0 = np.array([0.0, 0.0, 1.5])


def both(frame, q_W, shield: ShieldConfig) -> CollisionState:
    fast = CollisionChecker(frame.camera, shield).check_point(frame, q_W)
    ref = reference_check_point(frame, np.asarray(q_W, float), shield)
    assert fast == ref, f"fast {fast!r} != reference {ref!r}"
    return fast


@pytest.mark.parametrize(
    ("q_x", "expected"),
    [
        (2.0, FREE),  # shield plane at 2.25 m, wall at 3 m
        (2.74, FREE),  # 1 cm in front of the wall
        (2.76, COLL),  # 1 cm behind it
        (4.0, COLL),
    ],
)
def test_level_wall_blocks_shields_at_or_behind_it(small_camera, shield, q_x, expected) -> None:
    frame = make_frame(small_camera, render_depth(small_camera, np.eye(3), P0, [Wall(3.0)]))
    assert both(frame, [q_x, 0.0, 1.5], shield) == expected


@pytest.mark.parametrize(("gap_m", "expected"), [(0.01, FREE), (-0.01, COLL)])
def test_tilted_vehicle_is_judged_by_the_exact_shield_depth_per_pixel(small_camera, shield, tilted_pose, gap_m, expected) -> None:
    # wall gap_m beyond the shield plane: the shield's optical depth varies by ~10 cm
    # across it at this tilt, so a corner-depth bound would call the FREE case blocked
    R, p = tilted_pose
    q = np.array([2.0, 0.3, 1.4])
    frame = make_frame(small_camera, render_depth(small_camera, R, p, [Wall(q[0] + shield.psi_x_m + gap_m)]), R, p)
    assert both(frame, q, shield) == expected


@pytest.mark.parametrize(
    ("q_W", "why"),
    [
        ((-2.0, 0.0, 1.5), "behind the camera"),
        ((0.0, 0.0, 1.5), "too near: the shield overflows the image"),
        ((3.0, 4.0, 1.5), "far to the left"),
        ((3.0, 0.0, 5.0), "far above"),
        ((13.0, 0.0, 1.5), "beyond the trusted range"),
    ],
)
def test_shields_leaving_the_view_volume_are_out_of_view(small_camera, shield, q_W, why) -> None:
    frame = make_frame(small_camera, render_depth(small_camera, np.eye(3), P0, [Wall(20.0)]))
    assert both(frame, q_W, shield) == OOV, why


def test_shield_nearer_than_min_range_is_out_of_view(small_camera) -> None:
    tiny = ShieldConfig(psi_x_m=0.1, psi_y_m=0.01, psi_z_m=0.01, cover_radius_m=0.0)
    frame = make_frame(small_camera, render_depth(small_camera, np.eye(3), P0, [Wall(20.0)]))
    # camera at x = 0.08: shield plane at 0.15 -> 0.07 m ahead of the lens, < 0.1 m
    assert both(frame, [0.05, 0.0, 1.52], tiny) == OOV
    assert both(frame, [0.20, 0.0, 1.52], tiny) == FREE


def test_a_pole_inside_the_shield_collides_and_one_beside_it_does_not(small_camera, shield) -> None:
    q = np.array([3.0, 0.0, 1.5])  # shield y in [-0.35, 0.35] at x = 3.25
    inside = Box((3.0, 0.30, 1.5), (0.05, 0.05, 3.0))
    beside = Box((3.0, 0.45, 1.5), (0.05, 0.05, 3.0))
    for pole, expected in ((inside, COLL), (beside, FREE)):
        frame = make_frame(small_camera, render_depth(small_camera, np.eye(3), P0, [pole, Wall(8.0)]))
        assert both(frame, q, shield) == expected


def test_an_obstacle_beyond_the_shield_plane_does_not_collide(small_camera, shield) -> None:
    box = Box((3.6, 0.0, 1.5), (0.2, 0.3, 0.3))  # front face at 3.5 m
    frame = make_frame(small_camera, render_depth(small_camera, np.eye(3), P0, [box]))
    assert both(frame, [3.0, 0.0, 1.5], shield) == FREE  # plane at 3.25
    assert both(frame, [3.3, 0.0, 1.5], shield) == COLL  # plane at 3.55


# ----------------------------------------------------------------- depth policy


def test_scattered_holes_in_a_wall_never_make_it_look_free(small_camera, shield) -> None:
    depth = render_depth(small_camera, np.eye(3), P0, [Wall(3.0)])
    rng = np.random.default_rng(0)
    depth[rng.random(depth.shape) < 0.3] = np.nan
    depth[rng.random(depth.shape) < 0.1] = 0.0
    frame = make_frame(small_camera, depth)
    assert both(frame, [3.5, 0.0, 1.5], shield) == COLL
    assert both(frame, [2.0, 0.0, 1.5], shield) == FREE  # holes took the wall's depth


def test_a_hole_larger_than_the_fill_radius_counts_as_an_obstacle(small_camera, shield) -> None:
    depth = render_depth(small_camera, np.eye(3), P0, [Wall(6.0)])
    depth[40:50, 75:85] = np.nan  # 10 x 10 px, fill radius 2 px
    frame = make_frame(small_camera, depth)
    assert both(frame, [2.0, 0.0, 1.5], shield) == COLL
    d = effective_depth(frame.depth_m, small_camera, shield.hole_fill_px)
    assert d[45, 80] == 0.0 and d[40, 75] == pytest.approx(depth[39, 74])


def test_holes_in_open_space_do_not_block(small_camera, shield) -> None:
    depth = np.full((small_camera.height_px, small_camera.width_px), np.inf, np.float32)
    depth[::7, ::5] = np.nan
    frame = make_frame(small_camera, depth)
    assert both(frame, [3.0, 0.0, 1.5], shield) == FREE


def test_too_near_returns_are_obstacles_at_the_lens(small_camera, shield) -> None:
    depth = np.full((small_camera.height_px, small_camera.width_px), 20.0, np.float32)
    depth[44:46, 79:81] = 0.05  # closer than min_range 0.1 m
    frame = make_frame(small_camera, depth)
    assert both(frame, [3.0, 0.0, 1.52], shield) == COLL
    assert effective_depth(frame.depth_m, small_camera, 2)[44, 79] == 0.0


def test_returns_beyond_the_range_are_free_up_to_it_and_shields_beyond_it_out_of_view(small_camera, shield) -> None:
    depth = np.full((small_camera.height_px, small_camera.width_px), 15.0, np.float32)  # > 12 m
    frame = make_frame(small_camera, depth)
    assert both(frame, [10.0, 0.0, 1.5], shield) == FREE
    assert both(frame, [12.5, 0.0, 1.5], shield) == OOV
    assert np.isinf(effective_depth(depth, small_camera, 2)).all()


def _policy_by_masks(d: np.ndarray, camera, hole_fill_px: int) -> np.ndarray:
    """The depth policy in array operations, as the module states it."""
    import cv2

    with np.errstate(invalid="ignore"):
        hole, too_near, beyond = ~(d > 0.0), d < camera.min_range_m, d > camera.max_range_m
    out = d.copy()
    out[too_near] = 0.0
    out[beyond] = np.inf
    if not hole.any():
        return out
    if hole_fill_px == 0:
        out[hole] = 0.0
        return out
    far = np.float32(np.finfo(np.float32).max)
    work = out.copy()
    work[hole] = np.inf
    work[beyond] = far
    k = 2 * hole_fill_px + 1
    filled = cv2.erode(work, np.ones((k, k), np.uint8), borderType=cv2.BORDER_CONSTANT, borderValue=float("inf"))
    fill = filled[hole]
    fill[np.isinf(fill)] = 0.0
    fill[fill == far] = np.inf
    out[hole] = fill
    return out


@pytest.mark.parametrize("hole_fill_px", [0, 1, 2, 5, 16])
def test_the_depth_policy_is_the_one_of_the_masks_pixel_for_pixel(small_camera, hole_fill_px) -> None:
    rng = np.random.default_rng(hole_fill_px)
    h, w = small_camera.height_px, small_camera.width_px
    lo, hi = np.float32(small_camera.min_range_m), np.float32(small_camera.max_range_m)
    # the ranges' edges and their float32 neighbours, holes of every kind, runs of holes
    edges = [lo, np.nextafter(lo, 0, dtype=np.float32), np.nextafter(lo, 1, dtype=np.float32), hi,
             np.nextafter(hi, 0, dtype=np.float32), np.nextafter(hi, np.inf, dtype=np.float32)]
    values = np.array([np.nan, 0.0, -1.0, -np.inf, np.inf, 0.05, 3.0, 30.0, *edges], np.float32)
    d = rng.uniform(0.0, 14.0, (h, w)).astype(np.float32)
    pick = rng.random((h, w)) < 0.4
    d[pick] = rng.choice(values, int(pick.sum()))
    d[10:20, 30:45] = np.nan
    # holes on the image's edges and corners, one among rays beyond range only
    d[0, :7] = np.nan
    d[-3:, -3:] = 0.0
    d[:, 0] = np.where(rng.random(h) < 0.5, np.nan, d[:, 0])
    d[30:35, 60:65] = np.inf
    d[32, 62] = np.nan
    got = effective_depth(d, small_camera, hole_fill_px)
    want = _policy_by_masks(d, small_camera, hole_fill_px)
    assert got.dtype == np.float32 and got.shape == d.shape
    np.testing.assert_array_equal(got, want)
    assert not np.isnan(got).any()


def test_hole_fill_zero_treats_every_hole_as_an_obstacle(small_camera) -> None:
    depth = np.full((small_camera.height_px, small_camera.width_px), np.inf, np.float32)
    depth[45, 80] = np.nan
    frame = make_frame(small_camera, depth)
    strict = ShieldConfig(hole_fill_px=0)
    assert both(frame, [3.0, 0.0, 1.52], strict) == COLL
    assert both(frame, [3.0, 0.0, 1.52], ShieldConfig()) == FREE


# ----------------------------------------------------------------- batch API


def test_batch_check_returns_one_int8_state_per_point_and_the_first_collision(small_camera, shield) -> None:
    frame = make_frame(small_camera, render_depth(small_camera, np.eye(3), P0, [Wall(3.0)]))
    patch = np.stack([np.linspace(-1.0, 4.0, 21) + 0.01, np.zeros(21), np.full(21, 1.5)], axis=1)
    states = CollisionChecker(small_camera, shield).check(frame, patch)
    assert states.dtype == np.int8 and states.shape == (21,)
    np.testing.assert_array_equal(states, reference_check(frame, patch, shield))
    k = first_collision(states)
    assert k is not None and patch[k, 0] + shield.psi_x_m >= 3.0 > patch[k - 1, 0] + shield.psi_x_m
    assert first_collision(np.array([FREE, OOV], np.int8)) is None
    assert CollisionChecker(small_camera, shield).check(frame, np.zeros((0, 3))).shape == (0,)


def test_check_rejects_bad_query_arrays(small_camera, shield) -> None:
    frame = make_frame(small_camera, render_depth(small_camera, np.eye(3), P0, [Wall(3.0)]))
    checker = CollisionChecker(small_camera, shield)
    with pytest.raises(PerceptionError, match=r"\(N, 3\)"):
        checker.check(frame, np.zeros((4, 2)))
    with pytest.raises(PerceptionError, match="NaN"):
        checker.check(frame, np.array([[1.0, np.nan, 1.0]]))
    with pytest.raises(PerceptionError):
        checker.check_point(frame, np.zeros(4))
    with pytest.raises(PerceptionError):
        first_collision(np.zeros((2, 2)))


def test_prepared_frame_is_cached_per_frame_object(small_camera, shield) -> None:
    depth = render_depth(small_camera, np.eye(3), P0, [Wall(3.0)])
    f1, f2 = make_frame(small_camera, depth), make_frame(small_camera, depth)
    checker = CollisionChecker(small_camera, shield)
    p1 = checker.prepare(f1)
    assert checker.prepare(f1) is p1
    assert checker.prepare(f2) is not p1


def test_frame_from_another_camera_is_rejected(small_camera, camera, shield) -> None:
    frame = make_frame(camera, np.ones((360, 640), np.float32))
    with pytest.raises(DepthFrameError, match="different camera"):
        CollisionChecker(small_camera, shield).check(frame, np.zeros((1, 3)))


@pytest.mark.parametrize("yaw_deg", [60.0, 85.0, 150.0, -170.0])
def test_yawed_vehicle_agrees_with_the_reference_including_views_across_and_against_x(small_camera, yaw_deg) -> None:
    # beyond 90 deg the camera looks against world x (the reach image flips sign); near
    # 90 deg some shields are seen from their far side (decided pixel by pixel). The
    # thesis's square: a widened world-x shield seen from behind shows no body whole
    shield = ShieldConfig(cover_radius_m=0.0)
    R = rotation_zxy(0.0, 0.0, np.radians(yaw_deg))
    heading = R[:, 0]
    objs = [Box(tuple(P0 + 3.0 * heading + [0.0, 0.0, 0.2]), (0.6, 0.6, 0.8)), Box(tuple(P0 + 5.0 * heading), (3.0, 3.0, 3.0))]
    frame = make_frame(small_camera, render_depth(small_camera, R, P0, objs), R, P0)
    side = np.array([-heading[1], heading[0], 0.0])
    q = np.array([P0 + a * heading + b * side + [0.0, 0.0, c] for a in (1.5, 2.5, 3.5) for b in (-0.8, 0.0, 0.8) for c in (-0.3, 0.3)])
    fast = CollisionChecker(small_camera, shield).check(frame, q)
    np.testing.assert_array_equal(fast, reference_check(frame, q, shield))
    if yaw_deg != 85.0:  # at 85 deg the world y-z shields are seen nearly edge-on
        assert COLL in fast.tolist()


def test_large_roll_and_pitch_keep_the_check_exact(camera, shield) -> None:
    R = rotation_zxy(np.radians(35.0), np.radians(-20.0), np.radians(25.0))
    objs = [Box((3.0, 0.5, 1.8), (0.4, 0.3, 0.6)), Box((4.5, -0.8, 1.0), (0.5, 0.5, 2.0)), Wall(7.0)]
    frame = make_frame(camera, render_depth(camera, R, P0, objs), R, P0)
    g = np.stack(np.meshgrid(np.linspace(1.0, 7.0, 7), np.linspace(-1.5, 1.5, 5), np.linspace(1.0, 2.2, 3)), -1)
    q = g.reshape(-1, 3)
    fast = CollisionChecker(camera, shield).check(frame, q)
    np.testing.assert_array_equal(fast, reference_check(frame, q, shield))
    assert {FREE, COLL} <= set(fast.tolist())


# ---------------------------------------------------------------- shield facing the heading

YAW_90 = rotation_zxy(0.0, 0.0, np.pi / 2)  # camera looking along world +y


@pytest.mark.parametrize(("wall_y", "expected"), [(3.0, FREE), (2.3, FREE), (2.2, COLL), (1.0, COLL)])
def test_a_heading_shield_faces_a_yawed_camera_and_is_blocked_by_a_wall_before_it(small_camera, wall_y, expected) -> None:
    shield = ShieldConfig(facing=ShieldFacing.HEADING)
    q = P0 + np.array([0.0, 2.0, 0.0])  # shield plane y = 2.25, |x| <= 0.35, |z - 1.5| <= 0.25
    wall = Box((0.0, wall_y + 0.05, 1.5), (12.0, 0.1, 6.0))
    frame = make_frame(small_camera, render_depth(small_camera, YAW_90, P0, [wall]), R_WB=YAW_90)
    assert both(frame, q, shield) == expected


def test_the_heading_shield_is_the_thesis_shield_at_zero_yaw(small_camera) -> None:
    rng = np.random.default_rng(3)
    objs = [Box((rng.uniform(1.5, 6), rng.uniform(-1.5, 1.5), 1.5), (0.4, 0.4, 3.0)) for _ in range(6)] + [Wall(7.0)]
    frame = make_frame(small_camera, render_depth(small_camera, np.eye(3), P0, objs))
    q = P0 + np.column_stack([rng.uniform(0.5, 7.5, 200), rng.uniform(-2, 2, 200), rng.uniform(-0.5, 0.5, 200)])
    world_x = CollisionChecker(small_camera, ShieldConfig()).check(frame, q)
    heading = CollisionChecker(small_camera, ShieldConfig(facing=ShieldFacing.HEADING)).check(frame, q)
    np.testing.assert_array_equal(world_x, heading)
    assert set(np.unique(world_x)) == {FREE, COLL, OOV}


@pytest.mark.parametrize("yaw", [0.0, 0.7, -2.0, np.pi / 2])
def test_shield_rotation_is_identity_for_world_x_and_the_capture_yaw_for_heading(yaw) -> None:
    R_WB = rotation_zxy(0.2, -0.1, yaw)
    np.testing.assert_array_equal(shield_rotation_WS(ShieldConfig(), R_WB), np.eye(3))
    R_WS = shield_rotation_WS(ShieldConfig(facing=ShieldFacing.HEADING), R_WB)
    np.testing.assert_allclose(R_WS, rotation_zxy(0.0, 0.0, yaw), atol=1e-12)


# ------------------------------------------------------------------ the widened shield


def test_an_obstacle_beside_an_oblique_point_passes_the_square_but_not_the_widened_shield(camera) -> None:
    # a point seen 41.5 deg off the optical axis, 1.35 m deep: the square's view passes
    # on the inner side of the body, and a box corner 0.10 m from the point (inside the
    # 0.17 m body) lies just outside that view, yet inside the image
    frame0 = make_frame(camera, render_depth(camera, np.eye(3), P0, []))
    c = camera.camera_pose_W(frame0.R_WB, frame0.p_WB_W)[1]
    q = c + [1.35, 1.196, 0.0]
    lo, hi = c + [1.20, 1.29, -0.3], c + [1.32, 1.45, 0.3]
    frame = make_frame(camera, render_depth(camera, np.eye(3), P0, [Box(tuple((lo + hi) / 2), tuple(hi - lo))]))
    nearest = np.clip(q, lo, hi)
    assert np.linalg.norm(q - nearest) < 0.17
    assert both(frame, q, ShieldConfig(cover_radius_m=0.0)) == FREE
    assert both(frame, q, ShieldConfig()) != FREE
    # the same point with the box moved 0.2 m further out is FREE for both
    far = [Box(tuple((lo + hi) / 2 + [0.0, 0.2, 0.0]), tuple(hi - lo))]
    frame_far = make_frame(camera, render_depth(camera, np.eye(3), P0, far))
    assert both(frame_far, q + [0.3, 0.0, 0.0], ShieldConfig(cover_radius_m=0.0)) == FREE


def test_straight_ahead_the_widened_shield_is_the_square(camera) -> None:
    # the body sphere alone (0.17 m): beyond about 0.6 m on the axis the square shows it whole
    body = ShieldConfig(cover_radius_m=0.17)
    frame = make_frame(camera, render_depth(camera, np.eye(3), P0, [Wall(6.0)]))
    c = camera.camera_pose_W(frame.R_WB, frame.p_WB_W)[1]
    near = [[0.65, 0.0, 0.0]]  # just beyond the near field's 0.6 m on the axis
    q = c + np.array(near + [[d, y, z] for d in (1.5, 3.0, 5.0) for y in (-0.3, 0.0, 0.3) for z in (-0.2, 0.2)])
    e = shield_extents(q, body, np.eye(3), c)
    np.testing.assert_array_equal(e, np.tile([-0.35, 0.35, -0.25, 0.25], (len(q), 1)))
    np.testing.assert_array_equal(
        CollisionChecker(camera, body).check(frame, q), CollisionChecker(camera, ShieldConfig(cover_radius_m=0.0)).check(frame, q)
    )


def test_the_default_sphere_widens_the_square_vertically_out_to_about_two_metres(camera) -> None:
    # the default covers the body and 5 cm beside it (0.22 m): on the axis the square's
    # half height (0.25 m, its plane 0.25 m beyond the point) shows that sphere whole
    # from 1.94 m ahead of the lens on; its half width (0.35 m) from 0.55 m
    c = np.array([0.0, 0.0, 1.5])
    for d, tall, wide in ((1.0, True, False), (1.9, True, False), (2.0, False, False), (0.5, True, True), (5.0, False, False)):
        y_lo, y_hi, z_lo, z_hi = shield_extents(c + np.array([[d, 0.0, 0.0]]), ShieldConfig(), np.eye(3), c)[0]
        assert bool(z_hi > 0.25 and z_lo < -0.25) is tall, d
        assert bool(y_hi > 0.35 and y_lo < -0.35) is wide, d


def test_widened_extents_are_tangent_to_the_body_and_contain_the_square() -> None:
    rng = np.random.default_rng(7)
    shield = ShieldConfig(psi_x_m=0.3, psi_y_m=0.2, psi_z_m=0.25, cover_radius_m=0.25)
    R_WS = rotation_zxy(0.0, 0.0, 0.7)
    c = np.array([1.0, -2.0, 1.5])
    rel_S = np.column_stack([rng.uniform(-1.0, 6.0, 4000), rng.uniform(-6.0, 6.0, 4000), rng.uniform(-6.0, 6.0, 4000)])
    q = c + rel_S @ R_WS.T
    e = shield_extents(q, shield, R_WS, c)
    ok = ~np.isnan(e).any(axis=1)
    assert 500 < ok.sum() < 3900  # both cases occur
    for (h, ly, lz), (y_lo, y_hi, z_lo, z_hi), good in zip(rel_S, e, ok):
        d_y, d_z = np.hypot(h, ly), np.hypot(h, lz)
        if not good:
            # no finite shield shows the sphere: it reaches the camera's plane or a
            # tangent from the camera to it turns past 90 deg
            assert h <= 0 or min(d_y, d_z) <= 0.25 or min(np.arcsin(0.25 / d_y) + abs(np.arctan2(ly, h)), np.pi) >= np.pi / 2 - 1e-9 or np.arcsin(0.25 / d_z) + abs(np.arctan2(lz, h)) >= np.pi / 2 - 1e-9
            continue
        assert y_lo <= -0.2 and y_hi >= 0.2 and z_lo <= -0.25 and z_hi >= 0.25
        hs = h + 0.3
        for l, edge, psi in ((ly, y_hi, 0.2), (ly, y_lo, 0.2), (lz, z_hi, 0.25), (lz, z_lo, 0.25)):
            # distance from the circle's centre to the face through the camera and the edge
            a = edge + l
            dist = abs(h * a - l * hs) / np.hypot(hs, a)
            if abs(edge) > psi + 1e-12:
                assert dist == pytest.approx(0.25, abs=1e-9)  # widened: tangent
            else:
                assert dist >= 0.25 - 1e-9  # the square already clears the circle
            assert np.sign(h * a - l * hs) == np.sign(edge)  # the circle on the inner side
