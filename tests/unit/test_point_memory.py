"""The point memory: where remembered returns lie, what is kept, forgotten and refused."""

from __future__ import annotations

import numpy as np
import pytest

from app.config import CameraConfig
from app.errors import PerceptionError
from app.perception.camera import CameraModel, DepthFrame
from app.perception.memory import PointMemory

CAMERA = CameraModel.from_config(CameraConfig(width_px=320, height_px=180))


def _wall(x_wall: float, p_W=(0.0, 0.0, 1.5), stamp_s: float = 0.0) -> DepthFrame:
    """Level camera at p_W facing the wall x = x_wall (optical depth = distance along x)."""
    p = np.asarray(p_W, float)
    _, o = CAMERA.camera_pose_W(np.eye(3), p)
    depth = np.full((CAMERA.height_px, CAMERA.width_px), x_wall - o[0], dtype=np.float32)
    return DepthFrame(depth, stamp_s, np.eye(3), p, CAMERA)


def test_a_wall_is_remembered_on_the_wall_one_point_per_voxel() -> None:
    mem = PointMemory().add(_wall(2.0))
    pts = mem.points_W
    assert len(mem) > 100
    np.testing.assert_allclose(pts[:, 0], 2.0, atol=1e-6)
    # one point per 0.1 m cube
    keys = np.floor(pts / mem.voxel_m).astype(int)
    assert len(np.unique(keys, axis=0)) == len(mem)
    # the points span the field of view at 2 m (about 2 m either side, for 90 deg)
    half_w = 2.0 * (CAMERA.width_px / 2) / CAMERA.fx_px
    assert pts[:, 1].min() < -0.9 * half_w and pts[:, 1].max() > 0.9 * half_w


def test_distance_is_to_the_nearest_point_and_inf_beyond_the_bound() -> None:
    mem = PointMemory().add(_wall(2.0))
    d = mem.distance(np.array([[1.8, 0.0, 1.5], [1.0, 0.0, 1.5]]), 0.25)
    assert d[0] == pytest.approx(0.2, abs=0.06)  # the lattice of points is 0.05-0.1 m apart
    assert d[1] == np.inf


def test_returns_beyond_the_range_are_not_kept_and_stale_ones_are_forgotten() -> None:
    assert len(PointMemory(max_range_m=3.0).add(_wall(3.5))) == 0
    mem = PointMemory(keep_s=1.0).add(_wall(2.0, stamp_s=0.0))
    mem = mem.add(_wall(2.5, stamp_s=0.5))
    assert set(np.round(mem.points_W[:, 0], 3)) == {2.0, 2.5}
    mem = mem.add(_wall(2.8, stamp_s=1.2))  # the first is now 1.2 s old
    assert set(np.round(mem.points_W[:, 0], 3)) == {2.5, 2.8}
    # a voxel seen again carries the newest stamp
    again = mem.add(_wall(2.8, stamp_s=1.3))
    assert len(again) == len(mem) and again.stamps_s.max() == pytest.approx(1.3)


def test_one_wild_pixel_or_holes_make_no_point() -> None:
    f = _wall(2.0)
    depth = np.full_like(f.depth_m, np.nan)  # nothing valid ...
    depth[90, 160] = 0.8  # ... but one wild pixel in front of the vehicle
    wild = DepthFrame(depth, 0.0, np.eye(3), f.p_WB_W, CAMERA)
    assert len(PointMemory().add(wild)) == 0
    holes = f.depth_m.copy()
    holes[::7, ::5] = np.nan
    mem = PointMemory().add(DepthFrame(holes, 0.0, np.eye(3), f.p_WB_W, CAMERA))
    assert len(mem) > 100 and np.allclose(mem.points_W[:, 0], 2.0)


def test_points_follow_the_pose_at_capture() -> None:
    yaw = np.radians(90.0)
    R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
    p = np.array([1.0, 2.0, 1.5])
    _, o = CAMERA.camera_pose_W(R, p)
    depth = np.full((CAMERA.height_px, CAMERA.width_px), 2.0, dtype=np.float32)
    mem = PointMemory().add(DepthFrame(depth, 0.0, R, p, CAMERA))
    # facing +y: the wall is the plane y = o_y + 2
    np.testing.assert_allclose(mem.points_W[:, 1], o[1] + 2.0, atol=1e-6)


@pytest.mark.parametrize(
    "kw", [{"keep_s": 0.0}, {"voxel_m": -0.1}, {"columns": 0}, {"max_range_m": 0.0}]
)
def test_bad_settings_are_refused(kw) -> None:
    with pytest.raises(PerceptionError):
        PointMemory(**kw)


def test_bad_queries_are_refused() -> None:
    mem = PointMemory().add(_wall(2.0))
    with pytest.raises(PerceptionError, match="finite"):
        mem.distance(np.array([[np.nan, 0.0, 0.0]]), 0.25)
    with pytest.raises(PerceptionError, match="shape"):
        mem.distance(np.zeros(3), 0.25)
    assert mem.distance(np.zeros((0, 3)), 0.25).shape == (0,)
    assert np.all(PointMemory().distance(np.zeros((2, 3)), 0.25) == np.inf)


