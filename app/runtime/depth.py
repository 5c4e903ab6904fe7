"""Depth sources behind one interface: a ZMQ subscriber and a replay file.

``open_depth_source(spec)`` takes

``tcp://HOST:PORT``
    a ZMQ SUB socket connected to a publisher of the ``depthpilot.depth.v1`` wire
    format (:mod:`app.perception.wire`): the simulator's camera or a real camera
    bridge (ZED, RealSense, ROS).
``replay:FILE``
    a file written by :class:`DepthRecorder` (``depthpilot run --record``), played
    back at the pace it was recorded.

Semantics shared by both:

* **latest frame**: only the newest accepted frame is kept; messages that queued up
  behind a newer one are never decoded (counted as ``superseded``);
* **stale** frames are dropped and counted: a frame whose ``stamp_s`` is not newer
  than the last accepted one (duplicate, out of order), or one that arrived more
  than ``max_delay_s`` later than the fastest frame of the recent past did
  (``(recv - stamp) - min(recv - stamp) > max_delay_s``; this works whatever clock
  the publisher stamps with, as long as it ticks in seconds);
* **malformed** messages (anything :func:`decode_depth` rejects) are dropped and
  counted; they never stop the source.

Record file format (``depthpilot.depth-record.v1``), all integers little-endian::

    magic    8 bytes  b"DPDEPTH1"
    hlen     u32      length of the JSON header
    header   hlen     UTF-8 JSON: {"format": "depthpilot.depth-record.v1",
                      "wire_format": "depthpilot.depth.v1", "source": URL,
                      "created_unix_s": float}
    then records until end of file, each:
    recv_s   f64      receive time, seconds, on the recorder's monotonic clock
    nparts   u32      number of message parts (1..16)
    nparts x (len u32, len bytes)   the raw parts exactly as received

Raw parts are recorded before decoding, malformed ones included, so a replay
reproduces what the flight saw, counters and all. A truncated last record (the
recorder was killed) ends the replay and counts as malformed.
"""

from __future__ import annotations

import asyncio
import collections
import collections.abc
import json
import logging
import queue
import re
import struct
import threading
import time
from dataclasses import dataclass
from pathlib import Path
from typing import BinaryIO, Callable, Sequence

import zmq
import zmq.asyncio

from app.errors import DepthFrameError, UsageError
from app.perception.camera import DepthFrame
from app.perception.wire import WIRE_FORMAT, decode_depth

__all__ = [
    "RECORD_MAGIC",
    "RECORD_FORMAT",
    "DepthSourceStats",
    "ZmqDepthSource",
    "ReplayDepthSource",
    "DepthRecorder",
    "read_records",
    "open_depth_source",
]

log = logging.getLogger(__name__)

RECORD_MAGIC = b"DPDEPTH1"
RECORD_FORMAT = "depthpilot.depth-record.v1"
_MAX_PARTS = 16
_MAX_PART_BYTES = 256 * 1024 * 1024
_MAX_HEADER_BYTES = 1024 * 1024
# the largest ZMQ message accepted, bytes: a 4096x4096 float32 image plus its header
_MAX_MSG_BYTES = 4096 * 4096 * 4 + 65536
_TCP_URL = re.compile(r"^tcp://(?P<host>[A-Za-z0-9_.\-]+|\[[0-9A-Fa-f:]+\]|\*):(?P<port>\d{1,5})$")


async def _cancel(task: asyncio.Task[None] | None) -> None:
    """Cancel a background task and wait until it has ended."""
    if task is None:
        return
    task.cancel()
    try:
        await task
    except asyncio.CancelledError:
        pass


@dataclass
class DepthSourceStats:
    """Counters of a depth source (all messages, since start)."""

    received: int = 0  # messages received (or read from the file)
    accepted: int = 0  # decoded and kept as the latest frame
    stale: int = 0  # decoded but older than the latest, or delayed
    malformed: int = 0  # rejected by the decoder
    superseded: int = 0  # never decoded: a newer message was already waiting
    last_delay_s: float = 0.0  # excess delay of the last accepted frame, seconds
    last_arrival_s: float | None = None  # when the last accepted frame arrived, seconds (monotonic)


