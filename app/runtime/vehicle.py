"""The MAVSDK 4 vehicle adapter: the application's only MAVLink edge and only NED.

:class:`MavsdkVehicle` implements :class:`app.runtime.protocols.VehicleLink` over
``mavsdk.asyncio`` (mavsdk 4: ctypes over libcmavsdk, no mavsdk_server). Every
vector crossing this module's interface is in F_W (x north/toward the goal, y left,
z up); PX4's NED appears only inside. Every failure is an
:class:`app.errors.VehicleError` worded for a pilot, never a raw mavsdk exception.

PX4 behaviours handled here (measured on PX4 v1.16 SITL):

* arming is TEMPORARILY_REJECTED for about 4-5 s after boot: :meth:`arm` retries
  with backoff until its deadline;
* in the air, a switch to offboard without a setpoint stream is ACKed ACCEPTED and
  the mode does not change: :meth:`start_offboard` streams first and trusts only the
  heartbeat's mode (telemetry ``flight_mode``), never the ACK;
* setpoints stopped for COM_OF_LOSS_T (1 s) trigger the offboard-loss failsafe.

MAVSDK's offboard plugin re-sends the last setpoint by itself at 20 Hz once one
was given, and each new setpoint postpones that re-send (so at 50 Hz none happens).
The re-send would keep a stale setpoint alive after the application stopped; the
only way to end it is :meth:`stop_offboard` (MAVSDK's ``offboard.stop()``: it stops
the re-sends first, then asks for hold). A watchdog must call that, not ``hold``.
"""

from __future__ import annotations

import asyncio
import logging
import math
import time
from typing import Any, AsyncIterator, Awaitable, Callable, TypeVar

import numpy as np
from numpy.typing import ArrayLike, NDArray
from scipy.spatial.transform import Rotation

from mavsdk.asyncio import ComponentType, Configuration, Mavsdk, MavsdkError
from mavsdk.asyncio.plugins.action import ActionAsync, ActionError, ActionResult
from mavsdk.asyncio.plugins.offboard import OffboardAsync, OffboardError
from mavsdk.asyncio.plugins.telemetry import TelemetryAsync
from mavsdk.plugins.offboard import AccelerationNed, PositionNedYaw, VelocityNedYaw
from mavsdk.plugins.telemetry import FlightMode as MavFlightMode
from mavsdk.plugins.telemetry import LandedState as MavLandedState
from mavsdk.logging import LogLevel as MavLogLevel
from mavsdk.logging import log_subscribe as _mavsdk_log_subscribe

from app.errors import VehicleError
from app.frames import flu_to_ned, ned_to_flu, yaw_flu_to_ned_deg
from app.runtime.realtime import library_threads, make_realtime, native_thread_ids
from app.state import FlightMode, LandedState, VehicleState

__all__ = ["DEFAULT_URL", "MavsdkVehicle", "R_WB_from_quaternion_ned", "check_connection_url"]

log = logging.getLogger(__name__)

DEFAULT_URL = "udpin://0.0.0.0:14540"

# the connection URLs MAVSDK accepts: a network one's host and port (the deprecated
# udp:// may leave its host out), or a serial device and its baud rate
_NETWORK_SCHEMES = ("udpin", "udpout", "tcpin", "tcpout", "udp", "tcp")
_SERIAL_SCHEMES = ("serial", "serial_flowcontrol")
_URL_FORMS = "udpin://HOST:PORT, udpout://HOST:PORT, tcpin://HOST:PORT, tcpout://HOST:PORT or serial://DEVICE[:BAUD]"


def check_connection_url(url: str) -> None:
    """Raise VehicleError unless ``url`` has the form of a MAVSDK connection URL.

    The forms MAVSDK 4 parses (:data:`_URL_FORMS`, and the deprecated ``udp://`` and
    ``tcp://``), checked without opening anything, so that a command can refuse a
    typo before it starts a simulator or writes a run directory. MAVSDK itself still
    decides whether the link opens.
    """
    scheme, sep, rest = url.partition("://") if isinstance(url, str) else ("", "", "")
    ok = False
    if sep and scheme in _NETWORK_SCHEMES:
        host, colon, port = rest.rpartition(":")
        ok = bool(colon) and (bool(host) or scheme == "udp") and port.isdigit() and 0 < int(port) <= 65535
    elif sep and scheme in _SERIAL_SCHEMES:
        device, colon, baud = rest.partition(":")
        named = device.startswith("/") or (device.startswith("COM") and device[3:].isdigit())
        ok = len(device) > 1 and named and (not colon or baud.isdigit())
    if not ok:
        raise VehicleError(f"vehicle connection {url!r}: expected {_URL_FORMS}")

