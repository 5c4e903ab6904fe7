"""Cross an obstacle field to the goal plane x = x_g (thesis sections 5.3, 5.4).

Take off, fly to the start point, then hand control to the planner the mission
names (``planner.kind``: the hybrid automaton of chapter 4, or the APF baseline of
section 5.5) behind :class:`app.planning.protocol.Planner`: on every step it gets
the latest telemetry, depth frame and queue end and returns a checked patch that
is queued as it is. When the planner reports SUCCESS (goal plane reached at rest)
the vehicle hovers and lands; STUCK (thesis Fig. 5.13) hovers and lands too.

Each patch is queued as checked, but sent with the acceleration feed-forward that
makes PX4's position loop fly it (:func:`app.planning.loop.feedforward`, on the
prior :class:`~app.planning.loop.LoopModel` of PX4's default gains): without it the
flown path lags the checked one by about 0.4 s and cuts the inside of every turn,
the tenths of a metre that decide a graze. The planner plans on from the queued
end as planned (its acceleration, not the feed-forward's).

The report carries the outcome, the time from the planner's start to the goal,
the flown path length, the number of mode switches and the stability-check values
``V_1(x_s) - V_2(x_s)`` of every switch (eq. 4.13).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from typing import Any

import numpy as np

from app.config import ObstacleFieldMission
from app.missions.base import (
    Command,
    Event,
    Observation,
    Outcome,
    Phase,
    PhasedMission,
    Queue,
    RunResult,
    min_jerk_trajectory,
    move_duration_s,
)
from app.perception.camera import CameraModel
from app.planning import Goal, make_planner
from app.planning.hybrid import AimTurned, BackedOut, RoutePlanned, TurnInPlace, YawScan
from app.planning.loop import LoopModel, feedforward
from app.planning.protocol import CollisionPredicted, GoalReached, ModeSwitch, Outcome as PlannerOutcome, PatchDiscarded, Stuck
from app.planning.trajectory import Trajectory, TrajectorySample, same_point

__all__ = ["ObstacleField", "ObstacleFieldState"]

SETTLE_S = 1.0  # hover at the start before the planner takes over


@dataclass(frozen=True, eq=False)
class ObstacleFieldState:
    """Inner state: the planner's state and the bookkeeping of the report."""

    to_start_end_s: float = 0.0
    planner_state: Any = None
    planner_t0_s: float = math.nan
    goal_t_s: float = math.nan
    mode_switches: int = 0
    stability_checks: tuple[float, ...] = ()
    predicted_collisions: int = 0
    discarded_patches: int = 0
    patches: int = 0
    stuck_reason: str | None = None
    planned_end: TrajectorySample | None = None


# the farthest the vehicle may arm from the start, across the ground, metres
START_OFFSET_MAX_M = 2.0


