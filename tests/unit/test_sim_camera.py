"""Synthetic depth camera: exact depth, attitude, noise model, invalid pixels, publisher.

Pixel convention (the wire format's): a measured depth in [min_range_m, max_range_m]
(noise may push it slightly past either end); ``NO_RETURN_M`` where nothing lies
within range (sky, surfaces beyond max_range_m); NaN for holes and surfaces nearer
than min_range_m.
"""

from __future__ import annotations

import math
import time

import numpy as np
import pytest
import zmq

from app.config import BoxSpec, CameraConfig, CylinderSpec, GateSpec, RandomFieldSpec, VehicleConfig, WorldConfig
from app.errors import DepthFrameError, UsageError
from app.frames import rot_x, rotation_zxy
from app.perception.camera import CameraModel
from app.perception.wire import NO_RETURN_M, decode_depth, encode_depth
from app.sim.camera import DepthPublisher, DepthRenderer
from app.sim.world import World

CFG = VehicleConfig().camera  # 640x360, 90 deg, mount (0.08, 0, 0.02)
QUIET = CFG.model_copy(update={"noise_k_per_m": 0.0, "hole_fraction": 0.0})


def _small_cfg(**kw) -> CameraConfig:
    base = dict(width_px=81, height_px=45)  # odd sizes: a pixel on the optical axis
    base.update(kw)
    return CameraConfig(**base)


def _renderer(world: World, cfg: CameraConfig = QUIET, seed: int = 0) -> DepthRenderer:
    return DepthRenderer(CameraModel.from_config(cfg), world, cfg, seed)


def _world(*obstacles, ground=True) -> World:
    w = World.from_config(WorldConfig(obstacles=tuple(obstacles)))
    return w if ground else World(boxes=w.boxes, cylinders=w.cylinders, gates=w.gates, ground=False)


def _wall_world(x_face: float) -> World:
    return _world(BoxSpec(center_W_m=(x_face + 0.5, 0.0, 2.0), size_m=(1.0, 100.0, 100.0)), ground=False)


def _measured(d: np.ndarray, cam: CameraModel) -> np.ndarray:
    """Mask of pixels holding an in-range measurement (not NaN, not NO_RETURN_M)."""
    return (d >= cam.min_range_m) & (d <= cam.max_range_m)


def _category(d: np.ndarray) -> np.ndarray:
    """0 = invalid (NaN), 1 = no return (NO_RETURN_M), 2 = measured depth."""
    return np.where(np.isnan(d), 0, np.where(d == np.float32(NO_RETURN_M), 1, 2))


def _oracle(world: World, cam: CameraModel, R_WB, p_WB_W, iters: int = 400) -> np.ndarray:
    """Reference depth by sphere tracing World.distances along every pixel ray (slow, exact).

    Same convention as the renderer: a miss or a hit beyond max_range_m reads
    NO_RETURN_M, a hit nearer than min_range_m NaN.
    """
    R_WC, o = cam.camera_pose_W(R_WB, p_WB_W)
    rays_C = cam.pixel_rays().reshape(-1, 3)
    u_W = rays_C @ R_WC.T
    norm = np.linalg.norm(u_W, axis=1)
    u_W /= norm[:, None]
    t = np.zeros(len(u_W))
    done = np.zeros(len(u_W), dtype=bool)
    active = np.arange(len(u_W))
    t_stop = cam.max_range_m * 1.8  # optical z <= ray length <= 1.8 z inside a 90 x 59 deg view
    for _ in range(iters):
        d = world.distances(o + t[active, None] * u_W[active])
        hit = d < 1e-6
        done[active[hit]] = True
        t[active] += np.maximum(d, 0.0) * ~hit
        active = active[~hit & (t[active] < t_stop)]
        if not len(active):
            break
    depth = np.where(done, t / norm, np.inf)  # ray length -> optical z (rays have z = 1)
    depth[depth > cam.max_range_m] = NO_RETURN_M
    depth[depth < cam.min_range_m] = np.nan
    return depth.reshape(cam.height_px, cam.width_px).astype(np.float32)