def test_first_intrusion_is_the_first_sample_nearer_than_the_radius_and_the_start() -> None:
    from app.perception.memory import first_intrusion

    # starts 0.5 m away, comes to 0.2 m at sample 3 (0.25 m radius)
    assert first_intrusion(np.array([0.5, 0.4, 0.3, 0.2, 0.1]), 0.25) == 3
    # starts inside the radius at 0.1 m: moving away is allowed, coming nearer is not
    assert first_intrusion(np.array([0.1, 0.15, 0.2, np.inf]), 0.25) is None
    assert first_intrusion(np.array([0.1, 0.15, 0.05]), 0.25) == 2
    # nothing within the radius (inf: none within the search bound)
    assert first_intrusion(np.array([np.inf, np.inf]), 0.25) is None


def test_distance_equals_a_kd_tree_search_including_points_exactly_at_the_bound() -> None:
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(5)
    pts = rng.uniform([0.0, -3.0, 0.0], [4.0, 3.0, 3.0], size=(2000, 3))
    mem = PointMemory(points_W=pts, stamps_s=np.zeros(len(pts)))
    q = np.concatenate([pts[:100] + rng.normal(scale=0.2, size=(100, 3)), pts[100:150] + [0.25, 0.0, 0.0], [[50.0, 0.0, 0.0]]])
    for bound in (0.25, 0.1, 1.0):
        expected = cKDTree(pts).query(q, k=1, distance_upper_bound=bound)[0]
        np.testing.assert_array_equal(mem.distance(q, bound), expected)
    assert mem.distance(q, 0.25)[-1] == np.inf  # nothing near


def test_distance_refuses_a_bound_that_is_not_positive() -> None:
    mem = PointMemory().add(_wall(2.0))
    with pytest.raises(PerceptionError, match="upper_m"):
        mem.distance(np.zeros((1, 3)), 0.0)


def _added_by_unique(mem: PointMemory, new: np.ndarray, t: float) -> tuple[np.ndarray, np.ndarray]:
    """What adding ``new`` at ``t`` keeps, by its definition: the first of each voxel of [new, young kept]."""
    young = mem.stamps_s >= t - mem.keep_s
    pts = np.concatenate([new, mem.points_W[young]])
    stamps = np.concatenate([np.full(len(new), t), mem.stamps_s[young]])
    k = np.floor(pts / mem.voxel_m).astype(np.int64) + (1 << 20)
    _, first = np.unique((k[:, 0] << 42) | (k[:, 1] << 21) | k[:, 2], return_index=True)
    return pts[first], stamps[first]


@pytest.mark.parametrize("seed", range(6))
def test_adding_keeps_the_newest_point_of_each_voxel_in_voxel_order(seed) -> None:
    from scipy.spatial import cKDTree

    rng = np.random.default_rng(seed)
    # a memory built point by point is in voxel order; one given its points is not
    mem = PointMemory() if seed % 2 else PointMemory(points_W=rng.uniform(-2.0, 2.0, (300, 3)), stamps_s=rng.uniform(0.0, 1.0, 300))
    for step in range(8):
        t = 0.4 * step
        new = rng.uniform(-2.0, 2.0, (int(rng.integers(0, 400)), 3))
        new[: len(new) // 3] = np.round(new[: len(new) // 3], 1) + 0.05  # points sharing voxels
        want_pts, want_stamps = _added_by_unique(mem, new, t)
        mem = mem.add_returns(new, t)
        np.testing.assert_array_equal(mem.points_W, want_pts)
        np.testing.assert_array_equal(mem.stamps_s, want_stamps)
        # the search grid built with it answers as a k-d tree does
        q = rng.uniform(-2.2, 2.2, (200, 3))
        expected = cKDTree(want_pts).query(q, k=1, distance_upper_bound=mem.radius_m)[0] if len(want_pts) else np.full(200, np.inf)
        np.testing.assert_array_equal(mem.distance(q, mem.radius_m), expected)


def test_a_return_too_far_from_the_origin_to_index_is_refused() -> None:
    with pytest.raises(PerceptionError, match="too far"):
        PointMemory().add_returns(np.array([[0.0, 0.0, 0.0], [2.0e5, 0.0, 0.0]]), 0.0)
    with pytest.raises(PerceptionError, match="too far"):
        PointMemory().add_returns(np.array([[np.nan, 0.0, 0.0]]), 0.0)
    with pytest.raises(PerceptionError, match="shape"):
        PointMemory().add_returns(np.zeros(3), 0.0)


def test_with_their_depths_only_returns_within_range_are_added() -> None:
    rng = np.random.default_rng(3)
    pts = rng.uniform(-4.0, 4.0, (500, 3))
    depth = rng.uniform(0.2, 6.0, 500)
    mem = PointMemory(max_range_m=3.0).add_returns(rng.uniform(-4.0, 4.0, (200, 3)), 0.0)
    a = mem.add_returns(pts, 0.5, depth)
    b = mem.add_returns(pts[depth <= 3.0], 0.5)
    np.testing.assert_array_equal(a.points_W, b.points_W)
    np.testing.assert_array_equal(a.stamps_s, b.stamps_s)
    with pytest.raises(PerceptionError, match="one depth per return"):
        mem.add_returns(pts, 0.5, depth[:-1])
