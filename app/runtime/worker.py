"""The mission step in a process of its own, so planning never delays the streamer.

Why a process and not a thread: the planner's numpy and scipy calls hold the
interpreter lock for as long as they run (each a short call since the heavy loops
are compiled, and those release it), whatever
``sys.setswitchinterval`` says, because the lock is released only between bytecodes.
In a worker thread every such call delays the setpoint streamer's next deadline by
as much. In a child process it cannot. The child also runs at a lower scheduling
priority (``nice``), so on a busy companion computer the streamer wins the CPU and
the planner takes what is left.

The child holds the mission object and its state; the supervisor sends each
:class:`~app.missions.base.Observation` and receives the commands. The depth image
(0.9 MB at 640x360) crosses the pipe only when it is a new frame; a repeated frame
is sent as a reference to the last one.

Both steppers have the same interface: :class:`ThreadStepper` runs the step in a
worker thread of this process (the supervisor's default, what ``depthpilot run``
picks on fewer than 4 cores, and the only choice for a mission that cannot be
pickled).
"""

from __future__ import annotations

import asyncio
import logging
import multiprocessing
import os
import pickle
import signal
import threading
import time
import traceback
from dataclasses import dataclass, replace
from multiprocessing.connection import Connection
from typing import Any, Callable, Protocol

from app.errors import DepthpilotError
from app.missions.base import Observation
from app.runtime.collector import freeze_heap

__all__ = ["StepReply", "Stepper", "ThreadStepper", "ProcessStepper", "StepperError"]

log = logging.getLogger(__name__)

# the observation's frame is the one sent with the previous step
_SAME_FRAME = "same-frame"


class StepperError(DepthpilotError):
    """The mission's process could not be started, died, or did not answer."""


@dataclass(frozen=True)
class StepReply:
    """What one mission step gave back.

    Attributes
    ----------
    commands : tuple
        The mission's commands, in order (app/missions/base.py).
    phase : str or None
        The mission's phase after the step (``state.phase.value``), for progress lines.
    describe : str
        The mission's progress text after the step (its ``describe``), or "".
    compute_ms : float
        Time the step itself took, milliseconds (without the pipe).
    """

    commands: tuple[Any, ...]
    phase: str | None
    describe: str
    compute_ms: float


class Stepper(Protocol):
    """Runs a mission's pure step somewhere and keeps its state there."""

    async def start(self) -> None: ...
    async def step(self, obs: Observation) -> StepReply: ...
    async def close(self) -> None: ...


def _summarise(mission: Any, state: Any, obs: Observation) -> tuple[str | None, str]:
    phase = getattr(getattr(state, "phase", None), "value", None)
    describe = getattr(mission, "describe", None)
    text = describe(state, obs) if callable(describe) else ""
    return (None if phase is None else str(phase)), text


class _Core:
    """The mission and its state: one step at a time (shared by both steppers)."""

    def __init__(self, mission: Any) -> None:
        self.mission = mission
        self.state = mission.initial_state()

    def step(self, obs: Observation) -> StepReply:
        t0 = time.perf_counter()
        self.state, commands = self.mission.step(self.state, obs)
        compute_ms = (time.perf_counter() - t0) * 1e3
        phase, text = _summarise(self.mission, self.state, obs)
        return StepReply(tuple(commands), phase, text, compute_ms)


class ThreadStepper:
    """The step in a worker thread of this process (``asyncio.to_thread``).

    Parameters
    ----------
    mission : Mission
        The state machine; it need not be picklable.
    """

    def __init__(self, mission: Any) -> None:
        self._core = _Core(mission)

    async def start(self) -> None:
        return None

    async def step(self, obs: Observation) -> StepReply:
        return await asyncio.to_thread(self._core.step, obs)

    async def close(self) -> None:
        return None


