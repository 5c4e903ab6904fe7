"""The real mavsdk 4 library flies the fake PX4 as it flies PX4 SITL."""

from __future__ import annotations

import asyncio
import math
import time

import numpy as np
import pytest
from mavsdk.autopilot import Autopilot
from mavsdk.plugins.action import ActionError
from mavsdk.plugins.offboard import OffboardError, PositionNedYaw, VelocityNedYaw
from mavsdk.plugins.telemetry import FlightMode, LandedState
from pymavlink.dialects.v20 import common as mavlink

from app.sim.fake_px4 import DEFAULT_RATES_HZ, Px4Mode

pytestmark = pytest.mark.integration

# as on PX4, a mode or arming change reaches the client with the next 1 Hz heartbeat
HEARTBEAT_WAIT_S = 3.0


async def _north_m(client) -> float:
    return (await client.telemetry.position_velocity_ned()).position.north_m


async def _down_m(client) -> float:
    return (await client.telemetry.position_velocity_ned()).position.down_m


async def _take_off(client, alt_m: float = 2.5) -> None:
    await client.action.arm()
    await client.action.takeoff()
    # a short climb can end before a heartbeat shows Takeoff: wait for the air instead
    await client.wait_for(client.telemetry.in_air, HEARTBEAT_WAIT_S)
    await client.wait_for(lambda: _near_alt(client, alt_m), 10.0)
    # PX4 switches to Hold once within NAV_MC_ALT_RAD
    await client.wait_mode(FlightMode.HOLD, HEARTBEAT_WAIT_S)


async def _near_alt(client, alt_m: float, tol_m: float = 0.15) -> bool:
    return abs(-(await _down_m(client)) - alt_m) < tol_m


async def test_mavsdk_sees_a_healthy_px4_that_rejects_arming_while_booting(start_sim, mavsdk_connect):
    sim = start_sim(boot_delay_s=2.0)
    async with mavsdk_connect(sim.port) as c:
        assert await c.system.autopilot_type() == Autopilot.PX4
        assert await c.telemetry.flight_mode() == FlightMode.HOLD
        if sim.px4.now_s() < 1.5:
            with pytest.raises(ActionError):
                await c.action.arm()
            assert not await c.telemetry.armed()
        h = await c.wait_healthy()
        assert h.is_gyrometer_calibration_ok and h.is_accelerometer_calibration_ok
        assert sim.px4.now_s() >= 2.0  # armable only after the boot delay
        assert await c.action.get_takeoff_altitude() == pytest.approx(2.5)
        await c.action.arm()
        await c.wait_for(c.telemetry.armed, HEARTBEAT_WAIT_S)
        assert await c.telemetry.landed_state() == LandedState.ON_GROUND
        await c.action.disarm()
        await c.wait_for(lambda: _not(c.telemetry.armed()), HEARTBEAT_WAIT_S)


async def _not(coro) -> bool:
    return not await coro


async def test_parameters_are_read_and_written_with_px4_encoding(start_sim, mavsdk_connect):
    sim = start_sim()
    async with mavsdk_connect(sim.port) as c:
        assert await c.param.get_param_float("COM_OF_LOSS_T") == pytest.approx(1.0)
        assert await c.param.get_param_int("COM_OBL_RC_ACT") == 0
        await c.param.set_param_int("COM_OBL_RC_ACT", 4)
        await c.param.set_param_float("MPC_XY_VEL_MAX", 3.0)
        assert await c.param.get_param_int("COM_OBL_RC_ACT") == 4
        assert sim.px4.params.values["COM_OBL_RC_ACT"] == 4
        # controller parameters reach the physics' controller
        assert sim.px4.sim.params.MPC_XY_VEL_MAX == pytest.approx(3.0)


