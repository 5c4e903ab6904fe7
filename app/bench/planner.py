"""``depthpilot bench planner``: time of one full planner step on a cluttered 640x360 frame.

One step = rollout of T_h + T_safety from the queued end, batch collision check of
every sample and, when a collision is predicted, the escape search and the escape
rollouts. Two scenes are timed: an open corridor between obstacles (the common,
FREE cycle) and an obstacle straight ahead (the GOAL -> ESCAPE cycle); the reported
percentiles are over both, in equal numbers. The per-frame preparation of the
collision checker (effective depth, range-minimum table) is paid once per depth frame
whatever the planner does, so it is timed separately (``frame_prepare_*``) and
excluded from ``plan_cycle_*``; ``plan_cycle_with_prepare_p99_ms`` includes it.

``flight_*`` times the hybrid planner as it flies: the steps of lockstep flights at
640x360 through three worlds of the dense field that missions/obstacle_field.yaml
flies (:func:`dense_mission`), with depth noise and holes. Only the steps
that read their frame count (the others find the queue far enough ahead and return
at once); each is timed without rendering the frame and without its preparation,
as ``plan_cycle_*`` is, and ``flight_plan_cycle_with_prepare_p99_ms`` includes the
preparation. A flight carries what the scenes above do not: the point memory, the
earlier views and the seen map fill up, and the route search runs when it is
blocked at rest.

``route_*`` times :func:`~app.planning.route.find_route` over the map of the blocked
scenes' returns, 20 m from the goal: the planner looks for a route at most every
``planner.route.replan_s`` (2 Hz), and only once it has been blocked at rest, so
it is not part of a plan cycle.
"""

from __future__ import annotations

import time
from typing import Any

import numpy as np

from app.config import CameraConfig, ObstacleFieldMission, PlannerConfig, RandomFieldSpec, ShieldConfig, WorldConfig
from app.eval.sweep import RenderTimedFrame, TimedPlanner
from app.perception.camera import CameraModel, DepthFrame
from app.perception.memory import frame_returns
from app.planning import make_planner
from app.planning.apf import ApfPlanner
from app.planning.hybrid import HybridPlanner
from app.planning.protocol import Goal, ModeSwitch
from app.planning.route import SeenMap, find_route
from app.planning.trajectory import TrajectorySample
from app.sim.lockstep import fly_lockstep
from app.state import VehicleState

__all__ = ["dense_mission", "run", "render_boxes"]

# the worlds of the flights timed: the dense field's seed and the next two
FLIGHT_SEEDS = (7, 8, 9)


