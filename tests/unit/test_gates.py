"""Square-gate detection of thesis section 5.2.2 on ray-cast gate frames."""

from __future__ import annotations

import numpy as np
import pytest
from depth_scenes import Box, GateFrame, Wall, make_frame, render_depth

from app.errors import PerceptionError
from app.frames import rotation_zxy
from app.perception import detect_gate

P0 = np.array([0.0, 0.0, 1.5])


def _gate_frame(camera, R=None, center=(3.0, 0.2, 1.6), inner=1.0, seed=0, extra=()):
    R = np.eye(3) if R is None else R
    gate = GateFrame(center, inner, 0.1)
    depth = render_depth(
        camera, R, P0, [gate, Wall(9.0), *extra], rng=np.random.default_rng(seed), hole_fraction=0.03, speckle_fraction=0.02, noise_m=0.01
    )
    return make_frame(camera, depth, R, P0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_gate_is_found_through_speckle_and_holes(camera, seed) -> None:
    center = np.array([3.0, 0.2, 1.6])
    frame = _gate_frame(camera, center=tuple(center), seed=seed)
    det = detect_gate(frame, expected_range_m=3.0, window_m=0.8, inner_size_m=1.0)
    assert det is not None
    uv = camera.project(camera.world_to_camera(center, np.eye(3), P0))
    np.testing.assert_allclose(det.center_px, uv, atol=2.0)
    expected_px = camera.fx_px * 1.0 / (3.0 - 0.08)
    np.testing.assert_allclose(det.size_px, [expected_px, expected_px], rtol=0.05)
    np.testing.assert_allclose(det.center_W, center, atol=0.05)
    assert det.range_m == pytest.approx(2.92, abs=0.05)
    assert 0.8 < det.score <= 1.0


def test_rolled_vehicle_sees_a_rotated_gate(camera) -> None:
    R = rotation_zxy(np.radians(15.0), 0.0, 0.0)
    center = np.array([3.0, 0.0, 1.5])
    det = detect_gate(_gate_frame(camera, R=R, center=tuple(center)), 3.0, 0.8, 1.0)
    assert det is not None
    assert min(abs(det.angle_deg - a) for a in (15.0, -15.0, 75.0, -75.0, 105.0)) < 3.0
    np.testing.assert_allclose(det.center_W, center, atol=0.06)


def test_gate_on_posts_next_to_clutter_is_found(camera) -> None:
    posts = [Box((3.0, 0.2 + s * 0.55, 0.5), (0.05, 0.1, 1.0)) for s in (-1, 1)]
    clutter = [Box((3.1, -1.6, 1.2), (0.3, 0.4, 2.4))]
    det = detect_gate(_gate_frame(camera, extra=posts + clutter), 3.0, 0.8, 1.0)
    assert det is not None
    np.testing.assert_allclose(det.center_W, [3.0, 0.2, 1.6], atol=0.05)


def test_no_gate_in_a_plain_wall_or_a_solid_square(camera) -> None:
    wall = make_frame(camera, render_depth(camera, np.eye(3), P0, [Wall(3.0)], rng=np.random.default_rng(0), hole_fraction=0.03))
    assert detect_gate(wall, 3.0, 0.8) is None
    solid = make_frame(camera, render_depth(camera, np.eye(3), P0, [Box((3.0, 0.0, 1.5), (0.05, 1.2, 1.2)), Wall(9.0)]))
    assert detect_gate(solid, 3.0, 0.8) is None


def test_gate_outside_the_expected_range_or_of_another_size_is_not_reported(camera) -> None:
    frame = _gate_frame(camera)
    assert detect_gate(frame, 7.0, 0.8, 1.0) is None
    assert detect_gate(frame, 3.0, 0.8, inner_size_m=2.0) is None
    assert detect_gate(frame, 3.0, 0.8, inner_size_m=1.0) is not None


def test_detect_gate_rejects_bad_arguments(camera) -> None:
    frame = _gate_frame(camera)
    for args in ((0.0, 1.0, None), (3.0, -1.0, None), (3.0, 1.0, 0.0), (np.nan, 1.0, None)):
        with pytest.raises(PerceptionError):
            detect_gate(frame, *args)
