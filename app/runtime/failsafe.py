"""Failsafes: what the runtime does when depth, telemetry, the pilot, the battery or
the application itself goes wrong (see docs/failsafes.md for the table).

Two parts:

* :class:`FailsafeMonitor`, a pure policy (no clock, no I/O): given the ages of the
  newest depth frame and telemetry sample, the autopilot's mode, the battery and
  whether the application is streaming, it decides one :class:`FailsafeAction`.
  The supervisor evaluates it at about 20 Hz in a task of its own and executes the
  decision.
* :class:`LoopWatchdog`, a thread outside the event loop: the loop beats it; when
  the beats stop for ``loop_stall_s`` while armed, the thread itself stops offboard
  (which ends MAVSDK's own 20 Hz re-sending of the last setpoint) and commands hold,
  through the vehicle's blocking MAVSDK calls. A hung application then leaves the
  vehicle in hold instead of following a stale setpoint.

Whose mode is it? A mode change the application did not command while it streams
(the pilot's RC switch, a ground station, PX4's own failsafe) is never fought: the
supervisor stops streaming, ends MAVSDK's re-sends without sending any mode command,
and reports outcome ``failsafe``. Only a hold the application's own watchdog
commanded is followed by a landing.
"""

from __future__ import annotations

import logging
import math
import threading
import time
from dataclasses import dataclass, replace
from enum import Enum
from typing import Callable

from app.config import FailsafeConfig
from app.errors import DepthpilotError
from app.state import FlightMode

__all__ = [
    "FailsafeAction",
    "FailsafeInputs",
    "FailsafeState",
    "Decision",
    "FailsafeMonitor",
    "FailsafeTriggered",
    "LoopWatchdog",
]

log = logging.getLogger(__name__)


class FailsafeAction(Enum):
    """What the supervisor must do after one evaluation."""

    NONE = "none"
    DEPTH_HOLD = "depth_hold"  # drop the queued plan, refuse new patches: the streamer brakes and holds
    DEPTH_RESUME = "depth_resume"  # fresh depth again: accept patches
    LAND = "land"  # stop offboard, land, wait on the ground (depth lost, low battery, our hold)
    LINK_LOST = "link_lost"  # telemetry stale: stop streaming and MAVSDK's re-sends, report
    RELEASE = "release"  # someone else took the vehicle: stop streaming, command nothing


class FailsafeTriggered(DepthpilotError):
    """A terminal failsafe: ends the flight with outcome ``failsafe``.

    Attributes
    ----------
    action : FailsafeAction
        LAND, LINK_LOST or RELEASE.
    reason : str
        One line for the pilot, e.g. ``depth lost for 3.0 s``.
    """

    def __init__(self, action: FailsafeAction, reason: str) -> None:
        super().__init__(f"failsafe: {reason}")
        self.action = action
        self.reason = reason


@dataclass(frozen=True)
class FailsafeInputs:
    """One observation of the runtime's health.

    Attributes
    ----------
    t_s : float
        Now, seconds (monotonic clock).
    streaming : bool
        The application believes it is in offboard and streams setpoints.
    airborne : bool
        Armed and not on the ground.
    running : bool
        The mission is in its RUNNING phase (the depth limits apply only then).
    depth_age_s : float or None
        Seconds since the newest accepted depth frame arrived (``inf`` if none yet);
        None when the mission does not use depth.
    telemetry_age_s : float
        Seconds since the newest telemetry sample.
    flight_mode : FlightMode
        The autopilot's mode as its heartbeat reports it.
    battery_fraction : float or None
        Remaining battery, 0-1; None if the autopilot reports none.
    watchdog_tripped : bool
        The loop watchdog stopped offboard (so a hold is ours).
    """

    t_s: float
    streaming: bool
    airborne: bool
    running: bool
    depth_age_s: float | None
    telemetry_age_s: float
    flight_mode: FlightMode
    battery_fraction: float | None = None
    watchdog_tripped: bool = False


@dataclass(frozen=True)
class FailsafeState:
    """The monitor's memory: whether the depth hold is engaged, and its counters."""

    depth_hold: bool = False
    depth_holds: int = 0
    done: bool = False


@dataclass(frozen=True)
class Decision:
    action: FailsafeAction
    reason: str = ""


