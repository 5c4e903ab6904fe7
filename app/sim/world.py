"""The simulated world: boxes, vertical cylinders, square gates, the ground, bounds.

A :class:`World` is built once from a :class:`~app.config.WorldConfig` (seeded
random fields expanded deterministically) and then answers geometric queries in
F_W (x toward the goal, y left, z up; the ground is the plane z = 0):

- :meth:`World.distance`: signed distance to the nearest obstacle surface or the
  ground (negative inside), for truth collision checks and clearance tracking;
- :meth:`World.collides_sphere`, :meth:`World.segment_distance`,
  :meth:`World.segment_clear`: the vehicle's body sphere at a point or swept along a
  straight line;
- the primitive arrays (:attr:`World.boxes`, :attr:`World.cylinders`) and
  :meth:`World.aabbs_W` that the depth renderer casts rays against.

Every obstacle is convex: a box with a yaw about z (axis-aligned boxes have yaw 0; a
gate is four bars and two posts), or a vertical capped cylinder. Exact signed distance
functions of convex solids are convex, so the closest approach of a straight segment
to each primitive is found exactly by a vectorised golden-section search (no sampling
step to choose, nothing missed between samples).

Bounds are not obstacles: they are neither rendered nor part of :meth:`distance`;
:meth:`World.in_bounds` tells whether a point is inside them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Sequence

import numpy as np
from numpy.typing import ArrayLike, NDArray

from app.config import BoxSpec, CylinderSpec, GateSpec, RandomFieldSpec, WorldConfig
from app.errors import ConfigError, SimulationError

__all__ = ["BoxArray", "CylinderArray", "Gate", "World", "ClearanceTracker", "CollisionEvent"]

F64 = NDArray[np.float64]

# golden-section iterations of the segment query: 0.618**60 ~ 3e-13 of the length
_GOLDEN_ITERS = 60
_INV_PHI = (math.sqrt(5.0) - 1.0) / 2.0
# rejection-sampling attempts per obstacle of a random field before giving up
_ATTEMPTS_PER_OBSTACLE = 200


@dataclass(frozen=True, eq=False)
class BoxArray:
    """N boxes, each rotated by a yaw about the world z axis.

    Attributes
    ----------
    center_W_m : (N, 3) ndarray
        Box centres in F_W, metres.
    half_m : (N, 3) ndarray
        Half sizes along the box's own x, y, z axes, metres (> 0).
    yaw_rad : (N,) ndarray
        Rotation of the box about world z, radians (box x axis at yaw from world x).
    """

    center_W_m: F64 = field(default_factory=lambda: np.zeros((0, 3)))
    half_m: F64 = field(default_factory=lambda: np.zeros((0, 3)))
    yaw_rad: F64 = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        c = np.asarray(self.center_W_m, dtype=float).reshape(-1, 3)
        h = np.asarray(self.half_m, dtype=float).reshape(-1, 3)
        y = np.asarray(self.yaw_rad, dtype=float).reshape(-1)
        if not (len(c) == len(h) == len(y)):
            raise ConfigError("box arrays must have the same length")
        if len(h) and not (h > 0).all():
            raise ConfigError("box half sizes must be > 0")
        for name, v in (("center_W_m", c), ("half_m", h), ("yaw_rad", y)):
            v.flags.writeable = False
            object.__setattr__(self, name, v)

    def __len__(self) -> int:
        return len(self.yaw_rad)

    @property
    def cos_sin(self) -> tuple[F64, F64]:
        """(cos yaw, sin yaw), each (N,)."""
        return np.cos(self.yaw_rad), np.sin(self.yaw_rad)

    def corners_W(self) -> F64:
        """(N, 8, 3) corners of every box in F_W, metres."""
        signs = np.array(
            [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=float
        )
        local = signs[None, :, :] * self.half_m[:, None, :]  # (N, 8, 3)
        c, s = self.cos_sin
        x = c[:, None] * local[..., 0] - s[:, None] * local[..., 1]
        y = s[:, None] * local[..., 0] + c[:, None] * local[..., 1]
        return self.center_W_m[:, None, :] + np.stack([x, y, local[..., 2]], axis=-1)

    def sdf(self, p_W: ArrayLike) -> F64:
        """Signed distance from points to each box, metres.

        Parameters
        ----------
        p_W : (..., N, 3) or (..., 1, 3) ndarray
            Points in F_W, broadcast against the N boxes.

        Returns
        -------
        (..., N) ndarray
            Distance to each box surface, negative inside.
        """
        d = np.asarray(p_W, dtype=float) - self.center_W_m
        c, s = self.cos_sin
        # into each box's frame: rotate by -yaw about z
        lx = c * d[..., 0] + s * d[..., 1]
        ly = -s * d[..., 0] + c * d[..., 1]
        q = np.stack([np.abs(lx), np.abs(ly), np.abs(d[..., 2])], axis=-1) - self.half_m
        outside = np.linalg.norm(np.maximum(q, 0.0), axis=-1)
        inside = np.minimum(q.max(axis=-1), 0.0)
        return outside + inside


@dataclass(frozen=True, eq=False)
class CylinderArray:
    """M vertical capped cylinders.

    Attributes
    ----------
    center_xy_W_m : (M, 2) ndarray
        Axis position in F_W, metres.
    radius_m : (M,) ndarray
    z_min_m, z_max_m : (M,) ndarray
        Base and top heights in F_W, metres (z_max > z_min).
    """

    center_xy_W_m: F64 = field(default_factory=lambda: np.zeros((0, 2)))
    radius_m: F64 = field(default_factory=lambda: np.zeros(0))
    z_min_m: F64 = field(default_factory=lambda: np.zeros(0))
    z_max_m: F64 = field(default_factory=lambda: np.zeros(0))

    def __post_init__(self) -> None:
        c = np.asarray(self.center_xy_W_m, dtype=float).reshape(-1, 2)
        r = np.asarray(self.radius_m, dtype=float).reshape(-1)
        z0 = np.asarray(self.z_min_m, dtype=float).reshape(-1)
        z1 = np.asarray(self.z_max_m, dtype=float).reshape(-1)
        if not (len(c) == len(r) == len(z0) == len(z1)):
            raise ConfigError("cylinder arrays must have the same length")
        if len(r) and not ((r > 0).all() and (z1 > z0).all()):
            raise ConfigError("cylinders need radius > 0 and z_max > z_min")
        for name, v in (("center_xy_W_m", c), ("radius_m", r), ("z_min_m", z0), ("z_max_m", z1)):
            v.flags.writeable = False
            object.__setattr__(self, name, v)

    def __len__(self) -> int:
        return len(self.radius_m)

    def sdf(self, p_W: ArrayLike) -> F64:
        """Signed distance from points (..., M|1, 3) to each cylinder, (..., M), metres."""
        p = np.asarray(p_W, dtype=float)
        radial = np.hypot(p[..., 0] - self.center_xy_W_m[:, 0], p[..., 1] - self.center_xy_W_m[:, 1])
        zc = 0.5 * (self.z_min_m + self.z_max_m)
        hz = 0.5 * (self.z_max_m - self.z_min_m)
        wr = radial - self.radius_m
        wz = np.abs(p[..., 2] - zc) - hz
        outside = np.hypot(np.maximum(wr, 0.0), np.maximum(wz, 0.0))
        inside = np.minimum(np.maximum(wr, wz), 0.0)
        return outside + inside


@dataclass(frozen=True)
class Gate:
    """Where a square gate really is (its opening), for missions, tests and plots.

    Attributes
    ----------
    center_W_m : (3,) tuple
        Centre of the opening in F_W, metres.
    yaw_rad : float
        The gate's normal is world x rotated by this yaw about z.
    inner_size_m, frame_width_m, depth_m : float
    """

    center_W_m: tuple[float, float, float]
    yaw_rad: float
    inner_size_m: float
    frame_width_m: float
    depth_m: float

    @property
    def normal_W(self) -> F64:
        """(3,) unit normal of the gate plane (the direction of passage)."""
        return np.array([math.cos(self.yaw_rad), math.sin(self.yaw_rad), 0.0])


def _point3(p_W: ArrayLike, name: str) -> F64:
    """``p_W`` as a (3,) float array; raise SimulationError for any other shape."""
    p = np.asarray(p_W, dtype=float)
    if p.shape != (3,):
        raise SimulationError(f"{name} must have shape (3,), not {p.shape}")
    return p


def _gate_boxes(g: GateSpec) -> tuple[list[list[float]], list[list[float]]]:
    """Bars (and posts) of a gate as (centres_W, halves) of yaw-rotated boxes."""
    s, w, d = g.inner_size_m, g.frame_width_m, g.depth_m
    off = s / 2.0 + w / 2.0
    # in the gate frame: x along the normal, y lateral, z up
    local = [
        ([0.0, 0.0, off], [d / 2, s / 2 + w, w / 2]),  # top bar (spans the corners)
        ([0.0, 0.0, -off], [d / 2, s / 2 + w, w / 2]),  # bottom bar
        ([0.0, off, 0.0], [d / 2, w / 2, s / 2]),  # left bar
        ([0.0, -off, 0.0], [d / 2, w / 2, s / 2]),  # right bar
    ]
    bottom_z = g.center_W_m[2] - s / 2.0 - w
    if g.posts and bottom_z > 0.0:
        for side in (off, -off):
            local.append(([0.0, side, -(s / 2 + w) - bottom_z / 2], [d / 2, w / 2, bottom_z / 2]))
    c, sn = math.cos(math.radians(g.yaw_deg)), math.sin(math.radians(g.yaw_deg))
    centres, halves = [], []
    for (lx, ly, lz), half in local:
        centres.append(
            [g.center_W_m[0] + c * lx - sn * ly, g.center_W_m[1] + sn * lx + c * ly, g.center_W_m[2] + lz]
        )
        halves.append(list(half))
    return centres, halves


def _expand_field(
    spec: RandomFieldSpec, index: int, keep_out_xy: Sequence[F64]
) -> tuple[list[tuple[list[float], list[float]]], list[tuple[list[float], float, float, float]]]:
    """Draw one random field: (boxes as (centre, half)), (cylinders as (xy, r, z0, z1)).

    Obstacles stand on the ground. An obstacle is rejected and redrawn when any part
    of it (its bounding circle) comes within ``clear_radius_m`` of a keep-out point
    (start or goal) in the xy plane.
    """
    rng = np.random.default_rng(spec.seed)
    (x0, y0), (x1, y1) = spec.region_min_W_m, spec.region_max_W_m
    if spec.count is not None:
        n = spec.count
    else:
        assert spec.density_per_m2 is not None  # the model guarantees one of the two
        n = int(round(spec.density_per_m2 * (x1 - x0) * (y1 - y0)))
    boxes: list[tuple[list[float], list[float]]] = []
    cylinders: list[tuple[list[float], float, float, float]] = []
    attempts = 0
    placed = 0
    while placed < n:
        attempts += 1
        if attempts > _ATTEMPTS_PER_OBSTACLE * max(n, 1):
            raise ConfigError(
                f"random field {index}: placed only {placed} of {n} obstacles outside the "
                f"clear radius {spec.clear_radius_m} m of start and goal; enlarge the region "
                "or reduce count, density or clear_radius_m",
                field=f"world.random_fields[{index}]",
            )
        kind = spec.kinds[int(rng.integers(len(spec.kinds)))]
        r = float(rng.uniform(*spec.radius_range_m))
        h = float(rng.uniform(*spec.height_range_m))
        xy = np.array([rng.uniform(x0, x1), rng.uniform(y0, y1)])
        # a box of half size r has a bounding circle of radius r * sqrt(2)
        reach = r * (math.sqrt(2.0) if kind == "box" else 1.0)
        if any(np.hypot(*(xy - k)) < spec.clear_radius_m + reach for k in keep_out_xy):
            continue
        if kind == "box":
            boxes.append(([float(xy[0]), float(xy[1]), h / 2.0], [r, r, h / 2.0]))
        else:
            cylinders.append(([float(xy[0]), float(xy[1])], r, 0.0, h))
        placed += 1
    return boxes, cylinders


@dataclass(frozen=True, eq=False)
class World:
    """Obstacles, gates, ground (z = 0) and bounds in F_W.

    Build with :meth:`from_config`; construct directly for hand-made test worlds.

    Attributes
    ----------
    boxes : BoxArray
        All boxes: obstacles, gate bars and posts, boxes of random fields.
    cylinders : CylinderArray
    gates : tuple of Gate
        The gates' true poses (their bars are also in ``boxes``).
    bounds_min_W_m, bounds_max_W_m : (3,) ndarray
    ground : bool
        Whether the plane z = 0 is solid (it is in every configured world).
    """

    boxes: BoxArray = field(default_factory=BoxArray)
    cylinders: CylinderArray = field(default_factory=CylinderArray)
    gates: tuple[Gate, ...] = ()
    bounds_min_W_m: F64 = field(default_factory=lambda: np.array([-50.0, -50.0, 0.0]))
    bounds_max_W_m: F64 = field(default_factory=lambda: np.array([50.0, 50.0, 20.0]))
    ground: bool = True

    @classmethod
    def from_config(
        cls,
        cfg: WorldConfig,
        start_W: ArrayLike | None = None,
        goal_W: ArrayLike | None = None,
    ) -> "World":
        """Turn a world config into geometry.

        Parameters
        ----------
        cfg : WorldConfig
        start_W, goal_W : (3,) array_like, optional
            Start and goal points in F_W, metres. Random-field obstacles keep their
            field's ``clear_radius_m`` (in xy) from each given point. Explicit
            obstacles are never moved.

        Raises
        ------
        ConfigError
            A random field cannot place its obstacles outside the clear radii.
        """
        keep_out = [np.asarray(p, dtype=float)[:2] for p in (start_W, goal_W) if p is not None]
        box_c: list[list[float]] = []
        box_h: list[list[float]] = []
        box_yaw: list[float] = []
        cyl: list[tuple[list[float], float, float, float]] = []
        gates: list[Gate] = []
        for ob in cfg.obstacles:
            if isinstance(ob, BoxSpec):
                box_c.append(list(ob.center_W_m))
                box_h.append([s / 2.0 for s in ob.size_m])
                box_yaw.append(0.0)
            elif isinstance(ob, CylinderSpec):
                cyl.append((list(ob.center_xy_W_m), ob.radius_m, ob.base_z_m, ob.base_z_m + ob.height_m))
            elif isinstance(ob, GateSpec):
                centres, halves = _gate_boxes(ob)
                box_c += centres
                box_h += halves
                box_yaw += [math.radians(ob.yaw_deg)] * len(centres)
                gates.append(
                    Gate(ob.center_W_m, math.radians(ob.yaw_deg), ob.inner_size_m, ob.frame_width_m, ob.depth_m)
                )
            else:  # pragma: no cover - the discriminated union admits nothing else
                raise ConfigError(f"unknown obstacle kind {type(ob).__name__}")
        for i, spec in enumerate(cfg.random_fields):
            b, c = _expand_field(spec, i, keep_out)
            for centre, half in b:
                box_c.append(centre)
                box_h.append(half)
                box_yaw.append(0.0)
            cyl += c
        return cls(
            boxes=BoxArray(np.array(box_c).reshape(-1, 3), np.array(box_h).reshape(-1, 3), np.array(box_yaw)),
            cylinders=CylinderArray(
                np.array([c[0] for c in cyl]).reshape(-1, 2),
                np.array([c[1] for c in cyl]),
                np.array([c[2] for c in cyl]),
                np.array([c[3] for c in cyl]),
            ),
            gates=tuple(gates),
            bounds_min_W_m=np.asarray(cfg.bounds_min_W_m, dtype=float),
            bounds_max_W_m=np.asarray(cfg.bounds_max_W_m, dtype=float),
        )

    # ----------------------------------------------------------------- queries

    @property
    def n_primitives(self) -> int:
        """Number of convex solids (boxes + cylinders), the ground not counted."""
        return len(self.boxes) + len(self.cylinders)

    def distances(self, p_W: ArrayLike, include_ground: bool = True) -> F64:
        """Signed distance of many points to the nearest surface, metres.

        Parameters
        ----------
        p_W : (K, 3) array_like
            Points in F_W.
        include_ground : bool
            Count the ground plane z = 0 as a surface.

        Returns
        -------
        (K,) ndarray
            Distance to the nearest obstacle surface (or ground), negative inside;
            ``inf`` in an empty world without ground.

        Raises
        ------
        SimulationError
            ``p_W``'s last axis is not of length 3.
        """
        p = np.asarray(p_W, dtype=float)
        if p.ndim == 0 or p.shape[-1] != 3:
            raise SimulationError(f"p_W must have shape (K, 3), not {p.shape}")
        p = p.reshape(-1, 3)
        best = np.full(len(p), np.inf)
        if len(self.boxes):
            best = np.minimum(best, self.boxes.sdf(p[:, None, :]).min(axis=1))
        if len(self.cylinders):
            best = np.minimum(best, self.cylinders.sdf(p[:, None, :]).min(axis=1))
        if self.ground and include_ground:
            best = np.minimum(best, p[:, 2])
        return best

    def distance(self, p_W: ArrayLike, include_ground: bool = True) -> float:
        """Signed distance of one point (3,) in F_W to the nearest surface, metres.

        Raises
        ------
        SimulationError
            ``p_W`` is not of shape (3,).
        """
        p = _point3(p_W, "p_W")
        return float(self.distances(p[None, :], include_ground)[0])

    def collides_sphere(self, p_W: ArrayLike, radius_m: float) -> bool:
        """Whether a sphere of ``radius_m`` centred at p_W (3,) touches any obstacle or the ground."""
        return self.distance(p_W) < radius_m

    def segment_distance(self, a_W: ArrayLike, b_W: ArrayLike, include_ground: bool = True) -> float:
        """Smallest signed distance to any surface along the straight segment a -> b.

        Exact up to 1e-12 of the segment length: each primitive's signed distance is
        convex along a line, so a golden-section search per primitive finds its
        minimum (all primitives searched at once).

        Parameters
        ----------
        a_W, b_W : (3,) array_like
            Segment ends in F_W, metres.

        Raises
        ------
        SimulationError
            ``a_W`` or ``b_W`` is not of shape (3,).
        """
        a = _point3(a_W, "a_W")
        b = _point3(b_W, "b_W")
        ab = b - a
        best = math.inf
        for prims in (self.boxes, self.cylinders):
            if not len(prims):
                continue
            lo = np.zeros(len(prims))
            hi = np.ones(len(prims))

            def f(t: F64, prims: BoxArray | CylinderArray = prims) -> F64:
                # row k evaluates primitive k at its own parameter t[k]: (K, 3) -> (K,)
                return prims.sdf(a + t[:, None] * ab)

            x1 = hi - _INV_PHI * (hi - lo)
            x2 = lo + _INV_PHI * (hi - lo)
            f1, f2 = f(x1), f(x2)
            for _ in range(_GOLDEN_ITERS):
                left = f1 <= f2  # the minimum lies in [lo, x2], else in [x1, hi]
                hi = np.where(left, x2, hi)
                lo = np.where(left, lo, x1)
                x1n = np.where(left, hi - _INV_PHI * (hi - lo), x2)
                x2n = np.where(left, x1, lo + _INV_PHI * (hi - lo))
                fn = f(np.where(left, x1n, x2n))  # one new evaluation per primitive
                f1, f2 = np.where(left, fn, f2), np.where(left, f1, fn)
                x1, x2 = x1n, x2n
            ends = np.minimum(f(np.zeros(len(prims))), f(np.ones(len(prims))))
            best = min(best, float(np.minimum(np.minimum(f1, f2), ends).min()))
        if self.ground and include_ground:
            best = min(best, float(a[2]), float(b[2]))
        return best

    def segment_clear(self, a_W: ArrayLike, b_W: ArrayLike, radius_m: float) -> bool:
        """Whether a sphere of ``radius_m`` swept along a -> b (each (3,), F_W) touches nothing."""
        return self.segment_distance(a_W, b_W) >= radius_m

    def in_bounds(self, p_W: ArrayLike) -> bool:
        """Whether p_W (3,) lies inside the world bounds (inclusive); SimulationError if not (3,)."""
        p = _point3(p_W, "p_W")
        return bool(np.all(p >= self.bounds_min_W_m) and np.all(p <= self.bounds_max_W_m))

    # ----------------------------------------------------------------- for the renderer

    def aabbs_W(self) -> tuple[F64, F64]:
        """(lo, hi), each (N_boxes + N_cylinders, 3): axis-aligned bounds of every primitive.

        Boxes come first, in the order of :attr:`boxes`, then the cylinders.
        """
        lo_parts, hi_parts = [], []
        if len(self.boxes):
            corners = self.boxes.corners_W()
            lo_parts.append(corners.min(axis=1))
            hi_parts.append(corners.max(axis=1))
        if len(self.cylinders):
            c, r = self.cylinders.center_xy_W_m, self.cylinders.radius_m
            lo_parts.append(np.column_stack([c - r[:, None], self.cylinders.z_min_m]))
            hi_parts.append(np.column_stack([c + r[:, None], self.cylinders.z_max_m]))
        if not lo_parts:
            return np.zeros((0, 3)), np.zeros((0, 3))
        return np.concatenate(lo_parts), np.concatenate(hi_parts)


@dataclass(frozen=True)
class CollisionEvent:
    """The first contact of the body sphere with the world."""

    t_s: float
    p_W: tuple[float, float, float]
    distance_m: float  # signed distance of the body centre to the surface at contact


class ClearanceTracker:
    """Truth collision detection of the body sphere along a flown path.

    Feed it every simulated pose with :meth:`update`; it checks the straight segment
    from the previous position (so a fast step cannot tunnel through a thin gate
    bar), records the first :class:`CollisionEvent` and the minimum clearance
    ``distance - body_radius_m`` seen (exact along a step that comes within a step's
    length of contact, else at the poses).

    Parameters
    ----------
    world : World
    body_radius_m : float
        Radius of the vehicle's collision sphere (``VehicleConfig.body_radius_m``).
    include_ground : bool
        Count ground contact as a collision (set False while taking off or landing).
    """

    def __init__(self, world: World, body_radius_m: float, include_ground: bool = True) -> None:
        if not body_radius_m > 0:
            raise ConfigError("body_radius_m must be > 0")
        self.world = world
        self.body_radius_m = float(body_radius_m)
        self.include_ground = include_ground
        self.min_clearance_m = math.inf
        self.min_clearance_t_s: float | None = None
        self.first_collision: CollisionEvent | None = None
        self._prev_W: F64 | None = None

    def update(self, t_s: float, p_W: ArrayLike) -> CollisionEvent | None:
        """Check the step to ``p_W`` (3,) at time ``t_s``; return the event if this step collides."""
        p = np.asarray(p_W, dtype=float)
        d = self.world.distance(p, self.include_ground)
        if self._prev_W is not None:
            # the distance field is 1-Lipschitz: along the step it is at least
            # d - step_m, so the exact (costly, ~4 ms) segment query is needed only when
            # the step could touch an obstacle; otherwise the clearance is taken at the
            # poses, within half a step (6 mm at 1.5 m/s and 4 ms) of the true minimum
            step_m = float(np.linalg.norm(p - self._prev_W))
            if step_m > 0.0 and d - step_m - self.body_radius_m < 0.0:
                d = min(d, self.world.segment_distance(self._prev_W, p, self.include_ground))
        self._prev_W = p
        clearance = d - self.body_radius_m
        if clearance < self.min_clearance_m:
            self.min_clearance_m = clearance
            self.min_clearance_t_s = float(t_s)
        if clearance < 0.0:
            event = CollisionEvent(float(t_s), (float(p[0]), float(p[1]), float(p[2])), float(d))
            if self.first_collision is None:
                self.first_collision = event
            return event
        return None
