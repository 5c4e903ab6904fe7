"""Synthetic depth camera: ray-cast depth from the true pose, stereo-like noise, ZMQ PUB.

:class:`DepthRenderer` renders the optical-axis depth z (metres) that the camera of
``config/vehicle.yaml`` would see from a body pose ``(R_WB, p_WB_W)``, attitude
included: the ground plane, every box (yawed) and vertical cylinder of a
:class:`~app.sim.world.World`. :class:`DepthPublisher` sends frames in the
``depthpilot.depth.v1`` wire format (``app/perception/wire.py``) on a ZMQ PUB socket,
like a real camera bridge would.

How it is fast (640x360, 50 obstacles: see ``depthpilot bench sim``)
-------------------------------------------------------------------
- Pixel rays are precomputed with optical z = 1, so the ray parameter of a hit *is*
  its depth z, and the world direction of pixel (i, j) is separable,
  ``d_W[i, j] = R_WC[:, 0] x_j + (R_WC[:, 1] y_i + R_WC[:, 2])``: any window of rays
  is one broadcast add per axis, no per-pixel matrix product.
- Each primitive is ray-cast only inside its screen-space bounding box: the
  projection of a box around it (its own AABB for boxes; for cylinders a box turned
  toward the camera, tighter when seen diagonally), clipped at a near plane so that
  obstacles beside or behind the camera get tight windows too. Primitives wholly behind the camera, outside
  the image or beyond the maximum range are culled.
- Primitives are cast nearest first; one whose window is already covered by nearer
  depth than its own nearest point is skipped (occlusion culling).
- Noise is cheap: one table of 2 H W values is drawn once from the seed,
  ``noise_k_per_m * n`` with n standard normal truncated at 4 sigma, and NaN at a
  ``hole_fraction`` of its entries; each frame reads it at a fresh random offset and
  adds ``z^2 * table``. So successive frames see the same pattern shifted by a random
  amount rather than fresh gaussians per pixel; per pixel the error is still
  N(0, (k z^2)^2) truncated at 4 sigma and uncorrelated with the scene, and holes are
  scattered single pixels (real stereo holes cluster; the planner must cope with both).

Measured (one core, shared machine, 50 seeded obstacles, attitude and noise on):
640x360 about 4.5-6.5 ms per frame (150-220 fps); 320x180 about 1.5-2 ms; 160x90
about 0.8 ms, for lockstep sweeps at 20x real time or more.

Noise model (stereo): ``sigma_z = noise_k_per_m * z^2`` (the disparity error over
focal length times baseline). Invalid pixels (NaN): holes (``hole_fraction``) and
measured depth below ``min_range_m``. No return within ``max_range_m`` (open sky, a
surface beyond the range) is written as ``NO_RETURN_M`` (65.535 m), the wire
format's "nothing seen within range"; the collision checker treats any depth above
the range as free up to the range. A camera inside an obstacle or below the ground
sees nothing: all NaN.
"""

from __future__ import annotations

from typing import Literal

import numpy as np
from numpy.typing import ArrayLike, NDArray

from app.config import CameraConfig
from app.errors import DepthFrameError, UsageError
from app.perception.wire import NO_RETURN_M
from app.perception.camera import CameraModel, DepthFrame
from app.perception.wire import encode_depth
from app.sim.world import World

__all__ = ["DepthRenderer", "DepthPublisher"]

F32 = NDArray[np.float32]
F64 = NDArray[np.float64]

# near clipping plane of the screen-box computation, metres (well below any min range)
_Z_NEAR_M = 0.01
# pixels added around each screen box: the box is exact, this absorbs rounding only
_MARGIN_PX = 1
# truncation of the precomputed noise table, in sigmas
_NOISE_CLIP = 4.0

