"""The quadrotor model of thesis section 2.1 (eqs. 2.4-2.8) and its ground contact."""

from __future__ import annotations

import math
import time

import numpy as np
import pytest

from app.config import VehicleConfig
from app.errors import ConfigError
from app.frames import euler_zxy_from_R, rotation_zxy
from app.sim.controller import G_M_S2
from app.sim.dynamics import Setpoint, SimVehicle, _R_zxy


def test_disarmed_vehicle_rests_on_the_ground_and_is_landed() -> None:
    sim = SimVehicle(p0_W=(1.0, 2.0, 0.0))
    sim.advance(1.0, None, False)
    s = sim.state
    assert s.p_W == pytest.approx([1.0, 2.0, 0.0])
    assert np.all(s.v_W == 0.0)
    assert sim.on_ground and sim.landed


def test_armed_without_setpoint_idles_on_the_ground() -> None:
    sim = SimVehicle()
    sim.advance(1.0, None, True)
    assert sim.state.p_W[2] == 0.0
    assert 0.0 < sim.state.thrust_n < VehicleConfig().mass_kg * G_M_S2
    assert sim.landed


def test_hover_thrust_equals_the_weight() -> None:
    sim = SimVehicle()
    sim.advance(8.0, Setpoint.position([0, 0, 2.0], 0.0), True)
    s = sim.state
    assert s.p_W == pytest.approx([0, 0, 2.0], abs=0.01)
    assert s.thrust_n == pytest.approx(0.9 * G_M_S2, rel=0.01)
    assert not sim.on_ground and not sim.landed


def test_disarming_in_the_air_falls_and_stops_at_the_ground_without_bounce() -> None:
    sim = SimVehicle()
    sim.advance(6.0, Setpoint.position([0, 0, 3.0], 0.0), True)
    z = []
    for _ in range(500):
        sim.step(None, False)
        z.append(sim.state.p_W[2])
    assert min(z) == 0.0 and z[-1] == 0.0
    first = z.index(0.0)
    assert all(h == 0.0 for h in z[first:])
    # free fall from 3 m against drag takes a little over sqrt(2 h / g) = 0.78 s
    assert 0.75 < first * sim.dt_s < 1.0


def test_armed_without_setpoint_in_the_air_holds_position() -> None:
    sim = SimVehicle()
    sim.advance(12.0, Setpoint.position([1.0, -1.0, 2.0], 0.0), True)
    p_then = sim.state.p_W
    sim.advance(3.0, None, True)
    assert sim.state.p_W == pytest.approx(p_then, abs=0.05)
    assert sim.state.p_W == pytest.approx([1.0, -1.0, 2.0], abs=0.1)


@pytest.mark.parametrize("motor, axis, sign", [(1, 0, +1), (3, 0, -1), (2, 1, +1), (0, 1, -1)])
def test_one_rotor_pushing_harder_torques_the_body_about_the_right_axis(motor: int, axis: int, sign: int) -> None:
    # eq. 2.5 with body y to the left: a left rotor (2) rolls right side down (+x),
    # a back rotor (3) pitches nose down (+y)
    sim = SimVehicle(p0_W=(0, 0, 5.0))
    sim._p[2] = 5.0
    sim._contact = False
    F = [2.0, 2.0, 2.0, 2.0]
    F[motor] = 3.0
    sim._F = F
    sim._motor_alpha = 0.0  # hold the rotor forces
    sim.step(None, False)
    w = sim.state.omega_B
    assert math.copysign(1.0, w[axis]) == sign
    assert abs(w[axis]) > 10 * abs(w[(axis + 1) % 2])


def test_yaw_torque_follows_rotor_drag() -> None:
    sim = SimVehicle(p0_W=(0, 0, 5.0))
    sim._contact = False
    sim._F = [3.0, 2.0, 3.0, 2.0]
    sim._motor_alpha = 0.0
    sim.step(None, False)
    assert sim.state.omega_B[2] > 0.0


def test_rotation_matches_frames_eq_2_1() -> None:
    for phi, theta, psi in [(0.1, -0.2, 0.3), (-0.4, 0.25, -2.0)]:
        R = np.array(_R_zxy(phi, theta, psi)).reshape(3, 3)
        assert R == pytest.approx(rotation_zxy(phi, theta, psi))


def test_euler_rates_eq_2_7_integrate_the_body_rates() -> None:
    # a constant body rate for a short time: R must follow dR/dt = R [omega]_x
    sim = SimVehicle(p0_W=(0, 0, 50.0))
    sim._contact = False
    sim._eul = [0.2, -0.1, 0.5]
    omega = np.array([0.3, -0.2, 0.4])
    R0 = sim.state.R_WB
    sim._w = list(omega)
    sim._F = [0.0] * 4
    sim._kw = 0.0
    sim._Ix = sim._Iy = sim._Iz = 1e9  # no angular acceleration
    sim.advance(0.2, None, False)
    wx = np.array([[0, -omega[2], omega[1]], [omega[2], 0, -omega[0]], [-omega[1], omega[0], 0]])
    from scipy.linalg import expm

    expected = R0 @ expm(wx * 0.2)
    assert sim.state.R_WB == pytest.approx(expected, abs=2e-3)
    assert euler_zxy_from_R(sim.state.R_WB) == pytest.approx(sim.state.euler_rad, abs=1e-9)


def test_wind_drifts_a_disarmed_vehicle_only_in_the_air() -> None:
    sim = SimVehicle(wind_W=(3.0, 0.0, 0.0))
    sim.advance(1.0, None, False)
    assert sim.state.p_W[0] == 0.0
    held = SimVehicle(wind_W=(3.0, 0.0, 0.0))
    hold = Setpoint.position([0, 0, 2.0], 0.0)
    held.advance(5.0, hold, True)
    pushed_m = held.state.p_W[0]
    held.advance(30.0, hold, True)
    # pushed downwind first, then the velocity integrator rejects the steady wind
    assert pushed_m > 0.5
    assert held.state.p_W[:2] == pytest.approx([0.0, 0.0], abs=0.15)


def test_invalid_construction_is_rejected() -> None:
    with pytest.raises(ConfigError, match="dt_s"):
        SimVehicle(dt_s=0.0)
    with pytest.raises(ConfigError, match="p0_W"):
        SimVehicle(p0_W=(0.0, math.nan, 0.0))
    with pytest.raises(ConfigError, match="max_thrust_n"):
        SimVehicle(VehicleConfig(mass_kg=2.0))


def test_one_step_is_cheap_enough_for_250_hz_with_a_wide_margin() -> None:
    sim = SimVehicle()
    sp = Setpoint.pva([1.0, 0.5, 2.0], [0.5, 0.0, 0.0], [0.1, 0.0, 0.0], 0.0)
    sim.advance(0.4, sp, True)
    t0 = time.perf_counter()
    sim.advance(2.0, sp, True)
    per_step_s = (time.perf_counter() - t0) / 500
    assert per_step_s < 0.4e-3  # 10 % of a 4 ms step, even on a loaded machine
