"""``depthpilot bench sim``: depth rendering, lockstep flights and the PX4 response figures.

* ``render_fps``: 640x360 depth frames per second of :class:`app.sim.camera.DepthRenderer`
  in a seeded 50-obstacle field, from poses along a path with roll and pitch up to
  10 deg, stereo noise and holes on.
* ``lockstep_realtime_factor`` (and ``_lowres``): simulated over wall time of a 30 s
  obstacle-field flight (:func:`app.sim.lockstep.fly_lockstep`: physics at 250 Hz,
  setpoints at 50 Hz, a depth frame captured and the mission's planner run at 30 Hz)
  at 640x360 (and 320x180). Frames are lazy: an image is rendered only when the
  planner reads it (``frames_rendered`` of ``frames``); the ``_eager`` keys render
  every frame. The flight's outcome and duration are reported with it: a flight
  that ends early (goal, stuck, collision) is timed over what was flown.
* ``sim_step_us``: one physics + controller step of :class:`SimVehicle`.
* ``px4_*``: the tracking figures of :func:`app.sim.lockstep.px4_response_figures`
  next to the ones measured on a real PX4 v1.16 SITL.

Every timing is wall-clock on this process's single thread.
"""

from __future__ import annotations

import math
import time
from typing import Any

import numpy as np

from app.config import ObstacleFieldMission, RandomFieldSpec, WorldConfig
from app.frames import rotation_zxy
from app.perception.camera import CameraModel
from app.sim.dynamics import Setpoint, SimVehicle
from app.sim.lockstep import PX4_SITL_FIGURES, fly_lockstep, px4_response_figures

__all__ = ["run", "bench_mission"]


def bench_mission(timeout_s: float = 30.0, seed: int = 3) -> ObstacleFieldMission:
    """A 50-cylinder field between x = 4 and 36 m, goal plane at 40 m."""
    field = RandomFieldSpec(seed=seed, count=50, region_min_W_m=(4.0, -8.0), region_max_W_m=(36.0, 8.0))
    return ObstacleFieldMission(
        mission="obstacle_field",
        start_W_m=(0.0, 0.0, 1.5),
        goal_x_m=40.0,
        timeout_s=timeout_s,
        world=WorldConfig(random_fields=(field,)),
    )


def _render_fps(n_frames: int) -> float:
    from app.sim.camera import DepthRenderer
    from app.sim.world import World

    mission = bench_mission()
    world = World.from_config(mission.world, start_W=mission.start_W_m, goal_W=(mission.goal_x_m, 0.0, 1.5))
    cfg = mission.vehicle.camera
    renderer = DepthRenderer(CameraModel.from_config(cfg), world, cfg, seed=1)
    rng = np.random.default_rng(0)
    poses = []
    for k in range(n_frames):
        x = 30.0 * k / max(n_frames - 1, 1)
        roll, pitch = np.radians(rng.uniform(-10.0, 10.0, 2))
        yaw = np.radians(rng.uniform(-15.0, 15.0))
        poses.append((rotation_zxy(roll, pitch, yaw), np.array([x, rng.uniform(-2.0, 2.0), 1.5])))
    renderer.render(*poses[0])  # warm-up
    t0 = time.perf_counter()
    for R_WB, p_W in poses:
        renderer.render(R_WB, p_W, noise=True)
    return n_frames / (time.perf_counter() - t0)


def _step_us(n_steps: int) -> float:
    sim = SimVehicle()
    sp = Setpoint.pva([2.0, 1.0, 2.0], [0.5, 0.2, 0.0], [0.1, 0.0, 0.0], 0.3)
    sim.advance(0.4, sp, True)
    t0 = time.perf_counter()
    for _ in range(n_steps):
        sim.step(sp, True)
    return (time.perf_counter() - t0) / n_steps * 1e6


def run(quick: bool = False) -> dict[str, Any]:
    """Run the benchmark; ``quick`` shortens the render loop and the flights (smoke test)."""
    flight_s = 6.0 if quick else 30.0
    out: dict[str, Any] = {}
    out["render_fps"] = round(_render_fps(40 if quick else 300), 1)
    out["sim_step_us"] = round(_step_us(500 if quick else 5000), 1)
    runs = (
        ("lockstep_realtime_factor", 1.0, True),
        ("lockstep_realtime_factor_lowres", 0.5, True),
        ("lockstep_realtime_factor_eager", 1.0, False),
        ("lockstep_realtime_factor_lowres_eager", 0.5, False),
    )
    for key, scale, lazy in runs:
        res = fly_lockstep(bench_mission(flight_s), camera_scale=scale, lazy_frames=lazy)
        out[key] = round(res.realtime_factor, 2)
        out[f"{key}_flight"] = {
            "outcome": res.outcome.value,
            "flight_time_s": round(res.flight_time_s, 2),
            "frames": res.frames,
            "frames_rendered": res.frames_rendered,
            "path_length_m": round(res.path_length_m, 2),
            "min_clearance_m": round(res.min_clearance_m, 3) if math.isfinite(res.min_clearance_m) else None,
            "collisions": res.collisions,
            "mode_switches": res.mode_switches,
        }
    figures = px4_response_figures()
    for name, value in figures.items():
        lo, hi = PX4_SITL_FIGURES[name]
        nearest = min(max(value, lo), hi)
        out[f"px4_{name}"] = round(value, 3)
        out[f"px4_{name}_sitl"] = [lo, hi]
        out[f"px4_{name}_dev_pct"] = round(100.0 * (value - nearest) / nearest, 1)
    return out