class FailsafeMonitor:
    """The failsafe policy, pure: ``step(state, inputs) -> (state, decision)``.

    Priority, highest first: the loop watchdog's hold (land), the autopilot leaving
    offboard on its own (release), stale telemetry (link lost), depth lost for
    ``depth_lost_land_s`` (land), low battery (land), depth stale for
    ``depth_stale_s`` (brake and hold) and its recovery (resume). Once a terminal
    decision is made the monitor is done and decides NONE from then on.

    Parameters
    ----------
    cfg : FailsafeConfig
        The mission's ``failsafe:`` section.
    """

    def __init__(self, cfg: FailsafeConfig) -> None:
        self.cfg = cfg

    def initial_state(self) -> FailsafeState:
        return FailsafeState()

    def step(self, state: FailsafeState, x: FailsafeInputs) -> tuple[FailsafeState, Decision]:
        cfg = self.cfg
        if state.done:
            return state, Decision(FailsafeAction.NONE)

        def terminal(action: FailsafeAction, reason: str) -> tuple[FailsafeState, Decision]:
            return replace(state, done=True), Decision(action, reason)

        if x.watchdog_tripped and x.airborne:
            return terminal(
                FailsafeAction.LAND, f"application stalled over {cfg.loop_stall_s:g} s: watchdog took offboard away"
            )
        if not x.streaming:
            # not ours to fly (preflight, takeoff, landing): the autopilot is in charge
            return state, Decision(FailsafeAction.NONE)
        if x.telemetry_age_s > cfg.telemetry_timeout_s:
            return terminal(FailsafeAction.LINK_LOST, f"telemetry stale for {x.telemetry_age_s:.1f} s (link lost?)")
        if x.flight_mode is not FlightMode.OFFBOARD:
            return terminal(
                FailsafeAction.RELEASE,
                f"autopilot left offboard for {x.flight_mode.value} (pilot or PX4 failsafe): streaming stopped",
            )
        if x.depth_age_s is not None and x.running and x.depth_age_s > cfg.depth_lost_land_s:
            age = "no depth frame" if math.isinf(x.depth_age_s) else f"depth lost for {x.depth_age_s:.1f} s"
            return terminal(FailsafeAction.LAND, age)
        b = x.battery_fraction
        if b is not None and math.isfinite(b) and x.airborne and b < cfg.battery_land_fraction:
            return terminal(
                FailsafeAction.LAND, f"battery at {100 * b:.0f} % (< {100 * cfg.battery_land_fraction:.0f} %)"
            )
        if x.depth_age_s is not None and x.running:
            stale = x.depth_age_s > cfg.depth_stale_s
            if stale and not state.depth_hold:
                new = replace(state, depth_hold=True, depth_holds=state.depth_holds + 1)
                return new, Decision(FailsafeAction.DEPTH_HOLD, f"depth older than {cfg.depth_stale_s:g} s")
            if not stale and state.depth_hold:
                return replace(state, depth_hold=False), Decision(FailsafeAction.DEPTH_RESUME, "fresh depth")
        elif state.depth_hold:
            return replace(state, depth_hold=False), Decision(FailsafeAction.DEPTH_RESUME, "depth not needed")
        return state, Decision(FailsafeAction.NONE)


class LoopWatchdog:
    """A thread that takes offboard away when the event loop stops beating.

    The event loop calls :meth:`beat` (every ~50 ms from a task of its own); while
    :attr:`armed` is set and no beat came for ``stall_s`` seconds, the thread calls
    ``trip()`` once, from its own thread. ``trip`` must be thread-safe and blocking:
    :meth:`app.runtime.vehicle.MavsdkVehicle.emergency_hold` (MAVSDK 4's plugin
    calls are ctypes calls into the thread-safe C++ library; its own asyncio wrappers
    make the same calls from a thread pool).

    Parameters
    ----------
    stall_s : float
        Longest silence of the loop tolerated, seconds.
    trip : callable
        ``trip() -> None``, run in the watchdog thread; exceptions are logged.
    poll_s : float
        How often the thread looks, seconds.
    clock : callable
        Monotonic seconds.
    """

    def __init__(
        self,
        stall_s: float,
        trip: Callable[[], None],
        *,
        poll_s: float = 0.02,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not stall_s > 0:
            raise DepthpilotError(f"watchdog stall_s must be > 0, got {stall_s}")
        self.stall_s = float(stall_s)
        self._trip = trip
        self._poll_s = float(poll_s)
        self._clock = clock
        self._last_beat_s = clock()
        self._armed = threading.Event()
        self._stop = threading.Event()
        self.tripped = threading.Event()
        self.stall_seen_s = 0.0  # the silence that tripped it, seconds
        self.trip_error: str | None = None
        self._thread: threading.Thread | None = None

    def start(self) -> None:
        if self._thread is None:
            self._thread = threading.Thread(target=self._run, name="loop watchdog", daemon=True)
            self._thread.start()

    def beat(self) -> None:
        """Called from the event loop: it is alive."""
        self._last_beat_s = self._clock()

    def arm(self) -> None:
        """Start guarding (the application streams offboard setpoints)."""
        self.beat()
        self._armed.set()

    def disarm(self) -> None:
        """Stop guarding (offboard ended by the application)."""
        self._armed.clear()

    @property
    def armed(self) -> bool:
        return self._armed.is_set()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(2.0)
            self._thread = None

    def _run(self) -> None:
        while not self._stop.wait(self._poll_s):
            if not self._armed.is_set() or self.tripped.is_set():
                continue
            silence_s = self._clock() - self._last_beat_s
            if silence_s <= self.stall_s:
                continue
            self.stall_seen_s = silence_s
            self.tripped.set()
            self._armed.clear()
            log.error("event loop silent for %.2f s: watchdog stops offboard and holds", silence_s)
            try:
                self._trip()
            except Exception as err:  # noqa: BLE001 - a thread must not die silently
                self.trip_error = f"{type(err).__name__}: {err}"
                log.error("watchdog could not stop offboard: %s", self.trip_error)
