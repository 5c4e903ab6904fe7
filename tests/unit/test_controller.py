"""The PX4-like cascade: setpoint semantics, limits, parameters."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.errors import ConfigError, SetpointError
from app.sim.controller import G_M_S2, Px4Controller, Px4Params, Setpoint, _constrain_xy
from app.sim.dynamics import SimVehicle

NAN = math.nan


def _hover(params: Px4Params | None = None, alt: float = 2.5) -> SimVehicle:
    sim = SimVehicle(params=params)
    sim.advance(6.0, Setpoint.position([0, 0, alt], 0.0), True)
    return sim


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(p_W=[0, 0]), "3 components"),
        (dict(p_W=[0, 0, math.inf]), "finite or NaN"),
        (dict(p_W=[0, NAN, 1], v_W=[0, 0, 0]), "x and y"),
        (dict(v_W=[1, 0, NAN]), "axis z"),
        (dict(), "axis x"),
        (dict(p_W=[0, 0, 1], yaw_rad=math.inf), "yaw_rad"),
    ],
)
def test_invalid_setpoint_is_rejected_with_reason(kwargs: dict, message: str) -> None:
    with pytest.raises(SetpointError, match=message):
        Setpoint(**kwargs)


def test_setpoint_arrays_are_read_only_copies() -> None:
    p = np.array([1.0, 2.0, 3.0])
    sp = Setpoint.position(p)
    p[0] = 9.0
    assert sp.p_W[0] == 1.0
    with pytest.raises(ValueError):
        sp.p_W[0] = 5.0


def test_params_overrides_validate_names_and_values() -> None:
    p = Px4Params().with_overrides({"MPC_XY_P": 1.2})
    assert p.MPC_XY_P == 1.2 and Px4Params().MPC_XY_P == 0.95
    assert p.as_dict()["MPC_XY_VEL_P_ACC"] == 1.8
    with pytest.raises(ConfigError, match="MPC_XY_PP"):
        Px4Params().with_overrides({"MPC_XY_PP": 1.0})
    with pytest.raises(ConfigError, match="MPC_TILTMAX_AIR"):
        Px4Params(MPC_TILTMAX_AIR=95.0)
    with pytest.raises(ConfigError, match="MPC_XY_P"):
        Px4Params(MPC_XY_P=math.nan)


def test_constrain_xy_keeps_the_position_part_first() -> None:
    # position part alone already exceeds the limit: the feed-forward is dropped
    assert _constrain_xy(3.0, 0.0, 0.0, 5.0, 2.0) == pytest.approx((2.0, 0.0))
    # below the limit the sum is kept
    assert _constrain_xy(0.5, 0.0, 0.5, 0.0, 2.0) == pytest.approx((1.0, 0.0))
    # otherwise the feed-forward is cut so that the norm is the limit
    x, y = _constrain_xy(1.0, 0.0, 0.0, 5.0, 2.0)
    assert x == pytest.approx(1.0) and math.hypot(x, y) == pytest.approx(2.0)


def test_tilt_is_limited_to_tiltmax_for_a_huge_acceleration_request() -> None:
    ctl = Px4Controller(Px4Params(), 0.004)
    sp = Setpoint(a_W=[50.0, 0.0, 0.0], p_W=[NAN, NAN, 0.0])
    thr = ctl.position_velocity(sp, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), 0.0)
    tilt = math.degrees(math.atan2(math.hypot(thr[0], thr[1]), thr[2]))
    assert tilt == pytest.approx(45.0, abs=0.5)
    assert math.sqrt(sum(t * t for t in thr)) <= 1.0 + 1e-9


def test_hover_thrust_is_mpc_thr_hover_at_rest() -> None:
    ctl = Px4Controller(Px4Params(MPC_THR_HOVER=0.4), 0.004)
    thr = ctl.position_velocity(Setpoint.position([0, 0, 2]), (0.0, 0.0, 2.0), (0.0, 0.0, 0.0), 0.0)
    assert thr == pytest.approx((0.0, 0.0, 0.4))


def test_horizontal_speed_respects_mpc_xy_vel_max() -> None:
    sim = _hover(Px4Params(MPC_XY_VEL_MAX=2.0))
    far = Setpoint.position([40.0, 0.0, 2.5], 0.0)
    peak = 0.0
    for _ in range(40):
        sim.advance(0.25, far, True)
        peak = max(peak, float(np.hypot(*sim.state.v_W[:2])))
    assert 1.8 < peak <= 2.05


def test_climb_and_descent_respect_vertical_speed_limits() -> None:
    sim = _hover()
    sim.advance(4.0, Setpoint.position([0, 0, 20.0], 0.0), True)
    assert sim.state.v_W[2] == pytest.approx(3.0, abs=0.1)
    sim.advance(8.0, Setpoint.position([0, 0, 0.5], 0.0), True)
    sim.advance(1.0, Setpoint.position([0, 0, 0.5], 0.0), True)
    v_dn = []
    sim2 = _hover(alt=15.0)
    for _ in range(20):
        sim2.advance(0.25, Setpoint.position([0, 0, 1.0], 0.0), True)
        v_dn.append(sim2.state.v_W[2])
    assert min(v_dn) == pytest.approx(-1.5, abs=0.1)


def test_velocity_only_setpoint_does_not_pull_back_to_a_position() -> None:
    sim = _hover()
    sim.advance(4.0, Setpoint(p_W=[NAN, NAN, 2.5], v_W=[0.0, 1.0, NAN], yaw_rad=0.0), True)
    sim.advance(4.0, Setpoint(p_W=[NAN, NAN, 2.5], v_W=[0.0, 0.0, NAN], yaw_rad=0.0), True)
    # it stopped where it got to instead of returning to y = 0
    assert sim.state.p_W[1] > 3.0
    assert abs(sim.state.v_W[1]) < 0.15  # the drag integrator unwinds slowly


def test_yaw_setpoint_is_tracked_and_nan_keeps_heading() -> None:
    sim = _hover()
    sim.advance(4.0, Setpoint.position([0, 0, 2.5], yaw_rad=1.0), True)
    assert sim.state.yaw_rad == pytest.approx(1.0, abs=0.02)
    sim.advance(3.0, Setpoint.position([1, 0, 2.5]), True)
    assert sim.state.yaw_rad == pytest.approx(1.0, abs=0.02)


def test_acceleration_feed_forward_alone_accelerates() -> None:
    sim = _hover()
    sim.advance(1.0, Setpoint(p_W=[NAN, NAN, 2.5], a_W=[1.0, 0.0, NAN], yaw_rad=0.0), True)
    # 1 m/s^2 for 1 s against drag (1 /s): about 1 - e^-1 = 0.63 m/s, less the jerk onset
    assert 0.4 < sim.state.v_W[0] < 0.7
    assert G_M_S2 == pytest.approx(9.80665)


def test_yaw_rate_setpoint_turns_at_that_rate_when_yaw_is_free() -> None:
    sim = _hover()
    sp = Setpoint(p_W=[0.0, 0.0, 2.5], yaw_rate_rad_s=0.5)
    sim.advance(1.0, sp, True)  # spin up
    yaw0 = sim.state.yaw_rad
    sim.advance(2.0, sp, True)
    assert sim.state.yaw_rad - yaw0 == pytest.approx(1.0, abs=0.05)


def test_set_params_in_flight_takes_effect() -> None:
    sim = _hover()
    far = Setpoint.position([200.0, 0.0, 2.5], 0.0)
    sim.advance(4.0, far, True)
    assert np.hypot(*sim.state.v_W[:2]) > 4.0
    sim.set_params(Px4Params(MPC_XY_VEL_MAX=1.0))
    sim.advance(15.0, far, True)  # the drag integrator, wound up at speed, unwinds slowly
    assert np.hypot(*sim.state.v_W[:2]) == pytest.approx(1.0, abs=0.1)
