"""Obstacle-field mission: the planner slot, mode switches, stability checks, outcomes.

The planner here is a scripted stand-in behind the Planner protocol (flies straight
to the goal plane, reports one GOAL->ESCAPE->GOAL pair of switches): the mission's
own logic is under test, not the hybrid planner's.
"""

from __future__ import annotations

from dataclasses import dataclass, replace

import numpy as np
import pytest

from app.config import ObstacleFieldMission, PlannerKind, load_mission
from app.missions import make_mission
from app.missions.base import Arm, Finish, Observation, Outcome, Phase, StartOffboard, Takeoff
from app.missions.obstacle_field import START_OFFSET_MAX_M, ObstacleField
from app.planning import ApfPlanner, HybridPlanner
from app.planning.hybrid import AimTurned
from app.planning.protocol import Mode, ModeSwitch, Outcome as POutcome, Stuck, StuckReason
from app.planning.trajectory import Trajectory
from app.state import FlightMode, LandedState, VehicleState
from test_mission_figure_eight import fly


@dataclass(frozen=True)
class _S:
    outcome: POutcome = POutcome.RUNNING
    switched: int = 0
    t0: float = 0.0


class ScriptedPlanner:
    """Queues 1 s straight patches at 1 m/s toward x_g; two switches on the way."""

    def __init__(self, goal_x_m: float, stuck_at_x_m: float | None = None) -> None:
        self.goal_x_m = goal_x_m
        self.stuck_at_x_m = stuck_at_x_m

    def initial_state(self, vehicle_state, goal):
        return _S(t0=vehicle_state.stamp_s)

    def step(self, state, vs, frame, queue_end):
        if state.outcome is not POutcome.RUNNING:
            return state, None, ()
        x = float(vs.p_W[0])
        events = ()
        if state.switched < 2 and x > 2.0 + 2.0 * state.switched:
            src, dst = (Mode.GOAL, Mode.ESCAPE) if state.switched == 0 else (Mode.ESCAPE, Mode.GOAL)
            events = (ModeSwitch(vs.stamp_s, src, dst, np.zeros(6), 3.0, 1.0 + state.switched, 2.0 - state.switched, np.zeros(3)),)
            state = replace(state, switched=state.switched + 1)
        if self.stuck_at_x_m is not None and x > self.stuck_at_x_m:
            return replace(state, outcome=POutcome.STUCK), None, (Stuck(vs.stamp_s, StuckReason.NO_PROGRESS, vs.stamp_s),)
        if abs(x - self.goal_x_m) < 0.3 and np.linalg.norm(vs.v_W) < 0.2:
            return replace(state, outcome=POutcome.SUCCESS), None, events
        if queue_end is not None and queue_end.t_s - vs.stamp_s > 0.5:
            return state, None, events
        start = queue_end if queue_end is not None else None
        p0 = np.asarray(start.p_W if start is not None else vs.p_W, dtype=float)
        t0 = (start.t_s if start is not None else vs.stamp_s) + 0.02
        n = 50
        t = t0 + 0.02 * np.arange(n)
        remaining = self.goal_x_m - p0[0]
        speed = float(np.clip(remaining, 0.0, 1.0))
        p = p0 + np.outer(np.arange(1, n + 1) * 0.02 * speed, [1.0, 0.0, 0.0])
        v = np.tile([speed, 0.0, 0.0], (n, 1))
        return state, Trajectory(t, p, v, np.zeros((n, 3)), np.zeros(n)), events


def _cfg(**kw) -> ObstacleFieldMission:
    return ObstacleFieldMission(mission="obstacle_field", goal_x_m=8.0, takeoff_altitude_m=1.5, **kw)


