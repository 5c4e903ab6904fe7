"""The setpoint streamer on a real event loop, with a recording sink.

The behaviour tests run twice: the streamer as a task of the event loop, and in a
thread of its own (``in_thread``, what the MAVSDK vehicle gets). Bounds are
generous: the machine is shared and loaded.
"""

from __future__ import annotations

import asyncio
import os
import threading
import time

import numpy as np
import pytest

from app.errors import SetpointError, VehicleError
from app.planning.trajectory import Trajectory, TrajectorySample
from app.runtime.streamer import (
    hold_sample,
    SetpointStreamer,
    StreamMode,
    TrajectoryQueue,
    brake_sample,
    jitter_summary,
)

T_S = 0.02
A_MAX = 2.0


class RecordingSink:
    """Records (time, p, v, a, yaw) of every setpoint."""

    def __init__(self, fail_times: int = 0, block_once_s: float = 0.0) -> None:
        self.sent: list[tuple[float, np.ndarray, np.ndarray, np.ndarray, float]] = []
        self.fail_times = fail_times
        self.block_once_s = block_once_s
        self.threads: set[int] = set()

    async def send_setpoint(self, p_W, v_W, a_W, yaw_rad) -> None:
        self.send_setpoint_now(p_W, v_W, a_W, yaw_rad)

    def send_setpoint_now(self, p_W, v_W, a_W, yaw_rad) -> None:
        self.threads.add(threading.get_native_id())
        if self.fail_times > 0:
            self.fail_times -= 1
            raise VehicleError("link down")
        if self.block_once_s and len(self.sent) == 5:
            time.sleep(self.block_once_s)  # the loop is blocked (a slow planner step)
            self.block_once_s = 0.0
        self.sent.append((time.monotonic(), p_W.copy(), v_W.copy(), a_W.copy(), yaw_rad))


def line(t0_s: float, n: int, v_x: float, x0: float = 0.0) -> Trajectory:
    """n samples every T_S from t0_s, moving along x at v_x m/s."""
    t = t0_s + T_S * np.arange(n)
    p = np.zeros((n, 3))
    p[:, 0] = x0 + v_x * (t - t0_s)
    p[:, 2] = 1.5
    v = np.zeros((n, 3))
    v[:, 0] = v_x
    return Trajectory(t, p, v, np.zeros((n, 3)), np.zeros(n))


async def run_for(streamer: SetpointStreamer, initial: TrajectorySample, duration_s: float) -> None:
    task = asyncio.create_task(streamer.run(initial))
    await asyncio.sleep(duration_s)
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task


@pytest.fixture(params=[False, True], ids=["loop", "thread"])
def in_thread(request) -> bool:
    return request.param


def make(in_thread: bool, sink, queue: TrajectoryQueue, **kw) -> SetpointStreamer:
    return SetpointStreamer(sink, queue, T_S, A_MAX, in_thread=in_thread, **kw)


def hold0() -> TrajectorySample:
    return hold_sample(time.monotonic(), [0.0, 0.0, 1.5], 0.0)


async def test_ticks_follow_a_drift_free_deadline_grid(in_thread):
    sink = RecordingSink()
    streamer = make(in_thread, sink, TrajectoryQueue(), keep_records=True)
    await run_for(streamer, hold0(), 1.0)
    recs = streamer.records
    assert 40 <= len(recs) <= 52
    # every deadline lies on t0 + k T_s (no accumulated drift) ...
    t0 = recs[0].deadline_s
    for r in recs:
        assert r.deadline_s == pytest.approx(t0 + r.k * T_S, abs=1e-9)
    # ... and each send happens shortly after its deadline, never before
    lateness = np.array([r.sent_s - r.deadline_s for r in recs])
    assert (lateness >= -1e-4).all()
    assert np.median(lateness) < 0.005
    stats = streamer.jitter()
    assert stats["mean_period_ms"] == pytest.approx(T_S * 1e3, rel=0.1)


async def test_queued_samples_are_sent_at_their_due_time(in_thread):
    sink = RecordingSink()
    queue = TrajectoryQueue()
    streamer = make(in_thread, sink, queue, keep_records=True)
    queue.push(line(time.monotonic() + 0.1, 40, v_x=1.0))
    await run_for(streamer, hold0(), 1.0)
    plan = [r for r in streamer.records if r.mode is StreamMode.PLAN]
    assert len(plan) >= 30
    for r in plan:
        assert abs(r.sample.t_s - r.deadline_s) <= T_S / 2 + 1e-9
    # positions advance monotonically along the plan, one sample per tick
    xs = np.array([r.sample.p_W[0] for r in plan])
    assert (np.diff(xs) > 0).all()
    # what the sink got is what the streamer chose
    assert len(sink.sent) == len(streamer.records)


