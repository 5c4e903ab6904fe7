"""The setpoint streamer: one p+v+a setpoint every T_s, never a stale one.

The planner appends collision-checked patches to a :class:`TrajectoryQueue` (the
q_d^k of the thesis); the :class:`SetpointStreamer` wakes on drift-free deadlines
``t_k = t_0 + k T_s`` and sends the sample due at ``t_k``: as a coroutine of the event
loop, or (``in_thread``, what the MAVSDK vehicle gets) in a thread of its own, at
real-time priority where the system grants it (:mod:`app.runtime.realtime`). When the queue
has no sample due (planning is late, or there is no safe plan) it brakes: a straight
deceleration at ``a_max`` from the last sent velocity to rest, then a hold at the
stopping point, all sent as p+v+a setpoints, continuous with the last sent one. It
never re-sends a plan sample whose time has passed.

All times are seconds on one monotonic clock (``time.monotonic`` by default), the
same clock the planner stamps its patches with. All vectors are in F_W.
"""

from __future__ import annotations

import asyncio
import inspect
import logging
import threading
import time
from dataclasses import dataclass, field
from enum import Enum
from typing import Awaitable, Callable

import numpy as np
from numpy.typing import ArrayLike, NDArray

from app.errors import SetpointError, VehicleError
from app.planning.trajectory import Trajectory, TrajectorySample
from app.runtime.geofence import Geofence
from app.runtime.protocols import SetpointSink, sync_method
from app.runtime.realtime import make_realtime

__all__ = [
    "hold_sample",
    "TrajectoryQueue",
    "StreamMode",
    "TickRecord",
    "StreamStats",
    "brake_sample",
    "SetpointStreamer",
    "jitter_summary",
]

log = logging.getLogger(__name__)

SendFn = Callable[[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], float], Awaitable[None]]


def hold_sample(t_s: float, p_W: ArrayLike, yaw_rad: float) -> TrajectorySample:
    """A zero-velocity, zero-acceleration sample at ``p_W`` (metres, F_W).

    Raises
    ------
    SetpointError
        Non-finite position or yaw.
    """
    p = np.asarray(p_W, dtype=float).reshape(3)
    if not (np.isfinite(p).all() and np.isfinite(yaw_rad)):
        raise SetpointError("hold position and yaw must be finite")
    return TrajectorySample(float(t_s), p.copy(), np.zeros(3), np.zeros(3), float(yaw_rad))