async def test_arming_in_offboard_is_rejected_until_setpoints_have_streamed(start_sim, mavsdk_connect):
    sim = start_sim()
    async with mavsdk_connect(sim.port) as c:
        await c.wait_healthy()
        with pytest.raises(OffboardError):  # mavsdk itself wants a setpoint first
            await c.offboard.start()
        await c.offboard.set_position_ned(PositionNedYaw(0.0, 0.0, 0.0, 0.0))
        await c.offboard.start()
        assert sim.px4.mode == Px4Mode.OFFBOARD  # selected while disarmed
        if sim.px4.now_s() - sim.px4.offboard.stream_start_s < 0.8:
            with pytest.raises(ActionError):
                await c.action.arm()
        await c.wait_mode(FlightMode.OFFBOARD, HEARTBEAT_WAIT_S)  # and the heartbeat says so
        await asyncio.sleep(1.1)
        await c.action.arm()
        await c.wait_for(c.telemetry.armed, HEARTBEAT_WAIT_S)


async def test_full_flight_takeoff_offboard_tracking_failsafe_return_and_disarm(start_sim, mavsdk_connect):
    sim = start_sim(params={"RTL_RETURN_ALT": 3.0, "RTL_DESCEND_ALT": 2.0, "COM_DISARM_LAND": 0.5,
                            "MPC_XY_CRUISE": 3.0})
    async with mavsdk_connect(sim.port) as c:
        await c.wait_healthy()
        await c.param.set_param_int("COM_OBL_RC_ACT", 3)  # offboard loss -> Return
        await _take_off(c)
        assert await c.telemetry.in_air()

        # in the air, offboard without a 1 s setpoint stream: ACCEPTED, mode unchanged
        await c.offboard.set_position_ned(PositionNedYaw(0.0, 0.0, -2.5, 0.0))
        await c.offboard.start()  # the ACK says ACCEPTED ...
        await asyncio.sleep(1.2)  # more than a heartbeat period
        assert await c.telemetry.flight_mode() == FlightMode.HOLD  # ... the heartbeat does not
        assert sim.px4.mode == Px4Mode.HOLD
        await c.offboard.start()
        await c.wait_mode(FlightMode.OFFBOARD, HEARTBEAT_WAIT_S)

        # position setpoint: 2 m north
        await c.offboard.set_position_ned(PositionNedYaw(2.0, 0.0, -2.5, 0.0))
        await c.wait_for(lambda: _close_north(c, 2.0, 0.15), 8.0)
        # velocity setpoint: 1 m/s east
        await c.offboard.set_velocity_ned(VelocityNedYaw(0.0, 1.0, 0.0, 0.0))
        await asyncio.sleep(3.0)
        v = (await c.telemetry.position_velocity_ned()).velocity
        assert v.east_m_s == pytest.approx(1.0, abs=0.3)
        assert abs(v.north_m_s) < 0.3 and abs(v.down_m_s) < 0.3

        # setpoints stop (the offboard plugin goes away): the failsafe after COM_OF_LOSS_T
        c.offboard.destroy()
        await c.wait_mode(FlightMode.RETURN_TO_LAUNCH, 3.0)
        last_rx = sim.px4.offboard.last_rx_s
        t_fs = next(t for t, m in reversed(sim.px4.mode_history) if m == Px4Mode.RETURN)
        assert t_fs - last_rx == pytest.approx(1.0, abs=0.1)

        # Return: climb, fly home, land, auto-disarm COM_DISARM_LAND after touchdown
        await c.wait_for(lambda: _not(c.telemetry.armed()), 25.0)
        p = (await c.telemetry.position_velocity_ned()).position
        assert math.hypot(p.north_m, p.east_m) < 0.5
        assert await c.telemetry.landed_state() == LandedState.ON_GROUND
        assert any("Landing detected" in text for _, text in sim.px4.events)


async def _close_north(c, north_m: float, tol_m: float) -> bool:
    return abs(await _north_m(c) - north_m) < tol_m


