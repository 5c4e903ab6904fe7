"""Seeded lockstep sweeps of an obstacle-field mission, on a process pool or Dask.

One run is (planner, run seed, density scale, cruise speed). The run seed varies the
world and the camera: every random field's seed is replaced by
``derive_seed(field.seed, run_seed)`` and the depth noise is seeded with
``derive_seed(NOISE_TAG, run_seed)``, so

* the same run seed gives the same world and the same record (timings aside) on
  any machine, executor or worker count;
* every planner (and every speed) meets the same worlds for a given run seed: the
  comparison is paired;
* a mission without random fields varies only the noise.

Runs are independent and CPU-bound (physics, rendering, planning in one thread),
so they are farmed out whole: to a spawn-context
:class:`concurrent.futures.ProcessPoolExecutor` by default (no extra install), or to
a Dask ``distributed`` cluster (``--executor dask``). Dask rather than Ray: its wheels
are pure Python on top of what we already install, ``distributed.LocalCluster`` gives
the tests a real scheduler in-process, and its futures API is concurrent.futures'
(``submit``, ``as_completed``); Ray's wheel is a few hundred MB with its own runtime
and object store, far more than a map over picklable specs needs.
"""

from __future__ import annotations

import contextlib
import dataclasses
import hashlib
import json
import math
import multiprocessing
import sys
import tempfile
import time
from collections.abc import Callable, Iterator, Sequence
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Any, TextIO

import numpy as np
from numpy.typing import NDArray
from pydantic import ValidationError

from app.config import EscapeConfig, ObstacleFieldMission, PlannerKind, load_mission, validation_summary
from app.errors import UsageError
from app.launch import usable_cpus
from app.perception.camera import DepthFrame
from app.signals import sigterm_as_interrupt

__all__ = [
    "A_MAX_CAP_M_S2",
    "EXECUTORS",
    "NOISE_TAG",
    "PLANNERS",
    "Progress",
    "RenderTimedFrame",
    "RunSpec",
    "SweepSpec",
    "derive_seed",
    "parse_floats",
    "parse_seeds",
    "passable",
    "run_one",
    "run_sweep",
    "sweep_command",
    "vary_mission",
]

# base of the camera-noise seed derivation (any constant apart from field seeds works)
NOISE_TAG = 0x6E6F697365  # "noise"
EXECUTORS = ("process", "dask")
# --speeds scales a_max with v_max (a constant braking distance / checked horizon
# ratio, see vary_mission) up to this: about 27 deg of tilt, half the horizontal
# acceleration PX4's MPC_TILTMAX_AIR = 45 deg allows, leaving thrust for altitude
A_MAX_CAP_M_S2 = 5.0


def _hybrid(m: ObstacleFieldMission) -> dict[str, Any]:
    return {"kind": PlannerKind.HYBRID}


def _apf(m: ObstacleFieldMission) -> dict[str, Any]:
    return {"kind": PlannerKind.APF}


def _thesis(m: ObstacleFieldMission) -> dict[str, Any]:
    # the thesis's escape search (4 directions, one plane, closest first), its
    # collision check of the current frame alone (no memory, no earlier views) and
    # its GOAL law converging on the goal point and the plan alone checked (not the
    # path flown), on the mission's other planner settings
    preset = getattr(EscapeConfig, "thesis", None)
    if preset is None:
        raise UsageError("planner 'thesis' needs EscapeConfig.thesis(), which this version lacks")
    return {
        "kind": PlannerKind.HYBRID,
        "escape": preset(),
        "point_memory": {"enabled": False},
        "views": {"enabled": False},
        "route": {"enabled": False},
        "arrival": {"at_cruise": False},
        "flown": {"enabled": False},
    }


# planner names of --planner: the changes each makes to the mission's planner config
PLANNERS: dict[str, Callable[[ObstacleFieldMission], dict[str, Any]]] = {
    "hybrid": _hybrid,
    "apf": _apf,
    "thesis": _thesis,
}


def derive_seed(base_seed: int, run_seed: int) -> int:
    """A 63-bit seed from a base seed and a run seed (numpy ``SeedSequence``).

    Well mixed, so neighbouring run seeds give unrelated worlds, and stable across
    numpy versions and platforms (SeedSequence's hashing is specified).
    """
    mask = (1 << 64) - 1
    ss = np.random.SeedSequence([int(base_seed) & mask, int(run_seed) & mask])
    return int(ss.generate_state(1, np.uint64)[0] >> np.uint64(1))