class TrajectoryQueue:
    """The queue q_d^k of planned samples, ordered by due time.

    The planner calls :meth:`push` with each checked patch; the streamer calls
    :meth:`pop_due` once per tick. A patch replaces every queued sample due at or
    after its first sample (a new plan from a given time supersedes the old one from
    that time on) and is appended after the rest: pushing at the end is the thesis's
    receding horizon, pushing earlier is a re-plan.

    Safe to share between the event loop and the streamer's thread: every method
    holds one lock, briefly.
    """

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._traj: Trajectory | None = None
        self._next = 0  # index of the first sample not yet popped
        self.dropped = 0  # samples removed without ever being sent

    def __len__(self) -> int:
        with self._lock:
            return 0 if self._traj is None else len(self._traj) - self._next

    def push(self, patch: Trajectory) -> None:
        """Append a checked patch (F_W; ``patch.t_s`` on the streamer clock).

        Raises
        ------
        SetpointError
            Empty patch, non-increasing times or non-finite values.
        """
        if len(patch) == 0:
            raise SetpointError("trajectory patch is empty")
        for name in ("t_s", "p_W", "v_W", "a_W", "yaw_rad"):
            if not np.isfinite(getattr(patch, name)).all():
                raise SetpointError(f"trajectory patch has non-finite {name}")
        if len(patch) > 1 and not (np.diff(patch.t_s) > 0).all():
            raise SetpointError("trajectory patch times must be strictly increasing")
        with self._lock:
            self._push(patch)

    def _push(self, patch: Trajectory) -> None:
        if self._traj is None or self._next >= len(self._traj):
            self._traj, self._next = patch, 0
            return
        rest = self._traj.slice(self._next)
        keep = int(np.searchsorted(rest.t_s, patch.t_s[0], side="left"))
        self._traj = Trajectory.concat([rest.slice(0, keep), patch]) if keep else patch
        self._next = 0

    def clear(self) -> None:
        """Forget every queued sample (abort: the streamer then brakes)."""
        with self._lock:
            self.dropped += 0 if self._traj is None else len(self._traj) - self._next
            self._traj, self._next = None, 0

    def end_sample(self) -> TrajectorySample | None:
        """The last queued sample: where the next patch should start, or None."""
        with self._lock:
            if self._traj is None or self._next >= len(self._traj):
                return None
            return self._sample(len(self._traj) - 1)

    def peek_t_s(self) -> float | None:
        """Due time of the next queued sample, or None if empty."""
        with self._lock:
            if self._traj is None or self._next >= len(self._traj):
                return None
            return float(self._traj.t_s[self._next])

    def pop_due(self, t_s: float, half_window_s: float) -> TrajectorySample | None:
        """Pop the sample due at ``t_s``; drop the samples whose time has passed.

        The sample due is the latest with ``t_s - half_window_s <= t <= t_s +
        half_window_s``. Earlier samples are dropped (counted in :attr:`dropped`):
        their time is over and sending them would be flying a stale setpoint. Later
        samples stay queued. Returns None when no sample is due (the queue ran dry,
        or the next patch starts later): the caller must brake.
        """
        with self._lock:
            return self._pop_due(t_s, half_window_s)

    def _pop_due(self, t_s: float, half_window_s: float) -> TrajectorySample | None:
        traj = self._traj
        if traj is None:
            return None
        ts = traj.t_s
        lo = int(np.searchsorted(ts, t_s - half_window_s, side="left"))
        hi = int(np.searchsorted(ts, t_s + half_window_s, side="right"))
        lo = max(lo, self._next)
        if hi <= lo:
            # nothing due; samples before the window are over
            over = lo - self._next
            self.dropped += over
            self._next += over
            return None
        self.dropped += hi - 1 - self._next
        self._next = hi
        return self._sample(hi - 1)

    def _sample(self, i: int) -> TrajectorySample:
        assert self._traj is not None
        return self._traj.sample(i)


def brake_sample(start: TrajectorySample, t_s: float, a_max_m_s2: float) -> TrajectorySample:
    """The braking profile from ``start`` evaluated at ``t_s``.

    A straight-line deceleration at ``a_max_m_s2`` from ``start.v_W`` to rest, then a
    hold at the stopping point ``p0 + |v0|^2 / (2 a_max) * v0/|v0|``.

    Parameters
    ----------
    start : TrajectorySample
        The last sample sent before braking (its ``t_s`` is where the profile starts).
    t_s : float
        Evaluation time, seconds, >= ``start.t_s``.
    a_max_m_s2 : float
        Deceleration magnitude, m/s^2, > 0.
    """
    tau = max(0.0, t_s - start.t_s)
    speed = float(np.linalg.norm(start.v_W))
    if speed < 1e-9:
        return TrajectorySample(t_s, start.p_W.copy(), np.zeros(3), np.zeros(3), start.yaw_rad)
    v_hat = start.v_W / speed
    t_stop = speed / a_max_m_s2
    if tau >= t_stop:
        p = start.p_W + v_hat * (speed * speed / (2.0 * a_max_m_s2))
        return TrajectorySample(t_s, p, np.zeros(3), np.zeros(3), start.yaw_rad)
    a = -a_max_m_s2 * v_hat
    p = start.p_W + start.v_W * tau + 0.5 * a * tau * tau
    v = start.v_W + a * tau
    return TrajectorySample(t_s, p, v, a, start.yaw_rad)


class StreamMode(str, Enum):
    """What the streamer sent at a tick."""

    PLAN = "plan"  # a queued sample
    BRAKE = "brake"  # decelerating: the queue ran dry
    HOLD = "hold"  # at rest at the stopping point (or the initial hold)


@dataclass(frozen=True)
class TickRecord:
    """One sent setpoint as the streamer saw it (for logs and tests)."""

    k: int
    deadline_s: float
    sent_s: float
    mode: StreamMode
    sample: TrajectorySample


@dataclass
class StreamStats:
    """Counters of a streamer run."""

    ticks: int = 0
    plan_ticks: int = 0
    brake_ticks: int = 0
    hold_ticks: int = 0
    missed_ticks: int = 0  # deadlines skipped because the loop was blocked longer than T_s
    send_errors: int = 0
    brakes: int = 0  # times the queue ran dry while a plan was streaming
    fence_clips: int = 0  # setpoints the geofence had to move or stop at a face
    sent_s: list[float] = field(default_factory=list)  # send times, seconds (bounded)


