"""Shared fixtures; the scene renderer lives in depth_scenes.py (importable by tests)."""

from __future__ import annotations

import numpy as np
import pytest

from app.config import CameraConfig, ShieldConfig
from app.frames import rotation_zxy
from app.perception.camera import CameraModel

@pytest.fixture
def camera() -> CameraModel:
    """The default 640x360, 90 deg camera with its mount offset."""
    return CameraModel.from_config(CameraConfig())


@pytest.fixture
def small_camera() -> CameraModel:
    """A 160x90 camera with the same field of view (fast per-pixel tests)."""
    return CameraModel.from_config(CameraConfig(width_px=160, height_px=90))


@pytest.fixture
def shield() -> ShieldConfig:
    return ShieldConfig()


@pytest.fixture
def tilted_pose() -> tuple[np.ndarray, np.ndarray]:
    """Rolled 12 deg, pitched 8 deg forward, yawed 10 deg, at 1.5 m."""
    return rotation_zxy(np.radians(12), np.radians(8), np.radians(10)), np.array([0.0, 0.0, 1.5])
