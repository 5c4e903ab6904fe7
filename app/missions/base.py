"""The mission interface: pure state machines, observation in, commands out.

A mission never waits, sleeps, reads a clock or touches a socket. Its executor (the
asyncio supervisor in :mod:`app.runtime.supervisor`, or the lockstep simulator in
:mod:`app.sim.lockstep`) calls :meth:`Mission.step` at about 30 Hz or on each new
depth frame with an :class:`Observation`, and executes the returned commands in
order::

    state = mission.initial_state()
    while True:
        state, commands = mission.step(state, observe())
        for cmd in commands:
            execute(cmd)          # Arm, Takeoff, StartOffboard, Queue, Hold, Land, Event
        if any(isinstance(c, Finish) for c in commands):
            break

Commands and what the executor does with them
---------------------------------------------
Arm()
    Arm the vehicle (retrying temporary rejections); the mission watches
    ``vehicle.armed``.
Takeoff(altitude_m)
    Autopilot takeoff to ``altitude_m`` above home (F_W z).
StartOffboard()
    Prime the setpoint stream with the first queued sample (the mission always sends
    a :class:`Queue` before this) and switch to offboard; the mission watches
    ``vehicle.flight_mode``.
Queue(trajectory, replace)
    Hand a trajectory to the setpoint streamer, which sends at every ``T_s`` the
    sample whose time ``t_s`` (the same clock as :attr:`Observation.t_s`) is due.
    ``replace=False`` appends the samples later than the current queue end;
    ``replace=True`` discards every queued sample at or after the trajectory's first
    time and puts the trajectory in their place. After the last sample the streamer
    keeps sending that sample's position with zero velocity and acceleration.
Hold()
    Stop streaming and switch the autopilot to its hold (loiter) mode. Missions use it
    only when they give up; a planned hover is a queued :class:`Queue` of
    :meth:`Trajectory.hold`.
Land()
    Stop streaming and switch the autopilot to land; the mission watches
    ``vehicle.landed_state`` / ``vehicle.armed``.
Event(kind, data)
    Nothing to execute: write the record to the flight log (mode switches,
    detections, collision checks, phase changes).
Finish(outcome, report)
    The mission is over; ``report`` is the JSON-serialisable mapping
    ``depthpilot run --json`` prints (``outcome`` is added by the executor).

All positions are in F_W (x toward the goal, y left, z up), metres; times in seconds.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace
from enum import Enum
from typing import Any, Generic, Mapping, Protocol, TypeVar

import numpy as np
from numpy.typing import NDArray

from app.errors import ConfigError
from app.perception.camera import DepthFrame
from app.planning.trajectory import Trajectory, TrajectorySample
from app.state import FlightMode, LandedState, VehicleState

__all__ = [
    "Phase",
    "Outcome",
    "QueueSample",
    "Observation",
    "Arm",
    "Takeoff",
    "StartOffboard",
    "Queue",
    "Hold",
    "Land",
    "Event",
    "Finish",
    "Command",
    "Mission",
    "FlightState",
    "PhasedMission",
    "RunResult",
    "min_jerk_trajectory",
]


class Phase(Enum):
    """Where a mission is in its flight."""

    PREFLIGHT = "preflight"
    TAKEOFF = "takeoff"
    TO_START = "to_start"
    RUNNING = "running"
    HOLD = "hold"
    LANDING = "landing"
    DONE = "done"


class Outcome(Enum):
    """How a mission ended (rotorpy's ``ExitStatus``)."""

    SUCCESS = "success"
    STUCK = "stuck"
    COLLISION = "collision"
    ABORTED = "aborted"
    TIMEOUT = "timeout"
    FAILSAFE = "failsafe"
    ERROR = "error"


# The last queued sample (t_s, p_W, v_W, a_W, yaw_rad), as the streamer reports it.
QueueSample = TrajectorySample


@dataclass(frozen=True, eq=False)
class Observation:
    """What a mission sees at one step.

    Attributes
    ----------
    t_s : float
        Now, seconds, on the clock of the trajectories' ``t_s`` (monotonic clock of the
        supervisor, or simulated time in lockstep).
    vehicle : VehicleState
        Latest telemetry, F_W; ``vehicle.stamp_s`` is on the same clock.
    frame : DepthFrame or None
        The latest depth frame; it may be old (compare ``frame.stamp_s`` with ``t_s``)
        and it may be the same frame as at the previous step.
    queue_end : TrajectorySample or None
        The last sample in the streamer's queue, None when the queue is empty (all
        streamed, or nothing queued yet): where a planner's next patch starts.
    queue_remaining_s : float
        Seconds of queued samples still to stream (0 when the queue has run out).
    """

    t_s: float
    vehicle: VehicleState
    frame: DepthFrame | None = None
    queue_end: TrajectorySample | None = None
    queue_remaining_s: float = 0.0


# --------------------------------------------------------------------------- commands


@dataclass(frozen=True)
class Arm:
    """Arm the vehicle."""


@dataclass(frozen=True)
class Takeoff:
    """Autopilot takeoff to ``altitude_m`` above home (F_W z), metres."""

    altitude_m: float


@dataclass(frozen=True)
class StartOffboard:
    """Prime the setpoint stream from the queue and switch to offboard."""


@dataclass(frozen=True, eq=False)
class Queue:
    """Queue a trajectory for the streamer (see the module docstring for ``replace``)."""

    trajectory: Trajectory
    replace: bool = True


@dataclass(frozen=True)
class Hold:
    """Stop streaming and switch the autopilot to hold."""


@dataclass(frozen=True)
class Land:
    """Stop streaming and land at the current position."""


@dataclass(frozen=True, eq=False)
class Event:
    """A record for the flight log only (no action).

    Attributes
    ----------
    kind : str
        Record type, e.g. ``"phase"``, ``"mode_switch"``, ``"gate_detected"``.
    data : Mapping
        JSON-serialisable payload.
    """

    kind: str
    data: Mapping[str, Any] = field(default_factory=dict)


@dataclass(frozen=True, eq=False)
class Finish:
    """The mission is over."""

    outcome: Outcome
    report: Mapping[str, Any]


Command = Arm | Takeoff | StartOffboard | Queue | Hold | Land | Event | Finish

S = TypeVar("S")


class Mission(Protocol[S]):
    """A mission: a pure state machine over observations."""

    def initial_state(self) -> S:
        """The state before the first observation."""
        ...

    def step(self, state: S, obs: Observation) -> tuple[S, tuple[Command, ...]]:
        """One transition: the next state and the commands to execute, in order."""
        ...


# --------------------------------------------------------------------------- helpers


def min_jerk_trajectory(
    t0_s: float,
    p0_W: NDArray[np.float64],
    p1_W: NDArray[np.float64],
    duration_s: float,
    t_s_s: float,
    yaw0_rad: float,
    yaw1_rad: float | None = None,
) -> Trajectory:
    """A rest-to-rest minimum-jerk (quintic) move from ``p0_W`` to ``p1_W``.

    Parameters
    ----------
    t0_s : float
        Time of the first sample, seconds.
    p0_W, p1_W : (3,) ndarray
        Start and end positions, metres, F_W.
    duration_s : float
        Move duration (> 0), seconds.
    t_s_s : float
        Sample period T_s, seconds.
    yaw0_rad, yaw1_rad : float
        Start and end heading; the heading follows the same quintic profile along the
        shorter arc. ``yaw1_rad`` None keeps ``yaw0_rad``.

    Returns
    -------
    Trajectory
        ``ceil(duration_s / t_s_s) + 1`` samples from ``t0_s`` to ``t0_s + duration_s``.
    """
    if not duration_s > 0 or not t_s_s > 0:
        raise ValueError("duration_s and t_s_s must be > 0")
    p0 = np.asarray(p0_W, dtype=float)
    d = np.asarray(p1_W, dtype=float) - p0
    n = int(math.ceil(duration_s / t_s_s - 1e-9)) + 1
    tau = np.linspace(0.0, 1.0, n)
    s = 10 * tau**3 - 15 * tau**4 + 6 * tau**5
    ds = (30 * tau**2 - 60 * tau**3 + 30 * tau**4) / duration_s
    dds = (60 * tau - 180 * tau**2 + 120 * tau**3) / duration_s**2
    yaw1 = yaw0_rad if yaw1_rad is None else yaw1_rad
    dyaw = math.atan2(math.sin(yaw1 - yaw0_rad), math.cos(yaw1 - yaw0_rad))
    return Trajectory(
        t0_s + tau * duration_s,
        p0 + s[:, None] * d,
        ds[:, None] * d,
        dds[:, None] * d,
        yaw0_rad + s * dyaw,
    )


def move_duration_s(distance_m: float, v_max_m_s: float, a_max_m_s2: float) -> float:
    """Duration of a minimum-jerk move that stays within the speed and acceleration limits.

    A quintic over ``D`` metres in ``T`` seconds peaks at ``1.875 D / T`` m/s and
    ``5.774 D / T**2`` m/s^2.
    """
    if distance_m <= 0:
        return 1.0
    return max(1.0, 1.875 * distance_m / v_max_m_s, math.sqrt(5.774 * distance_m / a_max_m_s2))


@dataclass(frozen=True, eq=False)
class RunResult:
    """What a mission's RUNNING phase returns when it is over."""

    outcome: Outcome
    report: Mapping[str, Any]
    hold_at_W: NDArray[np.float64] | None = None  # None: hold where the vehicle is


I = TypeVar("I")


@dataclass(frozen=True, eq=False)
class FlightState(Generic[I]):
    """The state every mission shares, around the mission-specific ``inner`` state.

    Attributes
    ----------
    phase : Phase
    phase_t0_s : float or None
        When the current phase began (None before the first observation).
    start_t_s : float or None
        Time of the first observation; the mission timeout counts from it.
    requested : bool
        The phase's one-shot command (Arm, Takeoff, StartOffboard, Land) was sent.
    path_length_m : float
        Flown path length from telemetry since takeoff, metres.
    last_p_W : (3,) ndarray or None
        Position of the last telemetry sample counted, F_W.
    last_stamp_s : float
        Stamp of the last telemetry sample counted.
    result : RunResult or None
        Set when RUNNING ended (or the mission gave up); reported at Finish.
    inner : I
        The mission-specific state (None until TO_START begins).
    ground_z_m : float or None
        Height of the vehicle in F_W where it armed (None before): the takeoff, the
        airborne test and the landing are judged from it. An autopilot's local frame
        puts the ground where its estimator started, not necessarily at z = 0.
    """

    phase: Phase = Phase.PREFLIGHT
    phase_t0_s: float | None = None
    start_t_s: float | None = None
    requested: bool = False
    path_length_m: float = 0.0
    last_p_W: NDArray[np.float64] | None = None
    last_stamp_s: float = -math.inf
    result: RunResult | None = None
    inner: I | None = None
    ground_z_m: float | None = None

    def height_m(self, v: VehicleState) -> float:
        """The vehicle's height above where it armed (above z = 0 before it armed)."""
        return float(v.p_W[2]) - (0.0 if self.ground_z_m is None else self.ground_z_m)


class PhasedMission(Generic[I]):
    """Preflight, takeoff, offboard start, hold and landing, shared by every mission.

    A subclass implements :meth:`begin` (enter TO_START: build the inner state and
    queue the move to the start), :meth:`run` (TO_START and RUNNING transitions, with
    ``inner`` saying which it is in) and :meth:`extra_report`.

    Parameters
    ----------
    takeoff_altitude_m : float
        Autopilot takeoff altitude, metres above home.
    timeout_s : float
        The whole mission's time budget from the first observation, seconds.
    t_s_s : float
        Setpoint period T_s, seconds.
    hold_s : float
        Hover time after RUNNING before landing, seconds.
    phase_timeout_s : float
        Time allowed for arming, takeoff, offboard start and landing each, seconds.
    """

    def __init__(
        self,
        takeoff_altitude_m: float,
        timeout_s: float,
        t_s_s: float,
        hold_s: float = 2.0,
        phase_timeout_s: float = 30.0,
    ) -> None:
        if not (takeoff_altitude_m > 0 and timeout_s > 0 and t_s_s > 0):
            raise ConfigError("takeoff_altitude_m, timeout_s and t_s_s must be > 0")
        self.takeoff_altitude_m = float(takeoff_altitude_m)
        self.timeout_s = float(timeout_s)
        self.t_s_s = float(t_s_s)
        self.hold_s = float(hold_s)
        self.phase_timeout_s = float(phase_timeout_s)

    # ------------------------------------------------------------- subclass hooks

    def begin(self, obs: Observation) -> tuple[I, tuple[Command, ...]]:
        """Enter TO_START from a hover in offboard: the inner state and the first queue."""
        raise NotImplementedError

    def run(
        self, inner: I, obs: Observation
    ) -> tuple[I, tuple[Command, ...], Phase, RunResult | None]:
        """One TO_START / RUNNING transition.

        Returns
        -------
        inner, commands, phase, result
            ``phase`` is TO_START or RUNNING (where the mission is after the step);
            a non-None ``result`` ends RUNNING: the mission then hovers and lands.
        """
        raise NotImplementedError

    def extra_report(self, inner: I | None) -> dict[str, Any]:
        """Mission-specific report fields (gates passed, tracking RMSE, ...)."""
        return {}

    def preflight(self, obs: Observation) -> str | None:
        """Why the mission must not arm from where the vehicle is, or None (checked before arming)."""
        return None

    def progress(self, inner: I, obs: Observation) -> str:
        """A few words on where the mission is, for the progress lines (e.g. the distance to go)."""
        return ""

    def describe(self, state: FlightState[I], obs: Observation) -> str:
        """The progress-line text for ``state`` (empty before the mission proper begins)."""
        if state.inner is None or state.phase not in (Phase.TO_START, Phase.RUNNING):
            return ""
        return self.progress(state.inner, obs)

    # ------------------------------------------------------------- the machine

    def initial_state(self) -> FlightState[I]:
        return FlightState()

    def step(
        self, state: FlightState[I], obs: Observation
    ) -> tuple[FlightState[I], tuple[Command, ...]]:
        if state.phase is Phase.DONE:
            return state, ()
        if state.start_t_s is None:
            state = replace(state, start_t_s=obs.t_s, phase_t0_s=obs.t_s)
        state = self._odometry(state, obs.vehicle)
        assert state.start_t_s is not None and state.phase_t0_s is not None
        in_phase_s = obs.t_s - state.phase_t0_s
        v = obs.vehicle

        if state.phase in (Phase.TO_START, Phase.RUNNING) and obs.t_s - state.start_t_s > self.timeout_s:
            return self._give_up(state, obs, Outcome.TIMEOUT, "mission timeout")
        offboard_confirmed = state.phase in (Phase.TO_START, Phase.RUNNING, Phase.HOLD) and state.inner is not None
        if offboard_confirmed and v.flight_mode is not FlightMode.OFFBOARD:
            # the autopilot left offboard on its own (RC override, link loss, failsafe)
            reason = f"autopilot left offboard for {v.flight_mode.value}"
            state = replace(state, result=RunResult(Outcome.FAILSAFE, {"reason": reason}))
            cmds: tuple[Command, ...] = (Event("failsafe", {"reason": reason}),)
            if v.flight_mode not in (FlightMode.LAND, FlightMode.RETURN):
                cmds += (Land(),)
            return self._to(state, Phase.LANDING, obs, cmds, requested=True)

        if state.phase is Phase.PREFLIGHT:
            if v.armed:
                state = replace(state, ground_z_m=float(v.p_W[2]) if state.ground_z_m is None else state.ground_z_m)
                return self._to(state, Phase.TAKEOFF, obs, (Takeoff(self.takeoff_altitude_m),), requested=True)
            if in_phase_s > self.phase_timeout_s:
                return self._finish(state, obs, Outcome.ERROR, "vehicle did not arm")
            if not state.requested:
                refused = self.preflight(obs)
                if refused is not None:
                    return self._finish(state, obs, Outcome.ERROR, refused)
                # (where it arms is the ground; a vehicle armed by someone else is taken as it is)
                return replace(state, requested=True, ground_z_m=float(v.p_W[2])), (Arm(),)
            return state, ()

        if state.phase is Phase.TAKEOFF:
            if not state.requested:
                return self._to(state, Phase.TAKEOFF, obs, (Takeoff(self.takeoff_altitude_m),), requested=True)
            if in_phase_s > self.phase_timeout_s + self.takeoff_altitude_m:
                return self._give_up(state, obs, Outcome.ERROR, "takeoff altitude not reached")
            reached = state.height_m(v) >= self.takeoff_altitude_m - 0.25 and float(np.linalg.norm(v.v_W)) < 0.5
            if reached and v.landed_state is not LandedState.TAKING_OFF:
                hover = Trajectory.hold(obs.t_s, v.p_W, v.yaw_rad)
                return self._to(
                    state, Phase.TO_START, obs, (Queue(hover, replace=True), StartOffboard()), requested=True
                )
            return state, ()

        if state.phase is Phase.TO_START and state.inner is None:
            # waiting for the autopilot to confirm offboard
            if v.flight_mode is FlightMode.OFFBOARD:
                inner, cmds = self.begin(obs)
                return replace(state, inner=inner), cmds
            if in_phase_s > self.phase_timeout_s:
                return self._give_up(state, obs, Outcome.ERROR, "offboard mode not confirmed")
            return state, ()

        if state.phase in (Phase.TO_START, Phase.RUNNING):
            assert state.inner is not None
            inner, cmds, phase, result = self.run(state.inner, obs)
            state = replace(state, inner=inner)
            if result is not None:
                hold_p = result.hold_at_W
                if hold_p is None:
                    hold_p = obs.queue_end.p_W if obs.queue_end is not None else v.p_W
                hover = Trajectory.hold(obs.t_s, hold_p, v.yaw_rad if obs.queue_end is None else obs.queue_end.yaw_rad)
                extra: tuple[Command, ...] = () if result.hold_at_W is None else (Queue(hover, replace=False),)
                return self._to(replace(state, result=result), Phase.HOLD, obs, cmds + extra, requested=False)
            if phase is not state.phase:
                return self._to(state, phase, obs, cmds, requested=False)
            return state, cmds

        if state.phase is Phase.HOLD:
            settled = obs.queue_remaining_s <= 0.0 and float(np.linalg.norm(v.v_W)) < 0.3
            if (settled and in_phase_s >= self.hold_s) or in_phase_s > self.hold_s + 10.0:
                return self._to(state, Phase.LANDING, obs, (Land(),), requested=True)
            return state, ()

        if state.phase is Phase.LANDING:
            if not state.requested:
                return self._to(state, Phase.LANDING, obs, (Land(),), requested=True)
            landed = v.landed_state is LandedState.ON_GROUND or (not v.armed and state.height_m(v) < 0.3)
            result = state.result or RunResult(Outcome.ERROR, {"reason": "landed without a result"})
            if landed:
                return self._finish(state, obs, result.outcome, None)
            if in_phase_s > self.phase_timeout_s + self.takeoff_altitude_m * 2:
                return self._finish(state, obs, Outcome.ERROR, "landing not confirmed")
            return state, ()

        raise AssertionError(f"unhandled phase {state.phase}")  # pragma: no cover

    # ------------------------------------------------------------- internals

    @staticmethod
    def _odometry(state: FlightState[I], v: VehicleState) -> FlightState[I]:
        if v.stamp_s <= state.last_stamp_s:
            return state
        p = np.asarray(v.p_W, dtype=float)
        if state.last_p_W is None or state.phase in (Phase.PREFLIGHT, Phase.DONE):
            return replace(state, last_p_W=p.copy(), last_stamp_s=v.stamp_s)
        step_m = float(np.linalg.norm(p - state.last_p_W))
        return replace(
            state,
            last_p_W=p.copy(),
            last_stamp_s=v.stamp_s,
            path_length_m=state.path_length_m + step_m,
        )

    def _to(
        self,
        state: FlightState[I],
        phase: Phase,
        obs: Observation,
        cmds: tuple[Command, ...],
        requested: bool,
    ) -> tuple[FlightState[I], tuple[Command, ...]]:
        event = Event("phase", {"from": state.phase.value, "to": phase.value})
        new = replace(state, phase=phase, phase_t0_s=obs.t_s, requested=requested)
        return new, (event,) + cmds if phase is not state.phase else cmds

    def _give_up(
        self, state: FlightState[I], obs: Observation, outcome: Outcome, reason: str
    ) -> tuple[FlightState[I], tuple[Command, ...]]:
        """Stop where we are and land, then finish with ``outcome``."""
        result = RunResult(outcome, {"reason": reason})
        airborne = obs.vehicle.armed and state.height_m(obs.vehicle) > 0.3
        if not airborne:
            return self._finish(replace(state, result=result), obs, outcome, reason)
        state = replace(state, result=result)
        return self._to(state, Phase.LANDING, obs, (Event("give_up", {"outcome": outcome.value, "reason": reason}), Hold(), Land()), requested=True)

    def _finish(
        self, state: FlightState[I], obs: Observation, outcome: Outcome, reason: str | None
    ) -> tuple[FlightState[I], tuple[Command, ...]]:
        report: dict[str, Any] = {}
        if state.result is not None:
            report.update(state.result.report)
        if reason is not None:
            report.setdefault("reason", reason)
        report["duration_s"] = round(obs.t_s - (obs.t_s if state.start_t_s is None else state.start_t_s), 3)
        report["path_length_m"] = round(state.path_length_m, 3)
        report.update(self.extra_report(state.inner))
        report.setdefault("mode_switches", 0)
        new = replace(state, phase=Phase.DONE, phase_t0_s=obs.t_s)
        return new, (Event("phase", {"from": state.phase.value, "to": Phase.DONE.value}), Finish(outcome, report))
