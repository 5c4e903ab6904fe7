"""The MAVSDK vehicle adapter (real mavsdk 4 library) flying the fake PX4.

The fake PX4 runs in a thread of this process on a free UDP port, sending to the
adapter as PX4 SITL sends to an offboard API (udpout -> udpin).
"""

from __future__ import annotations

import asyncio
import socket
import threading
import time

import numpy as np
import pytest

from app.config import VehicleConfig
from app.errors import VehicleError
from app.planning.trajectory import Trajectory
from app.runtime.protocols import VehicleLink
from app.runtime.streamer import SetpointStreamer, TrajectoryQueue, hold_sample
from app.runtime.vehicle import MavsdkVehicle
from app.state import FlightMode, LandedState

fake_px4 = pytest.importorskip("app.sim.fake_px4")
faults = pytest.importorskip("app.sim.faults")

pytestmark = pytest.mark.integration

BOOT_DELAY_S = 4.0
T_S = 0.02


def free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


class FakePx4Thread:
    """The fake PX4 ticking on its own thread at its physics rate."""

    def __init__(self, port: int, boot_delay_s: float, fault_cfg=None, params=None) -> None:
        cfg = fault_cfg or faults.FaultConfig()
        link = fake_px4.MavlinkUdp(f"udpout://127.0.0.1:{port}", faults.LinkFaults(cfg))
        self.px4 = fake_px4.FakePx4(
            VehicleConfig(), link, params=params, faults=cfg, boot_delay_s=boot_delay_s
        )
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True, name="fake px4")

    def _run(self) -> None:
        px4 = self.px4
        while not self._stop.is_set():
            px4.tick()
            delay = px4.t_boot + px4.next_deadline_s() - px4.clock()
            if delay > 0:
                time.sleep(delay)

    def __enter__(self) -> "FakePx4Thread":
        self._thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self._stop.set()
        self._thread.join(timeout=5)
        self.px4.link.close()


def straight_patch(t0_s: float, p0_W: np.ndarray, p1_W: np.ndarray, duration_s: float) -> Trajectory:
    """Smooth (cosine-blend) move from p0 to p1, sampled every T_S, then 1 s of hold."""
    n_move = int(round(duration_s / T_S))
    n = n_move + int(round(1.0 / T_S))
    t = t0_s + T_S * np.arange(n)
    tau = np.clip((t - t0_s) / duration_s, 0.0, 1.0)
    s = 0.5 - 0.5 * np.cos(np.pi * tau)
    ds = np.where(tau < 1.0, 0.5 * np.pi * np.sin(np.pi * tau) / duration_s, 0.0)
    dds = np.where(tau < 1.0, 0.5 * np.pi**2 * np.cos(np.pi * tau) / duration_s**2, 0.0)
    d = p1_W - p0_W
    return Trajectory(
        t, p0_W + s[:, None] * d, ds[:, None] * d, dds[:, None] * d, np.zeros(n)
    )


