"""Malformed depth messages are rejected and counted, never crash or stall the
application: a real ZMQ publisher interleaves garbage with good frames while a
planner loop (the real hybrid planner on each frame) runs on the event loop."""

from __future__ import annotations

import asyncio
import json
import random
import time

import numpy as np
import pytest
import zmq

from app.config import PlannerConfig, ShieldConfig
from app.perception.camera import CameraModel, DepthFrame
from app.perception.wire import encode_depth
from app.planning.hybrid import HybridPlanner
from app.planning.protocol import Goal
from app.runtime.depth import ZmqDepthSource, _Latest
from app.state import VehicleState

CAM = CameraModel(64, 36, 32.0, 32.0, 31.5, 17.5)


def good(stamp_s: float, seq: int) -> list[bytes]:
    d = np.full((36, 64), 8.0, dtype=np.float32)
    d[::7, ::5] = np.nan  # holes are valid input, not malformed
    return encode_depth(DepthFrame(d, stamp_s, np.eye(3), np.array([0.0, 0.0, 1.5]), CAM, seq))


def _with_header(parts: list[bytes], **changes) -> list[bytes]:
    head = json.loads(parts[0])
    for key, value in changes.items():
        head[key] = value
    return [json.dumps(head).encode(), parts[1]]


def _with_pixels(parts: list[bytes], value: float) -> list[bytes]:
    pix = np.frombuffer(parts[1], dtype="<f4").copy()
    pix[len(pix) // 2] = value
    return [parts[0], pix.tobytes()]


def malformed_messages(stamp_s: float, rng: random.Random) -> dict[str, list[bytes]]:
    """One of each kind of bad message a camera bridge (or an attacker) could send."""
    g = good(stamp_s, 1)
    return {
        "truncated pixels": [g[0], g[1][: len(g[1]) // 2]],
        "oversized pixels": [g[0], g[1] + b"\0" * 64],
        "wrong dtype": _with_header(g, encoding="64FC1"),
        "inf depth": _with_pixels(g, float("inf")),
        "negative depth": _with_pixels(g, -1.0),
        "absurd dimensions": _with_header(g, width=1_000_000, height=1_000_000),
        "zero dimensions": _with_header(g, width=0, height=0),
        "missing stamp": [g[0].replace(b'"stamp_s"', b'"stamp_x"'), g[1]],
        "garbage header": [bytes(rng.randrange(256) for _ in range(200)), g[1]],
        "one part": [b"".join(g)],
        "three parts": g + [b"x"],
        "empty": [b""],
        "random frame": [bytes(rng.randrange(256) for _ in range(64)), bytes(rng.randrange(256) for _ in range(9216))],
    }


def test_each_malformed_message_is_counted_and_never_replaces_the_good_frame():
    core = _Latest(0.2, 4096 * 4096, time.monotonic)
    assert core.offer(good(100.0, 0), 100.01, 100.01)
    bad = malformed_messages(100.5, random.Random(0))
    for name, parts in bad.items():
        assert not core.offer(parts, 100.6, 100.6), name
    assert core.stats.malformed == len(bad)
    assert core.stats.accepted == 1 and core.latest().stamp_s == 100.0


@pytest.fixture
def pub():
    ctx = zmq.Context()
    sock = ctx.socket(zmq.PUB)
    sock.setsockopt(zmq.LINGER, 0)
    sock.bind("tcp://127.0.0.1:0")
    yield sock, sock.getsockopt(zmq.LAST_ENDPOINT).decode()
    sock.close(0)
    ctx.term()


async def test_garbage_interleaved_with_good_frames_neither_crashes_nor_stalls_the_planner_loop(pub):
    sock, url = pub
    src = ZmqDepthSource(url)
    await src.start()
    rng = random.Random(1)
    planner = HybridPlanner(PlannerConfig(), CAM, ShieldConfig())
    vehicle = VehicleState(stamp_s=time.monotonic(), p_W=np.array([0.0, 0.0, 1.5]))
    state = planner.initial_state(vehicle, Goal(x_m=20.0, y_m=0.0, z_m=1.5))
    gaps_s: list[float] = []
    planned = 0
    stop = asyncio.Event()

    async def publish() -> None:
        seq = 0
        bad = list(malformed_messages(0.0, rng).values())
        t_end = time.monotonic() + 2.0
        while time.monotonic() < t_end:
            seq += 1
            sock.send_multipart(good(time.monotonic(), seq))
            await asyncio.sleep(0.01)
            for parts in rng.sample(bad, 3):
                sock.send_multipart(parts)
            await asyncio.sleep(0.02)
        stop.set()

    async def planner_loop() -> None:
        nonlocal state, planned
        last = time.monotonic()
        while not stop.is_set():
            frame = await src.next_frame(0.1)
            now = time.monotonic()
            gaps_s.append(now - last)
            last = now
            if frame is not None:
                v = VehicleState(stamp_s=now, p_W=np.array([0.0, 0.0, 1.5]))
                state, patch, _ = planner.step(state, v, frame, None)
                planned += patch is not None

    try:
        await asyncio.gather(publish(), planner_loop())
    finally:
        await src.close()
    st = src.stats
    assert st.malformed > 60  # about 3 per good frame
    assert st.accepted > 20 and planned > 10
    assert st.received >= st.accepted + st.malformed
    assert max(gaps_s) < 0.5  # the loop never stalled behind the garbage
