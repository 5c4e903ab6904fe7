"""Each failsafe, with its fault injected through the fake PX4 and its camera, while the
real Supervisor flies a short obstacle-field mission through the real mavsdk library.

The simulator runs in a thread of the test process (so a test can block the event loop
with ``time.sleep`` and the autopilot keeps flying); faults are switched on when the
mission reaches its RUNNING phase, at the simulator's boot-relative time of that moment.
"""

from __future__ import annotations

import asyncio
import socket
import time
from typing import Any

import pytest

from app.config import FailsafeConfig, ObstacleFieldMission
from app.missions.base import Outcome
from app.runtime.depth import ZmqDepthSource
from app.runtime.supervisor import Supervisor
from app.runtime.vehicle import MavsdkVehicle
from app.sim.fake_px4 import Px4Mode
from app.sim.faults import BatteryDrop, FaultConfig, Takeover, TimeWindow

pytestmark = pytest.mark.integration

# fast landings: disarm 0.5 s after touchdown
PARAMS = {"COM_DISARM_LAND": 0.5}


def _free_tcp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _mission(**failsafe: float) -> ObstacleFieldMission:
    """An empty world, 5 m to the goal plane at 1.2 m: about 6 s of RUNNING."""
    return ObstacleFieldMission(
        mission="obstacle_field",
        takeoff_altitude_m=1.2,
        start_W_m=(0.0, 0.0, 1.2),
        cruise_altitude_m=1.2,
        goal_x_m=5.0,
        timeout_s=60.0,
        failsafe=FailsafeConfig(**failsafe),
    )


async def _fly(start_sim, cfg, at_running=None, timeout_s: float = 60.0) -> tuple[Any, Supervisor, Any]:
    """Fly ``cfg``; call ``at_running(sim, sup)`` once RUNNING begins. Return (report, sup, sim)."""
    depth_url = f"tcp://127.0.0.1:{_free_tcp_port()}"
    sim = start_sim(depth_url=depth_url, params=dict(PARAMS), world=cfg.world, world_start_W=cfg.start_W_m,
                    world_goal_W=(cfg.goal_x_m, cfg.goal_y_m, cfg.cruise_altitude_m))
    vehicle = MavsdkVehicle(f"udpin://127.0.0.1:{sim.port}", arm_timeout_s=10.0)
    sup = Supervisor(cfg, vehicle, ZmqDepthSource(depth_url))

    async def trigger() -> None:
        while sup._phase != "running":
            await asyncio.sleep(0.02)
        res = at_running(sim, sup)
        if asyncio.iscoroutine(res):
            await res

    try:
        async with asyncio.timeout(timeout_s):
            task = asyncio.create_task(trigger()) if at_running is not None else None
            report = await sup.run()
            if task is not None:
                task.cancel()
    finally:
        await vehicle.close()
    return report, sup, sim


def _faults_from_now(sim, **kw: Any) -> None:
    sim.set_faults(FaultConfig(**kw))


def _left_offboard_s(sim, after_s: float) -> float | None:
    """Simulator time of the first switch out of offboard after ``after_s``."""
    for t, mode in sim.px4.mode_history:
        if t >= after_s and mode is not Px4Mode.OFFBOARD:
            return t
    return None


async def test_stale_depth_brakes_to_a_hold_and_planning_resumes_with_fresh_frames(start_sim):
    cfg = _mission(depth_stale_s=0.25, depth_lost_land_s=3.0)

    def lose_depth(sim, sup):
        t = sim.px4.now_s() + 0.5
        _faults_from_now(sim, depth_losses=(TimeWindow(at_s=t, duration_s=1.2),))

    report, sup, sim = await _fly(start_sim, cfg, lose_depth)
    assert report.outcome is Outcome.SUCCESS, report
    h = sup.health()
    assert h["depth_holds"] >= 1 and not h["depth_hold_active"]
    assert sup.streamer.stats.brakes >= 1  # the queue was dropped: the streamer braked
    assert h["depth"]["accepted"] > 50


