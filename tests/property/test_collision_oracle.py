"""The fast collision checker against the dense per-pixel reference (the oracle).

The checker is exact, so the property is equality, point by point, on random poses
(any roll/pitch up to ~35 deg, any yaw), random cameras and mounts, random scenes and
random depth corruption (holes, zeros, too-near and beyond-range returns), including
points whose shield plane coincides with a wall (ties). The reference itself is checked
on hand-made cases in tests/unit/test_collision.py.
"""

from __future__ import annotations

import numpy as np
from depth_scenes import Box, Wall, render_depth
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st

from app.config import CameraConfig, ShieldConfig, ShieldFacing
from app.frames import rotation_zxy
from app.perception import CollisionChecker, CollisionState, DepthFrame
from app.perception.camera import CameraModel
from app.perception.reference import reference_check


def _scene(seed: int, cam: CameraModel, yaw_any: bool, corrupt: float, shield: ShieldConfig, n_points: int):
    rng = np.random.default_rng(seed)
    roll, pitch = rng.uniform(-0.6, 0.6, 2)
    yaw = rng.uniform(-np.pi, np.pi) if yaw_any else rng.uniform(-0.8, 0.8)
    R = rotation_zxy(roll, pitch, yaw)
    p = np.array([rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0.5, 3.0)])
    heading = np.array([np.cos(yaw), np.sin(yaw), 0.0])
    side = np.array([-heading[1], heading[0], 0.0])
    objs: list = []
    for _ in range(rng.integers(0, 7)):
        c = p + rng.uniform(0.8, 8.0) * heading + rng.uniform(-2.5, 2.5) * side + [0, 0, rng.uniform(-1.5, 1.5)]
        objs.append(Box(tuple(c), tuple(rng.uniform(0.05, 1.5, 3))))
    wall_x = float(p[0] + rng.uniform(1.0, 14.0) * np.sign(heading[0] or 1.0))
    if rng.random() < 0.8:
        objs.append(Wall(wall_x))
    depth = render_depth(cam, R, p, objs)
    if corrupt > 0:
        m = rng.random(depth.shape)
        depth[m < corrupt] = np.nan
        depth[(m >= corrupt) & (m < 1.3 * corrupt)] = 0.0
        depth[(m >= 1.3 * corrupt) & (m < 1.4 * corrupt)] = rng.uniform(0.0, cam.min_range_m)
        depth[(m >= 1.4 * corrupt) & (m < 1.6 * corrupt)] = rng.uniform(cam.max_range_m, 30.0)
    q = (
        p
        + rng.uniform(-0.5, 9.0, (n_points, 1)) * heading
        + rng.uniform(-2.5, 2.5, (n_points, 1)) * side
        + rng.uniform(-1.5, 1.5, (n_points, 1)) * [0, 0, 1]
    )
    q[: n_points // 5, 0] = wall_x - shield.psi_x_m  # shield plane exactly on the wall
    frame = DepthFrame(depth_m=depth, stamp_s=0.0, R_WB=R, p_WB_W=p, camera=cam)
    return frame, q


@settings(max_examples=600, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(
    seed=st.integers(0, 2**32 - 1),
    hfov=st.floats(60.0, 110.0),
    mount_pitch=st.floats(-20.0, 20.0),
    size=st.sampled_from([(64, 36), (48, 40), (80, 45)]),
    yaw_any=st.booleans(),
    corrupt=st.sampled_from([0.0, 0.02, 0.2]),
    psi=st.tuples(st.floats(0.05, 0.6), st.floats(0.05, 0.6), st.floats(0.05, 0.6)),
    cover=st.floats(0.0, 1.0),
    hole_fill=st.integers(0, 3),
    block=st.sampled_from([1, 2, 4, 8]),
    facing=st.sampled_from(list(ShieldFacing)),
)
def test_fast_checker_equals_dense_reference(seed, hfov, mount_pitch, size, yaw_any, corrupt, psi, cover, hole_fill, block, facing) -> None:
    cam = CameraModel.from_config(CameraConfig(width_px=size[0], height_px=size[1], hfov_deg=hfov, mount_pitch_deg=mount_pitch))
    # the thesis's square (cover 0) in a third of the cases, else widened by up to psi_x
    r = 0.0 if cover < 1.0 / 3.0 else psi[0] * (1.5 * cover - 0.5)
    shield = ShieldConfig(psi_x_m=psi[0], psi_y_m=psi[1], psi_z_m=psi[2], hole_fill_px=hole_fill, facing=facing, cover_radius_m=r)
    frame, q = _scene(seed, cam, yaw_any, corrupt, shield, 24)
    fast = CollisionChecker(cam, shield, block_px=block).check(frame, q)
    ref = reference_check(frame, q, shield)
    for s in CollisionState:
        if (ref == s).any():
            event(f"has {s.name}")
    bad = np.flatnonzero(fast != ref)
    assert bad.size == 0, f"points {q[bad]} fast {fast[bad]} reference {ref[bad]}"


def test_fast_checker_equals_reference_on_thousands_of_seeded_points_of_every_state() -> None:
    cam = CameraModel.from_config(CameraConfig(width_px=96, height_px=54))
    counts = np.zeros(3, int)
    for seed in range(60):
        # both facings with any yaw, the widened shield and the thesis's square
        shield = ShieldConfig(facing=list(ShieldFacing)[(seed // 4) % 2], cover_radius_m=0.17 * (seed % 2))
        frame, q = _scene(seed, cam, seed % 4 == 0, 0.02 * (seed % 3), shield, 40)
        fast = CollisionChecker(cam, shield).check(frame, q)
        ref = reference_check(frame, q, shield)
        np.testing.assert_array_equal(fast, ref)
        counts += np.bincount(ref, minlength=3)
    assert counts.sum() == 2400
    assert (counts > 200).all(), counts  # every state is exercised
