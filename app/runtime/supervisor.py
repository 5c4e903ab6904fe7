"""The supervisor: the task group that flies a mission in real time.

It wires the coroutines of the application:

* depth ingestion (the :class:`~app.runtime.protocols.DepthSource` receives in the
  background; the supervisor takes its latest frame),
* the mission loop: at ``tick_hz`` (and on each new depth frame) it builds an
  :class:`~app.missions.base.Observation` from the latest telemetry, depth frame and
  queue, calls the pure :meth:`Mission.step` (which runs the planner) and executes
  the commands it returns,
* the setpoint streamer (:class:`~app.runtime.streamer.SetpointStreamer`), a task of
  its own that sends the queued, collision-checked trajectory every T_s and never
  waits on planning,
* watchdogs: telemetry staleness and the autopilot leaving offboard end the flight
  (the latter is also seen by the mission, which then lands unless the pilot or
  PX4 already took the vehicle elsewhere: the supervisor never fights the pilot).

Any failure of a task leads to a safe stop: streaming stops, the vehicle is put in
hold, then landed, and the run ends with outcome ``error`` (or ``aborted`` on an
interrupt); never an unhandled exception in the air.
"""

from __future__ import annotations

import asyncio
import logging
import math
import sys
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Mapping, Protocol

import numpy as np

from app.errors import DepthpilotError, VehicleError
from app.missions import make_mission
from app.missions.base import (
    Arm,
    Command,
    Event,
    Finish,
    Hold,
    Land,
    Observation,
    Outcome,
    Queue,
    StartOffboard,
    Takeoff,
)
from app.planning.trajectory import Trajectory, TrajectorySample
from app.runtime.protocols import DepthSource, VehicleLink
from app.runtime.streamer import SetpointStreamer, TrajectoryQueue, hold_sample
from app.state import FlightMode, LandedState

__all__ = ["FlightLogSink", "RunReport", "Supervisor"]


def _first_error(exc: BaseException) -> BaseException:
    """The first leaf of a (nested) exception group, or ``exc`` itself."""
    while isinstance(exc, BaseExceptionGroup) and exc.exceptions:
        exc = exc.exceptions[0]
    return exc

log = logging.getLogger(__name__)


class FlightLogSink(Protocol):
    """Where the supervisor writes its records: :class:`app.flightlog.writer.FlightLogWriter`."""

    def setpoint(self, t_s: float, p_W: Any, v_W: Any, a_W: Any, yaw_rad: float, source: str = "plan") -> None: ...
    def telemetry(self, state: Any) -> None: ...
    def depth(self, t_s: float, frame: Any) -> None: ...
    def trajectory(self, t_s: float, traj: Any, kind: str = "queued", **extra: Any) -> None: ...
    def mode_switch(self, t_s: float, source: str, target: str, **extra: Any) -> None: ...
    def event(self, t_s: float, kind: str, **data: Any) -> None: ...


class _LoggingSink:
    """The vehicle's setpoint input, with every sent setpoint written to the log."""

    def __init__(self, vehicle: VehicleLink, flight_log: FlightLogSink, streamer: Callable[[], Any], clock: Callable[[], float]) -> None:
        self._vehicle = vehicle
        self._log = flight_log
        self._streamer = streamer
        self._clock = clock

    async def send_setpoint(self, p_W: Any, v_W: Any, a_W: Any, yaw_rad: float) -> None:
        await self._vehicle.send_setpoint(p_W, v_W, a_W, yaw_rad)
        self._log.setpoint(self._clock(), p_W, v_W, a_W, yaw_rad, source=self._streamer().mode.value)


@dataclass
class RunReport:
    """The result of one flight."""

    outcome: Outcome
    duration_s: float
    report: dict[str, Any] = field(default_factory=dict)
    error: str | None = None


