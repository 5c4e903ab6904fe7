"""The simulator stepped on simulated time, without sockets, for fast sweeps.

The same :class:`~app.sim.dynamics.SimVehicle` (same step, same controller) that the
fake PX4 runs in real time behind MAVLink runs here, behind :class:`LockstepVehicle`,
a synchronous vehicle whose methods mirror the runtime's vehicle link (arm, takeoff,
offboard setpoints, hold, land, state). :func:`fly_lockstep` flies an obstacle-field
mission with a planner on rendered depth frames; :func:`px4_response_figures`
measures the tracking figures the controller is calibrated against.

Time: everything is simulated time, ``LockstepVehicle.t_s``; nothing here reads a
clock except :func:`fly_lockstep`, which measures its own wall time to report the
real-time factor.
"""

from __future__ import annotations

import math
import time
from collections import deque
from dataclasses import dataclass
from enum import Enum
from typing import Any

import numpy as np
from numpy.typing import ArrayLike, NDArray

from app.config import ObstacleFieldMission, VehicleConfig
from app.errors import VehicleError
from app.perception.camera import CameraModel, DepthFrame
from app.planning.trajectory import TrajectorySample
from app.sim.dynamics import Px4Params, QuadState, Setpoint, SimDivergedError, SimVehicle
from app.state import FlightMode, LandedState, VehicleState

__all__ = [
    "LockstepVehicle",
    "LazyDepthFrame",
    "FlightOutcome",
    "LockstepResult",
    "fly_lockstep",
    "make_planner",
    "px4_response_figures",
    "PX4_SITL_FIGURES",
]


# --------------------------------------------------------------------------- vehicle


class LazyDepthFrame(DepthFrame):
    """A :class:`DepthFrame` whose image is rendered when ``depth_m`` is first read.

    The pose and time of capture are fixed at construction, so the image is the one
    an eager render would give at that instant (the noise pattern aside: skipped
    frames draw no noise offset). A planner that returns early without looking at
    the image (its queue is far enough ahead) then costs no render: in lockstep
    sweeps that is most frames.

    Parameters
    ----------
    renderer : app.sim.camera.DepthRenderer
    stamp_s : float
        Capture time, seconds.
    R_WB : (3, 3) ndarray
        Body-to-world rotation at capture.
    p_WB_W : (3,) ndarray
        Body position at capture, metres.
    seq : int
    noise : bool
    """

    def __init__(
        self,
        renderer: Any,
        stamp_s: float,
        R_WB: NDArray[np.float64],
        p_WB_W: NDArray[np.float64],
        seq: int,
        noise: bool = True,
    ) -> None:
        object.__setattr__(self, "_renderer", renderer)
        object.__setattr__(self, "_noise", bool(noise))
        object.__setattr__(self, "_depth", None)
        object.__setattr__(self, "stamp_s", float(stamp_s))
        object.__setattr__(self, "R_WB", np.asarray(R_WB, dtype=float))
        object.__setattr__(self, "p_WB_W", np.asarray(p_WB_W, dtype=float))
        object.__setattr__(self, "camera", renderer.camera)
        object.__setattr__(self, "seq", int(seq))

    @property  # type: ignore[override]
    def depth_m(self) -> NDArray[np.float32]:  # noqa: D401
        """(H, W) float32 depth along the optical axis, metres (rendered on first read)."""
        if self._depth is None:
            object.__setattr__(self, "_depth", self._renderer.render(self.R_WB, self.p_WB_W, noise=self._noise))
        return self._depth  # type: ignore[return-value]

    @property
    def rendered(self) -> bool:
        """Whether the image has been rendered."""
        return self._depth is not None