async def test_land_descends_at_land_speed_then_disarms(start_sim, mavsdk_connect):
    sim = start_sim(params={"COM_DISARM_LAND": 0.5, "MIS_TAKEOFF_ALT": 1.5})
    async with mavsdk_connect(sim.port) as c:
        await c.wait_healthy()
        await _take_off(c, 1.5)
        await c.action.land()
        await c.wait_mode(FlightMode.LAND, HEARTBEAT_WAIT_S)
        await asyncio.sleep(1.0)
        vz = (await c.telemetry.position_velocity_ned()).velocity.down_m_s
        assert vz == pytest.approx(0.7, abs=0.15)  # MPC_LAND_SPEED
        t_land = await c.wait_for(lambda: _not(c.telemetry.armed()), 8.0)
        assert t_land > 1.0


def test_streams_come_at_px4_sitl_rates_and_answer_requests(start_sim, raw_peer):
    sim = start_sim()
    peer = raw_peer(sim.port)
    peer.receive(0.3)  # learn the fake's address
    msgs = peer.receive(2.0)
    counts: dict[int, int] = {}
    for _, m in msgs:
        counts[m.get_msgId()] = counts.get(m.get_msgId(), 0) + 1
    hb = [m for _, m in msgs if m.get_type() == "HEARTBEAT"][0]
    assert (hb.get_srcSystem(), hb.get_srcComponent()) == (1, 1)
    assert hb.autopilot == mavlink.MAV_AUTOPILOT_PX4 and hb.type == mavlink.MAV_TYPE_QUADROTOR
    assert hb.custom_mode == (3 << 24) | (4 << 16)  # AUTO / LOITER: Hold
    for msg_id, hz in DEFAULT_RATES_HZ.items():
        if hz >= 5:
            assert counts.get(msg_id, 0) / 2.0 == pytest.approx(hz, rel=0.25), msg_id

    result, _ = peer.command(mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, mavlink.MAVLINK_MSG_ID_GPS_RAW_INT, 50_000)
    assert result == mavlink.MAV_RESULT_ACCEPTED
    n = sum(1 for _, m in peer.receive(1.0) if m.get_type() == "GPS_RAW_INT")
    assert n == pytest.approx(20, rel=0.3)

    result, _ = peer.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert result == mavlink.MAV_RESULT_ACCEPTED
    result, _ = peer.command(mavlink.MAV_CMD_REQUEST_MESSAGE, 12345)
    assert result == mavlink.MAV_RESULT_UNSUPPORTED
    result, _ = peer.command(mavlink.MAV_CMD_DO_SET_MODE, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, 6, 0)
    assert result == mavlink.MAV_RESULT_ACCEPTED  # disarmed: offboard is selected
    assert sim.px4.mode == Px4Mode.OFFBOARD
    result, _ = peer.command(mavlink.MAV_CMD_COMPONENT_ARM_DISARM, 1.0)
    assert result == mavlink.MAV_RESULT_TEMPORARILY_REJECTED  # no setpoint stream
    assert not sim.px4.armed


def test_a_mode_change_waits_for_the_next_heartbeat_of_the_1_hz_schedule(start_sim, raw_peer):
    sim = start_sim()
    peer = raw_peer(sim.port)
    peer.receive(0.3)
    offboard = 6 << 16  # PX4's custom_mode: main mode in bits 16-23

    def set_mode(main: int, sub: int) -> None:
        peer.send(mavlink.MAVLink_command_long_message(
            1, 1, mavlink.MAV_CMD_DO_SET_MODE, 0, mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED, main, sub, 0, 0, 0, 0))

    # right after a heartbeat, three changes (disarmed, offboard is selected)
    deadline = time.monotonic() + 3.0
    while not any(m.get_type() == "HEARTBEAT" for _, m in peer.receive(0.05)):
        assert time.monotonic() < deadline, "no heartbeat"
    t0 = time.monotonic()
    msgs: list[tuple[float, object]] = []
    for main, sub in ((6, 0), (4, 3), (6, 0)):
        set_mode(main, sub)
        msgs += peer.receive(0.2)
    assert sim.px4.mode == Px4Mode.OFFBOARD
    msgs += peer.receive(2.0 - (time.monotonic() - t0))
    acks = [m for _, m in msgs if m.get_type() == "COMMAND_ACK"]
    assert [a.result for a in acks] == [mavlink.MAV_RESULT_ACCEPTED] * 3
    beats = [(t - t0, m.custom_mode) for t, m in msgs if m.get_type() == "HEARTBEAT"]
    # PX4 sends no heartbeat of its own for a change: two in 2 s (three at a stretch)
    assert 1 <= len(beats) <= 3, beats
    assert beats[0][0] > 0.5  # none right after the commands ...
    assert beats[0][1] == offboard  # ... the next one shows where they ended


