"""The simulator process: real-time physics + fake PX4 + depth camera, as one peer.

``depthpilot sim`` (or ``python -m app.sim``) runs it standalone, the way PX4 SITL and
Gazebo run for real projects: MAVLink over UDP (default ``udpout://127.0.0.1:14540``,
PX4 SITL's offboard link, so MAVSDK's ``udpin://0.0.0.0:14540`` finds it) and depth
frames on a ZMQ PUB socket (default ``tcp://127.0.0.1:5600``).

Two threads: the physics/MAVLink loop (250 Hz on drift-free deadlines: the physics
is stepped up to the clock each wake-up, so a late wake-up costs latency, not time)
and the camera (renders the newest pose at its rate and publishes it after the
configured capture latency). Depth stamps are CLOCK_MONOTONIC seconds at capture:
the same clock as ``time.monotonic()`` of any process on the same host.

Truth: every physics tick the body sphere is checked against the world (segment by
segment, so nothing tunnels); collisions are sent as STATUSTEXT (CRITICAL) and
counted, and the minimum clearance is kept. The status, including these, is written
as JSON to ``--status FILE`` every second and once more on exit (see
docs/simulator.md for the keys). ``depthpilot run`` reads it at the end of a run.

The ready line, printed once both sockets are up, is one line on stdout::

    depthpilot-sim ready {"mavlink": "udpout://127.0.0.1:14540", "depth": "tcp://127.0.0.1:5600", ...}

SIGTERM and SIGINT end the process cleanly (status written, sockets closed, exit 0).

Camera-only mode (:func:`run_camera_only`) follows a real autopilot's pose over
MAVLink (LOCAL_POSITION_NED + ATTITUDE_QUATERNION, e.g. PX4 SITL with SIH on its
ground-station link) and publishes depth frames of the world for it.
"""

from __future__ import annotations

import json
import math
import os
import select
import signal
import sys
import threading
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import numpy as np
from numpy.typing import NDArray
from pymavlink.dialects.v20 import common as mavlink
from scipy.spatial.transform import Rotation

from app.config import VehicleConfig, WorldConfig
from app.errors import UsageError
from app.perception.camera import CameraModel
from app.sim.camera import DepthPublisher, DepthRenderer
from app.sim.fake_px4 import FakePx4, Home, MavlinkUdp, parse_udp_url
from app.sim.faults import FaultConfig, LinkFaults
from app.sim.world import ClearanceTracker, World

__all__ = ["SimOptions", "SimServer", "run_sim", "run_camera_only", "READY_PREFIX"]

READY_PREFIX = "depthpilot-sim ready "
DEFAULT_DEPTH_URL = "tcp://127.0.0.1:5600"
# arming is rejected this long after boot, as PX4 v1.16 SITL does for about 4-5 s
DEFAULT_BOOT_DELAY_S = 4.5
_T = np.diag([1.0, -1.0, -1.0])
# a pose stream not heard from for this long is asked for again, seconds
POSE_STALE_S = 0.25


@dataclass(frozen=True)
class SimOptions:
    """Everything the simulator process needs, with explicit ports.

    Attributes
    ----------
    mavlink_url : str
        ``udpout://HOST:PORT`` (send to the client, PX4 SITL style) or ``udpin://HOST:PORT``.
    depth_url : str or None
        ZMQ PUB bind address of the depth camera; None runs without a camera.
    world, vehicle : WorldConfig, VehicleConfig
    p0_W : (3,) tuple
        Spawn (home) position in F_W, metres.
    yaw0_rad : float
    params : dict
        PX4 parameter overrides at boot.
    faults : FaultConfig
    boot_delay_s : float
        Arming is rejected this long after boot (PX4 SITL: about 4-5 s).
    status_path : Path or None
        JSON status file, rewritten every second and on exit.
    depth_encoding : {"32FC1", "16UC1"}
    seed : int
        Seed of the camera noise.
    dt_s : float
        Physics step, seconds.
    world_start_W, world_goal_W : (3,) tuple or None
        Start and goal of a mission: random fields keep clear of them, exactly as in
        lockstep (``World.from_config``).
    """

    mavlink_url: str = "udpout://127.0.0.1:14540"
    depth_url: str | None = DEFAULT_DEPTH_URL
    world: WorldConfig = WorldConfig()
    vehicle: VehicleConfig = VehicleConfig()
    p0_W: tuple[float, float, float] = (0.0, 0.0, 0.0)
    yaw0_rad: float = 0.0
    params: dict[str, float] = field(default_factory=dict)
    faults: FaultConfig = FaultConfig()
    boot_delay_s: float = DEFAULT_BOOT_DELAY_S
    status_path: Path | None = None
    depth_encoding: Literal["32FC1", "16UC1"] = "32FC1"
    seed: int = 0
    dt_s: float = 0.004
    world_start_W: tuple[float, float, float] | None = None
    world_goal_W: tuple[float, float, float] | None = None


