"""Artificial-potential-field baseline (thesis section 5.5) behind the planner protocol.

The potential is the classic attractive + repulsive pair (Khatib 1986)::

    U_att(p) = zeta / 2 |p - p_g|^2
    U_rep(p) = sum_i eta / 2 (1 / rho_i - 1 / rho_0)^2   for rho_i = |p - o_i| < rho_0

and its force ``F = -grad U`` is::

    F = zeta (p_g - p) + sum_i eta (1 / rho_i - 1 / rho_0) / rho_i^2 (p - o_i) / rho_i

The obstacle points o_i come from the depth image: it is cut into a grid of cells and
each cell contributes the point of its nearest valid return (so a big obstacle, which
fills many cells, pushes harder than a thin one). Waypoints are produced at
``waypoint_rate_hz`` (2 Hz as in the thesis) by one gradient-descent step from the
planned position, ``w = p + clip(F, step_m)`` (F in metres for a unit step gain, so
near the goal the step is exactly ``zeta (p_g - p)``).

Each waypoint is flown like a position setpoint: the ESCAPE-law LQR (the stiff one,
whose position gain is close to PX4's ``MPC_XY_P``) is rolled toward it for one
waypoint period plus ``T_safety``, with the limits, collision-checked like the
hybrid planner's patches, and the first waypoint period is kept. APF has local
minima (a wall straight across the path): the stuck detector reports them.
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

# the depth image is cut into this many cells across (rows follow the aspect ratio);
# 32 x 18 at 16:9 keeps the force cheap and still resolves a 0.2 m pole at 3 m
_CELLS_ACROSS = 32


def obstacle_points_W(frame: DepthFrame, cells_across: int = _CELLS_ACROSS) -> NDArray[np.float64]:
    """Nearest valid return of each image cell, as points in F_W.

    Parameters
    ----------
    frame : DepthFrame
        Depth (optical z, metres) and the pose at capture.
    cells_across : int
        Cells along the image width; cells are square in pixels.

    Returns
    -------
    (M, 3) ndarray
        Obstacle points in F_W, metres; cells without a valid return (holes, nothing
        within ``max_range_m``) give none.
    """
    cam = frame.camera
    d = np.asarray(frame.depth_m, dtype=np.float32)
    h, w = d.shape
    c = max(1, w // max(1, int(cells_across)))
    hb, wb = h // c, w // c
    if hb == 0 or wb == 0:
        raise PlanningError(f"depth image {w}x{h} is smaller than one APF cell of {c} px")
    with np.errstate(invalid="ignore"):
        valid = np.isfinite(d) & (d >= cam.min_range_m) & (d <= cam.max_range_m)
    work = np.where(valid, d, np.inf)[: hb * c, : wb * c].reshape(hb, c, wb, c)
    flat = work.transpose(0, 2, 1, 3).reshape(hb, wb, c * c)
    k = np.argmin(flat, axis=2)
    z = np.take_along_axis(flat, k[..., None], axis=2)[..., 0]
    ii = (np.arange(hb)[:, None] * c + k // c).astype(float)
    jj = (np.arange(wb)[None, :] * c + k % c).astype(float)
    ok = np.isfinite(z)
    z, ii, jj = z[ok].astype(float), ii[ok], jj[ok]
    p_C = np.stack([(jj - cam.cx_px) / cam.fx_px * z, (ii - cam.cy_px) / cam.fy_px * z, z], axis=1)
    R_WC, p_WC_W = cam.camera_pose_W(frame.R_WB, frame.p_WB_W)
    return p_C @ R_WC.T + p_WC_W


def apf_force(
    p_W: NDArray[np.float64],
    goal_W: NDArray[np.float64],
    obstacles_W: NDArray[np.float64],
    zeta: float,
    eta: float,
    rho_0_m: float,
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

    Returns
    -------
    F_att, F_rep : (3,) ndarray
    """
    F_att = zeta * (goal_W - p_W)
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
        ``cfg.apf`` gives zeta, eta, rho_0, the rate and the step.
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

    def at_goal(self, goal: Goal, p_W: NDArray[np.float64], v_W: NDArray[np.float64]) -> bool:
        """On the goal plane x = x_g at about zero velocity (as the hybrid's DONE guard)."""
        return bool(
            abs(p_W[0] - goal.x_m) <= self.cfg.goal_tolerance_m
            and np.linalg.norm(v_W) <= self.cfg.stop_speed_m_s
        )

    def waypoint(self, p_W: NDArray[np.float64], goal: Goal, frame: DepthFrame) -> NDArray[np.float64]:
        """The next waypoint from ``p_W`` (3,): one clipped gradient step, metres."""
        a = self.cfg.apf
        obstacles = obstacle_points_W(frame)
        F_att, F_rep = apf_force(p_W, goal.p_W, obstacles, a.zeta, a.eta, a.rho_0_m)
        F = F_att + F_rep
        n = float(np.linalg.norm(F))
        step = F if n <= a.step_m else F * (a.step_m / n)
        return p_W + step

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
            if t0 - now > self.cfg.replan_lead_s:
                return self._finish(replace(state, last_ok_s=now), now, None, events)
        else:
            t0, p0, v0 = now, p_veh, np.asarray(vehicle_state.v_W, dtype=float)

        if self.at_goal(state.goal, p0, v0):
            events.append(GoalReached(now, p0.copy()))
            return replace(state, mode=Mode.DONE, outcome=Outcome.SUCCESS), None, tuple(events)
        if frame is None:
            events.append(PatchDiscarded(now, Mode.GOAL, DiscardReason.NO_FRAME))
            return self._finish(state, now, None, events)

        w = self.waypoint(p0, state.goal, frame)
        rollout = self.engine.rollout(LawMode.ESCAPE, t0, p0, v0, w, self.n_total)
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
