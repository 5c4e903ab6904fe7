"""The hybrid automaton: guards fire exactly at their conditions, resets, OUT_OF_VIEW, stuck."""

from __future__ import annotations

import math
from dataclasses import replace

import numpy as np
import pytest

from app.config import (
    ArrivalConfig,
    ViewsConfig,
    CameraConfig,
    EscapeConfig,
    FlownConfig,
    LimitsConfig,
    PlannerConfig,
    PointMemoryConfig,
    RouteConfig,
    ShieldConfig,
    ShieldFacing,
)
from app.errors import PlanningError
from app.perception.camera import CameraModel, DepthFrame
from app.perception.collision import CollisionState
from app.perception.escape import EscapeDirection, EscapeResult
from app.planning.hybrid import AimTurned, BackedOut, FaceTurn, HybridPlanner, RoutePlanned, YawScan
from app.planning.lqr import LawMode
from app.planning.patches import check_rollout, stop_along, stop_fits
from app.planning.protocol import (
    CollisionPredicted,
    DiscardReason,
    Goal,
    GoalReached,
    Mode,
    ModeSwitch,
    Outcome,
    PatchDiscarded,
    Stuck,
    StuckReason,
    TailQueued,
)
from app.planning.trajectory import Trajectory, TrajectorySample
from app.state import VehicleState

CAMERA = CameraModel.from_config(CameraConfig(width_px=320, height_px=180))
# the automaton at a fixed heading (the camera faces +x) and aiming at the goal: the
# heading section below tests the default heading, which turns the camera, and the
# route section the default aim, the route over what has been seen
FIXED = EscapeConfig(yaw_follow_speed_m_s=0.0, yaw_scan_deg=0.0)
NO_ROUTE = RouteConfig(enabled=False)
CFG = PlannerConfig(escape=FIXED, route=NO_ROUTE)
# ... converging on its escape points, as the thesis does: the scenes below with a
# box close ahead at speed have no admissible rollout toward a point carried on
# (escape.pass_carry_m; tested at the end)
STILL = PlannerConfig(escape=FIXED.model_copy(update={"pass_carry_m": 0.0}), route=NO_ROUTE)
# the thesis's automaton: ESCAPE is left only at the escape point at rest
THESIS = PlannerConfig(escape=EscapeConfig.thesis(), route=NO_ROUTE, arrival=ArrivalConfig(at_cruise=False))
GOAL = Goal(12.0, 0.0, 1.5)


def _render(p_W, boxes=(), wall_x=None) -> DepthFrame:
    """Level camera at p_W; axis-aligned boxes (centre, size) and an optional wall x = wall_x."""
    p = np.asarray(p_W, float)
    R_WC, o = CAMERA.camera_pose_W(np.eye(3), p)
    d = CAMERA.pixel_rays() @ R_WC.T
    depth = np.full(d.shape[:2], np.inf)
    with np.errstate(divide="ignore", invalid="ignore"):
        if wall_x is not None:
            depth = np.where(d[..., 0] > 0, (wall_x - o[0]) / d[..., 0], np.inf)
        for c, s in boxes:
            c, h = np.asarray(c, float), np.asarray(s, float) / 2
            t1, t2 = (c - h - o) / d, (c + h - o) / d
            tn = np.nanmax(np.minimum(t1, t2), axis=-1)
            tf = np.nanmin(np.maximum(t1, t2), axis=-1)
            depth = np.minimum(depth, np.where((tn <= tf) & (tn > 0), tn, np.inf))
    return DepthFrame(depth.astype(np.float32), 0.0, np.eye(3), p, CAMERA)


def _planner(cfg: PlannerConfig = CFG) -> HybridPlanner:
    return HybridPlanner(cfg, CAMERA, ShieldConfig())


def _vs(t: float, p=(0.0, 0.0, 1.5), v=(0.0, 0.0, 0.0)) -> VehicleState:
    return VehicleState(stamp_s=t, p_W=np.asarray(p, float), v_W=np.asarray(v, float))


def _qe(t: float, p, v=(0.0, 0.0, 0.0)) -> TrajectorySample:
    return TrajectorySample(t, np.asarray(p, float), np.asarray(v, float))


def test_free_space_gives_a_t_h_patch_from_the_queued_end() -> None:
    pl = _planner()
    st = pl.initial_state(_vs(0.0), GOAL)
    st2, patch, events = pl.step(st, _vs(1.0), _render((0, 0, 1.5)), _qe(1.2, (0.3, 0, 1.5), (1.0, 0, 0)))
    assert st2.mode is Mode.GOAL and patch is not None and events == ()
    assert len(patch) == pl.engine.n_h
    assert patch.t_s[0] == pytest.approx(1.2 + CFG.t_s_s)
    assert patch.p_W[0, 0] > 0.3


def test_a_patch_ends_where_a_stop_still_fits_on_the_checked_tail() -> None:
    # at the sweep's 5 m/s limits, from 3 m/s while accelerating at 4 m/s^2: a stop from
    # the T_h end (about 5 m/s, still accelerating) would overrun the 0.9 s tail, so
    # less than T_h is kept, and from its end the stop ends on the rest of the rollout
    fast = LimitsConfig(v_max_m_s=5.0, a_max_m_s2=5.0)
    cfg = PlannerConfig(escape=FIXED, route=NO_ROUTE, limits=fast)
    pl = _planner(cfg)
    st = pl.initial_state(_vs(0.0), Goal(40.0, 0.0, 1.5))
    p0, v0, a0 = np.array([1.0, 0.0, 1.5]), np.array([3.0, 0.0, 0.0]), np.array([4.0, 0.0, 0.0])
    qe = TrajectorySample(1.2, p0, v0, a0, 0.0)
    st1, patch, _ = pl.step(st, _vs(1.0, p0 - 0.3, v0), _render(p0), qe)
    assert patch is not None and st1.tail is not None
    assert 1 <= len(patch) < pl.engine.n_h
    np.testing.assert_allclose(st1.tail.p_W[0], patch.end().p_W)
    assert stop_fits(st1.tail, fast)
    # the full T_h would not have fitted
    full = pl.engine.rollout(LawMode.GOAL, 1.2, p0, v0, st1.reference_W, a0_W=a0)
    assert not stop_fits(full, fast, pl.engine.n_h)
    # and the stop a discard would queue from there keeps to the checked positions
    stop = stop_along(st1.tail, fast.a_max_m_s2, fast.j_max_m_s3, drag_per_s=1.0, onset_jerk_m_s3=6.0)
    assert stop.p_W[-1, 0] <= st1.tail.p_W[-1, 0] + 1e-9


def test_stop_fits_refuses_a_start_outside_the_path_and_a_boost_below_one() -> None:
    full = _planner().engine.rollout(LawMode.GOAL, 0.0, (0, 0, 1.5), (1, 0, 0), (5, 0, 1.5))
    with pytest.raises(PlanningError, match="outside the path"):
        stop_fits(full, CFG.limits, len(full))
    with pytest.raises(PlanningError, match="max_boost"):
        stop_fits(full, CFG.limits, 0, max_boost=0.5)


def test_no_patch_while_the_queue_reaches_beyond_the_replan_lead() -> None:
    pl = _planner()
    st = pl.initial_state(_vs(0.0), GOAL)
    end_t = 1.0 + CFG.replan_lead_s + 0.05
    _, patch, _ = pl.step(st, _vs(1.0), _render((0, 0, 1.5)), _qe(end_t, (1, 0, 1.5), (1, 0, 0)))
    assert patch is None
    _, patch, _ = pl.step(st, _vs(1.0), _render((0, 0, 1.5)), _qe(end_t - 0.1, (1, 0, 1.5), (1, 0, 0)))
    assert patch is not None


@pytest.mark.parametrize(
    "dx, speed, fires",
    [
        (0.0, 0.0, True),
        (CFG.goal_tolerance_m - 1e-6, 0.0, True),
        (-(CFG.goal_tolerance_m - 1e-6), CFG.stop_speed_m_s - 1e-6, True),
        (-(CFG.goal_tolerance_m + 1e-6), 0.0, False),
        # past the plane is on the far side of it: crossed (an overshoot that stopped
        # beyond it need not fly back, out of the forward camera's view)
        (CFG.goal_tolerance_m + 1e-6, 0.0, True),
        (2.0, 0.0, True),
        (2.0, CFG.stop_speed_m_s + 1e-6, False),
        (0.0, CFG.stop_speed_m_s + 1e-6, False),
    ],
)
def test_goal_guard_fires_on_or_past_the_goal_plane_at_rest(dx: float, speed: float, fires: bool) -> None:
    pl = _planner()
    st = pl.initial_state(_vs(0.0), GOAL)
    p = (GOAL.x_m + dx, 1.0, 1.5)  # any y: the goal is the plane
    st2, patch, events = pl.step(st, _vs(5.0, p), _render(p), _qe(5.0, p, (speed, 0, 0)))
    assert (st2.mode is Mode.DONE) is fires
    assert (st2.outcome is Outcome.SUCCESS) is fires
    if fires:
        assert patch is None
        sw = [e for e in events if isinstance(e, ModeSwitch)]
        assert len(sw) == 1 and (sw[0].source, sw[0].target) == (Mode.GOAL, Mode.DONE)
        assert any(isinstance(e, GoalReached) for e in events)
        # once DONE, nothing more is planned
        assert pl.step(st2, _vs(6.0, p), _render(p), None)[1:] == (None, ())


