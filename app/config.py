"""Typed, frozen, validated configuration: vehicle, camera, shield, planner, world, missions.

Everything a user may tune lives here, with its unit in its name, and is validated
once, at load. YAML is read with line tracking so that every error names the file,
the line and the field::

    depthpilot: missions/obstacle_field.yaml:14 planner.t_h_s: must be > t_safety_s

Frames: the application's world frame F_W has x toward the goal plane, y left, z up
(thesis frame). Body frame F_B: x forward, y left, z up.

The model defaults are the LoboDrone v2.0 of the thesis; ``config/vehicle.yaml``
restates them with their sources (a test keeps the two equal).
"""

from __future__ import annotations

import math
import re
from enum import Enum
from pathlib import Path
from typing import Annotated, Any, Literal, Union

import yaml
from pydantic import BaseModel, ConfigDict, Field, Strict, StrictBool, ValidationError, model_validator

from app.errors import ConfigError
from app.frames import G_M_S2

__all__ = [
    "CameraConfig",
    "ShieldConfig",
    "ShieldFacing",
    "VehicleConfig",
    "LqrConfig",
    "LimitsConfig",
    "EscapeConfig",
    "ApfConfig",
    "ArrivalConfig",
    "FlownConfig",
    "PlannerConfig",
    "PlannerKind",
    "AbortPolicy",
    "OperatorConfig",
    "BoxSpec",
    "CylinderSpec",
    "GateSpec",
    "RandomFieldSpec",
    "WorldConfig",
    "FigureEightMission",
    "SquareGatesMission",
    "ObstacleFieldMission",
    "MissionConfig",
    "FailsafeConfig",
    "load_yaml",
    "load_mission",
    "load_vehicle",
    "load_world",
    "check_file",
]

# numbers are numbers: a YAML `true` or "30" where a number belongs is an error,
# not 1.0 or 30 (Strict: an int is still taken where a float belongs)
_Float = Annotated[float, Strict()]
Vec3 = tuple[_Float, _Float, _Float]
PosFloat = Annotated[float, Strict(), Field(gt=0, allow_inf_nan=False)]
NonNegFloat = Annotated[float, Strict(), Field(ge=0, allow_inf_nan=False)]
FiniteFloat = Annotated[float, Strict(), Field(allow_inf_nan=False)]