# --------------------------------------------------------------------------- specs


@dataclass(frozen=True)
class RunSpec:
    """One flight of a sweep, picklable (what an executor ships to a worker).

    Attributes
    ----------
    mission : dict
        The varied mission (``ObstacleFieldMission.model_dump(mode="json")``).
    planner : str
        Name in :data:`PLANNERS` (recorded; the config is already in ``mission``).
    seed : int
        Run seed.
    noise_seed : int
        Seed of the camera noise.
    density_scale : float
        Factor applied to the random fields' count or density.
    density_per_m2 : float or None
        Nominal density of the varied fields (obstacles over region area), 1/m^2.
    camera_scale : float
        Render resolution as a fraction of the configured one.
    noise : bool
    timeout_s : float or None
        Flight time limit; the mission's if None.
    """

    mission: dict[str, Any]
    planner: str
    seed: int
    noise_seed: int
    density_scale: float = 1.0
    density_per_m2: float | None = None
    camera_scale: float = 0.5
    noise: bool = True
    timeout_s: float | None = None


@dataclass(frozen=True)
class SweepSpec:
    """A whole sweep: the grid planners x densities x speeds x seeds.

    Attributes
    ----------
    mission : ObstacleFieldMission
    seeds : range
        Run seeds (``--seeds A:B`` is ``range(A, B)``).
    planners : tuple of str
        Names in :data:`PLANNERS`.
    densities : tuple of float
        Density scale factors (1.0: the mission's fields as written).
    speeds_m_s : tuple of float or None
        Cruise speeds ``planner.limits.v_max_m_s``; None: the planner's own.
    camera_scale, noise, timeout_s :
        As in :class:`RunSpec`.
    """

    mission: ObstacleFieldMission
    seeds: range
    planners: tuple[str, ...] = ("hybrid", "apf")
    densities: tuple[float, ...] = (1.0,)
    speeds_m_s: tuple[float | None, ...] = (None,)
    camera_scale: float = 0.5
    noise: bool = True
    timeout_s: float | None = None

    def __post_init__(self) -> None:
        if len(self.seeds) == 0:
            raise UsageError(f"--seeds: empty range {self.seeds.start}:{self.seeds.stop}")
        bad = [p for p in self.planners if p not in PLANNERS]
        if bad or not self.planners:
            raise UsageError(f"--planner: unknown {', '.join(bad) or '(none)'}; choose from {', '.join(PLANNERS)}")
        if any(not (d > 0 and math.isfinite(d)) for d in self.densities) or not self.densities:
            raise UsageError("--densities: every scale must be a finite number > 0")
        if self.densities != (1.0,) and not self.mission.world.random_fields:
            raise UsageError("--densities: the mission's world has no random fields to scale")
        if any(v is not None and not (v > 0 and math.isfinite(v)) for v in self.speeds_m_s) or not self.speeds_m_s:
            raise UsageError("--speeds: every speed must be a finite number > 0 (m/s)")
        if not (0 < self.camera_scale <= 1):
            raise UsageError(f"--camera-scale: must be in (0, 1], got {self.camera_scale}")
        cam = self.mission.vehicle.camera
        w, h = round(cam.width_px * self.camera_scale), round(cam.height_px * self.camera_scale)
        if min(w, h) < MIN_IMAGE_PX:
            raise UsageError(
                f"--camera-scale: {self.camera_scale:g} renders the {cam.width_px}x{cam.height_px} camera at {w}x{h}, "
                f"under {MIN_IMAGE_PX} px a side"
            )
        if self.timeout_s is not None and not (self.timeout_s > 0 and math.isfinite(self.timeout_s)):
            raise UsageError(f"--timeout: must be a finite number > 0 s, got {self.timeout_s}")
        twice = sorted({p for p in self.planners if self.planners.count(p) > 1})
        if twice:
            raise UsageError(f"--planner: {', '.join(twice)} given twice (each planner flies every world once)")
        for option, values in (("--densities", self.densities), ("--speeds", self.speeds_m_s)):
            again = sorted({v for v in values if v is not None and values.count(v) > 1})
            if again:
                # the same worlds flown twice would count as independent runs
                raise UsageError(f"{option}: {', '.join(f'{v:g}' for v in again)} given twice (each value flies every world once)")
        n = len(self.seeds) * len(self.planners) * len(self.densities) * len(self.speeds_m_s)
        if n > MAX_RUNS:
            raise UsageError(f"--seeds {self.seeds.start}:{self.seeds.stop} makes {n:,} runs; a sweep flies at most {MAX_RUNS:,}")

    def runs(self) -> list[RunSpec]:
        """Every run of the grid, seeds innermost (so early results cover every planner)."""
        out = []
        for density in self.densities:
            for speed in self.speeds_m_s:
                for seed in self.seeds:
                    for planner in self.planners:
                        mission, noise_seed, rho = vary_mission(self.mission, planner, seed, density, speed)
                        out.append(
                            RunSpec(
                                mission=mission.model_dump(mode="json"),
                                planner=planner,
                                seed=seed,
                                noise_seed=noise_seed,
                                density_scale=density,
                                density_per_m2=rho,
                                camera_scale=self.camera_scale,
                                noise=self.noise,
                                timeout_s=self.timeout_s,
                            )
                        )
        return out