def _escape_state(pl: HybridPlanner, point):
    st = pl.initial_state(_vs(0.0), GOAL)
    from dataclasses import replace

    return replace(st, mode=Mode.ESCAPE, reference_W=np.asarray(point, float))


@pytest.mark.parametrize(
    "offset, speed, fires",
    [
        ((0.0, 0.0, 0.0), 0.0, True),
        ((0.0, CFG.goal_tolerance_m - 1e-6, 0.0), CFG.stop_speed_m_s - 1e-6, True),
        ((0.0, CFG.goal_tolerance_m + 1e-6, 0.0), 0.0, False),
        ((0.0, 0.0, 0.0), CFG.stop_speed_m_s + 1e-6, False),
    ],
)
def test_escape_guard_fires_exactly_at_the_escape_point_at_rest(offset, speed: float, fires: bool) -> None:
    pl = _planner(THESIS)
    point = np.array([3.0, 1.0, 1.5])
    st = _escape_state(pl, point)
    p = point + np.asarray(offset)
    st2, _, events = pl.step(st, _vs(2.0, p), _render(p), _qe(2.0, p, (0, speed, 0)))
    switched = [e for e in events if isinstance(e, ModeSwitch) and e.source is Mode.ESCAPE and e.target is Mode.GOAL]
    assert bool(switched) is fires
    assert (st2.mode is Mode.GOAL) is fires
    if fires:
        np.testing.assert_allclose(st2.reference_W, GOAL.p_W)  # R resets to the goal


def test_predicted_collision_switches_to_escape_with_the_lyapunov_difference() -> None:
    pl = _planner(STILL)
    st = pl.initial_state(_vs(0.0), GOAL)
    p0, v0 = np.array([0.5, 0.0, 1.5]), np.array([1.5, 0.0, 0.0])
    frame = _render((0, 0, 1.5), boxes=[((3.0, 0.0, 1.5), (0.5, 1.0, 4.0))])
    st2, patch, events = pl.step(st, _vs(1.0), frame, _qe(1.2, p0, v0))
    assert st2.mode is Mode.ESCAPE and st2.switches == 1
    hit = [e for e in events if isinstance(e, CollisionPredicted)]
    sw = [e for e in events if isinstance(e, ModeSwitch)]
    assert len(hit) == 1 and len(sw) == 1
    assert hit[0].q_W[0] + ShieldConfig().psi_x_m >= 2.75 - 0.05  # where the shield meets the box
    s = sw[0]
    assert (s.source, s.target) == (Mode.GOAL, Mode.ESCAPE)
    np.testing.assert_allclose(s.reference_W, st2.reference_W)
    # hand: V_i = e_i^T P_i e_i with e_i = x_s - [ref_i at rest]
    x = np.array([0.5, 1.5, 0.0, 0.0, 1.5, 0.0])
    e_g, e_e = x.copy(), x.copy()
    e_g[0::2] -= GOAL.p_W
    e_e[0::2] -= s.reference_W
    v_g = e_g @ pl.P[Mode.GOAL] @ e_g
    v_e = e_e @ pl.P[Mode.ESCAPE] @ e_e
    assert s.v_source == pytest.approx(v_g) and s.v_target == pytest.approx(v_e)
    assert s.delta_v == pytest.approx(v_g - v_e)
    # the escape point is beside the box, and the patch flown toward it was checked FREE
    assert abs(s.reference_W[1]) > 0.5 or abs(s.reference_W[2] - 1.5) > 0.5
    assert patch is not None
    assert np.linalg.norm(patch.p_W[-1] - s.reference_W) < np.linalg.norm(p0 - s.reference_W)


def _turning(turns, cfg: PlannerConfig = STILL) -> HybridPlanner:
    return _planner(cfg.model_copy(update={"escape": cfg.escape.model_copy(update={"turn_aim_deg": turns})}))


@pytest.mark.parametrize("box_y, angle", [(0.0, 45.0), (0.5, -45.0), (-0.5, 45.0)])
def test_a_collision_ahead_is_flown_past_in_goal_toward_the_aim_turned_to_a_free_side(box_y: float, angle: float) -> None:
    # the box ahead of the predicted-collision test, 1 m wide (2 m when shifted off
    # the line); 15 and 30 deg still collide, 45 deg passes on the side that is free
    # (on the goal line, the left one first)
    pl = _turning((15.0, 30.0, 45.0))
    st = pl.initial_state(_vs(0.0), GOAL)
    p0, v0 = np.array([0.5, 0.0, 1.5]), np.array([1.5, 0.0, 0.0])
    size = (0.5, 1.0, 4.0) if box_y == 0.0 else (0.5, 2.0, 4.0)
    frame = _render((0, 0, 1.5), boxes=[((3.0, box_y, 1.5), size)])
    st2, patch, events = pl.step(st, _vs(1.0), frame, _qe(1.2, p0, v0))
    assert st2.mode is Mode.GOAL and st2.switches == 0 and st2.escape is None
    assert not any(isinstance(e, ModeSwitch) for e in events)
    assert sum(isinstance(e, CollisionPredicted) for e in events) == 1
    (turn,) = [e for e in events if isinstance(e, AimTurned)]
    assert turn.mode is Mode.GOAL and turn.angle_deg == angle
    # hand: the goal point turned about the rollout's start, at its distance and altitude
    a = math.radians(angle)
    np.testing.assert_allclose(turn.aim_W, [0.5 + 11.5 * math.cos(a), 11.5 * math.sin(a), 1.5], atol=1e-12)
    # what is flown is the GOAL rollout toward it, checked FREE, from the queued end
    r = pl.engine.rollout(LawMode.GOAL, 1.2, p0, v0, turn.aim_W, a0_W=np.zeros(3))
    assert check_rollout(pl.checker, frame, r).state is CollisionState.FREE
    assert patch is not None
    np.testing.assert_allclose(patch.p_W, r.p_W[1 : len(patch) + 1])
    assert math.copysign(1.0, float(patch.v_W[-1, 1])) == math.copysign(1.0, angle)
    np.testing.assert_allclose(st2.reference_W, GOAL.p_W)  # the law's reference is still the goal


def test_turns_that_all_collide_leave_the_escape_search_to_decide() -> None:
    frame = _render((0, 0, 1.5), boxes=[((3.0, 0.0, 1.5), (0.5, 1.0, 4.0))])
    p0, v0 = np.array([0.5, 0.0, 1.5]), np.array([1.5, 0.0, 0.0])
    outs = []
    for turns in [(), (15.0, 30.0)]:
        pl = _turning(turns)
        st2, patch, events = pl.step(pl.initial_state(_vs(0.0), GOAL), _vs(1.0), frame, _qe(1.2, p0, v0))
        assert st2.mode is Mode.ESCAPE and not any(isinstance(e, AimTurned) for e in events)
        outs.append((st2.reference_W, patch.p_W))
    # the same escape as with no turns configured
    np.testing.assert_array_equal(outs[0][0], outs[1][0])
    np.testing.assert_array_equal(outs[0][1], outs[1][1])


def test_in_escape_a_blocked_way_to_the_escape_point_is_left_for_goal_toward_a_turned_aim() -> None:
    # the escape point lies behind the box: its rollout and the GOAL one both collide
    p, v = np.array([0.5, 0.0, 1.5]), np.array([1.0, 0.0, 0.0])
    frame = _render(p, boxes=[((3.0, 0.0, 1.5), (0.5, 1.0, 4.0))])
    pl = _turning((45.0,))
    st2, patch, events = pl.step(_escape_state(pl, (4.0, 0.0, 1.5)), _vs(2.0, p), frame, _qe(2.0, p, v))
    (turn,) = [e for e in events if isinstance(e, AimTurned)]
    (sw,) = [e for e in events if isinstance(e, ModeSwitch)]
    assert turn.mode is Mode.ESCAPE and turn.angle_deg == 45.0
    assert (sw.source, sw.target) == (Mode.ESCAPE, Mode.GOAL)
    np.testing.assert_allclose(sw.reference_W, GOAL.p_W)
    assert st2.mode is Mode.GOAL and st2.escape is None and st2.switches == 1
    r = pl.engine.rollout(LawMode.GOAL, 2.0, p, v, turn.aim_W, a0_W=np.zeros(3))
    assert patch is not None
    np.testing.assert_allclose(patch.p_W, r.p_W[1 : len(patch) + 1])
    # without turns the planner stays in ESCAPE (toward another escape point)
    pl0 = _turning(())
    st3, _, events = pl0.step(_escape_state(pl0, (4.0, 0.0, 1.5)), _vs(2.0, p), frame, _qe(2.0, p, v))
    assert st3.mode is Mode.ESCAPE and not any(isinstance(e, AimTurned) for e in events)