@dataclass
class _Truth:
    """Truth collision bookkeeping of one run."""

    collisions: int = 0
    in_collision: bool = False
    events: list[dict[str, Any]] = field(default_factory=list)


class SimServer:
    """The simulator: construct, then :meth:`run` (blocking) or :meth:`start` (thread).

    Parameters
    ----------
    opts : SimOptions
    """

    def __init__(self, opts: SimOptions) -> None:
        self.opts = opts
        self.stop_event = threading.Event()
        self.link_faults = LinkFaults(opts.faults)
        self.link = MavlinkUdp(opts.mavlink_url, self.link_faults)
        self.px4 = FakePx4(
            opts.vehicle,
            self.link,
            params=opts.params,
            faults=opts.faults,
            p0_W=opts.p0_W,
            yaw0_rad=opts.yaw0_rad,
            boot_delay_s=opts.boot_delay_s,
            home=Home(),
            dt_s=opts.dt_s,
        )
        self.world = World.from_config(opts.world, start_W=opts.world_start_W, goal_W=opts.world_goal_W)
        self.tracker = ClearanceTracker(self.world, opts.vehicle.body_radius_m, include_ground=False)
        self.truth = _Truth()
        self.publisher: DepthPublisher | None = None
        self.renderer: DepthRenderer | None = None
        if opts.depth_url is not None:
            camera = CameraModel.from_config(opts.vehicle.camera)
            self.renderer = DepthRenderer(camera, self.world, opts.vehicle.camera, seed=opts.seed)
            self.publisher = DepthPublisher(opts.depth_url, opts.depth_encoding)
        self.frames_published = 0
        self.frames_dropped = 0
        self.max_lag_s = 0.0
        self._pose: tuple[float, NDArray[np.float64], NDArray[np.float64]] | None = None
        self._threads: list[threading.Thread] = []
        self._last_status_s = -math.inf
        self._closed = False

    # ------------------------------------------------------------------ lifecycle

    def ready_line(self) -> str:
        info = {
            "mavlink": self.opts.mavlink_url,
            "depth": self.opts.depth_url,
            "status": str(self.opts.status_path) if self.opts.status_path else None,
            "pid": os.getpid(),
        }
        return READY_PREFIX + json.dumps(info)

    def start(self) -> "SimServer":
        """Run the loops in background threads; returns self."""
        t = threading.Thread(target=self.run, name="sim-loop", daemon=True)
        t.start()
        self._threads.append(t)
        return self

    def stop(self, timeout_s: float = 5.0) -> None:
        """Stop the loops, write the final status, close the sockets."""
        self.stop_event.set()
        for t in self._threads:
            t.join(timeout_s)
        self._close()

    def run(self) -> None:
        """The physics/MAVLink loop, until :attr:`stop_event` is set; starts the camera."""
        cam: threading.Thread | None = None
        if self.renderer is not None:
            cam = threading.Thread(target=self._camera_loop, name="sim-camera", daemon=True)
            cam.start()
        px4 = self.px4
        try:
            while not self.stop_event.is_set():
                px4.tick()
                st = px4.sim.state
                self._pose = (time.monotonic(), np.array(st.R_WB), np.array(st.p_W))
                self._check_truth(px4.t_phys_s, st.p_W)
                now = px4.now_s()
                self.max_lag_s = max(self.max_lag_s, now - px4.next_deadline_s()) if px4.t_phys_s > 1.0 else 0.0
                if now - self._last_status_s >= 1.0:
                    self._last_status_s = now
                    self.write_status(running=True)
                wait = px4.next_deadline_s() - px4.now_s()
                if wait > 0:
                    select.select([self.link], [], [], wait)
        finally:
            self.stop_event.set()
            if cam is not None:
                cam.join(2.0)
            self.write_status(running=False)

    def _close(self) -> None:
        if self._closed:
            return
        self._closed = True
        self.link.close()
        if self.publisher is not None:
            self.publisher.close()

    def set_faults(self, faults: FaultConfig) -> None:
        """Change the injected faults while running (times stay boot-relative)."""
        self.link_faults.cfg = faults
        self.px4.faults = faults

    # ------------------------------------------------------------------ truth

    def _check_truth(self, t_s: float, p_W: NDArray[np.float64]) -> None:
        event = self.tracker.update(t_s, p_W)
        if event is not None and not self.truth.in_collision:
            self.truth.collisions += 1
            record = {"t_s": round(event.t_s, 3), "p_W": [round(c, 3) for c in event.p_W]}
            self.truth.events.append(record)
            x, y, z = event.p_W
            self.px4._log(t_s, f"Collision at {x:.1f} {y:.1f} {z:.1f} (truth)", mavlink.MAV_SEVERITY_CRITICAL)
        self.truth.in_collision = event is not None

    # ------------------------------------------------------------------ camera

    def _camera_loop(self) -> None:
        assert self.renderer is not None and self.publisher is not None
        period = self.renderer.period_s
        latency = self.opts.vehicle.camera.latency_s
        seq = 0
        next_t = time.monotonic()
        while not self.stop_event.is_set():
            now = time.monotonic()
            if now < next_t:
                self.stop_event.wait(next_t - now)
                continue
            next_t += period
            if next_t < now:  # rendering fell behind: skip, do not burst
                next_t = now + period
            pose = self._pose
            if pose is None or self.px4.faults.depth_lost(self.px4.now_s()):
                continue  # no pose yet, or an injected depth loss: nothing published
            stamp, R_WB, p_W = pose
            frame = self.renderer.frame(R_WB, p_W, stamp_s=stamp, seq=seq)
            seq += 1
            delay = stamp + latency - time.monotonic()
            if delay > 0:
                self.stop_event.wait(delay)
            if self.publisher.publish(frame):
                self.frames_published += 1
            else:
                self.frames_dropped += 1

    # ------------------------------------------------------------------ status

    def status(self, running: bool = True) -> dict[str, Any]:
        """The JSON-able status of the run (see docs/simulator.md)."""
        px4 = self.px4
        st = px4.sim.state
        clearance = self.tracker.min_clearance_m
        return {
            "running": running,
            "t_s": round(px4.t_phys_s, 3),
            "armed": px4.armed,
            "mode": px4.mode.flight_mode.value,
            "p_W": [round(float(c), 3) for c in st.p_W],
            "collisions": self.truth.collisions,
            "collision_events": self.truth.events[-20:],
            "min_clearance_m": None if not math.isfinite(clearance) else round(clearance, 3),
            "frames_published": self.frames_published,
            "frames_dropped": self.frames_dropped,
            "max_loop_lag_s": round(self.max_lag_s, 4),
            "mavlink": {
                "sent": self.link.sent,
                "received": self.link.received,
                "dropped_out": self.link_faults.dropped["out"],
                "dropped_in": self.link_faults.dropped["in"],
            },
            "events": [{"t_s": round(t, 3), "text": text} for t, text in px4.events[-50:]],
        }

    def write_status(self, running: bool = True) -> None:
        path = self.opts.status_path
        if path is None:
            return
        tmp = path.with_name(path.name + ".tmp")
        tmp.write_text(json.dumps(self.status(running), indent=1))
        os.replace(tmp, path)


