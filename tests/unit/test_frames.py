"""Frames: the ZXY rotation of eq. 2.1, R_CB of eq. 3.2, FLU <-> NED."""

from __future__ import annotations

import numpy as np
import pytest

from app.frames import (
    R_CB_NOMINAL,
    camera_from_body,
    euler_zxy_from_R,
    flu_to_ned,
    ned_to_flu,
    rot_x,
    rot_y,
    rot_z,
    rotation_zxy,
    yaw_flu_to_ned_deg,
    yaw_ned_deg_to_flu,
)

EX, EY, EZ = np.eye(3)


@pytest.mark.parametrize(
    ("phi", "theta", "psi", "body", "world"),
    [
        (0.0, 0.0, np.pi / 2, EX, EY),  # yaw left 90 deg: nose points along world y
        (0.0, 0.0, np.pi / 2, EY, -EX),
        (np.pi / 2, 0.0, 0.0, EY, EZ),  # roll right-wing-down 90 deg: left wing points up
        (0.0, np.pi / 2, 0.0, EX, -EZ),  # pitch +90 deg about body y (left): nose down
        (0.0, 0.0, 0.0, EZ, EZ),
    ],
)
def test_rotation_zxy_maps_body_axes_to_hand_derived_world_axes(phi, theta, psi, body, world) -> None:
    np.testing.assert_allclose(rotation_zxy(phi, theta, psi) @ body, world, atol=1e-12)


def test_rotation_zxy_applies_yaw_then_roll_then_pitch() -> None:
    phi, theta, psi = 0.3, -0.2, 1.1
    c, s = np.cos, np.sin
    # eq. 2.1 written out: R_z(psi) R_x(phi) R_y(theta)
    expected = np.array(
        [
            [c(psi) * c(theta) - s(phi) * s(psi) * s(theta), -c(phi) * s(psi), c(psi) * s(theta) + c(theta) * s(phi) * s(psi)],
            [c(theta) * s(psi) + c(psi) * s(phi) * s(theta), c(phi) * c(psi), s(psi) * s(theta) - c(psi) * c(theta) * s(phi)],
            [-c(phi) * s(theta), s(phi), c(phi) * c(theta)],
        ]
    )
    np.testing.assert_allclose(rotation_zxy(phi, theta, psi), expected, atol=1e-12)
    np.testing.assert_allclose(rotation_zxy(phi, theta, psi), rot_z(psi) @ rot_x(phi) @ rot_y(theta))


@pytest.mark.parametrize("angles", [(0.1, 0.2, 0.3), (-0.7, 1.2, -2.9), (1.4, -1.5, 3.0), (0.0, 0.0, 0.0)])
def test_euler_zxy_from_R_inverts_rotation_zxy(angles) -> None:
    R = rotation_zxy(*angles)
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0)
    np.testing.assert_allclose(euler_zxy_from_R(R), angles, atol=1e-12)


def test_body_to_camera_rotation_of_eq_3_2_maps_forward_onto_the_optical_axis() -> None:
    # optical frame: z forward, x right, y down
    np.testing.assert_allclose(R_CB_NOMINAL @ EX, EZ, atol=1e-12)  # forward -> optical axis
    np.testing.assert_allclose(R_CB_NOMINAL @ EY, -EX, atol=1e-12)  # left -> image left
    np.testing.assert_allclose(R_CB_NOMINAL @ EZ, -EY, atol=1e-12)  # up -> image up
    np.testing.assert_allclose(R_CB_NOMINAL, rot_y(-np.pi / 2) @ rot_x(np.pi / 2), atol=1e-12)
    np.testing.assert_allclose(R_CB_NOMINAL, [[0, -1, 0], [0, 0, -1], [1, 0, 0]], atol=1e-12)


def test_camera_pitched_up_looks_above_the_body_x_axis() -> None:
    a = np.radians(20.0)
    R_CB = camera_from_body(a)
    axis_B = R_CB.T @ EZ  # optical axis in the body frame
    np.testing.assert_allclose(axis_B, [np.cos(a), 0.0, np.sin(a)], atol=1e-12)
    np.testing.assert_allclose(camera_from_body(0.0), R_CB_NOMINAL)


def test_flu_to_ned_flips_y_and_z_and_is_its_own_inverse() -> None:
    v = np.array([[1.0, 2.0, 3.0], [-4.0, 5.0, -6.0]])
    np.testing.assert_allclose(flu_to_ned(v), [[1.0, -2.0, -3.0], [-4.0, -5.0, 6.0]])
    np.testing.assert_allclose(ned_to_flu(flu_to_ned(v)), v)


@pytest.mark.parametrize(("yaw_W_rad", "yaw_ned_deg"), [(0.0, 0.0), (np.pi / 2, -90.0), (-np.pi / 4, 45.0)])
def test_yaw_left_in_the_world_frame_is_negative_px4_yaw(yaw_W_rad, yaw_ned_deg) -> None:
    assert yaw_flu_to_ned_deg(yaw_W_rad) == pytest.approx(yaw_ned_deg)
    assert yaw_ned_deg_to_flu(yaw_ned_deg) == pytest.approx(yaw_W_rad)