class LockstepVehicle:
    """A simulated PX4 vehicle driven synchronously on simulated time.

    Mirrors the runtime vehicle link (arm, takeoff, start_offboard, send_setpoint,
    hold, land, disarm, state) without awaiting anything: the caller advances time
    with :meth:`step`. Modes follow PX4's rules in short: offboard needs a setpoint
    stream first, and falls back to hold when the stream stops for
    ``offboard_timeout_s`` (COM_OF_LOSS_T); land disarms once landed.

    Parameters
    ----------
    vehicle : VehicleConfig, optional
    params : Px4Params, optional
    p0_W : (3,) array_like
        Start position on the ground, metres, F_W.
    yaw0_rad : float
    dt_s : float
        Physics step (the same 4 ms the fake PX4 uses).
    renderer : app.sim.camera.DepthRenderer, optional
        Renders :meth:`frame` at the current true pose.
    offboard_timeout_s : float
        Setpoint-stream loss time after which offboard falls back to hold.
    """

    def __init__(
        self,
        vehicle: VehicleConfig | None = None,
        params: Px4Params | None = None,
        p0_W: ArrayLike = (0.0, 0.0, 0.0),
        yaw0_rad: float = 0.0,
        dt_s: float = 0.004,
        renderer: Any | None = None,
        offboard_timeout_s: float = 1.0,
    ) -> None:
        self.sim = SimVehicle(vehicle, params, p0_W=p0_W, yaw0_rad=yaw0_rad, dt_s=dt_s)
        self.renderer = renderer
        self.offboard_timeout_s = float(offboard_timeout_s)
        self.mode = FlightMode.READY
        self._armed = False
        self._sp: Setpoint | None = None
        self._offboard_sp: Setpoint | None = None
        self._offboard_sp_t_s = -math.inf
        self._takeoff_alt_m = 0.0
        self._takeoff_z_m = 0.0
        self._takeoff_ramp_z = 0.0
        self._takeoff_xy = (0.0, 0.0)
        self._takeoff_yaw = float(yaw0_rad)
        self._seq = 0

    # ------------------------------------------------------------------ observation

    @property
    def t_s(self) -> float:
        """Simulated time, seconds."""
        return self.sim.t_s

    @property
    def truth(self) -> QuadState:
        return self.sim.state

    @property
    def state(self) -> VehicleState:
        """Telemetry as the application sees it (true state, no estimator error)."""
        s = self.sim.state
        if self.sim.landed:
            landed = LandedState.ON_GROUND
        elif self.mode is FlightMode.TAKEOFF:
            landed = LandedState.TAKING_OFF
        elif self.mode is FlightMode.LAND:
            landed = LandedState.LANDING
        else:
            landed = LandedState.IN_AIR
        return VehicleState(
            stamp_s=s.t_s,
            p_W=s.p_W,
            v_W=s.v_W,
            R_WB=s.R_WB,
            armed=self._armed,
            flight_mode=self.mode,
            landed_state=landed,
            link_up=True,
        )

    def frame(self, noise: bool = True, lazy: bool = False) -> DepthFrame:
        """A depth frame captured at the current true pose (needs a renderer).

        Parameters
        ----------
        noise : bool
            Stereo noise and holes on.
        lazy : bool
            Render only when ``depth_m`` is first read (see :class:`LazyDepthFrame`).
        """
        if self.renderer is None:
            raise VehicleError("this lockstep vehicle has no depth renderer")
        s = self.sim.state
        self._seq += 1
        if lazy:
            return LazyDepthFrame(self.renderer, s.t_s, s.R_WB, s.p_W, self._seq, noise)
        return self.renderer.frame(s.R_WB, s.p_W, s.t_s, self._seq, noise=noise)


    # ------------------------------------------------------------------ commands

    def arm(self) -> None:
        if not self.sim.on_ground:
            raise VehicleError("arming denied: not landed")
        self._armed = True
        self.mode = FlightMode.HOLD
        self._sp = None

    def disarm(self) -> None:
        if not self.sim.landed and self._armed:
            raise VehicleError("disarming denied: vehicle is in the air")
        self._armed = False
        self.mode = FlightMode.READY
        self._sp = None

    def takeoff(self, altitude_m: float) -> None:
        """Climb at MPC_TKO_SPEED to ``altitude_m`` above the ground, then hold."""
        if not self._armed:
            raise VehicleError("takeoff denied: not armed")
        if not altitude_m > 0:
            raise VehicleError(f"takeoff altitude must be > 0, got {altitude_m}")
        s = self.sim.state
        self._takeoff_alt_m = float(altitude_m)
        self._takeoff_z_m = float(s.p_W[2])
        self._takeoff_ramp_z = float(s.p_W[2])
        self._takeoff_xy = (float(s.p_W[0]), float(s.p_W[1]))
        self._takeoff_yaw = s.yaw_rad
        self.mode = FlightMode.TAKEOFF

    def send_setpoint(self, p_W: ArrayLike, v_W: ArrayLike, a_W: ArrayLike, yaw_rad: float) -> None:
        """Stream one offboard setpoint (F_W; NaN components are not controlled)."""
        self._offboard_sp = Setpoint(p_W=p_W, v_W=v_W, a_W=a_W, yaw_rad=yaw_rad)
        self._offboard_sp_t_s = self.t_s

    def start_offboard(
        self,
        p_W: ArrayLike | None = None,
        v_W: ArrayLike | None = None,
        a_W: ArrayLike | None = None,
        yaw_rad: float = math.nan,
    ) -> None:
        """Switch to offboard, after sending the initial setpoint if one is given.

        PX4 denies offboard without a setpoint stream in the last
        ``offboard_timeout_s``.
        """
        if p_W is not None or v_W is not None or a_W is not None:
            nan3 = np.full(3, np.nan)
            self.send_setpoint(
                nan3 if p_W is None else p_W, nan3 if v_W is None else v_W, nan3 if a_W is None else a_W, yaw_rad
            )
        if not self._armed:
            raise VehicleError("offboard denied: not armed")
        if self.t_s - self._offboard_sp_t_s > self.offboard_timeout_s:
            raise VehicleError("offboard denied: no setpoint stream")
        self.mode = FlightMode.OFFBOARD

    def stop_offboard(self) -> None:
        """Leave offboard for hold at the current position."""
        self.hold()

    def hold(self) -> None:
        s = self.sim.state
        self._sp = Setpoint.position(s.p_W, yaw_rad=s.yaw_rad)
        self.mode = FlightMode.HOLD

    def land(self) -> None:
        s = self.sim.state
        self._sp = Setpoint(
            p_W=[s.p_W[0], s.p_W[1], math.nan],
            v_W=[math.nan, math.nan, -self.sim.params.MPC_LAND_SPEED],
            yaw_rad=s.yaw_rad,
        )
        self.mode = FlightMode.LAND

    # ------------------------------------------------------------------ time

    def step(self, duration_s: float | None = None) -> None:
        """Advance simulated time by ``duration_s`` (default: one physics step)."""
        n = 1 if duration_s is None else int(round(duration_s / self.sim.dt_s))
        for _ in range(n):
            self._step_once()

    def _step_once(self) -> None:
        sim = self.sim
        mode = self.mode
        if mode is FlightMode.OFFBOARD:
            if self.t_s - self._offboard_sp_t_s > self.offboard_timeout_s:
                self.hold()  # offboard loss failsafe
                sp = self._sp
            else:
                sp = self._offboard_sp
        elif mode is FlightMode.TAKEOFF:
            # a position setpoint climbing at MPC_TKO_SPEED, like PX4's takeoff ramp
            p = sim.params
            target = self._takeoff_z_m + self._takeoff_alt_m
            self._takeoff_ramp_z = min(self._takeoff_ramp_z + p.MPC_TKO_SPEED * sim.dt_s, target)
            climbing = self._takeoff_ramp_z < target
            x, y = self._takeoff_xy
            sp = Setpoint(
                p_W=[x, y, self._takeoff_ramp_z],
                v_W=[0.0, 0.0, p.MPC_TKO_SPEED if climbing else 0.0],
                yaw_rad=self._takeoff_yaw,
            )
            if not climbing and abs(sim.state.p_W[2] - target) < 0.1:
                self._sp = Setpoint.position([x, y, target], yaw_rad=self._takeoff_yaw)
                self.mode = FlightMode.HOLD
        elif mode is FlightMode.LAND:
            sp = self._sp
            if sim.landed:
                self._armed = False
                self.mode = FlightMode.READY
                sp = None
        else:
            sp = self._sp
        sim.step(sp, self._armed)


