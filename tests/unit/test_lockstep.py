"""The lockstep vehicle (PX4-like modes on simulated time) and the obstacle-field runner."""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import pytest

from app.config import BoxSpec, ObstacleFieldMission, WorldConfig
from app.errors import VehicleError
from app.planning.protocol import Goal, ModeSwitch, Mode, Outcome
from app.planning.trajectory import Trajectory, TrajectorySample
from app.sim.dynamics import SimVehicle
from app.sim.lockstep import FlightOutcome, LockstepVehicle, fly_lockstep
from app.state import FlightMode, LandedState, VehicleState


def _airborne(alt: float = 2.0) -> LockstepVehicle:
    veh = LockstepVehicle()
    veh.arm()
    veh.takeoff(alt)
    veh.step(6.0)
    return veh


def test_takeoff_climbs_to_altitude_and_holds() -> None:
    veh = _airborne(2.0)
    s = veh.state
    assert veh.mode is FlightMode.HOLD
    assert s.p_W == pytest.approx([0.0, 0.0, 2.0], abs=0.05)
    assert s.armed and s.landed_state is LandedState.IN_AIR
    assert s.stamp_s == pytest.approx(veh.t_s)


def test_land_descends_and_disarms_once_landed() -> None:
    veh = _airborne(2.0)
    veh.land()
    veh.step(2.0)
    assert veh.state.v_W[2] == pytest.approx(-0.7, abs=0.05)  # MPC_LAND_SPEED
    veh.step(4.0)
    s = veh.state
    assert s.p_W[2] == 0.0 and not s.armed
    assert s.landed_state is LandedState.ON_GROUND and veh.mode is FlightMode.READY


def test_disarm_in_the_air_and_takeoff_disarmed_are_denied() -> None:
    veh = LockstepVehicle()
    with pytest.raises(VehicleError, match="not armed"):
        veh.takeoff(2.0)
    veh = _airborne()
    with pytest.raises(VehicleError, match="in the air"):
        veh.disarm()
    with pytest.raises(VehicleError, match="not landed"):
        veh.arm()


def test_offboard_needs_a_setpoint_stream_and_falls_back_to_hold_when_it_stops() -> None:
    veh = _airborne(2.0)
    with pytest.raises(VehicleError, match="no setpoint stream"):
        veh.start_offboard()
    target = np.array([2.0, 1.0, 2.5])
    veh.send_setpoint(target, np.zeros(3), np.full(3, math.nan), 0.0)
    veh.start_offboard()
    for _ in range(50):  # 5 s of a 10 Hz stream
        veh.send_setpoint(target, np.zeros(3), np.full(3, math.nan), 0.0)
        veh.step(0.1)
    assert veh.mode is FlightMode.OFFBOARD
    assert veh.state.p_W == pytest.approx(target, abs=0.3)
    veh.step(1.5)  # stream stopped for longer than COM_OF_LOSS_T
    assert veh.mode is FlightMode.HOLD


def test_lockstep_vehicle_steps_the_same_sim_as_the_fake_px4() -> None:
    veh = LockstepVehicle()
    assert isinstance(veh.sim, SimVehicle)
    assert veh.sim.dt_s == SimVehicle().dt_s == 0.004


# ------------------------------------------------------------------ the runner


@dataclass(frozen=True)
class _LineState:
    goal: Goal
    outcome: Outcome = Outcome.RUNNING
    switched: bool = False


class _StraightPlanner:
    """Flies straight at 1 m/s to the goal plane; patches of 0.5 s queued one T_s apart."""

    def __init__(self, t_s_s: float = 0.02, give_up_at_s: float | None = None) -> None:
        self.t_s_s = t_s_s
        self.give_up_at_s = give_up_at_s
        self.frames: list[float] = []

    def initial_state(self, vehicle_state: VehicleState, goal: Goal) -> _LineState:
        return _LineState(goal)

    def step(self, state, vehicle_state, frame, queue_end):  # type: ignore[no-untyped-def]
        assert frame is not None and frame.depth_m.dtype == np.float32
        self.frames.append(frame.stamp_s)
        events: tuple = ()
        if not state.switched:
            events = (ModeSwitch(vehicle_state.stamp_s, Mode.GOAL, Mode.GOAL, np.zeros(6), 0.0, 0.0, 0.0, state.goal.p_W),)
            state = replace(state, switched=True)
        if self.give_up_at_s is not None and vehicle_state.stamp_s >= self.give_up_at_s:
            return replace(state, outcome=Outcome.STUCK), None, events
        if vehicle_state.p_W[0] >= state.goal.x_m - 0.3:
            return replace(state, outcome=Outcome.SUCCESS), None, events
        if queue_end is not None and queue_end.t_s > vehicle_state.stamp_s + 0.3:
            return state, None, events
        start = queue_end if queue_end is not None else TrajectorySample(
            vehicle_state.stamp_s, vehicle_state.p_W, np.zeros(3))
        n = 25
        t = start.t_s + self.t_s_s * np.arange(1, n + 1)
        x = start.p_W[0] + 1.0 * self.t_s_s * np.arange(1, n + 1)
        p = np.column_stack([x, np.full(n, start.p_W[1]), np.full(n, state.goal.z_m)])
        v = np.tile([1.0, 0.0, 0.0], (n, 1))
        return state, Trajectory(t, p, v, np.zeros((n, 3)), np.zeros(n)), events


def _mission(obstacles: tuple = ()) -> ObstacleFieldMission:
    return ObstacleFieldMission(
        mission="obstacle_field",
        start_W_m=(0.0, 0.0, 1.5),
        goal_x_m=5.0,
        world=WorldConfig(obstacles=obstacles),
        timeout_s=20.0,
    )