@pytest.mark.parametrize("blocked", [False, True])
def test_escape_is_left_for_goal_when_the_goal_rollout_is_free(blocked: bool) -> None:
    # far from its escape point and moving: only the path form of the guard can fire
    pl = _planner(STILL)
    point = np.array([3.0, 1.0, 1.5])
    st = _escape_state(pl, point)
    p, v = np.array([0.5, 0.0, 1.5]), np.array([1.0, 0.0, 0.0])
    boxes = [((2.6, 0.0, 1.5), (0.5, 1.0, 4.0))] if blocked else []
    st2, patch, events = pl.step(st, _vs(2.0, p), _render(p, boxes=boxes), _qe(2.0, p, v))
    switched = [e for e in events if isinstance(e, ModeSwitch) and (e.source, e.target) == (Mode.ESCAPE, Mode.GOAL)]
    assert bool(switched) is not blocked
    assert patch is not None
    if blocked:
        assert st2.mode is Mode.ESCAPE
    else:
        assert st2.mode is Mode.GOAL and st2.escape is None
        np.testing.assert_allclose(st2.reference_W, GOAL.p_W)
        # the patch flown is the GOAL rollout that was checked, from the switching state
        s = switched[0]
        np.testing.assert_allclose(s.x_s, [0.5, 1.0, 0.0, 0.0, 1.5, 0.0])
        assert s.delta_v == pytest.approx(s.v_source - s.v_target)
        r = pl.engine.rollout(LawMode.GOAL, 2.0, p, v, GOAL.p_W, a0_W=np.zeros(3))
        np.testing.assert_allclose(patch.p_W, r.p_W[1 : len(patch) + 1])
    # the thesis's guard never fires away from the escape point
    st3, _, events = _planner(THESIS).step(_escape_state(_planner(THESIS), point), _vs(2.0, p), _render(p), _qe(2.0, p, v))
    assert st3.mode is Mode.ESCAPE and not any(isinstance(e, ModeSwitch) for e in events)


@pytest.mark.parametrize("goal_y", [-12.0, 8.0, 15.0])
def test_out_of_view_rollouts_are_discarded_without_a_mode_change(goal_y: float) -> None:
    pl = _planner()
    goal = Goal(0.5, goal_y, 1.5)  # straight sideways: the shield leaves the image
    st = pl.initial_state(_vs(0.0), goal)
    st2, patch, events = pl.step(st, _vs(1.0), _render((0, 0, 1.5)), None)
    assert patch is None
    assert st2.mode is Mode.GOAL and st2.switches == 0
    assert not any(isinstance(e, ModeSwitch) for e in events)
    assert any(isinstance(e, PatchDiscarded) and e.reason is DiscardReason.OUT_OF_VIEW for e in events)


def test_no_admissible_patch_for_the_timeout_is_stuck() -> None:
    pl = _planner()
    st = pl.initial_state(_vs(0.0), Goal(0.5, 10.0, 1.5))
    frame = _render((0, 0, 1.5))
    t = 0.0
    while st.outcome is Outcome.RUNNING and t < 20.0:
        t += 0.5
        st, patch, events = pl.step(st, _vs(t), frame, None)
        assert patch is None
    assert st.outcome is Outcome.STUCK
    assert t == pytest.approx(CFG.stuck_timeout_s)
    stuck = [e for e in events if isinstance(e, Stuck)]
    assert stuck and stuck[0].reason is StuckReason.NO_ADMISSIBLE_PATCH


def test_a_wall_across_the_path_ends_stuck_not_in_a_crash() -> None:
    # thesis Fig. 5.13: no escape point within reach, the vehicle brakes and holds
    pl = _planner()
    st = pl.initial_state(_vs(0.0), GOAL)
    frame = _render((0, 0, 1.5), wall_x=2.0)
    st, patch, events = pl.step(st, _vs(0.0), frame, _qe(0.0, (0.3, 0, 1.5), (1.0, 0, 0)))
    assert patch is None
    assert any(isinstance(e, PatchDiscarded) and e.reason is DiscardReason.NO_ESCAPE for e in events)
    st, _, events = pl.step(st, _vs(CFG.stuck_timeout_s), frame, None)
    assert st.outcome is Outcome.STUCK


def test_no_progress_for_the_timeout_is_stuck() -> None:
    pl = _planner()
    st = pl.initial_state(_vs(0.0), GOAL)
    frame = _render((0, 0, 1.5))
    far = _qe(100.0, (1, 0, 1.5), (1, 0, 0))  # the queue is long: no patch needed
    st, _, _ = pl.step(st, _vs(CFG.stuck_timeout_s - 0.1), frame, far)
    assert st.outcome is Outcome.RUNNING
    st, _, events = pl.step(st, _vs(CFG.stuck_timeout_s), frame, far)
    assert st.outcome is Outcome.STUCK
    assert [e.reason for e in events if isinstance(e, Stuck)] == [StuckReason.NO_PROGRESS]


def test_a_flight_past_an_obstacle_reaches_the_goal_with_clearance() -> None:
    """Lockstep with a perfect tracker: the vehicle sits on the queued plan."""
    box = ((5.0, 0.0, 1.5), (0.5, 1.0, 4.0))
    pl = _planner()
    p = np.array([0.0, 0.0, 1.5])
    st = pl.initial_state(_vs(0.0, p), GOAL)
    queue: Trajectory | None = None
    t, path, switches = 0.0, [], []
    while t < 30.0 and st.outcome is Outcome.RUNNING:
        v = np.zeros(3)
        if queue is not None:
            i = min(int(np.searchsorted(queue.t_s, t)), len(queue) - 1)
            p, v = queue.p_W[i], (queue.v_W[i] if i < len(queue) - 1 else np.zeros(3))
        frame = _render(p, boxes=[box])
        qe = None if queue is None or queue.t_s[-1] < t else queue.end()
        st, patch, events = pl.step(st, _vs(t, p, v), frame, qe)
        switches += [e for e in events if isinstance(e, ModeSwitch)]
        if patch is not None:
            queue = patch if qe is None else Trajectory.concat([queue, patch])
        path.append(p.copy())
        t += 1 / 30
    assert st.outcome is Outcome.SUCCESS
    assert [(s.source, s.target) for s in switches][0] == (Mode.GOAL, Mode.ESCAPE)
    assert switches[-1].target is Mode.DONE
    path = np.array(path)
    beside = path[np.abs(path[:, 0] - 5.0) <= 0.25 + 0.17]
    assert len(beside) and np.all(np.abs(beside[:, 1]) >= 0.5 + 0.17)  # body radius clear of the box


def test_blocked_at_rest_backs_out_along_the_flown_path() -> None:
    # a wall across the path with no way around: after backout_after_s without an
    # admissible patch, at rest, the planner retraces the trail it flew (and only it)
    pl = _planner()
    st = pl.initial_state(_vs(0.0), GOAL)
    st, patch, _ = pl.step(st, _vs(0.0), _render((0, 0, 1.5)), None)  # free space: a patch
    assert patch is not None and st.trail_W.shape[0] >= 2
    trail = st.trail_W.copy()
    p_end = patch.p_W[-1]
    wall = _render(p_end, wall_x=p_end[0] + 0.9)
    t = 0.5 * CFG.escape.backout_after_s
    st, patch, events = pl.step(st, _vs(t, p_end), wall, None)
    assert patch is None  # refused for less than backout_after_s: brake and hold
    assert not any(isinstance(e, BackedOut) for e in events)
    t += CFG.escape.backout_after_s
    st, patch, events = pl.step(st, _vs(t, p_end), wall, None)
    backed = [e for e in events if isinstance(e, BackedOut)]
    assert patch is not None and len(backed) == 1 and st.backouts == 1
    # the trail (under 1 m, shorter than backout_m) is retraced back to its start
    trail_m = float(np.linalg.norm(np.diff(np.vstack([p_end, trail[::-1]]), axis=0), axis=1).sum())
    assert trail_m < CFG.escape.backout_m
    assert backed[0].length_m == pytest.approx(trail_m, abs=1e-9)
    d = np.linalg.norm(patch.p_W[:, None, :] - trail[None, :, :], axis=2).min(axis=1)
    assert d.max() < 0.11  # every retraced point lies on the trail
    np.testing.assert_allclose(patch.p_W[-1], trail[0], atol=1e-9)
    np.testing.assert_allclose(patch.v_W[-1], 0.0, atol=1e-9)
    assert st.outcome is Outcome.RUNNING and st.mode is Mode.GOAL


def _blocked_back_out(trail_W, seen=None):
    """The back-out of a planner at rest at the trail's end, a wall 0.9 m ahead."""
    pl = _planner()
    st = pl.initial_state(_vs(0.0), GOAL)
    trail = np.asarray(trail_W, float)
    st = replace(st, trail_W=trail, last_ok_s=-2.0 * CFG.escape.backout_after_s, seen=seen)
    p_end = trail[-1]
    st, patch, events = pl.step(st, _vs(0.0, p_end), _render(p_end, wall_x=p_end[0] + 0.9), None)
    backed = [e for e in events if isinstance(e, BackedOut)]
    assert patch is not None and len(backed) == 1
    return patch, backed[0], st