def test_position_target_type_mask_is_honoured(start_sim, raw_peer):
    sim = start_sim()
    peer = raw_peer(sim.port)
    peer.receive(0.3)
    # velocity only (positions and accelerations ignored), yaw ignored
    mask = 1 | 2 | 4 | 64 | 128 | 256 | 1024 | 2048
    peer.send(mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, mask, 5.0, 6.0, 7.0, 1.0, -2.0, 0.5, 9.0, 9.0, 9.0, 1.0, 0.0))
    peer.receive(0.1)
    sp = sim.px4.offboard.setpoint
    assert sp is not None
    assert np.isnan(sp.p_W).all() and np.isnan(sp.a_W).all() and math.isnan(sp.yaw_rad)
    np.testing.assert_allclose(sp.v_W, [1.0, 2.0, -0.5])  # NED -> F_W
    # everything ignored: PX4 does not count it as a setpoint
    count = sim.px4.offboard.count
    peer.send(mavlink.MAVLink_set_position_target_local_ned_message(
        0, 1, 1, mavlink.MAV_FRAME_LOCAL_NED, 0b110111111111, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0, 0))
    peer.receive(0.1)
    assert sim.px4.offboard.count == count


def test_sim_process_starts_prints_ready_and_exits_on_sigterm(tmp_path, free_udp_port):
    import json
    import signal
    import subprocess
    import sys

    status = tmp_path / "status.json"
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.sim", "--no-camera", "--mavlink", f"udpout://127.0.0.1:{free_udp_port()}",
         "--status", str(status), "--boot-delay", "0.5"],
        stdout=subprocess.PIPE, text=True,
    )
    try:
        line = proc.stdout.readline()
        assert line.startswith("depthpilot-sim ready ")
        info = json.loads(line.split("ready ", 1)[1])
        assert info["depth"] is None and info["mavlink"].startswith("udpout://127.0.0.1:")
        time.sleep(0.5)
        proc.send_signal(signal.SIGTERM)
        assert proc.wait(10.0) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
    final = json.loads(status.read_text())
    assert final["running"] is False and final["collisions"] == 0 and final["armed"] is False


def _free_tcp_url() -> str:
    import socket

    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"tcp://127.0.0.1:{s.getsockname()[1]}"


def _depth_subscriber(url: str, timeout_ms: int):
    """(context, SUB socket) on the depth publisher at ``url``."""
    import zmq

    ctx = zmq.Context()
    sub = ctx.socket(zmq.SUB)
    sub.setsockopt(zmq.SUBSCRIBE, b"")
    sub.setsockopt(zmq.RCVTIMEO, timeout_ms)
    sub.connect(url)
    return ctx, sub