# --------------------------------------------------------------------------- flights


class _TruthMonitor:
    """Truth clearance of the body sphere along the flown path, cheap far from obstacles.

    The exact swept check (:meth:`World.segment_distance`, a golden-section search
    per primitive) costs milliseconds; the signed distance at a point costs tens of
    microseconds. The distance is 1-Lipschitz, so along a segment of length l between
    points at distances d_a and d_b it is at least (d_a + d_b - l) / 2: only when that
    bound comes within ``near_m`` of the body radius is the exact check run. The
    minimum clearance is then exact near obstacles and within l / 2 (a centimetre at
    1.5 m/s and 50 Hz) elsewhere.
    """

    def __init__(self, world: Any, body_radius_m: float, near_m: float = 0.3) -> None:
        self.world = world
        self.radius_m = float(body_radius_m)
        self.near_m = float(near_m)
        self.min_clearance_m = math.inf
        self._prev: NDArray[np.float64] | None = None
        self._prev_d = math.inf

    def update(self, p_W: NDArray[np.float64]) -> bool:
        """Take the next position (3,); True if the body touched something on the way."""
        d = self.world.distance(p_W)
        seg = d
        if self._prev is not None:
            length = float(np.linalg.norm(p_W - self._prev))
            if 0.5 * (self._prev_d + d - length) < self.radius_m + self.near_m:
                seg = self.world.segment_distance(self._prev, p_W)
        self._prev, self._prev_d = p_W, d
        clearance = min(d, seg) - self.radius_m
        self.min_clearance_m = min(self.min_clearance_m, clearance)
        return clearance < 0.0