def vary_mission(
    mission: ObstacleFieldMission,
    planner: str,
    run_seed: int,
    density_scale: float = 1.0,
    v_max_m_s: float | None = None,
) -> tuple[ObstacleFieldMission, int, float | None]:
    """The mission of one run: planner, world seeds, density and cruise speed replaced.

    Parameters
    ----------
    mission : ObstacleFieldMission
    planner : str
        Name in :data:`PLANNERS`.
    run_seed : int
    density_scale : float
        Multiplies each random field's ``count`` (rounded) or ``density_per_m2``.
    v_max_m_s : float, optional
        Cruise speed limit. ``a_max_m_s2`` is scaled by the same factor (capped at
        :data:`A_MAX_CAP_M_S2`): the braking distance v^2 / (2 a) then grows like v,
        as the checked tail v T_safety does, instead of like v^2. Other planner
        settings (T_h, T_safety) stay the mission's.

    Returns
    -------
    mission : ObstacleFieldMission
        Validated anew.
    noise_seed : int
    density_per_m2 : float or None
        Obstacles over region area of the varied fields; None without random fields.
    """
    if planner not in PLANNERS:
        raise UsageError(f"unknown planner {planner!r}; choose from {', '.join(PLANNERS)}")
    data = mission.model_dump()
    planner_data = {**data["planner"], **PLANNERS[planner](mission)}
    if v_max_m_s is not None:
        lim = mission.planner.limits
        a = min(lim.a_max_m_s2 * v_max_m_s / lim.v_max_m_s, max(A_MAX_CAP_M_S2, lim.a_max_m_s2))
        planner_data["limits"] = {**data["planner"]["limits"], "v_max_m_s": v_max_m_s, "a_max_m_s2": a}
    data["planner"] = planner_data
    fields = []
    n_total = 0.0
    area_total = 0.0
    for spec in mission.world.random_fields:
        f = spec.model_dump()
        f["seed"] = derive_seed(spec.seed, run_seed)
        (x0, y0), (x1, y1) = spec.region_min_W_m, spec.region_max_W_m
        area = (x1 - x0) * (y1 - y0)
        if spec.count is not None:
            f["count"] = int(round(spec.count * density_scale))
            n_total += f["count"]
        else:
            assert spec.density_per_m2 is not None  # the model guarantees one of the two
            f["density_per_m2"] = spec.density_per_m2 * density_scale
            n_total += f["density_per_m2"] * area
        area_total += area
        fields.append(f)
    data["world"] = {**data["world"], "random_fields": fields}
    try:
        varied = ObstacleFieldMission.model_validate(data)
    except ValidationError as err:
        what = ", ".join(
            x for x in (f"--speeds {v_max_m_s:g}" if v_max_m_s is not None else "", f"--densities {density_scale:g}" if density_scale != 1.0 else "") if x
        )
        raise UsageError(f"the mission varied by {what or 'its seed'} is invalid: {validation_summary(err, data)}") from None
    rho = n_total / area_total if area_total > 0 else None
    return varied, derive_seed(NOISE_TAG, run_seed), rho


