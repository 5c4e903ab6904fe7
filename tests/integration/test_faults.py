"""Each injected fault shows its effect on the wire, to mavsdk and to a bare MAVLink peer."""

from __future__ import annotations

import asyncio

import pytest
from mavsdk.plugins.action import ActionError
from mavsdk.plugins.offboard import PositionNedYaw
from mavsdk.plugins.telemetry import FlightMode
from pymavlink.dialects.v20 import common as mavlink

from app.errors import ConfigError, UsageError
from app.sim.fake_px4 import Px4Mode
from app.sim.faults import FaultConfig, TimeWindow, load_faults, parse_fault_args

pytestmark = pytest.mark.integration


def _count(msgs, kind: str) -> int:
    return sum(1 for _, m in msgs if m.get_type() == kind)


def test_fault_specs_parse_from_the_command_line_and_yaml(tmp_path):
    cfg = parse_fault_args(["loss=0.2", "latency=0.05", "cut=5:2", "arming-denied", "gps-loss=1:3", "seed=7"])
    assert cfg.loss_fraction == 0.2 and cfg.latency_s == 0.05 and cfg.arming_denied and cfg.seed == 7
    assert cfg.link_cut(6.0) and not cfg.link_cut(7.0) and cfg.gps_lost(3.9) and not cfg.gps_lost(4.0)
    f = tmp_path / "faults.yaml"
    f.write_text("loss_fraction: 0.1\nlink_cuts:\n  - {at_s: 2.0, duration_s: 1.0}\n")
    assert load_faults(f) == FaultConfig(loss_fraction=0.1, link_cuts=(TimeWindow(at_s=2.0, duration_s=1.0),))
    f.write_text("loss_fraction: 0.1\nlink_cutz: []\n")
    with pytest.raises(ConfigError, match=r"faults.yaml:2"):
        load_faults(f)
    for bad in (["loss=abc"], ["cut=5"], ["warp=9"], ["loss=1.5"]):
        with pytest.raises(UsageError):
            parse_fault_args(bad)


def test_packet_loss_thins_the_streams(start_sim, raw_peer):
    sim = start_sim(faults=FaultConfig(loss_fraction=0.4, seed=1))
    peer = raw_peer(sim.port)
    peer.receive(0.3)
    msgs = peer.receive(2.0)
    n = _count(msgs, "ATTITUDE")  # 100 Hz without loss
    assert 200 * 0.6 * 0.75 < n < 200 * 0.6 * 1.25
    assert sim.link_faults.dropped["out"] > 0


def test_added_latency_delays_every_answer(start_sim, raw_peer):
    sim = start_sim(faults=FaultConfig(latency_s=0.15))
    peer = raw_peer(sim.port)
    peer.receive(0.5)
    result, rtt_s = peer.command(mavlink.MAV_CMD_REQUEST_MESSAGE, mavlink.MAVLINK_MSG_ID_AUTOPILOT_VERSION)
    assert result == mavlink.MAV_RESULT_ACCEPTED
    assert 0.3 <= rtt_s < 0.6  # 0.15 s each way


async def test_arming_denied_fault_rejects_every_arm(start_sim, mavsdk_connect):
    sim = start_sim(faults=FaultConfig(arming_denied=True))
    async with mavsdk_connect(sim.port) as c:
        await asyncio.sleep(0.5)
        h = await c.telemetry.health()
        assert h.is_global_position_ok and not h.is_armable
        with pytest.raises(ActionError):
            await c.action.arm()
        assert not sim.px4.armed
        assert any("Arming denied" in text for _, text in sim.px4.events)


async def test_gps_loss_makes_position_unhealthy_and_blocks_arming_until_it_returns(start_sim, mavsdk_connect):
    sim = start_sim(faults=FaultConfig(gps_losses=(TimeWindow(at_s=0.0, duration_s=3.0),)))
    async with mavsdk_connect(sim.port) as c:
        await asyncio.sleep(0.5)
        h = await c.telemetry.health()
        assert not h.is_global_position_ok and not h.is_local_position_ok and not h.is_armable
        assert (await c.telemetry.gps_info()).num_satellites == 0
        with pytest.raises(ActionError):
            await c.action.arm()
        await c.wait_healthy(timeout_s=5.0)
        assert sim.px4.now_s() >= 3.0
        await c.action.arm()


async def test_link_cut_in_offboard_engages_the_offboard_loss_failsafe(start_sim, mavsdk_connect):
    sim = start_sim(params={"COM_OBL_RC_ACT": 5, "MIS_TAKEOFF_ALT": 1.5})  # loss -> Hold
    async with mavsdk_connect(sim.port) as c:
        await c.wait_healthy()
        await c.action.arm()
        await c.action.takeoff()
        await c.wait_mode(FlightMode.HOLD, 8.0)
        await c.offboard.set_position_ned(PositionNedYaw(0.0, 0.0, -1.5, 0.0))
        await asyncio.sleep(1.1)
        await c.offboard.start()
        await c.wait_mode(FlightMode.OFFBOARD, 3.0)  # the next 1 Hz heartbeat
        t_cut = sim.px4.now_s()
        sim.set_faults(FaultConfig(link_cuts=(TimeWindow(at_s=t_cut, duration_s=2.0),)))
        await asyncio.sleep(2.3)
        # the setpoints (still sent by mavsdk) never arrived: Hold after COM_OF_LOSS_T
        t_hold = next(t for t, m in reversed(sim.px4.mode_history) if m == Px4Mode.HOLD)
        assert t_hold - t_cut == pytest.approx(1.0, abs=0.15)
        assert sim.link_faults.dropped["in"] > 10 and sim.link_faults.dropped["out"] > 100
        await c.wait_mode(FlightMode.HOLD, 3.0)  # and the client learns it once the link is back
        assert sim.px4.armed and -(await c.telemetry.position_velocity_ned()).position.down_m > 1.0