class ObstacleField(PhasedMission[ObstacleFieldState]):
    """The obstacle-field mission (see the module docstring)."""

    def __init__(self, cfg: ObstacleFieldMission, planner: Any | None = None) -> None:
        super().__init__(cfg.takeoff_altitude_m, cfg.timeout_s, cfg.planner.t_s_s)
        self.cfg = cfg
        self.goal = Goal.from_mission(cfg)
        self.start_W = np.array([cfg.start_W_m[0], cfg.start_W_m[1], cfg.cruise_altitude_m])
        self.planner = planner if planner is not None else make_planner(
            cfg.planner, CameraModel.from_config(cfg.vehicle.camera), cfg.vehicle.shield
        )
        # PX4's default gains, and the drag the plans were budgeted against
        self.loop = LoopModel(drag_per_s=cfg.planner.limits.drag_per_s)

    def preflight(self, obs: Observation) -> str | None:
        """Refuse to arm farther than :data:`START_OFFSET_MAX_M` from the start, across the ground.

        The climb and the move to the start are not checked against depth: they are
        meant to be the short way up at the start. The start is in the autopilot's
        local frame, whose origin is where its estimator started (PX4: where it
        booted, kept until it restarts), so a vehicle flown before, or placed
        elsewhere, would cross the field blind to reach it.
        """
        d = float(np.hypot(*(np.asarray(obs.vehicle.p_W[:2], dtype=float) - self.start_W[:2])))
        if d <= START_OFFSET_MAX_M:
            return None
        x, y = (float(c) for c in obs.vehicle.p_W[:2])
        return (
            f"the vehicle is {d:.1f} m from the mission's start ({self.start_W[0]:g}, {self.start_W[1]:g}) "
            f"at ({x:.1f}, {y:.1f}); the way there is not checked, so it must arm within "
            f"{START_OFFSET_MAX_M:g} m of it: the mission's coordinates are the autopilot's local frame "
            "(PX4: its origin is where it booted), so place the vehicle there, restart the autopilot, "
            "or set start_W_m to where it is"
        )

    def _send(self, traj: Trajectory) -> Trajectory:
        """What is queued for ``traj``: itself, with the feed-forward when compensating."""
        if not self.cfg.lag_compensation:
            return traj
        return feedforward(traj, self.loop, self.cfg.planner.limits.j_max_m_s3)

    @staticmethod
    def _plan_from(st: ObstacleFieldState, queue_end: TrajectorySample | None) -> TrajectorySample | None:
        """The queued end as planned: the last patch's own end sample when it is still the end."""
        pe = st.planned_end
        if queue_end is None or pe is None:
            return queue_end
        if abs(float(queue_end.t_s) - pe.t_s) < 1e-6 and same_point(queue_end.p_W, pe.p_W, 1e-9):
            return pe
        return queue_end

    def begin(self, obs: Observation) -> tuple[ObstacleFieldState, tuple[Command, ...]]:
        p_h = np.asarray(obs.vehicle.p_W, dtype=float)
        lim = self.cfg.planner.limits
        dur = move_duration_s(float(np.linalg.norm(self.start_W - p_h)), lim.v_max_m_s, lim.a_max_m_s2)
        # the turn to face +x within the planner's yaw rate: the quintic's peak rate is
        # 1.875 times the mean (an autopilot that booted facing elsewhere would still be
        # turning when the planner starts, its camera looking away)
        yaw = float(obs.vehicle.yaw_rad)
        turn = abs(math.atan2(math.sin(yaw), math.cos(yaw)))
        dur = max(dur, 1.875 * turn / math.radians(self.cfg.planner.escape.yaw_rate_max_deg_s))
        move = min_jerk_trajectory(obs.t_s + self.t_s_s, p_h, self.start_W, dur, self.t_s_s, obs.vehicle.yaw_rad, 0.0)
        st = ObstacleFieldState(to_start_end_s=float(move.t_s[-1]) + SETTLE_S)
        return st, (Queue(self._send(move), replace=True), Event("obstacle_field", {"step": "to_start", "start_W": self.start_W.tolist()}))

    def run(
        self, st: ObstacleFieldState, obs: Observation
    ) -> tuple[ObstacleFieldState, tuple[Command, ...], Phase, RunResult | None]:
        if st.planner_state is None:
            if obs.t_s < st.to_start_end_s:
                return st, (), Phase.TO_START, None
            ps = self.planner.initial_state(obs.vehicle, self.goal)
            st = replace(st, planner_state=ps, planner_t0_s=obs.t_s)
            return st, (Event("obstacle_field", {"step": "planner", "planner": self.cfg.planner.kind.value}),), Phase.RUNNING, None

        ps, patch, events = self.planner.step(st.planner_state, obs.vehicle, obs.frame, self._plan_from(st, obs.queue_end))
        st = replace(st, planner_state=ps)
        cmds: list[Command] = []
        for ev in events:
            if isinstance(ev, ModeSwitch):
                st = replace(st, mode_switches=st.mode_switches + 1, stability_checks=st.stability_checks + (float(ev.delta_v),))
                cmds.append(
                    Event(
                        "mode_switch",
                        {
                            "source": ev.source.value,
                            "target": ev.target.value,
                            "x_s": ev.x_s,
                            "v_source": ev.v_source,
                            "v_target": ev.v_target,
                            "delta_v": ev.delta_v,
                            "reference_W": ev.reference_W,
                        },
                    )
                )
            elif isinstance(ev, CollisionPredicted):
                st = replace(st, predicted_collisions=st.predicted_collisions + 1)
                cmds.append(Event("collision_check", {"result": "collision", "mode": ev.mode.value, "index": ev.index, "q_W": ev.q_W, "flown": ev.flown}))
            elif isinstance(ev, PatchDiscarded):
                st = replace(st, discarded_patches=st.discarded_patches + 1)
                cmds.append(Event("patch_discarded", {"mode": ev.mode.value, "reason": ev.reason.value}))
            elif isinstance(ev, GoalReached):
                st = replace(st, goal_t_s=float(ev.stamp_s))
                cmds.append(Event("goal_reached", {"p_W": ev.p_W}))
            elif isinstance(ev, Stuck):
                st = replace(st, stuck_reason=ev.reason.value)
                cmds.append(Event("stuck", {"reason": ev.reason.value, "since_s": ev.since_s}))
            elif isinstance(ev, TurnInPlace):
                kind = "yaw_scan" if isinstance(ev, YawScan) else "face_turn"
                cmds.append(Event(kind, {"mode": ev.mode.value, "yaw_from_rad": ev.yaw_from_rad, "yaw_to_rad": ev.yaw_to_rad}))
            elif isinstance(ev, BackedOut):
                cmds.append(Event("backout", {"mode": ev.mode.value, "p_to_W": ev.p_to_W, "length_m": ev.length_m}))
            elif isinstance(ev, RoutePlanned):
                cmds.append(Event("route", {"aim_W": ev.aim_W, "length_m": ev.length_m, "direct": ev.direct}))
            elif isinstance(ev, AimTurned):
                cmds.append(Event("aim_turned", {"mode": ev.mode.value, "angle_deg": ev.angle_deg, "aim_W": ev.aim_W}))
        if patch is not None:
            st = replace(st, patches=st.patches + 1, planned_end=patch.end())
            cmds.append(Queue(self._send(patch), replace=True))
        outcome = ps.outcome
        if outcome is PlannerOutcome.SUCCESS:
            if math.isnan(st.goal_t_s):
                st = replace(st, goal_t_s=obs.t_s)
            return st, tuple(cmds), Phase.RUNNING, RunResult(Outcome.SUCCESS, {})
        if outcome is PlannerOutcome.STUCK:
            return st, tuple(cmds), Phase.RUNNING, RunResult(Outcome.STUCK, {"reason": f"planner stuck: {st.stuck_reason}"})
        return st, tuple(cmds), Phase.RUNNING, None

    def progress(self, inner: ObstacleFieldState, obs: Observation) -> str:
        mode = getattr(getattr(inner.planner_state, "mode", None), "value", "-")
        to_go_m = self.cfg.goal_x_m - float(obs.vehicle.p_W[0])
        return f"planner={mode} to_goal={to_go_m:5.1f} m switches={inner.mode_switches}"

    def extra_report(self, inner: ObstacleFieldState | None) -> dict[str, Any]:
        out: dict[str, Any] = {"planner": self.cfg.planner.kind.value, "goal_x_m": self.cfg.goal_x_m}
        if inner is None:
            out.update(mode_switches=0, stability_checks=[], time_to_goal_s=None)
            return out
        out["mode_switches"] = inner.mode_switches
        out["stability_checks"] = [round(v, 4) for v in inner.stability_checks]
        out["stability_ok"] = all(v >= 0 for v in inner.stability_checks)
        out["time_to_goal_s"] = None if math.isnan(inner.goal_t_s) else round(inner.goal_t_s - inner.planner_t0_s, 3)
        out["predicted_collisions"] = inner.predicted_collisions
        out["discarded_patches"] = inner.discarded_patches
        out["patches"] = inner.patches
        out["lag_compensation"] = self.cfg.lag_compensation
        return out
