"""The failsafe policy (pure) and the loop watchdog thread."""

from __future__ import annotations

import math
import threading
import time

import pytest

from app.config import FailsafeConfig
from app.runtime.failsafe import FailsafeAction, FailsafeInputs, FailsafeMonitor, LoopWatchdog
from app.state import FlightMode

CFG = FailsafeConfig(depth_stale_s=0.25, depth_lost_land_s=3.0, telemetry_timeout_s=1.5, battery_land_fraction=0.2)


def inputs(**kw) -> FailsafeInputs:
    base = dict(
        t_s=10.0, streaming=True, airborne=True, running=True, depth_age_s=0.05,
        telemetry_age_s=0.02, flight_mode=FlightMode.OFFBOARD, battery_fraction=0.9, watchdog_tripped=False,
    )
    base.update(kw)
    return FailsafeInputs(**base)


def decide(**kw):
    m = FailsafeMonitor(CFG)
    return m.step(m.initial_state(), inputs(**kw))


def test_healthy_flight_decides_nothing():
    _, d = decide()
    assert d.action is FailsafeAction.NONE


@pytest.mark.parametrize(
    "kw, action, words",
    [
        ({"telemetry_age_s": 1.6}, FailsafeAction.LINK_LOST, "telemetry stale"),
        ({"flight_mode": FlightMode.POSCTL}, FailsafeAction.RELEASE, "posctl"),
        ({"flight_mode": FlightMode.RETURN}, FailsafeAction.RELEASE, "return"),
        ({"flight_mode": FlightMode.HOLD}, FailsafeAction.RELEASE, "hold"),
        ({"depth_age_s": 3.1}, FailsafeAction.LAND, "depth lost for 3.1 s"),
        ({"depth_age_s": math.inf}, FailsafeAction.LAND, "no depth frame"),
        ({"battery_fraction": 0.19}, FailsafeAction.LAND, "battery at 19 %"),
        ({"depth_age_s": 0.3}, FailsafeAction.DEPTH_HOLD, "depth older than 0.25 s"),
        ({"watchdog_tripped": True, "flight_mode": FlightMode.HOLD}, FailsafeAction.LAND, "stalled"),
    ],
)
def test_each_trigger_gives_its_action(kw, action, words):
    _, d = decide(**kw)
    assert d.action is action
    assert words in d.reason


def test_a_mode_change_we_did_not_command_is_released_even_if_depth_and_battery_are_bad():
    # the pilot has the vehicle: never land it from under them
    _, d = decide(flight_mode=FlightMode.POSCTL, depth_age_s=9.0, battery_fraction=0.05)
    assert d.action is FailsafeAction.RELEASE


def test_our_own_watchdog_hold_lands_rather_than_releases():
    _, d = decide(flight_mode=FlightMode.HOLD, watchdog_tripped=True, streaming=True)
    assert d.action is FailsafeAction.LAND


@pytest.mark.parametrize("kw", [{"streaming": False, "telemetry_age_s": 9.0}, {"streaming": False, "battery_fraction": 0.01}])
def test_nothing_is_decided_while_not_streaming(kw):
    _, d = decide(**kw)
    assert d.action is FailsafeAction.NONE


def test_depth_limits_apply_only_while_running_and_only_to_depth_missions():
    assert decide(running=False, depth_age_s=10.0)[1].action is FailsafeAction.NONE
    assert decide(depth_age_s=None)[1].action is FailsafeAction.NONE


def test_depth_hold_engages_once_then_resumes_on_fresh_depth():
    m = FailsafeMonitor(CFG)
    s = m.initial_state()
    s, d = m.step(s, inputs(depth_age_s=0.3))
    assert d.action is FailsafeAction.DEPTH_HOLD and s.depth_hold
    s, d = m.step(s, inputs(depth_age_s=1.0))
    assert d.action is FailsafeAction.NONE and s.depth_hold  # once, not every tick
    s, d = m.step(s, inputs(depth_age_s=0.03))
    assert d.action is FailsafeAction.DEPTH_RESUME and not s.depth_hold
    s, d = m.step(s, inputs(depth_age_s=0.3))
    assert d.action is FailsafeAction.DEPTH_HOLD and s.depth_holds == 2


def test_a_terminal_decision_is_made_once():
    m = FailsafeMonitor(CFG)
    s, d = m.step(m.initial_state(), inputs(battery_fraction=0.1))
    assert d.action is FailsafeAction.LAND and s.done
    s, d = m.step(s, inputs(battery_fraction=0.1, telemetry_age_s=5.0))
    assert d.action is FailsafeAction.NONE


def test_config_rejects_a_land_timeout_not_longer_than_the_stale_age():
    with pytest.raises(ValueError, match="depth_lost_land_s"):
        FailsafeConfig(depth_stale_s=1.0, depth_lost_land_s=0.5)


def test_watchdog_trips_once_from_its_own_thread_when_beats_stop():
    calls: list[str] = []
    wd = LoopWatchdog(0.1, lambda: calls.append(threading.current_thread().name), poll_s=0.01)
    wd.start()
    try:
        wd.arm()
        for _ in range(20):  # beating: no trip
            wd.beat()
            time.sleep(0.02)
        assert not calls
        t0 = time.monotonic()
        assert wd.tripped.wait(1.0)
        assert time.monotonic() - t0 < 0.1 + 0.1
        time.sleep(0.2)
        assert calls == ["loop watchdog"]
        assert wd.stall_seen_s > 0.1 and not wd.armed
    finally:
        wd.stop()


def test_disarmed_watchdog_never_trips():
    calls: list[int] = []
    wd = LoopWatchdog(0.05, lambda: calls.append(1), poll_s=0.01)
    wd.start()
    try:
        time.sleep(0.2)
        assert not calls and not wd.tripped.is_set()
    finally:
        wd.stop()


def test_a_failing_trip_is_recorded_not_raised_in_the_thread():
    def boom() -> None:
        raise RuntimeError("no link")

    wd = LoopWatchdog(0.05, boom, poll_s=0.01)
    wd.start()
    try:
        wd.arm()
        assert wd.tripped.wait(1.0)
        time.sleep(0.05)
        assert wd.trip_error == "RuntimeError: no link"
    finally:
        wd.stop()