# F_W <-> NED and body FLU <-> FRD are the same axis flip
_FLIP = np.diag([1.0, -1.0, -1.0])

_APP_MODES = {m.value for m in FlightMode}
_MODES = {
    MavFlightMode.RETURN_TO_LAUNCH: FlightMode.RETURN,
    **{m: FlightMode(m.name.lower()) for m in MavFlightMode if m.name.lower() in _APP_MODES},
}
_LANDED = {m: LandedState(m.name.lower()) for m in MavLandedState}

# answers worth retrying while arming: PX4 refuses for a few seconds after boot
_ARM_RETRY = {
    ActionResult.COMMAND_DENIED,
    ActionResult.BUSY,
    ActionResult.TIMEOUT,
    ActionResult.COMMAND_DENIED_LANDED_STATE_UNKNOWN,
    ActionResult.FAILED,
    ActionResult.UNKNOWN,
}

T = TypeVar("T")

_mavsdk_log = logging.getLogger("mavsdk")
_LOG_LEVELS = {
    MavLogLevel.DEBUG: logging.DEBUG,
    MavLogLevel.INFO: logging.INFO,
    MavLogLevel.WARN: logging.WARNING,
    MavLogLevel.ERROR: logging.ERROR,
}


def _route_mavsdk_log(level: Any, message: str, file: str | None, line: int) -> bool:
    """MAVSDK's own log lines go to the ``mavsdk`` Python logger, not raw to the terminal."""
    _mavsdk_log.log(_LOG_LEVELS.get(level, logging.INFO), "%s", message)
    return True  # handled: suppress the library's default printing


def R_WB_from_quaternion_ned(w: float, x: float, y: float, z: float) -> NDArray[np.float64]:
    """R_WB (body FLU -> F_W) from PX4's attitude quaternion (body FRD -> NED).

    ``R_WB = F @ R_NB @ F`` with ``F = diag(1, -1, -1)``: the same flip maps NED to
    F_W and FRD to FLU.
    """
    q = np.array([x, y, z, w], dtype=float)
    n = float(np.linalg.norm(q))
    if not math.isfinite(n) or n < 0.5:
        raise VehicleError("autopilot sent an invalid attitude quaternion")
    R_NB = Rotation.from_quat(q / n).as_matrix()
    return _FLIP @ R_NB @ _FLIP


def _result_name(err: MavsdkError) -> str:
    result = getattr(err, "result", None)
    return result.name if result is not None else str(err)


