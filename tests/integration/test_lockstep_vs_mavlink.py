"""The lockstep and the MAVLink paths fly the same setpoints to the same trajectory.

MAVLink path: the real mavsdk streams position + velocity setpoints (a 1 m/s line
north, NED, 50 Hz) to the fake PX4, which flies them in real time. Lockstep path:
app/sim/lockstep.py's LockstepVehicle (the same SimVehicle, the same 4 ms step) is
given, step for step, the setpoints the fake PX4 applied, on simulated time. The two
flown paths (displacements from the offboard start, F_W) must agree within a few
centimetres; and what the fake applied must be what mavsdk was asked to send.
"""

from __future__ import annotations

import asyncio
import time

import numpy as np
import pytest
from mavsdk.plugins.offboard import PositionNedYaw, VelocityNedYaw
from mavsdk.plugins.telemetry import FlightMode

from app.sim.lockstep import LockstepVehicle
from app.state import FlightMode as AppFlightMode

pytestmark = pytest.mark.integration

ALT_M = 2.0
SPEED_M_S = 1.0
RUN_S = 4.0
HOVER_S = 2.0


async def test_lockstep_and_mavlink_paths_fly_the_same_setpoints_to_the_same_trajectory(start_sim, mavsdk_connect):
    sim = start_sim(params={"MIS_TAKEOFF_ALT": ALT_M})
    px4 = sim.px4
    async with mavsdk_connect(sim.port) as c:
        await c.wait_healthy()
        await c.action.arm()
        await c.action.takeoff()
        await c.wait_mode(FlightMode.HOLD, 8.0)
        t_hold_s = px4.now_s()
        await asyncio.sleep(HOVER_S)
        await c.offboard.set_position_velocity_ned(PositionNedYaw(0.0, 0.0, -ALT_M, 0.0), VelocityNedYaw(0, 0, 0, 0))
        await asyncio.sleep(1.1)
        px4.record = True
        await c.offboard.start()
        await c.wait_mode(FlightMode.OFFBOARD, 3.0)  # the next 1 Hz heartbeat
        t0 = time.monotonic()
        while (t := time.monotonic() - t0) < RUN_S:
            north = SPEED_M_S * t
            await c.offboard.set_position_velocity_ned(
                PositionNedYaw(north, 0.0, -ALT_M, 0.0), VelocityNedYaw(SPEED_M_S, 0.0, 0.0, 0.0)
            )
            await asyncio.sleep(0.02)
        px4.record = False

    applied = px4.setpoint_log
    assert len(applied) > RUN_S / px4.dt_s * 0.8
    t_first = applied[0][0]
    poses = [(t, p) for t, p in px4.pose_log if t >= t_first]
    p_mav = np.array([p for _, p in poses])

    # what the fake applied is what mavsdk was asked for, in F_W (north = x, east = -y, down = -z)
    moving = [sp for _, sp in applied if sp.p_W[0] > 0.1]
    assert moving, "the line setpoints never arrived"
    for sp in moving[:: max(1, len(moving) // 20)]:
        np.testing.assert_allclose(sp.v_W, [SPEED_M_S, 0.0, 0.0], atol=1e-6)
        assert sp.p_W[1] == pytest.approx(0.0, abs=1e-9) and sp.p_W[2] == pytest.approx(ALT_M, abs=1e-6)

    # lockstep: same vehicle, same hover, the same setpoints step for step
    lock = LockstepVehicle(px4.sim.vehicle, px4.sim.params, dt_s=px4.dt_s)
    lock.arm()
    lock.takeoff(ALT_M)
    for _ in range(int(10.0 / px4.dt_s)):
        lock.step()
        if lock.mode is AppFlightMode.HOLD:
            break
    assert lock.mode is AppFlightMode.HOLD
    lock.step(t_first - t_hold_s)  # hover as long as the MAVLink vehicle did
    p_lock = []
    by_step = dict((round(t / px4.dt_s), sp) for t, sp in applied)
    sp = applied[0][1]
    lock.send_setpoint(sp.p_W, sp.v_W, sp.a_W, sp.yaw_rad)
    lock.start_offboard()
    for t, _ in poses:
        sp = by_step.get(round(t / px4.dt_s), sp)
        lock.send_setpoint(sp.p_W, sp.v_W, sp.a_W, sp.yaw_rad)
        lock.step()
        p_lock.append(lock.truth.p_W.copy())
    p_lock = np.array(p_lock)

    d_mav = p_mav - p_mav[0]
    d_lock = p_lock - p_lock[0]
    err = np.linalg.norm(d_mav - d_lock, axis=1)
    print(f"lockstep vs MAVLink: max {err.max():.4f} m, rms {np.sqrt(np.mean(err**2)):.4f} m over {d_mav[-1, 0]:.2f} m")
    assert d_mav[-1, 0] > 0.6 * SPEED_M_S * RUN_S  # it really flew the line
    assert err.max() < 0.05, f"max deviation {err.max():.3f} m"
    assert np.sqrt(np.mean(err**2)) < 0.03