class FlightOutcome(Enum):
    SUCCESS = "success"
    STUCK = "stuck"
    COLLISION = "collision"
    TIMEOUT = "timeout"
    DIVERGED = "diverged"


@dataclass(frozen=True)
class LockstepResult:
    """The record of one lockstep obstacle-field flight.

    Attributes
    ----------
    outcome : FlightOutcome
    flight_time_s : float
        Simulated time from the start of offboard to the end, seconds.
    path_length_m : float
        Length of the flown path (true positions at every T_s), metres.
    min_clearance_m : float
        Smallest distance from the body sphere to any obstacle, metres (< 0: contact).
    collisions : int
        Setpoint periods with the body sphere in contact.
    mode_switches : int
        Jumps of the planner's automaton.
    frames : int
        Depth frames captured (at the camera rate) and handed to the planner.
    frames_rendered : int
        Of those, the ones whose image the planner read (all, without lazy frames).
    wall_time_s : float
        Wall-clock time of the flight loop, seconds.
    realtime_factor : float
        Simulated over wall time.
    final_p_W : tuple of 3 floats
    tracking_rms_m, tracking_max_m : float
        RMS and largest distance from the true position to the setpoint sent at
        the same tick, over the ticks that streamed a queued sample, metres.
    """

    outcome: FlightOutcome
    flight_time_s: float
    path_length_m: float
    min_clearance_m: float
    collisions: int
    mode_switches: int
    frames: int
    frames_rendered: int
    wall_time_s: float
    realtime_factor: float
    final_p_W: tuple[float, float, float]
    tracking_rms_m: float = math.nan
    tracking_max_m: float = math.nan

    def as_dict(self) -> dict[str, Any]:
        d = {k: getattr(self, k) for k in self.__dataclass_fields__}
        d["outcome"] = self.outcome.value
        return d


def make_planner(mission: ObstacleFieldMission, camera: CameraModel) -> Any:
    """The mission's planner (hybrid or APF) for frames of ``camera``."""
    from app.planning import make_planner as _make

    return _make(mission.planner, camera, mission.vehicle.shield)
    from app.planning.hybrid import HybridPlanner

    return HybridPlanner(mission.planner, camera, mission.vehicle.shield)