class _Model(BaseModel):
    """Frozen, unknown keys rejected, NaN/inf rejected."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)


# --------------------------------------------------------------------------- vehicle


class CameraConfig(_Model):
    """Forward-facing depth camera (defaults: ZED mini / RealSense-like depth stream).

    The optical frame F_C follows the computer-vision convention: z along the optical
    axis, x right, y down in the image.
    """

    width_px: Annotated[int, Strict(), Field(ge=16, le=4096)] = 640
    height_px: Annotated[int, Strict(), Field(ge=16, le=4096)] = 360
    hfov_deg: Annotated[float, Strict(), Field(gt=10, lt=170)] = 90.0
    min_range_m: PosFloat = 0.1
    max_range_m: PosFloat = 12.0
    rate_hz: PosFloat = 30.0
    # camera origin in the body frame F_B (x forward, y left, z up), metres
    mount_p_B_m: Vec3 = (0.08, 0.0, 0.02)
    # positive pitches the optical axis up, about the body's y axis
    mount_pitch_deg: Annotated[float, Strict(), Field(ge=-45, le=45)] = 0.0
    # stereo-like noise: sigma_z = noise_k_per_m * z^2 (disparity error / (f * baseline))
    noise_k_per_m: NonNegFloat = 0.01
    # fraction of pixels returned invalid (stereo holes), simulator only
    hole_fraction: Annotated[float, Strict(), Field(ge=0, lt=1)] = 0.01
    # capture-to-publish latency, simulator only
    latency_s: NonNegFloat = 0.03

    @property
    def fx_px(self) -> float:
        """Focal length in pixels; square pixels, so fy_px == fx_px."""
        return (self.width_px / 2.0) / math.tan(math.radians(self.hfov_deg) / 2.0)

    @property
    def cx_px(self) -> float:
        return (self.width_px - 1) / 2.0

    @property
    def cy_px(self) -> float:
        return (self.height_px - 1) / 2.0

    @model_validator(mode="after")
    def _range(self) -> "CameraConfig":
        if self.max_range_m <= self.min_range_m:
            raise ValueError("max_range_m: must be > min_range_m")
        return self


class ShieldFacing(str, Enum):
    """Which way the shield square faces.

    WORLD_X: the thesis's square in the y-z plane of F_W (right for a camera that
    keeps facing +x). HEADING: the same square in the frame F_W turned by the yaw
    psi (eq. 2.1) of the vehicle at capture of the depth frame, so it always faces
    the camera; the two are the same at psi = 0. A yawing vehicle needs HEADING: a
    world-x shield seen from psi near 90 deg is edge-on, covers few pixels and would
    count FREE.
    """

    WORLD_X = "world_x"
    HEADING = "heading"


class ShieldConfig(_Model):
    """The square shield s(q) of thesis section 3.2.

    A square in the y-z plane of F_W at x = q_x + psi_x_m, half sizes psi_y_m (y)
    and psi_z_m (z): the vehicle plus a margin. With ``facing: heading`` the same
    square in F_W turned by the capture yaw (:class:`ShieldFacing`).

    ``cover_radius_m`` > 0 widens the square of each point, side by side, just enough
    that the camera's view through it contains the sphere of that radius around the
    point (the body): a point far off the optical axis is seen obliquely, and the
    thesis's square alone leaves the outer side of the body outside the rays it
    checks. The default covers the body (``vehicle.body_radius_m``, 0.17 m) and 5 cm
    beside it, for the autopilot's tracking error: with the default sizes the square
    is widened sideways within about 0.55 m ahead of the camera and vertically within
    about 1.9 m (a sphere of the body's radius alone: within about 0.6 m); 0 is the
    thesis's square.
    """

    psi_x_m: PosFloat = 0.25
    psi_y_m: PosFloat = 0.35
    psi_z_m: PosFloat = 0.25
    # invalid depth pixels (NaN, 0: stereo holes) take the smallest valid depth within this
    # many pixels (a min filter); a hole with no valid neighbour counts as an obstacle
    # at the lens. 0 treats every hole as an obstacle.
    hole_fill_px: Annotated[int, Strict(), Field(ge=0, le=16)] = 2
    facing: ShieldFacing = ShieldFacing.WORLD_X
    # the sphere the widened shield must show whole (app.perception.collision): the
    # body's 0.17 m and 5 cm beside it; it must lie before the shield plane, so at most
    # psi_x_m
    cover_radius_m: NonNegFloat = 0.22

    @model_validator(mode="after")
    def _cover(self) -> "ShieldConfig":
        if self.cover_radius_m > self.psi_x_m:
            raise ValueError(
                f"cover_radius_m: {self.cover_radius_m} m must be at most psi_x_m ({self.psi_x_m} m), "
                "so that the covered sphere lies before the shield plane"
            )
        return self


class VehicleConfig(_Model):
    """LoboDrone v2.0: QAV250 frame, about 0.9 kg, ZED mini facing forward."""

    name: str = "LoboDrone v2.0"
    mass_kg: PosFloat = 0.9
    arm_length_m: PosFloat = 0.125
    inertia_kg_m2: tuple[PosFloat, PosFloat, PosFloat] = (0.0035, 0.0035, 0.0060)
    # total thrust at full throttle; MPC_THR_HOVER 0.5 means twice the weight
    max_thrust_n: PosFloat = 17.66
    # rotor drag torque / thrust ratio (yaw moment per newton), metres
    drag_torque_coeff_m: PosFloat = 0.016
    # radius of the sphere used by the simulator's truth collision detection
    body_radius_m: PosFloat = 0.17
    camera: CameraConfig = CameraConfig()
    shield: ShieldConfig = ShieldConfig()


# --------------------------------------------------------------------------- planner


class PlannerKind(str, Enum):
    HYBRID = "hybrid"
    APF = "apf"


class LqrConfig(_Model):
    """Weights of the two LQR laws (thesis section 4.1): Q shared, R per mode."""

    q_diag: tuple[PosFloat, PosFloat, PosFloat, PosFloat, PosFloat, PosFloat] = (
        1.0,
        0.1,
        1.0,
        0.1,
        1.0,
        0.1,
    )
    r_goal: PosFloat = 3.0
    r_escape: PosFloat = 0.1


class LimitsConfig(_Model):
    """Limits applied inside the rollouts (and by the simulated autopilot)."""

    v_max_m_s: PosFloat = 1.5
    a_max_m_s2: PosFloat = 2.0
    v_z_max_m_s: PosFloat = 1.0
    # slew limit of the commanded acceleration inside the rollouts (None: none), so a
    # patch asks no faster change of tilt than the autopilot can fly
    j_max_m_s3: PosFloat | None = 4.0
    # the horizontal thrust a plan may ask: |a + drag_per_s v| <= g tan(tilt_max_deg)
    # over the horizontal components, for the thrust also holds the vehicle against
    # its drag. Below PX4's MPC_TILTMAX_AIR (45 deg), to leave its feedback room:
    # without it a fast plan asks more than the autopilot can fly, and what is flown
    # is no longer what was checked. None: no budget (a_max alone)
    tilt_max_deg: Annotated[float, Strict(), Field(gt=0, lt=90)] | None = 35.0
    # linear drag per unit mass, 1/s (PX4 SIH: SIH_KDV / SIH_MASS = 1 /s); also the
    # drag of the loop model whose feed-forward makes the autopilot fly each patch
    drag_per_s: NonNegFloat = 1.0
    # how fast the horizontal thrust demand a + drag_per_s v may change,
    # |d/dt (a + drag v)| <= onset_jerk_m_s3: PX4 SITL follows a change of its
    # acceleration setpoint at about MPC_JERK_MAX (8 m/s^3), and the drag term adds
    # drag * |a| to the plan's own jerk; below 8 to leave its feedback room. At the
    # default a_max and j_max it never binds (j_max + drag a_max = 6). None: no limit
    onset_jerk_m_s3: PosFloat | None = 6.0

    def thrust_budget_m_s2(self) -> float:
        """g tan(tilt_max_deg), m/s^2: the horizontal thrust acceleration a plan may ask (inf: none)."""
        if self.tilt_max_deg is None:
            return math.inf
        return G_M_S2 * math.tan(math.radians(self.tilt_max_deg))

    @model_validator(mode="after")
    def _budget(self) -> "LimitsConfig":
        budget = self.thrust_budget_m_s2()
        if self.drag_per_s * self.v_max_m_s >= budget:
            raise ValueError(
                f"v_max_m_s: cruising at {self.v_max_m_s:g} m/s against drag_per_s {self.drag_per_s:g} "
                f"needs {self.drag_per_s * self.v_max_m_s:.2f} m/s^2 of thrust, beyond the "
                f"{budget:.2f} m/s^2 that tilt_max_deg {self.tilt_max_deg:g} allows"
            )
        if self.a_max_m_s2 > budget:
            raise ValueError(
                f"a_max_m_s2: {self.a_max_m_s2:g} m/s^2 is beyond the {budget:.2f} m/s^2 "
                f"that tilt_max_deg {self.tilt_max_deg:g} allows"
            )
        return self


class EscapeConfig(_Model):
    """Escape-point search (thesis section 3.3) and how the ESCAPE mode is left.

    The defaults are the extended search that crosses dense fields (8 directions,
    several planes, candidates ranked toward the goal line, a memory of escape points
    that failed, ESCAPE left as soon as the path to the goal is free, back-outs along
    the flown path, and the heading as part of the plan). The thesis's own search is
    the preset :meth:`thesis`; in a mission YAML::

        planner: {escape: {directions: 4, planes: 1, goal_line_weight: 0.0, memory_s: 0.0,
                           margin_steps: 0, margin_planes: 0, exit_when_goal_free: false,
                           backout_m: 0.0, yaw_follow_speed_m_s: 0.0, yaw_scan_deg: 0.0,
                           face_from_rest_deg: 0.0, near_climb_deg: 0.0, pass_carry_m: 0.0}}
    """

    directions: Literal[4, 8] = 8
    step_m: PosFloat = 0.25  # d_l
    reach_m: PosFloat = 3.0
    plane_ahead_m: NonNegFloat = 0.3
    # search planes: the first plane_ahead_m beyond the colliding point, each further
    # one plane_step_m beyond the previous (1: the thesis's single plane)
    planes: Annotated[int, Strict(), Field(ge=1, le=8)] = 4
    plane_step_m: PosFloat = 0.5
    # candidates are ranked by d + goal_line_weight * (in-plane distance from the goal
    # line y = y_g, z = z_g), dimensionless; 0 ranks the closest first (the thesis)
    goal_line_weight: NonNegFloat = 0.5
    # an escape point abandoned in the last memory_s seconds (its path collided before
    # it was reached) pushes candidates within memory_radius_m of it behind all others
    # (0 s: no memory)
    memory_s: NonNegFloat = 10.0
    memory_radius_m: PosFloat = 0.4
    # a candidate counts only if the next margin_steps candidates beyond it, in its
    # direction and plane, are FREE too: d_l * margin_steps of free space beside the
    # escape point, so that a marginal pass does not end in front of the obstacle
    margin_steps: Annotated[int, Strict(), Field(ge=0, le=4)] = 1
    # ... and only if the same candidates in the next margin_planes planes are FREE:
    # free space plane_step_m * margin_planes ahead of the point where the vehicle may
    # come to rest, for the autopilot's overshoot (0: the thesis)
    margin_planes: Annotated[int, Strict(), Field(ge=0, le=4)] = 1
    # FREE candidates whose rollouts are collision-checked per escape search
    max_rollouts: Annotated[int, Strict(), Field(ge=1, le=32)] = 6
    # ESCAPE -> GOAL also when the GOAL rollout from the planned state is FREE, not only
    # at the escape point at about zero velocity (the thesis's guard); checked at every
    # frame, from the queued ESCAPE patch a replan lead ahead
    exit_when_goal_free: StrictBool = True
    # no admissible patch for backout_after_s with the vehicle at rest (a pocket the
    # forward camera cannot see out of): retrace up to backout_m of the path already
    # flown (every point of it was checked when planned) at backout_speed_m_s, then
    # search again with the wider view from there; 0 m: never (the thesis)
    backout_m: NonNegFloat = 1.5
    backout_after_s: PosFloat = 1.0
    backout_speed_m_s: PosFloat = 0.6
    backout_max: Annotated[int, Strict(), Field(ge=0, le=50)] = 6
    # heading as part of the plan: each sample's yaw turns toward its horizontal
    # velocity when faster than yaw_follow_speed_m_s, at most yaw_rate_max_deg_s, and
    # holds below it (0 m/s: a fixed heading, the thesis's). The shield then faces
    # the capture heading (ShieldFacing.HEADING, set by the planner).
    yaw_follow_speed_m_s: NonNegFloat = 0.3
    yaw_rate_max_deg_s: Annotated[float, Strict(), Field(gt=0.0, le=360.0)] = 90.0
    # no admissible patch at rest for backout_after_s (and slower than a quarter of
    # stop_speed_m_s): turn in place to the goal heading, then to it +-yaw_scan_deg
    # (degrees, the goal line's side first), and search from each view before
    # backing out (0: no scan, the thesis)
    yaw_scan_deg: Annotated[float, Strict(), Field(ge=0.0, le=180.0)] = 75.0
    # an admissible patch from rest that leaves more than this off the heading
    # (degrees; 0: never) is faced first, by a turn in place: its first samples are
    # flown blind, in the near field, and beside the lens may lie what no frame showed
    face_from_rest_deg: Annotated[float, Strict(), Field(ge=0.0, le=180.0)] = 15.0
    # the GOAL law's aim (the goal, or the route's aim) climbs or descends no steeper
    # than this (degrees) from a rollout start inside the camera's near field (at
    # rest, or creeping: the start is the vehicle or just ahead of it). Just past the
    # near field (the shield plane 0.48 m from the lens for the default camera and
    # shield) the shield's edges are a few centimetres inside the vertical half field
    # of view (29 deg for 640x360 at 90 deg across), so only about 3 deg keeps the
    # rollout in view; from farther ahead the aim is not moved (0: off, the thesis)
    near_climb_deg: Annotated[float, Strict(), Field(ge=0.0, le=80.0)] = 3.0
    # an escape point is a waypoint to pass, not a place to stop: the ESCAPE law's
    # reference is carried this far beyond it (metres), on the line from where the
    # escape began, so that the law does not slow into it, and G(ESCAPE -> GOAL)
    # fires where the planned state passes it (crosses the plane through it normal to
    # that line) at any speed, or at the carried reference at rest. What is flown
    # past the point is the checked rollout toward the carried reference, and the
    # patch cut where it passes keeps its checked tail for a stop (0: stop at the
    # escape point, the thesis)
    pass_carry_m: NonNegFloat = 1.0
    # before the escape search: when the active rollout collides, the GOAL law is
    # rolled out again toward its aim turned about the rollout's start by +-each of
    # these angles (degrees, increasing, in (0, 90]; each pair toward the goal line
    # first), and the first FREE one is flown in GOAL, at speed, with no stop at an
    # escape point (empty: off, the thesis; docs/results.md, "Turned aims")
    turn_aim_deg: tuple[Annotated[float, Strict(), Field(gt=0.0, le=90.0, allow_inf_nan=False)], ...] = ()

    @model_validator(mode="after")
    def _turns(self) -> "EscapeConfig":
        a = self.turn_aim_deg
        if len(a) > 8:
            raise ValueError(f"turn_aim_deg: at most 8 angles, got {len(a)}")
        if any(b <= x for x, b in zip(a, a[1:])):
            raise ValueError("turn_aim_deg: the angles must increase")
        return self

    @classmethod
    def thesis(cls) -> "EscapeConfig":
        """The thesis's search: 4 directions, one plane, closest first, stop at the point."""
        return cls(
            directions=4,
            planes=1,
            goal_line_weight=0.0,
            memory_s=0.0,
            margin_steps=0,
            margin_planes=0,
            exit_when_goal_free=False,
            backout_m=0.0,
            yaw_follow_speed_m_s=0.0,
            yaw_scan_deg=0.0,
            face_from_rest_deg=0.0,
            near_climb_deg=0.0,
            pass_carry_m=0.0,
        )


class PointMemoryConfig(_Model):
    """A short memory of the depth returns planned with (:mod:`app.perception.memory`).

    The shield check sees only the current frame's field of view; an obstacle beside
    the vehicle, seen from further back, is outside it. With the memory on, a rollout
    sample nearer than ``radius_m`` to a remembered return is a collision.
    Off: the thesis's check of the current frame alone.
    """

    enabled: StrictBool = True
    keep_s: PosFloat = 3.0  # frames older than this are forgotten
    voxel_m: PosFloat = 0.1  # one point kept per cube of this edge
    columns: Annotated[int, Strict(), Field(ge=4, le=640)] = 80  # points across the image (block medians)
    # returns beyond this optical depth are not kept: the memory is for the near field,
    # and stereo noise grows like z^2 (4 sigma is 0.36 m at 3 m with the default camera)
    max_range_m: PosFloat = 3.0
    # the body (vehicle.body_radius_m, 0.17 m) plus what the autopilot's tracking
    # error takes of the margin beside an obstacle
    radius_m: PosFloat = 0.25


class ViewsConfig(_Model):
    """Earlier frames kept for what the current one cannot show (:class:`app.perception.collision.View`).

    At cruise the drag tilts the vehicle forward (22 deg at 4 m/s) and the camera,
    fixed to the body, looks down as much: the start of each rollout leaves the top
    of the view; in a turn a rollout leaves its side. Such a rollout is OUT_OF_VIEW
    and is not flown, though a frame a moment earlier showed that space free. With
    the views on, a frame every ``every_s`` is kept for ``keep_s``, and a sample
    the current frame cannot show that one of them showed FREE counts FREE (the
    world taken as static for that long, as the point memory takes it). Off: the
    thesis's check of the current frame alone.
    """

    enabled: StrictBool = True
    keep_s: PosFloat = 3.0  # as long as the point memory keeps its returns
    # a view every 0.25 s: 12 kept, about 160 MB at 640x360 (every 0.1 s was no better
    # in lockstep sweeps at 4 m/s)
    every_s: PosFloat = 0.25

    @model_validator(mode="after")
    def _spacing(self) -> "ViewsConfig":
        if self.every_s > self.keep_s:
            raise ValueError("every_s: must be <= keep_s")
        return self


class RouteConfig(_Model):
    """A map of what the flight has seen and a route over it (:mod:`app.planning.route`).

    The escape search is local: it looks for a way round the obstacle in front, in
    the current frame. In front of a cluster it can find nothing, or gaps that lead
    into pockets, again and again. The route keeps every depth return near the goal's
    altitude for the whole flight, in a 2-D grid. Once the vehicle has been blocked
    at rest, the planner finds the shortest way to the goal plane around what has
    been seen (unseen space counts as free), and the GOAL law aims at the farthest
    point of that way that is in straight sight of the vehicle over the grid (at the
    goal itself when that is in sight), until the vehicle is ``release_m`` closer to
    the goal. The map is 2-D, so before that the local search may still pass over a
    low obstacle. Off: the GOAL law aims at the goal (the thesis).
    """

    enabled: StrictBool = True
    # the route is followed from where the vehicle was blocked at rest (no admissible
    # patch for escape.backout_after_s) until it is release_m closer to the goal
    release_m: PosFloat = 3.0
    cell_m: Annotated[float, Strict(), Field(ge=0.05, le=1.0)] = 0.1
    # a cell nearer than this to a seen return is blocked: the shield's half width
    # (0.35 m) and a little, so a way the route takes can pass the shield check
    inflate_m: PosFloat = 0.4
    # returns within this of the goal's altitude are mapped (the shield's half
    # height and a little)
    band_m: PosFloat = 0.4
    # returns beyond this optical depth are not mapped (stereo noise grows like z^2)
    max_range_m: PosFloat = 4.0
    # the grid spans the vehicle and the goal and this much around them
    margin_m: PosFloat = 6.0
    # the route is found again at most this often (and whenever the aim is reached)
    replan_s: PosFloat = 0.5
    # the aim point is at most this far along the route
    lookahead_m: PosFloat = 6.0
    # the GOAL law's reference is carried this far beyond the route's aim (a corner
    # of the route to pass), on the line to it. Converging on the aim itself, the
    # law slows in proportion to the distance left (an e-fold about every 1.9 s at
    # the thesis's Q and R). Carried 1 m, from 1-6 m back it comes within
    # goal_tolerance_m of the aim, where the route is found again, 0.5-1.1 s
    # sooner and at twice the speed (0.7-1.1 m/s against 0.3-0.6). 0: converge
    corner_carry_m: NonNegFloat = 1.0
    # where on the goal plane the route may end: each metre from the goal line costs
    # this many metres of route
    lateral_weight: NonNegFloat = 0.5
    # the aim's altitude moves toward the goal's at most this steeply from the start
    # (degrees): well inside the camera's vertical half field of view (29 deg for
    # 640x360 at 90 deg across), so the rollouts toward it stay in view (from a
    # start in the near field, escape.near_climb_deg applies)
    max_climb_deg: Annotated[float, Strict(), Field(gt=0.0, le=80.0)] = 15.0


class ApfConfig(_Model):
    """Artificial potential field baseline (thesis section 5.5).

    Attraction quadratic within ``d_star_m`` of the goal and conic (bounded, of
    magnitude ``zeta d_star``) beyond; repulsion within ``rho_0_m`` of each obstacle
    point seen. Each waypoint lies ``step_m`` ahead along the force direction, turned
    back if needed to within ``max_heading_deg`` of the camera axis as seen from the
    vehicle (the vehicle does not yaw: from rest, a rollout more than about 23 deg off
    the axis leaves the view beside the near field and can never be checked).
    """

    zeta: PosFloat = 1.0  # attractive gain
    eta: PosFloat = 0.3  # repulsive gain
    rho_0_m: PosFloat = 2.5  # influence distance
    d_star_m: PosFloat = 1.0  # quadratic / conic attraction switch
    waypoint_rate_hz: PosFloat = 2.0
    step_m: PosFloat = 2.0  # waypoint distance ahead (beyond the near field)
    max_heading_deg: Annotated[float, Strict(), Field(gt=0, lt=90)] = 20.0


class ArrivalConfig(_Model):
    """How the GOAL law arrives at the goal plane.

    The GOAL law converges on the goal aim point, and its LQR (R = 3) slows the
    vehicle in proportion to the distance left: at rest in the error's direction
    its command is zero at v = (k_p / k_v) d, about 0.53 d at the thesis's Q and R.
    At 4 m/s it slows from 7.5 m out and creeps the last metre, an e-fold about
    every 1.9 s. The goal is a plane reached on or past it at rest, not a point to
    converge on. With ``at_cruise`` the GOAL law aims ``v_max k_v / k_p`` beyond
    the aim point (along +x, through the plane), so that its rollouts cross the
    plane at cruise; a kept patch whose rollout crosses it ends instead at the
    earliest sample from which an S-curve stop (``a_max``, ``j_max``) comes to rest
    on or past the plane, on the checked rollout, and that stop is flown. Only
    once the plane is near enough for the law to slow within a rollout: farther
    out the law runs at v_max anyway, and the aim's direction is left as it was
    (a route's aim is carried by ``route.corner_carry_m`` instead). Off: the
    thesis, the goal aim point converged on.
    """

    at_cruise: StrictBool = True


class FlownConfig(_Model):
    """The path the vehicle will fly, checked as well as the plan (:class:`app.planning.loop.FlownPath`).

    A rollout starts where the queue ends, but the vehicle flies the queue a few
    tenths of a metre off at speed, most where one plan joins the next: each
    contact the lockstep sweeps traced at 4-6 m/s was the vehicle 0.3-0.6 m off a
    plan checked clear. With this on, the first rollout a check finds FREE is
    flown forward through a model of PX4's loop from the vehicle's state, over the
    queue and the rollout; where that path strays more than ``deviation_m`` from
    the plan it is checked too, and a COLLISION on it is the rollout's (the escape
    search starts there). Off (the default, and the thesis): the plan alone is
    checked. Measured in lockstep sweeps it left as many contacts at 4-6 m/s
    (one in another world) and cost time at speed (docs/results.md, "The path
    flown, checked"), so it is not the default.
    """

    enabled: StrictBool = False
    # the path is checked where it strays farther than this from the plan: the
    # shield's margin beside the body (cover_radius_m less the body's radius)
    deviation_m: PosFloat = 0.05
    # from a setpoint sent to the vehicle acting on it (PX4 SITL: about 0.07 s)
    delay_s: Annotated[float, Strict(), Field(ge=0.0, le=1.0)] = 0.07
    # how fast the autopilot's acceleration follows its command (PX4 SITL: about
    # MPC_JERK_MAX, 8 m/s^3)
    onset_jerk_m_s3: PosFloat = 8.0


class PlannerConfig(_Model):
    """Receding-horizon planner settings (thesis chapter 4).

    T_s: setpoint period; PX4 offboard wants >= 2 Hz and flies best with 20 Hz or
    more, we stream at 50 Hz. T_h: the patch kept; T_safety: the extra checked tail
    in which the vehicle can still brake, which must be < T_h.

    Patches are planned from the end of the queue, so an obstacle first enters the
    checked horizon between ``v T_safety`` and ``v (T_h + T_safety)`` ahead of the
    queued end. T_safety = 0.9 s makes the worst case 1.35 m at v_max = 1.5 m/s: more
    than the 0.56 m stopping distance at a_max = 2 m/s^2, and enough for the ESCAPE
    law to clear a 1 m wide obstacle sideways (with 0.6 s, a lockstep sweep of box
    positions got stuck in front of a third of them). T_h = 1 s keeps the plan
    committed ahead of the vehicle (at most T_h + replan_lead_s) short.
    """

    kind: PlannerKind = PlannerKind.HYBRID
    # 1 kHz to 2 Hz: PX4 offboard needs 2 Hz or more; faster than 1 kHz is no setpoint stream
    t_s_s: Annotated[float, Strict(), Field(ge=0.001, le=0.5)] = 0.02
    t_h_s: PosFloat = 1.0
    t_safety_s: PosFloat = 0.9
    lqr: LqrConfig = LqrConfig()
    limits: LimitsConfig = LimitsConfig()
    escape: EscapeConfig = EscapeConfig()
    apf: ApfConfig = ApfConfig()
    point_memory: PointMemoryConfig = PointMemoryConfig()
    views: ViewsConfig = ViewsConfig()
    route: RouteConfig = RouteConfig()
    arrival: ArrivalConfig = ArrivalConfig()
    flown: FlownConfig = FlownConfig()
    goal_tolerance_m: PosFloat = 0.3
    stop_speed_m_s: PosFloat = 0.2
    stuck_timeout_s: PosFloat = 8.0
    # plan the next patch when the queued plan ends less than this far in the future:
    # several 30 Hz frames of slack (planning takes ~1 ms) while keeping the plan
    # committed ahead of the vehicle short (at most T_h + this)
    replan_lead_s: PosFloat = 0.3

    @model_validator(mode="after")
    def _horizons(self) -> "PlannerConfig":
        if self.t_safety_s >= self.t_h_s:
            raise ValueError("t_safety_s: must be < t_h_s")
        if self.replan_lead_s >= self.t_h_s:
            raise ValueError("replan_lead_s: must be < t_h_s")
        if self.t_h_s < 2 * self.t_s_s:
            raise ValueError("t_h_s: must be >= 2 * t_s_s")
        return self


# --------------------------------------------------------------------------- world


class BoxSpec(_Model):
    kind: Literal["box"] = "box"
    center_W_m: Vec3
    size_m: tuple[PosFloat, PosFloat, PosFloat]


class CylinderSpec(_Model):
    """A vertical cylinder standing on z = base_z_m."""

    kind: Literal["cylinder"] = "cylinder"
    center_xy_W_m: tuple[FiniteFloat, FiniteFloat]
    radius_m: PosFloat
    height_m: PosFloat
    base_z_m: FiniteFloat = 0.0


class GateSpec(_Model):
    """A square gate: a frame of given inner size and frame width, normal along x at yaw 0."""

    kind: Literal["gate"] = "gate"
    center_W_m: Vec3
    yaw_deg: FiniteFloat = 0.0
    inner_size_m: PosFloat = 1.0
    frame_width_m: PosFloat = 0.1
    depth_m: PosFloat = 0.05
    # a gate frame stands on two posts down to the ground
    posts: StrictBool = True


# the most obstacles a random field places (by count, or density times its region)
MAX_FIELD_COUNT = 10000


class RandomFieldSpec(_Model):
    """A seeded random obstacle field."""

    seed: Annotated[int, Strict(), Field(ge=0)] = 0
    count: Annotated[int, Strict(), Field(ge=0, le=MAX_FIELD_COUNT)] | None = None
    density_per_m2: NonNegFloat | None = None
    kinds: tuple[Literal["box", "cylinder"], ...] = ("cylinder",)
    radius_range_m: tuple[PosFloat, PosFloat] = (0.2, 0.5)
    height_range_m: tuple[PosFloat, PosFloat] = (3.0, 5.0)
    region_min_W_m: tuple[FiniteFloat, FiniteFloat] = (3.0, -5.0)
    region_max_W_m: tuple[FiniteFloat, FiniteFloat] = (17.0, 5.0)
    clear_radius_m: NonNegFloat = 1.5

    @model_validator(mode="after")
    def _check(self) -> "RandomFieldSpec":
        if (self.count is None) == (self.density_per_m2 is None):
            raise ValueError("give exactly one of count and density_per_m2")
        for name in ("radius_range_m", "height_range_m"):
            lo, hi = getattr(self, name)
            if hi < lo:
                raise ValueError(f"{name}: max must be >= min")
        if any(b <= a for a, b in zip(self.region_min_W_m, self.region_max_W_m)):
            raise ValueError("region_max_W_m: must be > region_min_W_m in x and y")
        if self.density_per_m2 is not None:
            area = (self.region_max_W_m[0] - self.region_min_W_m[0]) * (self.region_max_W_m[1] - self.region_min_W_m[1])
            n = self.density_per_m2 * area
            if not (math.isfinite(n) and round(n) <= MAX_FIELD_COUNT):  # (rounded, as the field is placed)
                raise ValueError(
                    f"density_per_m2: {self.density_per_m2:g} over the region's {area:g} m^2 makes {n:,.0f} obstacles;"
                    f" a field holds at most {MAX_FIELD_COUNT:,}"
                )
        return self


Obstacle = Annotated[Union[BoxSpec, CylinderSpec, GateSpec], Field(discriminator="kind")]


class WorldConfig(_Model):
    """Obstacles, gates, the ground (z = 0) and bounds of the simulated world."""

    obstacles: tuple[Obstacle, ...] = ()
    random_fields: tuple[RandomFieldSpec, ...] = ()
    bounds_min_W_m: Vec3 = (-50.0, -50.0, 0.0)
    bounds_max_W_m: Vec3 = (50.0, 50.0, 20.0)

    @model_validator(mode="after")
    def _bounds(self) -> "WorldConfig":
        if any(b <= a for a, b in zip(self.bounds_min_W_m, self.bounds_max_W_m)):
            raise ValueError("bounds_max_W_m: must be > bounds_min_W_m on every axis")
        return self


# --------------------------------------------------------------------------- missions


class FailsafeConfig(_Model):
    """What the runtime does when an input goes bad (see docs/failsafes.md).

    Depth ages count from the newest accepted frame's arrival; telemetry age from the
    newest telemetry sample. The depth limits apply only to missions that plan from
    depth (square gates, obstacle field), and only while the application streams.
    """

    # depth older than this: no new patches, the queued plan is dropped and the
    # streamer brakes to a hold; planning resumes with the next fresh frame
    depth_stale_s: PosFloat = 0.25
    # depth older than this: land (outcome failsafe)
    depth_lost_land_s: PosFloat = 3.0
    # telemetry older than this while streaming: the link is lost; stop streaming
    # (and MAVSDK's re-sends), land if the link returns with the vehicle still ours
    telemetry_timeout_s: PosFloat = 1.5
    # how long to wait for a lost link to come back before giving up on the landing
    link_recover_s: NonNegFloat = 10.0
    # remaining battery below this fraction (0-1) in flight: land
    battery_land_fraction: Annotated[float, Strict(), Field(ge=0, lt=1)] = 0.2
    # the event loop silent this long while armed: a watchdog thread stops offboard
    # (ending MAVSDK's re-sends of the last setpoint) and commands hold
    loop_stall_s: Annotated[float, Strict(), Field(ge=0.05, le=5)] = 0.5

    @model_validator(mode="after")
    def _order(self) -> "FailsafeConfig":
        if self.depth_lost_land_s <= self.depth_stale_s:
            raise ValueError("depth_lost_land_s: must be > depth_stale_s")
        return self


class AbortPolicy(str, Enum):
    """What an operator's abort does once offboard is stopped."""

    HOLD = "hold"  # stay where it is in the autopilot's hold mode (a pilot takes over)
    LAND = "land"  # land where it is
    RETURN = "return"  # the autopilot's return to launch


class OperatorConfig(_Model):
    """The operator's control socket (``docs/operator.md``).

    ``control_url`` is a ZMQ bind address ``tcp://HOST:PORT``; anything but a
    loopback host requires CurveZMQ (``curve`` forces it on loopback too) with the
    server's secret key file and a directory of authorised operator public keys, as
    ``depthpilot keys DIR`` writes them (``DIR/server.key_secret``, ``DIR/authorized``).
    Relative paths are taken from the working directory of ``depthpilot run``.
    """

    control_url: Annotated[str, Field(pattern=r"^tcp://([^\s:/\[\]]+|\[[0-9a-fA-F:.]+\]):\d{1,5}$")] = (
        "tcp://127.0.0.1:5570"
    )
    abort_policy: AbortPolicy = AbortPolicy.LAND
    curve: StrictBool = False
    server_secret_key_file: str | None = None
    authorized_keys_dir: str | None = None


def _no_planner_kind(planner: PlannerConfig, mission: str) -> None:
    """Refuse a planner kind on a mission that flies none (it takes only T_s and the limits)."""
    if planner.kind is not PlannerKind.HYBRID:
        raise ValueError(
            f"planner: {mission} flies its own setpoints and takes only the planner's t_s_s and limits; "
            f"kind {planner.kind.value} applies to obstacle_field missions"
        )


# every mission flies at least this high above the ground (z = 0), metres
MIN_FLIGHT_ALTITUDE_M = 0.5


class _MissionBase(_Model):
    name: str | None = None
    failsafe: FailsafeConfig = FailsafeConfig()
    operator: OperatorConfig = OperatorConfig()
    vehicle: VehicleConfig = VehicleConfig()
    planner: PlannerConfig = PlannerConfig()
    world: WorldConfig = WorldConfig()
    takeoff_altitude_m: Annotated[float, Strict(), Field(gt=0.3, le=100)] = 2.5
    timeout_s: PosFloat = 120.0
    # geofence in F_W; no setpoint outside it is ever sent
    geofence_min_W_m: Vec3 = (-50.0, -50.0, 0.0)
    geofence_max_W_m: Vec3 = (50.0, 50.0, 20.0)

    @model_validator(mode="after")
    def _fence(self) -> "_MissionBase":
        if any(b <= a for a, b in zip(self.geofence_min_W_m, self.geofence_max_W_m)):
            raise ValueError("geofence_max_W_m: must be > geofence_min_W_m on every axis")
        if self.takeoff_altitude_m > self.geofence_max_W_m[2]:
            raise ValueError(
                f"takeoff_altitude_m: {self.takeoff_altitude_m:g} m is above the geofence's top ({self.geofence_max_W_m[2]:g} m)"
            )
        return self

    def _inside(
        self, field: str, p: tuple[float, ...], margin: tuple[float, ...] = (0.0, 0.0, 0.0), z_field: str | None = None
    ) -> None:
        """Raise when the box ``p +- margin`` leaves the geofence, or its bottom is under 0.5 m.

        ``field`` names the setting the error is about; ``z_field``, when the height
        comes from another one.
        """
        lo, hi = self.geofence_min_W_m, self.geofence_max_W_m
        for axis, c, m, a, b in zip("xyz", p, margin, lo, hi):
            name = z_field if axis == "z" and z_field is not None else field
            if c - m < a or c + m > b:
                raise ValueError(f"{name}: reaches {axis} = {c - m if c - m < a else c + m:g} m, outside the geofence ({a:g} to {b:g} m)")
        if p[2] - margin[2] < MIN_FLIGHT_ALTITUDE_M:
            name = z_field or field
            raise ValueError(f"{name}: flown at {p[2] - margin[2]:g} m, below the {MIN_FLIGHT_ALTITUDE_M:g} m a mission keeps above the ground")


class FigureEightMission(_MissionBase):
    """Track a Lissajous figure eight (thesis section 5.1)."""

    mission: Literal["figure_eight"]
    center_W_m: Vec3 = (0.0, 0.0, 2.5)
    size_x_m: PosFloat = 6.0  # full extent along x
    size_y_m: PosFloat = 3.0  # full extent along y
    period_s: PosFloat = 17.8
    laps: Annotated[int, Strict(), Field(ge=1, le=100)] = 1
    # compensate the autopilot's closed-loop lag so the flown path follows the reference
    lag_compensation: StrictBool = True
    hover_before_s: NonNegFloat = 3.0

    @model_validator(mode="after")
    def _eight(self) -> "FigureEightMission":
        _no_planner_kind(self.planner, "figure_eight")
        a, b = self.size_x_m / 2.0, self.size_y_m / 2.0
        self._inside("center_W_m", self.center_W_m)
        self._inside("size_x_m", self.center_W_m, (a, 0.0, 0.0))
        self._inside("size_y_m", self.center_W_m, (0.0, b, 0.0))
        # x = a sin wt, y = b sin 2wt: the speed peaks at w hypot(a, 2b), the acceleration
        # stays within w^2 hypot(a, 4b); with the drag the thrust must hold both
        w = 2.0 * math.pi / self.period_s
        v_peak, a_peak = w * math.hypot(a, 2.0 * b), w * w * math.hypot(a, 4.0 * b)
        lim = self.planner.limits
        need, budget = lim.drag_per_s * v_peak + a_peak, lim.thrust_budget_m_s2()
        if need > budget:
            raise ValueError(
                f"period_s: a {self.size_x_m:g} m x {self.size_y_m:g} m eight in {self.period_s:g} s peaks at "
                f"{v_peak:.2f} m/s and {a_peak:.2f} m/s^2, {need:.2f} m/s^2 of thrust against the drag, beyond the "
                f"{budget:.2f} m/s^2 that planner.limits.tilt_max_deg {lim.tilt_max_deg:g} allows"
            )
        return self


class GateEntry(_Model):
    """A gate as the mission believes it is (the world holds where it really is)."""

    center_W_m: Vec3
    yaw_deg: FiniteFloat = 0.0
    inner_size_m: PosFloat = 1.0
    position_uncertainty_m: NonNegFloat = 0.5
    yaw_uncertainty_deg: NonNegFloat = 15.0


class SquareGatesMission(_MissionBase):
    """Fly through square gates found in depth (thesis section 5.2)."""

    mission: Literal["square_gates"]
    gates: tuple[GateEntry, ...] = Field(min_length=1)
    view_distance_m: PosFloat = 3.0
    align_tolerance_px: PosFloat = 12.0  # Delta
    align_gain_m_s_per_px: PosFloat = 0.004  # image-space P-control
    pass_speed_m_s: PosFloat = 1.0
    pass_beyond_m: PosFloat = 1.0
    depth_window_m: PosFloat = 1.5  # threshold: expected gate range +- this

    @model_validator(mode="after")
    def _gates_inside(self) -> "SquareGatesMission":
        _no_planner_kind(self.planner, "square_gates")
        for i, g in enumerate(self.gates):
            self._inside(f"gates[{i}].center_W_m", g.center_W_m)
        return self


class ObstacleFieldMission(_MissionBase):
    """Cross an obstacle field to the goal plane x = goal_x_m (thesis 5.3, 5.4)."""

    mission: Literal["obstacle_field"]
    start_W_m: Vec3 = (0.0, 0.0, 1.5)
    goal_x_m: FiniteFloat = 20.0
    goal_y_m: FiniteFloat = 0.0
    cruise_altitude_m: PosFloat = 1.5
    # send each checked patch with the acceleration feed-forward that makes PX4's
    # closed loop fly it (app.planning.loop.feedforward), not half a second behind it
    lag_compensation: StrictBool = True

    @model_validator(mode="after")
    def _goal(self) -> "ObstacleFieldMission":
        if self.goal_x_m <= self.start_W_m[0]:
            raise ValueError("goal_x_m: must be ahead of start_W_m (larger x)")
        self._inside("start_W_m", (self.start_W_m[0], self.start_W_m[1], self.cruise_altitude_m), z_field="cruise_altitude_m")
        self._inside("goal_x_m", (self.goal_x_m, self.goal_y_m, self.cruise_altitude_m), z_field="cruise_altitude_m")
        return self


MissionConfig = Annotated[
    Union[FigureEightMission, SquareGatesMission, ObstacleFieldMission],
    Field(discriminator="mission"),
]


# --------------------------------------------------------------------------- loading


class _LineMap:
    """Maps a path of keys/indices in a YAML document to its 1-based line."""

    def __init__(self, path: str) -> None:
        self.path = path
        self.lines: dict[tuple[Any, ...], int] = {}
        self.sources: dict[tuple[Any, ...], "_LineMap"] = {}

    def walk(self, node: yaml.Node, prefix: tuple[Any, ...] = ()) -> None:
        """Record the line of every key and item; raise on a key given twice in one mapping (YAML keeps the last silently)."""
        self.lines.setdefault(prefix, node.start_mark.line + 1)
        if isinstance(node, yaml.MappingNode):
            first: dict[str, int] = {}
            for key, value in node.value:
                k = key.value if isinstance(key, yaml.ScalarNode) else str(key.value)
                if isinstance(key, yaml.ScalarNode) and key.tag != "tag:yaml.org,2002:merge":
                    if k in first:
                        raise ConfigError(f"key {k!r} given twice (first on line {first[k]})", self.path, key.start_mark.line + 1)
                    first[k] = key.start_mark.line + 1
                self.lines[prefix + (k,)] = key.start_mark.line + 1
                self.walk(value, prefix + (k,))
                self.lines[prefix + (k,)] = key.start_mark.line + 1
        elif isinstance(node, yaml.SequenceNode):
            for i, item in enumerate(node.value):
                self.walk(item, prefix + (i,))

    def locate(self, loc: tuple[Any, ...]) -> tuple[str, int | None]:
        """The file and line of the deepest known prefix of ``loc``."""
        for n in range(len(loc), -1, -1):
            key = tuple(loc[:n])
            if key in self.sources:
                sub = self.sources[key]
                return sub.locate(tuple(loc[n:]))
            if key in self.lines:
                # an included file: the line of the key, unless the include says more
                return self.path, self.lines[key]
        return self.path, None


def _read_text(path: Path) -> str:
    try:
        raw = path.read_bytes()
    except FileNotFoundError:
        raise ConfigError("no such file", str(path)) from None
    except IsADirectoryError:
        raise ConfigError("is a directory, not a YAML file", str(path)) from None
    except OSError as err:
        raise ConfigError(f"cannot read: {err.strerror}", str(path)) from None
    if b"\x00" in raw:
        raise ConfigError("binary file, not YAML", str(path))
    try:
        return raw.decode("utf-8")
    except UnicodeDecodeError as err:
        raise ConfigError(f"not UTF-8 text (byte {err.start})", str(path)) from None


class _Loader(yaml.SafeLoader):
    """PyYAML's safe loader, reading YAML 1.2's floats too.

    PyYAML follows YAML 1.1, where an exponent needs a dot and a signed power:
    ``1e-2`` and ``1.0e308`` would be strings, and a number field would refuse them
    with no word why. They are floats here, as in YAML 1.2, JSON and Python.
    """


_Loader.add_implicit_resolver(
    "tag:yaml.org,2002:float",
    re.compile(r"^[-+]?(?:\.[0-9]+|[0-9]+(?:\.[0-9]*)?)[eE][-+]?[0-9]+$"),
    list("-+.0123456789"),
)


def load_yaml(path: str | Path) -> tuple[Any, _LineMap]:
    """Parse a YAML file; return the data and its line map.

    Raises
    ------
    ConfigError
        Unreadable, binary, empty or malformed file.
    """
    path = Path(path)
    text = _read_text(path)
    lines = _LineMap(str(path))
    try:
        node = yaml.compose(text, Loader=_Loader)
        data = yaml.load(text, Loader=_Loader)
    except yaml.MarkedYAMLError as err:
        mark = err.problem_mark or err.context_mark
        line = mark.line + 1 if mark is not None else None
        problem = err.problem or err.context or "malformed YAML"
        raise ConfigError(f"invalid YAML: {problem}", str(path), line) from None
    except yaml.reader.ReaderError as err:
        # a control character: name it and its line, in one line
        line = text.count("\n", 0, max(0, err.position)) + 1
        raise ConfigError(f"invalid YAML: unacceptable character #x{err.character:04x}", str(path), line) from None
    except yaml.YAMLError as err:
        first = (str(err).splitlines() or ["malformed YAML"])[0]
        raise ConfigError(f"invalid YAML: {first}", str(path)) from None
    except RecursionError:
        raise ConfigError("invalid YAML: nested too deeply", str(path)) from None
    if node is None or data is None:
        raise ConfigError("file is empty", str(path), 1)
    try:
        lines.walk(node)
    except RecursionError:
        raise ConfigError("invalid YAML: nested too deeply", str(path)) from None
    return data, lines


def _format_loc(loc: tuple[Any, ...]) -> str:
    parts: list[str] = []
    for item in loc:
        if isinstance(item, int):
            parts.append(f"[{item}]")
        else:
            parts.append(("." if parts else "") + str(item))
    return "".join(parts)


def _clean_loc(loc: tuple[Any, ...], data: Any) -> tuple[Any, ...]:
    """Drop pydantic's union tags (``'obstacle_field'``, ``'box'``) that are not keys."""
    out: list[Any] = []
    cur = data
    for item in loc:
        if isinstance(cur, dict) and item in cur:
            out.append(item)
            cur = cur[item]
        elif isinstance(cur, list) and isinstance(item, int) and 0 <= item < len(cur):
            out.append(item)
            cur = cur[item]
        elif isinstance(item, str) and isinstance(cur, dict) and item in (
            "function-after",
            "function-before",
        ):
            continue
        elif isinstance(cur, dict) and isinstance(item, str) and "[" not in item:
            # a key that is missing (required field) or a union tag: keep only if it
            # is a plausible field name and not a tag equal to the discriminator value
            if item in {cur.get("mission"), cur.get("kind")}:
                continue
            out.append(item)
            cur = None
        else:
            continue
    return tuple(out)


def _message(err: dict[str, Any]) -> str:
    kind = err.get("type", "")
    msg = str(err.get("msg", "invalid"))
    if kind == "extra_forbidden":
        return "unknown key"
    if kind == "missing":
        return "required field is missing"
    if msg.startswith("Value error, "):
        msg = msg[len("Value error, ") :]
    if kind == "union_tag_invalid":
        ctx = err.get("ctx", {})
        return f"must be one of {ctx.get('expected_tags', '?')}"
    if kind == "union_tag_not_found":
        ctx = err.get("ctx", {})
        return f"missing the key {ctx.get('discriminator', '?')!s}"
    return msg[0].lower() + msg[1:] if msg else "invalid"


def _first_error(exc: ValidationError, data: Any) -> tuple[str, tuple[Any, ...]]:
    """(message, location in ``data``) of the first error of ``exc``; "(and N more)" when there are more."""
    errors = exc.errors(include_url=False)
    first = errors[0]
    loc = _clean_loc(tuple(first.get("loc", ())), data)
    message = _message(first)
    # model validators name their field as "field_name: message"
    # ("gates[0].center_W_m: message" for a field further down)
    named = re.match(r"^([a-z_][a-zA-Z0-9_]*(?:\[\d+\]|\.[a-z_][a-zA-Z0-9_]*)*): (.*)$", message, re.DOTALL)
    if named and first.get("type") == "value_error":
        parts = re.findall(r"[a-z_][a-zA-Z0-9_]*|\[\d+\]", named.group(1))
        loc = loc + tuple(int(x[1:-1]) if x.startswith("[") else x for x in parts)
        message = named.group(2)
    if first.get("type") in ("union_tag_invalid", "union_tag_not_found"):
        # name the discriminating key (`mission`, `kind`), not just its parent
        disc = str(first.get("ctx", {}).get("discriminator", "")).strip("'\"")
        if disc.isidentifier():
            loc = loc + (disc,)
    more = f" (and {len(errors) - 1} more)" if len(errors) > 1 else ""
    return message + more, loc


def validation_summary(exc: ValidationError, data: Any) -> str:
    """One line for the first error of ``exc`` validating ``data``: ``field: message``, as a config error names it."""
    message, loc = _first_error(exc, data)
    field = _format_loc(loc)
    return f"{field}: {message}" if field else message


def _validate(model: Any, data: Any, lines: _LineMap) -> Any:
    from pydantic import TypeAdapter

    try:
        return TypeAdapter(model).validate_python(data)
    except ValidationError as exc:
        message, loc = _first_error(exc, data)
        path, line = lines.locate(loc)
        raise ConfigError(message, path, line, _format_loc(loc) or None) from None


def _resolve_includes(data: Any, lines: _LineMap, base: Path) -> Any:
    """Replace ``vehicle: FILE`` and ``world: FILE`` strings by the files' contents."""
    if not isinstance(data, dict):
        return data
    out = dict(data)
    for key in ("vehicle", "world"):
        value = out.get(key)
        if isinstance(value, str):
            sub_path = (base / value).resolve() if not Path(value).is_absolute() else Path(value)
            if not sub_path.is_file():
                what = "not found" if not sub_path.exists() else "is not a file"
                raise ConfigError(
                    f"included file {value!r} {what}", lines.path, lines.lines.get((key,)), key
                )
            sub_data, sub_lines = load_yaml(sub_path)
            if key == "vehicle" and isinstance(sub_data, dict) and "vehicle" in sub_data:
                _only_vehicle(sub_data, sub_lines)
                sub_data = sub_data["vehicle"]
                sub_lines = _shift(sub_lines, ("vehicle",))
            out[key] = sub_data
            lines.sources[(key,)] = sub_lines
    return out


def _shift(lines: _LineMap, prefix: tuple[Any, ...]) -> _LineMap:
    shifted = _LineMap(lines.path)
    n = len(prefix)
    for key, line in lines.lines.items():
        if key[:n] == prefix:
            shifted.lines[key[n:]] = line
    return shifted


def load_mission(path: str | Path) -> FigureEightMission | SquareGatesMission | ObstacleFieldMission:
    """Load and validate a mission YAML (``mission: figure_eight | square_gates | obstacle_field``).

    ``vehicle:`` and ``world:`` may be given inline or as a path relative to the file.
    """
    path = Path(path)
    data, lines = load_yaml(path)
    if not isinstance(data, dict):
        raise ConfigError("a mission file must be a mapping of keys", str(path), 1)
    if "mission" not in data:
        raise ConfigError(
            "missing the key 'mission' (figure_eight, square_gates or obstacle_field)",
            str(path),
            1,
            "mission",
        )
    data = _resolve_includes(data, lines, path.parent)
    return _validate(MissionConfig, data, lines)


def _only_vehicle(data: dict[str, Any], lines: _LineMap) -> None:
    """ConfigError at a vehicle file's first top-level key beside ``vehicle:`` (a section meant under it)."""
    other = [k for k in data if k != "vehicle"]
    if other:
        more = f" (and {len(other) - 1} more)" if len(other) > 1 else ""
        raise ConfigError(
            f"unknown key{more}: a vehicle file holds only 'vehicle:', its keys indented under it",
            lines.path,
            lines.lines.get((other[0],)),
            str(other[0]),
        )


def load_vehicle(path: str | Path) -> VehicleConfig:
    """Load a vehicle file: the keys of :class:`VehicleConfig`, under ``vehicle:``."""
    path = Path(path)
    data, lines = load_yaml(path)
    if not isinstance(data, dict) or "vehicle" not in data:
        raise ConfigError("a vehicle file has a top-level key 'vehicle'", str(path), 1)
    _only_vehicle(data, lines)
    return _validate(VehicleConfig, data["vehicle"], _shift(lines, ("vehicle",)))


def load_world(path: str | Path) -> WorldConfig:
    """Load a world file: the keys of :class:`WorldConfig` at the top level."""
    path = Path(path)
    data, lines = load_yaml(path)
    if not isinstance(data, dict):
        raise ConfigError("a world file must be a mapping of keys", str(path), 1)
    for kind in ("mission", "vehicle"):
        if kind in data:
            raise ConfigError(f"a {kind} file, not a world file (a world file holds obstacles, random_fields and bounds)",
                              str(path), lines.lines.get((kind,)), kind)
    return _validate(WorldConfig, data, lines)


def _place(world: WorldConfig, path: Path, start: Any = None, goal: Any = None) -> None:
    """Build ``world``'s obstacles as the simulator would (random fields placed), or raise its error for ``path``."""
    from app.sim.world import World

    try:
        World.from_config(world, start_W=start, goal_W=goal)
    except ConfigError as err:
        raise ConfigError(f"world: {err.message}", str(path)) from None


def check_file(path: str | Path) -> str:
    """Validate a mission, vehicle or world file; return a one-line description.

    The kind is told by its top-level keys: ``mission`` (mission), ``vehicle``
    (vehicle file), otherwise a world.
    """
    path = Path(path)
    data, _ = load_yaml(path)
    if isinstance(data, dict) and "mission" in data:
        m = load_mission(path)
        from app.planning.lqr import check_design

        check_design(m.planner, path)
        start = goal = None
        if isinstance(m, ObstacleFieldMission):
            start = m.start_W_m
            goal = (m.goal_x_m, m.goal_y_m, m.cruise_altitude_m)
        _place(m.world, path, start, goal)
        return f"{path}: ok (mission {m.mission}, planner {m.planner.kind.value})"
    if isinstance(data, dict) and "vehicle" in data:
        v = load_vehicle(path)
        return f"{path}: ok (vehicle {v.name})"
    if isinstance(data, dict) and ({"obstacles", "random_fields", "bounds_min_W_m", "bounds_max_W_m"} & set(data)):
        w = load_world(path)
        _place(w, path)
        return f"{path}: ok (world, {len(w.obstacles)} obstacles, {len(w.random_fields)} random fields)"
    raise ConfigError(
        "not a depthpilot file: expected a top-level 'mission', 'vehicle' or world keys"
        " ('obstacles', 'random_fields')",
        str(path),
        1,
    )
