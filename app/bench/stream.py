"""``depthpilot bench stream``: setpoint period jitter at the receiving autopilot.

Four processes, as in flight:

* **receiver** (``python -m app.bench.stream receiver``): a minimal MAVLink
  autopilot (pymavlink): it sends PX4 heartbeats so that MAVSDK finds it, and
  timestamps every SET_POSITION_TARGET_LOCAL_NED with the kernel's receive time
  (``SO_TIMESTAMPNS``), so its own scheduling does not enter the numbers. (The fake
  PX4 polls its socket every physics tick, 4 ms, which would quantise them.)
* **camera** (``python -m app.bench.stream camera``): renders 640x360 depth frames
  of a seeded 40-obstacle field at 30 Hz (app.sim.camera) along a straight line at
  1 m/s, and publishes them on ZMQ in the wire format.
* **this process**: the real runtime path: :class:`MavsdkVehicle` (mavsdk 4) ->
  :class:`SetpointStreamer` at T_s, fed by the hybrid planner stepped on every depth
  frame received by :class:`ZmqDepthSource`.
* **the planner's process** (app/runtime/worker.py) with ``--planner-in process``;
  with ``--planner-in thread`` the planner runs in a worker thread of this process
  instead. The default is where ``depthpilot run`` puts it (``auto``: the process
  on 4 or more cores). The planner's vehicle state is the frame's pose at capture
  moving at 1 m/s (the receiver has no physics).

The streamer ticks in a thread of its own at SCHED_FIFO priority, and libmavsdk's
threads (one of which puts the datagram on the wire) are raised to it, as in
``depthpilot run`` (app/runtime/realtime.py); ``realtime_refused`` says why not
where the system refuses, and the numbers are then time-shared ones.

Jitter is ``|period - T_s|`` between consecutive setpoints as received. MAVSDK
re-sends the last setpoint itself when none came for 50 ms; such re-sends are
counted (``mavsdk_resends``) and would cap the receiver's ``max_gap_ms``, so the
streamer's own send-side numbers are reported too. libmavsdk also, about every 3 s,
puts one setpoint on the wire twice, 40 us apart: the second copy is not a
setpoint of its own (:func:`distinct_setpoints`), is counted in ``wire_copies``,
and left out of the headline numbers; ``every_datagram_*`` keeps it in.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import os
import select
import signal
import socket
import struct
import subprocess
import sys
import threading
import time
from typing import Any

import numpy as np

from app.errors import DepthpilotError
from app.runtime.realtime import DEFAULT_PRIORITY

__all__ = ["run", "receiver_main", "camera_main"]

_READY = "ready"
_SO_TIMESTAMPNS = getattr(socket, "SO_TIMESTAMPNS", 35)
_MSG_SET_POSITION_TARGET_LOCAL_NED = 84
_SETPOINT_FIELDS = ("x", "y", "z", "vx", "vy", "vz", "afx", "afy", "afz", "yaw")
# a datagram identical to the one before and this close behind it is a second copy
# of one setpoint, not a setpoint of its own (see distinct_setpoints)
_COPY_WINDOW_S = 0.001


def distinct_setpoints(t_s: np.ndarray, content: np.ndarray, window_s: float = _COPY_WINDOW_S) -> np.ndarray:
    """Mask of the datagrams that carry a new setpoint.

    libmavsdk now and then puts one setpoint on the wire twice, the copies 40 us
    apart (measured: about every 3 s, both after the one call that sent it). To the
    autopilot the copy changes nothing: same setpoint, same moment. A datagram is a
    copy when its content equals the previous one's and it came within
    ``window_s``; MAVSDK's own 20 Hz re-send of a stale setpoint comes 50 ms late
    and is not one.

    Parameters
    ----------
    t_s : (N,) ndarray
        Receive times, seconds, increasing.
    content : (N, K) ndarray
        What each datagram says.
    """
    keep = np.ones(t_s.size, dtype=bool)
    if t_s.size > 1:
        same = (content[1:] == content[:-1]).all(axis=1)
        keep[1:] = ~(same & (np.diff(t_s) < window_s))
    return keep


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# --------------------------------------------------------------------------- receiver


def receiver_main(port: int) -> int:
    """Be an autopilot for MAVSDK on ``udpin://127.0.0.1:port``; time its setpoints.

    Runs until stdin closes, then prints one JSON line: ``{"t_s": [...], "sp": [...]}``
    (kernel receive times in seconds, and each setpoint's content: position,
    velocity, acceleration, yaw).
    """
    from pymavlink.dialects.v20 import common as mavlink

    sock = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    sock.bind(("127.0.0.1", 0))
    sock.setsockopt(socket.SOL_SOCKET, _SO_TIMESTAMPNS, 1)
    peer = ("127.0.0.1", port)
    enc = mavlink.MAVLink(None, srcSystem=1, srcComponent=1)
    dec = mavlink.MAVLink(None)
    dec.robust_parsing = True
    stop = threading.Event()

    def wait_stdin() -> None:
        sys.stdin.read()
        stop.set()

    threading.Thread(target=wait_stdin, daemon=True).start()
    custom_hold = (4 << 16) | (3 << 24)  # PX4 AUTO.LOITER
    times: list[float] = []
    sps: list[list[float]] = []
    next_hb = 0.0
    print(_READY, flush=True)
    while not stop.is_set():
        now = time.monotonic()
        if now >= next_hb:
            hb = mavlink.MAVLink_heartbeat_message(
                mavlink.MAV_TYPE_QUADROTOR,
                mavlink.MAV_AUTOPILOT_PX4,
                mavlink.MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
                custom_hold,
                mavlink.MAV_STATE_STANDBY,
                3,
            )
            sock.sendto(hb.pack(enc), peer)
            next_hb = now + 0.5
        ready, _, _ = select.select([sock], [], [], 0.1)
        if not ready:
            continue
        data, anc, _, _ = sock.recvmsg(4096, socket.CMSG_SPACE(16))
        t_rx = time.time()
        for level, kind, payload in anc:
            if level == socket.SOL_SOCKET and kind == _SO_TIMESTAMPNS and len(payload) >= 16:
                sec, nsec = struct.unpack("qq", payload[:16])
                t_rx = sec + nsec * 1e-9
        for msg in dec.parse_buffer(data) or []:
            if msg.get_msgId() == _MSG_SET_POSITION_TARGET_LOCAL_NED:
                times.append(t_rx)
                sps.append([float(getattr(msg, f)) for f in _SETPOINT_FIELDS])
    print(json.dumps({"t_s": times, "sp": sps}), flush=True)
    return 0


# --------------------------------------------------------------------------- camera


def camera_main(url: str, rate_hz: float = 30.0, speed_m_s: float = 1.0) -> int:
    """Publish rendered depth frames on ``url`` at ``rate_hz`` until SIGTERM."""
    from app.config import BoxSpec, CameraConfig, RandomFieldSpec, WorldConfig
    from app.perception.camera import CameraModel
    from app.sim.camera import DepthPublisher, DepthRenderer
    from app.sim.world import World

    cfg = CameraConfig()
    world_cfg = WorldConfig(
        # a back wall inside the camera's 12 m range, so the planner sees a closed scene
        obstacles=(BoxSpec(center_W_m=(11.0, 0.0, 4.0), size_m=(0.5, 40.0, 8.0)),),
        random_fields=(
            RandomFieldSpec(
                seed=7,
                count=40,
                kinds=("cylinder", "box"),
                radius_range_m=(0.2, 0.4),
                region_min_W_m=(3.0, -5.0),
                region_max_W_m=(10.0, 5.0),
            ),
        ),
    )
    world = World.from_config(world_cfg, start_W=(0.0, 0.0, 1.5), goal_W=(20.0, 0.0, 1.5))
    renderer = DepthRenderer(CameraModel.from_config(cfg), world, cfg, seed=3)
    stop = threading.Event()
    signal.signal(signal.SIGTERM, lambda *_: stop.set())
    period_s = 1.0 / rate_hz
    with DepthPublisher(url) as pub:
        print(_READY, flush=True)
        t0 = time.monotonic()
        k = 0
        while not stop.is_set():
            t = t0 + k * period_s
            delay = t - time.monotonic()
            if delay > 0:
                time.sleep(delay)
            x = (speed_m_s * (t - t0)) % 8.0  # fly the field again and again
            p_W = np.array([x, 0.0, 1.5])
            pub.publish(renderer.frame(np.eye(3), p_W, stamp_s=time.monotonic(), seq=k))
            k += 1
    return 0


# --------------------------------------------------------------------------- bench


def machine_floor(duration_s: float, t_s_s: float) -> dict[str, float]:
    """Jitter of a bare ``time.sleep`` deadline loop: what this machine allows.

    Nothing of depthpilot runs in it; when its p99 is above the target, so is
    everyone's (a loaded or virtualised host deschedules the process).
    """
    from app.runtime.streamer import jitter_summary

    t0 = time.monotonic()
    times = []
    for k in range(1, int(duration_s / t_s_s) + 1):
        delay = t0 + k * t_s_s - time.monotonic()
        if delay > 0:
            time.sleep(delay)
        times.append(time.monotonic())
    return jitter_summary(times, t_s_s)



def _spawn(args: list[str]) -> subprocess.Popen[str]:
    proc = subprocess.Popen(
        [sys.executable, "-m", "app.bench.stream", *args],
        stdin=subprocess.PIPE,
        stdout=subprocess.PIPE,
        text=True,
        env={**os.environ, "PYTHONUNBUFFERED": "1"},
    )
    assert proc.stdout is not None
    line = proc.stdout.readline().strip()
    if line != _READY:
        proc.kill()
        raise DepthpilotError(f"bench helper {args[0]} did not start (said {line!r})")
    return proc


class PlanLoad:
    """The bench's load: the hybrid planner stepped on every frame, as a mission is.

    A stepper's mission (app/runtime/worker.py): ``step(state, obs)`` plans from the
    frame's pose at capture moving at 1 m/s (the receiver has no physics) and starts
    over toward the goal whenever an outcome is reached; its commands are the patch
    (or nothing).
    """

    def __init__(self, t_s_s: float) -> None:
        from app.config import PlannerConfig, ShieldConfig, VehicleConfig
        from app.perception.camera import CameraModel
        from app.planning.hybrid import HybridPlanner
        from app.planning.protocol import Goal

        vcfg = VehicleConfig()
        self.planner = HybridPlanner(PlannerConfig(t_s_s=t_s_s), CameraModel.from_config(vcfg.camera), ShieldConfig())
        self.goal = Goal(20.0, 0.0, 1.5)

    def initial_state(self) -> Any:
        return None

    def step(self, state: Any, obs: Any) -> tuple[Any, tuple[Any, ...]]:
        from app.state import VehicleState

        frame = obs.frame
        if frame is None:
            return state, ()
        vs = VehicleState(
            stamp_s=obs.t_s,
            p_W=frame.p_WB_W.copy(),
            v_W=np.array([1.0, 0.0, 0.0]),
            R_WB=frame.R_WB.copy(),
            armed=True,
            link_up=True,
        )
        if state is None:
            state = self.planner.initial_state(vs, self.goal)
        state, patch, _ = self.planner.step(state, vs, frame, obs.queue_end)
        if state.outcome.name != "RUNNING":
            state = None  # start over toward the goal: this is a load, not a mission
        return state, (() if patch is None else (patch,))


def _plan_load(t_s_s: float) -> PlanLoad:
    return PlanLoad(t_s_s)


async def _fly(
    mavlink_url: str,
    depth_url: str,
    duration_s: float,
    t_s_s: float,
    spin_s: float,
    plan: bool,
    step_in: str,
    in_thread: bool,
    priority: int | None,
) -> dict[str, Any]:
    from functools import partial

    from app.config import PlannerConfig
    from app.missions.base import Observation
    from app.runtime.collector import freeze_heap
    from app.runtime.depth import ZmqDepthSource
    from app.runtime.streamer import SetpointStreamer, TrajectoryQueue, hold_sample
    from app.runtime.vehicle import MavsdkVehicle
    from app.runtime.worker import ProcessStepper, ThreadStepper
    from app.state import VehicleState

    pcfg = PlannerConfig(t_s_s=t_s_s)
    stepper = ProcessStepper(partial(_plan_load, t_s_s)) if step_in == "process" else ThreadStepper(PlanLoad(t_s_s))
    vehicle = MavsdkVehicle(mavlink_url, connect_timeout_s=15.0)
    depth = ZmqDepthSource(depth_url)
    queue = TrajectoryQueue()
    streamer = SetpointStreamer(
        vehicle, queue, t_s_s, pcfg.limits.a_max_m_s2, spin_s=spin_s, in_thread=in_thread, realtime_priority=priority
    )
    link_refused: str | None = None
    p0 = np.array([0.0, 0.0, 1.5])
    step_ms: list[float] = []
    compute_ms: list[float] = []
    patches = 0
    stream_task: asyncio.Task[None] | None = None
    try:
        await stepper.start()
        await vehicle.connect()
        if priority is not None:
            link_refused = vehicle.make_link_realtime(priority)
        await depth.start()
        freeze_heap()  # as depthpilot run does before its flight
        stream_task = asyncio.create_task(streamer.run(hold_sample(time.monotonic(), p0, 0.0)))
        t_end = time.monotonic() + duration_s
        while time.monotonic() < t_end:
            frame = await depth.next_frame(timeout_s=1.0)
            if frame is None or not plan:
                continue
            t0 = time.perf_counter()
            obs = Observation(time.monotonic(), VehicleState(), frame, queue.end_sample())
            reply = await stepper.step(obs)
            step_ms.append((time.perf_counter() - t0) * 1e3)
            compute_ms.append(reply.compute_ms)
            for patch in reply.commands:
                queue.push(patch)
                patches += 1
    finally:
        if stream_task is not None:
            stream_task.cancel()
            try:
                await stream_task
            except asyncio.CancelledError:
                pass
        # the link first: MAVSDK re-sends the last setpoint by itself while it is
        # open, and those re-sends are not the streamer's
        await vehicle.close()
        await stepper.close()
        await depth.close()
    st = streamer.stats

    def pct(xs: list[float], q: float) -> float | None:
        return float(np.percentile(xs, q)) if xs else None

    return {
        "send": streamer.jitter(),
        "streamer_in": "thread" if in_thread else "loop",
        "realtime_priority": priority,
        "realtime_refused": streamer.realtime_error or link_refused,
        "sent": vehicle.setpoints_sent,
        "plan_ticks": st.plan_ticks,
        "brake_ticks": st.brake_ticks,
        "hold_ticks": st.hold_ticks,
        "missed_ticks": st.missed_ticks,
        "patches": patches,
        "planner_steps": len(step_ms),
        "planner_step_p50_ms": pct(compute_ms, 50),
        "planner_step_p99_ms": pct(compute_ms, 99),
        "planner_roundtrip_p50_ms": pct(step_ms, 50),
        "planner_roundtrip_p99_ms": pct(step_ms, 99),
        "depth_frames_accepted": depth.stats.accepted,
        "depth_frames_superseded": depth.stats.superseded,
        "depth_frames_stale": depth.stats.stale,
        "depth_frames_malformed": depth.stats.malformed,
    }


def run(
    quick: bool = False,
    switch_interval_s: float = 0.0005,
    spin_s: float = 0.0,
    plan: bool = True,
    step_in: str = "auto",
    streamer_in: str = "thread",
    realtime_priority: int | None = DEFAULT_PRIORITY,
) -> dict[str, Any]:
    """Measure the setpoint stream at the receiver while planning on 30 Hz depth.

    Parameters
    ----------
    quick : bool
        5 s of streaming instead of 20 s.
    switch_interval_s : float
        ``sys.setswitchinterval`` while measuring: how long the planner's executor
        thread may hold the GIL before the streamer gets it (Python's default 5 ms
        would be the jitter floor). The supervisor should set the same.
    spin_s : float
        The streamer's busy-wait before each deadline (0: plain asyncio sleep).
    plan : bool
        Run the planner on the frames (False: depth is received, nothing planned;
        the baseline that shows what planning costs the stream).
    step_in : {"auto", "process", "thread"}
        Where the planner runs, as ``depthpilot run --planner-in``: its own process
        at a lower priority, or a worker thread of the streamer's process.
        ``planner_step_*`` is the step's own compute time (in the planner's process
        or thread); ``planner_roundtrip_*`` adds what the loop waits for it (pipe and
        scheduling).
    streamer_in : {"thread", "loop"}
        The streamer in a thread of its own (as ``depthpilot run``) or as a task of
        the event loop.
    realtime_priority : int or None
        SCHED_FIFO priority of the streamer's thread and of libmavsdk's threads, as
        ``depthpilot run --realtime-priority``; None: time-shared (what
        ``streamer_in="loop"`` needs). Where the system refuses, ``realtime_refused``
        says why and the numbers are time-shared ones.
    """
    from app.launch import planner_placement

    step_in = planner_placement(step_in)
    from app.runtime.streamer import jitter_summary

    if streamer_in not in ("thread", "loop"):
        raise DepthpilotError(f"streamer_in must be 'thread' or 'loop', not {streamer_in!r}")
    if streamer_in == "loop" and realtime_priority is not None:
        raise DepthpilotError(
            "a real-time priority is the streamer thread's: with streamer_in='loop' pass realtime_priority=None"
        )
    if streamer_in == "thread" and spin_s > 0:
        raise DepthpilotError("spin applies to the event-loop streamer (streamer_in='loop')")

    duration_s = 5.0 if quick else 20.0
    t_s_s = 0.02
    udp_port = _free_port(socket.SOCK_DGRAM)
    depth_url = f"tcp://127.0.0.1:{_free_port(socket.SOCK_STREAM)}"
    floor = machine_floor(2.0 if quick else 5.0, t_s_s)
    old_interval = sys.getswitchinterval()
    receiver = _spawn(["receiver", "--port", str(udp_port)])
    camera = None
    try:
        camera = _spawn(["camera", "--url", depth_url])
        sys.setswitchinterval(switch_interval_s)
        flown = asyncio.run(
            _fly(
                f"udpin://127.0.0.1:{udp_port}", depth_url, duration_s, t_s_s, spin_s, plan, step_in,
                streamer_in == "thread", realtime_priority,
            )
        )
    finally:
        sys.setswitchinterval(old_interval)
        if camera is not None:
            camera.terminate()
            camera.wait(timeout=10)
        out, _ = receiver.communicate(input="", timeout=30)
    got = json.loads(out.strip().splitlines()[-1])
    t_all = np.asarray(got["t_s"], dtype=float)
    if t_all.size < 10:
        raise DepthpilotError(f"the receiver heard only {t_all.size} setpoints")
    distinct = distinct_setpoints(t_all, np.asarray(got["sp"], dtype=float).reshape(t_all.size, -1))
    t_rx = t_all[distinct]
    rx = jitter_summary(t_rx, t_s_s)
    rx_all = jitter_summary(t_all, t_s_s)
    send = flown.pop("send")
    target_ok = rx["period_jitter_p99_ms"] <= 2.0 and rx["max_gap_ms"] <= 3 * t_s_s * 1e3
    return {
        "t_s_ms": t_s_s * 1e3,
        "duration_s": duration_s,
        "period_jitter_p50_ms": rx["period_jitter_p50_ms"],
        "period_jitter_p99_ms": rx["period_jitter_p99_ms"],
        "period_jitter_max_ms": rx["period_jitter_max_ms"],
        "max_gap_ms": rx["max_gap_ms"],
        "mean_period_ms": rx["mean_period_ms"],
        "received": int(t_all.size),
        "distinct": int(t_rx.size),
        "wire_copies": int(t_all.size - t_rx.size),
        "every_datagram_jitter_p99_ms": rx_all["period_jitter_p99_ms"],
        "every_datagram_max_gap_ms": rx_all["max_gap_ms"],
        "mavsdk_resends": int(t_rx.size) - int(flown["sent"]),
        "send_jitter_p50_ms": send["period_jitter_p50_ms"],
        "send_jitter_p99_ms": send["period_jitter_p99_ms"],
        "send_max_gap_ms": send["max_gap_ms"],
        "machine_sleep_jitter_p50_ms": floor["period_jitter_p50_ms"],
        "machine_sleep_jitter_p99_ms": floor["period_jitter_p99_ms"],
        "machine_sleep_max_gap_ms": floor["max_gap_ms"],
        # False: a bare sleep loop, before anything else starts, already misses the
        # target; the host (a loaded or virtualised one) stalls every thread alike
        "machine_allows_target": bool(floor["period_jitter_p99_ms"] <= 2.0),
        "switch_interval_ms": switch_interval_s * 1e3,
        "spin_ms": spin_s * 1e3,
        "planning": plan,
        "planner_in": step_in,
        **flown,
        "target": "jitter p99 <= 2 ms and max gap <= 3 T_s",
        "target_met": bool(target_ok),
    }


def main(argv: list[str] | None = None) -> int:
    """Entry of the helper processes (``receiver``, ``camera``) and of a bench run."""
    p = argparse.ArgumentParser(prog="python -m app.bench.stream")
    sub = p.add_subparsers(dest="what", required=True)
    r = sub.add_parser("receiver")
    r.add_argument("--port", type=int, required=True)
    c = sub.add_parser("camera")
    c.add_argument("--url", required=True)
    c.add_argument("--rate-hz", type=float, default=30.0)
    b = sub.add_parser("bench")
    b.add_argument("--quick", action="store_true")
    b.add_argument("--switch-interval-ms", type=float, default=0.5)
    b.add_argument("--spin-ms", type=float, default=0.0)
    b.add_argument("--no-plan", action="store_true")
    b.add_argument("--planner-in", choices=("auto", "process", "thread"), default="auto")
    b.add_argument("--streamer-in", choices=("thread", "loop"), default="thread")
    b.add_argument("--realtime-priority", type=int, default=DEFAULT_PRIORITY, help="0: time-shared")
    args = p.parse_args(argv)
    if args.what == "receiver":
        return receiver_main(args.port)
    if args.what == "camera":
        return camera_main(args.url, args.rate_hz)
    priority = None if args.streamer_in == "loop" else args.realtime_priority or None
    print(json.dumps(run(
        args.quick, args.switch_interval_ms * 1e-3, args.spin_ms * 1e-3, not args.no_plan, args.planner_in,
        args.streamer_in, priority,
    )))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