def _child_main(conn: Connection, factory: Callable[[], Any], nice: int) -> None:
    """The child: build the mission, then answer step requests until the pipe closes."""
    # Ctrl-C reaches the whole process group: the parent makes the safe stop and
    # then closes the pipe, which ends the child; an interrupt here would only race it
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    if nice > 0:
        try:
            os.nice(nice)
        except OSError:  # not allowed here: run at the parent's priority
            pass
    try:
        core = _Core(factory())
    except Exception as exc:  # the parent reports it; nothing flies yet
        conn.send(("error", _portable(exc)))
        return
    freeze_heap()  # the step's own process: no full pass over the startup heap mid-flight
    conn.send(("ready", os.getpid()))
    frame = None
    while True:
        try:
            msg = conn.recv()
        except (EOFError, OSError):
            return
        if msg is None:
            return
        obs: Observation = msg
        if isinstance(obs.frame, str) and obs.frame == _SAME_FRAME:
            obs = replace(obs, frame=frame)
        else:
            frame = obs.frame
        try:
            reply: Any = ("ok", core.step(obs))
        except Exception as exc:
            reply = ("error", _portable(exc))
        try:
            data = pickle.dumps(reply, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception as exc:  # a command that cannot cross: say so, do not die
            data = pickle.dumps(("error", StepperError(f"the mission's reply cannot be sent: {type(exc).__name__}: {exc}")))
        try:
            conn.send_bytes(data)
        except (EOFError, OSError):
            return


def _portable(exc: BaseException) -> BaseException:
    """``exc`` if it survives pickling, else a StepperError with its text and traceback."""
    try:
        pickle.loads(pickle.dumps(exc))
        return exc
    except Exception:
        tb = "".join(traceback.format_exception(type(exc), exc, exc.__traceback__))
        return StepperError(f"{type(exc).__name__}: {exc}\n{tb}")


class ProcessStepper:
    """The step in a child process (spawned, lower priority) that keeps the state.

    Parameters
    ----------
    factory : callable
        Picklable, no arguments, returns the mission (e.g.
        ``functools.partial(make_mission, cfg)``); called in the child.
    nice : int
        Niceness added to the child (0: the parent's priority).
    start_timeout_s : float
        How long the child may take to import and build the mission.
    step_timeout_s : float
        How long one step may take before the child counts as hung.
    """

    def __init__(
        self,
        factory: Callable[[], Any],
        *,
        nice: int = 5,
        start_timeout_s: float = 60.0,
        step_timeout_s: float = 10.0,
    ) -> None:
        if nice < 0:
            raise StepperError(f"nice must be >= 0 (a lower priority), got {nice}")
        self._factory = factory
        self._nice = int(nice)
        self._start_timeout_s = float(start_timeout_s)
        self._step_timeout_s = float(step_timeout_s)
        self._proc: Any = None
        self._conn: Connection | None = None
        # one request and its reply at a time: a step whose awaiting coroutine was
        # cancelled still reads its own reply before the next request is sent
        self._lock = threading.Lock()
        self._last_frame: Any = None
        self.pid: int | None = None

    async def start(self) -> None:
        """Spawn the child and wait until it has built the mission."""
        if self._proc is not None:
            return
        self._last_frame = None  # a new child has no frame yet
        ctx = multiprocessing.get_context("spawn")
        parent, child = ctx.Pipe(duplex=True)
        proc = ctx.Process(
            target=_child_main, args=(child, self._factory, self._nice), name="depthpilot-mission", daemon=True
        )
        # the child inherits an ignored SIGINT through exec, so a Ctrl-C during its
        # imports does not print a traceback either (see _child_main)
        main = threading.current_thread() is threading.main_thread()
        old = signal.signal(signal.SIGINT, signal.SIG_IGN) if main else None
        try:
            proc.start()
        finally:
            if main:
                signal.signal(signal.SIGINT, old)
        child.close()
        self._proc, self._conn = proc, parent
        try:
            kind, payload = await asyncio.to_thread(self._receive, parent, self._start_timeout_s, "start")
        except BaseException:
            await self.close()
            raise
        if kind == "error":
            await self.close()
            if isinstance(payload, DepthpilotError):
                raise payload
            raise StepperError(f"the mission process failed to start: {type(payload).__name__}: {payload}")
        self.pid = int(payload)
        log.info("mission process %d started (nice +%d)", self.pid, self._nice)

    async def step(self, obs: Observation) -> StepReply:
        """Send ``obs`` to the child; its reply, or the child's exception raised here."""
        if self._conn is None:
            raise StepperError("the mission process is not running")
        frame = obs.frame
        if frame is not None and frame is self._last_frame:
            wire = replace(obs, frame=_SAME_FRAME)  # type: ignore[arg-type]
        else:
            wire = obs
        # unknown until the reply is in: a step that fails or is cancelled halfway
        # leaves the next one to send its frame again
        self._last_frame = None
        kind, payload = await asyncio.to_thread(self._roundtrip, wire)
        self._last_frame = frame
        if kind == "error":
            raise payload
        return payload  # type: ignore[no-any-return]

    def _roundtrip(self, wire: Observation) -> tuple[str, Any]:
        with self._lock:
            conn = self._conn
            if conn is None:
                raise StepperError("the mission process is not running")
            try:
                conn.send(wire)
                return self._receive(conn, self._step_timeout_s, "step")
            except StepperError:
                # a late reply would answer the next request: this child is done
                self._kill()
                raise
            except (OSError, EOFError) as err:
                self._kill()
                raise StepperError(f"the mission process is gone ({err})") from None

    def _kill(self) -> None:
        proc, self._proc = self._proc, None
        conn, self._conn = self._conn, None
        if proc is not None:
            if proc.is_alive():
                proc.terminate()
            proc.join(1.0)  # reaped here, not left to the interpreter's exit
        if conn is not None:
            conn.close()

    def _receive(self, conn: Connection, timeout_s: float, what: str) -> tuple[str, Any]:
        try:
            if not conn.poll(timeout_s):
                raise StepperError(f"the mission process did not answer a {what} within {timeout_s:g} s")
            return conn.recv()  # type: ignore[no-any-return]
        except (EOFError, OSError):
            proc = self._proc
            if proc is not None:
                proc.join(0.5)  # so that its exit code is known
            code = None if proc is None else proc.exitcode
            raise StepperError(f"the mission process ended unexpectedly (exit code {code})") from None

    async def close(self) -> None:
        """End the child, then close the pipe.

        The child ends first (asked by a ``None`` request, terminated if it lingers),
        so a round trip still waiting in a thread sees the pipe's end, not a closed
        descriptor.
        """
        conn, proc = self._conn, self._proc
        self._conn, self._proc = None, None
        self._last_frame = None
        if proc is not None:
            if self._lock.locked():
                proc.terminate()  # mid-step: its answer is no longer wanted
            elif conn is not None:
                try:
                    conn.send(None)
                except (OSError, EOFError):
                    pass
            await asyncio.to_thread(proc.join, 3.0)
            if proc.is_alive():
                proc.terminate()
                await asyncio.to_thread(proc.join, 3.0)
        if conn is not None:
            got = await asyncio.to_thread(self._lock.acquire, True, 3.0)
            try:
                conn.close()
            except OSError:
                pass
            finally:
                if got:
                    self._lock.release()