# --------------------------------------------------------------------------- one run


class RenderTimedFrame(DepthFrame):
    """A frame that forwards ``depth_m`` to another (lazy) frame and times that read.

    A lockstep frame renders its image when the planner first reads it; that is the
    simulated camera's cost, not the planner's, so it is taken out of the plan time.
    The inner frame is the one rendered (and counted as rendered by the lockstep loop).

    Attributes
    ----------
    render_s : float
        Wall time spent reading the inner frame's image, seconds.
    reads : int
        How often the image was read.
    """

    def __init__(self, inner: DepthFrame) -> None:
        # like LazyDepthFrame: the fields are set directly, the image is not validated
        # again (the inner frame is a valid DepthFrame)
        for f in dataclasses.fields(DepthFrame):
            if f.name != "depth_m":
                object.__setattr__(self, f.name, getattr(inner, f.name))
        object.__setattr__(self, "_inner", inner)
        object.__setattr__(self, "render_s", 0.0)
        object.__setattr__(self, "reads", 0)

    @property  # type: ignore[override]
    def depth_m(self) -> NDArray[np.float32]:  # noqa: D401
        """(H, W) float32 depth of the inner frame, metres."""
        t0 = time.perf_counter()
        d = self._inner.depth_m
        object.__setattr__(self, "render_s", self.render_s + time.perf_counter() - t0)
        object.__setattr__(self, "reads", self.reads + 1)
        return d


class TimedPlanner:
    """A planner of the shared protocol whose ``step`` is timed (wall clock, seconds).

    The plan time of a step excludes rendering the lazy depth image (see
    :class:`RenderTimedFrame`). The wrapped planner is not changed.

    Attributes
    ----------
    plan_s : list of float
        Wall time of each ``step``, seconds.
    """

    def __init__(self, inner: Any) -> None:
        self.inner = inner
        self.plan_s: list[float] = []

    def initial_state(self, vehicle_state: Any, goal: Any) -> Any:
        return self.inner.initial_state(vehicle_state, goal)

    def step(self, state: Any, vehicle_state: Any, frame: Any, queue_end: Any) -> Any:
        timed = RenderTimedFrame(frame)
        t0 = time.perf_counter()
        out = self.inner.step(state, vehicle_state, timed, queue_end)
        self.plan_s.append(time.perf_counter() - t0 - timed.render_s)
        return out

    def __getattr__(self, name: str) -> Any:  # anything else of the planner
        return getattr(self.inner, name)


def passable(world: Any, mission: ObstacleFieldMission, cell_m: float = 0.1) -> bool:
    """Whether a disc of the shield's half width can go from start to goal plane at cruise height.

    A 4-connected flood fill (``scipy.ndimage.label``) of the free cells of an xy
    grid at the cruise altitude, inside the geofence in y: the world is passable when
    the start's component reaches x >= goal_x_m. A planner cannot be blamed for
    failing a world that is not (flying over is ruled out by the fields' heights only
    when they are taller than the cruise altitude; this check is in the plane).
    """
    from scipy import ndimage

    inflate_m = mission.vehicle.shield.psi_y_m
    x0 = mission.start_W_m[0] - 0.5
    x1 = mission.goal_x_m + 0.5
    y0, y1 = mission.geofence_min_W_m[1], mission.geofence_max_W_m[1]
    xs = np.arange(x0, x1 + cell_m, cell_m)
    ys = np.arange(y0, y1 + cell_m, cell_m)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    pts = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, mission.cruise_altitude_m)])
    free = (world.distances(pts, include_ground=False) > inflate_m).reshape(X.shape)
    labels, _ = ndimage.label(free)
    i0 = int(np.argmin(np.abs(xs - mission.start_W_m[0])))
    j0 = int(np.argmin(np.abs(ys - mission.start_W_m[1])))
    if not free[i0, j0]:
        return False
    return bool((labels[xs >= mission.goal_x_m] == labels[i0, j0]).any())


