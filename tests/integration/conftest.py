"""Fixtures of the integration tests: the fake PX4 on a free UDP port, the real mavsdk.

Each test starts its own simulator (in a thread of the test process, no camera
unless asked) sending to ``udpout://127.0.0.1:PORT`` on a free port, and connects the
real mavsdk 4 library to ``udpin://127.0.0.1:PORT``, exactly as a MAVSDK script
connects to PX4 SITL. Tests can run in parallel with others: nothing is shared.
"""

from __future__ import annotations

import asyncio
import contextlib
import socket
import time
from collections.abc import AsyncIterator, Callable, Iterator
from dataclasses import dataclass
from typing import Any

import pytest
from pymavlink.dialects.v20 import common as mavlink

from app.sim.server import SimOptions, SimServer

mavsdk = pytest.importorskip("mavsdk")
from mavsdk.asyncio import ComponentType, Configuration, Mavsdk  # noqa: E402
from mavsdk.asyncio.plugins.action import ActionAsync  # noqa: E402
from mavsdk.asyncio.plugins.offboard import OffboardAsync  # noqa: E402
from mavsdk.asyncio.plugins.param import ParamAsync  # noqa: E402
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync  # noqa: E402
from mavsdk.plugins.telemetry import FlightMode  # noqa: E402

#: a short boot so tests need not wait PX4's 4.5 s; faster auto-disarm after landing
FAST_BOOT_S = 0.3


def free_udp_port() -> int:
    """A UDP port free on the loopback interface right now."""
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


@pytest.fixture
def start_sim() -> Iterator[Callable[..., SimServer]]:
    """Factory: ``start_sim(**SimOptions fields) -> SimServer`` running in a thread."""
    servers: list[SimServer] = []

    def _start(**kwargs: Any) -> SimServer:
        port = free_udp_port()
        kwargs.setdefault("depth_url", None)
        kwargs.setdefault("boot_delay_s", FAST_BOOT_S)
        server = SimServer(SimOptions(mavlink_url=f"udpout://127.0.0.1:{port}", **kwargs))
        server.port = port  # type: ignore[attr-defined]
        servers.append(server.start())
        return server

    yield _start
    for s in servers:
        s.stop()


@dataclass
class Client:
    """A connected mavsdk client and its plugins."""

    mavsdk: Any
    system: Any
    action: Any
    offboard: Any
    telemetry: Any
    param: Any

    async def wait_mode(self, mode: FlightMode, timeout_s: float) -> float:
        """Wait until the heartbeat shows ``mode``; return the seconds it took."""

        async def is_mode() -> bool:
            return await self.telemetry.flight_mode() == mode

        return await self.wait_for(is_mode, timeout_s)

    async def wait_healthy(self, timeout_s: float = 10.0) -> Any:
        """Wait until mavsdk's health says local, global and home position ok and armable."""

        async def healthy() -> bool:
            h = await self.telemetry.health()
            return h.is_local_position_ok and h.is_global_position_ok and h.is_home_position_ok and h.is_armable

        await self.wait_for(healthy, timeout_s)
        return await self.telemetry.health()

    async def wait_for(self, predicate: Callable[[], Any], timeout_s: float, poll_s: float = 0.05) -> float:
        """Poll ``predicate`` (sync or async) until true; return the seconds it took."""
        t0 = time.monotonic()
        async with asyncio.timeout(timeout_s):
            while True:
                value = predicate()
                if asyncio.iscoroutine(value):
                    value = await value
                if value:
                    return time.monotonic() - t0
                await asyncio.sleep(poll_s)


@contextlib.asynccontextmanager
async def connect(port: int, timeout_s: float = 10.0) -> AsyncIterator[Client]:
    """Connect the real mavsdk to ``udpin://127.0.0.1:port``, as to PX4 SITL."""
    cfg = Configuration.create_with_component_type(ComponentType.GROUND_STATION)
    async with Mavsdk(cfg) as m:
        await m.add_any_connection(f"udpin://127.0.0.1:{port}")
        system = await m.first_autopilot(timeout_s=timeout_s)
        assert system is not None, "mavsdk found no autopilot"
        client = Client(
            m, system, ActionAsync(system), OffboardAsync(system), TelemetryAsync(system), ParamAsync(system)
        )
        try:
            yield client
        finally:
            for plugin in (client.offboard, client.action, client.telemetry, client.param):
                plugin.destroy()


@pytest.fixture
def mavsdk_connect() -> Callable[..., Any]:
    """``async with mavsdk_connect(port) as client:`` (see :func:`connect`)."""
    return connect


@pytest.fixture(name="free_udp_port")
def _free_udp_port_fixture() -> Callable[[], int]:
    return free_udp_port


class RawMavlink:
    """A bare pymavlink peer on ``udpin://127.0.0.1:port``: counts and sends messages."""

    def __init__(self, port: int) -> None:
        self.sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        self.sock.bind(("127.0.0.1", port))
        self.sock.settimeout(0.05)
        self.peer: tuple[str, int] | None = None
        self.enc = mavlink.MAVLink(None, srcSystem=255, srcComponent=190)
        self.dec = mavlink.MAVLink(None)
        self.dec.robust_parsing = True

    def receive(self, duration_s: float) -> list[tuple[float, Any]]:
        """All messages received within ``duration_s``, with their arrival times."""
        out: list[tuple[float, Any]] = []
        end = time.monotonic() + duration_s
        while time.monotonic() < end:
            try:
                data, addr = self.sock.recvfrom(65535)
            except TimeoutError:
                continue
            self.peer = addr
            now = time.monotonic()
            for msg in self.dec.parse_buffer(data) or []:
                out.append((now, msg))
        return out

    def send(self, msg: Any) -> None:
        assert self.peer is not None, "receive first: the fake's address is learned from it"
        self.sock.sendto(msg.pack(self.enc), self.peer)

    def command(self, command: int, *params: float, timeout_s: float = 2.0) -> tuple[int, float]:
        """Send COMMAND_LONG; return (MAV_RESULT, seconds until the ACK)."""
        p = list(params) + [0.0] * (7 - len(params))
        t0 = time.monotonic()
        self.send(mavlink.MAVLink_command_long_message(1, 1, command, 0, *p))
        end = t0 + timeout_s
        while time.monotonic() < end:
            for t, msg in self.receive(0.02):
                if msg.get_type() == "COMMAND_ACK" and msg.command == command:
                    return msg.result, t - t0
        raise AssertionError(f"no COMMAND_ACK for command {command}")

    def close(self) -> None:
        self.sock.close()


@pytest.fixture
def raw_peer() -> Iterator[Callable[[int], RawMavlink]]:
    peers: list[RawMavlink] = []

    def _make(port: int) -> RawMavlink:
        peer = RawMavlink(port)
        peers.append(peer)
        return peer

    yield _make
    for p in peers:
        p.close()