async def test_dry_queue_brakes_at_a_max_then_holds_at_the_stopping_point(in_thread):
    sink = RecordingSink()
    queue = TrajectoryQueue()
    streamer = make(in_thread, sink, queue, keep_records=True)
    v_x = 1.0
    queue.push(line(time.monotonic() + 0.05, 15, v_x=v_x))
    await run_for(streamer, hold0(), 1.2)
    recs = streamer.records
    modes = [r.mode for r in recs]
    assert StreamMode.PLAN in modes and StreamMode.BRAKE in modes
    last_plan = max(i for i, m in enumerate(modes) if m is StreamMode.PLAN)
    after = recs[last_plan + 1 :]
    # braking, then holding; never the plan again (no stale setpoint)
    assert all(r.mode in (StreamMode.BRAKE, StreamMode.HOLD) for r in after)
    brake = [r for r in after if r.mode is StreamMode.BRAKE]
    # 1 m/s at 2 m/s^2: 0.5 s of braking = ~25 ticks
    assert 15 <= len(brake) <= 27
    for r in brake:
        assert r.sample.a_W[0] == pytest.approx(-A_MAX)
    speeds = np.array([r.sample.v_W[0] for r in brake])
    assert (np.diff(speeds) < 0).all()
    hold = [r for r in after if r.mode is StreamMode.HOLD]
    assert hold, "the streamer must come to a hold"
    p_last = recs[last_plan].sample.p_W
    stop_x = p_last[0] + v_x**2 / (2 * A_MAX)
    # the brake starts from the last sent setpoint, one tick later than its sample
    assert hold[-1].sample.p_W[0] == pytest.approx(stop_x, abs=1e-6)
    assert np.all(hold[-1].sample.v_W == 0) and np.all(hold[-1].sample.a_W == 0)
    assert streamer.stats.brakes == 1


async def test_patch_entirely_in_the_past_is_dropped_and_never_flown(in_thread):
    sink = RecordingSink()
    queue = TrajectoryQueue()
    streamer = make(in_thread, sink, queue, keep_records=True)
    old = line(time.monotonic() - 1.0, 20, v_x=1.0, x0=5.0)
    queue.push(old)
    await run_for(streamer, hold0(), 0.3)
    assert all(r.mode is StreamMode.HOLD for r in streamer.records)
    assert all(p[0] == 0.0 for _, p, *_ in sink.sent)
    assert queue.dropped == 20 and len(queue) == 0


async def test_streaming_resumes_when_a_new_patch_arrives_after_a_brake(in_thread):
    sink = RecordingSink()
    queue = TrajectoryQueue()
    streamer = make(in_thread, sink, queue, keep_records=True)
    task = asyncio.create_task(streamer.run(hold0()))
    queue.push(line(time.monotonic() + 0.02, 5, v_x=0.5))
    await asyncio.sleep(0.3)
    assert streamer.mode in (StreamMode.BRAKE, StreamMode.HOLD)
    queue.push(line(time.monotonic() + 0.02, 10, v_x=0.2, x0=0.5))
    await asyncio.sleep(0.15)
    assert streamer.mode is StreamMode.PLAN
    task.cancel()
    with pytest.raises(asyncio.CancelledError):
        await task


async def test_a_stall_skips_missed_deadlines_instead_of_bursting(in_thread):
    sink = RecordingSink(block_once_s=0.12)
    streamer = make(in_thread, sink, TrajectoryQueue(), keep_records=True)
    await run_for(streamer, hold0(), 0.6)
    assert streamer.stats.missed_ticks >= 4
    times = np.array([t for t, *_ in sink.sent])
    periods = np.diff(times)
    # no catch-up burst: after the stall, sends are still about T_s apart
    assert periods.max() >= 0.1
    assert np.sort(periods)[1] > T_S / 2 or np.sum(periods < T_S / 2) <= 1
    # the grid survives the stall
    t0 = streamer.records[0].deadline_s
    for r in streamer.records:
        assert r.deadline_s == pytest.approx(t0 + r.k * T_S, abs=1e-9)


async def test_persistent_send_failures_raise_vehicle_error(in_thread):
    sink = RecordingSink(fail_times=100)
    streamer = make(in_thread, sink, TrajectoryQueue(), max_send_failures=5)
    with pytest.raises(VehicleError, match="5 times in a row"):
        await asyncio.wait_for(streamer.run(hold0()), timeout=2.0)