# --------------------------------------------------------------------------- entry points


def run_sim(opts: SimOptions) -> int:
    """Run the simulator in this process until SIGTERM/SIGINT; return the exit code."""
    server = SimServer(opts)
    stop = server.stop_event

    def _on_signal(signum: int, _frame: Any) -> None:
        stop.set()

    old = {s: signal.signal(s, _on_signal) for s in (signal.SIGTERM, signal.SIGINT)}
    try:
        print(server.ready_line(), flush=True)
        server.run()
    finally:
        for s, h in old.items():
            signal.signal(s, h)
        server._close()
    return 0


def run_camera_only(
    mavlink_url: str,
    world: WorldConfig,
    depth_url: str,
    vehicle: VehicleConfig = VehicleConfig(),
    status_path: Path | None = None,
    depth_encoding: Literal["32FC1", "16UC1"] = "32FC1",
    seed: int = 0,
    stop_event: threading.Event | None = None,
    install_signals: bool = True,
    world_start_W: tuple[float, float, float] | None = None,
    world_goal_W: tuple[float, float, float] | None = None,
) -> int:
    """Follow a real autopilot's pose over MAVLink and publish depth frames of ``world``.

    The pose is LOCAL_POSITION_NED + ATTITUDE_QUATERNION from system 1 component 1,
    turned into F_W (x = north, y = -east, z = -down); their rates are asked for at
    50 Hz with SET_MESSAGE_INTERVAL at its heartbeat, and again at its heartbeats while
    either has not been heard for POSE_STALE_S. Frames are stamped with the local CLOCK_MONOTONIC
    at the newest pose. Runs until ``stop_event`` (or SIGTERM/SIGINT).

    Parameters
    ----------
    mavlink_url : str
        ``udpin://0.0.0.0:14550`` for PX4 SITL's ground-station link, or
        ``udpout://HOST:PORT`` toward an autopilot that answers the sender.
    world : WorldConfig
    depth_url : str
        ZMQ PUB bind address.
    world_start_W, world_goal_W : (3,) tuple, optional
        A mission's start and goal (random fields keep clear of them).
    """
    parse_udp_url(mavlink_url)
    stop = stop_event or threading.Event()
    old: dict[int, Any] = {}
    if install_signals:
        old = {s: signal.signal(s, lambda *_: stop.set()) for s in (signal.SIGTERM, signal.SIGINT)}
    link = MavlinkUdp(mavlink_url, LinkFaults(FaultConfig()), system_id=255, component_id=100)
    geometry = World.from_config(world, start_W=world_start_W, goal_W=world_goal_W)
    renderer = DepthRenderer(CameraModel.from_config(vehicle.camera), geometry, vehicle.camera, seed=seed)
    publisher = DepthPublisher(depth_url, depth_encoding)
    tracker = ClearanceTracker(geometry, vehicle.body_radius_m, include_ground=False)
    p_W: NDArray[np.float64] | None = None
    R_WB: NDArray[np.float64] | None = None
    stamp = 0.0
    seq = 0
    published = 0
    next_frame = time.monotonic()
    next_beat = 0.0
    t0 = time.monotonic()
    # the pose streams are asked for at the autopilot's heartbeat, and again (at most
    # once a second) while either is not flowing: a request or its answer may be
    # lost, and an autopilot that restarts forgets it (PX4 sends neither stream at
    # 50 Hz on its own)
    next_ask = 0.0
    last_pose = {"LOCAL_POSITION_NED": -math.inf, "ATTITUDE_QUATERNION": -math.inf}
    try:
        print(READY_PREFIX + json.dumps({"mode": "camera", "mavlink": mavlink_url, "depth": depth_url}), flush=True)
        while not stop.is_set():
            now = time.monotonic()
            t = now - t0
            if now >= next_beat:
                next_beat = now + 1.0
                link.send(mavlink.MAVLink_heartbeat_message(
                    mavlink.MAV_TYPE_CAMERA, mavlink.MAV_AUTOPILOT_INVALID, 0, 0, mavlink.MAV_STATE_ACTIVE, 3), t)
            for msg in link.poll(t):
                if msg.get_srcSystem() != 1 or msg.get_srcComponent() != 1:
                    continue
                kind = msg.get_type()
                if kind in last_pose:
                    last_pose[kind] = now
                if kind == "HEARTBEAT" and now >= next_ask and min(last_pose.values()) < now - POSE_STALE_S:
                    next_ask = now + 1.0
                    for msg_id in (mavlink.MAVLINK_MSG_ID_LOCAL_POSITION_NED, mavlink.MAVLINK_MSG_ID_ATTITUDE_QUATERNION):
                        link.send(mavlink.MAVLink_command_long_message(
                            1, 1, mavlink.MAV_CMD_SET_MESSAGE_INTERVAL, 0, msg_id, 20000, 0, 0, 0, 0, 0), t)
                elif kind == "LOCAL_POSITION_NED":
                    p_W = _T @ np.array([msg.x, msg.y, msg.z])
                    stamp = now
                    tracker.update(t, p_W)
                elif kind == "ATTITUDE_QUATERNION":
                    R_ned_frd = Rotation.from_quat([msg.q2, msg.q3, msg.q4, msg.q1]).as_matrix()
                    R_WB = _T @ R_ned_frd @ _T
            if now >= next_frame:
                next_frame = max(next_frame + renderer.period_s, now)
                if p_W is not None and R_WB is not None:
                    if publisher.publish(renderer.frame(R_WB, p_W, stamp_s=stamp, seq=seq)):
                        published += 1
                    seq += 1
            select.select([link], [], [], max(0.0, min(next_frame, next_beat) - time.monotonic()))
    finally:
        if status_path is not None:
            clearance = tracker.min_clearance_m
            status_path.write_text(json.dumps({
                "running": False, "mode": "camera", "frames_published": published,
                "min_clearance_m": None if not math.isfinite(clearance) else round(clearance, 3),
                "collision": tracker.first_collision is not None,
            }))
        for s, h in old.items():
            signal.signal(s, h)
        link.close()
        publisher.close()
    return 0