# the 12 edges of a box whose 8 corners are ordered as in BoxArray.corners_W
# (corner index = 4 sx + 2 sy + sz with s in {0, 1})
_EDGES = np.array(
    [[a, a | bit] for a in range(8) for bit in (1, 2, 4) if not a & bit], dtype=np.intp
)
_SIGNS = np.array([[sx, sy, sz] for sx in (0, 1) for sy in (0, 1) for sz in (0, 1)], dtype=float)


class DepthRenderer:
    """Ray-casting depth renderer of a world, seen by one camera.

    Parameters
    ----------
    camera : CameraModel
        Intrinsics, extrinsics (R_CB, p_BC_B) and valid range. Any resolution (e.g.
        ``camera.scaled(0.5)`` for fast lockstep sweeps).
    world : World
    cfg : CameraConfig
        Source of the noise model only: ``noise_k_per_m`` and ``hole_fraction``.
    seed : int
        Seed of the noise and hole tables and of the per-frame offsets.
    """

    def __init__(self, camera: CameraModel, world: World, cfg: CameraConfig, seed: int = 0) -> None:
        self.camera = camera
        self.world = world
        self.noise_k_per_m = float(cfg.noise_k_per_m)
        self.hole_fraction = float(cfg.hole_fraction)
        self.period_s = 1.0 / cfg.rate_hz
        h, w = camera.height_px, camera.width_px
        self._x = ((np.arange(w) - camera.cx_px) / camera.fx_px).astype(np.float32)  # (W,)
        self._y = ((np.arange(h) - camera.cy_px) / camera.fy_px).astype(np.float32)  # (H,)
        self._rng = np.random.default_rng(seed)
        n = h * w
        # k * N(0, 1) truncated, with NaN at the holes: one table, one lookup per frame
        table = np.clip(self._rng.standard_normal(2 * n, dtype=np.float32), -_NOISE_CLIP, _NOISE_CLIP)
        table *= np.float32(self.noise_k_per_m)
        table[self._rng.random(2 * n, dtype=np.float32) < self.hole_fraction] = np.nan
        self._noise_table = table
        lo, hi = world.aabbs_W()
        self._n_boxes = len(world.boxes)
        # corners of every box's world AABB, (N_boxes, 8, 3); cylinders get
        # view-aligned boxes per frame (tighter than their AABB seen diagonally)
        self._box_corners_W = lo[: self._n_boxes, None, :] + _SIGNS[None, :, :] * (hi - lo)[: self._n_boxes, None, :]
        cyl = world.cylinders
        self._cyl_c = cyl.center_xy_W_m
        self._cyl_r = cyl.radius_m
        self._cyl_z = np.column_stack([cyl.z_min_m, cyl.z_max_m])
        self._aabb_lo, self._aabb_hi = lo, hi
        b = world.boxes
        self._box_cos, self._box_sin = b.cos_sin
        # culling statistics of the last render, for benchmarks and tests
        self.last_cast = 0
        self.last_culled_occluded = 0

    # ------------------------------------------------------------ public API

    def render(self, R_WB: ArrayLike, p_WB_W: ArrayLike, noise: bool = True) -> F32:
        """Depth image seen from a body pose.

        Parameters
        ----------
        R_WB : (3, 3) array_like
            Body-to-world rotation (true attitude).
        p_WB_W : (3,) array_like
            Body position in F_W, metres.
        noise : bool
            Apply range noise and holes (False: exact depth, range limits only).

        Returns
        -------
        (H, W) float32 ndarray
            Depth along the optical axis, metres; ``NO_RETURN_M`` where nothing lies
            within ``max_range_m`` (sky, farther surfaces); NaN for holes and depth
            below ``min_range_m``.

        Raises
        ------
        DepthFrameError
            The pose is not a finite (3, 3) rotation and (3,) position.
        """
        R = np.asarray(R_WB, dtype=float)
        p = np.asarray(p_WB_W, dtype=float)
        if R.shape != (3, 3) or p.shape != (3,) or not (np.isfinite(R).all() and np.isfinite(p).all()):
            raise DepthFrameError("render pose must be a finite 3x3 rotation R_WB and 3-vector p_WB_W")
        if not np.allclose(R @ R.T, np.eye(3), atol=1e-4):
            raise DepthFrameError("render pose: R_WB is not a rotation matrix")
        R_WC, p_WC_W = self.camera.camera_pose_W(R, p)
        # one errstate for the whole frame: inf/NaN arithmetic is expected throughout
        # (rays parallel to a slab, misses under a square root, inf * 0 for no return)
        with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
            depth = self._cast(R_WC, p_WC_W)  # own (H, W) float32 buffer, inf = no return
            cam = self.camera
            # nothing within range (open sky, far walls): the wire's "free up to the
            # range" value, never NaN, which the checker must treat as an obstacle
            far = depth > np.float32(cam.max_range_m)
            if noise:
                # sigma_z = k z^2 (stereo: disparity error / (f * baseline)); NaN = hole
                table = self._table()
                err = depth * depth
                err *= table
                depth += err
                depth[far] = np.float32(NO_RETURN_M)
                depth[far & np.isnan(table)] = np.nan  # stereo holes happen anywhere
            else:
                depth[far] = np.float32(NO_RETURN_M)
            # too near to measure (and holes): invalid
            depth[~(depth >= np.float32(cam.min_range_m))] = np.nan
        return depth

    def frame(self, R_WB: ArrayLike, p_WB_W: ArrayLike, stamp_s: float, seq: int = 0, noise: bool = True) -> DepthFrame:
        """Render and wrap as a :class:`DepthFrame` stamped with the capture time ``stamp_s``."""
        depth = self.render(R_WB, p_WB_W, noise=noise)
        return DepthFrame(depth, float(stamp_s), np.asarray(R_WB, dtype=float), np.asarray(p_WB_W, dtype=float), self.camera, int(seq))

    # ------------------------------------------------------------ internals

    def _table(self) -> F32:
        """An (H, W) view of the 2 H W noise table at a random offset."""
        n = self.camera.height_px * self.camera.width_px
        k = int(self._rng.integers(0, n))
        return self._noise_table[k : k + n].reshape(self.camera.height_px, self.camera.width_px)

    def _screen_boxes(self, R_WC: F64, p_WC_W: F64) -> tuple[NDArray[np.intp], F64, NDArray[np.bool_]]:
        """Pixel windows of every primitive (boxes first, then cylinders).

        Returns
        -------
        win : (N, 4) int array
            Row start, row stop, column start, column stop.
        z_min : (N,) ndarray
            Nearest optical depth of each primitive's bounding box (clipped at the near plane).
        visible : (N,) bool array
        """
        cam = self.camera
        corners_W = self._box_corners_W
        if len(self._cyl_r):
            # a box around each cylinder with x along the horizontal line of sight
            u = self._cyl_c - p_WC_W[:2]
            norm = np.hypot(u[:, 0], u[:, 1])
            u = np.where(norm[:, None] > 1e-9, u / np.maximum(norm, 1e-9)[:, None], [1.0, 0.0])
            v = np.column_stack([-u[:, 1], u[:, 0]])
            r = self._cyl_r[:, None, None]
            sx = (2 * _SIGNS[None, :, 0:1] - 1) * r  # (M, 8, 1)
            sy = (2 * _SIGNS[None, :, 1:2] - 1) * r
            xy = self._cyl_c[:, None, :] + sx * u[:, None, :] + sy * v[:, None, :]
            z = self._cyl_z[:, _SIGNS[:, 2].astype(np.intp)][..., None]  # (M, 8, 1)
            corners_W = np.concatenate([corners_W, np.concatenate([xy, z], axis=-1)])
        corners_C = (corners_W - p_WC_W) @ R_WC  # (N, 8, 3), == R_WC.T @ p
        # points where the boxes' edges cross the near plane, so that a box reaching
        # behind the camera still gets a tight window
        a, b = corners_C[:, _EDGES[:, 0]], corners_C[:, _EDGES[:, 1]]  # (N, 12, 3)
        za, zb = a[..., 2], b[..., 2]
        crosses = (za - _Z_NEAR_M) * (zb - _Z_NEAR_M) < 0
        t = np.where(crosses, (_Z_NEAR_M - za) / (zb - za), 0.0)
        pts = np.concatenate([corners_C, a + t[..., None] * (b - a)], axis=1)  # (N, 20, 3)
        use = np.concatenate([corners_C[..., 2] >= _Z_NEAR_M, crosses], axis=1)
        zs = np.where(use, pts[..., 2], 1.0)
        uv = pts[..., :2] / zs[..., None] * [cam.fx_px, cam.fy_px] + [cam.cx_px, cam.cy_px]
        lo = np.where(use[..., None], uv, np.inf).min(axis=1)  # (N, 2) u, v
        hi = np.where(use[..., None], uv, -np.inf).max(axis=1)
        z_min = np.where(use, pts[..., 2], np.inf).min(axis=1)
        # pixel j covers u in [j - 0.5, j + 0.5); clip before the cast to int
        size = np.array([cam.width_px, cam.height_px])
        start = np.clip(np.floor(lo + 0.5) - _MARGIN_PX, 0, size)
        stop = np.clip(np.floor(hi + 0.5) + 1 + _MARGIN_PX, 0, size)
        win = np.column_stack([start[:, 1], stop[:, 1], start[:, 0], stop[:, 0]]).astype(np.intp)
        visible = (
            use.any(axis=1)
            & (z_min <= cam.max_range_m)
            & (win[:, 1] > win[:, 0])
            & (win[:, 3] > win[:, 2])
        )
        return win, z_min, visible

    def _inside(self, p_W: F64) -> bool:
        """Whether a point is inside any primitive (exact test only where its AABB holds it)."""
        near = np.flatnonzero(np.all((self._aabb_lo <= p_W) & (p_W <= self._aabb_hi), axis=1))
        if not len(near):
            return False
        nb = self._n_boxes
        bx, cy = near[near < nb], near[near >= nb] - nb
        w = self.world
        return bool(
            (len(bx) and (w.boxes.sdf(p_W)[bx] < 0).any()) or (len(cy) and (w.cylinders.sdf(p_W)[cy] < 0).any())
        )

    def _cast(self, R_WC: F64, p_WC_W: F64) -> F32:
        """Noise-free depth (H, W) float32; inf where no surface is hit."""
        cam = self.camera
        h, w = cam.height_px, cam.width_px
        oz = float(p_WC_W[2])
        self.last_cast = self.last_culled_occluded = 0
        if (self.world.ground and oz <= 0.0) or self._inside(p_WC_W):
            return np.full((h, w), np.nan, dtype=np.float32)
        R = R_WC.astype(np.float32)
        # separable world directions: d_k[i, j] = ax_k[j] + by_k[i]  (optical z = 1)
        ax = [R[k, 0] * self._x for k in range(3)]  # (W,) each
        by = [R[k, 1] * self._y + R[k, 2] for k in range(3)]  # (H,) each
        if self.world.ground:
            depth = by[2][:, None] + ax[2][None, :]  # world z of the rays
            np.divide(np.float32(-oz), depth, out=depth)
            depth[~(depth > 0)] = np.inf  # rays level or upward never meet the ground
        else:
            depth = np.full((h, w), np.inf, dtype=np.float32)
        if not self.world.n_primitives:
            return depth
        win, z_min, visible = self._screen_boxes(R_WC, p_WC_W)
        order = np.flatnonzero(visible)
        order = order[np.argsort(z_min[order], kind="stable")]
        cast = occluded = 0
        for k in order:
            i0, i1, j0, j1 = (int(x) for x in win[k])
            view = depth[i0:i1, j0:j1]
            if view.max() < z_min[k]:
                occluded += 1  # everything in the window is nearer than this primitive
                continue
            # the separable parts of the window's rays: row terms (h,), column terms (w,)
            rows = [v[i0:i1, None] for v in by]
            cols = [v[None, j0:j1] for v in ax]
            if k < self._n_boxes:
                t, hit = self._hit_box(p_WC_W, rows, cols, int(k))
            else:
                t, hit = self._hit_cylinder(p_WC_W, rows, cols, int(k) - self._n_boxes)
            np.minimum(view, t, out=view, where=hit)
            cast += 1
        self.last_cast, self.last_culled_occluded = cast, occluded
        return depth

    def _hit_box(self, o_W: F64, rows: list[F32], cols: list[F32], k: int) -> tuple[F32, NDArray[np.bool_]]:
        """Entry depth of a window's rays into yawed box k (slab method).

        ``rows[m] + cols[m]`` ((h, 1) + (1, w)) is the world direction component m of
        the window's rays (optical z = 1), ``o_W`` (3,) the camera origin. Returns the
        (h, w) entry depth and the (h, w) mask of hits in front of the camera.
        """
        b = self.world.boxes
        c = self._box_cos[k].astype(np.float32)
        s = self._box_sin[k].astype(np.float32)
        rel = (o_W - b.center_W_m[k]).astype(np.float32)
        half = b.half_m[k].astype(np.float32)
        o_local = (c * rel[0] + s * rel[1], c * rel[1] - s * rel[0], rel[2])
        # ray directions in the box frame, still separable: rotate the row and column terms
        d_rows = (c * rows[0] + s * rows[1], c * rows[1] - s * rows[0], rows[2])
        d_cols = (c * cols[0] + s * cols[1], c * cols[1] - s * cols[0], cols[2])
        t_near: F32 | None = None
        t_far: F32 | None = None
        for o, dr, dc, hm in zip(o_local, d_rows, d_cols, half):
            inv = dr + dc
            np.divide(np.float32(1.0), inv, out=inv)
            t1 = (-hm - o) * inv
            inv *= hm - o  # now t2
            lo = np.minimum(t1, inv)
            np.maximum(t1, inv, out=inv)  # now the far slab
            if t_near is None or t_far is None:
                t_near, t_far = lo, inv
            else:
                np.maximum(t_near, lo, out=t_near)
                np.minimum(t_far, inv, out=t_far)
        assert t_near is not None and t_far is not None
        hit = t_near <= t_far
        hit &= t_near > 0
        return t_near, hit

    def _hit_cylinder(self, o_W: F64, rows: list[F32], cols: list[F32], k: int) -> tuple[F32, NDArray[np.bool_]]:
        """Entry depth of a window's rays into vertical cylinder k (side and caps); see :meth:`_hit_box`."""
        cyl = self.world.cylinders
        r = cyl.radius_m[k].astype(np.float32)
        z0 = cyl.z_min_m[k].astype(np.float32)
        z1 = cyl.z_max_m[k].astype(np.float32)
        ox, oy = (o_W[:2] - cyl.center_xy_W_m[k]).astype(np.float32)
        oz = np.float32(o_W[2])
        dx = rows[0] + cols[0]
        dy = rows[1] + cols[1]
        # minus half the quadratic's b, -(o . d)_xy, is separable too
        nb = -(ox * rows[0] + oy * rows[1]) - (ox * cols[0] + oy * cols[1])
        a = dx * dx
        a += dy * dy
        sq = nb * nb
        sq -= a * (ox * ox + oy * oy - r * r)
        np.sqrt(sq, out=sq)  # NaN where the ray misses the infinite cylinder
        t = nb - sq  # the nearer root
        t /= a
        dz = rows[2] + cols[2]
        zt = t * dz
        zt += oz - np.float32(0.5) * (z0 + z1)
        np.abs(zt, out=zt)
        hit = zt <= np.float32(0.5) * (z1 - z0)
        hit &= t > 0  # (not nb > 0: above the top the camera may be inside the infinite cylinder)
        t = np.where(hit, t, np.float32(np.inf))
        # a cap can be the first surface hit only from above the top or below the base
        for cap_z, seen in ((z1, oz > z1), (z0, oz < z0)):
            if not seen:
                continue
            tc = (cap_z - oz) / dz
            xc = ox + tc * dx
            yc = oy + tc * dy
            cap = xc * xc + yc * yc <= r * r
            cap &= tc > 0
            cap &= tc < t
            np.copyto(t, tc, where=cap)
            hit |= cap
        return t, hit