def test_reaching_the_goal_plane_reports_switches_and_stability_checks():
    cfg = _cfg()
    finish, _, log = fly(ObstacleField(cfg, planner=ScriptedPlanner(cfg.goal_x_m)), t_max_s=60.0)
    assert finish is not None and finish.outcome is Outcome.SUCCESS
    r = finish.report
    assert r["mode_switches"] == 2
    assert r["stability_checks"] == [2.0, 1.0] and r["stability_ok"] is True
    assert 6.0 < r["time_to_goal_s"] < 20.0
    # climb, crossing and descent, plus PX4's overshoot of the plane and back (the
    # scripted patches step the speed, which no loop follows exactly)
    assert 1.5 + 8.0 + 1.5 - 0.3 <= r["path_length_m"] <= 1.5 + 8.0 + 1.5 + 2.0
    assert 7.7 <= max(p[0] for p in log["p"]) <= 9.0  # reached the plane (PX4 overshoots a little)
    assert [e[2]["target"] for e in log["events"] if e[1] == "mode_switch"] == ["escape", "goal"]


class _TurningPlanner(ScriptedPlanner):
    """The scripted flight, reporting one turned aim on its way."""

    def step(self, state, vs, frame, queue_end):
        state, patch, events = super().step(state, vs, frame, queue_end)
        if float(vs.p_W[0]) > 1.0 and not getattr(self, "_turned", False):
            self._turned = True
            events = events + (AimTurned(vs.stamp_s, Mode.GOAL, -30.0, np.array([9.0, -4.0, 1.5])),)
        return state, patch, events


def test_a_turned_aim_is_logged_with_its_angle_and_aim():
    cfg = _cfg()
    finish, _, log = fly(ObstacleField(cfg, planner=_TurningPlanner(cfg.goal_x_m)), t_max_s=60.0)
    assert finish is not None and finish.outcome is Outcome.SUCCESS
    (turn,) = [e[2] for e in log["events"] if e[1] == "aim_turned"]
    assert turn["mode"] == "goal" and turn["angle_deg"] == -30.0
    np.testing.assert_array_equal(turn["aim_W"], [9.0, -4.0, 1.5])


def test_a_stuck_planner_ends_in_stuck_after_landing():
    cfg = _cfg()
    finish, _, log = fly(ObstacleField(cfg, planner=ScriptedPlanner(cfg.goal_x_m, stuck_at_x_m=3.0)), t_max_s=60.0)
    assert finish is not None and finish.outcome is Outcome.STUCK
    assert "no_progress" in finish.report["reason"]
    assert log["p"][-1][2] < 0.3  # it landed before finishing


@pytest.mark.parametrize("kind, cls", [(PlannerKind.HYBRID, HybridPlanner), (PlannerKind.APF, ApfPlanner)])
def test_the_planner_is_the_one_the_mission_names(kind, cls):
    cfg = load_mission("missions/obstacle_field.yaml")
    cfg = cfg.model_copy(update={"planner": cfg.planner.model_copy(update={"kind": kind})})
    assert isinstance(make_mission(cfg).planner, cls)


def test_obstacle_field_yaml_straight_line_to_the_goal_collides():
    from app.sim.world import World

    cfg = load_mission("missions/obstacle_field.yaml")
    world = World.from_config(cfg.world, cfg.start_W_m, (cfg.goal_x_m, cfg.goal_y_m, cfg.cruise_altitude_m))
    start = np.array([cfg.start_W_m[0], cfg.start_W_m[1], cfg.cruise_altitude_m])
    goal = np.array([cfg.goal_x_m, cfg.goal_y_m, cfg.cruise_altitude_m])
    assert not world.segment_clear(start, goal, cfg.vehicle.body_radius_m)


def test_progress_line_names_the_planner_mode_and_the_distance_to_go() -> None:
    from app.missions.base import FlightState, Observation, Phase
    from app.missions.obstacle_field import ObstacleField, ObstacleFieldState
    from app.state import VehicleState

    cfg = ObstacleFieldMission(mission="obstacle_field", goal_x_m=20.0)
    mission = ObstacleField(cfg)
    obs = Observation(t_s=1.0, vehicle=VehicleState(stamp_s=1.0, p_W=np.array([4.5, 0.0, 1.5])))
    assert mission.describe(FlightState(phase=Phase.TAKEOFF), obs) == ""
    line = mission.describe(FlightState(phase=Phase.RUNNING, inner=ObstacleFieldState()), obs)
    assert "to_goal= 15.5 m" in line