def main(argv: list[str] | None = None) -> int:
    """``python -m app.sim [camera] ...``: the ``depthpilot sim`` command."""
    from app.cli import main as cli_main

    return cli_main(["sim", *(sys.argv[1:] if argv is None else argv)])


def check_boot_delay(seconds: float) -> None:
    """Raise UsageError unless ``seconds`` is a ``--boot-delay`` the simulator takes (0 to 600 s)."""
    if not (math.isfinite(seconds) and 0.0 <= seconds <= 600.0):
        raise UsageError(f"--boot-delay must be 0 to 600 s, got {seconds:g}")


def options_from_args(args: Any) -> SimOptions:
    """SimOptions from the parsed ``depthpilot sim`` arguments (see app/cli.py)."""
    from app.config import ObstacleFieldMission, load_mission, load_world, load_yaml
    from app.sim.faults import load_faults, parse_fault_args

    world = WorldConfig()
    vehicle = VehicleConfig()
    p0 = (0.0, 0.0, 0.0)
    start_W: tuple[float, float, float] | None = None
    goal_W: tuple[float, float, float] | None = None
    if args.world is not None:
        data, _ = load_yaml(args.world)
        if isinstance(data, dict) and "mission" in data:
            m = load_mission(args.world)
            world, vehicle = m.world, m.vehicle
            if isinstance(m, ObstacleFieldMission):
                start_W = tuple(float(c) for c in m.start_W_m)  # type: ignore[assignment]
                goal_W = (float(m.goal_x_m), float(m.goal_y_m), float(m.cruise_altitude_m))
                p0 = (start_W[0], start_W[1], 0.0)  # type: ignore[index]
        else:
            world = load_world(args.world)
    faults = load_faults(args.faults) if getattr(args, "faults", None) else FaultConfig()
    faults = parse_fault_args(getattr(args, "fault", None) or [], faults)
    params: dict[str, float] = {}
    for item in getattr(args, "param", None) or []:
        name, sep, value = item.partition("=")
        try:
            if not sep:
                raise ValueError
            number = float(value)
        except ValueError:
            raise UsageError(f"--param {item!r}: expected NAME=VALUE") from None
        if name.strip() in params:
            raise UsageError(f"--param {name.strip()}: given twice ({params[name.strip()]:g}, then {number:g})")
        params[name.strip()] = number
    if args.depth is not None and not args.depth.strip():
        raise UsageError("--depth: the address is empty")
    if getattr(args, "no_camera", False) and args.depth is not None:
        raise UsageError("--depth with --no-camera: there is no camera to publish its frames")
    depth = None if getattr(args, "no_camera", False) else (DEFAULT_DEPTH_URL if args.depth is None else args.depth)
    boot_delay_s = DEFAULT_BOOT_DELAY_S if args.boot_delay is None else args.boot_delay
    check_boot_delay(boot_delay_s)
    if args.seed < 0:
        raise UsageError(f"--seed must be >= 0, got {args.seed}")
    if args.status:
        _check_status_path(Path(args.status))
    return SimOptions(
        mavlink_url=args.mavlink or "udpout://127.0.0.1:14540",
        depth_url=depth,
        world=world,
        vehicle=vehicle,
        p0_W=p0,
        params=params,
        faults=faults,
        boot_delay_s=boot_delay_s,
        status_path=Path(args.status) if args.status else None,
        seed=args.seed,
        world_start_W=start_W,
        world_goal_W=goal_W,
    )