def jitter_summary(times_s: ArrayLike, t_s_s: float) -> dict[str, float]:
    """Period jitter statistics of a series of event times.

    Parameters
    ----------
    times_s : (N,) array_like
        Event times, seconds, increasing.
    t_s_s : float
        Nominal period T_s, seconds.

    Returns
    -------
    dict
        ``period_jitter_p50_ms``, ``period_jitter_p99_ms``, ``period_jitter_max_ms``
        (statistics of |period - T_s|), ``max_gap_ms`` (longest period),
        ``mean_period_ms`` and ``n``.
    """
    t = np.asarray(times_s, dtype=float)
    if t.size < 3:
        raise SetpointError(f"need at least 3 events to measure jitter, got {t.size}")
    period = np.diff(t)
    jitter = np.abs(period - t_s_s)
    return {
        "n": int(t.size),
        "mean_period_ms": float(period.mean() * 1e3),
        "period_jitter_p50_ms": float(np.percentile(jitter, 50) * 1e3),
        "period_jitter_p99_ms": float(np.percentile(jitter, 99) * 1e3),
        "period_jitter_max_ms": float(jitter.max() * 1e3),
        "max_gap_ms": float(period.max() * 1e3),
    }


class SetpointStreamer:
    """Sends the queued trajectory every ``t_s_s`` on drift-free deadlines.

    Parameters
    ----------
    sink : SetpointSink or async callable
        The vehicle (its ``send_setpoint``) or ``async f(p_W, v_W, a_W, yaw_rad)``.
    queue : TrajectoryQueue
        Filled by the planner.
    t_s_s : float
        Setpoint period T_s, seconds.
    a_max_m_s2 : float
        Braking deceleration, m/s^2 (the planner's ``limits.a_max_m_s2``).
    clock : callable, optional
        Monotonic clock in seconds; must be the clock of the patches' ``t_s`` and,
        for the deadlines to be honoured, the event loop's clock (the default).
    spin_s : float, optional
        Busy-wait the last ``spin_s`` seconds before each deadline instead of
        sleeping, trading CPU for timer precision (asyncio's timers are good to
        about 1 ms); 0 disables. Event-loop streamer only.
    max_send_failures : int, optional
        Consecutive failed sends after which :meth:`run` raises VehicleError.
    history : int, optional
        Number of send times kept in ``stats.sent_s``; ``records`` keeps as many.
    keep_records : bool, optional
        Keep a :class:`TickRecord` per tick (tests, flight log).
    fence : Geofence, optional
        Every setpoint is clipped into it just before it is sent
        (:mod:`app.runtime.geofence`): no setpoint outside it is ever sent.
    in_thread : bool, optional
        Tick in a thread of its own instead of the event loop: the deadlines are then
        kept to the kernel timer's precision (tens of microseconds, where asyncio's
        selector wakes on whole milliseconds) and nothing the loop does (depth
        decoding, telemetry callbacks, the planner's replies) delays a setpoint. The
        sink must then have ``send_setpoint_now`` (synchronous, callable from any
        thread), and ``clock`` must be ``time.monotonic``, the clock the thread
        sleeps on.
    realtime_priority : int, optional
        With ``in_thread``: run that thread under SCHED_FIFO at this priority
        (:mod:`app.runtime.realtime`); when the system refuses, the thread runs
        time-shared and :attr:`realtime_error` says why.
    """

    def __init__(
        self,
        sink: SetpointSink | SendFn,
        queue: TrajectoryQueue,
        t_s_s: float,
        a_max_m_s2: float,
        *,
        clock: Callable[[], float] = time.monotonic,
        spin_s: float = 0.0,
        max_send_failures: int = 25,
        history: int = 200_000,
        keep_records: bool = False,
        fence: Geofence | None = None,
        in_thread: bool = False,
        realtime_priority: int | None = None,
    ) -> None:
        if not (np.isfinite(t_s_s) and t_s_s > 0):
            raise SetpointError(f"T_s must be > 0 s, got {t_s_s}")
        if not (np.isfinite(a_max_m_s2) and a_max_m_s2 > 0):
            raise SetpointError(f"a_max must be > 0 m/s^2, got {a_max_m_s2}")
        if not (0.0 <= spin_s < t_s_s):
            raise SetpointError(f"spin_s must be in [0, T_s), got {spin_s}")
        send = getattr(sink, "send_setpoint", sink)
        if not callable(send):
            raise SetpointError("sink must have send_setpoint or be an async callable")
        self._send: SendFn = send  # type: ignore[assignment]
        self._send_now: Callable[..., None] | None = None
        if in_thread:
            send_now = sync_method(sink, "send_setpoint_now")
            if send_now is None:
                raise SetpointError("a streamer in its own thread needs a sink with a synchronous send_setpoint_now")
            if clock is not time.monotonic:
                raise SetpointError("a streamer in its own thread keeps time.monotonic deadlines; no other clock")
            self._send_now = send_now
        if in_thread and spin_s > 0:
            raise SetpointError("spin_s applies to the event-loop streamer; in its own thread it sleeps precisely")
        if realtime_priority is not None:
            if not in_thread:
                raise SetpointError("realtime_priority applies to a streamer in its own thread (in_thread=True)")
            if not 1 <= int(realtime_priority) <= 99:
                raise SetpointError(f"realtime_priority must be in 1-99, got {realtime_priority}")
        self.realtime_priority = None if realtime_priority is None else int(realtime_priority)
        self.realtime_error: str | None = None  # why the thread runs without it
        self.queue = queue
        self.t_s_s = float(t_s_s)
        self.a_max_m_s2 = float(a_max_m_s2)
        self._clock = clock
        self._spin_s = float(spin_s)
        self._max_failures = int(max_send_failures)
        self._history = int(history)
        self._keep_records = keep_records
        self.fence = fence
        self.stats = StreamStats()
        self.records: list[TickRecord] = []
        self.mode = StreamMode.HOLD
        self.last_sent: TrajectorySample | None = None
        self._brake_from: TrajectorySample | None = None

    async def run(self, initial: TrajectorySample) -> None:
        """Stream until cancelled, starting from the hold ``initial``.

        ``initial`` is what is sent while no plan is due at the start (normally the
        offboard start setpoint). Raises VehicleError after ``max_send_failures``
        consecutive failed sends.
        """
        self.last_sent = initial
        self._brake_from = hold_sample(initial.t_s, initial.p_W, initial.yaw_rad)
        self.mode = StreamMode.HOLD
        if self._send_now is not None:
            await self._run_in_thread(self._send_now)
            return
        loop = asyncio.get_running_loop()
        t0 = self._clock()
        k = 0
        failures = 0
        while True:
            deadline = t0 + k * self.t_s_s
            await self._sleep_until(loop, deadline)
            now = self._clock()
            sample, mode = self._due(deadline)
            try:
                res = self._send(sample.p_W, sample.v_W, sample.a_W, sample.yaw_rad)
                if inspect.isawaitable(res):
                    await res
                failures = 0
            except VehicleError as err:
                failures = self._failed(failures, err)
            self._account(k, deadline, now, mode, sample)
            k = self._next_tick(t0, k)

    @property
    def in_thread(self) -> bool:
        """True if the ticks run in a thread of their own."""
        return self._send_now is not None

    async def _run_in_thread(self, send: Callable[..., None]) -> None:
        """Tick in a thread; return (or raise) when it ends; stop it when cancelled.

        The thread has ended before this returns, however it returns: once the
        streamer task is done, no setpoint of it can follow.
        """
        loop = asyncio.get_running_loop()
        done: asyncio.Future[None] = loop.create_future()
        stop = threading.Event()

        def settle(err: BaseException | None) -> None:
            if done.done():
                return
            if err is None:
                done.set_result(None)
            else:
                done.set_exception(err)

        def main() -> None:
            err: BaseException | None = None
            try:
                self._tick_thread(send, stop)
            except BaseException as e:  # handed to the awaiting task, raised there
                err = e
            try:
                loop.call_soon_threadsafe(settle, err)
            except RuntimeError:
                pass  # the loop has closed: nobody is waiting

        thread = threading.Thread(target=main, name="depthpilot-streamer", daemon=True)
        thread.start()
        try:
            await asyncio.shield(done)
        finally:
            stop.set()
            # why a blocking join: the thread wakes from stop at once and at worst
            # finishes the one send under way (well under a millisecond)
            thread.join()

    def _tick_thread(self, send: Callable[..., None], stop: threading.Event) -> None:
        if self.realtime_priority is not None:
            self.realtime_error = make_realtime(self.realtime_priority)
            if self.realtime_error is not None:
                log.warning("setpoint streamer without real-time priority: %s", self.realtime_error)
        t0 = self._clock()
        k = 0
        failures = 0
        while True:
            deadline = t0 + k * self.t_s_s
            delay = deadline - self._clock()
            if delay > 0 and stop.wait(delay):
                return
            if stop.is_set():
                return
            now = self._clock()
            sample, mode = self._due(deadline)
            try:
                send(sample.p_W, sample.v_W, sample.a_W, sample.yaw_rad)
                failures = 0
            except VehicleError as err:
                failures = self._failed(failures, err)
            self._account(k, deadline, now, mode, sample)
            k = self._next_tick(t0, k)

    def _due(self, deadline: float) -> tuple[TrajectorySample, StreamMode]:
        """The setpoint to send at ``deadline``, clipped into the fence, and its mode."""
        sample, mode = self._choose(deadline)
        if self.fence is not None:
            sample, clipped = self.fence.clip(sample)
            self.stats.fence_clips += clipped
        return sample, mode

    def _failed(self, failures: int, err: VehicleError) -> int:
        """Count one failed send; raise VehicleError after too many in a row."""
        failures += 1
        self.stats.send_errors += 1
        if failures >= self._max_failures:
            raise VehicleError(f"setpoint stream failed {failures} times in a row: {err}") from None
        return failures

    def _next_tick(self, t0: float, k: int) -> int:
        """The next deadline's index on the fixed grid; deadlines already past are skipped, never burst."""
        k += 1
        behind = self._clock() - (t0 + k * self.t_s_s)
        if behind > 0:
            skip = int(behind // self.t_s_s) + 1
            self.stats.missed_ticks += skip
            k += skip
        return k

    def _choose(self, t_s: float) -> tuple[TrajectorySample, StreamMode]:
        """The setpoint for the tick at ``t_s`` and its mode; updates braking state."""
        planned = self.queue.pop_due(t_s, 0.5 * self.t_s_s)
        if planned is not None:
            self.mode = StreamMode.PLAN
            self._brake_from = None
            return planned, StreamMode.PLAN
        if self._brake_from is None:
            # the plan just ran dry: brake from the last sent setpoint, continuously
            assert self.last_sent is not None
            self._brake_from = self.last_sent
            self.stats.brakes += 1
            log.warning("setpoint queue ran dry at t=%.3f s: braking to a hold", t_s)
        s = brake_sample(self._brake_from, t_s, self.a_max_m_s2)
        mode = StreamMode.BRAKE if np.any(s.v_W != 0.0) else StreamMode.HOLD
        self.mode = mode
        return s, mode

    def _account(
        self, k: int, deadline: float, now: float, mode: StreamMode, s: TrajectorySample
    ) -> None:
        st = self.stats
        st.ticks += 1
        if mode is StreamMode.PLAN:
            st.plan_ticks += 1
        elif mode is StreamMode.BRAKE:
            st.brake_ticks += 1
        else:
            st.hold_ticks += 1
        if len(st.sent_s) >= self._history:
            del st.sent_s[: self._history // 2]
        st.sent_s.append(now)
        self.last_sent = TrajectorySample(deadline, s.p_W, s.v_W, s.a_W, s.yaw_rad)
        if self._keep_records:
            if len(self.records) >= self._history:
                del self.records[: self._history // 2]
            self.records.append(TickRecord(k, deadline, now, mode, s))

    async def _sleep_until(self, loop: asyncio.AbstractEventLoop, deadline: float) -> None:
        delay = deadline - self._clock() - self._spin_s
        if delay > 0:
            await asyncio.sleep(delay)
        if self._spin_s > 0:
            # why by hand: no asyncio timer is finer than the selector's 1 ms
            while self._clock() < deadline:
                pass

    def jitter(self) -> dict[str, float]:
        """Send-side jitter statistics (see :func:`jitter_summary`)."""
        return jitter_summary(self.stats.sent_s, self.t_s_s)