# --------------------------------------------------------------------------- exact geometry


def test_level_camera_sees_a_wall_at_its_distance_minus_the_lens_offset():
    wall = BoxSpec(center_W_m=(5.25, 0.0, 2.0), size_m=(0.5, 20.0, 10.0))  # face at x = 5
    d = _renderer(_world(wall, ground=False)).render(np.eye(3), [0.0, 0.0, 2.0], noise=False)
    assert d.shape == (360, 640) and d.dtype == np.float32
    # every pixel sees the face (the wall fills the 90 x 59 deg view); z = 5 - 0.08
    np.testing.assert_allclose(d, 5.0 - 0.08, atol=1e-5)


def test_ground_depth_per_row_matches_height_over_ray_slope_and_sky_rows_read_no_return():
    cfg = _small_cfg(noise_k_per_m=0.0, hole_fraction=0.0, max_range_m=50.0)
    cam = CameraModel.from_config(cfg)
    d = _renderer(_world(), cfg).render(np.eye(3), [0.0, 0.0, 1.48], noise=False)
    h_cam = 1.48 + 0.02
    rows = np.arange(cfg.height_px)
    y = (rows - cam.cy_px) / cam.fy_px  # image y down: rays below the axis have y > 0
    for i in rows:
        if y[i] > 0 and h_cam / y[i] <= 50.0:
            np.testing.assert_allclose(d[i], h_cam / y[i], rtol=1e-5)
        else:
            assert (d[i] == np.float32(NO_RETURN_M)).all()  # sky, the horizon row, beyond 50 m


def test_pitched_down_body_sees_the_ground_on_the_optical_axis_at_h_over_sin():
    cfg = _small_cfg(noise_k_per_m=0.0, hole_fraction=0.0, mount_p_B_m=(0.0, 0.0, 0.0))
    theta = math.radians(30.0)
    # thesis frame: positive pitch about body y (left) tips the nose down
    R_WB = rotation_zxy(0.0, theta, 0.0)
    assert (R_WB @ [1.0, 0, 0])[2] < 0
    d = _renderer(_world(), cfg).render(R_WB, [0.0, 0.0, 2.0], noise=False)
    assert d[22, 40] == pytest.approx(2.0 / math.sin(theta), rel=1e-5)


def test_rolled_body_sees_the_ground_on_the_side_it_rolled_toward():
    cfg = _small_cfg(noise_k_per_m=0.0, hole_fraction=0.0)
    cam = CameraModel.from_config(cfg)
    # rolled +90 deg about x: body y (left) points up, so the ground is to the right
    d = _renderer(_world(), cfg).render(rot_x(math.pi / 2), [0.0, 0.0, 1.5], noise=False)
    assert _measured(d[:, 50:], cam).mean() > 0.9 and (d[:, :35] == np.float32(NO_RETURN_M)).all()


def test_camera_mount_pitch_up_shows_less_ground():
    level = _renderer(_world(), _small_cfg(noise_k_per_m=0.0, hole_fraction=0.0))
    up_cfg = _small_cfg(noise_k_per_m=0.0, hole_fraction=0.0, mount_pitch_deg=15.0)
    up = _renderer(_world(), up_cfg)
    n_level = _measured(level.render(np.eye(3), [0, 0, 1.5], noise=False), level.camera).sum()
    n_up = _measured(up.render(np.eye(3), [0, 0, 1.5], noise=False), up.camera).sum()
    assert 0 < n_up < 0.8 * n_level