async def test_adapter_flies_connect_arm_takeoff_offboard_track_land_disarm():
    port = free_udp_port()
    with FakePx4Thread(port, BOOT_DELAY_S, params={"COM_DISARM_LAND": 0.5}) as fake:
        vehicle = MavsdkVehicle(
            f"udpin://127.0.0.1:{port}",
            connect_timeout_s=10,
            arm_timeout_s=10,
            mode_confirm_timeout_s=1.5,
        )
        assert isinstance(vehicle, VehicleLink)
        try:
            await vehicle.connect()
            await vehicle.wait_ready()
            s = vehicle.state
            assert s.link_up and not s.armed and s.landed_state is LandedState.ON_GROUND

            # arming right after boot is refused for BOOT_DELAY_S: the adapter retries
            t_arm = time.monotonic()
            assert t_arm - fake.px4.t_boot < BOOT_DELAY_S
            await vehicle.arm()
            assert vehicle.state.armed
            assert time.monotonic() - fake.px4.t_boot >= BOOT_DELAY_S
            assert any("Arming denied" in text for _, text in fake.px4.events)

            await vehicle.takeoff(1.5)
            s = vehicle.state
            assert s.landed_state is LandedState.IN_AIR
            assert s.p_W[2] == pytest.approx(1.5, abs=0.3)
            # climbed with 1.5 m, and the autopilot's own takeoff altitude put back
            assert any(text == "param MIS_TAKEOFF_ALT = 1.5" for _, text in fake.px4.events)
            assert fake.px4.params.values["MIS_TAKEOFF_ALT"] == pytest.approx(2.5)

            # in the air, offboard without a setpoint stream first: PX4 ACKs it and
            # stays in its mode; the adapter must see that in the heartbeat
            vehicle.offboard_pre_stream_s = 0.0
            with pytest.raises(VehicleError, match="acknowledged offboard but stayed in hold"):
                await vehicle.start_offboard(s.p_W, np.zeros(3), np.zeros(3), s.yaw_rad)
            assert vehicle.state.flight_mode is FlightMode.HOLD
            await vehicle.stop_offboard()

            # with a stream first, offboard is confirmed from the heartbeat
            vehicle.offboard_pre_stream_s = 1.2
            p0 = vehicle.state.p_W.copy()
            await vehicle.start_offboard(p0, np.zeros(3), np.zeros(3), 0.0)
            assert vehicle.state.flight_mode is FlightMode.OFFBOARD

            # fly 2 m forward (x) and 1 m left (+y): checks both NED conversions
            queue = TrajectoryQueue()
            streamer = SetpointStreamer(vehicle, queue, T_S, a_max_m_s2=2.0)
            p1 = p0 + np.array([2.0, 1.0, 0.0])
            queue.push(straight_patch(time.monotonic() + 0.1, p0, p1, duration_s=2.5))
            task = asyncio.create_task(streamer.run(hold_sample(time.monotonic(), p0, 0.0)))
            await asyncio.sleep(4.2)
            assert not task.done()
            s = vehicle.state
            assert s.flight_mode is FlightMode.OFFBOARD
            np.testing.assert_allclose(s.p_W, p1, atol=0.3)
            truth_W = np.asarray(fake.px4.sim.state.p_W)
            np.testing.assert_allclose(s.p_W, truth_W, atol=0.1)
            assert abs(s.yaw_rad) < 0.1
            assert streamer.stats.plan_ticks >= 150
            task.cancel()
            with pytest.raises(asyncio.CancelledError):
                await task

            # stopping offboard ends MAVSDK's own re-sends too
            await vehicle.stop_offboard()
            assert vehicle.state.flight_mode is FlightMode.HOLD
            count = fake.px4.offboard.count
            await asyncio.sleep(0.3)
            assert fake.px4.offboard.count == count

            await vehicle.land()
            await vehicle.wait_landed_disarmed(timeout_s=15)
            s = vehicle.state
            assert not s.armed and s.landed_state is LandedState.ON_GROUND
            assert s.p_W[2] == pytest.approx(0.0, abs=0.2)
        finally:
            await vehicle.close()


async def test_arming_denied_by_the_autopilot_becomes_a_clear_vehicle_error():
    port = free_udp_port()
    with FakePx4Thread(port, 0.5, fault_cfg=faults.FaultConfig(arming_denied=True)):
        vehicle = MavsdkVehicle(f"udpin://127.0.0.1:{port}", connect_timeout_s=10, arm_timeout_s=2.0)
        try:
            await vehicle.connect()
            with pytest.raises(VehicleError, match="arming refused by the autopilot"):
                await vehicle.arm()
            assert not vehicle.state.armed
        finally:
            await vehicle.close()


async def test_no_autopilot_on_the_port_is_reported_with_url_and_timeout():
    port = free_udp_port()
    vehicle = MavsdkVehicle(f"udpin://127.0.0.1:{port}", connect_timeout_s=1.0)
    with pytest.raises(VehicleError, match=rf"no autopilot heard on udpin://127.0.0.1:{port} within 1 s"):
        await vehicle.connect()
    await vehicle.close()