def test_a_back_out_skips_the_loop_of_a_trail_that_went_on_and_came_back() -> None:
    # out to x = 1 m, back to 0.6 m 5 cm aside, then 0.5 m off to the side: a trail
    # left by an earlier advance that was backed out of
    out = [[0.1 * k, 0.0, 1.5] for k in range(11)]
    back = [[1.0 - 0.1 * k, 0.05, 1.5] for k in range(1, 5)]
    side = [[0.6, 0.05 + 0.1 * k, 1.5] for k in range(1, 6)]
    patch, backed, st = _blocked_back_out(out + back + side)
    # the excursion to x = 1 m is not flown again
    assert patch.p_W[:, 0].max() <= 0.6 + 0.15 + 1e-9
    # no corner sharper than 30 degrees is flown at speed: the velocity never jumps
    # by more than such a turn at the back-out speed would make it
    dv = np.linalg.norm(np.diff(patch.v_W, axis=0), axis=1)
    assert dv.max() <= 2.0 * CFG.escape.backout_speed_m_s * np.sin(np.radians(15.0)) + 1e-9
    np.testing.assert_allclose(patch.p_W[-1], out[0], atol=1e-9)
    assert 0.5 < backed.length_m < CFG.escape.backout_m


def test_a_back_out_ends_before_a_remembered_obstacle_beside_the_trail() -> None:
    from app.perception.memory import PointMemory

    trail = [[0.1 * k, 0.0, 1.5] for k in range(11)]
    # seen 0.2 m beside the trail at x = 0.4 m, after the trail was planned
    seen = PointMemory(points_W=np.array([[0.4, 0.2, 1.5]]), stamps_s=np.array([0.0]))
    patch, backed, _ = _blocked_back_out(trail, seen)
    # (0.6, 0) is 0.28 m from it, nearer than the memory's 0.25 m and the back-out's
    # 0.1 m margin for the autopilot's straying: the back-out ends at 0.7 m
    np.testing.assert_allclose(patch.p_W[-1], [0.7, 0.0, 1.5], atol=1e-9)
    np.testing.assert_allclose(patch.v_W[-1], 0.0, atol=1e-9)
    assert backed.length_m == pytest.approx(0.3, abs=1e-9)
    assert np.linalg.norm(patch.p_W - [0.4, 0.2, 1.5], axis=1).min() >= 0.35
    # without the memory it goes all the way back
    patch2, _, _ = _blocked_back_out(trail)
    np.testing.assert_allclose(patch2.p_W[-1], trail[0], atol=1e-9)


def test_the_thesis_preset_never_backs_out() -> None:
    pl = _planner(THESIS)
    st = pl.initial_state(_vs(0.0), GOAL)
    st, patch, _ = pl.step(st, _vs(0.0), _render((0, 0, 1.5)), None)
    p_end = patch.p_W[-1]
    wall = _render(p_end, wall_x=p_end[0] + 0.9)
    t = 0.0
    while st.outcome is Outcome.RUNNING:
        t += 0.5
        st, patch, events = pl.step(st, _vs(t, p_end), wall, None)
        assert patch is None and not any(isinstance(e, BackedOut) for e in events)
    assert st.outcome is Outcome.STUCK


# ---------------------------------------------------------------- heading as part of the plan

# the default heading: yaw follows the velocity, a scan at rest (aiming at the goal)
YAWING = PlannerConfig(route=NO_ROUTE)


def test_the_default_planner_turns_the_camera() -> None:
    e = YAWING.escape
    assert (e.yaw_follow_speed_m_s, e.yaw_rate_max_deg_s, e.yaw_scan_deg) == (0.3, 90.0, 75.0)


def test_a_yawing_planner_checks_with_the_shield_facing_the_camera() -> None:
    assert _planner().checker.shield.facing is ShieldFacing.WORLD_X
    assert _planner(YAWING).checker.shield.facing is ShieldFacing.HEADING


def test_patch_headings_turn_toward_the_velocity_from_the_queued_heading() -> None:
    pl = _planner(YAWING)
    st = pl.initial_state(_vs(0.0), GOAL)
    qe = TrajectorySample(1.2, np.array([0.3, 0.0, 1.5]), np.array([1.0, 0.0, 0.0]), np.zeros(3), 0.5)
    _, patch, _ = pl.step(st, _vs(1.0), _render((0, 0, 1.5)), qe)
    assert patch is not None
    step = np.radians(90.0) * CFG.t_s_s
    np.testing.assert_allclose(np.diff(np.concatenate([[0.5], patch.yaw_rad[:10]])), -step)
    assert patch.yaw_rad[-1] == pytest.approx(0.0, abs=0.05)  # facing the way it flies
    # a fixed-heading planner keeps its heading
    _, fixed, _ = _planner().step(st, _vs(1.0), _render((0, 0, 1.5)), qe)
    np.testing.assert_array_equal(fixed.yaw_rad, 0.0)


def test_blocked_at_rest_a_yawing_planner_turns_in_place_before_backing_out() -> None:
    pl = _planner(YAWING)
    st = pl.initial_state(_vs(0.0), GOAL)
    st, patch, _ = pl.step(st, _vs(0.0), _render((0, 0, 1.5)), None)
    p_end = patch.p_W[-1]
    wall = _render(p_end, wall_x=p_end[0] + 0.9)
    t = 1.5 * CFG.escape.backout_after_s
    st, patch, events = pl.step(st, _vs(t, p_end), wall, None)
    scans = [e for e in events if isinstance(e, YawScan)]
    assert len(scans) == 1 and not any(isinstance(e, BackedOut) for e in events)
    # the goal heading (0) is the current one: the first turn is to +75 deg, in place
    assert scans[0].yaw_to_rad == pytest.approx(np.radians(75.0))
    np.testing.assert_allclose(patch.p_W, np.tile(p_end, (len(patch), 1)))
    assert not patch.v_W.any() and patch.yaw_rad[-1] == pytest.approx(np.radians(75.0))
    assert st.scans == 2 and st.outcome is Outcome.RUNNING
    # still moving faster than a quarter of the stop speed: no turn yet, and no
    # back-out either while a heading is left to look from (for up to three times
    # backout_after_s without an admissible patch) ...
    after = CFG.escape.backout_after_s
    creeping = (0.1, 0, 0)
    st2, patch2, events2 = pl.step(replace(st, last_ok_s=t), _vs(t + 2.0 * after, p_end, creeping), wall, None)
    assert patch2 is None
    assert not any(isinstance(e, (YawScan, BackedOut)) for e in events2)
    # ... then it backs out
    st3, patch3, events3 = pl.step(replace(st, last_ok_s=t), _vs(t + 3.5 * after, p_end, creeping), wall, None)
    assert patch3 is not None and any(isinstance(e, BackedOut) for e in events3)


def test_a_plan_with_no_successor_ends_in_a_stop_on_the_checked_tail_and_replans_from_it() -> None:
    # without the point memory, so that the wall can go away (a door that opens)
    pl = _planner(PlannerConfig(escape=FIXED, point_memory=PointMemoryConfig(enabled=False), route=NO_ROUTE))
    T = CFG.t_s_s
    st = pl.initial_state(_vs(0.0), GOAL)
    p0, v0 = np.array([1.0, 0.0, 1.5]), np.array([1.5, 0.0, 0.0])
    st1, patch, _ = pl.step(st, _vs(1.0, p0 - 0.1, v0), _render(p0), _qe(1.2, p0, v0))
    assert patch is not None and st1.tail is not None
    end = patch.end()
    np.testing.assert_allclose(st1.tail.p_W[0], end.p_W)  # the tail starts at the queued end
    # the next frame shows a wall across the way: no rollout, no escape is admissible
    now = end.t_s - 0.2
    wall = _render(end.p_W, wall_x=float(end.p_W[0]) + 1.2)
    st2, stop, events = pl.step(st1, _vs(now, end.p_W, end.v_W), wall, end)
    assert any(isinstance(e, TailQueued) for e in events)
    assert any(isinstance(e, PatchDiscarded) for e in events)
    assert stop is not None and st2.stop is stop and st2.mode is Mode.GOAL
    assert stop.t_s[0] == pytest.approx(end.t_s + T)
    assert np.all(stop.v_W[-1] == 0.0)
    # braking along the checked positions: straight on here, short of the tail's end
    np.testing.assert_allclose(stop.p_W[:, 1:], np.broadcast_to(end.p_W[1:], (len(stop), 2)), atol=1e-9)
    assert end.p_W[0] < stop.p_W[-1, 0] <= st1.tail.p_W[-1, 0]
    assert np.all(np.diff(np.linalg.norm(stop.v_W, axis=1)) <= 1e-12)
    # the wall has gone: a way on found while braking replaces the rest of the stop,
    # from its sample a replan lead ahead
    k = 10
    now3 = float(stop.t_s[k])
    st3, patch3, _ = pl.step(st2, _vs(now3, stop.p_W[k], stop.v_W[k]), _render(stop.p_W[k]), stop.end())
    i = int(np.searchsorted(stop.t_s, now3 + CFG.replan_lead_s))
    assert patch3 is not None and st3.stop is None
    assert patch3.t_s[0] == pytest.approx(stop.t_s[i] + T)
    np.testing.assert_allclose(patch3.p_W[0], stop.p_W[i] + stop.v_W[i] * T + stop.a_W[i] * T**2 / 2, atol=0.01)


