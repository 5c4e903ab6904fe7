"""Depth sources against a real ZMQ PUB on a loopback port, and the replay file."""

from __future__ import annotations

import asyncio
import json
import struct
import time

import numpy as np
import pytest
import zmq

from app.errors import UsageError
from app.perception.camera import CameraModel, DepthFrame
from app.perception.wire import encode_depth
from app.runtime.depth import (
    RECORD_MAGIC,
    DepthRecorder,
    ReplayDepthSource,
    ZmqDepthSource,
    open_depth_source,
)
from app.runtime.protocols import DepthSource

CAM = CameraModel(32, 24, 16.0, 16.0, 15.5, 11.5)
GAP_S = 0.03  # between messages, so that none is superseded


def frame(stamp_s: float, seq: int, value: float = 2.0) -> DepthFrame:
    d = np.full((24, 32), value, dtype=np.float32)
    return DepthFrame(d, stamp_s, np.eye(3), np.array([seq * 0.1, 0.0, 1.5]), CAM, seq)


@pytest.fixture
def pub():
    ctx = zmq.Context()
    sock = ctx.socket(zmq.PUB)
    sock.setsockopt(zmq.LINGER, 0)
    sock.bind("tcp://127.0.0.1:0")
    yield sock, sock.getsockopt(zmq.LAST_ENDPOINT).decode()
    sock.close(0)
    ctx.term()


async def connected(sock, src, stamp0: float = 1000.0) -> float:
    """Publish probe frames until the subscriber hears one (slow-joiner); return stamp."""
    stamp = stamp0
    for _ in range(200):
        sock.send_multipart(encode_depth(frame(stamp, 0)))
        await asyncio.sleep(GAP_S)
        if src.stats.accepted:
            await asyncio.sleep(GAP_S)
            await src.next_frame(timeout_s=0.01)  # consume the probes
            return stamp
        stamp += GAP_S
    raise AssertionError("subscriber never connected")


async def settle(src, attr: str, value: int, timeout_s: float = 2.0) -> None:
    for _ in range(int(timeout_s / 0.01)):
        if getattr(src.stats, attr) >= value:
            return
        await asyncio.sleep(0.01)
    raise AssertionError(f"{attr} stayed at {getattr(src.stats, attr)}, wanted {value}")


async def test_zmq_source_keeps_the_newest_good_frame(pub):
    sock, url = pub
    src = ZmqDepthSource(url)
    assert isinstance(src, DepthSource)
    await src.start()
    try:
        stamp = await connected(sock, src)
        for i in range(1, 4):
            stamp += GAP_S
            sock.send_multipart(encode_depth(frame(stamp, i, value=1.0 + i)))
            got = await src.next_frame(timeout_s=2.0)
            assert got is not None and got.seq == i
            assert float(np.nanmax(got.depth_m)) == pytest.approx(1.0 + i)
        assert src.latest().seq == 3
        assert src.stats.malformed == 0 and src.stats.stale == 0
    finally:
        await src.close()


async def test_zmq_source_drops_and_counts_out_of_order_frames(pub):
    sock, url = pub
    src = ZmqDepthSource(url)
    await src.start()
    try:
        stamp = await connected(sock, src)
        accepted = src.stats.accepted
        sock.send_multipart(encode_depth(frame(stamp + GAP_S, 7)))
        await settle(src, "accepted", accepted + 1)
        sock.send_multipart(encode_depth(frame(stamp - 5.0, 8)))  # older: stale
        sock_dup = encode_depth(frame(stamp + GAP_S, 9))  # same stamp: stale
        await asyncio.sleep(GAP_S)
        sock.send_multipart(sock_dup)
        await settle(src, "stale", 2)
        assert src.latest().seq == 7
    finally:
        await src.close()


async def test_zmq_source_drops_frames_that_arrive_late(pub):
    sock, url = pub
    src = ZmqDepthSource(url, max_delay_s=0.2)
    await src.start()
    try:
        await connected(sock, src, stamp0=time.monotonic())
        for i in range(1, 4):  # on time: stamped with the wall clock when sent
            await asyncio.sleep(GAP_S)
            sock.send_multipart(encode_depth(frame(time.monotonic(), i)))
        await settle(src, "accepted", 4)
        assert (await src.next_frame(timeout_s=1.0)).seq == 3
        captured = time.monotonic()
        await asyncio.sleep(0.5)
        # newer than the last one, but captured 0.5 s ago: it sat in some queue
        sock.send_multipart(encode_depth(frame(captured, 99)))
        await settle(src, "stale", 1)
        assert src.latest().seq == 3
        # the next on-time frame is accepted again
        sock.send_multipart(encode_depth(frame(time.monotonic(), 100)))
        got = await src.next_frame(timeout_s=2.0)
        assert got is not None and got.seq == 100
        assert src.stats.last_delay_s < 0.2
    finally:
        await src.close()