async def test_a_few_send_failures_are_counted_and_streaming_continues(in_thread):
    sink = RecordingSink(fail_times=2)
    streamer = make(in_thread, sink, TrajectoryQueue(), max_send_failures=5)
    await run_for(streamer, hold0(), 0.3)
    assert streamer.stats.send_errors == 2
    assert len(sink.sent) >= 8


async def test_plain_async_callable_works_as_sink():
    got = []

    async def send(p_W, v_W, a_W, yaw_rad):
        got.append(p_W)

    streamer = SetpointStreamer(send, TrajectoryQueue(), T_S, A_MAX)
    await run_for(streamer, hold0(), 0.2)
    assert len(got) >= 5


async def test_thread_streamer_sends_from_its_own_thread_and_never_after_it_is_stopped():
    sink = RecordingSink()
    streamer = make(True, sink, TrajectoryQueue())
    assert streamer.in_thread
    await run_for(streamer, hold0(), 0.3)
    n = len(sink.sent)
    assert n >= 8
    assert sink.threads and threading.get_native_id() not in sink.threads
    assert not any(t.name == "depthpilot-streamer" for t in threading.enumerate())
    await asyncio.sleep(0.1)
    assert len(sink.sent) == n  # run() returned: the thread had ended


async def test_thread_streamer_keeps_deadlines_within_a_millisecond_at_the_median():
    sink = RecordingSink()
    streamer = make(True, sink, TrajectoryQueue(), keep_records=True)
    await run_for(streamer, hold0(), 1.0)
    lateness = np.array([r.sent_s - r.deadline_s for r in streamer.records])
    assert (lateness >= -1e-4).all()
    # the loop's selector wakes on whole milliseconds; a thread sleeps to the kernel timer
    assert np.median(lateness) < 0.001


async def test_thread_streamer_asks_for_realtime_and_says_when_refused():
    seen: list[int] = []

    class PolicySink(RecordingSink):
        def send_setpoint_now(self, p_W, v_W, a_W, yaw_rad) -> None:
            seen.append(os.sched_getscheduler(0))
            super().send_setpoint_now(p_W, v_W, a_W, yaw_rad)

    streamer = make(True, PolicySink(), TrajectoryQueue(), realtime_priority=5)
    await run_for(streamer, hold0(), 0.2)
    assert seen
    if streamer.realtime_error is None:
        assert set(seen) == {os.SCHED_FIFO}
    else:  # no permission here: said, and streamed time-shared all the same
        assert "not permitted" in streamer.realtime_error or "SCHED_FIFO" in streamer.realtime_error
        assert os.SCHED_FIFO not in seen


async def test_a_failure_in_the_streamer_thread_reaches_the_awaiting_task():
    class Broken(RecordingSink):
        def send_setpoint_now(self, p_W, v_W, a_W, yaw_rad) -> None:
            raise RuntimeError("sink bug")

    streamer = make(True, Broken(), TrajectoryQueue())
    with pytest.raises(RuntimeError, match="sink bug"):
        await asyncio.wait_for(streamer.run(hold0()), timeout=2.0)


def test_thread_streamer_refuses_what_it_cannot_honour():
    async def send(p_W, v_W, a_W, yaw_rad):
        pass

    with pytest.raises(SetpointError, match="send_setpoint_now"):
        SetpointStreamer(send, TrajectoryQueue(), T_S, A_MAX, in_thread=True)
    with pytest.raises(SetpointError, match="time.monotonic"):
        SetpointStreamer(RecordingSink(), TrajectoryQueue(), T_S, A_MAX, in_thread=True, clock=time.perf_counter)
    with pytest.raises(SetpointError, match="spin_s"):
        SetpointStreamer(RecordingSink(), TrajectoryQueue(), T_S, A_MAX, in_thread=True, spin_s=0.001)
    with pytest.raises(SetpointError, match="in_thread"):
        SetpointStreamer(RecordingSink(), TrajectoryQueue(), T_S, A_MAX, realtime_priority=10)
    with pytest.raises(SetpointError, match="1-99"):
        SetpointStreamer(RecordingSink(), TrajectoryQueue(), T_S, A_MAX, in_thread=True, realtime_priority=0)