_STATUS_MAX_BYTES = 1 << 20  # a status is a few kB


def _check_status_path(path: Path) -> None:
    """UsageError unless ``path`` can take the status: in a directory, and new or an earlier status."""
    if not path.parent.is_dir():
        raise UsageError(f"--status {path}: {path.parent} is not a directory")
    if path.is_dir():
        raise UsageError(f"--status {path}: is a directory, not a file")
    if path.exists() or path.is_symlink():
        # the status is written beside it and renamed over it: a device or a pipe
        # (/dev/null) would be replaced by a file
        if path.is_symlink() or not path.is_file():
            raise UsageError(f"--status {path}: exists and is not a regular file; give a new file")
        # an earlier run's status is replaced; anything else is not the simulator's to overwrite
        try:
            with path.open("rb") as f:
                earlier = json.loads(f.read(_STATUS_MAX_BYTES + 1)) if path.stat().st_size <= _STATUS_MAX_BYTES else None
        except (OSError, UnicodeDecodeError, ValueError):
            earlier = None
        if not (isinstance(earlier, dict) and "running" in earlier and "min_clearance_m" in earlier):
            raise UsageError(f"--status {path}: exists and is not a simulator status; give a new file")


def sim_command(args: Any) -> int:
    """What ``depthpilot sim`` does: the full simulator, or ``camera`` only."""
    if getattr(args, "sim_mode", None) == "camera":
        if args.world is None:
            raise UsageError("depthpilot sim camera: --world FILE is required")
        given = {
            "--param": args.param,
            "--fault": args.fault,
            "--faults": args.faults,
            "--boot-delay": args.boot_delay is not None,
            "--no-camera": args.no_camera,
        }
        unused = [flag for flag, value in given.items() if value]
        if unused:
            raise UsageError(
                f"depthpilot sim camera: {', '.join(unused)} {'applies' if len(unused) == 1 else 'apply'} to the full simulator only"
                " (the camera follows a real autopilot)"
            )
        opts = options_from_args(args)
        assert opts.depth_url is not None  # (no --no-camera here)
        return run_camera_only(
            args.mavlink or "udpin://0.0.0.0:14550",
            opts.world,
            opts.depth_url,
            vehicle=opts.vehicle,
            status_path=opts.status_path,
            seed=args.seed,
            world_start_W=opts.world_start_W,
            world_goal_W=opts.world_goal_W,
        )
    opts = options_from_args(args)
    parse_udp_url(opts.mavlink_url)
    return run_sim(opts)
