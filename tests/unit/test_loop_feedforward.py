"""The feed-forward that makes PX4's position loop fly a planned trajectory.

The loop is simulated here from its equations (PX4's cascade per axis, drag, an
attitude lag), written independently of :class:`app.planning.loop.LoopModel`'s
transfer function: what is tested is the derivation of
``a_sp = (1 + K_d + tau D) a + D v + tau j``.
"""

from __future__ import annotations

import numpy as np
import pytest

from app.missions.base import min_jerk_trajectory
from app.planning.loop import LoopModel, Px4PositionGains, feedforward
from app.planning.trajectory import Trajectory


def _fly(traj: Trajectory, model: LoopModel, dt: float = 0.001) -> np.ndarray:
    """Positions flown at the trajectory's sample times by the cascade of ``model`` (x axis)."""
    g = model.gains
    kp, kv, ki, kd = g.xy_p, g.xy_vel_p, g.xy_vel_i, g.xy_vel_d
    tau, drag = model.attitude_tau_s, model.drag_per_s
    T = float(traj.t_s[1] - traj.t_s[0])
    p, v, a_thr, integ = float(traj.p_W[0, 0]), float(traj.v_W[0, 0]), 0.0, 0.0  # at rest
    out = []
    sub = int(round(T / dt))
    for i in range(len(traj)):
        out.append(p)
        p_sp, v_sp, a_sp = traj.p_W[i, 0], traj.v_W[i, 0], traj.a_W[i, 0]
        for _ in range(sub):
            acc = a_thr - drag * v  # the measured acceleration
            e_v = kp * (p_sp - p) + v_sp - v
            a_cmd = kv * e_v + integ - kd * acc + a_sp
            integ += ki * e_v * dt
            a_thr += (a_cmd - a_thr) / tau * dt
            v += acc * dt
            p += v * dt
    return np.array(out)


def _smooth_move(duration_s: float = 6.0) -> Trajectory:
    """A rest-to-rest 3 m move with a hover before and after (min jerk, 50 Hz)."""
    move = min_jerk_trajectory(1.0, np.zeros(3), np.array([3.0, 0.0, 0.0]), duration_s, 0.02, 0.0)
    before = Trajectory.concat([Trajectory.hold(t, np.zeros(3), 0.0) for t in 0.02 * np.arange(50)])
    after = Trajectory.concat([Trajectory.hold(move.t_s[-1] + 0.02 * k, move.p_W[-1], 0.0) for k in range(1, 150)])
    return Trajectory.concat([before, move, after])


@pytest.mark.parametrize("model", [LoopModel(), LoopModel(drag_per_s=0.4, attitude_tau_s=0.2)])
def test_the_loop_flies_the_planned_path_only_with_the_feedforward(model: LoopModel) -> None:
    plan = _smooth_move()
    plain = np.abs(_fly(plan, model) - plan.p_W[:, 0])
    comp = np.abs(_fly(feedforward(plan, model), model) - plan.p_W[:, 0])
    assert plain.max() > 0.1  # the plain feed-forward lags by a tenth of a metre and more
    assert comp.max() < 0.1 * plain.max()  # ... the compensated one by almost nothing
    assert comp.max() < 0.02


def test_only_the_acceleration_changes_and_by_the_formula() -> None:
    plan = _smooth_move()
    model = LoopModel(drag_per_s=0.7, attitude_tau_s=0.15)
    ff = feedforward(plan, model)
    np.testing.assert_array_equal(ff.t_s, plan.t_s)
    np.testing.assert_array_equal(ff.p_W, plan.p_W)
    np.testing.assert_array_equal(ff.v_W, plan.v_W)
    np.testing.assert_array_equal(ff.yaw_rad, plan.yaw_rad)
    g = Px4PositionGains()
    i = 150  # mid-move
    jerk = (plan.a_W[i + 1] - plan.a_W[i - 1]) / 0.04
    kd = np.array([g.xy_vel_d, g.xy_vel_d, g.z_vel_d])
    expect = (1 + kd + 0.15 * 0.7) * plan.a_W[i] + 0.7 * plan.v_W[i] + 0.15 * jerk
    np.testing.assert_allclose(ff.a_W[i], expect, atol=1e-12)
    # at rest nothing is fed forward
    np.testing.assert_array_equal(ff.a_W[:40], 0.0)


def test_the_jerk_term_is_clipped_at_an_acceleration_step() -> None:
    n = 20
    a = np.zeros((n, 3))
    a[10:, 1] = 2.0  # a step of 2 m/s^2 from one sample to the next
    plan = Trajectory(0.02 * np.arange(n), np.zeros((n, 3)), np.zeros((n, 3)), a, np.zeros(n))
    model = LoopModel(drag_per_s=0.0, attitude_tau_s=0.1)
    free = feedforward(plan, model)
    clipped = feedforward(plan, model, jerk_max_m_s3=5.0)
    # unclipped the jerk term alone is tau * 2 / 0.04 = 5 m/s^2 for the two samples at the step
    assert free.a_W[9, 1] == pytest.approx(5.0)
    assert clipped.a_W[9, 1] == pytest.approx(0.1 * 5.0)
    assert clipped.a_W[10, 1] == pytest.approx((1 + Px4PositionGains().xy_vel_d) * 2.0 + 0.5)