def fly_lockstep(
    mission: ObstacleFieldMission,
    planner: Any | None = None,
    world: Any | None = None,
    camera_scale: float = 1.0,
    seed: int = 0,
    noise: bool = True,
    timeout_s: float | None = None,
    stop_on_collision: bool = True,
    lazy_frames: bool = True,
) -> LockstepResult:
    """Fly an obstacle-field mission in lockstep: take off, plan at the camera rate, stream at T_s.

    Parameters
    ----------
    mission : ObstacleFieldMission
    planner : app.planning.protocol.Planner, optional
        Any planner of the shared protocol; the mission's own (:func:`make_planner`,
        on the rendered camera) if None.
    world : app.sim.world.World, optional
        The truth world; built from ``mission.world`` (clear of start and goal) if None.
    camera_scale : float
        Render at this fraction of the configured resolution (0.5: 320x180).
    seed : int
        Seed of the depth noise.
    noise : bool
        Depth noise and holes on.
    timeout_s : float, optional
        Simulated flight time limit; ``mission.timeout_s`` if None.
    stop_on_collision : bool
        End the flight at the first truth collision.
    lazy_frames : bool
        Hand the planner :class:`LazyDepthFrame` s, rendered only if it reads them.

    Returns
    -------
    LockstepResult
    """
    from app.planning.loop import LoopModel, feedforward
    from app.planning.protocol import Goal, ModeSwitch, Outcome
    from app.runtime.streamer import brake_sample
    from app.sim.camera import DepthRenderer
    from app.sim.world import World

    goal = Goal.from_mission(mission)
    start = np.array(mission.start_W_m, dtype=float)
    if world is None:
        world = World.from_config(mission.world, start_W=start, goal_W=goal.p_W)
    cam_cfg = mission.vehicle.camera
    camera = CameraModel.from_config(cam_cfg)
    if camera_scale != 1.0:
        camera = camera.scaled(camera_scale)
    renderer = DepthRenderer(camera, world, cam_cfg, seed=seed)
    if planner is None:
        planner = make_planner(mission, camera)
    veh = LockstepVehicle(mission.vehicle, p0_W=(start[0], start[1], 0.0), renderer=renderer)

    # take off to the start altitude (not timed, not checked against the ground)
    veh.arm()
    veh.takeoff(float(start[2]))
    t_limit = veh.t_s + 30.0
    while veh.mode is FlightMode.TAKEOFF and veh.t_s < t_limit:
        veh.step(0.1)
    veh.step(1.0)

    t_s_s = mission.planner.t_s_s
    frame_period_s = 1.0 / cam_cfg.rate_hz
    limit_s = mission.timeout_s if timeout_s is None else float(timeout_s)
    dt = veh.sim.dt_s

    s0 = veh.state
    hold = TrajectorySample(s0.stamp_s, s0.p_W.copy(), np.zeros(3), np.zeros(3), s0.yaw_rad)
    veh.start_offboard(hold.p_W, hold.v_W, hold.a_W, hold.yaw_rad)
    pstate = planner.initial_state(s0, goal)
    queue: deque[TrajectorySample] = deque()
    send_a: deque[NDArray[np.float64]] = deque()
    brake_from: TrajectorySample | None = None
    a_max = mission.planner.limits.a_max_m_s2
    last_sent = hold
    a_sp = hold.a_W
    tracker = _TruthMonitor(world, mission.vehicle.body_radius_m)
    t0 = veh.t_s
    next_frame_t = t0
    next_tick_t = t0
    path = 0.0
    prev_p = s0.p_W.copy()
    collisions = 0
    switches = 0
    frames = 0
    rendered = 0
    outcome = FlightOutcome.TIMEOUT
    loop = LoopModel(drag_per_s=mission.planner.limits.drag_per_s)
    track_sq = 0.0
    track_n = 0
    track_max = 0.0
    eps = 0.5 * dt
    arrived = False  # the planner reached the goal: the queue (checked) is flown out
    wall0 = time.perf_counter()
    try:
        while veh.t_s - t0 < limit_s - eps:
            now = veh.t_s
            if now >= next_frame_t - eps and not arrived:
                # a depth frame at the camera rate, and one planning cycle on it
                next_frame_t += frame_period_s
                vs = veh.state
                frame = veh.frame(noise=noise, lazy=lazy_frames)
                frames += 1
                queue_end = queue[-1] if queue else None
                pstate, patch, events = planner.step(pstate, vs, frame, queue_end)
                rendered += not lazy_frames or frame.rendered  # type: ignore[attr-defined]
                switches += sum(isinstance(e, ModeSwitch) for e in events)
                if patch is not None:
                    # the queue holds the plan (the next patch starts from its end);
                    # the streamer sends each sample with its feed-forward
                    a_send = feedforward(patch, loop, mission.planner.limits.j_max_m_s3).a_W if mission.lag_compensation else patch.a_W
                    # as the runtime queue: a patch replaces what was queued from its start on
                    while queue and queue[-1].t_s >= float(patch.t_s[0]) - eps:
                        queue.pop()
                        send_a.pop()
                    for i in range(len(patch)):
                        queue.append(patch.sample(i))
                        send_a.append(a_send[i])
                if pstate.outcome is Outcome.SUCCESS:
                    # the planned state is at the goal; the vehicle gets there when
                    # the queue has been flown (collisions on the way still count)
                    outcome = FlightOutcome.SUCCESS
                    arrived = True
                if pstate.outcome is Outcome.STUCK:
                    outcome = FlightOutcome.STUCK
                    break
            if now >= next_tick_t - eps:
                next_tick_t += t_s_s
                # the streamer: one queued sample per T_s; when the queue runs dry, the
                # runtime streamer's brake from the last sample sent, to a hold
                streamed = bool(queue)
                if queue:
                    last_sent = queue.popleft()
                    a_sp = send_a.popleft()
                    brake_from = None
                else:
                    if brake_from is None:
                        brake_from = last_sent
                    last_sent = brake_sample(brake_from, now, a_max)
                    a_sp = last_sent.a_W
                veh.send_setpoint(last_sent.p_W, last_sent.v_W, a_sp, last_sent.yaw_rad)
                # truth: path length and clearance of the body sphere, swept per T_s
                p_now = np.array(veh.sim._p)
                path += float(np.linalg.norm(p_now - prev_p))
                prev_p = p_now
                if streamed:
                    err = float(np.linalg.norm(p_now - last_sent.p_W))
                    track_sq += err * err
                    track_n += 1
                    track_max = max(track_max, err)
                if tracker.update(p_now):
                    collisions += 1
                    if stop_on_collision:
                        outcome = FlightOutcome.COLLISION
                        break
                if arrived and not queue:
                    break
            # (once arrived, no more frames: only the ticks that fly the queue out)
            t_next = min(next_tick_t if arrived else min(next_frame_t, next_tick_t), t0 + limit_s)
            veh.step(max(dt, round((t_next - veh.t_s) / dt) * dt))
    except SimDivergedError:
        outcome = FlightOutcome.DIVERGED
    wall = time.perf_counter() - wall0
    flight = veh.t_s - t0
    return LockstepResult(
        outcome=outcome,
        flight_time_s=flight,
        path_length_m=path,
        min_clearance_m=float(tracker.min_clearance_m),
        collisions=collisions,
        mode_switches=switches,
        frames=frames,
        frames_rendered=rendered,
        wall_time_s=wall,
        realtime_factor=flight / wall if wall > 0 else math.inf,
        final_p_W=(float(prev_p[0]), float(prev_p[1]), float(prev_p[2])),
        tracking_rms_m=math.sqrt(track_sq / track_n) if track_n else math.nan,
        tracking_max_m=track_max if track_n else math.nan,
    )