def test_cylinder_centre_pixel_sees_its_near_side_and_yaw_moves_it_in_the_image():
    cfg = _small_cfg(noise_k_per_m=0.0, hole_fraction=0.0, mount_p_B_m=(0.0, 0.0, 0.0))
    cyl = CylinderSpec(center_xy_W_m=(6.0, 0.0), radius_m=0.5, height_m=4.0)
    r = _renderer(_world(cyl, ground=False), cfg)
    d = r.render(np.eye(3), [0.0, 0.0, 1.5], noise=False)
    assert d[22, 40] == pytest.approx(5.5, abs=1e-5)
    # yaw the body left by 20 deg: the cylinder moves right in the image
    d_yaw = r.render(rotation_zxy(0.0, 0.0, math.radians(20.0)), [0.0, 0.0, 1.5], noise=False)
    cols = np.flatnonzero(_measured(d_yaw[22], r.camera))
    assert cols.size and cols.min() > 40
    assert (d_yaw[22, : cols.min()] == np.float32(NO_RETURN_M)).all()  # open sky left of it


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_fast_renderer_matches_the_sphere_tracing_oracle(seed):
    rng = np.random.default_rng(seed)
    cfg = _small_cfg(width_px=64, height_px=36, noise_k_per_m=0.0, hole_fraction=0.0)
    cam = CameraModel.from_config(cfg)
    world = World.from_config(
        WorldConfig(
            obstacles=(
                GateSpec(center_W_m=(5.0, 0.5, 1.6), yaw_deg=float(rng.uniform(-30, 30)), inner_size_m=1.2),
                BoxSpec(center_W_m=(3.0, -1.5, 0.5), size_m=(1.0, 1.0, 1.0)),
            ),
            random_fields=(RandomFieldSpec(seed=seed, count=25, kinds=("cylinder", "box"),
                                           region_min_W_m=(2.0, -4.0), region_max_W_m=(11.0, 4.0)),),
        ),
        start_W=(0.0, 0.0, 1.5),
    )
    r = DepthRenderer(cam, world, cfg, seed=0)
    for _ in range(2):
        R_WB = rotation_zxy(*rng.uniform(-0.35, 0.35, size=2), rng.uniform(-0.6, 0.6))
        p = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.5, 0.5), rng.uniform(0.8, 3.5)])
        fast = r.render(R_WB, p, noise=False)
        ref = _oracle(world, cam, R_WB, p)
        # invalid / no return / measured agree (NO_RETURN_M == reference miss or beyond range)
        same_kind = _category(fast) == _category(ref)
        close = np.isclose(fast, ref, atol=2e-3, equal_nan=True)
        # silhouette pixels can differ (a grazing ray, a range cut); nothing else may
        assert same_kind.mean() > 0.998 and close.mean() > 0.998
        both = _measured(fast, cam) & _measured(ref, cam)
        assert both.mean() > 0.3 and (_category(ref) == 1).any()  # both kinds are exercised
        assert np.median(np.abs(fast[both] - ref[both])) < 1e-4


def test_renderer_sees_an_obstacle_beside_and_partly_behind_the_camera():
    # a long wall beside the camera: its AABB straddles the image plane (near-plane clipping)
    wall = BoxSpec(center_W_m=(0.0, -1.0, 1.5), size_m=(10.0, 0.2, 3.0))
    cfg = _small_cfg(noise_k_per_m=0.0, hole_fraction=0.0)
    cam = CameraModel.from_config(cfg)
    world = _world(wall)
    fast = _renderer(world, cfg).render(np.eye(3), [0.0, 0.0, 1.5], noise=False)
    ref = _oracle(world, cam, np.eye(3), [0.0, 0.0, 1.5])
    assert np.isclose(fast, ref, atol=2e-3, equal_nan=True).mean() > 0.998
    assert _measured(fast[:, -1], cam).any()  # the wall is on the right (y < 0) edge


def test_cylinder_top_is_seen_from_above():
    cfg = _small_cfg(noise_k_per_m=0.0, hole_fraction=0.0, mount_p_B_m=(0.0, 0.0, 0.0))
    stump = CylinderSpec(center_xy_W_m=(0.0, 0.0), radius_m=1.0, height_m=1.0)
    # camera 3 m up looking straight down (pitch +90 deg tips the nose down)
    r = _renderer(_world(stump), cfg)
    d = r.render(rotation_zxy(0.0, math.pi / 2 - 1e-9, 0.0), [0, 0, 3.0], noise=False)
    assert d[22, 40] == pytest.approx(2.0, abs=1e-4)


# --------------------------------------------------------------------------- validity


