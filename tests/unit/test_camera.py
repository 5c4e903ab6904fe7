"""Pinhole model of eq. 3.1, camera mount, and DepthFrame validation."""

from __future__ import annotations

import numpy as np
import pytest

from app.config import CameraConfig
from app.errors import DepthFrameError
from app.frames import rotation_zxy
from app.perception.camera import CameraModel, DepthFrame


def test_default_camera_intrinsics_follow_from_the_field_of_view(camera: CameraModel) -> None:
    assert camera.fx_px == pytest.approx(320.0)  # 90 deg over 640 px
    assert camera.fy_px == pytest.approx(320.0)
    assert (camera.cx_px, camera.cy_px) == (319.5, 179.5)
    np.testing.assert_allclose(camera.K, [[320, 0, 319.5], [0, 320, 179.5], [0, 0, 1]])


@pytest.mark.parametrize(
    ("p_C", "uv"),
    [
        ((0.0, 0.0, 2.0), (319.5, 179.5)),  # on the axis: principal point
        ((1.0, 0.0, 2.0), (479.5, 179.5)),  # right in F_C: larger u
        ((0.0, -0.5, 1.0), (319.5, 19.5)),  # up (-y in F_C): smaller v
        ((-2.0, 1.0, 4.0), (159.5, 259.5)),
    ],
)
def test_projection_of_eq_3_1_matches_hand_values(camera: CameraModel, p_C, uv) -> None:
    np.testing.assert_allclose(camera.project(np.array(p_C)), uv)


def test_pixel_rays_project_back_onto_their_pixel_centres(small_camera: CameraModel) -> None:
    rays = small_camera.pixel_rays()
    uv = small_camera.project(rays * 3.0)
    jj, ii = np.meshgrid(np.arange(small_camera.width_px), np.arange(small_camera.height_px))
    np.testing.assert_allclose(uv[..., 0], jj, atol=1e-9)
    np.testing.assert_allclose(uv[..., 1], ii, atol=1e-9)
    assert np.all(rays[..., 2] == 1.0)


def test_world_to_camera_accounts_for_the_mount_offset(camera: CameraModel) -> None:
    # level body at (0, 0, 1.5); camera 0.08 m ahead and 0.02 m above the body centre
    p_W = np.array([3.0, 0.0, 1.52])
    p_C = camera.world_to_camera(p_W, np.eye(3), np.array([0.0, 0.0, 1.5]))
    np.testing.assert_allclose(p_C, [0.0, 0.0, 2.92], atol=1e-12)
    left_up_W = np.array([3.0, 1.0, 2.52])  # 1 m left and 1 m up of the axis
    np.testing.assert_allclose(
        camera.world_to_camera(left_up_W, np.eye(3), np.array([0.0, 0.0, 1.5])), [-1.0, -1.0, 2.92], atol=1e-12
    )


def test_camera_pose_is_the_inverse_of_world_to_camera(camera: CameraModel) -> None:
    R_WB = rotation_zxy(0.2, -0.1, 0.7)
    p_WB_W = np.array([1.0, -2.0, 3.0])
    R_WC, p_WC_W = camera.camera_pose_W(R_WB, p_WB_W)
    p_C = np.array([[0.3, -0.2, 4.0], [0.0, 0.0, 1.0]])
    p_W = p_C @ R_WC.T + p_WC_W
    np.testing.assert_allclose(camera.world_to_camera(p_W, R_WB, p_WB_W), p_C, atol=1e-12)


def test_yawed_body_sees_a_point_on_its_left_in_the_image_centre(camera: CameraModel) -> None:
    R_WB = rotation_zxy(0.0, 0.0, np.pi / 2)  # nose along world +y
    p_C = camera.world_to_camera(np.array([0.0, 5.0, 1.52]), R_WB, np.array([0.0, 0.0, 1.5]))
    np.testing.assert_allclose(camera.project(p_C), [319.5, 179.5], atol=1e-9)


def test_scaled_camera_keeps_the_field_of_view(camera: CameraModel) -> None:
    half = camera.scaled(0.5)
    assert (half.width_px, half.height_px) == (320, 180)
    assert half.fx_px == pytest.approx(160.0)
    assert (half.cx_px, half.cy_px) == (159.5, 89.5)


def _frame(camera: CameraModel, depth, R=None) -> DepthFrame:
    return DepthFrame(depth_m=depth, stamp_s=0.0, R_WB=np.eye(3) if R is None else R, p_WB_W=np.zeros(3), camera=camera)


def test_depth_frame_rejects_wrong_size_dtype_and_non_rotations(small_camera: CameraModel) -> None:
    ok = np.ones((90, 160), np.float32)
    _frame(small_camera, ok)
    with pytest.raises(DepthFrameError, match="camera is 160x90"):
        _frame(small_camera, np.ones((90, 161), np.float32))
    with pytest.raises(DepthFrameError, match="float32"):
        _frame(small_camera, np.ones((90, 160), np.float64))
    with pytest.raises(DepthFrameError, match="rotation"):
        _frame(small_camera, ok, R=2 * np.eye(3))
    with pytest.raises(DepthFrameError):
        _frame(small_camera, ok, R=np.full((3, 3), np.nan))


def test_camera_from_config_uses_the_mount_pitch() -> None:
    cam = CameraModel.from_config(CameraConfig(mount_pitch_deg=30.0))
    axis_B = cam.R_CB.T @ np.array([0.0, 0.0, 1.0])
    np.testing.assert_allclose(axis_B, [np.cos(np.radians(30)), 0.0, np.sin(np.radians(30))], atol=1e-12)