class Supervisor:
    """Flies one mission with a vehicle link and an optional depth source.

    Parameters
    ----------
    mission_cfg : FigureEightMission | SquareGatesMission | ObstacleFieldMission
        The validated mission.
    vehicle : VehicleLink
        Connected or not: :meth:`run` connects and waits for health.
    depth : DepthSource, optional
        Needed by the obstacle and gate missions.
    flight_log : FlightLogSink, optional
    progress : callable, optional
        ``progress(line: str)`` for the human progress lines.
    tick_hz : float
        Mission/planner loop rate, Hz.
    depth_max_age_s : float
        Frames older than this are not handed to the mission (the planner then makes
        no new patch and the streamer brakes to a hold when the queue runs dry).
    telemetry_timeout_s : float
        Telemetry older than this in flight ends the run (failsafe).
    switch_interval_s : float
        Python's thread switch interval while flying: how long the mission step's
        worker thread may hold the interpreter before the streamer runs.
    """

    def __init__(
        self,
        mission_cfg: Any,
        vehicle: VehicleLink,
        depth: DepthSource | None = None,
        flight_log: FlightLogSink | None = None,
        progress: Callable[[str], None] | None = None,
        *,
        tick_hz: float = 30.0,
        depth_max_age_s: float = 0.25,
        telemetry_timeout_s: float = 1.5,
        switch_interval_s: float = 0.0005,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        self.cfg = mission_cfg
        self.vehicle = vehicle
        self.depth = depth
        self.flight_log = flight_log
        self.progress = progress or (lambda line: None)
        self.tick_hz = float(tick_hz)
        self.depth_max_age_s = float(depth_max_age_s)
        self.telemetry_timeout_s = float(telemetry_timeout_s)
        self.switch_interval_s = float(switch_interval_s)
        self.clock = clock
        planner = mission_cfg.planner
        self.queue = TrajectoryQueue()
        sink: Any = vehicle
        if flight_log is not None:
            sink = _LoggingSink(vehicle, flight_log, lambda: self.streamer, clock)
        self.streamer = SetpointStreamer(
            sink, self.queue, planner.t_s_s, planner.limits.a_max_m_s2, clock=clock
        )
        self.mission = make_mission(mission_cfg)
        self._stream_task: asyncio.Task[None] | None = None
        self._tg: asyncio.TaskGroup | None = None
        self._offboard = False
        self.step_ms: list[float] = []
        self._last_progress_s = -math.inf
        self._phase = "preflight"
        self._last_logged_telemetry_s = -math.inf
        self._last_logged_seq: int | None = None

    # ------------------------------------------------------------------ records

    def _log(self, kind: str, data: Mapping[str, Any]) -> None:
        if self.flight_log is None:
            return
        if kind == "mode_switch":
            d = dict(data)
            self.flight_log.mode_switch(
                self.clock(), str(d.pop("source", d.pop("from", "?"))), str(d.pop("target", d.pop("to", "?"))), **d
            )
        else:
            self.flight_log.event(self.clock(), kind, **dict(data))

    def _log_observation(self, obs: Observation) -> None:
        fl = self.flight_log
        if fl is None:
            return
        if obs.vehicle.stamp_s > self._last_logged_telemetry_s:
            self._last_logged_telemetry_s = obs.vehicle.stamp_s
            fl.telemetry(obs.vehicle)
        if obs.frame is not None and obs.frame.seq != self._last_logged_seq:
            self._last_logged_seq = obs.frame.seq
            fl.depth(obs.t_s, obs.frame)

    # ------------------------------------------------------------------ running

    async def run(self) -> RunReport:
        """Connect, fly the mission to its end, land; return the report."""
        t0 = self.clock()
        switch_interval = sys.getswitchinterval()
        sys.setswitchinterval(min(switch_interval, self.switch_interval_s))
        try:
            await self.vehicle.connect()
            self.progress("autopilot connected; waiting for health")
            await self.vehicle.wait_ready()
            self.progress("vehicle healthy")
            if self.depth is not None:
                await self.depth.start()
            finish = await self._fly()
            return RunReport(finish.outcome, self.clock() - t0, dict(finish.report))
        except asyncio.CancelledError:
            await self._safe_stop("interrupted")
            return RunReport(Outcome.ABORTED, self.clock() - t0, {}, "interrupted")
        except BaseException as exc:  # a failed task, or a bug: the vehicle must still land
            err = _first_error(exc)
            if isinstance(err, (KeyboardInterrupt, SystemExit)):
                await self._safe_stop("interrupted")
                raise
            if isinstance(err, DepthpilotError):
                msg = str(err)
            else:
                log.error("supervisor failure", exc_info=err)
                msg = f"internal error: {type(err).__name__}: {err}"
            self.progress(f"error: {msg}")
            await self._safe_stop(msg)
            return RunReport(Outcome.ERROR, self.clock() - t0, {}, msg)
        finally:
            await self._stop_streaming()
            if self.depth is not None:
                await self.depth.close()
            sys.setswitchinterval(switch_interval)

    async def _fly(self) -> Finish:
        """The task group: mission loop (in the body), watchdog, and the streamer once started."""
        async with asyncio.TaskGroup() as tg:
            self._tg = tg
            watchdog = tg.create_task(self._watchdog(), name="watchdog")
            try:
                finish = await self._mission_loop()
            finally:
                watchdog.cancel()
                await self._stop_streaming()
        return finish

    async def _mission_loop(self) -> Finish:
        state = self.mission.initial_state()
        period_s = 1.0 / self.tick_hz
        next_tick = self.clock()
        while True:
            obs = self._observe()
            self._log_observation(obs)
            t_step = time.perf_counter()
            # the pure step (planning, gate detection) runs in a worker thread so the
            # streamer's deadlines are served while it computes; with the switch
            # interval lowered it can hold the interpreter for at most ~0.5 ms
            state, commands = await asyncio.to_thread(self.mission.step, state, obs)
            self.step_ms.append((time.perf_counter() - t_step) * 1e3)
            if len(self.step_ms) > 100_000:
                del self.step_ms[:50_000]
            for cmd in commands:
                finish = await self._execute(cmd)
                if finish is not None:
                    return finish
            self._report_progress(state, obs)
            next_tick += period_s
            delay = next_tick - self.clock()
            if delay < 0:
                next_tick = self.clock()
                delay = 0.0
            if self.depth is not None and delay > 0:
                # wake early on a new frame, so the planner sees it at once
                await self.depth.next_frame(delay)
            else:
                await asyncio.sleep(delay)

    def _observe(self) -> Observation:
        frame = None
        if self.depth is not None:
            frame = self.depth.latest(max_age_s=self.depth_max_age_s)
        end = self.queue.end_sample()
        now = self.clock()
        remaining = 0.0 if end is None else max(0.0, end.t_s - now)
        return Observation(now, self.vehicle.state, frame, end, remaining)

    async def _watchdog(self) -> None:
        """Ends the flight when telemetry goes stale while offboard (link lost)."""
        while True:
            await asyncio.sleep(0.1)
            v = self.vehicle.state
            age_s = self.clock() - v.stamp_s
            if self._offboard and age_s > self.telemetry_timeout_s:
                raise VehicleError(f"telemetry stale for {age_s:.1f} s (link lost?)")

    def _report_progress(self, state: Any, obs: Observation) -> None:
        phase = getattr(getattr(state, "phase", None), "value", "?")
        if phase != self._phase or obs.t_s - self._last_progress_s >= 1.0:
            self._phase = phase
            self._last_progress_s = obs.t_s
            p = obs.vehicle.p_W
            extra = ""
            describe = getattr(self.mission, "describe", None)
            if callable(describe):
                extra = describe(state, obs)
            self.progress(
                f"t={obs.t_s - self._t_first(obs):6.1f}s phase={phase:<9} "
                f"mode={obs.vehicle.flight_mode.value:<8} p=({p[0]:5.1f},{p[1]:5.1f},{p[2]:4.1f}) m"
                + (f" {extra}" if extra else "")
            )

    def _t_first(self, obs: Observation) -> float:
        if not hasattr(self, "_t_first_s"):
            self._t_first_s = obs.t_s
        return self._t_first_s

    # ------------------------------------------------------------------ commands

    async def _execute(self, cmd: Command) -> Finish | None:
        if isinstance(cmd, Event):
            self._log(cmd.kind, dict(cmd.data))
            return None
        if isinstance(cmd, Queue):
            self._queue(cmd.trajectory, cmd.replace)
            return None
        if isinstance(cmd, Finish):
            self._log("finish", {"outcome": cmd.outcome.value, **dict(cmd.report)})
            return cmd
        self._log("command", {"command": type(cmd).__name__})
        if isinstance(cmd, Arm):
            await self.vehicle.arm()
            self.progress("armed")
        elif isinstance(cmd, Takeoff):
            self.progress(f"taking off to {cmd.altitude_m:.1f} m")
            await self.vehicle.takeoff(cmd.altitude_m)
        elif isinstance(cmd, StartOffboard):
            await self._start_offboard()
        elif isinstance(cmd, Hold):
            await self._stop_streaming()
            await self.vehicle.hold()
        elif isinstance(cmd, Land):
            await self._stop_streaming()
            if self.vehicle.state.flight_mode not in (FlightMode.LAND, FlightMode.RETURN):
                await self.vehicle.land()
            self.progress("landing")
        else:  # pragma: no cover - the Command union is closed
            raise DepthpilotError(f"unknown mission command {cmd!r}")
        return None

    def _queue(self, traj: Trajectory, replace: bool) -> None:
        if not replace:
            end = self.queue.end_sample()
            if end is not None:
                keep = traj.t_s > end.t_s + 1e-9
                if not keep.any():
                    return
                traj = traj.slice(int(np.argmax(keep)))
        self.queue.push(traj)
        if self.flight_log is not None:
            self.flight_log.trajectory(self.clock(), traj, kind="queued")

    async def _start_offboard(self) -> None:
        v = self.vehicle.state
        first = self.queue.end_sample()
        initial = first if first is not None else hold_sample(self.clock(), v.p_W, v.yaw_rad)
        # the vehicle primes the stream itself (PX4 switches only after ~1 s of
        # setpoints) and confirms the mode; the streamer takes over at once
        await self.vehicle.start_offboard(initial.p_W, initial.v_W, initial.a_W, initial.yaw_rad)
        assert self._tg is not None, "offboard starts inside the flight's task group"
        self._stream_task = self._tg.create_task(self.streamer.run(initial), name="streamer")
        self._offboard = True
        self.progress("offboard confirmed by the autopilot's mode")

    async def _stop_streaming(self) -> None:
        task, self._stream_task = self._stream_task, None
        self._offboard = False
        if task is not None and not task.done():
            task.cancel()
            try:
                await task
            except (asyncio.CancelledError, VehicleError):
                pass

    async def _safe_stop(self, reason: str) -> None:
        """Hold, then land and wait for the ground; never raises."""
        self._log("safe_stop", {"reason": reason})
        await self._stop_streaming()
        v = self.vehicle.state
        if not v.armed or v.landed_state is LandedState.ON_GROUND:
            return
        try:
            async with asyncio.timeout(60.0):
                if v.flight_mode is FlightMode.OFFBOARD:
                    try:
                        await self.vehicle.stop_offboard()
                    except VehicleError:
                        await self.vehicle.hold()
                self.progress("safe stop: landing")
                await self.vehicle.land()
                await self.vehicle.wait_landed_disarmed(timeout_s=55.0)
        except (VehicleError, TimeoutError) as err:
            self.progress(f"safe stop incomplete: {err}")
        except asyncio.CancelledError:
            raise