# --------------------------------------------------------------------------- PX4 response

# Measured on a real PX4 v1.16 SITL (SIH physics) on its offboard link: (low, high).
PX4_SITL_FIGURES: dict[str, tuple[float, float]] = {
    "velocity_step_speed_at_6s_m_s": (0.90, 0.90),
    "line_lag_at_2s_m": (0.92, 1.00),
    "line_lag_at_8s_m": (0.18, 0.23),
    "line_peak_speed_m_s": (1.86, 1.89),
    "figure_eight_pva_rmse_m": (0.55, 0.57),
    "figure_eight_pva_max_m": (1.13, 1.13),
    "figure_eight_p_rmse_m": (1.45, 1.57),
    "figure_eight_best_shift_s": (0.5, 0.6),
}


def _hovering(vehicle: VehicleConfig | None, params: Px4Params | None, alt_m: float, **kw: Any) -> SimVehicle:
    sim = SimVehicle(vehicle, params, **kw)
    sim.advance(8.0, Setpoint.position([0.0, 0.0, alt_m], yaw_rad=0.0), True)
    return sim


def _stream(sim: SimVehicle, setpoint_at: Any, duration_s: float, rate_hz: float = 50.0) -> NDArray[np.float64]:
    """Send ``setpoint_at(t)`` at ``rate_hz`` (zero-order hold); rows (t, p_W, v_W) every step."""
    n = int(round(duration_s * rate_hz))
    sub = int(round(1.0 / rate_hz / sim.dt_s))
    out = np.empty((n * sub, 7))
    t0 = sim.t_s
    k = 0
    for i in range(n):
        sp = setpoint_at(i / rate_hz)
        for _ in range(sub):
            sim.step(sp, True)
            out[k, 0] = sim.t_s - t0
            out[k, 1:4] = sim._p
            out[k, 4:7] = sim._v
            k += 1
    return out


