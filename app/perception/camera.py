"""Pinhole camera model (thesis eq. 3.1) and the depth frame.

Pixel convention: pixel (row i, column j) covers image coordinates
u in [j - 0.5, j + 0.5), v in [i - 0.5, i + 0.5); the principal point of a centred
camera is ((W - 1) / 2, (H - 1) / 2).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import ArrayLike, NDArray

from app.config import CameraConfig
from app.errors import DepthFrameError
from app.frames import camera_from_body

__all__ = ["CameraModel", "DepthFrame"]


@dataclass(frozen=True, eq=False)
class CameraModel:
    """Intrinsics and mount of a depth camera.

    Attributes
    ----------
    width_px, height_px : int
        Image size.
    fx_px, fy_px, cx_px, cy_px : float
        Pinhole intrinsics in pixels.
    min_range_m, max_range_m : float
        Valid depth range; returns outside it are not trusted.
    R_CB : (3, 3) ndarray
        Body-to-camera rotation (eq. 3.2, with the mount pitch).
    p_BC_B : (3,) ndarray
        Camera origin in the body frame, metres.
    """

    width_px: int
    height_px: int
    fx_px: float
    fy_px: float
    cx_px: float
    cy_px: float
    min_range_m: float = 0.1
    max_range_m: float = 12.0
    R_CB: NDArray[np.float64] = field(default_factory=lambda: camera_from_body(0.0))
    p_BC_B: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))

    @classmethod
    def from_config(cls, cfg: CameraConfig) -> "CameraModel":
        return cls(
            width_px=cfg.width_px,
            height_px=cfg.height_px,
            fx_px=cfg.fx_px,
            fy_px=cfg.fx_px,
            cx_px=cfg.cx_px,
            cy_px=cfg.cy_px,
            min_range_m=cfg.min_range_m,
            max_range_m=cfg.max_range_m,
            R_CB=camera_from_body(np.radians(cfg.mount_pitch_deg)),
            p_BC_B=np.asarray(cfg.mount_p_B_m, dtype=float),
        )

    @property
    def K(self) -> NDArray[np.float64]:
        """3x3 intrinsic matrix."""
        return np.array(
            [[self.fx_px, 0.0, self.cx_px], [0.0, self.fy_px, self.cy_px], [0.0, 0.0, 1.0]]
        )

    def scaled(self, factor: float) -> "CameraModel":
        """The same camera at ``factor`` times the resolution (e.g. 0.5 for 320x180)."""
        w = int(round(self.width_px * factor))
        h = int(round(self.height_px * factor))
        return CameraModel(
            w,
            h,
            self.fx_px * w / self.width_px,
            self.fy_px * h / self.height_px,
            (w - 1) / 2.0 + (self.cx_px - (self.width_px - 1) / 2.0) * w / self.width_px,
            (h - 1) / 2.0 + (self.cy_px - (self.height_px - 1) / 2.0) * h / self.height_px,
            self.min_range_m,
            self.max_range_m,
            self.R_CB,
            self.p_BC_B,
        )

    def world_to_camera(
        self, p_W: ArrayLike, R_WB: ArrayLike, p_WB_W: ArrayLike
    ) -> NDArray[np.float64]:
        """World points (..., 3) to the camera frame, given the body pose at capture.

        ``p_C = R_CB @ (R_WB.T @ (p_W - p_WB_W) - p_BC_B)``
        """
        p = np.asarray(p_W, dtype=float) - np.asarray(p_WB_W, dtype=float)
        p_B = p @ np.asarray(R_WB, dtype=float)  # == (R_WB.T @ p.T).T
        return (p_B - self.p_BC_B) @ self.R_CB.T

    def camera_pose_W(
        self, R_WB: ArrayLike, p_WB_W: ArrayLike
    ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(R_WC, p_WC_W): the camera's orientation and origin in the world."""
        R_WB = np.asarray(R_WB, dtype=float)
        R_WC = R_WB @ self.R_CB.T
        p_WC_W = np.asarray(p_WB_W, dtype=float) + R_WB @ self.p_BC_B
        return R_WC, p_WC_W

    def project(self, p_C: ArrayLike) -> NDArray[np.float64]:
        """Pinhole projection of camera-frame points (..., 3) to (..., 2) pixels (u, v).

        Eq. 3.1: ``u = fx * x / z + cx``, ``v = fy * y / z + cy``. Points with z <= 0
        give non-finite or meaningless results: check z first.
        """
        p = np.asarray(p_C, dtype=float)
        with np.errstate(divide="ignore", invalid="ignore"):
            u = self.fx_px * p[..., 0] / p[..., 2] + self.cx_px
            v = self.fy_px * p[..., 1] / p[..., 2] + self.cy_px
        return np.stack([u, v], axis=-1)

    def pixel_rays(self) -> NDArray[np.float64]:
        """(H, W, 3) rays through pixel centres, scaled so that z == 1."""
        j = np.arange(self.width_px, dtype=float)
        i = np.arange(self.height_px, dtype=float)
        x = (j - self.cx_px) / self.fx_px
        y = (i - self.cy_px) / self.fy_px
        rays = np.empty((self.height_px, self.width_px, 3))
        rays[..., 0] = x[None, :]
        rays[..., 1] = y[:, None]
        rays[..., 2] = 1.0
        return rays


@dataclass(frozen=True, eq=False)
class DepthFrame:
    """One depth image and the vehicle pose when it was captured.

    Attributes
    ----------
    depth_m : (H, W) float32 ndarray
        Depth along the optical axis (camera z), metres. Invalid pixels are NaN or 0.
    stamp_s : float
        Capture time, seconds (the source's clock).
    R_WB : (3, 3) ndarray
        Body-to-world rotation at capture.
    p_WB_W : (3,) ndarray
        Body position in F_W at capture, metres.
    camera : CameraModel
    seq : int
        Sequence number from the source.
    """

    depth_m: NDArray[np.float32]
    stamp_s: float
    R_WB: NDArray[np.float64]
    p_WB_W: NDArray[np.float64]
    camera: CameraModel
    seq: int = 0

    def __post_init__(self) -> None:
        d = self.depth_m
        if not isinstance(d, np.ndarray) or d.ndim != 2:
            raise DepthFrameError("depth_m must be a 2-D array")
        if d.shape != (self.camera.height_px, self.camera.width_px):
            raise DepthFrameError(
                f"depth image is {d.shape[1]}x{d.shape[0]}, camera is "
                f"{self.camera.width_px}x{self.camera.height_px}"
            )
        if d.dtype != np.float32:
            raise DepthFrameError(f"depth_m must be float32 metres, not {d.dtype}")
        R = np.asarray(self.R_WB, dtype=float)
        p = np.asarray(self.p_WB_W, dtype=float)
        if R.shape != (3, 3) or p.shape != (3,) or not (np.isfinite(R).all() and np.isfinite(p).all()):
            raise DepthFrameError("pose at capture must be a finite 3x3 rotation and 3-vector")
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-4):
            raise DepthFrameError("R_WB is not a rotation matrix")
        object.__setattr__(self, "R_WB", R)
        object.__setattr__(self, "p_WB_W", p)