def test_surfaces_nearer_than_min_range_are_invalid_nan():
    cfg = _small_cfg(noise_k_per_m=0.0, hole_fraction=0.0, min_range_m=0.5, max_range_m=12.0)
    near = BoxSpec(center_W_m=(0.5, 0.0, 1.5), size_m=(0.2, 10.0, 10.0))  # face 0.4 - 0.08 ahead
    assert np.isnan(_renderer(_world(near, ground=False), cfg).render(np.eye(3), [0, 0, 1.5], noise=False)).all()


@pytest.mark.parametrize("noise", [False, True])
def test_surfaces_beyond_max_range_read_no_return(noise):
    cfg = _small_cfg(noise_k_per_m=0.05, hole_fraction=0.0, min_range_m=0.5, max_range_m=12.0)
    far = BoxSpec(center_W_m=(13.5, 0.0, 1.5), size_m=(0.2, 50.0, 50.0))  # face at 13.4
    d = _renderer(_world(far, ground=False), cfg).render(np.eye(3), [0, 0, 1.5], noise=noise)
    # exactly the sentinel: noise never moves it (nor turns it into NaN)
    assert (d == np.float32(NO_RETURN_M)).all()


def test_surface_just_inside_max_range_is_measured_and_just_beyond_is_no_return():
    cfg = _small_cfg(noise_k_per_m=0.0, hole_fraction=0.0, max_range_m=12.0, mount_p_B_m=(0.0, 0.0, 0.0))
    r_in = _renderer(_wall_world(11.99), cfg)
    r_out = _renderer(_wall_world(12.01), cfg)
    d_in = r_in.render(np.eye(3), [0.0, 0.0, 2.0], noise=False)
    d_out = r_out.render(np.eye(3), [0.0, 0.0, 2.0], noise=False)
    np.testing.assert_allclose(d_in, 11.99, atol=1e-5)
    assert (d_out == np.float32(NO_RETURN_M)).all()


def test_camera_inside_an_obstacle_or_underground_sees_nothing():
    box = BoxSpec(center_W_m=(0.0, 0.0, 1.5), size_m=(2.0, 2.0, 2.0))
    r = _renderer(_world(box), _small_cfg())
    assert np.isnan(r.render(np.eye(3), [0.0, 0.0, 1.5])).all()
    assert np.isnan(r.render(np.eye(3), [5.0, 0.0, -0.5])).all()


@pytest.mark.parametrize(
    "R_WB,p_WB_W",
    [
        (np.eye(3), [0.0, np.nan, 1.5]),
        (np.full((3, 3), np.inf), [0.0, 0.0, 1.5]),
        (2.0 * np.eye(3), [0.0, 0.0, 1.5]),
        (np.eye(3), [0.0, 1.5]),
    ],
)
def test_render_rejects_a_non_finite_or_non_rotation_pose(R_WB, p_WB_W):
    with pytest.raises(DepthFrameError):
        _renderer(_world(), _small_cfg()).render(R_WB, p_WB_W)


def test_empty_sky_reads_no_return_everywhere_without_noise():
    d = _renderer(_world(ground=False), _small_cfg()).render(np.eye(3), [0, 0, 1.5], noise=False)
    assert d.dtype == np.float32 and (d == np.float32(NO_RETURN_M)).all()


def test_empty_sky_with_noise_reads_no_return_except_stereo_holes():
    cfg = _small_cfg(noise_k_per_m=0.05, hole_fraction=0.05)
    r = _renderer(_world(ground=False), cfg, seed=4)
    for _ in range(3):
        d = r.render(np.eye(3), [0, 0, 1.5])
        holes = np.isnan(d)
        assert (d[~holes] == np.float32(NO_RETURN_M)).all()  # noise never moves the sentinel
        assert holes.mean() == pytest.approx(0.05, abs=0.015)  # holes happen in the sky too


# --------------------------------------------------------------------------- noise