def render_boxes(
    camera: CameraModel, p_WB_W: np.ndarray, boxes: list[tuple[tuple[float, float, float], tuple[float, float, float]]]
) -> np.ndarray:
    """(H, W) float32 optical depth of axis-aligned boxes (centre, full size) seen level from ``p_WB_W``."""
    R_WC, o = camera.camera_pose_W(np.eye(3), p_WB_W)
    d = camera.pixel_rays() @ R_WC.T
    depth = np.full(d.shape[:2], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        for c, s in boxes:
            c_ = np.asarray(c, float)
            h = np.asarray(s, float) / 2
            t1 = (c_ - h - o) / d
            t2 = (c_ + h - o) / d
            tn = np.nanmax(np.minimum(t1, t2), axis=-1)
            tf = np.nanmin(np.maximum(t1, t2), axis=-1)
            depth = np.minimum(depth, np.where((tn <= tf) & (tn > 0), tn, np.inf))
    return depth.astype(np.float32)


def _scene(seed: int, blocked: bool) -> list[tuple[tuple[float, float, float], tuple[float, float, float]]]:
    rng = np.random.default_rng(seed)
    boxes = []
    for _ in range(40):
        x = float(rng.uniform(3.0, 12.0))
        y = float(rng.uniform(-6.0, 6.0))
        if abs(y) < 0.9 and x < 6.0:
            y += 1.8 * np.sign(y or 1.0)  # keep a corridor ahead open
        r = float(rng.uniform(0.2, 0.5))
        boxes.append(((x, y, 2.0), (2 * r, 2 * r, 4.0)))
    if blocked:
        boxes.append(((2.6, 0.1, 1.5), (0.5, 0.8, 4.0)))
    return boxes


class _FlightTimer(TimedPlanner):
    """A :class:`TimedPlanner` that counts only the steps that read their frame, less its preparation.

    Attributes
    ----------
    cycle_s, prepare_s : list of float
        Per step that read its frame: the step's wall time without rendering the
        image and without the collision checker's preparation of the frame; that
        preparation. Seconds.
    skipped : int
        Steps that did not read their frame.
    """

    def __init__(self, inner: Any) -> None:
        super().__init__(inner)
        self.cycle_s: list[float] = []
        self.prepare_s: list[float] = []
        self.skipped = 0
        self._prep_s = 0.0
        checker = inner.checker
        prepare = checker.prepare

        def timed_prepare(frame: Any) -> Any:
            r0 = getattr(frame, "render_s", 0.0)
            t0 = time.perf_counter()
            out = prepare(frame)
            self._prep_s += time.perf_counter() - t0 - (getattr(frame, "render_s", 0.0) - r0)
            return out

        # the bench's own planner: its checker is timed in place
        checker.prepare = timed_prepare

    def step(self, state: Any, vehicle_state: Any, frame: Any, queue_end: Any) -> Any:
        timed = RenderTimedFrame(frame)
        self._prep_s = 0.0
        t0 = time.perf_counter()
        out = self.inner.step(state, vehicle_state, timed, queue_end)
        wall = time.perf_counter() - t0 - timed.render_s
        self.plan_s.append(wall)
        if timed.reads:
            self.cycle_s.append(wall - self._prep_s)
            self.prepare_s.append(self._prep_s)
        else:
            self.skipped += 1
        return out


def dense_mission(seed: int = 7, timeout_s: float = 40.0) -> ObstacleFieldMission:
    """missions/obstacle_field.yaml with its world's random field seeded ``seed`` (7: the mission's own)."""
    field = RandomFieldSpec(
        seed=seed,
        count=40,
        kinds=("cylinder", "box"),
        radius_range_m=(0.2, 0.4),
        height_range_m=(3.0, 5.0),
        region_min_W_m=(3.0, -5.0),
        region_max_W_m=(17.0, 5.0),
        clear_radius_m=1.5,
    )
    return ObstacleFieldMission(
        mission="obstacle_field",
        name="dense field, hybrid planner",
        world=WorldConfig(bounds_min_W_m=(-5.0, -10.0, 0.0), bounds_max_W_m=(30.0, 10.0, 8.0), random_fields=(field,)),
        takeoff_altitude_m=1.5,
        timeout_s=timeout_s,
        start_W_m=(0.0, 0.0, 1.5),
        goal_x_m=20.0,
        goal_y_m=0.0,
        cruise_altitude_m=1.5,
        geofence_min_W_m=(-5.0, -10.0, 0.0),
        geofence_max_W_m=(30.0, 10.0, 8.0),
    )


def _flight(quick: bool) -> dict[str, Any]:
    """The ``flight_*`` keys: plan cycles of lockstep flights at the configured resolution."""
    cycle_s: list[float] = []
    prepare_s: list[float] = []
    skipped = 0
    outcomes = []
    for seed in FLIGHT_SEEDS[:1] if quick else FLIGHT_SEEDS:
        mission = dense_mission(seed, 6.0 if quick else 40.0)
        camera = CameraModel.from_config(mission.vehicle.camera)
        timer = _FlightTimer(make_planner(mission.planner, camera, mission.vehicle.shield))
        res = fly_lockstep(mission, planner=timer)
        cycle_s += timer.cycle_s
        prepare_s += timer.prepare_s
        skipped += timer.skipped
        outcomes.append(res.outcome.value)
    c50, c99, cmax = _percentiles(cycle_s)
    _, w99, _ = _percentiles([a + b for a, b in zip(cycle_s, prepare_s)])
    q50, _, _ = _percentiles(prepare_s)
    return {
        "flight_outcomes": outcomes,
        "flight_cycles": len(cycle_s),
        "flight_steps_without_frame": skipped,
        "flight_plan_cycle_p50_ms": c50,
        "flight_plan_cycle_p99_ms": c99,
        "flight_plan_cycle_max_ms": cmax,
        "flight_frame_prepare_p50_ms": q50,
        "flight_plan_cycle_with_prepare_p99_ms": w99,
    }


def _percentiles(samples_s: list[float]) -> tuple[float, float, float]:
    a = np.asarray(samples_s) * 1e3
    return float(np.percentile(a, 50)), float(np.percentile(a, 99)), float(a.max())


def run(quick: bool = False) -> dict[str, Any]:
    """Time the hybrid and APF planner steps; return the JSON-ready result."""
    cfg = PlannerConfig()
    camera = CameraModel.from_config(CameraConfig())
    shield = ShieldConfig()
    hybrid = HybridPlanner(cfg, camera, shield)
    apf = ApfPlanner(cfg, camera, shield)
    goal = Goal(20.0, 0.0, 1.5)
    p_W = np.array([0.0, 0.0, 1.5])
    vs = VehicleState(stamp_s=0.0, p_W=p_W, v_W=np.array([1.2, 0.0, 0.0]))
    queue_end = TrajectorySample(0.25, np.array([0.3, 0.0, 1.5]), np.array([1.2, 0.0, 0.0]))
    frames = []
    for seed in range(2 if quick else 4):
        for blocked in (False, True):
            depth = render_boxes(camera, p_W, _scene(seed, blocked))
            frames.append((blocked, DepthFrame(depth, 0.0, np.eye(3), p_W.copy(), camera, seq=seed)))
    reps = 20 if quick else 150
    plan_s: list[float] = []
    plan_free_s: list[float] = []
    plan_escape_s: list[float] = []
    prep_s: list[float] = []
    apf_s: list[float] = []
    escapes = 0
    patches = 0
    # each planner as it flies: a frame prepared, then that planner's step. The two
    # run in loops of their own: one flight runs one planner, and a step of the other
    # in between would evict the measured one's data from the caches.
    for _ in range(reps):
        for blocked, frame in frames:
            # a fresh frame object, so the checker really prepares it
            f = DepthFrame(frame.depth_m, frame.stamp_s, frame.R_WB, frame.p_WB_W, camera, frame.seq)
            t0 = time.perf_counter()
            hybrid.checker.prepare(f)
            t1 = time.perf_counter()
            state = hybrid.initial_state(vs, goal)
            t2 = time.perf_counter()
            _, patch, events = hybrid.step(state, vs, f, queue_end)
            t3 = time.perf_counter()
            prep_s.append(t1 - t0)
            plan_s.append(t3 - t2)
            escaped = any(isinstance(e, ModeSwitch) for e in events)
            (plan_escape_s if escaped else plan_free_s).append(t3 - t2)
            escapes += escaped
            patches += patch is not None
    for _ in range(reps):
        for blocked, frame in frames:
            f = DepthFrame(frame.depth_m, frame.stamp_s, frame.R_WB, frame.p_WB_W, camera, frame.seq)
            apf.checker.prepare(f)
            a_state = apf.initial_state(vs, goal)
            t4 = time.perf_counter()
            apf.step(a_state, vs, f, queue_end)
            apf_s.append(time.perf_counter() - t4)
    rcfg = cfg.route
    seen = SeenMap(rcfg.cell_m, goal.z_m, rcfg.band_m)
    for blocked, frame in frames:
        if blocked:
            seen = seen.add(frame_returns(frame, cfg.point_memory.columns, rcfg.max_range_m)[0])
    route_s: list[float] = []
    for _ in range(5 if quick else 30):
        t0 = time.perf_counter()
        route = find_route(seen, p_W, goal.p_W, rcfg)
        route_s.append(time.perf_counter() - t0)
    flight = _flight(quick)
    r50, r99, _ = _percentiles(route_s)
    p50, p99, pmax = _percentiles(plan_s)
    q50, q99, _ = _percentiles(prep_s)
    a50, a99, _ = _percentiles(apf_s)
    with_prep = [a + b for a, b in zip(plan_s, prep_s)]
    _, w99, _ = _percentiles(with_prep)
    f50, f99, _ = _percentiles(plan_free_s) if plan_free_s else (None, None, None)
    e50, e99, _ = _percentiles(plan_escape_s) if plan_escape_s else (None, None, None)
    n = len(plan_s)
    return {
        "frame_px": [camera.width_px, camera.height_px],
        "rollout_steps": hybrid.engine.n_total,
        "cycles": n,
        "escape_cycle_fraction": escapes / n,
        "patch_fraction": patches / n,
        "plan_cycle_p50_ms": p50,
        "plan_cycle_p99_ms": p99,
        "plan_cycle_max_ms": pmax,
        "plan_free_cycle_p50_ms": f50,
        "plan_free_cycle_p99_ms": f99,
        "plan_escape_cycle_p50_ms": e50,
        "plan_escape_cycle_p99_ms": e99,
        "frame_prepare_p50_ms": q50,
        "frame_prepare_p99_ms": q99,
        "plan_cycle_with_prepare_p99_ms": w99,
        "apf_cycle_p50_ms": a50,
        "apf_cycle_p99_ms": a99,
        "route_p50_ms": r50,
        "route_p99_ms": r99,
        "route_map_cells": len(seen),
        "route_direct": None if route is None else route.direct,
        **flight,
        "target_plan_cycle_p99_ms": 1.0,
    }
