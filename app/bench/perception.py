"""``depthpilot bench perception``: collision checks, escape search and gate detection.

Scene: a tilted vehicle (roll 10 deg, pitch 6 deg, yaw 8 deg) at 1.5 m in front of a
seeded cluttered field (vertical cylinders, boxes, a back wall, the ground) and a square
gate, ray-cast into a 640x360 depth image with stereo-like noise and 1 % holes. Every
timing is wall-clock on this process's single thread, per call; percentiles over
repetitions. Baselines run on the same frame and the same shields in the same run:

* ``reference``: :func:`app.perception.reference.reference_check`, the dense definition;
* ``pointcloud``: what a user would otherwise write: depth to a world point cloud,
  ``scipy.spatial.cKDTree`` build, then one box query per shield (points within the
  shield's y-z square and psi_x either side of its plane).

Speed-ups are medians over the same inputs in the same run:

* ``speedup_vs_reference``: one 50-point patch, the checker's per-frame ``prepare``
  cached (its steady state: one prepare serves the patch, escapes and alternatives of a
  planning step) against the reference with its per-frame depth policy precomputed;
  ``speedup_vs_reference_incl_prepare`` charges both their per-frame work.
* ``speedup_vs_pointcloud``: the 2000-point bulk set, both sides charged their
  per-frame work (``prepare`` vs cloud + tree build); ``..._check_only`` without it.
* ``pointcloud_disagrees_in_view``: how many in-view shields the map query judges
  differently (it tests a box around the shield, not the view rays through it).
"""

from __future__ import annotations

import os
import time
from typing import Any, Callable

import numpy as np
from scipy.spatial import cKDTree

from app.config import CameraConfig, EscapeConfig, ShieldConfig
from app.frames import rotation_zxy
from app.perception.camera import CameraModel, DepthFrame
from app.perception.collision import CollisionChecker, CollisionState, effective_depth
from app.perception.escape import find_escape
from app.perception.gates import detect_gate
from app.perception.reference import reference_check, reference_check_point

__all__ = ["run", "cluttered_frame"]