@pytest.mark.parametrize("z_m", [2.0, 5.0, 8.0])
def test_noise_sigma_grows_with_the_square_of_range(z_m):
    cfg = CFG.model_copy(update={"noise_k_per_m": 0.01, "hole_fraction": 0.0, "mount_p_B_m": (0.0, 0.0, 0.0)})
    r = _renderer(_wall_world(z_m), cfg, seed=3)
    err = r.render(np.eye(3), [0.0, 0.0, 2.0]).astype(float) - z_m
    assert abs(err.mean()) < 0.02 * 0.01 * z_m**2
    assert err.std() == pytest.approx(0.01 * z_m**2, rel=0.03)
    assert np.abs(err).max() <= 4.0 * 0.01 * z_m**2 + 1e-4  # truncated at 4 sigma


def test_hole_fraction_of_pixels_is_invalid_and_zero_noise_is_exact():
    cfg = CFG.model_copy(update={"noise_k_per_m": 0.0, "hole_fraction": 0.05, "mount_p_B_m": (0.0, 0.0, 0.0)})
    d = _renderer(_wall_world(4.0), cfg).render(np.eye(3), [0.0, 0.0, 2.0])
    assert np.isnan(d).mean() == pytest.approx(0.05, abs=0.005)
    np.testing.assert_allclose(d[~np.isnan(d)], 4.0, atol=1e-6)


def test_noise_is_reproducible_from_the_seed_and_differs_between_frames_and_seeds():
    world = _wall_world(5.0)
    a, b, c = (_renderer(world, CFG, seed=s) for s in (1, 1, 2))
    fa1, fa2 = a.render(np.eye(3), [0, 0, 2.0]), a.render(np.eye(3), [0, 0, 2.0])
    fb1 = b.render(np.eye(3), [0, 0, 2.0])
    fc1 = c.render(np.eye(3), [0, 0, 2.0])
    np.testing.assert_array_equal(fa1, fb1)
    assert not np.array_equal(fa1, fa2, equal_nan=True)
    assert not np.array_equal(fa1, fc1, equal_nan=True)


def test_noise_never_makes_a_depth_negative_or_infinite_nor_touches_no_return_pixels():
    k = 0.2
    cfg = CFG.model_copy(update={"noise_k_per_m": k, "hole_fraction": 0.0})
    r = _renderer(_world(), cfg, seed=2)
    exact = r.render(np.eye(3), [0, 0, 1.5], noise=False)
    d = r.render(np.eye(3), [0, 0, 1.5])
    sky = exact == np.float32(NO_RETURN_M)
    assert sky.any() and _measured(exact, r.camera).any()
    assert (d[sky] == np.float32(NO_RETURN_M)).all()  # no hole table here: no NaN in the sky
    # measured pixels: within 4 sigma of the truth, or NaN when noise took them below min range
    m = ~sky
    nan = np.isnan(d[m])
    assert not np.isinf(d).any() and not np.isnan(exact).any()
    z, z_noisy = exact[m][~nan].astype(float), d[m][~nan].astype(float)
    assert (z_noisy >= CFG.min_range_m).all()
    assert (np.abs(z_noisy - z) <= 4.0 * k * z**2 * (1 + 1e-5) + 1e-5).all()
    # only noise below min range makes a measured pixel NaN (the truth can be near it)
    assert (exact[m][nan] - 4.0 * k * exact[m][nan].astype(float) ** 2 < CFG.min_range_m).all()


# --------------------------------------------------------------------------- frames and publishing


def test_frame_carries_pose_stamp_seq_and_survives_the_wire():
    cfg = _small_cfg()
    r = _renderer(_world(BoxSpec(center_W_m=(4.0, 0.0, 1.0), size_m=(1.0, 1.0, 2.0))), cfg, seed=5)
    R_WB = rotation_zxy(0.05, -0.1, 0.3)
    f = r.frame(R_WB, [0.0, 0.5, 1.5], stamp_s=3.25, seq=9)
    assert f.stamp_s == 3.25 and f.seq == 9 and f.camera is r.camera
    np.testing.assert_array_equal(f.R_WB, R_WB)
    g = decode_depth(encode_depth(f))
    np.testing.assert_array_equal(np.isnan(g.depth_m), np.isnan(f.depth_m))
    np.testing.assert_array_equal(g.depth_m[~np.isnan(g.depth_m)], f.depth_m[~np.isnan(f.depth_m)])
    assert (g.depth_m == np.float32(NO_RETURN_M)).any()  # the sky crosses the wire as NO_RETURN_M