def test_an_obstacle_seen_before_blocks_the_way_after_it_left_the_view() -> None:
    pl = _planner()
    st = pl.initial_state(_vs(0.0), GOAL)
    p0, v0 = np.array([1.0, 0.0, 1.5]), np.array([1.5, 0.0, 0.0])
    box = ((3.2, 0.0, 1.5), (0.4, 0.4, 4.0))
    # first seen from afar: the planner escapes around it
    st1, patch, events = pl.step(st, _vs(1.0, p0, v0), _render(p0, boxes=[box]), _qe(1.2, p0, v0))
    assert any(isinstance(e, CollisionPredicted) for e in events)
    assert st1.seen is not None and len(st1.seen) > 0
    # a frame that no longer shows it (a depth dropout): the GOAL rollout through it
    # is still a collision, with the remembered returns
    r = pl.engine.rollout(LawMode.GOAL, 1.2, p0, v0, GOAL.p_W, a0_W=np.zeros(3))
    blank = _render(p0)
    assert check_rollout(pl.checker, blank, r).state is not CollisionState.COLLISION
    v = check_rollout(pl.checker, blank, r, st1.seen)
    assert v.state is CollisionState.COLLISION and v.remembered
    # off: the thesis's check of the current frame alone
    off = _planner(PlannerConfig(escape=FIXED, point_memory=PointMemoryConfig(enabled=False), route=NO_ROUTE))
    st_off, _, _ = off.step(off.initial_state(_vs(0.0), GOAL), _vs(1.0, p0, v0), _render(p0, boxes=[box]), _qe(1.2, p0, v0))
    assert st_off.seen is None


# ---------------------------------------------------------------- the route over what was seen

ROUTED = PlannerConfig(escape=FIXED)  # the default route, at a fixed heading
WIDE = (((1.5, 0.0, 1.5), (0.4, 8.0, 3.0)),)  # wider than the escape search's reach


def test_blocked_at_rest_the_goal_law_follows_the_route_until_released() -> None:
    pl = _planner(ROUTED)
    st = pl.initial_state(_vs(0.0), GOAL)
    frame = _render((0, 0, 1.5), boxes=WIDE)
    st, patch, events = pl.step(st, _vs(0.0), frame, None)
    assert patch is None and st.route is None and st.route_until_m is None
    assert any(isinstance(e, PatchDiscarded) and e.reason is DiscardReason.NO_ESCAPE for e in events)
    # no admissible patch at rest for backout_after_s: the route is engaged ...
    t = 1.5 * CFG.escape.backout_after_s
    st, _, _ = pl.step(st, _vs(t), frame, None)
    assert st.route_until_m == pytest.approx(12.0 - ROUTED.route.release_m)
    # ... and found at the next look: round the seen part of the box, in sight
    st, _, events = pl.step(st, _vs(t + 0.1), frame, None)
    planned = [e for e in events if isinstance(e, RoutePlanned)]
    assert st.route is not None and not st.route.direct and len(planned) == 1
    assert abs(st.route.aim_W[1]) > 1.0 and st.route.aim_W[2] == pytest.approx(GOAL.z_m)
    assert st.mode is Mode.GOAL
    # the aim is a corner to pass, not to stop at: the law aims route.corner_carry_m
    # beyond it, on the line to it
    carry = ROUTED.route.corner_carry_m
    ray = st.route.aim_W[:2] / np.linalg.norm(st.route.aim_W[:2])  # from the vehicle at the origin
    np.testing.assert_allclose(st.reference_W[:2], st.route.aim_W[:2] + carry * ray)
    assert st.reference_W[2] == st.route.aim_W[2]
    # release_m closer to the goal: the GOAL law aims at the goal again
    p = (ROUTED.route.release_m + 0.1, 0.0, 1.5)
    st, _, events = pl.step(st, _vs(t + 0.2, p), _render(p), None)
    assert st.route is None and st.route_until_m is None
    assert [e.direct for e in events if isinstance(e, RoutePlanned)] == [True]
    if st.mode is Mode.GOAL:
        np.testing.assert_array_equal(st.reference_W, GOAL.p_W)


def test_without_a_block_the_route_is_never_looked_for() -> None:
    pl = _planner(ROUTED)
    st = pl.initial_state(_vs(0.0), GOAL)
    st, patch, events = pl.step(st, _vs(0.0), _render((0, 0, 1.5), boxes=(((3.5, 0.0, 1.5), (0.4, 1.0, 3.0)),)), None)
    assert patch is not None and st.route is None and st.route_until_m is None
    assert st.seen_map is not None and len(st.seen_map) > 0  # the map is kept all the same
    assert not any(isinstance(e, RoutePlanned) for e in events)


# ------------------------------------------------------------------ climb from rest


def test_from_rest_the_goal_aim_climbs_no_steeper_than_the_near_field_allows() -> None:
    # 0.7 m below a goal plane 3 m ahead: the straight climb (13 deg) leaves the
    # camera's vertical view just past the near field, from rest where the rollout
    # starts at the vehicle; the aim is lowered to the allowed slope, and flown
    # (the aim not carried past the plane, planner.arrival: the goal point itself)
    goal = Goal(3.0, 0.0, 1.7)
    p = (0.0, 0.0, 1.0)
    point = ArrivalConfig(at_cruise=False)
    off = _planner(PlannerConfig(escape=FIXED.model_copy(update={"near_climb_deg": 0.0}), route=NO_ROUTE, arrival=point))
    st, patch, events = off.step(off.initial_state(_vs(0.0, p), goal), _vs(0.0, p), _render(p), None)
    assert patch is None
    assert any(isinstance(e, PatchDiscarded) and e.reason is DiscardReason.OUT_OF_VIEW for e in events)
    pl = _planner(CFG.model_copy(update={"arrival": point}))
    st, patch, events = pl.step(pl.initial_state(_vs(0.0, p), goal), _vs(0.0, p), _render(p), None)
    assert patch is not None and st.mode is Mode.GOAL
    rise = 3.0 * np.tan(np.radians(CFG.escape.near_climb_deg))
    np.testing.assert_allclose(st.reference_W, (3.0, 0.0, 1.0 + rise))
    # from a start well ahead of the vehicle (in flight) the aim is the goal itself
    q = (1.0, 0.0, 1.0)
    st, patch, _ = pl.step(pl.initial_state(_vs(0.0, p), goal), _vs(0.0, p, (1.0, 0, 0)), _render(p), _qe(0.01, q, (1.0, 0, 0)))
    np.testing.assert_array_equal(st.reference_W, goal.p_W)


def test_the_thesis_preset_aims_straight_at_the_goal_from_rest() -> None:
    goal = Goal(3.0, 0.0, 1.5)
    p = (0.0, 0.0, 1.0)
    pl = _planner(THESIS)
    st, _, _ = pl.step(pl.initial_state(_vs(0.0, p), goal), _vs(0.0, p), _render(p), None)
    np.testing.assert_array_equal(st.reference_W, goal.p_W)


def test_when_the_route_engages_the_next_look_is_toward_its_aim() -> None:
    # a yawing planner blocked at rest: the step that engages the route neither scans
    # nor backs out; the next one finds the route, and its first scan heads toward
    # the route's aim, not the goal
    pl = _planner(PlannerConfig())
    st = pl.initial_state(_vs(0.0), GOAL)
    frame = _render((0, 0, 1.5), boxes=WIDE)
    st, patch, _ = pl.step(st, _vs(0.0), frame, None)
    assert patch is None
    t = 1.5 * CFG.escape.backout_after_s
    st, patch, events = pl.step(st, _vs(t), frame, None)
    assert st.route_until_m is not None and st.route is None and patch is None
    assert not any(isinstance(e, (YawScan, BackedOut)) for e in events)
    st, patch, events = pl.step(st, _vs(t + 0.1), frame, None)
    assert st.route is not None and not st.route.direct
    scans = [e for e in events if isinstance(e, YawScan)]
    assert len(scans) == 1 and patch is not None  # the turn in place
    d = st.route.aim_W - np.array([0.0, 0.0, 1.5])
    assert d[1] > 1.0  # round the box's end: well off the goal heading (0)
    assert scans[0].yaw_to_rad == pytest.approx(np.arctan2(d[1], d[0]), abs=1e-6)


