"""No setpoint outside the geofence is ever sent: the real streamer loop on a fake
clock, fed random patches (many leaving the fence), gaps (brakes) and holds."""

from __future__ import annotations

import asyncio

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.planning.trajectory import Trajectory, TrajectorySample
from app.runtime.geofence import Geofence
from app.runtime.streamer import SetpointStreamer, TrajectoryQueue

T_S = 0.02
FENCE = Geofence(np.array([-5.0, -4.0, 0.5]), np.array([6.0, 4.0, 3.0]))


class _Done(Exception):
    pass


class _FakeClockStreamer(SetpointStreamer):
    """The real ``run`` loop; sleeping jumps a fake clock to the deadline."""

    def __init__(self, *a, now, **kw):
        super().__init__(*a, **kw)
        self._now = now

    async def _sleep_until(self, loop, deadline):
        self._now[0] = max(self._now[0], deadline)


vec = st.tuples(*(st.floats(-20, 20, allow_nan=False),) * 3)
patch = st.tuples(
    st.floats(0.0, 2.0),  # start offset after the previous patch, s (a gap: the streamer brakes)
    st.integers(1, 60),  # samples
    vec,  # start position, m (often outside the fence)
    vec,  # velocity, m/s
    vec,  # acceleration, m/s^2
)


def _trajectory(t0: float, n: int, p0, v, a) -> Trajectory:
    t = t0 + T_S * np.arange(n)
    tau = (t - t0)[:, None]
    v = np.asarray(v) / 4
    a = np.asarray(a) / 10
    p = np.asarray(p0) + v * tau + 0.5 * a * tau**2
    return Trajectory(t, p, np.repeat(v[None], n, 0) + a * tau, np.repeat(a[None], n, 0), np.zeros(n))


@settings(max_examples=150, deadline=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(patch, min_size=1, max_size=6), vec, st.floats(0.5, 4.0))
def test_every_sent_setpoint_is_inside_the_fence_and_never_pushes_out_of_a_face(patches, start, a_max):
    now = [100.0]
    sent: list[tuple[np.ndarray, np.ndarray, np.ndarray]] = []
    queue = TrajectoryQueue()
    t = now[0]
    for offset, n, p0, v, a in patches:
        t += offset
        traj = _trajectory(t, n, p0, v, a)
        queue.push(traj)
        t = float(traj.t_s[-1]) + T_S
    horizon = t + 3.0  # then a few seconds of brake and hold

    async def sink(p_W, v_W, a_W, yaw_rad):
        sent.append((np.array(p_W), np.array(v_W), np.array(a_W)))
        if now[0] > horizon:
            raise _Done

    streamer = _FakeClockStreamer(sink, queue, T_S, a_max, clock=lambda: now[0], fence=FENCE, now=now)
    initial = TrajectorySample(now[0], np.asarray(start, dtype=float), np.zeros(3), np.zeros(3), 0.0)
    with pytest.raises(_Done):
        asyncio.run(streamer.run(initial))
    assert len(sent) > 10
    lo, hi = FENCE.min_W_m, FENCE.max_W_m
    for p, v, a in sent:
        assert FENCE.contains(p), p
        assert not ((p <= lo) & ((v < 0) | (a < 0))).any()
        assert not ((p >= hi) & ((v > 0) | (a > 0))).any()


@given(vec, vec, vec)
def test_clip_keeps_inside_samples_unchanged_and_moves_outside_ones_to_the_nearest_face(p, v, a):
    s = TrajectorySample(0.0, np.asarray(p, float), np.asarray(v, float), np.asarray(a, float), 0.0)
    out, clipped = FENCE.clip(s)
    assert FENCE.contains(out.p_W)
    if FENCE.contains(s.p_W) and not clipped:
        assert out is s
    # the nearest point of a box is the per-axis clamp
    np.testing.assert_array_equal(out.p_W, np.clip(s.p_W, FENCE.min_W_m, FENCE.max_W_m))


def test_fence_refuses_a_non_finite_position():
    from app.errors import SetpointError

    with pytest.raises(SetpointError):
        FENCE.clip(TrajectorySample(0.0, np.array([np.nan, 0, 1]), np.zeros(3), np.zeros(3), 0.0))