def test_publisher_delivers_frames_to_a_subscriber():
    ctx = zmq.Context.instance()
    cfg = _small_cfg()
    r = _renderer(_world(), cfg)
    with DepthPublisher("inproc://depth-test", encoding="16UC1", context=ctx) as pub:
        sub = ctx.socket(zmq.SUB)
        sub.setsockopt(zmq.SUBSCRIBE, b"")
        sub.setsockopt(zmq.RCVTIMEO, 2000)
        sub.connect("inproc://depth-test")
        try:
            time.sleep(0.05)  # PUB/SUB slow joiner
            f = r.frame(np.eye(3), [0, 0, 1.5], stamp_s=1.0, seq=1)
            assert pub.publish(f)
            g = decode_depth(sub.recv_multipart())
        finally:
            sub.close(linger=0)
    assert g.seq == 1 and g.camera.width_px == 81
    np.testing.assert_array_equal(np.isnan(g.depth_m), np.isnan(f.depth_m))  # all depths >= min range
    assert np.nanmax(np.abs(g.depth_m - f.depth_m)) <= 0.0005 + 1e-5
    sky = f.depth_m == np.float32(NO_RETURN_M)
    assert sky.any() and (g.depth_m[sky] == np.float32(NO_RETURN_M)).all()  # 65535 mm


def test_publisher_never_blocks_on_a_subscriber_that_does_not_read():
    cfg = CameraConfig()
    f = _renderer(_world(), cfg).frame(np.eye(3), [0, 0, 1.5], stamp_s=0.0)
    with DepthPublisher("tcp://127.0.0.1:*") as pub:
        endpoint = pub.endpoint
        sub = zmq.Context.instance().socket(zmq.SUB)
        sub.setsockopt(zmq.SUBSCRIBE, b"")
        sub.setsockopt(zmq.RCVHWM, 1)
        sub.connect(endpoint)
        try:
            t0 = time.perf_counter()
            for _ in range(300):  # 300 x 0.9 MB, never read
                pub.publish(f)
            assert time.perf_counter() - t0 < 5.0
        finally:
            sub.close(linger=0)
    assert pub.sent + pub.dropped == 300


def test_publisher_rejects_bad_urls_encodings_and_busy_ports():
    with pytest.raises(UsageError, match="URL"):
        DepthPublisher("127.0.0.1:5600")
    with pytest.raises(UsageError, match="encoding"):
        DepthPublisher("tcp://127.0.0.1:*", encoding="8UC1")  # type: ignore[arg-type]
    with DepthPublisher("tcp://127.0.0.1:*") as pub:
        with pytest.raises(UsageError, match="cannot bind"):
            DepthPublisher(pub.endpoint)


def test_camera_above_a_cylinder_looking_up_is_not_blinded_by_it():
    # the camera is inside the cylinder's infinite extension, above its top: the side's
    # near root lies behind the camera and must never reach the image
    cfg = _small_cfg(noise_k_per_m=0.0, hole_fraction=0.0, mount_p_B_m=(0.0, 0.0, 0.0))
    cyl = CylinderSpec(center_xy_W_m=(0.0, 0.0), radius_m=2.0, height_m=1.0)
    wall = BoxSpec(center_W_m=(6.5, 0.0, 5.0), size_m=(1.0, 40.0, 40.0))  # face at x = 6
    world = _world(cyl, wall)
    R_up = rotation_zxy(0.0, -math.radians(20.0), 0.0)  # nose 20 deg up
    p = [-0.5, 0.0, 1.5]
    d = _renderer(world, cfg).render(R_up, p, noise=False)
    ref = _oracle(world, CameraModel.from_config(cfg), R_up, p)
    assert np.isclose(d, ref, atol=2e-3, equal_nan=True).mean() > 0.998
    assert d[22, 40] == pytest.approx(6.5 / math.cos(math.radians(20.0)), abs=1e-4)  # axis to the wall