@pytest.mark.parametrize("case", ["free", "blocked", "thesis", "other queue"])
def test_escape_is_left_mid_patch_when_the_goal_rollout_from_the_queue_is_free(case: str) -> None:
    # G(ESCAPE -> GOAL) is checked at every frame: from the queued ESCAPE patch's
    # sample a replan lead ahead, whose rest the GOAL patch then replaces (no point
    # memory: the box is gone from the second frame, as if it had been a glimpse)
    cfg = (THESIS if case == "thesis" else STILL).model_copy(update={"point_memory": PointMemoryConfig(enabled=False)})
    pl = _planner(cfg)
    p, v = np.array([0.5, 0.0, 1.5]), np.array([1.0, 0.0, 0.0])
    box = [((2.6, 0.0, 1.5), (0.5, 1.0, 4.0))]
    st, patch, _ = pl.step(pl.initial_state(_vs(1.9, p), GOAL), _vs(2.0, p), _render(p, boxes=box), _qe(2.0, p, v))
    assert st.mode is Mode.ESCAPE and patch is not None
    now = 2.1
    assert patch.t_s[-1] - now > cfg.replan_lead_s  # the queue reaches beyond the lead
    end = patch.end()
    if case == "other queue":
        end = replace(end, p_W=end.p_W + 0.1)
    frame = _render(p + 0.1 * v, boxes=box if case == "blocked" else ())
    st2, early, events = pl.step(st, _vs(now, p + 0.1 * v, v), frame, end)
    if case != "free":
        assert early is None and events == () and st2.mode is Mode.ESCAPE
        return
    assert st2.mode is Mode.GOAL and early is not None
    sw = [e for e in events if isinstance(e, ModeSwitch)]
    assert len(sw) == 1 and (sw[0].source, sw[0].target) == (Mode.ESCAPE, Mode.GOAL)
    i = int(np.searchsorted(patch.t_s, now + cfg.replan_lead_s))
    s = patch.sample(i)
    np.testing.assert_allclose(sw[0].x_s[0::2], s.p_W)
    r = pl.engine.rollout(LawMode.GOAL, s.t_s, s.p_W, s.v_W, GOAL.p_W, a0_W=s.a_W)
    np.testing.assert_allclose(early.p_W, r.p_W[1 : len(early) + 1])
    # pushed, it replaces the queued escape from that sample on
    assert patch.t_s[i] < early.t_s[0] < patch.t_s[-1]


@pytest.mark.parametrize(
    "goal_y, face_deg, v, faces",
    [
        (3.7, 15.0, 0.0, True),  # about 17 deg off the heading, from rest
        (3.7, 25.0, 0.0, False),  # within the limit
        (3.7, 0.0, 0.0, False),  # off (the thesis preset)
        (1.0, 15.0, 0.0, False),  # nearly straight ahead
        (4.5, 15.0, 0.8, False),  # moving: the rollout starts ahead, in view
    ],
)
def test_from_rest_a_way_on_that_leaves_sideways_is_faced_first(
    goal_y: float, face_deg: float, v: float, faces: bool
) -> None:
    cfg = YAWING.model_copy(update={"escape": YAWING.escape.model_copy(update={"face_from_rest_deg": face_deg})})
    pl = _planner(cfg)
    goal = Goal(12.0, goal_y, 1.5)
    st = pl.initial_state(_vs(0.0), goal)
    p = np.array([0.0, 0.0, 1.5])
    vel = np.array([v, 0.0, 0.0])
    st2, patch, events = pl.step(st, _vs(1.0, p, vel), _render(p), _qe(1.0, p, vel))
    assert patch is not None and st2.mode is Mode.GOAL
    turns = [e for e in events if isinstance(e, FaceTurn)]
    assert bool(turns) is faces
    if faces:
        # a turn in place to the direction the GOAL rollout leaves in
        r = pl.engine.rollout(LawMode.GOAL, 1.0, p, vel, goal.p_W, a0_W=np.zeros(3))
        d = r.p_W[:, :2] - p[:2]
        first = d[np.flatnonzero(np.hypot(d[:, 0], d[:, 1]) >= 0.3)[0]]
        assert turns[0].yaw_to_rad == pytest.approx(np.arctan2(first[1], first[0]))
        assert turns[0].yaw_to_rad > np.radians(15.0)
        np.testing.assert_allclose(patch.p_W, np.tile(p, (len(patch), 1)))
        assert not patch.v_W.any() and patch.yaw_rad[-1] == pytest.approx(turns[0].yaw_to_rad)
        # from the view it turned to, the way on is flown
        yaw = float(patch.yaw_rad[-1])
        R = np.array([[np.cos(yaw), -np.sin(yaw), 0], [np.sin(yaw), np.cos(yaw), 0], [0, 0, 1]])
        frame = DepthFrame(_render(p).depth_m, 0.0, R, p, CAMERA)  # empty: the same from any heading
        end = TrajectorySample(float(patch.t_s[-1]), p, np.zeros(3), np.zeros(3), yaw)
        vs = VehicleState(stamp_s=float(patch.t_s[-1]), p_W=p, v_W=np.zeros(3), R_WB=R)
        _, flown, events2 = pl.step(st2, vs, frame, end)
        assert flown is not None and flown.v_W.any() and not any(isinstance(e, FaceTurn) for e in events2)
    else:
        assert patch.v_W.any()


def test_the_state_update_is_dataclasses_replace_field_for_field() -> None:
    from dataclasses import fields

    from app.planning.hybrid import _evolve

    vs = VehicleState(stamp_s=0.0, p_W=np.array([0.0, 0.0, 1.5]), v_W=np.zeros(3))
    state = _planner().initial_state(vs, GOAL)
    a = _evolve(state, last_ok_s=3.0, switches=2, route_until_m=1.5)
    b = replace(state, last_ok_s=3.0, switches=2, route_until_m=1.5)
    for f in fields(state):
        assert getattr(a, f.name) is getattr(b, f.name) or getattr(a, f.name) == getattr(b, f.name), f.name
    assert (state.last_ok_s, state.switches, state.route_until_m) != (3.0, 2, 1.5)  # the original is untouched
    with pytest.raises(TypeError, match="no field 'last_ok'"):
        _evolve(state, last_ok=1.0)
    with pytest.raises(AttributeError):
        a.switches = 3  # type: ignore[misc]  # still frozen


# ---------------------------------------------------------------- arrival at cruise


def _fly_free(cfg: PlannerConfig, goal: Goal, p0=(0.0, 0.0, 1.5), t_max: float = 40.0, boxes=()):
    """Lockstep with a perfect tracker (free space, or boxes): (state, flown samples (t, p, v), patches)."""
    pl = _planner(cfg)
    p = np.asarray(p0, float)
    st = pl.initial_state(_vs(0.0, p), goal)
    queue: Trajectory | None = None
    t, flown, patches = 0.0, [], []
    while t < t_max and st.outcome is Outcome.RUNNING:
        v = np.zeros(3)
        if queue is not None:
            i = min(int(np.searchsorted(queue.t_s, t)), len(queue) - 1)
            p, v = queue.p_W[i], (queue.v_W[i] if i < len(queue) - 1 else np.zeros(3))
        qe = None if queue is None or queue.t_s[-1] < t else queue.end()
        st, patch, _ = pl.step(st, _vs(t, p, v), _render(p, boxes=boxes), qe)
        if patch is not None:
            patches.append(patch)
            queue = patch if qe is None else Trajectory.concat([queue, patch])
        flown.append((t, p.copy(), v.copy()))
        t += 1 / 30
    return st, flown, patches


def test_the_goal_law_crosses_the_plane_at_cruise_and_stops_on_it() -> None:
    pl = _planner()
    v_max = CFG.limits.v_max_m_s
    st = pl.initial_state(_vs(0.0), GOAL)
    p0 = np.array([GOAL.x_m - 2.0, 0.0, 1.5])
    qe = TrajectorySample(1.2, p0, np.array([v_max, 0.0, 0.0]), np.zeros(3), 0.0)
    st1, patch, _ = pl.step(st, _vs(1.0, p0 - 0.3), _render(p0), qe)
    assert patch is not None and st1.mode is Mode.GOAL
    # it ends at rest on or past the plane, not short of it, and not far past it
    assert np.all(patch.v_W[-1] == 0.0)
    assert GOAL.x_m - CFG.goal_tolerance_m <= patch.p_W[-1, 0] <= GOAL.x_m + 1.0
    # at cruise until the stop: no slowing into the goal point on the way
    speed = np.linalg.norm(patch.v_W, axis=1)
    braking = int(np.flatnonzero(np.diff(speed) < -1e-9)[0])
    assert speed[braking] == pytest.approx(v_max, abs=0.02)
    assert patch.p_W[braking, 0] > GOAL.x_m - 1.0
    # on the checked rollout: it never goes past the rollout's end
    rollout = pl.engine.rollout(LawMode.GOAL, 1.2, p0, qe.v_W, st1.reference_W, a0_W=qe.a_W)
    assert patch.p_W[-1, 0] <= rollout.p_W[-1, 0]
    assert check_rollout(pl.checker, _render(p0), rollout).state is CollisionState.FREE
    # nothing is planned after it: at its end the guard fires
    st2, patch2, events = pl.step(st1, _vs(4.0, patch.p_W[-1]), _render(patch.p_W[-1]), patch.end())
    assert st2.outcome is Outcome.SUCCESS and patch2 is None
    assert any(isinstance(e, GoalReached) for e in events)


def test_far_from_the_plane_the_goal_law_aims_at_the_goal_point() -> None:
    pl = _planner()
    st = pl.initial_state(_vs(0.0), GOAL)
    st1, _, _ = pl.step(st, _vs(1.0), _render((0, 0, 1.5)), _qe(1.2, (0.3, 0, 1.5), (1.0, 0, 0)))
    np.testing.assert_array_equal(st1.reference_W, GOAL.p_W)
    near = np.array([GOAL.x_m - 3.0, 0.0, 1.5])
    st2, _, _ = pl.step(st, _vs(1.0, near - 0.3), _render(near), _qe(1.2, near, (1.0, 0, 0)))
    assert st2.reference_W[0] > GOAL.x_m + 1.0  # carried beyond the plane
    np.testing.assert_array_equal(st2.reference_W[1:], GOAL.p_W[1:])