def world_digest(world: Any) -> str:
    """A short hash of the world's obstacle geometry (same seed, same digest)."""
    h = hashlib.sha1()
    for a in (
        world.boxes.center_W_m,
        world.boxes.half_m,
        world.boxes.yaw_rad,
        world.cylinders.center_xy_W_m,
        world.cylinders.radius_m,
        world.cylinders.z_min_m,
        world.cylinders.z_max_m,
    ):
        h.update(np.ascontiguousarray(a, dtype=np.float64).round(9).tobytes())
    return h.hexdigest()[:16]


def run_one(spec: RunSpec) -> dict[str, Any]:
    """Fly one run in lockstep and return its record (JSON-ready).

    Any exception of the run is caught and recorded as outcome ``error`` with its
    message, so that one broken world or planner bug does not lose the sweep; the
    sweep reports error rates and prints a warning.

    Returns
    -------
    dict
        ``seed, planner, density_scale, density_per_m2, v_max_m_s, a_max_m_s2,
        world_seeds, noise_seed, world_digest, obstacles, passable, outcome,
        time_to_goal_s`` (None unless success), ``flight_time_s, path_length_m,
        mean_speed_m_s, min_clearance_m, collisions, mode_switches, plan_steps,
        plan_time_mean_ms, plan_time_p99_ms, plan_time_max_ms, frames,
        frames_rendered, wall_time_s, realtime_factor, final_p_W, tracking_rms_m,
        tracking_max_m`` (true position against the setpoint sent), ``error``.
    """
    from app.planning import make_planner
    from app.planning.protocol import Goal
    from app.perception.camera import CameraModel
    from app.sim.lockstep import fly_lockstep
    from app.sim.world import World

    mission = ObstacleFieldMission.model_validate(spec.mission)
    lim = mission.planner.limits
    record: dict[str, Any] = {
        "seed": spec.seed,
        "planner": spec.planner,
        "density_scale": spec.density_scale,
        "density_per_m2": spec.density_per_m2,
        "v_max_m_s": lim.v_max_m_s,
        "a_max_m_s2": lim.a_max_m_s2,
        "world_seeds": [f.seed for f in mission.world.random_fields],
        "noise_seed": spec.noise_seed,
    }
    wall0 = time.perf_counter()
    try:
        goal = Goal.from_mission(mission)
        world = World.from_config(mission.world, start_W=mission.start_W_m, goal_W=goal.p_W)
        record["world_digest"] = world_digest(world)
        record["obstacles"] = len(world.boxes) + len(world.cylinders)
        record["passable"] = passable(world, mission)
        camera = CameraModel.from_config(mission.vehicle.camera)
        if spec.camera_scale != 1.0:
            camera = camera.scaled(spec.camera_scale)
        planner = TimedPlanner(make_planner(mission.planner, camera, mission.vehicle.shield))
        result = fly_lockstep(
            mission,
            planner=planner,
            world=world,
            camera_scale=spec.camera_scale,
            seed=spec.noise_seed,
            noise=spec.noise,
            timeout_s=spec.timeout_s,
        )
    except Exception as err:  # noqa: BLE001 - recorded as outcome "error", see docstring
        record.update(outcome="error", error=f"{type(err).__name__}: {err}", wall_time_s=time.perf_counter() - wall0)
        return record
    plan_ms = np.asarray(planner.plan_s) * 1e3
    success = result.outcome.value == "success"
    record.update(
        outcome=result.outcome.value,
        time_to_goal_s=result.flight_time_s if success else None,
        flight_time_s=result.flight_time_s,
        path_length_m=result.path_length_m,
        mean_speed_m_s=result.path_length_m / result.flight_time_s if result.flight_time_s > 0 else None,
        min_clearance_m=result.min_clearance_m if math.isfinite(result.min_clearance_m) else None,
        collisions=result.collisions,
        mode_switches=result.mode_switches,
        plan_steps=int(plan_ms.size),
        plan_time_mean_ms=float(plan_ms.mean()) if plan_ms.size else None,
        plan_time_p99_ms=float(np.percentile(plan_ms, 99)) if plan_ms.size else None,
        plan_time_max_ms=float(plan_ms.max()) if plan_ms.size else None,
        frames=result.frames,
        frames_rendered=result.frames_rendered,
        wall_time_s=result.wall_time_s,
        realtime_factor=result.realtime_factor,
        final_p_W=list(result.final_p_W),
        tracking_rms_m=result.tracking_rms_m if math.isfinite(result.tracking_rms_m) else None,
        tracking_max_m=result.tracking_max_m if math.isfinite(result.tracking_max_m) else None,
        error=None,
    )
    return record


