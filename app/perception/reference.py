"""Dense reference P(q): the definition of :mod:`app.perception.collision`, read literally.

Each query point on its own; every pixel's ray is intersected with the shield square
in F_W (the plane of :func:`~app.perception.collision.shield_rotation_WS`, in world
coordinates, not the fast checker's shield frame); no bounding box, no precomputation beyond the depth policy. It is slow (a full
image of ray tests per point) and exists to be obviously right: the property tests use
it as the oracle of :class:`~app.perception.collision.CollisionChecker`, and
``depthpilot bench perception`` measures the fast checker against it.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import ArrayLike, NDArray

from app.config import ShieldConfig
from app.perception.camera import CameraModel, DepthFrame
from app.perception.collision import (
    CollisionState,
    effective_depth,
    shield_corners_W,
    shield_extents,
    shield_rotation_WS,
    shield_view_state,
)

__all__ = ["reference_check", "reference_check_point"]


def reference_check_point(
    frame: DepthFrame, q_W: ArrayLike, shield: ShieldConfig, depth_eff_m: NDArray[np.float32] | None = None
) -> CollisionState:
    """P(q) of one point by the dense per-pixel definition.

    Parameters
    ----------
    frame : DepthFrame
        Depth image and capture pose.
    q_W : (3,) float
        Query point in F_W, metres.
    shield : ShieldConfig
        Shield sizes and hole-fill radius.
    depth_eff_m : (H, W) float32, optional
        ``effective_depth`` of the frame, to skip recomputing it per point.
    """
    cam: CameraModel = frame.camera
    q = np.asarray(q_W, dtype=float)
    R_WS = shield_rotation_WS(shield, frame.R_WB)
    R_WC, p_WC_W = cam.camera_pose_W(frame.R_WB, frame.p_WB_W)
    y_lo, y_hi, z_lo, z_hi = shield_extents(q[None, :], shield, R_WS, p_WC_W)[0]
    if np.isnan(y_lo) or np.isnan(z_lo):
        return CollisionState.OUT_OF_VIEW  # a widened shield cannot show the body whole
    corners_C = cam.world_to_camera(shield_corners_W(q[None, :], shield, R_WS, p_WC_W), frame.R_WB, frame.p_WB_W)
    in_view = shield_view_state(corners_C, cam)[0]
    if not in_view[0]:
        return CollisionState.OUT_OF_VIEW
    d = effective_depth(frame.depth_m, cam, shield.hole_fill_px) if depth_eff_m is None else depth_eff_m
    rays_W = cam.pixel_rays() @ R_WC.T  # (H, W, 3): R_WC @ r_C, r_C with z = 1
    # the shield plane: normal n through q + psi_x n, in-plane axes e_y and e_z of F_S
    # (n = world x for the thesis's shield)
    n_W, ey_W, ez_W = R_WS[:, 0], R_WS[:, 1], R_WS[:, 2]
    c_W = q + shield.psi_x_m * n_W
    with np.errstate(divide="ignore", invalid="ignore"):
        t = float((c_W - p_WC_W) @ n_W) / (rays_W @ n_W)  # ray parameter == optical depth z_T(r)
        hit_W = p_WC_W + t[..., None] * rays_W - c_W
        hy = hit_W @ ey_W
        hz = hit_W @ ez_W
        covered = (t > 0) & (y_lo <= hy) & (hy <= y_hi) & (z_lo <= hz) & (hz <= z_hi)
        blocked = covered & ~(d > t)
    return CollisionState.COLLISION if blocked.any() else CollisionState.FREE


def reference_check(frame: DepthFrame, q_W: ArrayLike, shield: ShieldConfig) -> NDArray[np.int8]:
    """P(q) of each point of ``q_W`` (N, 3), one at a time; (N,) int8 states."""
    q = np.asarray(q_W, dtype=float).reshape(-1, 3)
    d = effective_depth(frame.depth_m, frame.camera, shield.hole_fill_px)
    return np.array([reference_check_point(frame, p, shield, d) for p in q], dtype=np.int8)