@pytest.mark.parametrize(
    "parts",
    [
        [b"garbage"],
        [b"{not json", b"\x00" * 16],
        [json.dumps({"format": "depthpilot.depth.v1"}).encode(), b""],
        "truncated",
        "negative",
    ],
    ids=["one-part", "bad-json", "missing-fields", "truncated-pixels", "negative-depth"],
)
async def test_malformed_messages_are_counted_and_never_stop_the_source(pub, parts):
    sock, url = pub
    src = ZmqDepthSource(url)
    await src.start()
    try:
        stamp = await connected(sock, src)
        if parts == "truncated":
            h, px = encode_depth(frame(stamp + 0.01, 5))
            parts = [h, px[:-7]]
        elif parts == "negative":
            h, px = encode_depth(frame(stamp + 0.01, 5))
            parts = [h, np.full(24 * 32, -1.0, dtype="<f4").tobytes()]  # a buggy bridge
        sock.send_multipart(parts)
        await settle(src, "malformed", 1)
        await asyncio.sleep(GAP_S)
        sock.send_multipart(encode_depth(frame(stamp + 2 * GAP_S, 6)))
        got = await src.next_frame(timeout_s=2.0)
        assert got is not None and got.seq == 6
        assert src.stats.malformed == 1
    finally:
        await src.close()


async def test_latest_with_max_age_reports_a_silent_camera(pub):
    sock, url = pub
    src = ZmqDepthSource(url)
    await src.start()
    try:
        await connected(sock, src)
        assert src.latest(max_age_s=0.5) is not None
        await asyncio.sleep(0.3)
        assert src.latest(max_age_s=0.2) is None
        assert src.latest() is not None
        assert await src.next_frame(timeout_s=0.1) is None
    finally:
        await src.close()


async def test_recording_replays_the_same_frames_and_counts(pub, tmp_path):
    sock, url = pub
    path = tmp_path / "depth.dprec"
    rec = DepthRecorder(path, source=url)
    src = ZmqDepthSource(url, recorder=rec)
    await src.start()
    try:
        stamp = await connected(sock, src)
        for i in range(1, 5):
            await asyncio.sleep(GAP_S)
            stamp += GAP_S
            sock.send_multipart(encode_depth(frame(stamp, i, value=float(i))))
        await asyncio.sleep(GAP_S)
        sock.send_multipart([b"junk", b"junk"])
        await asyncio.sleep(GAP_S)
        sock.send_multipart(encode_depth(frame(stamp - 1.0, 50)))
        await settle(src, "stale", 1)
    finally:
        await src.close()
        rec.close()
    live = src.stats
    assert rec.written == live.received and rec.dropped == 0

    replay = open_depth_source(f"replay:{path}", speed=4.0)
    assert isinstance(replay, ReplayDepthSource)
    await replay.start()
    seqs = []
    try:
        while (f := await replay.next_frame(timeout_s=2.0)) is not None:
            seqs.append(f.seq)
        await replay.wait_finished()
    finally:
        await replay.close()
    assert seqs[-4:] == [1, 2, 3, 4]
    assert replay.latest().seq == 4
    assert float(np.nanmax(replay.latest().depth_m)) == 4.0
    for name in ("received", "accepted", "stale", "malformed"):
        assert getattr(replay.stats, name) == getattr(live, name), name


async def test_truncated_recording_ends_the_replay_and_counts_malformed(tmp_path):
    path = tmp_path / "cut.dprec"
    rec = DepthRecorder(path)
    for i in range(3):
        rec.write(encode_depth(frame(10.0 + 0.03 * i, i)), 50.0 + 0.03 * i)
    rec.close()
    data = path.read_bytes()
    path.write_bytes(data[:-100])
    src = ReplayDepthSource(path, speed=10.0)
    await src.start()
    await src.wait_finished()
    await src.close()
    assert src.stats.accepted == 2 and src.stats.malformed == 1 and src.finished


def test_recorder_file_starts_with_magic_and_json_header(tmp_path):
    path = tmp_path / "h.dprec"
    DepthRecorder(path, source="tcp://127.0.0.1:5600").close()
    raw = path.read_bytes()
    assert raw[:8] == RECORD_MAGIC
    (n,) = struct.unpack("<I", raw[8:12])
    header = json.loads(raw[12 : 12 + n])
    assert header["format"] == "depthpilot.depth-record.v1"
    assert header["source"] == "tcp://127.0.0.1:5600"


async def test_replay_of_a_file_that_is_not_a_recording_is_a_usage_error(tmp_path):
    path = tmp_path / "x.bin"
    path.write_bytes(b"hello world, not a recording")
    src = ReplayDepthSource(path)
    with pytest.raises(UsageError, match="not a depthpilot depth recording"):
        await src.start()


@pytest.mark.parametrize(
    "spec",
    ["udp://127.0.0.1:5600", "tcp://127.0.0.1", "tcp://127.0.0.1:99999", "replay:/nonexistent/file", "cam0"],
)
def test_bad_depth_source_specs_are_usage_errors(spec):
    with pytest.raises(UsageError):
        open_depth_source(spec)
