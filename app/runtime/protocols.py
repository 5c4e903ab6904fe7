"""The two slots of the runtime edge: the vehicle link and the depth source.

Two implementations sit behind each: the MAVSDK vehicle (:mod:`app.runtime.vehicle`)
and the lockstep simulator's vehicle; the ZMQ subscriber and the replay file
(:mod:`app.runtime.depth`). Everything here is in F_W (x toward the goal, y left,
z up); NED exists only inside :mod:`app.runtime.vehicle`.
"""

from __future__ import annotations

import inspect
from typing import Any, Callable, Protocol, runtime_checkable

import numpy as np
from numpy.typing import NDArray

from app.perception.camera import DepthFrame
from app.state import VehicleState

__all__ = ["SetpointSink", "VehicleLink", "DepthSource", "DepthStats", "sync_method"]


def sync_method(obj: Any, name: str) -> Callable[..., Any] | None:
    """``obj.name`` when it is a plain (not async) callable, else None: an optional capability.

    How the runtime asks a sink or link whether it offers, for example,
    ``send_setpoint_now`` (callable from any thread), which an async method of the
    same name would not be.
    """
    method = getattr(obj, name, None)
    if not callable(method) or inspect.iscoroutinefunction(method):
        return None
    return method


@runtime_checkable
class SetpointSink(Protocol):
    """Anything that takes one p+v+a setpoint (what the streamer needs).

    A sink that can also be fed from any thread, synchronously, offers
    ``send_setpoint_now(p_W, v_W, a_W, yaw_rad)`` besides (the MAVSDK vehicle does);
    the streamer then ticks in a thread of its own.
    """

    async def send_setpoint(
        self,
        p_W: NDArray[np.float64],
        v_W: NDArray[np.float64],
        a_W: NDArray[np.float64],
        yaw_rad: float,
    ) -> None:
        """Send one setpoint now; must not wait on the autopilot's answer.

        Parameters
        ----------
        p_W : (3,) ndarray
            Position, metres, F_W.
        v_W : (3,) ndarray
            Velocity feed-forward, m/s, F_W.
        a_W : (3,) ndarray
            Acceleration feed-forward, m/s^2, F_W.
        yaw_rad : float
            Heading in F_W (counter-clockwise from x), radians.
        """
        ...


@runtime_checkable
class VehicleLink(SetpointSink, Protocol):
    """The vehicle as the application drives it; every failure is a VehicleError."""

    @property
    def state(self) -> VehicleState:
        """The latest telemetry, in F_W."""
        ...

    async def connect(self) -> None:
        """Open the link and wait until an autopilot is heard."""
        ...

    async def wait_ready(self) -> None:
        """Wait until the autopilot reports itself healthy and armable."""
        ...

    async def arm(self) -> None:
        """Arm, retrying temporary rejections until a deadline."""
        ...

    async def takeoff(self, altitude_m: float) -> None:
        """Take off to ``altitude_m`` above home and wait until it is reached."""
        ...

    async def start_offboard(
        self,
        p_W: NDArray[np.float64],
        v_W: NDArray[np.float64],
        a_W: NDArray[np.float64],
        yaw_rad: float,
    ) -> None:
        """Stream the initial setpoint, switch to offboard, confirm it from the mode."""
        ...

    async def stop_offboard(self) -> None:
        """Stop streaming (also the library's own re-sends) and switch to hold."""
        ...

    async def hold(self) -> None:
        """Switch to hold (loiter at the current position)."""
        ...

    async def land(self) -> None:
        """Switch to land at the current position."""
        ...

    async def wait_landed_disarmed(self, timeout_s: float) -> None:
        """Wait until the vehicle is on the ground and disarmed."""
        ...

    async def disarm(self) -> None:
        """Disarm (only accepted on the ground)."""
        ...

    async def close(self) -> None:
        """Stop telemetry and release the link; safe to call twice."""
        ...


class DepthStats(Protocol):
    """Counters every depth source keeps."""

    received: int
    accepted: int
    stale: int
    malformed: int
    superseded: int


@runtime_checkable
class DepthSource(Protocol):
    """A source of depth frames with latest-frame semantics."""

    @property
    def stats(self) -> DepthStats:
        ...

    async def start(self) -> None:
        """Open the source and start receiving in the background."""
        ...

    def latest(self, max_age_s: float | None = None) -> DepthFrame | None:
        """The newest accepted frame, or None if none or it arrived over ``max_age_s`` ago."""
        ...

    async def next_frame(self, timeout_s: float) -> DepthFrame | None:
        """Wait for a frame newer than the last one returned; None on timeout or end."""
        ...

    async def close(self) -> None:
        """Stop receiving and release the socket or file; safe to call twice."""
        ...