def test_arriving_at_cruise_reaches_the_goal_sooner_than_converging_on_it() -> None:
    on, flown_on, _ = _fly_free(CFG, GOAL)
    off_cfg = CFG.model_copy(update={"arrival": ArrivalConfig(at_cruise=False)})
    off, flown_off, _ = _fly_free(off_cfg, GOAL)
    assert on.outcome is Outcome.SUCCESS and off.outcome is Outcome.SUCCESS
    t_on, t_off = flown_on[-1][0], flown_off[-1][0]
    # 12 m at 1.5 m/s: the LQR slows from 2.8 m out, a stop from 0.6 m
    assert t_on < t_off - 0.5
    # flown at cruise to within a stop's distance of the plane
    fast = [p[0] for t, p, v in flown_on if np.linalg.norm(v) >= 0.95 * CFG.limits.v_max_m_s]
    assert max(fast) > GOAL.x_m - 1.0
    fast_off = [p[0] for t, p, v in flown_off if np.linalg.norm(v) >= 0.95 * CFG.limits.v_max_m_s]
    assert max(fast_off) < GOAL.x_m - 1.5
    # both end at rest on or past the plane, and the stop is not an overshoot
    for flown in (flown_on, flown_off):
        assert GOAL.x_m - CFG.goal_tolerance_m <= flown[-1][1][0] <= GOAL.x_m + 1.0


def test_a_route_corner_is_passed_not_crept_up_to() -> None:
    pl = _planner(ROUTED)
    carry = ROUTED.route.corner_carry_m
    assert carry > 0.0
    tol = ROUTED.goal_tolerance_m  # within it the route is found again
    for d0, v0 in ((1.0, 0.0), (1.5, 0.5), (3.0, 1.5), (6.0, 1.5)):
        aim = np.array([d0, 0.0, 1.5])
        reached = []
        for ref in (aim + (carry, 0, 0), aim):
            r = pl.engine.rollout(LawMode.GOAL, 0.0, (0, 0, 1.5), (v0, 0, 0), ref, n_steps=600)
            k = int(np.flatnonzero(np.linalg.norm(r.p_W - aim, axis=1) <= tol)[0])
            reached.append((r.t_s[k], float(np.linalg.norm(r.v_W[k]))))
        (t_pass, v_pass), (t_creep, v_creep) = reached
        assert t_pass < t_creep - 0.3
        assert v_pass > 1.5 * v_creep and v_pass >= 0.6


# an escape point passed, not stopped at (escape.pass_carry_m); the way to the goal
# left closed (exit_when_goal_free off), so that only the passing guard can fire
PASSING = PlannerConfig(escape=FIXED.model_copy(update={"exit_when_goal_free": False}), route=NO_ROUTE)


def _escaping(pl: HybridPlanner, point, p0):
    st = pl.initial_state(_vs(0.0), GOAL)
    esc = EscapeResult(point_W=np.asarray(point, float), direction=EscapeDirection.LEFT, distance_m=0.5, checked=1)
    return replace(st, mode=Mode.ESCAPE, reference_W=pl._passing_reference(esc.point_W, np.asarray(p0, float)), escape=esc)


def test_the_escape_references_of_a_batch_are_the_floats_of_the_norm_formula() -> None:
    pl = _planner()
    carry, tol = pl.cfg.escape.pass_carry_m, pl.cfg.goal_tolerance_m
    rng = np.random.default_rng(2)
    p0 = np.array([0.3, -0.2, 1.5])
    pts = np.concatenate([rng.normal(p0, 2.0, (200, 3)), p0 + rng.normal(0.0, tol / 4, (5, 3))])
    got = pl._passing_references(pts, p0)
    for point, ref in zip(pts, got):
        d = point - p0
        n = float(np.linalg.norm(d))
        want = point + d * (carry / n) if n > tol else point
        np.testing.assert_array_equal(ref, want)


def test_the_escape_reference_is_the_point_carried_beyond_it_on_the_line_from_the_start() -> None:
    pl = _planner()
    carry = pl.cfg.escape.pass_carry_m
    assert carry > 0.0
    p0, point = np.array([0.5, 0.0, 1.5]), np.array([3.0, 1.0, 1.9])
    ref = pl._passing_reference(point, p0)
    d = point - p0
    np.testing.assert_allclose(ref, point + carry * d / np.linalg.norm(d))  # on the 3-D line, climbing on
    # within goal_tolerance_m of the point, and in the thesis preset, the point itself
    near = point + np.array([0.0, pl.cfg.goal_tolerance_m - 1e-6, 0.0])
    np.testing.assert_array_equal(pl._passing_reference(point, near), point)
    np.testing.assert_array_equal(_planner(THESIS)._passing_reference(point, p0), point)
    # a GOAL -> ESCAPE switch resets the law to it, the switch's V_2 is taken there,
    # and the patch flown is the checked rollout toward it
    frame = _render((0, 0, 1.5), boxes=[((2.6, 0.0, 1.5), (0.5, 1.0, 4.0))])
    v0 = np.array([0.5, 0.0, 0.0])
    st2, patch, events = pl.step(pl.initial_state(_vs(0.0), GOAL), _vs(1.0), frame, _qe(1.2, p0, v0))
    assert st2.mode is Mode.ESCAPE and patch is not None
    np.testing.assert_allclose(st2.reference_W, pl._passing_reference(st2.escape.point_W, p0))
    assert np.linalg.norm(st2.reference_W - st2.escape.point_W) == pytest.approx(carry)
    sw = next(e for e in events if isinstance(e, ModeSwitch))
    np.testing.assert_allclose(sw.reference_W, st2.reference_W)
    r = pl.engine.rollout(LawMode.ESCAPE, 1.2, p0, v0, st2.reference_W, a0_W=np.zeros(3))
    np.testing.assert_allclose(patch.p_W, r.p_W[1 : len(patch) + 1])
    assert check_rollout(pl.checker, frame, r, st2.seen, st2.seen_map).state is CollisionState.FREE


def test_an_escape_point_is_passed_at_speed_and_left_there() -> None:
    p0, v0 = np.array([0.5, 0.0, 1.5]), np.array([1.5, 0.0, 0.0])
    point = np.array([1.6, 0.4, 1.5])
    pl = _planner(PASSING)
    st = _escaping(pl, point, p0)
    st1, patch, events = pl.step(st, _vs(1.0, p0 - 0.3), _render(p0), _qe(1.2, p0, v0))
    assert patch is not None and st1.mode is Mode.ESCAPE
    # cut at its first sample past the point (across the plane normal to the line from p0)
    u = (point[:2] - p0[:2]) / np.linalg.norm(point[:2] - p0[:2])
    ahead = (patch.p_W[:, :2] - point[:2]) @ u
    assert ahead[-1] >= 0.0 and np.all(ahead[:-1] < 0.0)
    assert len(patch) < pl.engine.n_h
    # at speed, so its checked tail is held for a stop, from where the patch ends
    assert np.linalg.norm(patch.v_W[-1]) > 2 * PASSING.stop_speed_m_s
    assert st1.tail is not None and st1.tail.t_s[0] == pytest.approx(patch.t_s[-1])
    np.testing.assert_allclose(st1.tail.p_W[0], patch.p_W[-1])
    # the next step leaves ESCAPE there, at speed
    end = patch.end()
    st2, _, events = pl.step(st1, _vs(end.t_s - 0.2, end.p_W - 0.2 * end.v_W, end.v_W), _render(end.p_W), end)
    sw = [e for e in events if isinstance(e, ModeSwitch) and (e.source, e.target) == (Mode.ESCAPE, Mode.GOAL)]
    assert len(sw) == 1 and np.linalg.norm(sw[0].x_s[1::2]) > 2 * PASSING.stop_speed_m_s
    # without the carry the law slows into the point: a full T_h, still short of it, no switch
    still = PASSING.model_copy(update={"escape": PASSING.escape.model_copy(update={"pass_carry_m": 0.0})})
    pl0 = _planner(still)
    st0 = replace(_escaping(pl0, point, p0), reference_W=point.copy())
    st1, patch, events = pl0.step(st0, _vs(1.0, p0 - 0.3), _render(p0), _qe(1.2, p0, v0))
    assert patch is not None and len(patch) == pl0.engine.n_h
    assert not any(isinstance(e, ModeSwitch) for e in events)


def test_a_rollout_that_curved_past_the_side_of_the_point_leaves_escape_at_its_reference_at_rest() -> None:
    pl = _planner(PASSING)
    p0, point = np.array([0.5, 0.0, 1.5]), np.array([3.0, 1.0, 1.5])
    st = _escaping(pl, point, p0)
    ref = st.reference_W
    # at rest at the carried reference: past the point anyway, and the thesis's guard
    at = ref + np.array([0.0, 0.1, 0.0])
    st1, _, events = pl.step(st, _vs(5.0, at), _render(at), _qe(5.0, at))
    assert st1.mode is Mode.GOAL and any(isinstance(e, ModeSwitch) for e in events)
    # short of the point, moving: nothing fires
    short = point - np.array([0.4, 0.0, 0.0])
    st2, _, events = pl.step(st, _vs(5.0, short), _render(short), _qe(5.0, short, (1.0, 0.0, 0.0)))
    assert st2.mode is Mode.ESCAPE and not any(isinstance(e, ModeSwitch) for e in events)


