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
from functools import partial
from typing import Any, Callable, Coroutine, Mapping, Protocol

import numpy as np

from app.config import AbortPolicy
from app.errors import OperatorError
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
    Phase,
    Queue,
    StartOffboard,
    Takeoff,
)
from app.planning.trajectory import Trajectory, TrajectorySample
from app.runtime.failsafe import FailsafeAction, FailsafeInputs, FailsafeMonitor, FailsafeTriggered, LoopWatchdog
from app.runtime.geofence import Geofence
from app.runtime.protocols import DepthSource, VehicleLink, sync_method
from app.runtime.realtime import DEFAULT_PRIORITY
from app.runtime.streamer import SetpointStreamer, TrajectoryQueue, hold_sample
from app.runtime.worker import ProcessStepper, Stepper, ThreadStepper
from app.state import FlightMode, LandedState

__all__ = ["FlightLogSink", "RunReport", "Supervisor"]


def _same(mission: Any) -> Any:
    """The mission itself (a picklable factory for the mission's process)."""
    return mission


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
        send_now = sync_method(vehicle, "send_setpoint_now")
        if send_now is not None:
            # the vehicle can be fed from the streamer's own thread: so can this sink
            self._send_now = send_now
            self.send_setpoint_now = self._send_now_logged

    async def send_setpoint(self, p_W: Any, v_W: Any, a_W: Any, yaw_rad: float) -> None:
        await self._vehicle.send_setpoint(p_W, v_W, a_W, yaw_rad)
        self._log.setpoint(self._clock(), p_W, v_W, a_W, yaw_rad, source=self._streamer().mode.value)

    def _send_now_logged(self, p_W: Any, v_W: Any, a_W: Any, yaw_rad: float) -> None:
        self._send_now(p_W, v_W, a_W, yaw_rad)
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
    depth_max_age_s : float, optional
        Frames older than this are not handed to the mission (the planner then makes
        no new patch); default the mission's ``failsafe.depth_stale_s``, which also
        drops the queued plan so the streamer brakes and holds (app/runtime/failsafe.py).
    telemetry_timeout_s : float, optional
        Telemetry older than this while streaming ends the run (outcome failsafe);
        default the mission's ``failsafe.telemetry_timeout_s``.
    switch_interval_s : float
        Python's thread switch interval while flying: how long the mission step's
        worker thread may hold the interpreter before the streamer runs.
    wait_arm : bool
        After the preflight checks (connect, health, depth started) wait for the
        operator's arm (:meth:`operator_arm`, ``depthpilot arm``) before the mission runs.
    abort_policy : AbortPolicy, optional
        What :meth:`operator_abort` does after leaving offboard; default the mission's
        ``operator.abort_policy``.
    mission : Mission, optional
        The state machine to fly instead of ``make_mission(mission_cfg)`` (benches).
    step_in : {"thread", "process"}
        Where the mission's step (the planner) runs: a worker thread of this process
        (the streamer may then wait for the interpreter lock while numpy or scipy
        computes), or a child process at a lower priority (app/runtime/worker.py; the
        mission must be picklable) that competes for the CPU instead, which pays on
        a computer with cores to spare (`depthpilot run --planner-in`).
    step_nice : int
        Niceness added to the mission's process.
    realtime_priority : int or None
        When the vehicle can be fed from any thread (``send_setpoint_now``, the
        MAVSDK vehicle) the streamer ticks in a thread of its own; this is the
        SCHED_FIFO priority asked for it and for the MAVSDK library's threads
        (:mod:`app.runtime.realtime`). None: time-shared like everything else. A
        refusal (no permission) is reported in a progress line and in
        :meth:`health`, and the flight goes on time-shared.

    Operator control (app/runtime/operator.py calls these from the event loop): the
    flight runs as a task; an abort cancels it in any phase, stops the streamer and
    MAVSDK's own re-sends (``stop_offboard``: the autopilot holds) and then applies
    the policy; the outcome is ``aborted``.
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
        depth_max_age_s: float | None = None,
        telemetry_timeout_s: float | None = None,
        switch_interval_s: float = 0.0005,
        clock: Callable[[], float] = time.monotonic,
        wait_arm: bool = False,
        abort_policy: AbortPolicy | None = None,
        mission: Any = None,
        step_in: str = "thread",
        step_nice: int = 5,
        realtime_priority: int | None = DEFAULT_PRIORITY,
    ) -> None:
        self.cfg = mission_cfg
        self.vehicle = vehicle
        self.depth = depth
        self.flight_log = flight_log
        self.progress = progress or (lambda line: None)
        self.tick_hz = float(tick_hz)
        fs_cfg = mission_cfg.failsafe
        if depth_max_age_s is not None:
            fs_cfg = fs_cfg.model_copy(update={"depth_stale_s": float(depth_max_age_s)})
        if telemetry_timeout_s is not None:
            fs_cfg = fs_cfg.model_copy(update={"telemetry_timeout_s": float(telemetry_timeout_s)})
        self.depth_max_age_s = fs_cfg.depth_stale_s
        self.telemetry_timeout_s = fs_cfg.telemetry_timeout_s
        self.failsafes = FailsafeMonitor(fs_cfg)
        self._fs_state = self.failsafes.initial_state()
        self.needs_depth = mission_cfg.mission in ("square_gates", "obstacle_field")
        self.loop_watchdog = LoopWatchdog(fs_cfg.loop_stall_s, self._watchdog_trip, clock=clock)
        self.failsafe_reason: str | None = None
        self.patches_refused = 0  # Queue commands dropped during a depth hold
        self.switch_interval_s = float(switch_interval_s)
        self.clock = clock
        planner = mission_cfg.planner
        self.queue = TrajectoryQueue()
        sink: Any = vehicle
        if flight_log is not None:
            sink = _LoggingSink(vehicle, flight_log, lambda: self.streamer, clock)
        in_thread = sync_method(sink, "send_setpoint_now") is not None and clock is time.monotonic
        self.realtime_priority = realtime_priority if in_thread else None
        self.link_realtime_error: str | None = None
        self.streamer = SetpointStreamer(
            sink, self.queue, planner.t_s_s, planner.limits.a_max_m_s2, clock=clock,
            fence=Geofence.from_mission(mission_cfg), in_thread=in_thread,
            realtime_priority=self.realtime_priority,
        )
        if step_in == "thread":
            self.stepper: Stepper = ThreadStepper(mission if mission is not None else make_mission(mission_cfg))
        elif step_in == "process":
            if mission is None:
                make_mission(mission_cfg)  # a mission that cannot be built fails here, before anything starts
                factory = partial(make_mission, mission_cfg)
            else:
                factory = partial(_same, mission)
            self.stepper = ProcessStepper(factory, nice=step_nice)
        else:
            raise DepthpilotError(f"step_in must be 'process' or 'thread', not {step_in!r}")
        self.step_in = step_in
        self._stream_task: asyncio.Task[None] | None = None
        self._tg: asyncio.TaskGroup | None = None
        self._offboard = False
        self.step_ms: list[float] = []  # each step as the mission loop waited for it
        self.step_compute_ms: list[float] = []  # the step itself
        self._last_progress_s = -math.inf
        self._phase = "preflight"
        self._last_logged_telemetry_s = -math.inf
        self._last_logged_seq: int | None = None
        self._t_first_s: float | None = None
        # operator control (app/runtime/operator.py drives the operator_* methods)
        self.wait_arm = bool(wait_arm)
        self.abort_policy = AbortPolicy(abort_policy or mission_cfg.operator.abort_policy)
        self._operator_armed = asyncio.Event()
        self._abort: tuple[str, AbortPolicy, str] | None = None  # (who, policy, phase at the request)
        self._flight_task: asyncio.Task[Finish] | None = None
        self._flight_done = False
        self._offboard_used = False
        self._outcome: Outcome | None = None
        self.link_up = False  # the autopilot was heard (a run that never heard it flew nothing)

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
        self.loop_watchdog.start()
        try:
            finish = await self._abortable(self._preflight_and_fly())
            return RunReport(finish.outcome, self.clock() - t0, dict(finish.report))
        except asyncio.CancelledError:
            await self._safe_stop("interrupted")
            return RunReport(Outcome.ABORTED, self.clock() - t0, {}, "interrupted")
        except BaseException as exc:  # a failed task, or a bug: the vehicle must still land
            err = _first_error(exc)
            if isinstance(err, FailsafeTriggered):
                return await self._failsafe_stop(err, t0)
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
            self.loop_watchdog.stop()
            await self._stop_streaming()
            await self.stepper.close()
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
        period_s = 1.0 / self.tick_hz
        next_tick = self.clock()
        while True:
            obs = self._observe()
            self._log_observation(obs)
            t_step = time.perf_counter()
            # the pure step (planning, gate detection) runs in the mission's process
            # (or a worker thread) so the streamer's deadlines are served meanwhile
            reply = await self.stepper.step(obs)
            self.step_ms.append((time.perf_counter() - t_step) * 1e3)
            self.step_compute_ms.append(reply.compute_ms)
            if len(self.step_ms) > 100_000:
                del self.step_ms[:50_000]
                del self.step_compute_ms[:50_000]
            for cmd in reply.commands:
                finish = await self._execute(cmd)
                if finish is not None:
                    return finish
            self._report_progress(reply.phase, reply.describe, obs)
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
        """The failsafes at 20 Hz (app/runtime/failsafe.py) and the loop watchdog's heartbeat."""
        while True:
            await asyncio.sleep(0.05)
            self.loop_watchdog.beat()
            self._check_failsafes()

    def _check_failsafes(self) -> None:
        """Evaluate the failsafe policy once; act on a depth hold, raise on a terminal one."""
        self._fs_state, d = self.failsafes.step(self._fs_state, self._failsafe_inputs())
        if d.action is FailsafeAction.DEPTH_HOLD:
            self.queue.clear()  # no sample due: the streamer brakes from the last sent one and holds
            self._log("failsafe", {"action": d.action.value, "reason": d.reason})
            self.progress(f"failsafe: {d.reason}: braking to a hold")
        elif d.action is FailsafeAction.DEPTH_RESUME:
            self._log("failsafe", {"action": d.action.value, "reason": d.reason})
            self.progress("failsafe: fresh depth again: planning resumes")
        elif d.action is not FailsafeAction.NONE:
            raise FailsafeTriggered(d.action, d.reason)

    def _failsafe_inputs(self) -> FailsafeInputs:
        v = self.vehicle.state
        now = self.clock()
        depth_age_s = None
        if self.needs_depth and self.depth is not None:
            arrival_s = getattr(self.depth.stats, "last_arrival_s", None)
            depth_age_s = math.inf if arrival_s is None else now - arrival_s
        return FailsafeInputs(
            t_s=now,
            streaming=self._offboard,
            airborne=v.armed and v.landed_state is not LandedState.ON_GROUND,
            running=self._phase == Phase.RUNNING.value,
            depth_age_s=depth_age_s,
            telemetry_age_s=now - v.stamp_s,
            flight_mode=v.flight_mode,
            battery_fraction=v.battery_fraction,
            watchdog_tripped=self.loop_watchdog.tripped.is_set(),
        )

    def _raise_link(self) -> None:
        """Put the vehicle link's own threads at the streamer's real-time priority."""
        raise_link = sync_method(self.vehicle, "make_link_realtime")
        if self.realtime_priority is None or raise_link is None:
            return
        self.link_realtime_error = raise_link(self.realtime_priority)
        if self.link_realtime_error is None:
            self.progress(f"setpoint path at real-time priority {self.realtime_priority} (SCHED_FIFO)")
        else:
            self.progress(
                f"setpoint path without real-time priority: {self.link_realtime_error};"
                " on a busy computer expect setpoint jitter of several ms (README, Known limits)"
            )

    def realtime(self) -> dict[str, Any]:
        """Where the setpoint path runs: the streamer's thread and the link's, and why not."""
        st = self.streamer
        asked = self.realtime_priority
        return {
            "streamer_in_thread": st.in_thread,
            "priority": asked,
            "streamer_realtime": asked is not None and st.stats.ticks > 0 and st.realtime_error is None,
            "link_realtime": asked is not None and self.link_realtime_error is None,
            "refused": st.realtime_error or self.link_realtime_error,
        }

    def _watchdog_trip(self) -> None:
        """Run by the loop watchdog's thread: take offboard away while the loop is stuck."""
        hold = getattr(self.vehicle, "emergency_hold", None)
        if hold is None:
            raise VehicleError("this vehicle link has no thread-safe emergency hold")
        hold()

    def health(self) -> dict[str, Any]:
        """Failsafe and bad-input counters: depth source stats, geofence clips, failsafe state."""
        out: dict[str, Any] = {
            "failsafe": self.failsafe_reason,
            "depth_holds": self._fs_state.depth_holds,
            "depth_hold_active": self._fs_state.depth_hold,
            "patches_refused": self.patches_refused,
            "geofence_clips": self.streamer.stats.fence_clips,
            "loop_watchdog_tripped": self.loop_watchdog.tripped.is_set(),
            "setpoint_path": self.realtime(),
        }
        if self.depth is not None:
            st = self.depth.stats
            out["depth"] = {
                k: getattr(st, k) for k in ("received", "accepted", "stale", "malformed", "superseded")
            }
        return out

    def _report_progress(self, phase: str | None, extra: str, obs: Observation) -> None:
        phase = phase or "?"
        if phase != self._phase or obs.t_s - self._last_progress_s >= 1.0:
            self._phase = phase
            self._last_progress_s = obs.t_s
            p = obs.vehicle.p_W
            self.progress(
                f"t={obs.t_s - self._t_first(obs):6.1f}s phase={phase:<9} "
                f"mode={obs.vehicle.flight_mode.value:<8} p=({p[0]:5.1f},{p[1]:5.1f},{p[2]:4.1f}) m"
                + (f" {extra}" if extra else "")
            )

    def _t_first(self, obs: Observation) -> float:
        if self._t_first_s is None:
            self._t_first_s = obs.t_s
        return self._t_first_s

    # ------------------------------------------------------------------ operator

    async def _preflight_and_fly(self) -> Finish:
        """Connect, check health, wait for the operator's arm when asked, then fly."""
        async with asyncio.TaskGroup() as tg:
            # the mission's process imports and builds the planner while we connect
            tg.create_task(self.stepper.start(), name="mission-process")
            self._phase = "connecting"
            await self.vehicle.connect()
            self.link_up = True
            self._raise_link()
            self._phase = "preflight_checks"
            self.progress("autopilot connected; waiting for health")
            await self.vehicle.wait_ready()
            self.progress("vehicle healthy")
        if self.depth is not None:
            await self.depth.start()
        if self.wait_arm:
            self._phase = "waiting_for_arm"
            self._log("waiting_for_arm", {})
            self.progress("preflight checks passed; waiting for the operator's arm (depthpilot arm)")
            await self._operator_armed.wait()
            self._phase = Phase.PREFLIGHT.value
        return await self._fly()

    async def _abortable(self, flight: Coroutine[Any, Any, Finish]) -> Finish:
        """Run the flight as a task that an operator's abort cancels; then apply the policy."""
        if self._abort is not None:  # aborted before the run began
            flight.close()
            self._flight_done = True
            return await self._apply_abort()
        task = asyncio.create_task(flight, name="flight")
        self._flight_task = task
        try:
            finish = await task
            self._outcome = finish.outcome
            return finish
        except asyncio.CancelledError:
            me = asyncio.current_task()
            if self._abort is None or (me is not None and me.cancelling() > 0):
                raise  # the run itself was cancelled (Ctrl-C): run() makes the safe stop
        finally:
            self._flight_task = None
            self._flight_done = True
            if self._abort is None:
                self._phase = "ending"
        finish = await self._apply_abort()
        self._outcome = finish.outcome
        return finish

    async def _apply_abort(self) -> Finish:
        """Out of offboard at once (streamer and MAVSDK's re-sends stopped), then the policy."""
        assert self._abort is not None
        who, policy, phase = self._abort
        self._phase = "aborting"
        self._log("abort", {"by": who, "policy": policy.value, "phase": phase})
        await self._stop_streaming()
        v = self.vehicle.state
        error: str | None = None
        try:
            if v.armed and v.landed_state is not LandedState.ON_GROUND:
                if v.flight_mode is FlightMode.OFFBOARD or self._offboard_used:
                    try:
                        await self.vehicle.stop_offboard()  # ends MAVSDK's re-sends; PX4 holds
                    except VehicleError as err:
                        log.warning("abort: stop offboard failed (%s); commanding hold", err)
                        await self.vehicle.hold()
                self.progress(f"aborted by {who}: {policy.value}")
                await self._abort_action(policy)
            elif v.armed and v.flight_mode is FlightMode.TAKEOFF:
                # PX4 reports the ground until its land detector sees the climb: the
                # vehicle may be leaving it, where a disarm would drop it
                self.progress(f"aborted by {who} during the takeoff: landing")
                await self.vehicle.land()
            elif v.armed:
                self.progress(f"aborted by {who} on the ground: disarming")
                await self.vehicle.disarm()
            else:
                self.progress(f"aborted by {who} before flight: nothing flies")
        except (VehicleError, TimeoutError) as err:
            error = f"abort incomplete: {err}"
            self.progress(error)
        report: dict[str, Any] = {"reason": f"aborted by {who}", "abort_policy": policy.value, "aborted_in_phase": phase}
        if error is not None:
            report["error"] = error
        return Finish(Outcome.ABORTED, report)

    async def _abort_action(self, policy: AbortPolicy) -> None:
        mode = self.vehicle.state.flight_mode
        if policy is AbortPolicy.HOLD:
            if mode is not FlightMode.HOLD:
                await self.vehicle.hold()
            return
        if policy is AbortPolicy.RETURN:
            rtl = getattr(self.vehicle, "return_to_launch", None)
            if rtl is not None:
                if mode is not FlightMode.RETURN:
                    await rtl()
            else:
                self.progress("abort: this vehicle link cannot return to launch: landing")
                policy = AbortPolicy.LAND
        if policy is AbortPolicy.LAND and mode is not FlightMode.LAND:
            await self.vehicle.land()
        async with asyncio.timeout(180.0):
            await self.vehicle.wait_landed_disarmed(timeout_s=175.0)

    def operator_status(self) -> dict[str, Any]:
        """A JSON-serialisable snapshot for ``depthpilot status``."""
        v = self.vehicle.state
        out: dict[str, Any] = {
            "mission": self.cfg.mission,
            "name": self.cfg.name,
            "phase": self._phase,
            "waiting_for_arm": self._phase == "waiting_for_arm",
            "wait_arm": self.wait_arm,
            "abort_policy": self.abort_policy.value,
            "streaming": self._offboard,
            "vehicle": {
                "mode": v.flight_mode.value,
                "armed": v.armed,
                "landed_state": v.landed_state.value,
                "link_up": v.link_up,
                "p_W_m": [round(float(x), 3) for x in v.p_W],
                "telemetry_age_s": round(self.clock() - v.stamp_s, 3) if v.stamp_s > 0 else None,
                "battery_fraction": v.battery_fraction,
            },
            "aborted_by": None if self._abort is None else self._abort[0],
            "outcome": None if self._outcome is None else self._outcome.value,
        }
        out.update(self.health())
        return out

    def operator_arm(self, who: str) -> dict[str, Any]:
        """The operator's go: arm and fly; only while waiting for it."""
        if self._phase != "waiting_for_arm" or self._abort is not None:
            why = "it was started without --wait-arm" if not self.wait_arm else f"phase is {self._phase}"
            raise OperatorError(f"not waiting for the operator's arm ({why})")
        log.info("operator arm by %s", who)
        self._log("operator_arm", {"by": who})
        self.progress(f"armed by {who}")
        self._operator_armed.set()
        return {"phase": self._phase}

    def operator_abort(self, who: str, policy: AbortPolicy | None = None) -> dict[str, Any]:
        """Abort in any phase: the flight task is cancelled now and ``policy`` applied."""
        if self._flight_done:
            raise OperatorError(f"the flight is already ending (phase {self._phase})")
        if self._abort is not None:
            return {"policy": self._abort[1].value, "already": True}
        policy = policy or self.abort_policy
        log.info("operator abort by %s (policy %s) in phase %s", who, policy.value, self._phase)
        self.progress(f"abort requested by {who} in phase {self._phase}")
        self._abort = (who, policy, self._phase)
        if self._flight_task is not None:
            self._flight_task.cancel()
        return {"policy": policy.value, "phase": self._phase}

    def operator_land(self, who: str) -> dict[str, Any]:
        """Stop the mission and land where the vehicle is (an abort with policy land)."""
        return self.operator_abort(who, AbortPolicy.LAND)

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
        if self._fs_state.done:
            # a terminal failsafe has decided and its stop owns the vehicle (the task
            # that decided it is ending the flight): the mission commands nothing more,
            # or a Land it sent on seeing the same mode change would fly after a release
            self._log("command_refused", {"command": type(cmd).__name__, "why": "failsafe in charge"})
            return None
        if isinstance(cmd, (Hold, Land)):
            # the mission lands when the autopilot leaves offboard; if someone else took
            # it, the failsafe policy (release: command nothing) must decide first
            self._check_failsafes()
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
        if self._fs_state.depth_hold:
            self.patches_refused += 1  # depth is stale: no new patches until it is fresh
            return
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
        if self.streamer.fence is not None:
            initial, _ = self.streamer.fence.clip(initial)  # not even the first setpoint leaves the fence
        # the vehicle primes the stream itself (PX4 switches only after ~1 s of
        # setpoints) and confirms the mode; the streamer takes over at once
        self._offboard_used = True  # from here MAVSDK may re-send setpoints by itself
        await self.vehicle.start_offboard(initial.p_W, initial.v_W, initial.a_W, initial.yaw_rad)
        assert self._tg is not None, "offboard starts inside the flight's task group"
        self._stream_task = self._tg.create_task(self.streamer.run(initial), name="streamer")
        self._offboard = True
        self.loop_watchdog.arm()
        self.progress("offboard confirmed by the autopilot's mode")

    async def _stop_streaming(self) -> None:
        task, self._stream_task = self._stream_task, None
        self._offboard = False
        self.loop_watchdog.disarm()
        if task is not None and not task.done():
            task.cancel()
            try:
                await task
            except (asyncio.CancelledError, VehicleError):
                pass

    async def _failsafe_stop(self, err: FailsafeTriggered, t0: float) -> RunReport:
        """Execute a terminal failsafe (see app/runtime/failsafe.py); never raises."""
        self.failsafe_reason = err.reason
        self.progress(f"failsafe: {err.reason}")
        self._log("failsafe", {"action": err.action.value, "reason": err.reason})
        await self._stop_streaming()
        release = getattr(self.vehicle, "release_offboard", None)
        if release is not None:
            await release()  # MAVSDK's re-sends of the last setpoint end; no mode command
        if err.action is FailsafeAction.LAND:
            await self._safe_stop(err.reason)
        elif err.action is FailsafeAction.LINK_LOST:
            await self._link_lost_stop()
        else:
            self.progress("failsafe: the autopilot is flying; depthpilot commands nothing more")
        report = {"reason": err.reason, "failsafe": err.action.value}
        return RunReport(Outcome.FAILSAFE, self.clock() - t0, report, err.reason)

    async def _link_lost_stop(self) -> None:
        """Telemetry lost: ask for hold (if it gets through), land if the link returns in our hold."""
        fs = self.failsafes.cfg
        deadline = self.clock() + fs.link_recover_s
        try:
            async with asyncio.timeout(max(0.1, fs.link_recover_s)):
                await self.vehicle.stop_offboard()
        except (VehicleError, TimeoutError):
            pass
        while self.clock() < deadline and self.clock() - self.vehicle.state.stamp_s > fs.telemetry_timeout_s:
            await asyncio.sleep(0.1)
        # telemetry is back: the mode is reported on change and with the 1 Hz heartbeat,
        # so give it time to show what PX4 did meanwhile (its offboard-loss failsafe)
        settle_end_s = self.clock() + 2.5
        while self.clock() < settle_end_s and self.vehicle.state.flight_mode is FlightMode.OFFBOARD:
            await asyncio.sleep(0.1)
        v = self.vehicle.state
        if v.flight_mode is FlightMode.OFFBOARD and self.clock() - v.stamp_s <= fs.telemetry_timeout_s:
            try:
                await self.vehicle.stop_offboard()  # still ours: take it to hold, then land
            except VehicleError as err:
                self.progress(f"failsafe: stop offboard failed: {err}")
            v = self.vehicle.state
        if self.clock() - v.stamp_s > fs.telemetry_timeout_s:
            self.progress(
                f"failsafe: no telemetry for {fs.link_recover_s:g} s more: PX4's own offboard-loss"
                " failsafe (COM_OBL_RC_ACT) is in charge"
            )
        elif v.flight_mode is FlightMode.HOLD:
            await self._safe_stop("link lost, back in our hold")
        else:
            self.progress(f"failsafe: link back, autopilot in {v.flight_mode.value}: left to it")

    async def _safe_stop(self, reason: str) -> None:
        """Hold, then land and wait for the ground; never raises."""
        self._log("safe_stop", {"reason": reason})
        await self._stop_streaming()
        v = self.vehicle.state
        # (armed in TAKEOFF is taken as flying: PX4 reports the ground until its
        # land detector sees the climb, and would go on to hover)
        if not v.armed or (v.landed_state is LandedState.ON_GROUND and v.flight_mode is not FlightMode.TAKEOFF):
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
