"""The mission step in a child process (app/runtime/worker.py)."""

from __future__ import annotations

import gc
import os
import time
from dataclasses import dataclass
from functools import partial

import numpy as np
import pytest

from app.config import CameraConfig
from app.errors import PlanningError
from app.missions.base import Event, Observation
from app.perception.camera import CameraModel, DepthFrame
from app.runtime.worker import ProcessStepper, StepperError, ThreadStepper
from app.state import VehicleState


class Phase:
    def __init__(self, value: str) -> None:
        self.value = value


@dataclass(frozen=True)
class CountState:
    steps: int = 0
    frames_seen: tuple[int, ...] = ()
    depth_sum: float = 0.0
    phase: Phase = Phase("counting")


class CountingMission:
    """Counts its steps and reports the frames it was given (a picklable test mission)."""

    def initial_state(self) -> CountState:
        return CountState()

    def step(self, state: CountState, obs: Observation) -> tuple[CountState, tuple[Event, ...]]:
        if obs.vehicle.p_W[0] < 0:
            raise PlanningError("the vehicle is behind the start")
        if obs.vehicle.p_W[0] > 1e6:
            os._exit(3)  # the process dies, as a crash would
        if obs.vehicle.p_W[0] == 5.0:
            time.sleep(3.0)  # a hung planner
        seq = -1 if obs.frame is None else obs.frame.seq
        depth = 0.0 if obs.frame is None else float(np.nansum(obs.frame.depth_m))
        state = CountState(state.steps + 1, state.frames_seen + (seq,), depth, Phase("counting"))
        data = {"steps": state.steps, "seq": seq, "depth_sum": depth, "pid": os.getpid(), "frozen": gc.get_freeze_count()}
        return state, (Event("count", data),)

    def describe(self, state: CountState, obs: Observation) -> str:
        return f"{state.steps} steps"


def _counting() -> CountingMission:
    return CountingMission()


def _broken() -> CountingMission:
    raise PlanningError("no planner for this camera")


def _frame(seq: int, value: float) -> DepthFrame:
    cam = CameraModel.from_config(CameraConfig())
    depth = np.full((cam.height_px, cam.width_px), value, dtype=np.float32)
    return DepthFrame(depth, 0.0, np.eye(3), np.zeros(3), cam, seq=seq)


def _obs(x: float = 0.0, frame: DepthFrame | None = None) -> Observation:
    return Observation(0.0, VehicleState(p_W=np.array([x, 0.0, 1.0])), frame)


async def test_the_child_keeps_the_state_and_sees_each_frame_once_sent() -> None:
    stepper = ProcessStepper(_counting)
    await stepper.start()
    try:
        a, b = _frame(1, 2.0), _frame(2, 3.0)
        replies = [await stepper.step(_obs(frame=f)) for f in (a, a, b, None, b)]
    finally:
        await stepper.close()
    data = [r.commands[0].data for r in replies]
    assert [d["steps"] for d in data] == [1, 2, 3, 4, 5]
    assert [d["seq"] for d in data] == [1, 1, 2, -1, 2]
    n = a.depth_m.size
    # a repeated frame is not sent again, and the child still plans with it
    assert [d["depth_sum"] for d in data] == [2.0 * n, 2.0 * n, 3.0 * n, 0.0, 3.0 * n]
    assert {d["pid"] for d in data} == {stepper.pid} and stepper.pid != os.getpid()
    assert replies[-1].phase == "counting" and replies[-1].describe == "5 steps"
    assert all(r.compute_ms >= 0.0 for r in replies)
    # the child froze its startup heap (numpy and the rest) before its first step
    assert data[0]["frozen"] > 10_000


async def test_a_mission_error_in_the_child_is_raised_as_itself() -> None:
    stepper = ProcessStepper(_counting)
    await stepper.start()
    try:
        with pytest.raises(PlanningError, match="behind the start"):
            await stepper.step(_obs(x=-1.0))
        # the child is still there and keeps its state
        reply = await stepper.step(_obs())
        assert reply.commands[0].data["steps"] == 1
    finally:
        await stepper.close()


async def test_a_child_that_dies_is_a_clear_error() -> None:
    stepper = ProcessStepper(_counting)
    await stepper.start()
    try:
        with pytest.raises(StepperError, match=r"ended unexpectedly \(exit code 3\)"):
            await stepper.step(_obs(x=2e6))
    finally:
        await stepper.close()


async def test_a_step_that_hangs_ends_the_child_and_later_steps_are_refused() -> None:
    stepper = ProcessStepper(_counting, step_timeout_s=1.0)
    await stepper.start()
    try:
        with pytest.raises(StepperError, match="did not answer a step within 1 s"):
            await stepper.step(_obs(x=5.0))
        # its late answer must never be taken for the next step's
        with pytest.raises(StepperError, match="not running"):
            await stepper.step(_obs())
    finally:
        await stepper.close()


async def test_a_mission_that_cannot_be_built_fails_at_start() -> None:
    stepper = ProcessStepper(_broken)
    with pytest.raises(PlanningError, match="no planner"):
        await stepper.start()
    with pytest.raises(StepperError, match="not running"):
        await stepper.step(_obs())


async def test_the_thread_stepper_answers_the_same() -> None:
    thread = ThreadStepper(CountingMission())
    proc = ProcessStepper(partial(_counting))
    await proc.start()
    try:
        f = _frame(7, 1.5)
        for _ in range(3):
            a, b = await thread.step(_obs(frame=f)), await proc.step(_obs(frame=f))
            da, db = dict(a.commands[0].data), dict(b.commands[0].data)
            for d in (da, db):
                d.pop("pid"), d.pop("frozen")  # the process's own, not the mission's
            assert da == db and a.phase == b.phase and a.describe == b.describe
    finally:
        await proc.close()


def test_a_negative_nice_is_refused() -> None:
    with pytest.raises(StepperError, match="nice"):
        ProcessStepper(_counting, nice=-1)
