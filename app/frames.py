"""Rotations and frame conversions.

Frames
------
F_W   world: x toward the goal plane, y left, z up (thesis frame).
F_B   body: x forward, y left, z up (FLU).
F_C   camera optical frame: z along the optical axis, x right, y down in the image
      (the computer-vision convention of OpenCV, ROS ``*_optical_frame``, ZED, RealSense).
NED   PX4's local frame: north, east, down. F_W maps onto it with x = north,
      y = -east, z = -down; a yaw of 0 in F_W faces north. Only ``runtime/vehicle.py``
      (and the simulator's MAVLink edge) convert to NED.

``R_AB`` maps coordinates in F_B to coordinates in F_A: ``p_A = R_AB @ p_B``.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

__all__ = [
    "G_M_S2",
    "rot_x",
    "rot_y",
    "rot_z",
    "rotation_zxy",
    "euler_zxy_from_R",
    "R_CB_NOMINAL",
    "camera_from_body",
    "flu_to_ned",
    "ned_to_flu",
    "yaw_flu_to_ned_deg",
    "yaw_ned_deg_to_flu",
]

G_M_S2 = 9.80665  # standard gravity (PX4's CONSTANTS_ONE_G), along -z in F_W


def rot_x(a: float) -> NDArray[np.float64]:
    """Elementary rotation about x by ``a`` radians."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def rot_y(a: float) -> NDArray[np.float64]:
    """Elementary rotation about y by ``a`` radians."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def rot_z(a: float) -> NDArray[np.float64]:
    """Elementary rotation about z by ``a`` radians."""
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def rotation_zxy(phi: float, theta: float, psi: float) -> NDArray[np.float64]:
    """Body-to-world rotation R_WB of thesis eq. 2.1 (Z-X-Y Euler angles).

    ``R_WB = R_z(psi) @ R_x(phi) @ R_y(theta)``: yaw psi about z, then roll phi about
    the new x, then pitch theta about the new y.

    Parameters
    ----------
    phi, theta, psi : float
        Roll, pitch and yaw in radians.

    Returns
    -------
    (3, 3) ndarray
        R_WB, mapping body coordinates to world coordinates.
    """
    # eq. 2.1
    return rot_z(psi) @ rot_x(phi) @ rot_y(theta)


def euler_zxy_from_R(R_WB: ArrayLike) -> tuple[float, float, float]:
    """Inverse of :func:`rotation_zxy`: (phi, theta, psi) in radians, |phi| < pi/2."""
    R = np.asarray(R_WB, dtype=float)
    # R[2,1] = sin(phi); R[2,0] = -cos(phi) sin(theta); R[2,2] = cos(phi) cos(theta)
    # R[0,1] = -sin(psi) cos(phi); R[1,1] = cos(psi) cos(phi)
    phi = float(np.arcsin(np.clip(R[2, 1], -1.0, 1.0)))
    theta = float(np.arctan2(-R[2, 0], R[2, 2]))
    psi = float(np.arctan2(-R[0, 1], R[1, 1]))
    return phi, theta, psi


# eq. 3.2: R_B^C = R_y(-pi/2) R_x(pi/2). Maps body x (forward) to optical z, body y
# (left) to optical -x (image left), body z (up) to optical -y (image up).
R_CB_NOMINAL: NDArray[np.float64] = rot_y(-np.pi / 2) @ rot_x(np.pi / 2)


def camera_from_body(mount_pitch_rad: float = 0.0) -> NDArray[np.float64]:
    """R_CB for a forward camera pitched up by ``mount_pitch_rad`` about body y.

    A camera pitched up by a positive angle has its optical axis rotated from body x
    toward body z, which is a rotation about body y by ``-mount_pitch_rad``.
    """
    R_BC_mount = rot_y(-mount_pitch_rad)  # camera-mount frame (FLU-like) -> body
    return R_CB_NOMINAL @ R_BC_mount.T


def flu_to_ned(v_W: ArrayLike) -> NDArray[np.float64]:
    """Vectors in F_W (x fwd/north, y left, z up) to NED; works on (..., 3) arrays."""
    v = np.asarray(v_W, dtype=float)
    return np.stack([v[..., 0], -v[..., 1], -v[..., 2]], axis=-1)


def ned_to_flu(v_ned: ArrayLike) -> NDArray[np.float64]:
    """Inverse of :func:`flu_to_ned` (the map is its own inverse)."""
    return flu_to_ned(v_ned)


def yaw_flu_to_ned_deg(yaw_W_rad: float) -> float:
    """Yaw in F_W (counter-clockwise from x, radians) to PX4 yaw (clockwise from north, degrees)."""
    return float(-np.degrees(yaw_W_rad))


def yaw_ned_deg_to_flu(yaw_ned_deg: float) -> float:
    """PX4 yaw in degrees to F_W yaw in radians."""
    return float(-np.radians(yaw_ned_deg))
