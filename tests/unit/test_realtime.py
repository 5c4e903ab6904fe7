"""Real-time scheduling of the setpoint path (app/runtime/realtime.py)."""

from __future__ import annotations

import os
import threading

import pytest

from app.runtime.realtime import library_threads, make_realtime, native_thread_ids, python_thread_ids

linux = pytest.mark.skipif(not os.path.isdir("/proc/self/task"), reason="needs Linux /proc")


@linux
def test_thread_ids_include_this_thread() -> None:
    me = threading.get_native_id()
    assert me in native_thread_ids()
    assert me in python_thread_ids()


@linux
def test_threads_python_starts_are_never_taken_for_a_library_s() -> None:
    before = native_thread_ids()
    go = threading.Event()
    t = threading.Thread(target=go.wait)
    t.start()
    try:
        assert t.native_id in native_thread_ids() - before
        assert t.native_id not in library_threads(before)
    finally:
        go.set()
        t.join()


@pytest.mark.parametrize("priority", [0, 100, -1])
def test_a_priority_outside_1_to_99_is_refused(priority: int) -> None:
    with pytest.raises(ValueError, match="1-99"):
        make_realtime(priority)


@linux
def test_raising_a_thread_either_works_or_says_why() -> None:
    got: dict[str, object] = {}

    def body() -> None:
        got["why"] = make_realtime(3)
        got["policy"] = os.sched_getscheduler(0)

    t = threading.Thread(target=body)
    t.start()
    t.join()
    if got["why"] is None:
        assert got["policy"] == os.SCHED_FIFO
    else:
        assert isinstance(got["why"], str) and got["why"]
        assert got["policy"] != os.SCHED_FIFO
    assert os.sched_getscheduler(0) != os.SCHED_FIFO  # the calling thread alone changed


@linux
def test_a_thread_id_that_cannot_exist_is_reported() -> None:
    # above pid_max no thread can have the id (an ended thread's id may be reused)
    with open("/proc/sys/kernel/pid_max") as f:
        tid = int(f.read()) + 1
    why = make_realtime(3, tid)
    assert why is not None and why