class _Latest:
    """The accept/stale/malformed logic shared by every source (no I/O)."""

    def __init__(self, max_delay_s: float, max_pixels: int, clock: Callable[[], float]) -> None:
        if not max_delay_s > 0:
            raise UsageError(f"max_delay_s must be > 0, got {max_delay_s}")
        self.stats = DepthSourceStats()
        self._max_delay_s = float(max_delay_s)
        self._max_pixels = int(max_pixels)
        self._clock = clock
        self._offsets: collections.deque[float] = collections.deque(maxlen=64)
        self._frame: DepthFrame | None = None
        self._arrival_s = 0.0
        self._version = 0
        self._returned = 0
        self._event = asyncio.Event()
        self._ended = False

    def offer(self, parts: Sequence[bytes], recv_s: float, arrival_s: float) -> bool:
        """Decode one message received at ``recv_s``; keep it if it is fresh."""
        try:
            frame = decode_depth(parts, max_pixels=self._max_pixels)
        except DepthFrameError as err:
            self.stats.malformed += 1
            log.debug("malformed depth message dropped: %s", err)
            return False
        if self._frame is not None and frame.stamp_s <= self._frame.stamp_s:
            self.stats.stale += 1
            return False
        offset = recv_s - frame.stamp_s
        base = min(self._offsets) if self._offsets else offset
        self._offsets.append(offset)
        delay = offset - min(base, offset)
        if delay > self._max_delay_s:
            self.stats.stale += 1
            log.debug("stale depth frame %d dropped: %.3f s late", frame.seq, delay)
            return False
        self.stats.accepted += 1
        self.stats.last_delay_s = delay
        self._frame = frame
        self._arrival_s = arrival_s
        self.stats.last_arrival_s = arrival_s
        self._version += 1
        self._event.set()
        return True

    def end(self) -> None:
        self._ended = True
        self._event.set()

    def latest(self, max_age_s: float | None = None) -> DepthFrame | None:
        if self._frame is None:
            return None
        if max_age_s is not None and self._clock() - self._arrival_s > max_age_s:
            return None
        return self._frame

    async def next_frame(self, timeout_s: float) -> DepthFrame | None:
        deadline = self._clock() + timeout_s
        while self._version <= self._returned:
            if self._ended:
                return None
            self._event.clear()
            remaining = deadline - self._clock()
            if remaining <= 0:
                return None
            try:
                async with asyncio.timeout(remaining):
                    await self._event.wait()
            except TimeoutError:
                return None
        self._returned = self._version
        return self._frame