class MavsdkVehicle:
    """A PX4 (or the fake PX4) reached through MAVSDK 4.

    Parameters
    ----------
    url : str
        MAVSDK connection URL, e.g. ``udpin://0.0.0.0:14540`` (PX4 SITL's offboard
        link) or ``serial:///dev/ttyACM0:921600``.
    connect_timeout_s : float
        How long :meth:`connect` waits to hear an autopilot.
    ready_timeout_s : float
        How long :meth:`wait_ready` waits for health.
    arm_timeout_s : float
        How long :meth:`arm` keeps retrying refused arming.
    offboard_pre_stream_s : float
        How long :meth:`start_offboard` streams the initial setpoint before asking
        for offboard (PX4 wants a stream first).
    stream_period_s : float
        Period of that initial stream, seconds.
    mode_confirm_timeout_s : float
        How long to wait for the heartbeat to show a requested mode.
    command_timeout_s : float
        Upper bound on one MAVSDK command round trip (it retries internally).
    clock : callable
        Monotonic clock, seconds; stamps of :attr:`state`.
    """

    def __init__(
        self,
        url: str = DEFAULT_URL,
        *,
        connect_timeout_s: float = 20.0,
        ready_timeout_s: float = 30.0,
        arm_timeout_s: float = 15.0,
        offboard_pre_stream_s: float = 1.2,
        stream_period_s: float = 0.02,
        mode_confirm_timeout_s: float = 3.0,
        command_timeout_s: float = 5.0,
        takeoff_timeout_s: float = 30.0,
        link_timeout_s: float = 1.5,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        check_connection_url(url)
        self.url = url
        self.connect_timeout_s = connect_timeout_s
        self.ready_timeout_s = ready_timeout_s
        self.arm_timeout_s = arm_timeout_s
        self.offboard_pre_stream_s = offboard_pre_stream_s
        self.stream_period_s = stream_period_s
        self.mode_confirm_timeout_s = mode_confirm_timeout_s
        self.command_timeout_s = command_timeout_s
        self.takeoff_timeout_s = takeoff_timeout_s
        self.link_timeout_s = link_timeout_s
        self._clock = clock
        self._mavsdk: Mavsdk | None = None
        self._system: Any = None
        self._action: ActionAsync | None = None
        self._offboard: OffboardAsync | None = None
        self._telemetry: TelemetryAsync | None = None
        self._tasks: list[asyncio.Task[None]] = []
        self._changed = asyncio.Event()
        # latest telemetry, F_W
        self._p_W = np.zeros(3)
        self._v_W = np.zeros(3)
        self._R_WB = np.eye(3)
        self._armed = False
        self._mode = FlightMode.UNKNOWN
        self._landed = LandedState.UNKNOWN
        self._battery: float | None = None
        self._connected = False
        self._health: Any = None
        self._stamp_s = 0.0
        self._last_heard_s = -math.inf
        self._have_position = False
        self.setpoints_sent = 0
        # libmavsdk's native threads (one of them puts each setpoint on the wire)
        self.library_thread_ids: frozenset[int] = frozenset()

    # ------------------------------------------------------------------ state

    @property
    def state(self) -> VehicleState:
        """The latest telemetry in F_W; ``link_up`` is False when the autopilot is silent."""
        link = self._connected and self._clock() - self._last_heard_s < self.link_timeout_s
        return VehicleState(
            stamp_s=self._stamp_s,
            p_W=self._p_W.copy(),
            v_W=self._v_W.copy(),
            R_WB=self._R_WB.copy(),
            armed=self._armed,
            flight_mode=self._mode,
            landed_state=self._landed,
            link_up=link,
            battery_fraction=self._battery,
        )

    def _touch(self) -> None:
        now = self._clock()
        self._stamp_s = now
        self._last_heard_s = now
        self._changed.set()

    async def _watch(
        self, name: str, stream: Callable[[], AsyncIterator[Any]], apply: Callable[[Any], None]
    ) -> None:
        try:
            async for item in stream():
                try:
                    apply(item)
                except VehicleError as err:
                    log.warning("telemetry %s ignored: %s", name, err)
                    continue
                self._touch()
        except asyncio.CancelledError:
            raise
        except MavsdkError as err:
            log.error("telemetry %s stopped: %s", name, err)

    def _on_posvel(self, pv: Any) -> None:
        p = pv.position
        v = pv.velocity
        p_ned = np.array([p.north_m, p.east_m, p.down_m], dtype=float)
        v_ned = np.array([v.north_m_s, v.east_m_s, v.down_m_s], dtype=float)
        if not (np.isfinite(p_ned).all() and np.isfinite(v_ned).all()):
            raise VehicleError("autopilot sent a non-finite local position")
        self._p_W = ned_to_flu(p_ned)
        self._v_W = ned_to_flu(v_ned)
        self._have_position = True

    def _on_attitude(self, q: Any) -> None:
        self._R_WB = R_WB_from_quaternion_ned(q.w, q.x, q.y, q.z)

    def _on_armed(self, armed: bool) -> None:
        self._armed = bool(armed)

    def _on_mode(self, mode: Any) -> None:
        self._mode = _MODES.get(mode, FlightMode.UNKNOWN)

    def _on_landed(self, landed: Any) -> None:
        self._landed = _LANDED.get(landed, LandedState.UNKNOWN)

    def _on_health(self, health: Any) -> None:
        self._health = health

    def _on_battery(self, battery: Any) -> None:
        pct = float(battery.remaining_percent)
        # MAVSDK 4 reports percent; older versions a fraction
        self._battery = pct / 100.0 if math.isfinite(pct) and pct >= 0 else None

    def _on_connected(self, connected: bool) -> None:
        self._connected = bool(connected)

    # ------------------------------------------------------------------ helpers

    def _require(self) -> tuple[ActionAsync, OffboardAsync, TelemetryAsync]:
        if self._action is None or self._offboard is None or self._telemetry is None:
            raise VehicleError("not connected to the autopilot: call connect() first")
        return self._action, self._offboard, self._telemetry

    async def _command(self, what: str, call: Callable[[], Awaitable[T]]) -> T:
        """Run one MAVSDK command; translate its failure for the pilot."""
        try:
            async with asyncio.timeout(self.command_timeout_s):
                return await call()
        except TimeoutError:
            raise VehicleError(
                f"{what}: no answer from the autopilot within {self.command_timeout_s:g} s"
            ) from None
        except (ActionError, OffboardError) as err:
            raise VehicleError(f"{what}: the autopilot refused ({_result_name(err)})") from None
        except MavsdkError as err:
            raise VehicleError(f"{what}: {err}") from None

    async def _wait_for(self, what: str, cond: Callable[[], bool], timeout_s: float) -> None:
        """Wait until ``cond()`` holds on the latest telemetry, or raise VehicleError."""
        deadline = self._clock() + timeout_s
        while not cond():
            remaining = deadline - self._clock()
            if remaining <= 0:
                s = self.state
                raise VehicleError(
                    f"{what} not seen within {timeout_s:g} s (mode {s.flight_mode.value}, "
                    f"{'armed' if s.armed else 'disarmed'}, {s.landed_state.value}, "
                    f"altitude {s.p_W[2]:.1f} m)"
                )
            self._changed.clear()
            try:
                async with asyncio.timeout(min(remaining, 0.1)):
                    await self._changed.wait()
            except TimeoutError:
                pass

    # ------------------------------------------------------------------ protocol

    async def connect(self) -> None:
        """Open the link, wait for an autopilot and subscribe to its telemetry.

        Raises
        ------
        VehicleError
            Bad URL, or no autopilot heard within ``connect_timeout_s``.
        """
        if self._mavsdk is not None:
            return
        _mavsdk_log_subscribe(_route_mavsdk_log)
        threads_before = native_thread_ids()
        try:
            self._mavsdk = Mavsdk(Configuration.create_with_component_type(ComponentType.GROUND_STATION))
            await self._mavsdk.add_any_connection(self.url)
        except MavsdkError as err:
            await self.close()
            raise VehicleError(f"cannot open the vehicle link {self.url}: {err}") from None
        system = await self._mavsdk.first_autopilot(timeout_s=self.connect_timeout_s)
        if system is None:
            await self.close()
            raise VehicleError(
                f"no autopilot heard on {self.url} within {self.connect_timeout_s:g} s"
                " (is PX4 or `depthpilot sim` running and sending to this port?)"
            )
        self._system = system
        self.library_thread_ids = frozenset(library_threads(threads_before))
        self._action = ActionAsync(system)
        self._offboard = OffboardAsync(system)
        self._telemetry = TelemetryAsync(system)
        tel = self._telemetry
        self._connected = True
        self._last_heard_s = self._clock()
        watches = [
            ("position_velocity_ned", tel.subscribe_position_velocity_ned, self._on_posvel),
            ("attitude_quaternion", tel.subscribe_attitude_quaternion, self._on_attitude),
            ("armed", tel.subscribe_armed, self._on_armed),
            ("flight_mode", tel.subscribe_flight_mode, self._on_mode),
            ("landed_state", tel.subscribe_landed_state, self._on_landed),
            ("health", tel.subscribe_health, self._on_health),
            ("battery", tel.subscribe_battery, self._on_battery),
            ("connection", system.is_connected_state, self._on_connected),
        ]
        for name, stream, apply in watches:
            task = asyncio.create_task(self._watch(name, stream, apply), name=f"telemetry {name}")
            self._tasks.append(task)
        log.info("autopilot found on %s", self.url)

    def _health_missing(self) -> list[str]:
        h = self._health
        if h is None:
            return ["health report"]
        missing = []
        if not h.is_local_position_ok:
            missing.append("local position")
        if not h.is_home_position_ok:
            missing.append("home position")
        if not self._have_position:
            missing.append("position telemetry")
        if self._landed is LandedState.UNKNOWN:
            missing.append("landed state")  # EXTENDED_SYS_STATE: take-off and landing wait on it
        return missing

    async def wait_ready(self) -> None:
        """Wait until local position and home are ok, position streams and the landed state is known.

        Pre-arm checks are not waited for here: PX4 reports them failing for a few
        seconds after boot, and :meth:`arm` retries through that.
        """
        self._require()
        try:
            await self._wait_for("health", lambda: not self._health_missing(), self.ready_timeout_s)
        except VehicleError:
            raise VehicleError(
                f"autopilot not ready within {self.ready_timeout_s:g} s: no "
                + ", ".join(self._health_missing())
            ) from None

    async def arm(self) -> None:
        """Arm, retrying refusals (PX4 refuses for ~5 s after boot) until the deadline.

        Arming is confirmed from telemetry, not from the ACK.
        """
        action, _, _ = self._require()
        deadline = self._clock() + self.arm_timeout_s
        backoff_s = 0.25
        last = "no answer"
        while True:
            try:
                async with asyncio.timeout(self.command_timeout_s):
                    await action.arm()
                break
            except ActionError as err:
                last = _result_name(err)
                if err.result not in _ARM_RETRY:
                    raise VehicleError(f"arming refused by the autopilot ({last})") from None
            except TimeoutError:
                last = "no answer"
            except MavsdkError as err:
                last = str(err)
            if self._clock() + backoff_s > deadline:
                hint = ""
                if self._health is not None and not self._health.is_armable:
                    hint = "; it reports its pre-arm checks failing"
                raise VehicleError(
                    f"arming refused by the autopilot for {self.arm_timeout_s:g} s"
                    f" (last answer: {last}{hint})"
                )
            log.info("arming refused (%s); retrying in %.2f s", last, backoff_s)
            await asyncio.sleep(backoff_s)
            backoff_s = min(backoff_s * 2, 1.0)
        await self._wait_for("armed", lambda: self._armed, self.mode_confirm_timeout_s)

    async def takeoff(self, altitude_m: float) -> None:
        """Take off to ``altitude_m`` above the current position; wait until there."""
        action, _, _ = self._require()
        if not (math.isfinite(altitude_m) and 0.3 < altitude_m <= 100):
            raise VehicleError(f"takeoff altitude must be in (0.3, 100] m, got {altitude_m}")
        z0 = float(self._p_W[2])
        # the autopilot keeps the parameter (PX4 saves MIS_TAKEOFF_ALT): the user's
        # value is put back once the takeoff is over (it is read when the climb
        # starts), or failed; not when the takeoff is cancelled (an abort must not
        # wait on a parameter's round trip)
        try:
            before: float | None = float(await self._command("read the takeoff altitude", action.get_takeoff_altitude))
        except VehicleError as err:
            log.warning("the autopilot's takeoff altitude could not be read (%s); it will keep %g m", err, altitude_m)
            before = None
        await self._command("set takeoff altitude", lambda: action.set_takeoff_altitude(float(altitude_m)))
        try:
            await self._command("takeoff", action.takeoff)
            target = z0 + altitude_m
            await self._wait_for(
                f"takeoff to {altitude_m:g} m",
                lambda: (
                    self._landed == LandedState.IN_AIR
                    and self._p_W[2] >= target - 0.25
                    and abs(self._v_W[2]) < 0.5
                ),
                self.takeoff_timeout_s,
            )
        except VehicleError:
            await self._restore_takeoff_altitude(before, altitude_m)
            raise
        await self._restore_takeoff_altitude(before, altitude_m)

    async def _restore_takeoff_altitude(self, before: float | None, altitude_m: float) -> None:
        """Put the autopilot's takeoff altitude back to ``before`` (never raises)."""
        if before is None or not math.isfinite(before) or before == float(altitude_m):
            return
        try:
            action, _, _ = self._require()
            await self._command("restore the takeoff altitude", lambda: action.set_takeoff_altitude(before))
        except VehicleError as err:
            log.warning("the autopilot keeps takeoff altitude %g m, not the %g m it had: %s", altitude_m, before, err)

    def make_link_realtime(self, priority: int) -> str | None:
        """Run libmavsdk's threads under SCHED_FIFO (:mod:`app.runtime.realtime`).

        Call after :meth:`connect`. Returns None when done, else why not.
        """
        if not self.library_thread_ids:
            return "no MAVSDK threads found (not connected, or no /proc)"
        for tid in sorted(self.library_thread_ids):
            why = make_realtime(priority, tid)
            if why is not None:
                return why
        return None

    def send_setpoint_now(self, p_W: ArrayLike, v_W: ArrayLike, a_W: ArrayLike, yaw_rad: float) -> None:
        """Send one p+v+a setpoint (F_W) from any thread; the streamer's thread calls this.

        Raises
        ------
        VehicleError
            Not connected, a non-finite value, or MAVSDK refused it.
        """
        _, offboard, _ = self._require()
        p = flu_to_ned(np.asarray(p_W, dtype=float).reshape(3))
        v = flu_to_ned(np.asarray(v_W, dtype=float).reshape(3))
        a = flu_to_ned(np.asarray(a_W, dtype=float).reshape(3))
        if not (np.isfinite(np.concatenate([p, v, a])).all() and math.isfinite(yaw_rad)):
            raise VehicleError("refusing to send a non-finite setpoint")
        yaw_deg = yaw_flu_to_ned_deg(yaw_rad)
        try:
            # why the sync call: the async wrapper hops to a thread pool (~0.5 ms, and
            # it queues behind other executor work); the C call only queues a datagram
            offboard._plugin.set_position_velocity_acceleration_ned(
                PositionNedYaw(float(p[0]), float(p[1]), float(p[2]), yaw_deg),
                VelocityNedYaw(float(v[0]), float(v[1]), float(v[2]), yaw_deg),
                AccelerationNed(float(a[0]), float(a[1]), float(a[2])),
            )
        except OffboardError as err:
            raise VehicleError(f"setpoint not sent ({_result_name(err)})") from None
        self.setpoints_sent += 1

    async def send_setpoint(
        self,
        p_W: NDArray[np.float64],
        v_W: NDArray[np.float64],
        a_W: NDArray[np.float64],
        yaw_rad: float,
    ) -> None:
        """Send one p+v+a setpoint (F_W; m, m/s, m/s^2, rad); returns at once."""
        self.send_setpoint_now(p_W, v_W, a_W, yaw_rad)

    async def start_offboard(
        self,
        p_W: NDArray[np.float64],
        v_W: NDArray[np.float64],
        a_W: NDArray[np.float64],
        yaw_rad: float,
    ) -> None:
        """Stream the initial setpoint, ask for offboard, confirm it from the heartbeat.

        The initial setpoint keeps streaming every ``stream_period_s`` until the mode
        is confirmed; the caller's streamer must take over at once (MAVSDK's own
        20 Hz re-send bridges the hand-over).

        Raises
        ------
        VehicleError
            The autopilot refused, or acknowledged but stayed in its mode (PX4 does
            that when it has not seen a setpoint stream).
        """
        _, offboard, _ = self._require()
        self.send_setpoint_now(p_W, v_W, a_W, yaw_rad)

        async def keep_streaming() -> None:
            k = 0
            t0 = self._clock()
            while True:
                k += 1
                await asyncio.sleep(max(0.0, t0 + k * self.stream_period_s - self._clock()))
                self.send_setpoint_now(p_W, v_W, a_W, yaw_rad)

        streamer = asyncio.create_task(keep_streaming(), name="offboard initial stream")
        try:
            await asyncio.sleep(self.offboard_pre_stream_s)
            before = self._mode
            await self._command("start offboard", offboard.start)
            try:
                await self._wait_for(
                    "offboard mode", lambda: self._mode == FlightMode.OFFBOARD, self.mode_confirm_timeout_s
                )
            except VehicleError:
                raise VehicleError(
                    f"autopilot acknowledged offboard but stayed in {self._mode.value} "
                    f"(was {before.value}) for {self.mode_confirm_timeout_s:g} s: "
                    "it has not accepted the setpoint stream"
                ) from None
        finally:
            streamer.cancel()
            try:
                await streamer
            except asyncio.CancelledError:
                pass

    async def stop_offboard(self) -> None:
        """Stop the setpoint stream (MAVSDK's re-sends too) and switch to hold."""
        _, offboard, _ = self._require()
        await self._command("stop offboard", offboard.stop)
        await self._wait_for(
            "leaving offboard", lambda: self._mode != FlightMode.OFFBOARD, self.mode_confirm_timeout_s
        )

    def emergency_hold(self) -> None:
        """Blocking and thread-safe: stop offboard (MAVSDK's re-sends too), then hold.

        For the loop watchdog (:class:`app.runtime.failsafe.LoopWatchdog`), which
        calls it from its own thread while the event loop is stuck. MAVSDK 4's
        plugin calls are ctypes calls into the thread-safe C++ library (its asyncio
        wrappers run the same calls in a thread pool); neither waits on the event
        loop. The mode is not confirmed here: telemetry reaches :attr:`state` only
        through the (stuck) loop.

        Raises
        ------
        VehicleError
            Not connected, or both requests failed.
        """
        action, offboard, _ = self._require()
        errors: list[str] = []
        try:
            offboard._plugin.stop()  # ends the 20 Hz re-sends first, then asks for hold
        except MavsdkError as err:
            errors.append(f"offboard stop: {_result_name(err)}")
        try:
            action._plugin.hold()
        except MavsdkError as err:
            errors.append(f"hold: {_result_name(err)}")
        if len(errors) == 2:
            raise VehicleError("emergency hold failed: " + "; ".join(errors))

    async def release_offboard(self) -> None:
        """End MAVSDK's re-sends of the last setpoint without sending any mode command.

        For when someone else (a pilot, PX4's failsafe) took the vehicle out of
        offboard: :meth:`stop_offboard` would ask for hold and fight them. Destroying
        the offboard plugin ends its re-send timer; a fresh one is made for later use.
        """
        if self._offboard is None or self._system is None:
            return
        self._offboard.destroy()
        self._offboard = OffboardAsync(self._system)

    async def hold(self) -> None:
        """Switch to hold; confirmed from the heartbeat."""
        action, _, _ = self._require()
        await self._command("hold", action.hold)
        await self._wait_for("hold mode", lambda: self._mode == FlightMode.HOLD, self.mode_confirm_timeout_s)

    async def land(self) -> None:
        """Switch to land; confirmed from the heartbeat."""
        action, _, _ = self._require()
        await self._command("land", action.land)
        await self._wait_for(
            "land mode",
            lambda: (
                self._mode == FlightMode.LAND
                or self._landed in (LandedState.LANDING, LandedState.ON_GROUND)
            ),
            self.mode_confirm_timeout_s,
        )

    async def return_to_launch(self) -> None:
        """Switch to PX4's return mode (climb, fly home, land); confirmed from the heartbeat."""
        action, _, _ = self._require()
        await self._command("return to launch", action.return_to_launch)
        await self._wait_for(
            "return mode",
            lambda: self._mode in (FlightMode.RETURN, FlightMode.LAND) or self._landed is LandedState.ON_GROUND,
            self.mode_confirm_timeout_s,
        )

    async def wait_landed_disarmed(self, timeout_s: float = 60.0) -> None:
        """Wait until the vehicle reports on the ground and disarmed."""
        self._require()
        await self._wait_for(
            "landed and disarmed",
            lambda: self._landed == LandedState.ON_GROUND and not self._armed,
            timeout_s,
        )

    async def disarm(self) -> None:
        """Disarm; confirmed from telemetry."""
        action, _, _ = self._require()
        await self._command("disarm", action.disarm)
        await self._wait_for("disarmed", lambda: not self._armed, self.mode_confirm_timeout_s)

    async def close(self) -> None:
        """Cancel telemetry and destroy the MAVSDK instance (ends its re-sends)."""
        for task in self._tasks:
            task.cancel()
        for task in self._tasks:
            try:
                await task
            except (asyncio.CancelledError, MavsdkError):
                pass
        self._tasks.clear()
        for plugin in (self._offboard, self._action, self._telemetry):
            if plugin is not None:
                plugin.destroy()
        self._offboard = self._action = self._telemetry = None
        self._system = None
        if self._mavsdk is not None:
            self._mavsdk.destroy()
            self._mavsdk = None
        self.library_thread_ids = frozenset()
        self._connected = False