def test_queue_shared_between_threads_pops_every_due_sample_once_in_order():
    queue = TrajectoryQueue()
    t0 = 1000.0
    popped: list[float] = []
    stop = threading.Event()

    def pop() -> None:
        k = 0
        give_up = time.monotonic() + 10.0
        while not (stop.is_set() and len(queue) == 0) and time.monotonic() < give_up:
            s = queue.pop_due(t0 + k * T_S, T_S / 2)
            if s is not None:
                popped.append(s.t_s)
            k = min(k + 1, 2100)  # past the last patch it keeps asking at the end

    # the planner side: 200 patches of 10 samples, each starting where the last ended
    patches = [line(t0 + 10 * T_S * i, 10, v_x=1.0) for i in range(200)]
    th = threading.Thread(target=pop)
    for p in patches[:5]:
        queue.push(p)
    th.start()
    for p in patches[5:]:
        queue.push(p)
    stop.set()
    th.join(timeout=10)
    assert not th.is_alive()
    assert (np.diff(popped) > 0).all()
    assert len(popped) + queue.dropped == 2000


# ---------------------------------------------------------------- pure parts


def test_brake_profile_is_continuous_and_stops_at_v2_over_2a():
    start = TrajectorySample(10.0, np.array([1.0, 2.0, 3.0]), np.array([0.6, -0.8, 0.0]), np.zeros(3), 0.3)
    s0 = brake_sample(start, 10.0, A_MAX)
    np.testing.assert_allclose(s0.p_W, start.p_W)
    np.testing.assert_allclose(s0.v_W, start.v_W)
    np.testing.assert_allclose(s0.a_W, -A_MAX * np.array([0.6, -0.8, 0.0]))
    mid = brake_sample(start, 10.25, A_MAX)
    np.testing.assert_allclose(mid.v_W, 0.5 * start.v_W)
    end = brake_sample(start, 20.0, A_MAX)
    np.testing.assert_allclose(end.p_W, start.p_W + np.array([0.6, -0.8, 0.0]) * 0.25)
    assert np.all(end.v_W == 0) and np.all(end.a_W == 0) and end.yaw_rad == 0.3


def test_queue_push_replaces_the_tail_from_the_new_patch_start():
    q = TrajectoryQueue()
    q.push(line(0.0, 10, v_x=1.0))  # t = 0 .. 0.18
    q.push(line(0.1, 3, v_x=0.0, x0=9.0))  # replaces t >= 0.1
    assert len(q) == 5 + 3
    assert q.end_sample().p_W[0] == 9.0
    s = q.pop_due(0.1, T_S / 2)
    assert s.t_s == pytest.approx(0.1) and s.p_W[0] == 9.0
    assert q.dropped == 5  # t = 0 .. 0.08 were never due


def test_queue_pop_due_returns_none_in_a_gap_and_keeps_later_samples():
    q = TrajectoryQueue()
    q.push(line(1.0, 3, v_x=1.0))
    assert q.pop_due(0.5, T_S / 2) is None
    assert len(q) == 3 and q.peek_t_s() == pytest.approx(1.0)


@pytest.mark.parametrize(
    "field, bad",
    [("p_W", np.nan), ("v_W", np.inf), ("t_s", np.nan)],
)
def test_queue_rejects_non_finite_patches(field, bad):
    tr = line(0.0, 4, v_x=1.0)
    arr = getattr(tr, field).copy()
    arr.flat[1] = bad
    kwargs = {n: getattr(tr, n) for n in ("t_s", "p_W", "v_W", "a_W", "yaw_rad")}
    kwargs[field] = arr
    with pytest.raises(SetpointError, match="non-finite"):
        TrajectoryQueue().push(Trajectory(**kwargs))


def test_queue_rejects_non_increasing_times():
    tr = line(0.0, 4, v_x=1.0)
    t = tr.t_s.copy()
    t[2] = t[1]
    with pytest.raises(SetpointError, match="strictly increasing"):
        TrajectoryQueue().push(Trajectory(t, tr.p_W, tr.v_W, tr.a_W, tr.yaw_rad))


@pytest.mark.parametrize("t_s_s, a_max", [(0.0, 2.0), (0.02, 0.0), (float("nan"), 2.0)])
def test_streamer_rejects_bad_period_or_deceleration(t_s_s, a_max):
    with pytest.raises(SetpointError):
        SetpointStreamer(RecordingSink(), TrajectoryQueue(), t_s_s, a_max)


def test_jitter_summary_of_a_perfect_grid_is_zero_and_sees_one_gap():
    t = np.arange(100) * 0.02
    s = jitter_summary(t, 0.02)
    assert s["period_jitter_p99_ms"] == pytest.approx(0.0, abs=1e-9)
    t2 = np.delete(t, 50)
    s2 = jitter_summary(t2, 0.02)
    assert s2["max_gap_ms"] == pytest.approx(40.0)
    assert s2["period_jitter_max_ms"] == pytest.approx(20.0)
