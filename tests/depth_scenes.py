"""Analytic depth scenes for perception tests.

``render_depth`` casts one ray per pixel (``CameraModel.pixel_rays``) against simple
primitives in F_W and returns the optical depth of the nearest hit, so tests know the
exact scene a depth frame shows.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from app.config import CameraConfig, ShieldConfig
from app.frames import rotation_zxy
from app.perception.camera import CameraModel, DepthFrame


@dataclass(frozen=True)
class Box:
    """Axis-aligned box in F_W: centre and full sizes, metres."""

    center_W: tuple[float, float, float]
    size_m: tuple[float, float, float]


@dataclass(frozen=True)
class Wall:
    """The infinite plane x = x_m in F_W."""

    x_m: float


@dataclass(frozen=True)
class GateFrame:
    """A square gate in the plane x = x_m: outer square minus the inner opening."""

    center_W: tuple[float, float, float]
    inner_size_m: float
    frame_width_m: float


def _rays_W(camera: CameraModel, R_WB: np.ndarray, p_WB_W: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    R_WC, p_WC_W = camera.camera_pose_W(R_WB, p_WB_W)
    return camera.pixel_rays() @ R_WC.T, p_WC_W


def render_depth(
    camera: CameraModel,
    R_WB: np.ndarray,
    p_WB_W: np.ndarray,
    objects: list,
    *,
    rng: np.random.Generator | None = None,
    hole_fraction: float = 0.0,
    speckle_fraction: float = 0.0,
    noise_m: float = 0.0,
) -> np.ndarray:
    """Ray-cast (H, W) float32 optical depth (inf where nothing is hit).

    Holes become NaN; speckle pixels get a uniformly random depth in [0.2, 10] m.
    """
    d, o = _rays_W(camera, np.asarray(R_WB, float), np.asarray(p_WB_W, float))
    depth = np.full(d.shape[:2], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for obj in objects:
            if isinstance(obj, Wall):
                t = (obj.x_m - o[0]) / d[..., 0]
                t = np.where(t > 0, t, np.inf)
            elif isinstance(obj, Box):
                c = np.asarray(obj.center_W, float)
                h = np.asarray(obj.size_m, float) / 2
                t1 = (c - h - o) / d
                t2 = (c + h - o) / d
                tn = np.nanmax(np.minimum(t1, t2), axis=-1)
                tf = np.nanmin(np.maximum(t1, t2), axis=-1)
                t = np.where((tn <= tf) & (tn > 0), tn, np.inf)
            elif isinstance(obj, GateFrame):
                c = np.asarray(obj.center_W, float)
                t = (c[0] - o[0]) / d[..., 0]
                y = o[1] + t * d[..., 1] - c[1]
                z = o[2] + t * d[..., 2] - c[2]
                half_in = obj.inner_size_m / 2
                half_out = half_in + obj.frame_width_m
                on = (np.maximum(abs(y), abs(z)) <= half_out) & (np.maximum(abs(y), abs(z)) > half_in)
                t = np.where(on & (t > 0), t, np.inf)
            else:
                raise TypeError(obj)
            depth = np.minimum(depth, t)
    if rng is not None:
        if noise_m > 0:
            depth = depth + rng.normal(0.0, noise_m, depth.shape)
        if speckle_fraction > 0:
            m = rng.random(depth.shape) < speckle_fraction
            depth[m] = rng.uniform(0.2, 10.0, m.sum())
        if hole_fraction > 0:
            depth[rng.random(depth.shape) < hole_fraction] = np.nan
    return depth.astype(np.float32)


def make_frame(camera: CameraModel, depth: np.ndarray, R_WB=None, p_WB_W=(0.0, 0.0, 1.5)) -> DepthFrame:
    R = np.eye(3) if R_WB is None else np.asarray(R_WB, float)
    return DepthFrame(depth_m=depth, stamp_s=0.0, R_WB=R, p_WB_W=np.asarray(p_WB_W, float), camera=camera)