def test_camera_only_mode_publishes_depth_at_the_autopilots_pose(start_sim):
    import threading

    from app.config import CylinderSpec, WorldConfig
    from app.perception.wire import decode_depth
    from app.sim.server import run_camera_only

    sim = start_sim(p0_W=(1.0, 2.0, 0.0))  # the "real" autopilot: a fake PX4, no camera
    depth_url = _free_tcp_url()
    world = WorldConfig(obstacles=(CylinderSpec(center_xy_W_m=(5.0, 2.0), radius_m=0.5, height_m=4.0),))
    stop = threading.Event()
    cam = threading.Thread(
        target=run_camera_only,
        args=(f"udpin://127.0.0.1:{sim.port}", world, depth_url),
        kwargs={"stop_event": stop, "install_signals": False},
        daemon=True,
    )
    cam.start()
    ctx, sub = _depth_subscriber(depth_url, 3000)
    try:
        frame = None
        for _ in range(5):  # skip frames from before the first pose settled
            frame = decode_depth(sub.recv_multipart())
        assert frame is not None
        np.testing.assert_allclose(frame.p_WB_W, [1.0, 2.0, 0.0], atol=0.02)
        centre = frame.depth_m[frame.depth_m.shape[0] // 2 - 5, frame.depth_m.shape[1] // 2]
        assert 3.0 < float(centre) < 4.0  # the cylinder 4 m ahead, 0.5 m radius, camera 8 cm forward
    finally:
        stop.set()
        cam.join(3.0)
        sub.close(0)
        ctx.term()


def test_camera_only_mode_asks_again_for_a_pose_stream_that_does_not_come():
    # an autopilot that ignores the first requests (lost, or before it restarted)
    import socket
    import threading

    from pymavlink.dialects.v20 import common as mavlink

    from app.config import WorldConfig
    from app.perception.wire import decode_depth
    from app.sim.server import run_camera_only

    ap = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    ap.bind(("127.0.0.1", 0))
    ap.settimeout(0.05)
    mav = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    depth_url = _free_tcp_url()
    stop = threading.Event()
    cam = threading.Thread(
        target=run_camera_only,
        args=(f"udpout://127.0.0.1:{ap.getsockname()[1]}", WorldConfig(), depth_url),
        kwargs={"stop_event": stop, "install_signals": False},
        daemon=True,
    )
    requests = 0
    peer = None

    def autopilot() -> None:
        nonlocal requests, peer
        t0, next_beat = time.monotonic(), 0.0
        parser = mavlink.MAVLink(None)
        while not stop.is_set():
            now = time.monotonic()
            if peer is not None and now >= next_beat:
                next_beat = now + 0.2
                ap.sendto(mav.heartbeat_encode(mavlink.MAV_TYPE_QUADROTOR, mavlink.MAV_AUTOPILOT_PX4, 0, 0, 4).pack(mav), peer)
            if peer is not None and requests >= 4:  # the third and fourth (the second round) are answered
                ms = int((now - t0) * 1000)
                ap.sendto(mav.local_position_ned_encode(ms, 0.0, 0.0, -1.5, 0.0, 0.0, 0.0).pack(mav), peer)
                ap.sendto(mav.attitude_quaternion_encode(ms, 1.0, 0.0, 0.0, 0.0, 0.0, 0.0, 0.0).pack(mav), peer)
            try:
                data, addr = ap.recvfrom(4096)
            except socket.timeout:
                continue
            peer = addr
            for msg in parser.parse_buffer(data) or []:
                if msg.get_type() == "COMMAND_LONG" and msg.command == mavlink.MAV_CMD_SET_MESSAGE_INTERVAL:
                    requests += 1

    ap_thread = threading.Thread(target=autopilot, daemon=True)
    ap_thread.start()
    cam.start()
    ctx, sub = _depth_subscriber(depth_url, 8000)
    try:
        frame = decode_depth(sub.recv_multipart())
        np.testing.assert_allclose(frame.p_WB_W, [0.0, 0.0, 1.5], atol=1e-6)
        assert requests >= 4
    finally:
        stop.set()
        cam.join(3.0)
        ap_thread.join(3.0)
        ap.close()
        sub.close(0)
        ctx.term()