def cluttered_frame(seed: int = 7) -> tuple[DepthFrame, dict[str, Any]]:
    """A seeded cluttered 640x360 frame from a tilted pose, and what it contains."""
    rng = np.random.default_rng(seed)
    cam = CameraModel.from_config(CameraConfig())
    R_WB = rotation_zxy(np.radians(10.0), np.radians(6.0), np.radians(8.0))
    p_WB_W = np.array([0.0, 0.0, 1.5])
    R_WC, p_WC_W = cam.camera_pose_W(R_WB, p_WB_W)
    d = cam.pixel_rays() @ R_WC.T  # (H, W, 3), t along it is optical depth
    o = p_WC_W
    depth = np.full(d.shape[:2], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        t = -o[2] / d[..., 2]  # ground z = 0
        depth = np.minimum(depth, np.where(t > 0, t, np.inf))
        t = (14.0 - o[0]) / d[..., 0]  # back wall at x = 14 m (beyond the 12 m range)
        depth = np.minimum(depth, np.where(t > 0, t, np.inf))
        for _ in range(18):  # cylinders: radius 0.15-0.4 m, x 1.8-9 m
            cx, cy, r = rng.uniform(1.8, 9.0), rng.uniform(-4.0, 4.0), rng.uniform(0.15, 0.4)
            if cx < 5.5 and abs(cy - 0.3) < 1.6:
                cx += 4.0  # keep the view of the gate clear
            a = d[..., 0] ** 2 + d[..., 1] ** 2
            b = 2 * (d[..., 0] * (o[0] - cx) + d[..., 1] * (o[1] - cy))
            c = (o[0] - cx) ** 2 + (o[1] - cy) ** 2 - r * r
            disc = b * b - 4 * a * c
            t = (-b - np.sqrt(disc)) / (2 * a)
            zt = o[2] + t * d[..., 2]
            depth = np.minimum(depth, np.where((disc >= 0) & (t > 0) & (zt <= 4.0), t, np.inf))
        for _ in range(8):  # boxes
            c = np.array([rng.uniform(2.0, 9.0), rng.uniform(-4.0, 4.0), rng.uniform(0.3, 2.5)])
            if c[0] < 5.5 and abs(c[1] - 0.3) < 1.8:
                c[0] += 4.0
            h = rng.uniform(0.15, 0.6, 3)
            t1, t2 = (c - h - o) / d, (c + h - o) / d
            tn = np.nanmax(np.minimum(t1, t2), axis=-1)
            tf = np.nanmin(np.maximum(t1, t2), axis=-1)
            depth = np.minimum(depth, np.where((tn <= tf) & (tn > 0), tn, np.inf))
        # a square gate 3.5 m ahead: 1.0 m opening, 0.12 m frame
        g = np.array([3.5, 0.3, 1.6])
        t = (g[0] - o[0]) / d[..., 0]
        yy = np.abs(o[1] + t * d[..., 1] - g[1])
        zz = np.abs(o[2] + t * d[..., 2] - g[2])
        m = np.maximum(yy, zz)
        depth = np.minimum(depth, np.where((m <= 0.62) & (m > 0.5) & (t > 0), t, np.inf))
    # stereo-like noise, sigma_z = 0.01 / m * z^2 (the default camera's noise_k_per_m)
    depth = depth + rng.normal(0.0, 1.0, depth.shape) * 0.01 * np.where(np.isfinite(depth), depth, 0.0) ** 2
    depth[rng.random(depth.shape) < 0.01] = np.nan
    frame = DepthFrame(depth_m=depth.astype(np.float32), stamp_s=0.0, R_WB=R_WB, p_WB_W=p_WB_W, camera=cam)
    return frame, {"gate_center_W": g, "gate_inner_m": 1.0, "gate_range_m": float(g[0])}


def _times_ms(fn: Callable[[], Any], reps: int) -> np.ndarray:
    out = np.empty(reps)
    for k in range(reps):
        t0 = time.perf_counter()
        fn()
        out[k] = (time.perf_counter() - t0) * 1e3
    return out


def _patch(p0_W: np.ndarray, heading_rad: float, n: int, length_m: float, climb_m: float) -> np.ndarray:
    s = np.linspace(0.0, 1.0, n)
    x = p0_W[0] + length_m * s * np.cos(heading_rad * s)
    y = p0_W[1] + length_m * s * np.sin(heading_rad * s)
    z = p0_W[2] + climb_m * s
    return np.stack([x, y, z], axis=1)


def pointcloud_check(frame: DepthFrame, q_W: np.ndarray, shield: ShieldConfig) -> np.ndarray:
    """The map-based baseline: any point of the cloud inside each shield's box -> COLLISION."""
    cam = frame.camera
    d = effective_depth(frame.depth_m, cam, shield.hole_fill_px)
    ok = np.isfinite(d)
    rays = cam.pixel_rays()[ok] * d[ok][:, None]
    R_WC, p_WC_W = cam.camera_pose_W(frame.R_WB, frame.p_WB_W)
    pts_W = rays @ R_WC.T + p_WC_W
    scale = np.array([shield.psi_x_m, shield.psi_y_m, shield.psi_z_m])
    tree = cKDTree(pts_W / scale)  # box queries become unit Chebyshev balls
    c = (q_W + np.array([shield.psi_x_m, 0.0, 0.0])) / scale
    hits = tree.query_ball_point(c, r=1.0, p=np.inf, return_length=True)
    return np.where(hits > 0, CollisionState.COLLISION, CollisionState.FREE).astype(np.int8)


def run(quick: bool = False) -> dict[str, Any]:
    """Run the perception benchmark; returns the JSON-ready result."""
    reps = 30 if quick else 300
    frame, truth = cluttered_frame()
    cam = frame.camera
    shield = ShieldConfig()
    esc = EscapeConfig()
    rng = np.random.default_rng(3)
    p0 = frame.p_WB_W
    # 50-point patches (1 s kept + 0.6 s safety at up to 1.5 m/s), various headings
    patches = [_patch(p0, rng.uniform(-0.6, 0.6), 50, rng.uniform(2.0, 4.0), rng.uniform(-0.5, 0.5)) for _ in range(16)]
    # 2000 points: a motion-primitive library fanned out ahead of the vehicle
    bulk = np.concatenate(
        [_patch(p0, h, 50, L, c) for h in np.linspace(-0.7, 0.7, 8) for L, c in ((2.0, -0.4), (4.0, 0.4), (6.0, -0.2), (8.0, 0.2), (10.0, 0.0))]
    )
    checker = CollisionChecker(cam, shield)
    prep = _times_ms(lambda: CollisionChecker(cam, shield).prepare(frame), max(10, reps // 10))
    checker.prepare(frame)
    k = [0]

    def one_patch() -> None:
        checker.check(frame, patches[k[0] % len(patches)])
        k[0] += 1

    patch_ms = _times_ms(one_patch, reps)
    bulk_ms = _times_ms(lambda: checker.check(frame, bulk), max(20, reps // 3))
    bulk_states = checker.check(frame, bulk)
    # escape searches from colliding points of the bulk set
    colliding = bulk[bulk_states == CollisionState.COLLISION]
    j = [0]

    def one_escape() -> None:
        find_escape(checker, frame, colliding[(j[0] * 37) % len(colliding)], esc)
        j[0] += 1

    escape_ms = _times_ms(one_escape, reps)
    found = sum(find_escape(checker, frame, c, esc) is not None for c in colliding[:: max(1, len(colliding) // 50)])
    gate_ms = _times_ms(lambda: detect_gate(frame, truth["gate_range_m"], 0.6, truth["gate_inner_m"]), max(20, reps // 3))
    gate = detect_gate(frame, truth["gate_range_m"], 0.6, truth["gate_inner_m"])

    # baselines on the same frame and shields
    ref_patch = patches[0]
    d_eff = effective_depth(frame.depth_m, cam, shield.hole_fill_px)
    t0 = time.perf_counter()
    ref_states = np.array([reference_check_point(frame, p, shield, d_eff) for p in ref_patch], dtype=np.int8)
    ref_ms = (time.perf_counter() - t0) * 1e3  # per-frame work (depth policy) amortised
    t0 = time.perf_counter()
    reference_check(frame, ref_patch, shield)
    ref_cold_ms = (time.perf_counter() - t0) * 1e3
    fast_states = checker.check(frame, ref_patch)
    fast_ms = _times_ms(lambda: checker.check(frame, ref_patch), reps)
    fast_cold = _times_ms(lambda: CollisionChecker(cam, shield).check(frame, ref_patch), max(10, reps // 10))
    pc_ms = _times_ms(lambda: pointcloud_check(frame, bulk, shield), 3 if quick else 10)
    fast_bulk_cold = _times_ms(lambda: CollisionChecker(cam, shield).check(frame, bulk), max(10, reps // 10))
    pc_states = pointcloud_check(frame, bulk, shield)
    in_view = bulk_states != CollisionState.OUT_OF_VIEW

    def pct(a: np.ndarray, q: float) -> float:
        return round(float(np.percentile(a, q)), 4)

    return {
        "image": f"{cam.width_px}x{cam.height_px}",
        # p99s on a shared machine mostly measure the other processes: see the load
        "load_avg_1min": round(os.getloadavg()[0], 2),
        "pose": "roll 10 deg, pitch 6 deg, yaw 8 deg",
        "reps": reps,
        "prepare_p50_ms": pct(prep, 50),
        "prepare_p99_ms": pct(prep, 99),
        "patch_points": 50,
        "patch_check_p50_ms": pct(patch_ms, 50),
        "patch_check_p99_ms": pct(patch_ms, 99),
        "bulk_points": int(bulk.shape[0]),
        "bulk_check_p50_ms": pct(bulk_ms, 50),
        "bulk_check_p99_ms": pct(bulk_ms, 99),
        "bulk_states": {s.name: int((bulk_states == s).sum()) for s in CollisionState},
        "escape_candidates": int(esc.directions * np.floor(esc.reach_m / esc.step_m + 1e-9)),
        "escape_p50_ms": pct(escape_ms, 50),
        "escape_p99_ms": pct(escape_ms, 99),
        "escape_found_fraction": round(found / len(colliding[:: max(1, len(colliding) // 50)]), 3),
        "gate_detect_p50_ms": pct(gate_ms, 50),
        "gate_detect_p99_ms": pct(gate_ms, 99),
        "gate_found": gate is not None,
        "gate_center_error_m": None if gate is None else round(float(np.linalg.norm(gate.center_W - truth["gate_center_W"])), 3),
        "reference_patch_ms": round(ref_ms, 2),
        "reference_agrees": bool(np.array_equal(ref_states, fast_states)),
        "speedup_vs_reference": round(ref_ms / float(np.median(fast_ms)), 1),
        "speedup_vs_reference_incl_prepare": round(ref_cold_ms / float(np.median(fast_cold)), 1),
        "pointcloud_bulk_ms": pct(pc_ms, 50),
        "speedup_vs_pointcloud": round(float(np.median(pc_ms)) / float(np.median(fast_bulk_cold)), 1),
        "speedup_vs_pointcloud_check_only": round(float(np.median(pc_ms)) / float(np.median(bulk_ms)), 1),
        "pointcloud_disagrees_in_view": int((pc_states != bulk_states)[in_view].sum()),
    }
