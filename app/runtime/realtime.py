"""Real-time scheduling for the threads that put setpoints on the wire.

On a companion computer whose cores are busy (planning, the camera driver, a
simulator on a development machine) a thread woken at its deadline waits for a core
under the default time-sharing policy: measured on 2 cores, 4-7 ms at the 99th
percentile. Under ``SCHED_FIFO`` it runs at once. Two kinds of thread carry a
setpoint to the autopilot: the streamer's own thread, and the MAVSDK library's
native threads (libmavsdk hands the datagram to one of them, which sends it a tenth
of a millisecond after the call returns). Both are raised; nothing else is.

Raising a thread needs ``CAP_SYS_NICE`` (root, or an ``rtprio`` limit in
``/etc/security/limits.conf``); without it every function here reports why and
changes nothing, and the caller says so to the user. Linux only; elsewhere the
functions report that the platform has no such policy.
"""

from __future__ import annotations

import os
import threading

__all__ = ["DEFAULT_PRIORITY", "native_thread_ids", "python_thread_ids", "library_threads", "make_realtime"]

# low among real-time priorities: above every time-shared thread, below the
# kernel's interrupt threads (50) and any real-time driver the vehicle runs
DEFAULT_PRIORITY = 10

_TASKS = "/proc/self/task"


def native_thread_ids() -> set[int]:
    """Kernel thread ids of this process (empty where ``/proc`` has none)."""
    try:
        return {int(t) for t in os.listdir(_TASKS)}
    except OSError:
        return set()


def python_thread_ids() -> set[int]:
    """Kernel thread ids of the threads the interpreter started."""
    return {t.native_id for t in threading.enumerate() if t.native_id is not None}


def _name(tid: int) -> str | None:
    """The thread's name (``comm``), None when it is gone or unreadable."""
    try:
        with open(f"{_TASKS}/{tid}/comm") as f:
            return f.read().strip()
    except OSError:
        return None


def library_threads(before: set[int]) -> set[int]:
    """Native threads started since ``before`` by a library, not by Python.

    Threads the interpreter started, and threads that named themselves (ZMQ's I/O
    threads, ``ZMQbg/IO/0``), are left out: what stays are the unnamed threads (the
    process's own name) of a C++ library such as libmavsdk, started between the two
    snapshots.
    """
    main = _name(os.getpid())
    return {t for t in native_thread_ids() - before - python_thread_ids() if main is not None and _name(t) == main}


def make_realtime(priority: int, tid: int = 0) -> str | None:
    """Put one thread under ``SCHED_FIFO`` at ``priority`` (1-99).

    Parameters
    ----------
    priority : int
        Real-time priority, 1 (lowest) to 99.
    tid : int, optional
        Kernel thread id; 0 is the calling thread.

    Returns
    -------
    str or None
        None when done, else why not (no permission, no such policy), worded for
        the user.

    Raises
    ------
    ValueError
        ``priority`` outside 1-99.
    """
    if not 1 <= int(priority) <= 99:
        raise ValueError(f"real-time priority must be in 1-99, got {priority}")
    policy = getattr(os, "SCHED_FIFO", None)
    if policy is None or not hasattr(os, "sched_setscheduler"):
        return "this platform has no SCHED_FIFO"
    try:
        os.sched_setscheduler(int(tid), policy, os.sched_param(int(priority)))
    except PermissionError:
        return "not permitted (needs root or CAP_SYS_NICE, or an rtprio limit)"
    except ProcessLookupError:
        return f"no thread {tid} (it has ended)"
    except OSError as err:
        return f"refused by the kernel: {err.strerror}"
    return None