# --------------------------------------------------------------------------- executors


def _import_dask() -> tuple[Any, Any, Any]:
    try:
        from distributed import Client, LocalCluster, as_completed as dask_as_completed
    except ImportError as err:
        raise UsageError(
            "--executor dask needs Dask distributed, which is not installed:"
            ' pip install "depthpilot[dask]" (or "dask[distributed]")'
        ) from err
    return Client, LocalCluster, dask_as_completed


def _map_process(specs: Sequence[RunSpec], workers: int) -> Iterator[dict[str, Any]]:
    if workers == 1:  # in this process: no start-up cost, debuggable
        for s in specs:
            yield run_one(s)
        return
    # spawn: no fork of a parent that may hold threads or sockets; every worker imports afresh
    pool = ProcessPoolExecutor(max_workers=workers, mp_context=multiprocessing.get_context("spawn"))
    try:
        futures = [pool.submit(run_one, s) for s in specs]
        for f in as_completed(futures):
            yield f.result()
    finally:
        pool.shutdown(wait=True, cancel_futures=True)


def _check_scheduler(address: str) -> None:
    """UsageError unless ``address`` names a scheduler's host and port (a failed connect costs 20 s)."""
    from distributed.comm.addressing import get_address_host_port, parse_address

    try:
        scheme, _ = parse_address(address)
        if scheme not in ("tcp", "tls"):
            return  # (inproc://, ucx://: addresses of their own form)
        host, _ = get_address_host_port(address)
    except ValueError as err:
        raise UsageError(f"--scheduler {address}: not a Dask scheduler address, such as tcp://HOST:8786 ({err})") from None
    if not host:
        raise UsageError(f"--scheduler {address}: not a Dask scheduler address, such as tcp://HOST:8786 (no host)")


def _map_dask(specs: Sequence[RunSpec], workers: int, scheduler: str | None) -> Iterator[dict[str, Any]]:
    Client, LocalCluster, dask_as_completed = _import_dask()
    cluster = None
    if scheduler is None:
        cluster = LocalCluster(n_workers=workers, threads_per_worker=1, processes=True, dashboard_address=None)
        client = Client(cluster)
    else:
        try:
            client = Client(scheduler, timeout="20s")
        except (OSError, TimeoutError) as err:
            raise UsageError(f"--scheduler {scheduler}: cannot reach the Dask scheduler ({err})") from err
    try:
        futures = [client.submit(run_one, s, pure=False) for s in specs]
        for f in dask_as_completed(futures):
            yield f.result()
    finally:
        client.close()
        if cluster is not None:
            cluster.close()


# --------------------------------------------------------------------------- progress


class Progress:
    """A plain-text progress bar on a stream (stderr): one line redrawn, or lines at each 10 %.

    Parameters
    ----------
    total : int
        Runs expected.
    stream : text stream
    """

    def __init__(self, total: int, stream: TextIO | None = None) -> None:
        self.total = int(total)
        self.stream = sys.stderr if stream is None else stream
        self.done = 0
        self.outcomes: dict[str, int] = {}
        self._t0 = time.perf_counter()
        self._tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self._last_decile = -1

    def update(self, record: dict[str, Any]) -> None:
        """Count one finished run."""
        self.done += 1
        self.outcomes[record["outcome"]] = self.outcomes.get(record["outcome"], 0) + 1
        elapsed = time.perf_counter() - self._t0
        eta = elapsed / self.done * (self.total - self.done)
        width = 30
        filled = int(width * self.done / max(self.total, 1))
        counts = " ".join(f"{k} {v}" for k, v in sorted(self.outcomes.items()))
        line = (
            f"sweep [{'#' * filled}{'.' * (width - filled)}] {self.done}/{self.total}"
            f" {elapsed:.0f}s eta {eta:.0f}s | {counts}"
        )
        if self._tty:
            self.stream.write("\r" + line + ("\n" if self.done == self.total else ""))
        else:
            decile = 10 * self.done // max(self.total, 1)
            if decile == self._last_decile and self.done != self.total:
                return
            self._last_decile = decile
            self.stream.write(line + "\n")
        self.stream.flush()


# --------------------------------------------------------------------------- the sweep