class DepthPublisher:
    """Publishes depth frames on a ZMQ PUB socket in the ``depthpilot.depth.v1`` format.

    Sync and non-blocking: the socket keeps at most ``sndhwm`` frames per subscriber
    and drops the rest, so a slow subscriber never stalls the simulator.

    Parameters
    ----------
    url : str
        Where to bind, e.g. ``tcp://127.0.0.1:5600`` (also ``ipc://`` and ``inproc://``).
    encoding : {"32FC1", "16UC1"}
    sndhwm : int
        Send high-water mark, frames.
    context : zmq.Context, optional
        Needed for ``inproc://``; a private one otherwise.

    Raises
    ------
    UsageError
        Malformed URL, unknown encoding, or the address cannot be bound.
    """

    def __init__(
        self,
        url: str = "tcp://127.0.0.1:5600",
        encoding: Literal["32FC1", "16UC1"] = "32FC1",
        sndhwm: int = 2,
        context: object | None = None,
    ) -> None:
        import zmq

        if encoding not in ("32FC1", "16UC1"):
            raise UsageError(f"depth encoding {encoding!r}: use 32FC1 or 16UC1")
        if not isinstance(url, str) or not url.startswith(("tcp://", "ipc://", "inproc://")):
            raise UsageError(f"depth URL {url!r}: expected tcp://HOST:PORT, ipc://PATH or inproc://NAME")
        if sndhwm < 1:
            raise UsageError("sndhwm must be >= 1")
        self.url = url
        self.encoding = encoding
        self.sent = 0
        self.dropped = 0
        self._zmq = zmq
        self._own_context = context is None
        self._ctx = zmq.Context() if context is None else context
        self._sock = self._ctx.socket(zmq.PUB)  # type: ignore[attr-defined]
        self._sock.setsockopt(zmq.SNDHWM, int(sndhwm))
        self._sock.setsockopt(zmq.LINGER, 0)
        try:
            self._sock.bind(url)
        except zmq.ZMQError as err:
            self.close()
            raise UsageError(f"cannot bind the depth publisher to {url}: {err}") from None

    @property
    def endpoint(self) -> str:
        """The bound address, with the real port when bound to ``tcp://HOST:*``."""
        return self._sock.getsockopt_string(self._zmq.LAST_ENDPOINT)

    def publish(self, frame: DepthFrame) -> bool:
        """Send one frame without blocking.

        Returns False when ZMQ refused the message outright (``zmq.Again``), counted
        in ``dropped``. Frames a slow subscriber cannot take are dropped silently by
        ZMQ at the high-water mark (PUB semantics) and count as ``sent``; the
        subscriber sees them as gaps in ``seq``.

        Raises
        ------
        DepthFrameError
            The frame holds negative or infinite depths (see ``encode_depth``).
        """
        parts = encode_depth(frame, self.encoding)
        try:
            self._sock.send_multipart(parts, flags=self._zmq.NOBLOCK, copy=False)
        except self._zmq.Again:
            self.dropped += 1
            return False
        self.sent += 1
        return True

    def close(self) -> None:
        """Close the socket (and the private context); idempotent."""
        if not self._sock.closed:
            self._sock.close(linger=0)
        if self._own_context and not self._ctx.closed:  # type: ignore[attr-defined]
            self._ctx.term()  # type: ignore[attr-defined]

    def __enter__(self) -> "DepthPublisher":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