def _obs(t, p, armed=False, mode=FlightMode.READY, landed=LandedState.ON_GROUND, v=(0.0, 0.0, 0.0)):
    vs = VehicleState(stamp_s=t, p_W=np.array(p, dtype=float), v_W=np.array(v, dtype=float), armed=armed,
                      flight_mode=mode, landed_state=landed, link_up=True)
    return Observation(t, vs, None, None, 0.0)


def test_a_vehicle_far_from_the_start_is_not_armed():
    # the autopilot's local origin is where it booted: after a first flight the
    # vehicle stands at the goal, and the way back to the start would be flown blind
    mission = ObstacleField(_cfg(), planner=ScriptedPlanner(8.0))
    state, cmds = mission.step(mission.initial_state(), _obs(0.0, (8.4, 0.3, 0.0)))
    assert not any(isinstance(c, Arm) for c in cmds)
    finish = next(c for c in cmds if isinstance(c, Finish))
    assert finish.outcome is Outcome.ERROR
    assert "8.4 m from the mission's start (0, 0)" in finish.report["reason"]
    assert state.phase is Phase.DONE
    # within START_OFFSET_MAX_M of it, it arms
    mission = ObstacleField(_cfg(), planner=ScriptedPlanner(8.0))
    _, cmds = mission.step(mission.initial_state(), _obs(0.0, (START_OFFSET_MAX_M - 0.1, 0.0, 0.0)))
    assert any(isinstance(c, Arm) for c in cmds)


def test_takeoff_is_judged_from_the_ground_where_the_vehicle_armed():
    # a local frame whose ground is 0.6 m below z = 0 (the estimator's origin higher
    # up): 1.5 m above that ground is z = 0.9, which is the takeoff reached
    mission = ObstacleField(_cfg(), planner=ScriptedPlanner(8.0))
    ground = -0.6
    state, cmds = mission.step(mission.initial_state(), _obs(0.0, (0.0, 0.0, ground)))
    assert any(isinstance(c, Arm) for c in cmds)
    state, cmds = mission.step(state, _obs(0.1, (0.0, 0.0, ground), armed=True))
    assert any(isinstance(c, Takeoff) for c in cmds) and state.phase is Phase.TAKEOFF
    state, cmds = mission.step(state, _obs(1.0, (0.0, 0.0, 0.3), armed=True, mode=FlightMode.TAKEOFF, landed=LandedState.IN_AIR))
    assert state.phase is Phase.TAKEOFF  # 0.9 m up: not yet
    state, cmds = mission.step(state, _obs(3.0, (0.0, 0.0, 0.9), armed=True, mode=FlightMode.HOLD, landed=LandedState.IN_AIR))
    assert state.phase is Phase.TO_START and any(isinstance(c, StartOffboard) for c in cmds)


def test_the_move_to_the_start_turns_no_faster_than_the_planners_yaw_rate():
    # an autopilot that booted facing south-west: the camera must face +x when planning starts
    mission = ObstacleField(_cfg(), planner=ScriptedPlanner(8.0))
    vs = VehicleState(stamp_s=5.0, p_W=np.array([0.0, 0.0, 1.5]), v_W=np.zeros(3), armed=True, flight_mode=FlightMode.OFFBOARD,
                      landed_state=LandedState.IN_AIR, link_up=True, R_WB=_yawed(3.0))
    _, cmds = mission.begin(Observation(5.0, vs, None, None, 0.0))
    move = next(c for c in cmds if hasattr(c, "trajectory")).trajectory
    rate = np.abs(np.diff(np.unwrap(move.yaw_rad))) / np.diff(move.t_s)
    assert float(move.yaw_rad[-1]) == pytest.approx(0.0, abs=1e-9)
    assert rate.max() <= np.radians(_cfg().planner.escape.yaw_rate_max_deg_s) * 1.01


def _yawed(psi: float) -> np.ndarray:
    c, s = np.cos(psi), np.sin(psi)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])
