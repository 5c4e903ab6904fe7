"""Artificial-potential-field baseline (thesis section 5.5) behind the planner protocol.

The potential is the standard attractive + repulsive pair (Khatib 1986; Latombe 1991,
with the conic attraction of Choset et al., *Principles of Robot Motion*, 4.1)::

    U_att(p) = zeta / 2 |p - p_g|^2                          for |p - p_g| <= d*
             = d* zeta |p - p_g| - zeta / 2 d*^2             beyond
    U_rep(p) = sum_i eta / 2 (1 / rho_i - 1 / rho_0)^2       for rho_i = |p - o_i| < rho_0

and its force ``F = -grad U`` is::

    F_att = zeta (p_g - p)                 (|p - p_g| <= d*)
          = d* zeta (p_g - p) / |p_g - p|  (beyond: bounded, so a far goal does not
                                            drown the repulsion, as the quadratic
                                            form, 20 times stronger at 20 m, does)
    F_rep = sum_i eta (1 / rho_i - 1 / rho_0) / rho_i^2 (p - o_i) / rho_i

The obstacle points o_i come from the depth image, in F_W: it is cut into columns and
each column gives the horizontally nearest return within a band of altitude about
the vehicle (a laser scan at the flight level; the ground and what is above or below
the shield do not push). The repulsion acts in the horizontal plane: the obstacles of
the fields flown are vertical, and altitude is the attraction's.

Waypoints are produced at ``waypoint_rate_hz`` (2 Hz as in the thesis): ``step_m``
ahead of the planned position along the force direction (far enough to be in the
camera's view beyond the near field of :func:`app.perception.collision.near_field_depth_m`),
not beyond the goal plane, and never farther than the aim point. The vehicle does not
yaw, so a direction the forward camera cannot check is turned back, on its own side,
until the waypoint is within ``max_heading_deg`` of the camera axis as seen from the
vehicle at capture (from rest, a rollout more than about 23 deg off the axis leaves
the view beside the near field). That includes a force pointing back from an obstacle
ahead, APF's local minimum: whether the turned way is free is the collision check's
to say.

Each waypoint is flown like a position setpoint: the ESCAPE-law LQR (the stiff one,
whose position gain is close to PX4's ``MPC_XY_P``) is rolled toward it for one
waypoint period plus ``T_safety``, with the limits, collision-checked like the
hybrid planner's patches (:func:`app.planning.patches.check_rollout`, with its
near-field rule), and the first waypoint period is kept. APF has local minima
(a wall straight across the path, a pocket): the stuck detector reports them.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray

from app.config import PlannerConfig, ShieldConfig
from app.errors import PlanningError
from app.perception.camera import CameraModel, DepthFrame
from app.perception.collision import CollisionChecker, CollisionState
from app.planning.lqr import LawMode, design
from app.planning.patches import RolloutEngine, check_rollout, horizon_steps
from app.planning.protocol import (
    CollisionPredicted,
    DiscardReason,
    Event,
    Goal,
    GoalReached,
    Mode,
    Outcome,
    PatchDiscarded,
    Stuck,
    stuck_reason,
)
from app.planning.trajectory import Trajectory, TrajectorySample
from app.state import VehicleState

__all__ = ["ApfState", "ApfPlanner", "obstacle_points_W", "apf_force"]

# the depth image is cut into this many columns (2.8 deg each over a 90 deg field of
# view): a 0.2 m pole at 2.5 m still spans two, and the scan stays cheap
_COLUMNS = 32
_ROW_STRIDE = 2


def obstacle_points_W(
    frame: DepthFrame, z_W_m: float, band_m: float, columns: int = _COLUMNS
) -> NDArray[np.float64]:
    """A scan at the flight level: per image column, the nearest return within a band of altitude.

    Parameters
    ----------
    frame : DepthFrame
        Depth (optical z, metres) and the pose at capture.
    z_W_m : float
        Altitude the band is centred on (the vehicle's), metres in F_W.
    band_m : float
        Half height of the band, metres: returns with ``|z - z_W_m| > band_m`` (the
        ground, anything the shield passes over or under) are ignored.
    columns : int
        Number of image columns (each ``width // columns`` pixels wide).

    Returns
    -------
    (M, 3) ndarray
        For each column with a valid return in the band (within ``[min_range_m,
        max_range_m]``), the one horizontally nearest the camera, metres in F_W.
        M <= ``columns``.
    """
    if not (math.isfinite(z_W_m) and band_m > 0):
        raise PlanningError(f"z_W_m must be finite and band_m > 0, got {z_W_m!r}, {band_m!r}")
    cam = frame.camera
    # every other row: a scan needs the columns, and the band spans many rows
    d = np.asarray(frame.depth_m, dtype=np.float64)[::_ROW_STRIDE]
    h, w = d.shape
    c = w // max(1, int(columns))
    if c == 0:
        raise PlanningError(f"depth image {w} px wide is narrower than {columns} APF columns")
    nb = w // c
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d >= cam.min_range_m) & (d <= cam.max_range_m)
    d = np.where(valid, d, 0.0)
    R_WC, p_WC_W = cam.camera_pose_W(frame.R_WB, frame.p_WB_W)
    rays_C = cam.pixel_rays()[::_ROW_STRIDE]  # (h, W, 3), optical z = 1: the point is D ray
    # world offsets from the camera, one component at a time (cheaper than the full product)
    dx, dy, dz = (d * (rays_C @ R_WC[i]) for i in range(3))
    ok = valid & (np.abs(p_WC_W[2] + dz - z_W_m) <= band_m)
    r2 = np.where(ok, dx * dx + dy * dy, np.inf)
    # nearest per column: pixels of a column block side by side, then one argmin
    blocks = r2[:, : nb * c].reshape(h, nb, c).transpose(1, 0, 2).reshape(nb, h * c)
    k = np.argmin(blocks, axis=1)
    hit = np.isfinite(blocks[np.arange(nb), k])
    rows, cols = (k // c)[hit], (np.arange(nb) * c + k % c)[hit]
    return p_WC_W + np.stack([dx[rows, cols], dy[rows, cols], dz[rows, cols]], axis=1)


def apf_force(
    p_W: NDArray[np.float64],
    goal_W: NDArray[np.float64],
    obstacles_W: NDArray[np.float64],
    zeta: float,
    eta: float,
    rho_0_m: float,
    d_star_m: float = math.inf,
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Attractive and repulsive forces ``-grad U`` at ``p_W``.

    Parameters
    ----------
    p_W : (3,) ndarray
        Where to evaluate, metres in F_W.
    goal_W : (3,) ndarray
        Goal point, metres.
    obstacles_W : (M, 3) ndarray
        Obstacle points, metres.
    zeta, eta : float
        Attractive and repulsive gains.
    rho_0_m : float
        Influence distance of the repulsion, metres.
    d_star_m : float
        Distance to the goal beyond which the attraction is conic (constant magnitude
        ``zeta d_star``); ``inf`` keeps it quadratic everywhere.

    Returns
    -------
    F_att, F_rep : (3,) ndarray
    """
    to_goal = goal_W - p_W
    dist = float(np.linalg.norm(to_goal))
    F_att = zeta * to_goal if dist <= d_star_m else (zeta * d_star_m / dist) * to_goal
    diff = p_W[None, :] - obstacles_W
    rho = np.linalg.norm(diff, axis=1)
    near = (rho < rho_0_m) & (rho > 1e-6)
    if not near.any():
        return F_att, np.zeros(3)
    r = rho[near]
    mag = eta * (1.0 / r - 1.0 / rho_0_m) / r**2
    F_rep = (mag[:, None] * diff[near] / r[:, None]).sum(axis=0)
    return F_att, F_rep


@dataclass(frozen=True, eq=False)
class ApfState:
    """State of the APF baseline.

    Attributes
    ----------
    mode : Mode
        GOAL until the goal plane is reached at rest, then DONE.
    goal : Goal
    outcome : Outcome
    waypoint_W : (3,) ndarray or None
        The last waypoint, metres.
    last_ok_s, best_distance_m, last_progress_s : float
        Stuck bookkeeping, as in :class:`app.planning.hybrid.HybridState`.
    """

    mode: Mode
    goal: Goal
    outcome: Outcome
    waypoint_W: NDArray[np.float64] | None
    last_ok_s: float
    best_distance_m: float
    last_progress_s: float


class ApfPlanner:
    """APF waypoints at ``waypoint_rate_hz`` (implements ``Planner``).

    Parameters
    ----------
    cfg : PlannerConfig
        ``cfg.apf`` gives zeta, eta, rho_0, d*, the rate, the step and the heading limit.
    camera : CameraModel
    shield : ShieldConfig
    yaw_rad : float
        Heading of every segment in F_W (0: camera toward +x).
    """

    def __init__(
        self, cfg: PlannerConfig, camera: CameraModel, shield: ShieldConfig, yaw_rad: float = 0.0
    ) -> None:
        if not math.isfinite(yaw_rad):
            raise PlanningError(f"yaw_rad must be finite, got {yaw_rad!r}")
        self.cfg = cfg
        self.engine = RolloutEngine(cfg, design(cfg))
        self.checker = CollisionChecker(camera, shield)
        self.yaw_rad = float(yaw_rad)
        self.n_waypoint = horizon_steps(1.0 / cfg.apf.waypoint_rate_hz, cfg.t_s_s)
        self.n_total = self.n_waypoint + self.engine.n_safety
        # scan band: what the shield (half height psi_z) could hit, with as much again
        self.band_m = 2.0 * shield.psi_z_m

    def at_goal(self, goal: Goal, p_W: NDArray[np.float64], v_W: NDArray[np.float64]) -> bool:
        """On or past the goal plane x = x_g at about zero velocity (as the hybrid's DONE guard)."""
        return bool(
            goal.reached(float(p_W[0]), self.cfg.goal_tolerance_m)
            and np.linalg.norm(v_W) <= self.cfg.stop_speed_m_s
        )

    def force(self, p_W: NDArray[np.float64], goal: Goal, frame: DepthFrame) -> NDArray[np.float64]:
        """APF force at ``p_W`` (3,) from the flight-level scan of ``frame``, F_W.

        The scan points are put at the altitude of ``p_W``, so the repulsion is
        horizontal (see the module docstring).
        """
        a = self.cfg.apf
        obstacles = obstacle_points_W(frame, float(p_W[2]), self.band_m)
        obstacles[:, 2] = p_W[2]
        F_att, F_rep = apf_force(p_W, goal.p_W, obstacles, a.zeta, a.eta, a.rho_0_m, a.d_star_m)
        return F_att + F_rep

    def waypoint(self, p_W: NDArray[np.float64], goal: Goal, frame: DepthFrame) -> NDArray[np.float64]:
        """The next waypoint from ``p_W`` (3,), metres in F_W.

        ``step_m`` ahead along the force's horizontal direction (its vertical part is
        the force's), turned back if needed so that the waypoint is within
        ``max_heading_deg`` of the camera axis as seen from ``frame.p_WB_W`` (the
        vehicle at capture); no farther than the aim point and not beyond the goal
        plane.
        """
        a = self.cfg.apf
        F = self.force(p_W, goal, frame)
        rel = math.remainder(math.atan2(float(F[1]), float(F[0])) - self.yaw_rad, math.tau)
        side = 1.0 if rel >= 0.0 else -1.0
        edge = self._edge_heading_rad(p_W, frame.p_WB_W, side)
        heading = self.yaw_rad + side * min(abs(rel), edge)
        n_F = float(np.linalg.norm(F))
        # climb as the force says (only the attraction has a vertical part): a step
        # straight at the cruise altitude from a little above it would take the
        # shield out of the narrow vertical view just beyond the near field
        s_z = float(F[2]) / n_F if n_F > 0.0 else 0.0
        c_h = math.sqrt(max(0.0, 1.0 - s_z * s_z))
        u = np.array([c_h * math.cos(heading), c_h * math.sin(heading), s_z])
        length = min(a.step_m, float(np.linalg.norm(goal.p_W - p_W)))
        room_m = goal.x_m - float(p_W[0])
        if room_m <= 0.0:
            # past the goal plane and still moving (at rest there the goal test has
            # already fired): back onto it
            return np.array([goal.x_m, p_W[1], p_W[2]])
        if u[0] * length > room_m:
            length = room_m / u[0]
        return p_W + length * u

    def _edge_heading_rad(self, p_W: NDArray[np.float64], p_cam_W: NDArray[np.float64], side: float) -> float:
        """Largest heading off the camera axis, on ``side`` (+1 left, -1 right), of a step from ``p_W``.

        The waypoint ``step_m`` from ``p_W`` (3,) must lie within ``max_heading_deg``
        of the camera axis as seen from ``p_cam_W`` (3,), the vehicle when the frame
        was captured: from rest that is ``max_heading_deg`` itself, from a queued end
        ahead of the vehicle the step may turn more. Radians, in [0, pi/2).
        """
        lim = math.radians(self.cfg.apf.max_heading_deg)
        c, s = math.cos(self.yaw_rad), math.sin(self.yaw_rad)
        dx, dy = float(p_W[0] - p_cam_W[0]), float(p_W[1] - p_cam_W[1])
        # the start in camera-axis coordinates, mirrored so that ``side`` is +y
        ox, oy = c * dx + s * dy, side * (-s * dx + c * dy)
        ex, ey = math.cos(lim), math.sin(lim)
        # where the edge ray t (ex, ey) from the vehicle meets the circle of step_m about the start
        eo = ex * ox + ey * oy
        disc = eo * eo - (ox * ox + oy * oy) + self.cfg.apf.step_m**2
        if disc < 0.0:
            return lim
        t = eo + math.sqrt(disc)
        h = math.atan2(t * ey - oy, t * ex - ox)
        return float(min(max(h, 0.0), 0.5 * math.pi - 1e-3))

    def initial_state(self, vehicle_state: VehicleState, goal: Goal) -> ApfState:
        now = float(vehicle_state.stamp_s)
        p = np.asarray(vehicle_state.p_W, dtype=float)
        if p.shape != (3,) or not np.all(np.isfinite(p)):
            raise PlanningError(f"vehicle_state.p_W must be a finite 3-vector, got {p!r}")
        return ApfState(
            mode=Mode.GOAL,
            goal=goal,
            outcome=Outcome.RUNNING,
            waypoint_W=None,
            last_ok_s=now,
            best_distance_m=float(np.linalg.norm(goal.p_W - p)),
            last_progress_s=now,
        )

    def step(
        self,
        state: ApfState,
        vehicle_state: VehicleState,
        frame: DepthFrame | None,
        queue_end: TrajectorySample | None,
    ) -> tuple[ApfState, Trajectory | None, tuple[Event, ...]]:
        """One planning cycle (see :class:`app.planning.protocol.Planner`)."""
        if state.outcome is not Outcome.RUNNING:
            return state, None, ()
        now = float(vehicle_state.stamp_s)
        p_veh = np.asarray(vehicle_state.p_W, dtype=float)
        if not (math.isfinite(now) and p_veh.shape == (3,) and np.all(np.isfinite(p_veh))):
            raise PlanningError("vehicle_state must have a finite stamp_s and p_W")
        events: list[Event] = []
        dist = float(np.linalg.norm(state.goal.p_W - p_veh))
        if dist <= state.best_distance_m - self.cfg.goal_tolerance_m:
            state = replace(state, best_distance_m=dist, last_progress_s=now)

        if queue_end is not None and queue_end.t_s >= now - self.cfg.t_s_s:
            t0, p0, v0 = float(queue_end.t_s), np.asarray(queue_end.p_W, float), np.asarray(queue_end.v_W, float)
            a0: NDArray[np.float64] | None = np.asarray(queue_end.a_W, float)
            if t0 - now > self.cfg.replan_lead_s:
                return self._finish(replace(state, last_ok_s=now), now, None, events)
        else:
            t0, p0, v0 = now, p_veh, np.asarray(vehicle_state.v_W, dtype=float)
            a0 = np.zeros(3)  # from the vehicle: start from level, at j_max

        if self.at_goal(state.goal, p0, v0):
            events.append(GoalReached(now, p0.copy()))
            return replace(state, mode=Mode.DONE, outcome=Outcome.SUCCESS), None, tuple(events)
        if frame is None:
            events.append(PatchDiscarded(now, Mode.GOAL, DiscardReason.NO_FRAME))
            return self._finish(state, now, None, events)

        w = self.waypoint(p0, state.goal, frame)
        rollout = self.engine.rollout(LawMode.ESCAPE, t0, p0, v0, w, self.n_total, a0_W=a0)
        verdict = check_rollout(self.checker, frame, rollout)
        state = replace(state, waypoint_W=w)
        if verdict.state is CollisionState.OUT_OF_VIEW:
            events.append(PatchDiscarded(now, Mode.GOAL, DiscardReason.OUT_OF_VIEW))
            return self._finish(state, now, None, events)
        if verdict.state is CollisionState.COLLISION:
            assert verdict.index is not None
            events.append(CollisionPredicted(now, Mode.GOAL, verdict.index, rollout.p_W[verdict.index].copy()))
            events.append(PatchDiscarded(now, Mode.GOAL, DiscardReason.COLLISION))
            return self._finish(state, now, None, events)
        keep = self.n_waypoint
        for k in range(1, self.n_waypoint + 1):
            if self.at_goal(state.goal, rollout.p_W[k], rollout.v_W[k]):
                keep = k
                break
        patch = rollout.patch(keep, self.yaw_rad)
        return self._finish(replace(state, last_ok_s=now), now, patch, events)

    def _finish(
        self, state: ApfState, now: float, patch: Trajectory | None, events: list[Event]
    ) -> tuple[ApfState, Trajectory | None, tuple[Event, ...]]:
        found = stuck_reason(now, state.last_ok_s, state.last_progress_s, self.cfg.stuck_timeout_s)
        if found is None:
            return state, patch, tuple(events)
        events.append(Stuck(now, found[0], found[1]))
        return replace(state, outcome=Outcome.STUCK), None, tuple(events)