class ZmqDepthSource:
    """Subscribes to depth frames on ``tcp://HOST:PORT`` (connects to a PUB).

    Parameters
    ----------
    url : str
        ``tcp://HOST:PORT`` of the publisher.
    max_delay_s : float
        A frame that arrives this much later than the fastest recent one is stale.
    max_pixels : int
        Largest accepted image (``width * height``).
    recorder : DepthRecorder, optional
        Every raw message received is also recorded.
    clock : callable
        Monotonic clock, seconds.
    """

    def __init__(
        self,
        url: str,
        *,
        max_delay_s: float = 0.2,
        max_pixels: int = 4096 * 4096,
        recorder: "DepthRecorder | None" = None,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        m = _TCP_URL.match(url)
        if m is None or not 0 < int(m.group("port")) < 65536:
            raise UsageError(f"depth source {url!r}: expected tcp://HOST:PORT or replay:FILE")
        self.url = url
        self._core = _Latest(max_delay_s, max_pixels, clock)
        self._recorder = recorder
        self._clock = clock
        self._ctx: zmq.asyncio.Context | None = None
        self._sock: zmq.asyncio.Socket | None = None
        self._task: asyncio.Task[None] | None = None

    @property
    def stats(self) -> DepthSourceStats:
        return self._core.stats

    async def start(self) -> None:
        """Connect the SUB socket and start receiving in a background task."""
        if self._task is not None:
            return
        self._ctx = zmq.asyncio.Context()
        sock = self._ctx.socket(zmq.SUB)
        sock.setsockopt(zmq.LINGER, 0)
        sock.setsockopt(zmq.RCVHWM, 4)  # latest-frame semantics: do not buffer a backlog
        sock.setsockopt(zmq.MAXMSGSIZE, _MAX_MSG_BYTES)
        sock.setsockopt(zmq.SUBSCRIBE, b"")
        try:
            sock.connect(self.url)
        except zmq.ZMQError as err:
            sock.close(0)
            raise UsageError(f"depth source {self.url!r}: {err}") from None
        self._sock = sock
        self._task = asyncio.create_task(self._receive(), name=f"depth {self.url}")

    async def _receive(self) -> None:
        sock = self._sock
        assert sock is not None
        while True:
            try:
                parts = await sock.recv_multipart()
                recv_s = self._clock()
                self._record(parts, recv_s)
                # drain what queued meanwhile: only the newest message is worth decoding
                while sock.get(zmq.EVENTS) & zmq.POLLIN:
                    self._core.stats.superseded += 1
                    parts = await sock.recv_multipart()
                    recv_s = self._clock()
                    self._record(parts, recv_s)
            except zmq.ZMQError as err:
                # never let a socket hiccup end the source: ZMQ reconnects by itself
                log.warning("depth socket %s: %s", self.url, err)
                await asyncio.sleep(0.05)
                continue
            self._core.offer(parts, recv_s, recv_s)

    def _record(self, parts: list[bytes], recv_s: float) -> None:
        self._core.stats.received += 1
        if self._recorder is not None:
            self._recorder.write(parts, recv_s)

    def latest(self, max_age_s: float | None = None) -> DepthFrame | None:
        return self._core.latest(max_age_s)

    async def next_frame(self, timeout_s: float) -> DepthFrame | None:
        return await self._core.next_frame(timeout_s)

    async def close(self) -> None:
        await _cancel(self._task)
        self._task = None
        if self._sock is not None:
            self._sock.close(0)
            self._sock = None
        if self._ctx is not None:
            self._ctx.term()
            self._ctx = None
        self._core.end()


class DepthRecorder:
    """Writes raw depth messages to a record file, off the event loop.

    ``write`` never blocks: messages go to a bounded queue drained by a writer
    thread, and are dropped (counted in :attr:`dropped`) when the disk falls behind.
    """

    def __init__(self, path: str | Path, source: str = "", queue_size: int = 64) -> None:
        self.path = Path(path)
        try:
            self._fh: BinaryIO = open(self.path, "wb")
        except OSError as err:
            raise UsageError(f"cannot record depth to {self.path}: {err.strerror}") from None
        header = json.dumps(
            {
                "format": RECORD_FORMAT,
                "wire_format": WIRE_FORMAT,
                "source": source,
                "created_unix_s": time.time(),
            }
        ).encode()
        self._fh.write(RECORD_MAGIC + struct.pack("<I", len(header)) + header)
        self.written = 0
        self.dropped = 0
        self._q: queue.Queue[tuple[list[bytes], float] | None] = queue.Queue(maxsize=queue_size)
        self._thread = threading.Thread(target=self._run, name="depth recorder", daemon=True)
        self._thread.start()

    def write(self, parts: Sequence[bytes], recv_s: float) -> None:
        """Queue one message received at ``recv_s`` (seconds, monotonic)."""
        try:
            self._q.put_nowait(([bytes(p) for p in parts], float(recv_s)))
        except queue.Full:
            self.dropped += 1

    def _run(self) -> None:
        while True:
            item = self._q.get()
            if item is None:
                break
            parts, recv_s = item
            parts = parts[:_MAX_PARTS]
            chunks = [struct.pack("<dI", recv_s, len(parts))]
            for p in parts:
                chunks.append(struct.pack("<I", len(p)))
                chunks.append(p)
            self._fh.write(b"".join(chunks))
            self._fh.flush()
            self.written += 1

    def close(self) -> None:
        """Write what is queued and close the file; safe to call twice."""
        if self._thread.is_alive():
            self._q.put(None)
            self._thread.join()
        if not self._fh.closed:
            self._fh.close()


def read_records(
    fh: BinaryIO, path: str = ""
) -> collections.abc.Iterator[tuple[float, list[bytes] | None]]:
    """Yield ``(recv_s, parts)`` from an open record file, after checking its header.

    A truncated or corrupt record ends the iteration with ``(nan, None)``.

    Raises
    ------
    UsageError
        The file is not a depth recording.
    """
    magic = fh.read(len(RECORD_MAGIC))
    if magic != RECORD_MAGIC:
        raise UsageError(f"{path}: not a depthpilot depth recording (bad magic)")
    raw = fh.read(4)
    if len(raw) != 4:
        raise UsageError(f"{path}: truncated depth recording header")
    (hlen,) = struct.unpack("<I", raw)
    if hlen > _MAX_HEADER_BYTES:
        raise UsageError(f"{path}: corrupt depth recording header")
    try:
        header = json.loads(fh.read(hlen).decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError):
        raise UsageError(f"{path}: corrupt depth recording header") from None
    if not isinstance(header, dict) or header.get("format") != RECORD_FORMAT:
        raise UsageError(f"{path}: unsupported recording format {header!r:.80}")
    while True:
        head = fh.read(12)
        if not head:
            return
        if len(head) != 12:
            yield float("nan"), None
            return
        recv_s, n = struct.unpack("<dI", head)
        if not 0 < n <= _MAX_PARTS:
            yield float("nan"), None
            return
        parts: list[bytes] = []
        for _ in range(n):
            raw = fh.read(4)
            if len(raw) != 4:
                yield float("nan"), None
                return
            (ln,) = struct.unpack("<I", raw)
            if ln > _MAX_PART_BYTES:
                yield float("nan"), None
                return
            data = fh.read(ln)
            if len(data) != ln:
                yield float("nan"), None
                return
            parts.append(data)
        yield recv_s, parts


class ReplayDepthSource:
    """Plays back a record file at its recorded pace (times ``speed``).

    Parameters
    ----------
    path : str or Path
        A file written by :class:`DepthRecorder`.
    speed : float
        Playback speed factor; 1 is real time.
    max_delay_s, max_pixels, clock
        As for :class:`ZmqDepthSource`; staleness uses the recorded receive times.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        speed: float = 1.0,
        max_delay_s: float = 0.2,
        max_pixels: int = 4096 * 4096,
        clock: Callable[[], float] = time.monotonic,
    ) -> None:
        if not speed > 0:
            raise UsageError(f"replay speed must be > 0, got {speed}")
        if not str(path).strip():
            raise UsageError("depth replay: no file named (replay:FILE)")
        self.path = Path(path)
        if self.path.is_dir():
            raise UsageError(f"depth replay {str(self.path)!r} is a directory, not a recording (a run directory's depth.rec is one)")
        if not self.path.is_file():
            raise UsageError(f"depth replay file {str(self.path)!r} not found")
        self._speed = float(speed)
        self._core = _Latest(max_delay_s, max_pixels, clock)
        self._clock = clock
        self._task: asyncio.Task[None] | None = None
        self._fh: BinaryIO | None = None
        self.finished = False

    @property
    def stats(self) -> DepthSourceStats:
        return self._core.stats

    def check_header(self) -> None:
        """Raise the UsageError :meth:`start` would for the file's header, playing nothing."""
        try:
            with open(self.path, "rb") as fh:
                next(read_records(fh, str(self.path)), None)
        except OSError as err:
            raise UsageError(f"cannot read depth replay {self.path}: {err.strerror}") from None

    async def start(self) -> None:
        """Check the file header and start playing in a background task."""
        if self._task is not None:
            return
        try:
            self._fh = open(self.path, "rb")
        except OSError as err:
            raise UsageError(f"cannot read depth replay {self.path}: {err.strerror}") from None
        records = read_records(self._fh, str(self.path))
        try:
            first = next(records, None)
        except UsageError:
            self._fh.close()
            raise
        self._task = asyncio.create_task(self._play(first, records), name=f"replay {self.path}")

    async def _play(self, first, records) -> None:
        t0_wall = self._clock()
        t0_rec: float | None = None
        item = first
        try:
            while item is not None:
                recv_s, parts = item
                self._core.stats.received += 1
                if parts is None:
                    self._core.stats.malformed += 1
                    log.warning("%s: truncated or corrupt record; replay ends", self.path)
                    break
                if t0_rec is None:
                    t0_rec = recv_s
                due = t0_wall + (recv_s - t0_rec) / self._speed
                delay = due - self._clock()
                if delay > 0:
                    await asyncio.sleep(delay)
                self._core.offer(parts, recv_s, self._clock())
                item = next(records, None)
        finally:
            self.finished = True
            self._core.end()

    def latest(self, max_age_s: float | None = None) -> DepthFrame | None:
        return self._core.latest(max_age_s)

    async def next_frame(self, timeout_s: float) -> DepthFrame | None:
        return await self._core.next_frame(timeout_s)

    async def wait_finished(self) -> None:
        """Wait until the whole file has been played."""
        if self._task is not None:
            await asyncio.shield(self._task)

    async def close(self) -> None:
        await _cancel(self._task)
        self._task = None
        if self._fh is not None:
            self._fh.close()
            self._fh = None
        self._core.end()


def check_depth_source(spec: str, record: bool = False) -> None:
    """Raise the UsageError :func:`open_depth_source` would for ``spec`` (and ``--record``), connecting nothing.

    A replay's file header is read and checked too.

    For a command to refuse a bad source before it starts a simulator or writes a run
    directory: the sources' constructors only check their arguments.
    """
    _refuse_recorded_replay(spec, record)
    source = open_depth_source(spec)
    if isinstance(source, ReplayDepthSource):
        source.check_header()


def _refuse_recorded_replay(spec: str, record: bool) -> None:
    if record and spec.startswith("replay:"):
        raise UsageError("cannot record a replayed depth source")


def open_depth_source(
    spec: str,
    *,
    max_delay_s: float = 0.2,
    recorder: DepthRecorder | None = None,
    speed: float = 1.0,
) -> ZmqDepthSource | ReplayDepthSource:
    """The depth source named by ``spec``: ``tcp://HOST:PORT`` or ``replay:FILE``.

    Raises
    ------
    UsageError
        Any other spec, a bad URL or a missing file.
    """
    _refuse_recorded_replay(spec, recorder is not None)
    if spec.startswith("replay:"):
        return ReplayDepthSource(spec[len("replay:") :], speed=speed, max_delay_s=max_delay_s)
    if spec.startswith("tcp://"):
        return ZmqDepthSource(spec, max_delay_s=max_delay_s, recorder=recorder)
    raise UsageError(f"depth source {spec!r}: expected tcp://HOST:PORT or replay:FILE")