# the smallest image side the camera model takes (CameraConfig.width_px, height_px)
MIN_IMAGE_PX = 16
# runs in one sweep (its grid is built, and its records kept, in memory)
MAX_RUNS = 1_000_000
# the files a sweep writes in its output directory
OUTPUT_FILES = ("runs.jsonl", "summary.json", "table.md")
# a process (or Dask worker) each: more than a few a CPU only costs memory and start-up
MAX_WORKERS_PER_CPU = 8


def run_sweep(
    spec: SweepSpec,
    out_dir: str | Path,
    workers: int = 1,
    executor: str = "process",
    scheduler: str | None = None,
    progress: TextIO | None = None,
    plots: bool = True,
    overwrite: bool = False,
) -> dict[str, Any]:
    """Fly every run of ``spec``, write records, summary, table and plots to ``out_dir``.

    Parameters
    ----------
    spec : SweepSpec
    out_dir : path
        Created if missing. When it already holds a sweep's ``runs.jsonl``,
        ``summary.json`` or ``table.md``, those and its PNGs are replaced only with
        ``overwrite``.
    workers : int
        Parallel runs (process pool size, or LocalCluster workers for Dask).
    executor : {"process", "dask"}
    scheduler : str, optional
        Dask scheduler address (``tcp://host:8786``); a LocalCluster if None.
    progress : text stream, optional
        Where the progress bar goes (stderr if None).
    plots : bool
        Write the PNGs.
    overwrite : bool
        Replace an earlier sweep's files in ``out_dir`` (``--overwrite``).

    Returns
    -------
    dict
        :func:`app.eval.aggregate.summarize` of the records, plus ``runs``,
        ``seeds`` [A, B), ``out_dir`` and ``files``.
    """
    from app.eval.aggregate import summarize, table_markdown

    if executor not in EXECUTORS:
        raise UsageError(f"--executor: {executor!r}; choose from {', '.join(EXECUTORS)}")
    if workers < 1:
        raise UsageError(f"--workers: must be >= 1, got {workers}")
    if scheduler is not None and executor != "dask":
        raise UsageError("--scheduler is for --executor dask")
    if executor == "dask":
        _import_dask()  # fail before any work
        if scheduler is not None:
            _check_scheduler(scheduler)
    if not str(out_dir).strip():
        raise UsageError("--out: the directory's name is empty")
    cpus = usable_cpus()
    if scheduler is None and workers > MAX_WORKERS_PER_CPU * cpus:
        raise UsageError(f"--workers: {workers} is more than {MAX_WORKERS_PER_CPU} a CPU ({cpus} here); each is a process of its own")
    from app.eval.plots import PLOT_FILES

    out = Path(out_dir)
    held = [name for name in OUTPUT_FILES if (out / name).exists()]
    if held and not overwrite:
        raise UsageError(f"--out {out}: holds an earlier sweep ({', '.join(held)}); give another directory, or --overwrite to replace it")
    runs = spec.runs()  # every varied mission is valid before --out is touched
    # the directories this sweep makes (removed again if it flies nothing)
    made = [d for d in (out, *out.parents) if not d.exists()]
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise UsageError(f"--out {out}: cannot create the directory ({err.strerror or err})") from err
    jsonl = out / "runs.jsonl"
    existed = jsonl.exists()
    try:
        # before any run: a directory that cannot take the records, or have an earlier
        # sweep's files replaced, costs no flights (appending writes nothing to them)
        tempfile.TemporaryFile(dir=out).close()
        with jsonl.open("a"):
            pass
    except OSError as err:
        raise UsageError(f"--out {out}: cannot write {jsonl.name} ({err.strerror or err})") from err
    if not existed:
        jsonl.unlink()
    records: list[dict[str, Any]] = []
    f: TextIO | None = None
    # records are appended as they finish (an interrupted sweep keeps what it flew),
    # then rewritten in grid order so that the file does not depend on scheduling;
    # an earlier sweep's files (--overwrite) are replaced at the first record, so a
    # sweep that flies nothing (a scheduler out of reach) loses none of them
    try:
        bar = Progress(len(runs), progress)
        results = _map_process(runs, workers) if executor == "process" else _map_dask(runs, workers, scheduler)
        for rec in results:
            if f is None:
                if held:  # (--overwrite: the earlier sweep's plots go with its records)
                    for name in (*OUTPUT_FILES, *PLOT_FILES):
                        (out / name).unlink(missing_ok=True)
                f = jsonl.open("w")
            records.append(rec)
            f.write(json.dumps(rec) + "\n")
            f.flush()
            bar.update(rec)
    finally:
        if f is not None:
            f.close()
        else:
            for d in made:
                with contextlib.suppress(OSError):
                    d.rmdir()  # (only when still empty)
    records.sort(key=lambda r: (r["density_scale"], r["v_max_m_s"], spec.planners.index(r["planner"]), r["seed"]))
    jsonl.write_text("".join(json.dumps(r) + "\n" for r in records))
    summary = summarize(records)
    summary.update(runs=len(records), seeds=[spec.seeds.start, spec.seeds.stop], out_dir=str(out))
    files = [str(jsonl)]
    table = out / "table.md"
    table.write_text(table_markdown(summary))
    files.append(str(table))
    if plots:
        from app.eval.plots import write_plots

        files += [str(p) for p in write_plots(records, summary, out)]
    summary["files"] = files
    (out / "summary.json").write_text(json.dumps(summary, indent=2) + "\n")
    errors = [r for r in records if r["outcome"] == "error"]
    if errors:
        stream = sys.stderr if progress is None else progress
        stream.write(f"depthpilot: warning: {len(errors)} of {len(records)} runs raised; first: {errors[0]['error']}\n")
    return summary