def px4_response_figures(
    vehicle: VehicleConfig | None = None, params: Px4Params | None = None, **sim_kw: Any
) -> dict[str, float]:
    """Fly PX4's calibration manoeuvres in lockstep and measure the figures of :data:`PX4_SITL_FIGURES`.

    The manoeuvres, from a hover at MIS_TAKEOFF_ALT, setpoints at 50 Hz:

    * a 1 m/s velocity setpoint (altitude held): the speed after 6 s;
    * a line at 1.5 m/s, position + velocity: lag behind the reference after 2 s and
      8 s, peak speed;
    * the 6 m x 3 m figure eight of 17.8 s (x = 3 sin(w t), y = 1.5 sin(2 w t)) after a
      3 s hover, p+v+a and position only: RMSE and maximum of the position error over
      one lap, and the time shift of the reference that minimises the RMSE (p+v+a).

    Returns
    -------
    dict
        Keys of :data:`PX4_SITL_FIGURES`, simulated values.
    """
    p = params if params is not None else Px4Params()
    alt = p.MIS_TAKEOFF_ALT
    r: dict[str, float] = {}

    sim = _hovering(vehicle, p, alt, **sim_kw)
    vel = Setpoint(p_W=[math.nan, math.nan, alt], v_W=[1.0, 0.0, math.nan], yaw_rad=0.0)
    d = _stream(sim, lambda t: vel, 6.0)
    r["velocity_step_speed_at_6s_m_s"] = float(d[-1, 4])

    sim = _hovering(vehicle, p, alt, **sim_kw)
    d = _stream(sim, lambda t: Setpoint.pva([1.5 * t, 0.0, alt], [1.5, 0.0, 0.0], None, 0.0), 8.0)
    t = d[:, 0]
    t_ref = np.floor((t - 1e-9) * 50.0) / 50.0  # the reference sample in force
    lag = 1.5 * t_ref - d[:, 1]
    r["line_lag_at_2s_m"] = float(np.interp(2.0, t, lag))
    r["line_lag_at_8s_m"] = float(lag[-1])
    r["line_peak_speed_m_s"] = float(np.hypot(d[:, 4], d[:, 5]).max())

    period, ax, ay = 17.8, 3.0, 1.5
    w = 2.0 * math.pi / period

    def eight(t: float, feed: str) -> Setpoint:
        s1, c1, s2, c2 = math.sin(w * t), math.cos(w * t), math.sin(2 * w * t), math.cos(2 * w * t)
        pos = [ax * s1, ay * s2, alt]
        if feed == "p":
            return Setpoint.position(pos, 0.0)
        return Setpoint.pva(pos, [ax * w * c1, 2 * ay * w * c2, 0.0], [-ax * w * w * s1, -4 * ay * w * w * s2, 0.0], 0.0)

    for feed in ("pva", "p"):
        sim = _hovering(vehicle, p, alt, **sim_kw)
        sim.advance(3.0, Setpoint.position([0.0, 0.0, alt], 0.0), True)
        d = _stream(sim, lambda t: eight(t, feed), period)
        t = d[:, 0]
        t_ref = np.floor((t - 1e-9) * 50.0) / 50.0
        err = np.hypot(ax * np.sin(w * t_ref) - d[:, 1], ay * np.sin(2 * w * t_ref) - d[:, 2])
        r[f"figure_eight_{feed}_rmse_m"] = float(np.sqrt(np.mean(err**2)))
        r[f"figure_eight_{feed}_max_m"] = float(err.max())
        if feed == "pva":
            best = (math.inf, 0.0)
            for shift in np.arange(0.0, 1.5, 0.02):
                m = t > shift
                ts = t[m] - shift
                e2 = (ax * np.sin(w * ts) - d[m, 1]) ** 2 + (ay * np.sin(2 * w * ts) - d[m, 2]) ** 2
                rmse = float(np.sqrt(np.mean(e2)))
                if rmse < best[0]:
                    best = (rmse, float(shift))
            r["figure_eight_best_shift_s"] = best[1]
    r.pop("figure_eight_p_max_m", None)
    return r
