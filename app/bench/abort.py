"""``depthpilot bench abort``: operator abort latency, request to the autopilot's mode change.

The real path of ``depthpilot run``: the fake PX4 (:class:`app.sim.server.SimServer`,
in a thread of this process, so its mode changes can be read with their times), the
real mavsdk 4 library through :class:`MavsdkVehicle`, the :class:`Supervisor`
streaming setpoints in offboard at T_s, and its :class:`ControlServer` on a loopback
port. Each trial:

1. a :class:`HoverMission` (below) gets the vehicle airborne and into offboard
   (the first trial arms and takes off; later ones re-enter offboard from hold);
2. after a random 0.1-0.5 s in offboard an operator client (its own thread, a fresh
   REQ socket per request, as ``depthpilot abort``) sends ``abort`` with policy hold;
3. the latency is from just before the client's request to the first mode change
   out of offboard that the fake PX4 records (its receive loop wakes on the
   datagram: MAVSDK's ``offboard.stop()`` asking for hold).

The first mode change is the same for every policy: the supervisor always leaves
offboard first (streamer stopped, MAVSDK's re-sends ended) and only then lands or
returns; hold keeps the vehicle airborne for the next trial.
"""

from __future__ import annotations

import asyncio
import random
import socket
import time
from dataclasses import dataclass, replace
from enum import Enum
from typing import Any

import numpy as np

from app.config import AbortPolicy, FigureEightMission
from app.errors import DepthpilotError
from app.missions.base import Arm, Command, Observation, Queue, StartOffboard, Takeoff
from app.planning.trajectory import Trajectory
from app.state import FlightMode, LandedState

__all__ = ["HoverMission", "run"]


class HoverPhase(Enum):
    """Where the hover mission is."""

    ARMING = "arming"
    TAKEOFF = "takeoff"
    TO_OFFBOARD = "to_offboard"
    HOVERING = "hovering"


@dataclass(frozen=True)
class HoverState:
    phase: HoverPhase = HoverPhase.ARMING
    requested: bool = False


class HoverMission:
    """Arm if needed, take off if on the ground, then hover in offboard until aborted.

    A pure state machine (the :class:`app.missions.base.Mission` protocol) that never
    finishes by itself; it re-enters offboard from hold, so one flight gives many
    abort trials.

    Parameters
    ----------
    altitude_m : float
        Takeoff altitude above home, metres.
    """

    def __init__(self, altitude_m: float = 1.5) -> None:
        self.altitude_m = float(altitude_m)

    def initial_state(self) -> HoverState:
        return HoverState()

    def step(self, state: HoverState, obs: Observation) -> tuple[HoverState, tuple[Command, ...]]:
        v = obs.vehicle
        if not v.armed:
            if state.phase is HoverPhase.ARMING and state.requested:
                return state, ()
            return HoverState(HoverPhase.ARMING, True), (Arm(),)
        airborne = v.landed_state is LandedState.IN_AIR and v.p_W[2] > self.altitude_m - 0.3
        if not airborne:
            if state.phase is HoverPhase.TAKEOFF:
                return state, ()
            return HoverState(HoverPhase.TAKEOFF, True), (Takeoff(self.altitude_m),)
        if v.flight_mode is FlightMode.OFFBOARD:
            return replace(state, phase=HoverPhase.HOVERING), ()
        if state.phase is HoverPhase.TO_OFFBOARD:
            return state, ()
        hover = Trajectory.hold(obs.t_s, v.p_W, v.yaw_rad)
        return HoverState(HoverPhase.TO_OFFBOARD, True), (Queue(hover, replace=True), StartOffboard())


def _free_udp_port() -> int:
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        return int(s.getsockname()[1])


def _hovering(status: dict[str, Any]) -> bool:
    return bool(status["phase"] == HoverPhase.HOVERING.value and status["streaming"])


def _first_mode_change_after(px4: Any, t_s: float) -> float | None:
    """Monotonic time of the fake PX4's first change out of offboard after ``t_s``."""
    for t_boot_rel_s, mode in list(px4.mode_history):
        t_abs = px4.t_boot + t_boot_rel_s
        if t_abs >= t_s and mode.flight_mode is not FlightMode.OFFBOARD:
            return t_abs
    return None


async def _trials(n: int, seed: int) -> tuple[list[float], list[str]]:
    from app.runtime.operator import ControlClient, ControlServer, serve_during
    from app.runtime.supervisor import Supervisor
    from app.runtime.vehicle import MavsdkVehicle
    from app.sim.server import SimOptions, SimServer

    rng = random.Random(seed)
    port = _free_udp_port()
    sim = SimServer(SimOptions(mavlink_url=f"udpout://127.0.0.1:{port}", depth_url=None, boot_delay_s=0.3)).start()
    vehicle = MavsdkVehicle(f"udpin://127.0.0.1:{port}")
    cfg = FigureEightMission(mission="figure_eight", takeoff_altitude_m=1.5, timeout_s=600.0)
    latencies_ms: list[float] = []
    outcomes: list[str] = []
    try:
        for _ in range(n):
            sup = Supervisor(cfg, vehicle, mission=HoverMission(1.5), abort_policy=AbortPolicy.HOLD)
            server = ControlServer("tcp://127.0.0.1:*", sup)
            async with server:
                assert server.endpoint is not None
                client = ControlClient(server.endpoint, timeout_s=5.0)

                async def trial() -> float:
                    flight = asyncio.create_task(sup.run())
                    async with asyncio.timeout(60.0):
                        while not _hovering(sup.operator_status()):
                            if flight.done():
                                raise DepthpilotError(f"bench flight ended early: {flight.result()}")
                            await asyncio.sleep(0.01)
                    await asyncio.sleep(rng.uniform(0.1, 0.5))

                    def abort() -> float:
                        t_req = time.monotonic()
                        client.request("abort")
                        return t_req

                    t_req = await asyncio.to_thread(abort)
                    report = await flight
                    outcomes.append(report.outcome.value)
                    t_mode = _first_mode_change_after(sim.px4, t_req)
                    if t_mode is None:
                        raise DepthpilotError("the autopilot never left offboard after the abort")
                    return (t_mode - t_req) * 1e3

                latencies_ms.append(await serve_during(server, trial()))
    finally:
        await vehicle.close()
        sim.stop()
    return latencies_ms, outcomes


def run(quick: bool = False, seed: int = 0) -> dict[str, Any]:
    """Measure operator abort latency over 30 trials (5 with ``quick``)."""
    n = 5 if quick else 30
    t0 = time.monotonic()
    lat, outcomes = asyncio.run(_trials(n, seed))
    a = np.asarray(lat)
    return {
        "abort_latency_p50_ms": round(float(np.percentile(a, 50)), 2),
        "abort_latency_p99_ms": round(float(np.percentile(a, 99)), 2),
        "abort_latency_max_ms": round(float(a.max()), 2),
        "abort_latency_min_ms": round(float(a.min()), 2),
        "trials": int(a.size),
        "outcomes_aborted": sum(o == "aborted" for o in outcomes),
        "target_p99_ms": 50.0,
        "wall_s": round(time.monotonic() - t0, 1),
    }