# --------------------------------------------------------------------------- command line


def parse_seeds(text: str) -> range:
    """``A:B`` -> range(A, B) (B excluded, like Python slices); ``N`` -> range(N, N + 1)."""
    try:
        if ":" in text:
            a, b = text.split(":", 1)
            r = range(int(a), int(b))
        else:
            r = range(int(text), int(text) + 1)
    except ValueError:
        raise UsageError(f"--seeds: expected A:B (integers, B excluded), got {text!r}") from None
    if r.start < 0 or len(r) == 0:
        raise UsageError(f"--seeds: expected 0 <= A < B, got {text!r}")
    return r


def parse_floats(text: str, option: str) -> tuple[float, ...]:
    """``1,2,3.5`` -> (1.0, 2.0, 3.5)."""
    try:
        values = tuple(float(x) for x in text.split(",") if x.strip())
    except ValueError:
        raise UsageError(f"{option}: expected comma-separated numbers, got {text!r}") from None
    if not values:
        raise UsageError(f"{option}: no values in {text!r}")
    return values


def sweep_command(args: Any) -> int:
    """``depthpilot sweep``: parse the options, run the sweep, print the table or JSON.

    Exit code 0 when every run was flown (whatever its outcome); a run that raised
    makes it 1.
    """
    mission = load_mission(args.mission)
    if not isinstance(mission, ObstacleFieldMission):
        raise UsageError(f"{args.mission}: sweep flies obstacle_field missions, not {mission.mission}")
    spec = SweepSpec(
        mission=mission,
        seeds=parse_seeds(args.seeds),
        planners=tuple(p.strip() for p in args.planner.split(",") if p.strip()),
        densities=parse_floats(args.densities, "--densities") if args.densities else (1.0,),
        speeds_m_s=parse_floats(args.speeds, "--speeds") if args.speeds else (None,),
        camera_scale=args.camera_scale,
        noise=not args.no_noise,
        timeout_s=args.timeout,
    )
    workers = args.workers if args.workers is not None else usable_cpus()
    # SIGTERM (a job scheduler's stop, `kill`) ends the sweep as Ctrl-C does: the
    # records flown so far stay in runs.jsonl and the worker processes are shut
    # down, instead of the process dying at once and leaving them running
    with sigterm_as_interrupt():
        summary = run_sweep(spec, args.out, workers=workers, executor=args.executor, scheduler=args.scheduler,
                            plots=not args.no_plots, overwrite=args.overwrite)
    if args.json:
        print(json.dumps(summary))
    else:
        print(Path(summary["out_dir"], "table.md").read_text(), end="")
        for f in summary["files"]:
            print(f)
    errors = sum(round(a["error_rate"] * a["runs"]) for a in summary["planners"].values())
    return 1 if errors else 0