def test_straight_flight_in_an_empty_world_reaches_the_goal() -> None:
    planner = _StraightPlanner()
    res = fly_lockstep(_mission(), planner, camera_scale=0.25)
    assert res.outcome is FlightOutcome.SUCCESS
    assert res.collisions == 0 and res.mode_switches == 1
    # success is declared at x = 4.7 m, then what was queued (at most a 0.3 s lead and
    # a 0.5 s patch at 1 m/s) is flown out, and the brake from its end
    assert 4.7 <= res.final_p_W[0] <= 4.7 + 0.8 + 0.3
    assert 4.0 < res.path_length_m < 6.5
    assert res.min_clearance_m > 1.0  # only the ground, 1.5 m below (body radius 0.17)
    # the planner ran on frames at the camera's 30 Hz
    assert np.diff(planner.frames) == pytest.approx(1 / 30, abs=0.005)
    assert res.frames == len(planner.frames)
    assert res.realtime_factor > 1.0


def test_flying_into_a_wall_ends_with_a_collision() -> None:
    wall = BoxSpec(center_W_m=(3.0, 0.0, 1.5), size_m=(0.3, 6.0, 3.0))
    res = fly_lockstep(_mission((wall,)), _StraightPlanner(), camera_scale=0.25)
    assert res.outcome is FlightOutcome.COLLISION
    assert res.collisions == 1 and res.min_clearance_m < 0.0
    assert res.final_p_W[0] == pytest.approx(3.0 - 0.15 - 0.17, abs=0.1)


def test_a_stuck_planner_ends_the_flight_as_stuck_and_a_silent_one_times_out() -> None:
    res = fly_lockstep(_mission(), _StraightPlanner(give_up_at_s=4.0), camera_scale=0.25)
    assert res.outcome is FlightOutcome.STUCK

    class _Idle(_StraightPlanner):
        def step(self, state, vehicle_state, frame, queue_end):  # type: ignore[no-untyped-def]
            return state, None, ()

    res = fly_lockstep(_mission(), _Idle(), camera_scale=0.25, timeout_s=2.0)
    assert res.outcome is FlightOutcome.TIMEOUT
    assert res.flight_time_s == pytest.approx(2.0, abs=0.03)
    assert res.path_length_m < 0.2  # it held where it was


def test_start_offboard_with_an_initial_setpoint_then_stop_holds_where_it_is() -> None:
    veh = _airborne(2.0)
    veh.start_offboard(np.array([0.0, 3.0, 2.0]), np.zeros(3), np.zeros(3), 0.0)
    assert veh.mode is FlightMode.OFFBOARD
    veh.step(1.5)
    veh.stop_offboard()
    p_then = veh.state.p_W
    veh.step(5.0)
    assert veh.mode is FlightMode.HOLD
    assert 0.3 < p_then[1] < 3.0
    assert veh.state.p_W[1] == pytest.approx(p_then[1], abs=0.5)


def test_lazy_frame_renders_on_first_read_the_image_an_eager_render_gives() -> None:
    from app.perception.camera import CameraModel
    from app.sim.camera import DepthRenderer
    from app.sim.lockstep import LazyDepthFrame
    from app.sim.world import World

    mission = _mission((BoxSpec(center_W_m=(3.0, 0.0, 1.5), size_m=(0.3, 6.0, 3.0)),))
    cfg = mission.vehicle.camera
    cam = CameraModel.from_config(cfg).scaled(0.25)
    renderer = DepthRenderer(cam, World.from_config(mission.world), cfg)
    R, p = np.eye(3), np.array([0.0, 0.0, 1.5])
    lazy = LazyDepthFrame(renderer, 1.25, R, p, seq=7, noise=False)
    assert not lazy.rendered
    assert lazy.stamp_s == 1.25 and lazy.seq == 7 and lazy.camera is cam
    d = lazy.depth_m
    assert lazy.rendered and lazy.depth_m is d  # rendered once
    np.testing.assert_array_equal(d, renderer.render(R, p, noise=False))
    h, w = d.shape
    assert d[h // 2, w // 2] == pytest.approx(3.0 - 0.15 - 0.08, abs=0.01)  # the wall, from the lens


def test_lazy_and_eager_frames_fly_the_same_flight() -> None:
    lazy = fly_lockstep(_mission(), _StraightPlanner(), camera_scale=0.25, lazy_frames=True, noise=False)
    eager = fly_lockstep(_mission(), _StraightPlanner(), camera_scale=0.25, lazy_frames=False, noise=False)
    assert lazy.outcome is eager.outcome is FlightOutcome.SUCCESS
    assert lazy.final_p_W == eager.final_p_W and lazy.flight_time_s == eager.flight_time_s
    # the straight planner reads every frame
    assert lazy.frames_rendered == lazy.frames == eager.frames_rendered


def test_make_planner_follows_the_mission_planner_kind() -> None:
    from app.config import PlannerConfig, PlannerKind
    from app.perception.camera import CameraModel
    from app.planning.apf import ApfPlanner
    from app.planning.hybrid import HybridPlanner
    from app.sim.lockstep import make_planner

    cam = CameraModel.from_config(_mission().vehicle.camera)
    assert isinstance(make_planner(_mission(), cam), HybridPlanner)
    apf = _mission().model_copy(update={"planner": PlannerConfig(kind=PlannerKind.APF)})
    assert isinstance(make_planner(apf, cam), ApfPlanner)
