"""The path the vehicle will fly from where it is (app.planning.loop.FlownPath)."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.frames import G_M_S2
from app.planning.loop import FlownPath, LoopModel, feedforward
from app.planning.trajectory import Trajectory
from app.sim.controller import Setpoint
from app.sim.dynamics import SimVehicle

T = 0.02


def _plan(t0: float, n: int, p0, v0, a_of_t) -> Trajectory:
    """A plan at T from (p0, v0), integrating the acceleration a_of_t(t) (3,)."""
    t = t0 + T * np.arange(n)
    P, V, A = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    p, v = np.array(p0, float), np.array(v0, float)
    for k in range(n):
        a = np.asarray(a_of_t(t[k]), float)
        P[k], V[k], A[k] = p, v, a
        p = p + v * T + 0.5 * a * T * T
        v = v + a * T
    return Trajectory(t, P, V, A, np.zeros(n))


def _level(a_xy=(0.0, 0.0)) -> np.ndarray:
    """An attitude whose thrust gives the horizontal acceleration ``a_xy`` at hover."""
    z = np.array([a_xy[0], a_xy[1], G_M_S2])
    z /= np.linalg.norm(z)
    x = np.cross([0.0, 1.0, 0.0], z)
    x /= np.linalg.norm(x)
    return np.column_stack([x, np.cross(z, x), z])


def test_a_vehicle_at_rest_under_a_hover_setpoint_stays_there() -> None:
    fp = FlownPath()
    plan = _plan(0.0, 60, (1.0, 2.0, 1.5), (0.0, 0.0, 0.0), lambda t: (0.0, 0.0, 0.0))
    path, farthest = fp.fly(0.0, plan.p_W[0], np.zeros(3), np.eye(3), plan.t_s, plan.p_W, plan.v_W, plan.a_W)
    assert path.shape == (60, 3) and farthest < 1e-12
    np.testing.assert_allclose(path, plan.p_W, atol=1e-12)


def test_a_vehicle_on_a_consistent_plan_stays_on_it_behind_by_the_delay() -> None:
    # cruising at 3 m/s against the drag: level thrust tilted for D v, on the plan
    plan = _plan(0.0, 150, (0.0, 0.0, 1.5), (3.0, 0.0, 0.0), lambda t: (0.0, 0.0, 0.0))
    args = (0.0, plan.p_W[0], plan.v_W[0], _level((3.0, 0.0)), plan.t_s, plan.p_W, plan.v_W, plan.a_W)
    path, _ = FlownPath(drag_per_s=1.0, delay_s=0.0).fly(*args)
    assert float(np.max(np.linalg.norm(path - plan.p_W, axis=1))) < 0.01
    # each setpoint acting 0.1 s late, the vehicle falls behind toward 3 m/s x 0.1 s
    # (at the position loop's pace, about a second an e-fold)
    late, farthest = FlownPath(drag_per_s=1.0, delay_s=0.1).fly(*args)
    lag = plan.p_W[:, 0] - late[:, 0]
    assert np.all(np.diff(lag) >= -1e-9) and 0.2 < lag[-1] <= 0.3 + 1e-9
    assert farthest == pytest.approx(float(np.max(np.linalg.norm(late - plan.p_W, axis=1))))
    np.testing.assert_allclose(late[:, 1:], plan.p_W[:, 1:], atol=1e-9)


def test_a_vehicle_moving_off_the_plan_overshoots_toward_its_velocity_and_comes_back() -> None:
    # the plan holds still; the vehicle passes its start at 2 m/s sideways
    fp = FlownPath()
    plan = _plan(0.0, 150, (0.0, 0.0, 1.5), (0.0, 0.0, 0.0), lambda t: (0.0, 0.0, 0.0))
    path, _ = fp.fly(0.0, plan.p_W[0], np.array([0.0, 2.0, 0.0]), np.eye(3), plan.t_s, plan.p_W, plan.v_W, plan.a_W)
    y = path[:, 1]
    assert 0.3 < float(y.max()) < 1.5  # carried on before the braking takes hold
    assert abs(float(y[-1])) < 0.5 * float(y.max())  # and pulled back toward the plan
    assert np.all(np.abs(path[:, 0]) < 1e-9)


def test_the_horizontal_acceleration_is_bounded_by_the_tilt_and_its_onset_by_the_jerk() -> None:
    fp = FlownPath(drag_per_s=0.0, tilt_max_deg=30.0, onset_jerk_m_s3=8.0, delay_s=0.0)
    far = _plan(0.0, 200, (100.0, 0.0, 1.5), (0.0, 0.0, 0.0), lambda t: (0.0, 0.0, 0.0))
    path, _ = fp.fly(0.0, np.array([0.0, 0.0, 1.5]), np.zeros(3), np.eye(3), far.t_s, far.p_W, far.v_W, far.a_W)
    v = np.diff(path[:, 0]) / T
    a = np.diff(v) / T
    assert float(a.max()) <= G_M_S2 * math.tan(math.radians(30.0)) + 1e-6
    # from level, 0.25 s of onset at 8 m/s^3 (and the attitude's lag) reach at most 2 m/s^2
    assert float(a[:12].max()) <= 8.0 * 0.25 + 1e-6


def test_the_delay_holds_the_response_back() -> None:
    plan = _plan(0.0, 50, (0.0, 0.0, 1.5), (0.0, 0.0, 0.0), lambda t: (0.0, 0.0, 0.0))
    plan = Trajectory(plan.t_s, plan.p_W + np.where(plan.t_s[:, None] > 0.0, [1.0, 0.0, 0.0], 0.0), plan.v_W, plan.a_W, plan.yaw_rad)
    start = np.array([0.0, 0.0, 1.5])
    now, _ = FlownPath(delay_s=0.0).fly(0.0, start, np.zeros(3), np.eye(3), plan.t_s, plan.p_W, plan.v_W, plan.a_W)
    late, _ = FlownPath(delay_s=0.2).fly(0.0, start, np.zeros(3), np.eye(3), plan.t_s, plan.p_W, plan.v_W, plan.a_W)
    assert float(now[8, 0]) > 0.0
    np.testing.assert_allclose(late[:10, 0], 0.0, atol=1e-12)  # the step acts after 10 periods


def test_the_start_is_the_first_setpoint_at_or_after_the_state_and_is_carried_there() -> None:
    fp = FlownPath()
    plan = _plan(1.0, 20, (0.0, 0.0, 1.5), (1.0, 0.0, 0.0), lambda t: (0.0, 0.0, 0.0))
    path, _ = fp.fly(1.05, np.array([0.05, 0.0, 1.5]), np.array([1.0, 0.0, 0.0]), _level((1.0, 0.0)), plan.t_s, plan.p_W, plan.v_W, plan.a_W)
    assert len(path) == 20
    # sample 3 (t = 1.06) is the first at or after the state: carried there at its velocity
    assert path[3, 0] == pytest.approx(0.05 + 1.0 * (plan.t_s[3] - 1.05))
    # the samples already past are where the vehicle is
    np.testing.assert_array_equal(path[:3], np.broadcast_to(path[3], (3, 3)))


def test_a_lead_is_flown_before_the_plan() -> None:
    # the vehicle at the lead's start: flying lead and plan, or the two as one plan,
    # gives the same path at the plan's samples
    fp = FlownPath()
    whole = _plan(0.0, 80, (0.0, 0.0, 1.5), (0.0, 0.0, 0.0), lambda t: (1.0, 0.5, 0.0) if t < 0.6 else (0.0, 0.0, 0.0))
    m = 30
    args = (0.0, whole.p_W[0], np.zeros(3), np.eye(3))
    led, farthest = fp.fly(*args, whole.t_s[m:], whole.p_W[m:], whole.v_W[m:], whole.a_W[m:], lead=(whole.p_W[:m], whole.v_W[:m], whole.a_W[:m]))
    alone, _ = fp.fly(*args, whole.t_s, whole.p_W, whole.v_W, whole.a_W)
    np.testing.assert_allclose(led, alone[m:], atol=1e-12)
    assert farthest == pytest.approx(float(np.max(np.linalg.norm(led - whole.p_W[m:], axis=1))))


def test_bad_input_is_refused() -> None:
    fp = FlownPath()
    plan = _plan(0.0, 5, (0.0, 0.0, 1.5), (0.0, 0.0, 0.0), lambda t: (0.0, 0.0, 0.0))
    with pytest.raises(ValueError, match="no setpoint at or after"):
        fp.fly(1.0, plan.p_W[0], np.zeros(3), np.eye(3), plan.t_s, plan.p_W, plan.v_W, plan.a_W)
    with pytest.raises(ValueError, match="at least two"):
        fp.fly(0.0, plan.p_W[0], np.zeros(3), np.eye(3), plan.t_s[:1], plan.p_W[:1], plan.v_W[:1], plan.a_W[:1])
    for kw in ({"drag_per_s": -1.0}, {"attitude_tau_s": 0.0}, {"onset_jerk_m_s3": math.nan}, {"tilt_max_deg": 90.0}):
        with pytest.raises(ValueError, match="FlownPath"):
            FlownPath(**kw)


def test_it_predicts_the_simulated_autopilot_through_a_turn_far_better_than_the_plan() -> None:
    # the simulator's PX4 cascade (jerk-limited onset, latency, attitude dynamics)
    # flies a plan that cruises along x at 3 m/s and at t = 4 s turns at 3 m/s^2 (a
    # join the vehicle cannot follow at once); from its state at the join, the model
    # predicts where it goes
    loop = LoopModel(drag_per_s=1.0)

    def accel(t: float) -> tuple[float, float, float]:
        if t < 2.0:  # a smooth start to 3 m/s
            return (1.5 * math.pi / 2.0 * math.sin(math.pi * t / 2.0), 0.0, 0.0)
        return (0.0, 0.0, 0.0)

    cruise = _plan(0.0, 200, (0.0, 0.0, 1.5), (0.0, 0.0, 0.0), accel)
    end = cruise.sample(len(cruise) - 1)
    # the turn: centripetal 3 m/s^2 at constant speed
    n = 76
    t = cruise.t_s[-1] + T * np.arange(1, n + 1)
    P, V, A = np.empty((n, 3)), np.empty((n, 3)), np.empty((n, 3))
    p, vv = end.p_W.copy(), end.v_W.copy()
    for k in range(n):
        a = 3.0 * np.array([-vv[1], vv[0], 0.0]) / np.linalg.norm(vv)
        p = p + vv * T + 0.5 * a * T * T
        vv = vv + a * T
        vv *= 3.0 / np.linalg.norm(vv)
        P[k], V[k], A[k] = p, vv, a
    plan = Trajectory.concat([cruise, Trajectory(t, P, V, A, np.zeros(n))])
    sent = feedforward(plan, loop, 4.0)
    sim = SimVehicle(p0_W=(0.0, 0.0, 1.5))
    sim.advance(2.0, Setpoint.position((0.0, 0.0, 1.5), 0.0), armed=True)  # settle in the hover
    flown = []
    join = len(cruise)
    state = None
    for k in range(len(plan)):
        if k == join:
            state = sim.state
        sim.advance(T, Setpoint.pva(sent.p_W[k], sent.v_W[k], sent.a_W[k], 0.0), armed=True)
        flown.append(sim.state.p_W.copy())
    assert state is not None
    truth = np.array(flown)  # the position after each setpoint's period: at t_s[k + 1]
    pred, _ = FlownPath(drag_per_s=1.0).fly(
        float(plan.t_s[join]), state.p_W, state.v_W, state.R_WB, plan.t_s[join:], plan.p_W[join:], plan.v_W[join:], plan.a_W[join:]
    )
    actual = np.vstack([state.p_W, truth[join:-1]])  # at t_s[join:]
    # over the next second (a patch's T_h): about 0.9 m off the plan, 0.3 m off the model
    s = np.s_[:51]
    off_plan = float(np.max(np.linalg.norm(actual[s] - plan.p_W[join:][s], axis=1)))
    off_pred = float(np.max(np.linalg.norm(actual[s] - pred[s], axis=1)))
    assert off_plan > 0.5  # the turn takes the vehicle off its plan
    assert off_pred < 0.5 * off_plan