async def test_depth_lost_longer_than_the_land_timeout_lands_with_outcome_failsafe(start_sim):
    cfg = _mission(depth_stale_s=0.25, depth_lost_land_s=1.0)

    def lose_depth(sim, sup):
        _faults_from_now(sim, depth_losses=(TimeWindow(at_s=sim.px4.now_s(), duration_s=60.0),))

    report, sup, sim = await _fly(start_sim, cfg, lose_depth)
    assert report.outcome is Outcome.FAILSAFE
    assert "depth lost" in report.report["reason"]
    assert not sim.px4.armed and Px4Mode.LAND in [m for _, m in sim.px4.mode_history]


async def test_link_cut_is_a_failsafe_and_the_vehicle_lands_once_the_link_returns_in_hold(start_sim):
    cfg = _mission(telemetry_timeout_s=0.5, link_recover_s=10.0)
    t_cut: list[float] = []

    def cut(sim, sup):
        t_cut.append(sim.px4.now_s() + 0.3)
        _faults_from_now(sim, link_cuts=(TimeWindow(at_s=t_cut[0], duration_s=2.5),))

    report, sup, sim = await _fly(start_sim, cfg, cut)
    assert report.outcome is Outcome.FAILSAFE
    assert "telemetry stale" in report.report["reason"]
    # PX4's offboard-loss failsafe took it to hold; the link came back; depthpilot landed it
    modes = [m for t, m in sim.px4.mode_history if t >= t_cut[0]]
    assert modes[:1] == [Px4Mode.HOLD] and Px4Mode.LAND in modes
    assert not sim.px4.armed


async def test_pilot_takeover_stops_streaming_and_commands_nothing(start_sim):
    cfg = _mission()
    t_take: list[float] = []

    def take_over(sim, sup):
        t_take.append(sim.px4.now_s() + 0.5)
        _faults_from_now(sim, takeovers=(Takeover(at_s=t_take[0], mode="posctl"),))

    report, sup, sim = await _fly(start_sim, cfg, take_over)
    assert report.outcome is Outcome.FAILSAFE
    assert "posctl" in report.report["reason"] and report.report["failsafe"] == "release"
    count = sim.px4.offboard.count
    await asyncio.sleep(1.0)
    # no Land, no Hold: the pilot's mode stays; and no setpoint re-sends any more
    assert sim.px4.mode is Px4Mode.POSCTL and sim.px4.armed
    assert [m for t, m in sim.px4.mode_history if t >= t_take[0]] == [Px4Mode.POSCTL]
    assert sim.px4.offboard.count == count


async def test_blocked_event_loop_loses_offboard_within_the_stall_bound(start_sim):
    cfg = _mission(loop_stall_s=0.4)
    t_block: list[float] = []

    async def block(sim, sup):
        await asyncio.sleep(0.5)
        t_block.append(sim.px4.now_s())
        time.sleep(2.0)  # the whole event loop hangs; MAVSDK would re-send the last setpoint

    report, sup, sim = await _fly(start_sim, cfg, block)
    t_left = _left_offboard_s(sim, t_block[0])
    assert t_left is not None and t_left - t_block[0] < 0.4 + 0.4
    assert sup.loop_watchdog.tripped.is_set()
    assert report.outcome is Outcome.FAILSAFE and "stalled" in report.report["reason"]
    assert not sim.px4.armed  # then landed, once the loop ran again


async def test_low_battery_lands(start_sim):
    cfg = _mission(battery_land_fraction=0.25)

    def drain(sim, sup):
        _faults_from_now(sim, battery_drops=(BatteryDrop(at_s=sim.px4.now_s(), fraction=0.1),))

    report, sup, sim = await _fly(start_sim, cfg, drain)
    assert report.outcome is Outcome.FAILSAFE and "battery" in report.report["reason"]
    assert not sim.px4.armed and Px4Mode.LAND in [m for _, m in sim.px4.mode_history]