def test_a_flight_round_a_box_passes_its_escape_points_sooner_than_stopping_at_them() -> None:
    boxes = [((5.0, 0.0, 1.5), (0.6, 0.6, 4.0))]
    goal = Goal(12.0, 0.0, 1.5)
    runs = {}
    for carry in (PASSING.escape.pass_carry_m, 0.0):
        cfg = PASSING.model_copy(update={"escape": PASSING.escape.model_copy(update={"pass_carry_m": carry})})
        st, flown, _ = _fly_free(cfg, goal, boxes=boxes)
        assert st.outcome is Outcome.SUCCESS
        runs[carry] = flown
    passing, stopping = runs[PASSING.escape.pass_carry_m], runs[0.0]
    assert passing[-1][0] < stopping[-1][0] - 0.5
    # past the box it never came to rest on the way (the stopping flight does)
    def slowest_between(flown, x0, x1):
        return min(np.linalg.norm(v) for t, p, v in flown if x0 < p[0] < x1)
    assert slowest_between(passing, 2.0, 7.0) > 1.0
    assert slowest_between(stopping, 2.0, 7.0) <= PASSING.stop_speed_m_s


def test_the_planner_keeps_a_view_every_every_s_for_keep_s_and_starts_afresh_when_time_goes_back() -> None:
    pl = _planner(CFG.model_copy(update={"views": ViewsConfig(keep_s=1.0, every_s=0.25)}))
    st = pl.initial_state(_vs(0.0), GOAL)
    still = _render((0, 0, 1.5))

    def at(t: float) -> DepthFrame:
        return DepthFrame(still.depth_m, t, still.R_WB, still.p_WB_W, CAMERA)

    for k in range(16):  # frames every 0.1 s
        st, _, _ = pl.step(st, _vs(0.1 * k), at(0.1 * k), None)
    assert [round(v.stamp_s, 6) for v in st.views] == [0.6, 0.9, 1.2, 1.5]
    assert all(v.checker is pl.checker for v in st.views)
    st, _, _ = pl.step(st, _vs(1.6), at(0.2), None)  # a replay started again
    assert [v.stamp_s for v in st.views] == [0.2]
    off = _planner(CFG.model_copy(update={"views": ViewsConfig(enabled=False)}))
    st_off, _, _ = off.step(off.initial_state(_vs(0.0), GOAL), _vs(0.0), at(0.0), None)
    assert st_off.views == ()


def test_blocked_at_rest_by_rollouts_that_only_leave_the_view_it_faces_the_way_on_instead_of_backing_out() -> None:
    # at rest facing -y in open space, the goal along +x: every GOAL rollout leaves
    # the view sideways. Long past the scan's wait, still creeping (so no scan), the
    # planner turns to face the rollout, not back out along the trail
    cfg = PlannerConfig(route=NO_ROUTE)
    pl = _planner(cfg)
    R = np.array([[0.0, 1.0, 0.0], [-1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])  # yaw -90 deg
    p, v = np.array([1.0, 0.0, 1.5]), np.array([0.0, -0.1, 0.0])
    depth = np.full((CAMERA.height_px, CAMERA.width_px), 11.0, dtype=np.float32)
    frame = DepthFrame(depth, 0.0, R, p, CAMERA)
    trail = np.array([[1.0, 0.1 * k, 1.5] for k in range(10, -1, -1)])  # came along -y
    st = pl.initial_state(VehicleState(stamp_s=0.0, p_W=p, R_WB=R), GOAL)
    wait = 4.0 * cfg.escape.backout_after_s
    st = replace(st, trail_W=trail, last_ok_s=-wait)
    vs = VehicleState(stamp_s=0.0, p_W=p, v_W=v, R_WB=R)
    st2, patch, events = pl.step(st, vs, frame, None)
    assert any(isinstance(e, PatchDiscarded) and e.reason is DiscardReason.OUT_OF_VIEW for e in events)
    turns = [e for e in events if isinstance(e, FaceTurn)]
    assert len(turns) == 1 and patch is not None and not any(isinstance(e, BackedOut) for e in events)
    assert turns[0].yaw_from_rad == pytest.approx(-math.pi / 2)
    assert abs(turns[0].yaw_to_rad) < math.radians(20.0)  # toward +x, where the goal lies (the creep bends it)
    np.testing.assert_allclose(patch.p_W, np.broadcast_to(p, patch.p_W.shape))  # in place
    # where a collision blocks the way (a wall 0.9 m ahead), it backs out as before
    pl2 = _planner(cfg)
    ahead = np.array([[0.1 * k, 0.0, 1.5] for k in range(11)])  # came along +x
    st = replace(pl2.initial_state(_vs(0.0, p), GOAL), trail_W=ahead, last_ok_s=-wait)
    _, _, events = pl2.step(st, _vs(0.0, p, (0.1, 0.0, 0.0)), _render(p, wall_x=1.9), None)
    assert any(isinstance(e, BackedOut) for e in events) and not any(isinstance(e, FaceTurn) for e in events)


# ------------------------------------------------------------------ the flown path

FLOWN = CFG.model_copy(update={"flown": FlownConfig(enabled=True)})


def test_a_plan_clear_of_a_box_is_a_collision_when_the_vehicle_would_fly_into_it() -> None:
    # the queued end and the rollout run along y = 0, a box's near face at y = 0.9
    # (0.73 m beyond the body); the vehicle, behind the queued end, still moves
    # sideways at 2 m/s
    box = [((2.75, 1.2, 1.5), (1.5, 0.6, 3.0))]
    frame = _render((0, 0, 1.5), box)
    qe = _qe(1.2, (0.4, 0.0, 1.5), (2.0, 0.0, 0.0))
    off = _vs(1.0, (0.0, 0.0, 1.5), (2.0, 2.0, 0.0))
    on = _vs(1.0, (0.0, 0.0, 1.5), (2.0, 0.0, 0.0))
    pl = _planner(FLOWN)
    assert pl.flown is not None
    st = pl.initial_state(_vs(0.0), GOAL)
    st1, patch, events = pl.step(st, off, frame, qe)
    hit = [e for e in events if isinstance(e, CollisionPredicted)]
    assert hit and hit[0].mode is Mode.GOAL and st1.mode is Mode.ESCAPE
    rollout = pl.engine.rollout(LawMode.GOAL, 1.2, qe.p_W, qe.v_W, GOAL.p_W, a0_W=np.zeros(3))
    plan_only = check_rollout(pl.checker, frame, rollout)
    assert plan_only.state is CollisionState.FREE and not plan_only.flown
    verdict = pl._check(st1, frame, [rollout])[0]
    assert verdict.state is CollisionState.COLLISION and verdict.flown and verdict.index is not None
    # the vehicle flying along the plan: the same rollout is flown
    st2, patch, events = pl.step(st, on, frame, qe)
    assert patch is not None and st2.mode is Mode.GOAL and events == ()
    # and with the flown path off (the default), the plan alone decides, as in the thesis
    off_pl = _planner()
    assert off_pl.flown is None and CFG.flown == FlownConfig(enabled=False)
    st3, patch, events = off_pl.step(off_pl.initial_state(_vs(0.0), GOAL), off, frame, qe)
    assert patch is not None and st3.mode is Mode.GOAL and events == () and st3.vehicle is None


def test_the_flown_path_starts_from_the_vehicle_and_flies_the_queue_before_the_rollout() -> None:
    pl = _planner(FLOWN)
    st = pl.initial_state(_vs(0.0), GOAL)
    st1, patch, _ = pl.step(st, _vs(1.0, (0.0, 0.0, 1.5), (1.0, 0.0, 0.0)), _render((0, 0, 1.5)), _qe(1.0, (0.0, 0.0, 1.5), (1.0, 0.0, 0.0)))
    assert patch is not None and st1.queued is not None
    # the next rollout starts at the queued end; the vehicle is 0.3 m to its side at
    # the queue's start: the flown path is off the plan there and comes back toward it
    end = patch.end()
    now = float(patch.t_s[0])
    veh = _vs(now, patch.p_W[0] + (0.0, 0.3, 0.0), patch.v_W[0])
    st2 = replace(st1, vehicle=veh)
    rollout = pl.engine.rollout(LawMode.GOAL, end.t_s, end.p_W, end.v_W, GOAL.p_W, a0_W=end.a_W)
    flown = pl._flown_at(st2, rollout.t_s, rollout.p_W, rollout.v_W, rollout.a_W)
    assert flown is not None
    at, farthest = flown
    assert at.shape == rollout.p_W.shape
    assert farthest == pytest.approx(float(np.max(np.linalg.norm(at - rollout.p_W, axis=1))))
    side = at[:, 1] - rollout.p_W[:, 1]
    assert 0.0 < side[-1] < side[0] < 0.3  # closing in on the plan over the queue and the rollout
    # a plan wholly past is not predicted
    assert pl._flown_at(replace(st1, vehicle=_vs(end.t_s + 10.0)), rollout.t_s, rollout.p_W, rollout.v_W, rollout.a_W) is None
