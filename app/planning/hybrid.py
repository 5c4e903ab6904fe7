"""The hybrid automaton of thesis section 4.2 as one pure ``step``.

``H = (L, X, Init, f, Inv, E, G, R)``:

* L = {GOAL, ESCAPE, DONE} (:class:`~app.planning.protocol.Mode`).
* X = R^6, the planned state ``[x, x', y, y', z, z']`` of the double integrator that
  generates q_d (the state at the end of the queued plan, where the next patch starts).
* Init = GOAL at the vehicle's state, reference the goal aim point.
* f: GOAL and ESCAPE run their saturated LQR closed loop toward their reference
  (:mod:`app.planning.lqr`, :mod:`app.planning.patches`); DONE has none (hold).
* Inv(GOAL): no collision predicted and not at the goal plane at rest;
  Inv(ESCAPE): not at the escape point at rest, and (with
  ``escape.exit_when_goal_free``) the GOAL rollout from the planned state not FREE.
* E and G:
  - GOAL -> ESCAPE when a collision is predicted in the rollout (with
    ``escape.turn_aim_deg``, an extension off by default, only when no GOAL
    rollout toward the aim turned by one of those angles is FREE either: that one
    is flown in GOAL, and from ESCAPE it is a jump to GOAL; event :class:`AimTurned`);
  - ESCAPE -> GOAL at the escape point (within ``goal_tolerance_m``) at about zero
    velocity (speed <= ``stop_speed_m_s``): the thesis's guard;
  - ESCAPE -> GOAL (an extension, ``escape.pass_carry_m`` > 0) where the planned
    state passes the escape point, at any speed, or at the carried reference at
    rest (see "Passing" below);
  - ESCAPE -> GOAL (an extension, ``escape.exit_when_goal_free``): the GOAL rollout
    from the planned state is checked FREE, so the way on to the goal is open and
    the vehicle need not stop at the escape point; that rollout is the patch flown;
  - GOAL -> DONE on or past the goal plane, ``x >= x_g - goal_tolerance_m``, at
    about zero velocity.
  - ESCAPE -> ESCAPE (an extension): no admissible rollout toward the escape point
    (a collision predicted on the way, or the way left the view while the GOAL
    rollout collides) searches again from the new collision point; an escape point
    whose way collided is remembered for ``escape.memory_s`` as a dead end.
* R: GOAL -> ESCAPE (and ESCAPE -> ESCAPE) resets the reference to the escape point
  (carried beyond it with ``escape.pass_carry_m``) found by the search of section 3.3
  from the colliding sample (among its usable
  candidates, in its ranking, the first one whose rollout is FREE too; see
  :mod:`app.perception.escape` for the ranking and margins); ESCAPE -> GOAL resets it
  to the goal aim point (or, while a route is followed, to the route's aim).

With ``EscapeConfig.thesis()`` every extension is off and the automaton is the
thesis's.

Heading (an extension, on by default, off in the thesis preset): with
``escape.yaw_follow_speed_m_s`` > 0 each patch sample's yaw follows its horizontal
velocity, rate-limited, and holds at rest; with ``escape.yaw_scan_deg`` > 0 a
vehicle blocked at rest turns in place (event :class:`YawScan`) and searches escape
points around the last colliding point from the new view. The body is a sphere for
the collision model, so the yaw never changes the space a checked trajectory
occupies; it moves the camera, and the check then uses the shield facing the
capture heading.

A rollout that leaves the camera's view (OUT_OF_VIEW) is discarded without a mode
change (section 4.1). Guards are evaluated on the planned state: at the start of a
step on the queued end state, and inside a rollout, where the kept patch is cut at
the first sample that satisfies the mode's exit guard, so the jump happens exactly
there on the next step. Every jump is an event with ``V_1(x_s) - V_2(x_s)``
(eq. 4.13).

When a step finds no admissible rollout, the last accepted one's checked T_safety
tail is queued as a stop on its own positions (:func:`stop_along`), and the next
steps plan from that stop as it is flown: the vehicle never runs past what was
checked at speed. Every rollout is also checked against a short memory of the depth
returns planned with (``planner.point_memory``), for obstacles beside the vehicle
that have left the camera's view.

Earlier views (an extension, ``planner.views``, off in the thesis preset): a frame
every ``views.every_s`` is kept for ``views.keep_s``, and a rollout sample the
current frame cannot show (above the view of a camera the drag pitches down at
cruise, beside it in a turn) that one of them showed FREE counts FREE
(:func:`check_rollouts`): such a rollout is flown, or collides where the frame
shows an obstacle, instead of being discarded as OUT_OF_VIEW.

Route (an extension, ``planner.route``, off in the thesis preset): every return
near the goal's altitude is kept in a 2-D map for the whole flight
(:mod:`app.planning.route`). Once the vehicle has been blocked at rest (no admissible
patch for ``escape.backout_after_s``), the GOAL law's reference is the aim point of
the shortest route to the goal plane round what has been seen, found again every
``route.replan_s``, until the vehicle is ``route.release_m`` closer to the goal; a
shorter route counts as progress. The step that engages the route neither turns nor
backs out, so that the next one, with the route found, checks the way to its aim and
scans toward it first. Everything flown is still checked as above.

Climb from rest (an extension, ``escape.near_climb_deg``, off in the thesis preset):
from a rollout start inside the camera's near field (at rest, or creeping) the GOAL
law's aim climbs or descends no steeper than that angle; a steeper straight climb
leaves the vertical field of view just past the near field, and every rollout
toward the aim would be OUT_OF_VIEW.

Arrival (an extension, ``planner.arrival``, off in the thesis preset): the GOAL
law slows into its reference in proportion to the distance left, but the goal is a
plane. Once the plane is near enough for the law to slow within a rollout, the law
aims beyond it, so that its rollouts cross it at cruise, and the patch whose
rollout crosses it ends in a stop on the checked rollout, at rest on or past the
plane, where G(GOAL -> DONE) fires. Likewise a route's aim, a corner of the way, is
carried ``route.corner_carry_m`` past, on the line to it, and passed, not stopped
at.

Passing (an extension, ``escape.pass_carry_m``, off in the thesis preset): the
ESCAPE law, too, slows into its reference, and an escape point is a waypoint round
an obstacle, not a place to stop. Its reference is the escape point carried
``pass_carry_m`` beyond it, on the line from the rollout start the escape began at
(the candidates' rollouts are checked toward their carried points). The patch is
cut at its first sample past the escape point (across the plane through it normal
to that line), and that patch keeps its checked tail for a stop as a full one does;
G(ESCAPE -> GOAL) fires there at any speed, or at the carried reference at rest
(a rollout that curved past the point's side). A dead end remembered is the escape
point, not its carried reference.

Flown path (an extension, ``planner.flown``, off by default and in the thesis preset): the
vehicle flies each plan a few tenths of a metre off at speed, most where one plan
joins the next. The first rollout a check finds FREE is flown forward through a
model of PX4's loop (:class:`~app.planning.loop.FlownPath`) from the vehicle's state
over the rest of the queue and the rollout; where that path strays more than
``flown.deviation_m`` from the rollout, it is checked too, and a COLLISION on it,
even past where it leaves the view, is the rollout's (:class:`CollisionPredicted`
says ``flown``): the escape search starts there, as for the plan's own.

"Stuck" (thesis Fig. 5.13) is no admissible patch, or no progress toward the goal
(``goal_tolerance_m`` closer, or a route that much shorter), for
``stuck_timeout_s``; the outcome becomes STUCK and the planner stops producing
patches (the streamer brakes and holds).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.config import PlannerConfig, ShieldConfig, ShieldFacing
from app.errors import PlanningError
from app.frames import rot_z
from app.perception.camera import CameraModel, DepthFrame
from app.perception.collision import CollisionChecker, CollisionState, View, near_field_depth_m
from app.perception.escape import EscapeDirection, EscapeLayout, EscapeResult, pick_free, rank_candidates
from app.perception.memory import PointMemory, first_intrusion, frame_returns
from app.planning.kernels import keep_kernel, stoppable_kernel, trail_pick_kernel
from app.planning.lqr import LawMode, design
from app.planning.loop import FlownPath
from app.planning.patches import (
    Rollout,
    RolloutCheck,
    RolloutEngine,
    check_rollouts,
    finite3,
    follow_yaw,
    retrace,
    stop_along,
    stop_limits,
    stop_reach,
    turn_in_place,
    untangle,
)
from app.planning.protocol import (
    CollisionPredicted,
    DiscardReason,
    Event,
    Goal,
    GoalReached,
    Mode,
    ModeSwitch,
    Outcome,
    PatchDiscarded,
    Stuck,
    TailQueued,
    stuck_reason,
)
from app.planning.route import Route, SeenMap, climb_limited, find_route
from app.planning.stability import lyapunov_matrix, lyapunov_value
from app.planning.trajectory import Trajectory, TrajectorySample, same_point
from app.state import VehicleState

__all__ = ["AimTurned", "BackedOut", "FaceTurn", "HybridState", "HybridPlanner", "Mode", "Outcome", "RoutePlanned", "TurnInPlace", "YawScan"]

_LAW = {Mode.GOAL: LawMode.GOAL, Mode.ESCAPE: LawMode.ESCAPE}
# spacing of the remembered flown path (the trail a back-out retraces), metres, and
# how many of its points are kept (20 m of path)
_TRAIL_STEP_M = 0.1
_TRAIL_POINTS = 200
# a back-out skips a loop of the trail where it comes back within this of itself
_TRAIL_LOOP_M = 1.5 * _TRAIL_STEP_M
# a yaw-scan heading closer than this to the current one is skipped, radians, and
# how long a scan holds its end heading before the next plan, seconds
_SCAN_SKIP_RAD = math.radians(10.0)
_SCAN_SETTLE_S = 0.3
# a rollout's direction from rest: toward its first sample this far away, metres
_FACE_M = 0.3
# a back-out ends this much farther from a remembered return than a rollout must stay
# (the memory's radius): the retrace is flown without a check of its own, and the
# autopilot strays from it by up to about a tenth of a metre in its turns, metres
_BACKOUT_MARGIN_M = 0.1
# a yaw scan starts only below this fraction of stop_speed_m_s; a vehicle at rest
# that has not settled that far is waited for (instead of backing out) until this
# many backout_after_s have passed without an admissible patch
_SCAN_REST_FRACTION = 0.25
_SCAN_WAIT_FACTOR = 3.0


@dataclass(frozen=True, eq=False)
class BackedOut(Event):
    """No admissible patch at rest: the planner retraces the path it came along.

    Attributes
    ----------
    mode : Mode
        The mode kept through the back-out.
    p_to_W : (3,) ndarray
        Where the retrace ends, metres in F_W.
    length_m : float
        Length retraced, metres.
    """

    mode: Mode
    p_to_W: NDArray[np.float64]
    length_m: float


@dataclass(frozen=True, eq=False)
class TurnInPlace(Event):
    """The planner turns in place (:class:`YawScan`, :class:`FaceTurn`).

    Attributes
    ----------
    mode : Mode
    yaw_from_rad, yaw_to_rad : float
        Heading before and after the turn, radians in F_W.
    """

    mode: Mode
    yaw_from_rad: float
    yaw_to_rad: float


@dataclass(frozen=True, eq=False)
class FaceTurn(TurnInPlace):
    """A way on from rest would leave sideways: the planner first turns to face it.

    The way on is an admissible patch, whose first samples would be flown blind, or,
    blocked at rest by rollouts that only leave the view, the active law's rollout
    (instead of a back-out).
    """


@dataclass(frozen=True, eq=False)
class YawScan(TurnInPlace):
    """No admissible patch at rest: the planner turns in place to look elsewhere."""


@dataclass(frozen=True, eq=False)
class AimTurned(Event):
    """A predicted collision avoided by the GOAL law toward its aim turned (``escape.turn_aim_deg``).

    Attributes
    ----------
    mode : Mode
        The mode the collision was predicted in (GOAL after the step).
    angle_deg : float
        The turn of the aim about the rollout's start, degrees (positive to the left).
    aim_W : (3,) ndarray
        The turned aim the rollout flown converges to, metres in F_W.
    """

    mode: Mode
    angle_deg: float
    aim_W: NDArray[np.float64]


@dataclass(frozen=True, eq=False)
class RoutePlanned(Event):
    """The route over the seen map moved the GOAL law's aim (``planner.route``).

    Attributes
    ----------
    aim_W : (3,) ndarray
        Where the GOAL law aims now, metres in F_W.
    length_m : float
        The route's length (with its lateral cost on the goal plane), metres.
    direct : bool
        The goal is in straight sight over the map: the aim is the goal.
    """

    aim_W: NDArray[np.float64]
    length_m: float
    direct: bool


@dataclass(frozen=True, eq=False)
class HybridState:
    """The automaton's discrete state and the planner's bookkeeping.

    Attributes
    ----------
    mode : Mode
    goal : Goal
    reference_W : (3,) ndarray
        Position reference of the active law (goal aim point, or escape point, carried
        beyond it with ``escape.pass_carry_m``), metres.
    outcome : Outcome
    escape : EscapeResult or None
        The escape point being flown to (ESCAPE only).
    last_ok_s : float
        Last time the plan ahead was admissible (a patch accepted, or none needed).
    best_distance_m : float
        Closest the vehicle has come to the goal aim point, metres.
    last_progress_s : float
        Last time ``best_distance_m`` improved by ``goal_tolerance_m``.
    switches : int
        Number of mode switches so far.
    tail : Trajectory or None
        The checked-but-not-kept T_safety tail of the last accepted rollout, from
        its T_h end (the queued end) on: when the next rollout is discarded, the
        vehicle brakes to rest along it (:func:`stop_along`) instead of into space
        no frame has shown.
    stop : Trajectory or None
        That stop, while it is the queued end: the next rollout may start from any
        of its samples (the one ``replan_lead_s`` ahead), so a way on found while
        braking replaces the rest of the stop.
    memory : tuple of (float, (3,) ndarray)
        Escape points abandoned because the way to them collided, with the time
        they were abandoned (seconds): the search ranks candidates near them last
        for ``escape.memory_s``.
    trail_W : (M, 3) ndarray
        The planned path of the kept patches, a point every ``_TRAIL_STEP_M``,
        oldest first, metres in F_W: what a back-out retraces (and consumes).
    backouts : int
        Back-outs so far (at most ``escape.backout_max``).
    scans : int
        Yaw-scan headings used since the last progress or back-out (``escape.yaw_scan_deg``).
    last_collision_W : (3,) ndarray or None
        The last colliding sample found: the anchor of the escape search from the
        view a yaw scan turned to.
    seen : PointMemory or None
        The returns of the recent frames planned with (``planner.point_memory``),
        against which every rollout is checked too; None when it is off.
    seen_map : SeenMap or None
        Every return near the goal's altitude seen so far (``planner.route``); None
        when the route is off.
    route : Route or None
        The last route found; None when off, before the first frame, or when no
        way was left in the grid (the GOAL law then aims at the goal).
    route_s : float
        When the route was last looked for, seconds.
    best_route_m : float
        Shortest route length so far since the map last lengthened it, metres:
        getting ``goal_tolerance_m`` shorter is progress, as getting closer is.
    route_until_m : float or None
        The route is followed while the vehicle is farther than this from the goal
        aim point, metres; None: the GOAL law aims at the goal.
    queued : Trajectory or None
        The last checked patch queued (None after a stop, turn or back-out): while
        it is the queued end, the ESCAPE -> GOAL guard is checked from its samples
        at every frame (:meth:`HybridPlanner._exit_early`).
    views : tuple of View
        Frames planned with in the last ``views.keep_s``, one every ``views.every_s``,
        oldest first (``planner.views``): what they showed FREE counts for samples a
        later frame cannot show. Empty when off.
    vehicle : VehicleState or None
        The vehicle's state the last step planned from: where the flown path of its
        rollouts starts (``planner.flown``).
    """

    mode: Mode
    goal: Goal
    reference_W: NDArray[np.float64]
    outcome: Outcome
    escape: EscapeResult | None
    last_ok_s: float
    best_distance_m: float
    last_progress_s: float
    switches: int = 0
    tail: Trajectory | None = None
    stop: Trajectory | None = None
    memory: tuple[tuple[float, NDArray[np.float64]], ...] = ()
    trail_W: NDArray[np.float64] = field(default_factory=lambda: np.empty((0, 3)))
    backouts: int = 0
    scans: int = 0
    last_collision_W: NDArray[np.float64] | None = None
    seen: PointMemory | None = None
    seen_map: SeenMap | None = None
    route: Route | None = None
    route_s: float = -math.inf
    best_route_m: float = math.inf
    route_until_m: float | None = None
    queued: Trajectory | None = None
    views: tuple[View, ...] = ()
    vehicle: VehicleState | None = None


_COLLISION = int(CollisionState.COLLISION)

_STATE_FIELDS = frozenset(f.name for f in fields(HybridState))


def _evolve(state: HybridState, **changes: Any) -> HybridState:
    """``dataclasses.replace`` for :class:`HybridState`, without its per-field cost.

    The planner replaces its state several times a step; ``replace`` re-runs the
    generated ``__init__`` over all the fields (about 25 us), this copies the
    instance dictionary (a few us). The fields are those of ``replace`` and an
    unknown name is refused the same way.
    """
    unknown = changes.keys() - _STATE_FIELDS
    if unknown:
        raise TypeError(f"HybridState has no field {sorted(unknown)[0]!r}")
    new = object.__new__(HybridState)
    d = new.__dict__
    d.update(state.__dict__)
    d.update(changes)
    return new


class HybridPlanner:
    """The GOAL/ESCAPE/DONE receding-horizon planner (implements ``Planner``).

    Parameters
    ----------
    cfg : PlannerConfig
    camera : CameraModel
        The depth camera the frames come from.
    shield : ShieldConfig
        The shield of the collision check.
    yaw_rad : float
        Heading of every patch in F_W when the heading is fixed (the thesis); 0 keeps
        the camera facing the goal (+x).

    Notes
    -----
    With ``escape.yaw_follow_speed_m_s`` or ``escape.yaw_scan_deg`` > 0 the heading is
    part of the plan (the patch samples carry it, :func:`follow_yaw`) and the
    collision check uses the HEADING shield (:class:`ShieldFacing`) whatever
    ``shield.facing`` says: a world-x shield seen from a yawed camera is oblique,
    edge-on near 90 deg, and would count FREE.
    """

    def __init__(
        self, cfg: PlannerConfig, camera: CameraModel, shield: ShieldConfig, yaw_rad: float = 0.0
    ) -> None:
        if not math.isfinite(yaw_rad):
            raise PlanningError(f"yaw_rad must be finite, got {yaw_rad!r}")
        self.cfg = cfg
        self.design = design(cfg)
        self.engine = RolloutEngine(cfg, self.design)
        self._stop_limits = stop_limits(cfg.limits)  # the hardest stop a kept patch must leave room for
        ecfg = cfg.escape
        self.yawing = ecfg.yaw_follow_speed_m_s > 0.0 or ecfg.yaw_scan_deg > 0.0
        if self.yawing and shield.facing is not ShieldFacing.HEADING:
            shield = shield.model_copy(update={"facing": ShieldFacing.HEADING})
        self.checker = CollisionChecker(camera, shield)
        fcfg = cfg.flown
        self.flown = (
            FlownPath(drag_per_s=cfg.limits.drag_per_s, delay_s=fcfg.delay_s, onset_jerk_m_s3=fcfg.onset_jerk_m_s3)
            if fcfg.enabled
            else None
        )
        self._flown_params = None if self.flown is None else self.flown.params(cfg.t_s_s)
        self._escape_layout = EscapeLayout.of(ecfg)
        # the near field of a level camera at the planner's heading, and how far a
        # sample's shield plane lies ahead of the lens (for the climb limit of :meth:`_near_climb`)
        self._near_m = near_field_depth_m(camera, shield, rot_z(float(yaw_rad)))
        self._shield_ahead_m = shield.psi_x_m - float(camera.p_BC_B[0])
        self.yaw_rad = float(yaw_rad)
        self.yaw_rate_rad_s = math.radians(ecfg.yaw_rate_max_deg_s)
        # how far beyond the goal aim point the GOAL law aims (planner.arrival): its
        # command along the error vanishes at v = (k_p / k_v) d, so from this far it
        # runs at v_max (0: converge on the aim point, the thesis)
        law = self.design.goal
        self._carry_m = (
            cfg.limits.v_max_m_s * float(law.k_v[0]) / float(law.k_p[0]) if cfg.arrival.at_cruise else 0.0
        )
        self._rollout_reach_m = cfg.limits.v_max_m_s * (cfg.t_h_s + cfg.t_safety_s)
        # ... and beyond a route's aim, on the line to it
        self._corner_m = cfg.route.corner_carry_m
        self.P = {
            Mode.GOAL: lyapunov_matrix(self.design.goal.A_cl, self.design.goal.Q),
            Mode.ESCAPE: lyapunov_matrix(self.design.escape.A_cl, self.design.escape.Q),
        }

    # ------------------------------------------------------------------ guards

    def at_goal(self, goal: Goal, p_W: NDArray[np.float64], v_W: NDArray[np.float64]) -> bool:
        """G(GOAL -> DONE): on or past the goal plane x = x_g, at about zero velocity."""
        return bool(
            goal.reached(float(p_W[0]), self.cfg.goal_tolerance_m)
            and np.linalg.norm(v_W) <= self.cfg.stop_speed_m_s
        )

    def at_escape_point(
        self, point_W: NDArray[np.float64], p_W: NDArray[np.float64], v_W: NDArray[np.float64]
    ) -> bool:
        """G(ESCAPE -> GOAL): at the escape point, at about zero velocity."""
        return bool(
            np.linalg.norm(p_W - point_W) <= self.cfg.goal_tolerance_m
            and np.linalg.norm(v_W) <= self.cfg.stop_speed_m_s
        )

    def _escape_done(self, state: HybridState, p_W: NDArray[np.float64], v_W: NDArray[np.float64]) -> bool:
        """G(ESCAPE -> GOAL) at the planned state: the thesis's guard on the reference, or past the escape point."""
        if self.at_escape_point(state.reference_W, p_W, v_W):
            return True
        return bool(self._passed(state, p_W[None, :])[0])

    def _passed(self, state: HybridState, p_W: NDArray[np.float64]) -> NDArray[np.bool_]:
        """Which of the points ``p_W`` (N, 3) lie past the escape point being passed (all False when none is).

        Past: across the vertical plane through the escape point normal to the
        horizontal line from it to the carried reference (:meth:`_passing_reference`).
        """
        plane = self._passing_plane(state)
        if plane is None:
            return np.zeros(p_W.shape[0], dtype=bool)
        e, w = plane
        return (p_W[:, :2] - e) @ w >= 0.0

    def _passing_plane(self, state: HybridState) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
        """(escape point, unit horizontal direction on from it) of :meth:`_passed`'s plane, or None.

        None when no escape point is being passed: passing off, none held, or the
        reference not carried (it began within goal_tolerance_m: the thesis's guard).
        """
        if self.cfg.escape.pass_carry_m <= 0.0 or state.escape is None:
            return None
        e = state.escape.point_W
        u = state.reference_W[:2] - e[:2]
        n = float(np.linalg.norm(u))
        if n <= 0.0:
            return None
        return e[:2], u / n

    def _passing_reference(self, point_W: NDArray[np.float64], p0_W: NDArray[np.float64]) -> NDArray[np.float64]:
        """The ESCAPE law's reference for the escape point ``point_W``, from the rollout start ``p0_W``.

        ``point_W`` carried ``escape.pass_carry_m`` beyond it along the line from
        ``p0_W``; the point itself when that is off or the start lies within
        ``goal_tolerance_m`` of it (a copy either way). The line is 3-D: carried
        along the horizontal only, a point above a low obstacle is reached late in
        the climb (each axis's law runs on its own error), and every rollout toward
        it meets the obstacle's top.
        """
        return self._passing_references(np.asarray(point_W, dtype=float).reshape(1, 3), p0_W)[0]

    def _passing_references(self, points_W: NDArray[np.float64], p0_W: NDArray[np.float64]) -> NDArray[np.float64]:
        """:meth:`_passing_reference` of each of the points (M, 3), as a new (M, 3) array.

        The distance is the square root of the squares summed in order: the floats of
        numpy's norm of a 3-vector (a test compares them). A handful of points a
        search: plain floats, where each array operation would cost more than the
        arithmetic.
        """
        carry = self.cfg.escape.pass_carry_m
        out = np.array(points_W, dtype=float)
        if carry <= 0.0:
            return out
        x0, y0, z0 = np.asarray(p0_W, dtype=float).tolist()
        tol = self.cfg.goal_tolerance_m
        rows = out.tolist()
        for r in rows:
            d0, d1, d2 = r[0] - x0, r[1] - y0, r[2] - z0
            n = math.sqrt(d0 * d0 + d1 * d1 + d2 * d2)
            if n > tol:
                s = carry / n
                r[0], r[1], r[2] = r[0] + d0 * s, r[1] + d1 * s, r[2] + d2 * s
        return np.array(rows, dtype=float).reshape(out.shape)

    def _escape_point(self, state: HybridState) -> NDArray[np.float64]:
        """The escape point being flown to (the reference itself when none is held), a copy."""
        return (state.escape.point_W if state.escape is not None else state.reference_W).copy()

    # ------------------------------------------------------------------ Lyapunov

    def lyapunov(self, mode: Mode, x_s: NDArray[np.float64], reference_W: NDArray[np.float64]) -> float:
        """``V_mode(x_s - x_ref)`` with the reference at rest; 0 for DONE."""
        if mode is Mode.DONE:
            return 0.0
        e = x_s.copy()
        e[0::2] -= reference_W
        return lyapunov_value(self.P[mode], e)

    def _switch(
        self,
        stamp_s: float,
        state: HybridState,
        target: Mode,
        x_s: NDArray[np.float64],
        new_reference_W: NDArray[np.float64],
    ) -> ModeSwitch:
        v_src = self.lyapunov(state.mode, x_s, state.reference_W)
        v_tgt = self.lyapunov(target, x_s, new_reference_W)
        return ModeSwitch(
            stamp_s=stamp_s,
            source=state.mode,
            target=target,
            x_s=x_s.copy(),
            v_source=v_src,
            v_target=v_tgt,
            delta_v=v_src - v_tgt,  # eq. 4.13
            reference_W=np.asarray(new_reference_W, dtype=float).copy(),
        )

    def _to_goal(
        self, stamp_s: float, state: HybridState, x_s: NDArray[np.float64], aim: NDArray[np.float64], events: list[Event]
    ) -> HybridState:
        """The jump to GOAL toward ``aim`` from ``x_s``: its switch event appended, the state in GOAL."""
        events.append(self._switch(stamp_s, state, Mode.GOAL, x_s, aim))
        return _evolve(state, mode=Mode.GOAL, reference_W=aim, escape=None, switches=state.switches + 1)

    # ------------------------------------------------------------------ protocol

    def initial_state(self, vehicle_state: VehicleState, goal: Goal) -> HybridState:
        """GOAL mode toward ``goal``, clocks started at ``vehicle_state.stamp_s``."""
        if not all(math.isfinite(c) for c in (goal.x_m, goal.y_m, goal.z_m)):
            raise PlanningError(f"goal must be finite, got {goal!r}")
        now = float(vehicle_state.stamp_s)
        p = finite3("vehicle_state.p_W", vehicle_state.p_W)
        return HybridState(
            mode=Mode.GOAL,
            goal=goal,
            reference_W=goal.p_W,
            outcome=Outcome.RUNNING,
            escape=None,
            last_ok_s=now,
            best_distance_m=float(np.linalg.norm(goal.p_W - p)),
            last_progress_s=now,
        )

    def step(
        self,
        state: HybridState,
        vehicle_state: VehicleState,
        frame: DepthFrame | None,
        queue_end: TrajectorySample | None,
    ) -> tuple[HybridState, Trajectory | None, tuple[Event, ...]]:
        """One planning cycle (see :class:`app.planning.protocol.Planner`)."""
        if state.outcome is not Outcome.RUNNING:
            return state, None, ()
        now = float(vehicle_state.stamp_s)
        if not math.isfinite(now):
            raise PlanningError(f"vehicle_state.stamp_s must be finite, got {now!r}")
        p_veh = finite3("vehicle_state.p_W", vehicle_state.p_W)
        v_veh = finite3("vehicle_state.v_W", vehicle_state.v_W)
        events: list[Event] = []
        if self.flown is not None:
            state = _evolve(state, vehicle=vehicle_state)

        # progress toward the goal, measured on the vehicle (not the plan)
        dist = float(np.linalg.norm(state.goal.p_W - p_veh))
        if dist <= state.best_distance_m - self.cfg.goal_tolerance_m:
            state = _evolve(state, best_distance_m=dist, last_progress_s=now, scans=0)

        # where the next patch starts: the queued end, or the vehicle if the queue is
        # empty or already behind us; while a checked stop is flown, its sample a
        # replan lead ahead, and near its end the vehicle, with the stop's deceleration
        stop = state.stop
        if stop is not None and not self._ends_queue(stop, queue_end):
            stop = None  # something else was queued after it
            state = _evolve(state, stop=None)
        from_vehicle = True
        a_veh = np.zeros(3)  # the tilt the vehicle is taken to have: level, unless braking
        a0: NDArray[np.float64] | None
        if stop is not None and queue_end is not None and queue_end.t_s >= now - self.cfg.t_s_s:
            # braking along a checked stop: plan from its sample a replan lead ahead;
            # near its end, from the vehicle, braking as the stop has it now
            i = int(np.searchsorted(stop.t_s, now + self.cfg.replan_lead_s))
            if i < len(stop) - 1:
                start = stop.sample(i)
                t0, p0, v0, a0, yaw0 = start.t_s, start.p_W, start.v_W, start.a_W, start.yaw_rad
                from_vehicle = False
            else:
                a_veh = stop.a_W[min(int(np.searchsorted(stop.t_s, now)), len(stop) - 1)].copy()
        elif queue_end is not None and queue_end.t_s >= now - self.cfg.t_s_s:
            t0 = float(queue_end.t_s)
            p0 = finite3("queue_end.p_W", queue_end.p_W)
            v0 = finite3("queue_end.v_W", queue_end.v_W)
            a0 = finite3("queue_end.a_W", queue_end.a_W)
            yaw0 = float(queue_end.yaw_rad)
            if t0 - now > self.cfg.replan_lead_s:
                state = _evolve(state, last_ok_s=now)
                if state.mode is Mode.ESCAPE and self.cfg.escape.exit_when_goal_free and frame is not None:
                    early = self._exit_early(state, now, frame, queue_end, p_veh, float(vehicle_state.yaw_rad), events)
                    if early is not None:
                        return early
                return self._stuck_check(state, now, None, events)
            from_vehicle = False
        if from_vehicle:
            t0 = now
            p0 = p_veh
            v0 = v_veh
            a0 = a_veh  # the slew at j_max starts from it
            yaw0 = float(vehicle_state.yaw_rad)
        if not self.yawing or not math.isfinite(yaw0):
            yaw0 = self.yaw_rad
        x0 = _state_vector(p0, v0)

        # what the frame shows: the point memory, the seen map and the route over it
        if frame is not None:
            state, routed = self._perceive(state, frame, now, p0, dist)
            if routed is not None:
                events.append(routed)
        aim = self._near_climb(self._carried(state, p0, self._aim(state)), p0, p_veh, float(vehicle_state.yaw_rad))
        if state.mode is Mode.GOAL:
            state = _evolve(state, reference_W=aim)

        # guards on the planned state
        if state.mode is Mode.GOAL and self.at_goal(state.goal, p0, v0):
            events.append(self._switch(now, state, Mode.DONE, x0, state.goal.p_W))
            events.append(GoalReached(now, p0.copy()))
            done = _evolve(state, mode=Mode.DONE, outcome=Outcome.SUCCESS, switches=state.switches + 1)
            return done, None, tuple(events)
        if state.mode is Mode.ESCAPE and self._escape_done(state, p0, v0):
            state = self._to_goal(now, state, x0, aim, events)

        if frame is None:
            events.append(PatchDiscarded(now, state.mode, DiscardReason.NO_FRAME))
            return self._stuck_check(state, now, None, events)

        # f: the active law's rollout; from ESCAPE, the GOAL rollout first (its guard)
        plans: list[tuple[Mode, NDArray[np.float64]]] = []
        if state.mode is Mode.ESCAPE and self.cfg.escape.exit_when_goal_free:
            plans.append((Mode.GOAL, aim))
        plans.append((state.mode, state.reference_W))
        rollouts = [self.engine.rollout(_LAW[m], t0, p0, v0, ref, a0_W=a0) for m, ref in plans]
        verdicts = self._check(state, frame, rollouts)
        free = [i for i, v in enumerate(verdicts) if v.state is CollisionState.FREE]
        if free:
            mode, ref = plans[free[0]]
            rollout = rollouts[free[0]]
            if mode is not state.mode:
                # G(ESCAPE -> GOAL), path form: the way on to the goal is checked FREE
                state = self._to_goal(now, state, x0, aim, events)
        else:
            # the active law's collision decides where to search; else the GOAL one's
            hit = next((i for i in reversed(range(len(plans))) if verdicts[i].state is CollisionState.COLLISION), None)
            found = None
            if hit is None and state.scans > 0 and state.last_collision_W is not None and self._at_rest(v0, v_veh):
                # a yaw scan turned the camera: search again from the last collision
                # point, in the new view (the rollout must be checked FREE in it)
                found = self._escape(frame, state.last_collision_W, t0, p0, v0, state, a0)
                if found is not None and found[1] is None:
                    found = None
            if hit is None and found is None:
                events.append(PatchDiscarded(now, state.mode, DiscardReason.OUT_OF_VIEW))
                return self._discarded(
                    state,
                    now,
                    t0,
                    events,
                    out_of_view=True,
                    p0_W=p0,
                    v_veh_W=v_veh,
                    yaw0_rad=yaw0,
                    way_on=(rollouts[-1], verdicts[-1].blind),
                )
            if hit is not None:
                index = verdicts[hit].index
                assert index is not None
                q_c = rollouts[hit].p_W[index]
                events.append(CollisionPredicted(now, plans[hit][0], index, q_c.copy(), verdicts[hit].flown))
                turned = self._turned(state, frame, t0, p0, v0, a0, aim)
                if turned is not None:
                    # flown in GOAL at speed instead of an escape point's search
                    rollout, verdict, angle = turned
                    events.append(AimTurned(now, state.mode, angle, rollout.reference_W.copy()))
                    if state.mode is not Mode.GOAL:
                        state = self._to_goal(now, state, x0, aim, events)
                    faced = self._face(state, now, t0, p0, v0, v_veh, yaw0, rollout, verdict.blind, events)
                    if faced is not None:
                        return faced
                    return self._accept(state, now, rollout, yaw0, events)
                memory = self._recall(state, now)
                if state.mode is Mode.ESCAPE and verdicts[-1].state is CollisionState.COLLISION:
                    # the way to this escape point is blocked: remember it as a dead end
                    memory = memory + ((now, self._escape_point(state)),)
                state = _evolve(state, memory=memory, last_collision_W=q_c.copy())
                found = self._escape(frame, q_c, t0, p0, v0, state, a0)
            if found is None or (found[1] is None and state.mode is Mode.ESCAPE):
                # no way out found now; in ESCAPE keep the escape point already held
                reason = DiscardReason.NO_ESCAPE if found is None else DiscardReason.COLLISION
                events.append(PatchDiscarded(now, state.mode, reason))
                return self._discarded(state, now, t0, events, p0_W=p0, v_veh_W=v_veh, yaw0_rad=yaw0)
            esc, escape_rollout, ref = found
            # G fired (GOAL -> ESCAPE, or ESCAPE -> ESCAPE); R resets the reference
            events.append(self._switch(now, state, Mode.ESCAPE, x0, ref))
            state = _evolve(
                state,
                mode=Mode.ESCAPE,
                reference_W=ref,
                escape=esc,
                switches=state.switches + 1,
            )
            if escape_rollout is None:
                events.append(PatchDiscarded(now, state.mode, DiscardReason.COLLISION))
                return self._discarded(state, now, t0, events, p0_W=p0, v_veh_W=v_veh, yaw0_rad=yaw0)
            rollout = escape_rollout

        if free:
            faced = self._face(state, now, t0, p0, v0, v_veh, yaw0, rollout, verdicts[free[0]].blind, events)
            if faced is not None:
                return faced
        return self._accept(state, now, rollout, yaw0, events)

    def _face(
        self,
        state: HybridState,
        now: float,
        t0_s: float,
        p0_W: NDArray[np.float64],
        v0_W: NDArray[np.float64],
        v_veh_W: NDArray[np.float64],
        yaw0_rad: float,
        rollout: Rollout,
        blind: int,
        events: list[Event],
    ) -> tuple[HybridState, Trajectory | None, tuple[Event, ...]] | None:
        """A turn in place to face the admissible ``rollout`` from rest, or None to fly it.

        From rest the rollout's first samples lie in the camera's near field, where
        nothing is seen: they are flown blind (:func:`check_rollouts`) while they stay
        within half a shield of the start. Beside and close in front of the lens lies
        space no frame may ever have shown (an obstacle the vehicle came along with the
        camera facing away), and a rollout that leaves the start sideways sweeps the
        body into it. When its direction (to the first sample ``_FACE_M`` away) is more
        than ``escape.face_from_rest_deg`` off the heading, the vehicle first turns to
        face it; the next step checks the way on from that view.
        """
        limit = self.cfg.escape.face_from_rest_deg
        if limit <= 0.0 or not self.yawing or blind <= 1 or not self._at_rest(v0_W, v_veh_W):
            return None
        d = rollout.p_W[:, :2] - p0_W[:2]
        far = np.flatnonzero(np.einsum("ij,ij->i", d, d) >= _FACE_M**2)
        if not far.size:
            return None
        target = math.atan2(float(d[far[0], 1]), float(d[far[0], 0]))
        if abs(math.atan2(math.sin(target - yaw0_rad), math.cos(target - yaw0_rad))) <= math.radians(limit):
            return None
        patch = turn_in_place(p0_W, t0_s, self.cfg.t_s_s, yaw0_rad, target, self.yaw_rate_rad_s, _SCAN_SETTLE_S)
        events.append(FaceTurn(now, state.mode, yaw0_rad, float(patch.yaw_rad[-1])))
        state = _evolve(state, last_ok_s=now, tail=None, stop=None, queued=None)
        return self._stuck_check(state, now, patch, events)

    def _accept(
        self, state: HybridState, now: float, rollout: Rollout, yaw0_rad: float, events: list[Event]
    ) -> tuple[HybridState, Trajectory | None, tuple[Event, ...]]:
        """Queue the kept part of the admissible ``rollout`` (its checked tail held for a stop)."""
        yaw = self._yaw(rollout, yaw0_rad)
        arrival = self._arrive(state, rollout, yaw)
        if arrival is not None:
            # flown to rest on the plane: nothing after it is planned but DONE
            state = _evolve(
                state,
                last_ok_s=now,
                tail=None,
                stop=None,
                queued=arrival,
                trail_W=_extend_trail(state.trail_W, arrival.p_W),
            )
            return self._stuck_check(state, now, arrival, events)
        keep, held = self._keep(state, rollout)
        if held:
            keep = self._stoppable(rollout, keep)
        patch = rollout.patch(keep, yaw)
        tail = None
        if held:
            tail = rollout.patch(len(rollout) - 1, yaw, start=keep)
        state = _evolve(
            state, last_ok_s=now, tail=tail, stop=None, queued=patch, trail_W=_extend_trail(state.trail_W, patch.p_W)
        )
        return self._stuck_check(state, now, patch, events)

    def _exit_early(
        self,
        state: HybridState,
        now: float,
        frame: DepthFrame,
        queue_end: TrajectorySample,
        p_veh_W: NDArray[np.float64],
        yaw_veh_rad: float,
        events: list[Event],
    ) -> tuple[HybridState, Trajectory | None, tuple[Event, ...]] | None:
        """G(ESCAPE -> GOAL), path form, at a frame while the queue still reaches beyond the replan lead.

        The patches are T_h long and planned where the queue runs out, so the guard
        would be looked at about once a T_h: an ESCAPE patch that slows into its
        escape point is flown to its end even when the way to the goal opened early
        in it. Here the GOAL rollout from the queued ESCAPE patch's sample
        ``replan_lead_s`` ahead is checked against the frame; when it is FREE, the
        switch fires there and the GOAL patch replaces the rest of the queue (a push
        earlier than the queued end is a re-plan). None when it is not FREE, or the
        queue ends in something else than that patch.
        """
        q = state.queued
        if q is None or not self._ends_queue(q, queue_end):
            return None
        i = int(np.searchsorted(q.t_s, now + self.cfg.replan_lead_s))
        if i >= len(q) - 1:
            return None
        s = q.sample(i)
        yaw0 = s.yaw_rad if self.yawing and math.isfinite(s.yaw_rad) else self.yaw_rad
        aim = self._near_climb(self._carried(state, s.p_W, self._aim(state)), s.p_W, p_veh_W, yaw_veh_rad)
        rollout = self.engine.rollout(LawMode.GOAL, s.t_s, s.p_W, s.v_W, aim, a0_W=s.a_W)
        verdict = self._check(state, frame, [rollout])[0]
        if verdict.state is not CollisionState.FREE:
            return None
        state = self._to_goal(now, state, _state_vector(s.p_W, s.v_W), aim, events)
        return self._accept(state, now, rollout, yaw0, events)

    # ------------------------------------------------------------------ helpers

    def _aim(self, state: HybridState) -> NDArray[np.float64]:
        """The GOAL law's reference: the route's aim point, or the goal aim point."""
        return state.route.aim_W if state.route is not None else state.goal.p_W

    def _carried(self, state: HybridState, p0_W: NDArray[np.float64], aim_W: NDArray[np.float64]) -> NDArray[np.float64]:
        """``aim_W`` as the GOAL law flies it from ``p0_W``.

        The law's command along its error vanishes at v = (k_p / k_v) d, so it slows
        into its reference. Toward the goal (no route, or one in straight sight of
        it), once the plane is near enough for the law to slow within a rollout, the
        reference is carried ``v_max k_v / k_p`` beyond it along +x
        (``arrival.at_cruise``), so that the rollouts cross the plane at cruise
        (:meth:`_arrive` stops them on it); farther out the law saturates at v_max
        anyway and the aim is left as it is. A route's aim (not in sight of the goal)
        is a corner to pass: it is carried ``route.corner_carry_m`` on, along the
        line from ``p0_W`` to it, so that the law passes it instead of creeping up to
        it (the route is found again as the aim is reached).
        """
        route = state.route
        if route is not None and not route.direct:
            # a corner of the route: passed, not stopped at (route.corner_carry_m)
            d = aim_W[:2] - p0_W[:2]
            n = float(np.linalg.norm(d))
            if self._corner_m <= 0.0 or n <= self.cfg.goal_tolerance_m:
                return aim_W  # (at the aim the route is found again at once)
            out = aim_W.copy()
            out[:2] += d * (self._corner_m / n)
            return out
        if self._carry_m <= 0.0:
            return aim_W
        if state.goal.x_m - float(p0_W[0]) >= self._carry_m + self._rollout_reach_m:
            return aim_W
        return aim_W + np.array([self._carry_m, 0.0, 0.0])

    def _arrive(self, state: HybridState, rollout: Rollout, yaw: float | NDArray[np.float64]) -> Trajectory | None:
        """The patch that stops on the goal plane, or None (``arrival.at_cruise``).

        When a GOAL rollout toward the carried aim (:meth:`_carried`) crosses the plane,
        the patch is the rollout up to its earliest sample within T_h from which an
        S-curve stop at ``a_max`` and ``j_max`` (:func:`stop_along`, within the
        thrust budget and onset) ends at rest on or past the plane and on the rest of
        the rollout, which was checked; then that stop. The planned state at its end
        satisfies G(GOAL -> DONE). None when no such sample exists (the next
        patches come nearer).
        """
        if self._carry_m <= 0.0 or state.mode is not Mode.GOAL:
            return None
        route = state.route
        if route is not None and not route.direct:
            return None
        x_g = state.goal.x_m
        P = rollout.p_W
        if float(P[-1, 0]) < x_g:
            return None
        lim = self.cfg.limits
        s_cum = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(P, axis=0), axis=1))])
        for k in range(0, min(self.engine.n_h, len(P) - 2) + 1):
            stop_m, rest_m = stop_reach(rollout, lim, k, max_boost=1.0)
            if stop_m > rest_m or float(np.interp(float(s_cum[k]) + stop_m, s_cum, P[:, 0])) < x_g:
                continue
            yaw_all = np.broadcast_to(np.asarray(yaw, dtype=float), rollout.t_s.shape).copy()
            full = Trajectory(rollout.t_s, P, rollout.v_W, rollout.a_W, yaw_all)
            stop = stop_along(
                full.slice(k),
                lim.a_max_m_s2,
                lim.j_max_m_s3,
                max_boost=1.0,
                drag_per_s=lim.drag_per_s,
                onset_jerk_m_s3=lim.onset_jerk_m_s3,
                budget_m_s2=lim.thrust_budget_m_s2(),
            )
            if not state.goal.reached(float(stop.p_W[-1, 0]), self.cfg.goal_tolerance_m):
                continue
            return stop if k == 0 else Trajectory.concat([full.slice(1, k + 1), stop])
        return None

    def _near_climb(
        self, aim_W: NDArray[np.float64], p0_W: NDArray[np.float64], p_veh_W: NDArray[np.float64], yaw_veh_rad: float
    ) -> NDArray[np.float64]:
        """``aim_W`` as flown from the rollout start ``p0_W`` (the vehicle at ``p_veh_W``, heading ``yaw_veh_rad``).

        From a start whose shield lies inside the camera's near field, the aim's
        altitude is moved toward the start's until it is no steeper than
        ``escape.near_climb_deg`` (see :class:`~app.config.EscapeConfig`).
        """
        climb = self.cfg.escape.near_climb_deg
        if climb <= 0.0:
            return aim_W
        # the start's shield plane, ahead of the lens along the heading
        yaw = yaw_veh_rad if self.yawing and math.isfinite(yaw_veh_rad) else self.yaw_rad
        ahead = float((p0_W[0] - p_veh_W[0]) * math.cos(yaw) + (p0_W[1] - p_veh_W[1]) * math.sin(yaw))
        if ahead + self._shield_ahead_m >= self._near_m:
            return aim_W
        return climb_limited(p0_W, aim_W, climb)

    def _perceive(
        self, state: HybridState, frame: DepthFrame, now: float, p0_W: NDArray[np.float64], dist_m: float
    ) -> tuple[HybridState, RoutePlanned | None]:
        """``state`` with ``frame``'s returns in the point memory and the seen map.

        While the route is followed (``route_until_m``, set where the vehicle was
        blocked at rest, :meth:`_discarded`) and the vehicle, ``dist_m`` from the goal
        aim point, has not come ``route.release_m`` closer, the route is looked for
        again from the planned state ``p0_W`` every ``route.replan_s``, and at once
        when its aim is reached. A route shorter by
        ``goal_tolerance_m`` than the best so far is progress; one the map has made
        longer than the best becomes the new best (nothing else would ever count
        as progress after a detour was found).
        """
        vcfg = self.cfg.views
        if vcfg.enabled:
            state = _evolve(state, views=self._views(state.views, frame))
        mcfg, rcfg = self.cfg.point_memory, self.cfg.route
        if not (mcfg.enabled or rcfg.enabled):
            return state, None
        reach = max(mcfg.max_range_m if mcfg.enabled else 0.0, rcfg.max_range_m if rcfg.enabled else 0.0)
        pts, depth = frame_returns(frame, mcfg.columns, reach)
        if mcfg.enabled:
            seen = state.seen or PointMemory(mcfg.keep_s, mcfg.voxel_m, mcfg.columns, mcfg.max_range_m, mcfg.radius_m)
            state = _evolve(state, seen=seen.add_returns(pts, frame.stamp_s, depth))
        if not rcfg.enabled:
            return state, None
        smap = state.seen_map or SeenMap(rcfg.cell_m, float(state.goal.z_m), rcfg.band_m)
        state = _evolve(state, seen_map=smap.add(pts, depth, rcfg.max_range_m))
        if state.route_until_m is None:
            return state, None
        if dist_m <= state.route_until_m:
            # far enough past where it was blocked: aim at the goal again
            state = _evolve(state, route=None, route_until_m=None, best_route_m=math.inf)
            return state, RoutePlanned(now, state.goal.p_W.copy(), dist_m, True)
        route = state.route
        reached = (
            route is not None
            and not route.direct
            and float(np.linalg.norm(route.aim_W[:2] - p0_W[:2])) <= self.cfg.goal_tolerance_m
        )
        if not (reached or now - state.route_s >= rcfg.replan_s):
            return state, None
        before = self._aim(state)
        route = find_route(state.seen_map, p0_W, state.goal.p_W, rcfg)
        state = _evolve(state, route=route, route_s=now)
        if route is None:
            return state, None
        # an event when the aim moves (a new route), not at every look
        moved = float(np.linalg.norm(route.aim_W - before)) > rcfg.cell_m
        tol = self.cfg.goal_tolerance_m
        if route.length_m <= state.best_route_m - tol:
            state = _evolve(state, best_route_m=route.length_m, last_progress_s=now, scans=0)
        elif route.length_m > state.best_route_m:
            state = _evolve(state, best_route_m=route.length_m)
        return state, (RoutePlanned(now, route.aim_W.copy(), route.length_m, route.direct) if moved else None)

    def _views(self, views: tuple[View, ...], frame: DepthFrame) -> tuple[View, ...]:
        """``views`` younger than ``views.keep_s`` at ``frame``, with ``frame``'s when the newest is ``every_s`` old.

        A frame older than the newest view (a replay started again) starts them afresh.
        """
        vcfg = self.cfg.views
        t = float(frame.stamp_s)
        if views:
            if t < views[-1].stamp_s:
                views = ()
            elif t - views[0].stamp_s <= vcfg.keep_s and t - views[-1].stamp_s < vcfg.every_s:
                return views  # (most frames: none expires, none is due)
        kept = tuple(v for v in views if t - v.stamp_s <= vcfg.keep_s)
        if not kept or t - kept[-1].stamp_s >= vcfg.every_s:
            kept += (self.checker.view(frame),)
        return kept

    def _check(
        self, state: HybridState, frame: DepthFrame, rollouts: list[Rollout], until_free: bool = False
    ) -> list[RolloutCheck]:
        """:func:`check_rollouts` of ``rollouts`` in ``frame``, with the state's memory, map and earlier views.

        With ``planner.flown``, the first FREE rollout (the one every caller flies)
        is held to its flown path too (:meth:`_flown_check`): a COLLISION there is the
        rollout's verdict, and the next FREE one is looked at in the same way.
        """
        verdicts = check_rollouts(self.checker, frame, rollouts, state.seen, state.seen_map, state.views, until_free)
        if self.flown is None or state.vehicle is None:
            return verdicts
        i = 0
        while True:
            i = next((j for j in range(i, len(verdicts)) if verdicts[j].state is CollisionState.FREE), len(verdicts))
            if i == len(verdicts):
                if until_free and len(verdicts) < len(rollouts) and verdicts and verdicts[-1].flown:
                    # the first FREE one was the last checked: check on past it
                    verdicts += check_rollouts(
                        self.checker, frame, rollouts[i:], state.seen, state.seen_map, state.views, until_free
                    )
                    continue
                return verdicts
            flown = self._flown_check(state, frame, rollouts[i])
            if flown is None:
                return verdicts
            verdicts[i] = flown
            i += 1

    def _flown_check(self, state: HybridState, frame: DepthFrame, plan: Rollout) -> RolloutCheck | None:
        """The COLLISION of ``plan``'s flown path, or None when it is clear or near enough the plan.

        The path (:meth:`_flown_at`) is checked only where it strays more than
        ``flown.deviation_m`` from the plan, with the state's memory, map and views.
        Where it leaves the view is not held against it (the plan was checked
        there), but a sample beyond that which the frame shows in collision is.
        """
        flown = self._flown_at(state, plan.t_s, plan.p_W, plan.v_W, plan.a_W)
        if flown is None or flown[1] <= self.cfg.flown.deviation_m:
            return None
        path = Rollout(plan.mode, plan.t_s, flown[0], plan.v_W, plan.a_W, plan.reference_W)
        check = check_rollouts(self.checker, frame, [path], state.seen, state.seen_map, state.views)[0]
        if check.state is CollisionState.COLLISION:
            index = check.index
        else:
            hits = np.flatnonzero(check.states == _COLLISION)
            if not hits.size:
                return None
            index = int(hits[0])
        out = object.__new__(RolloutCheck)
        out.__dict__.update(check.__dict__)
        out.__dict__.update(state=CollisionState.COLLISION, index=index, flown=True)
        return out

    def _flown_at(
        self,
        state: HybridState,
        t_s: NDArray[np.float64],
        P: NDArray[np.float64],
        V: NDArray[np.float64],
        A: NDArray[np.float64],
    ) -> tuple[NDArray[np.float64], float] | None:
        """(positions, largest distance to the plan): the vehicle predicted at a plan from the queued end.

        The setpoints it will fly are the queue from its state's time (the stop
        being braked along, or the last patch, up to the plan's start ``t_s[0]``)
        and then the plan (positions ``P``, velocities ``V``, accelerations ``A``);
        :meth:`app.planning.loop.FlownPath.fly` flies them from the vehicle's state.
        Samples already past are where the vehicle is. None without a vehicle
        state, or when the whole plan is past.
        """
        veh = state.vehicle
        if self.flown is None or veh is None:
            return None
        now = float(veh.stamp_s)
        if len(t_s) < 2 or float(t_s[-1]) <= now:
            return None
        t0 = float(t_s[0])
        lead = None
        for q in (state.stop, state.queued):
            if q is not None and len(q) and float(q.t_s[0]) <= t0 + 1e-9 and float(q.t_s[-1]) >= t0 - 1e-9:
                # its samples from a delay before now up to the plan's start
                half = 0.5 * self.cfg.t_s_s
                lo = int(np.searchsorted(q.t_s, now - self.flown.delay_s - self.cfg.t_s_s - 1e-9))
                hi = int(np.searchsorted(q.t_s, t0 - half))
                if lo < hi:
                    lead = (q.p_W[lo:hi], q.v_W[lo:hi], q.a_W[lo:hi])
                break
        return self.flown.fly(now, veh.p_W, veh.v_W, veh.R_WB, t_s, P, V, A, lead, self._flown_params)

    def _ends_queue(self, traj: Trajectory, queue_end: TrajectorySample | None) -> bool:
        """Whether ``queue_end`` is ``traj``'s last sample (nothing was queued after it)."""
        return (
            queue_end is not None
            and abs(float(queue_end.t_s) - float(traj.t_s[-1])) < 0.5 * self.cfg.t_s_s
            and same_point(queue_end.p_W, traj.p_W[-1], 1e-6)
        )

    def _at_rest(self, v0_W: NDArray[np.float64], v_veh_W: NDArray[np.float64]) -> bool:
        lim = self.cfg.stop_speed_m_s
        return float(np.linalg.norm(v0_W)) <= lim and float(np.linalg.norm(v_veh_W)) <= lim

    def _yaw(self, rollout: Rollout, yaw0_rad: float) -> float | NDArray[np.float64]:
        """Headings of the rollout's samples: fixed, held, or following the velocity."""
        if not self.yawing:
            return self.yaw_rad
        ecfg = self.cfg.escape
        if ecfg.yaw_follow_speed_m_s <= 0.0:
            return yaw0_rad
        return follow_yaw(rollout.v_W, yaw0_rad, ecfg.yaw_follow_speed_m_s, self.yaw_rate_rad_s, self.cfg.t_s_s)

    def _scan(
        self, state: HybridState, now: float, t0_s: float, p0_W: NDArray[np.float64], yaw0_rad: float, events: list[Event]
    ) -> tuple[HybridState, Trajectory] | None:
        """Turn in place to the next heading of the scan, or None when it is used up.

        The headings are the one toward the goal and that one +-``escape.yaw_scan_deg``
        (the side of the goal line first); each one closer than 10 deg to the current
        heading is skipped. The forward camera then sees beside the vehicle, and the
        next step searches again from the last collision point in that view.
        """
        nxt = self._next_scan(state, p0_W, yaw0_rad)
        if nxt is None:
            return None
        k, target = nxt
        patch = turn_in_place(p0_W, t0_s, self.cfg.t_s_s, yaw0_rad, target, self.yaw_rate_rad_s, _SCAN_SETTLE_S)
        events.append(YawScan(now, state.mode, yaw0_rad, float(patch.yaw_rad[-1])))
        # the turn is the way on: the progress clock restarts at its end (at most three
        # headings per place, reset by progress or a back-out)
        state = _evolve(state, last_ok_s=now, tail=None, stop=None, queued=None, scans=k + 1, last_progress_s=float(patch.t_s[-1]))
        return state, patch

    def _next_scan(
        self, state: HybridState, p0_W: NDArray[np.float64], yaw0_rad: float
    ) -> tuple[int, float] | None:
        """(index, heading) of the scan's next heading (see :meth:`_scan`), or None when used up."""
        d_goal = self._aim(state) - p0_W
        g = math.atan2(float(d_goal[1]), float(d_goal[0]))
        side = 1.0 if float(d_goal[1]) >= 0.0 else -1.0
        x = math.radians(self.cfg.escape.yaw_scan_deg)
        targets = (g, g + side * x, g - side * x)
        k = state.scans
        while k < len(targets):
            if abs(math.atan2(math.sin(targets[k] - yaw0_rad), math.cos(targets[k] - yaw0_rad))) >= _SCAN_SKIP_RAD:
                return k, targets[k]
            k += 1
        return None

    def _recall(self, state: HybridState, now: float) -> tuple[tuple[float, NDArray[np.float64]], ...]:
        """The remembered dead-end escape points younger than ``escape.memory_s``."""
        keep_s = self.cfg.escape.memory_s
        return tuple(m for m in state.memory if now - m[0] < keep_s)

    def _turned(
        self,
        state: HybridState,
        frame: DepthFrame,
        t0_s: float,
        p0_W: NDArray[np.float64],
        v0_W: NDArray[np.float64],
        a0_W: NDArray[np.float64] | None,
        aim_W: NDArray[np.float64],
    ) -> tuple[Rollout, RolloutCheck, float] | None:
        """The first FREE GOAL rollout toward ``aim_W`` turned about ``p0_W`` by +-each ``escape.turn_aim_deg``.

        (rollout, its check, the turn in degrees), or None when none is FREE (or none
        is configured). The aim is turned in the horizontal plane, at its distance
        and altitude; of each pair of turns, the one to the goal line's side comes
        first (to the left, toward +y, from on or right of the line y = y_g, as for
        an aim ahead along +x). The rollouts are checked in one batch, as the
        active law's is: frame, point memory, seen map and earlier views.
        """
        turns = self.cfg.escape.turn_aim_deg
        if not turns:
            return None
        d_x, d_y = float(aim_W[0] - p0_W[0]), float(aim_W[1] - p0_W[1])
        left = float(p0_W[1]) <= float(state.goal.p_W[1])
        angles = [a for deg in turns for a in ((deg, -deg) if left else (-deg, deg))]
        refs = []
        for deg in angles:
            c, s = math.cos(math.radians(deg)), math.sin(math.radians(deg))
            ref = aim_W.copy()
            ref[0] = p0_W[0] + c * d_x - s * d_y
            ref[1] = p0_W[1] + s * d_x + c * d_y
            refs.append(ref)
        rollouts = self.engine.rollouts(LawMode.GOAL, t0_s, p0_W, v0_W, refs, a0_W=a0_W)
        verdicts = self._check(state, frame, rollouts, until_free=True)  # the first FREE one is flown
        for rollout, verdict, deg in zip(rollouts, verdicts, angles):
            if verdict.state is CollisionState.FREE:
                return rollout, verdict, deg
        return None

    def _escape(
        self,
        frame: DepthFrame,
        q_collision_W: NDArray[np.float64],
        t0_s: float,
        p0_W: NDArray[np.float64],
        v0_W: NDArray[np.float64],
        state: HybridState,
        a0_W: NDArray[np.float64] | None = None,
    ) -> tuple[EscapeResult, Rollout | None, NDArray[np.float64]] | None:
        """The escape point (section 3.3), its rollout when one is admissible, and the ESCAPE law's reference.

        The candidates of the search are ranked
        (:func:`~app.perception.escape.rank_candidates`: closest first in the thesis
        preset; toward the goal line and away from remembered dead ends otherwise)
        and checked in that order until enough are found
        (:func:`~app.perception.escape.pick_free`); the first FREE one is the
        thesis's escape point. The path to it matters too:
        the ESCAPE law flies straight at it and may clip the obstacle's corner, so the
        first ``escape.max_rollouts`` FREE candidates are rolled out and checked in
        one batch, and the first whose whole rollout is FREE wins. (Rolling out the
        best one alone first saved the others only rarely: in lockstep flights over
        10 worlds its rollout was FREE in 21 of 378 searches.) With
        ``escape.pass_carry_m`` each is rolled out toward its carried reference (:meth:`_passing_reference`), which is the
        reference returned; falling back to the point itself where that rollout is
        not FREE was tried and is slower (the law then converges on the point). When
        none is, the best FREE candidate is returned with no rollout. None when no
        candidate is FREE.
        """
        ecfg = self.cfg.escape
        pts, dirs, dist = self._escape_layout.candidates(q_collision_W)
        memory_W = np.array([m[1] for m in state.memory]).reshape(-1, 3) if state.memory else None
        order = rank_candidates(pts, dist, ecfg, state.goal.p_W[1:], memory_W)
        tries, checked = pick_free(self.checker, frame, pts, order, ecfg, ecfg.max_rollouts)
        if tries.size == 0:
            return None

        def result(k: int) -> EscapeResult:
            return EscapeResult(
                point_W=pts[k].copy(),
                direction=EscapeDirection(int(dirs[k])),
                distance_m=float(dist[k]),
                checked=checked,
            )

        refs = self._passing_references(pts[tries], p0_W)
        rollouts = self.engine.rollouts(LawMode.ESCAPE, t0_s, p0_W, v0_W, list(refs), a0_W=a0_W)
        verdicts = self._check(state, frame, rollouts, until_free=True)  # the first FREE one is flown
        for i, (rollout, verdict) in enumerate(zip(rollouts, verdicts)):
            if verdict.state is CollisionState.FREE:
                return result(int(tries[i])), rollout, refs[i].copy()
        return result(int(tries[0])), None, refs[0].copy()

    def _stoppable(self, rollout: Rollout, keep: int) -> int:
        """``keep`` cut back to the last sample from which a stop ends on the rest of the rollout.

        The stop is the hardest :func:`stop_along` may fly (:func:`stop_fits`), within
        what the autopilot can (:class:`app.config.LimitsConfig`'s thrust budget and
        onset). A patch accelerating hard at speed may otherwise end where braking
        takes longer than the checked tail, and a later discard would stop it past
        what was checked. When no sample qualifies (a rollout slowing into its
        reference on a short path), the whole ``keep`` stays.
        """
        if not 1 <= keep < len(rollout):
            raise PlanningError(f"stop: keep {keep} outside the rollout (1..{len(rollout) - 1})")
        T = float(rollout.t_s[1] - rollout.t_s[0])
        # one compiled call: the test at keep, then a bisection (the stop grows and
        # the rest shrinks along the rollout), each test stop_fits's
        return int(stoppable_kernel(rollout.p_W, rollout.v_W, rollout.a_W, keep, T, *self._stop_limits))

    def _keep(self, state: HybridState, rollout: Rollout) -> tuple[int, bool]:
        """(samples of the rollout to keep, whether its checked tail is held for a stop).

        T_h, cut at the first exit-guard sample; the tail is held after a full T_h,
        and after a cut where the rollout passes its escape point (:meth:`_passed`),
        which it does at speed.
        """
        escape = state.mode is Mode.ESCAPE
        plane = self._passing_plane(state) if escape else None
        (e0, e1), (w0, w1) = ((0.0, 0.0), (0.0, 0.0)) if plane is None else (plane[0].tolist(), plane[1].tolist())
        tol = self.cfg.goal_tolerance_m
        keep, held = keep_kernel(
            rollout.p_W,
            rollout.v_W,
            self.engine.n_h,
            self.cfg.stop_speed_m_s**2,
            escape,
            state.goal.x_m - tol,
            np.asarray(state.reference_W, dtype=float),
            tol**2,
            plane is not None,
            e0,
            e1,
            w0,
            w1,
        )
        return int(keep), bool(held)

    def _discarded(
        self,
        state: HybridState,
        now: float,
        t0_s: float,
        events: list[Event],
        out_of_view: bool = False,
        p0_W: NDArray[np.float64] | None = None,
        v_veh_W: NDArray[np.float64] | None = None,
        yaw0_rad: float | None = None,
        way_on: tuple[Rollout, int] | None = None,
    ) -> tuple[HybridState, Trajectory | None, tuple[Event, ...]]:
        """No admissible rollout.

        When the last accepted rollout's checked tail continues the queue, queue a
        stop along it (:func:`stop_along`): its positions were checked, against the
        frame it was planned with, and a stop on them is where the vehicle is safe
        whatever the next frames show (the queued patch alone ends at speed, and the
        streamer's brake from there would run on into space no frame has shown).
        When the rollouts only left the view (no collision predicted), the tail is
        flown on at speed as far as the stop still fits on it (``latest``); after a
        predicted collision the stop starts at once. The next cycles plan from the
        stop as it is flown. When nothing has been admissible for
        ``escape.backout_after_s`` and the vehicle is at rest, yaw-scan or back out
        (:meth:`_scan`, :meth:`_backout`); while a heading of the scan is left, a
        vehicle still creeping is waited for (up to three times as long) before it
        backs out. When the rollouts only left the view, ``way_on`` (the active
        law's rollout and its blind samples) is faced first
        instead of a back-out, when it leaves sideways (:meth:`_face`): the back-out
        is for a way blocked, and it leads away from the goal. Otherwise nothing:
        the queue flies on, and the streamer brakes to a hold where it runs dry.
        """
        tail = state.tail
        state = _evolve(state, tail=None)
        if tail is not None and abs(float(tail.t_s[0]) - t0_s) < 0.5 * self.cfg.t_s_s and bool(np.any(tail.v_W[0])):
            lim = self.cfg.limits
            stop = stop_along(
                tail,
                lim.a_max_m_s2,
                lim.j_max_m_s3,
                latest=out_of_view,
                drag_per_s=lim.drag_per_s,
                onset_jerk_m_s3=lim.onset_jerk_m_s3,
                budget_m_s2=lim.thrust_budget_m_s2(),
            )
            events.append(TailQueued(now, state.mode, len(stop)))
            return self._stuck_check(_evolve(state, last_ok_s=now, stop=stop, queued=None), now, stop, events)
        ecfg = self.cfg.escape
        resting = (
            p0_W is not None
            and v_veh_W is not None
            and now - state.last_ok_s >= ecfg.backout_after_s
            and float(np.linalg.norm(v_veh_W)) <= self.cfg.stop_speed_m_s
        )
        rcfg = self.cfg.route
        if resting and rcfg.enabled and p0_W is not None:
            # blocked at rest: from here the GOAL law follows the route over what has
            # been seen, until the vehicle is release_m closer to the goal
            until = float(np.linalg.norm(state.goal.p_W - p0_W)) - rcfg.release_m
            if state.route_until_m is None:
                # the next step finds the route and checks the way to its aim first; a
                # scan or back-out now would look toward the goal instead
                state = _evolve(state, route_until_m=until, route_s=-math.inf, best_route_m=math.inf)
                return self._stuck_check(state, now, None, events)
            if until < state.route_until_m:
                state = _evolve(state, route_until_m=until)
        # a turn only from a vehicle that has settled: one still creeping at the stop
        # speed (the autopilot's velocity integrator winds up in flight) drifts on
        # while it turns, toward the obstacle it stopped in front of
        settled = resting and v_veh_W is not None and float(np.linalg.norm(v_veh_W)) <= _SCAN_REST_FRACTION * self.cfg.stop_speed_m_s
        if resting and ecfg.yaw_scan_deg > 0.0 and p0_W is not None and yaw0_rad is not None:
            if settled:
                scanned = self._scan(state, now, t0_s, p0_W, yaw0_rad, events)
                if scanned is not None:
                    return self._stuck_check(scanned[0], now, scanned[1], events)
            elif (
                now - state.last_ok_s < _SCAN_WAIT_FACTOR * ecfg.backout_after_s
                and self._next_scan(state, p0_W, yaw0_rad) is not None
            ):
                # a heading is left to look from: wait for the vehicle to settle
                # rather than back out (a back-out keeps the heading it starts with,
                # and from a heading away from the goal every way on leaves the view)
                return self._stuck_check(state, now, None, events)
        if resting and way_on is not None and p0_W is not None and v_veh_W is not None and yaw0_rad is not None:
            rollout, blind = way_on
            faced = self._face(state, now, t0_s, p0_W, rollout.v_W[0], v_veh_W, yaw0_rad, rollout, blind, events)
            if faced is not None:
                return faced
        if resting and ecfg.backout_m > 0.0 and p0_W is not None:
            backed = self._backout(state, now, t0_s, p0_W, events, yaw0_rad)
            if backed is not None:
                return self._stuck_check(backed[0], now, backed[1], events)
        return self._stuck_check(state, now, None, events)

    def _backout(
        self,
        state: HybridState,
        now: float,
        t0_s: float,
        p0_W: NDArray[np.float64],
        events: list[Event],
        yaw0_rad: float | None = None,
    ) -> tuple[HybridState, Trajectory] | None:
        """Retrace up to ``escape.backout_m`` of the trail, from its point nearest ``p0_W``.

        A forward camera at rest close in front of obstacles sees neither beside
        itself (every sideways shield is OUT_OF_VIEW) nor past them: the search fails
        frame after frame on the same view. The trail behind was checked FREE when it
        was planned, so it is flown again backwards, at rest to rest, and the next
        search sees the pocket from further back, wider. Its loops (where it went on
        and came back, as after an earlier back-out) are cut out (:func:`untangle`),
        its sharp corners are flown from rest to rest (:func:`retrace`), and it ends
        before the first vertex that comes nearer a remembered point than the
        memory's radius and ``_BACKOUT_MARGIN_M`` (and than the vehicle is now). The
        escape point held, whose way was blocked, is remembered as a dead end; the
        trail is consumed, so repeated back-outs go further back until it is used up.
        None when less than one trail step is left, or after ``escape.backout_max``
        back-outs.
        """
        trail = state.trail_W
        if trail.shape[0] < 2 or state.backouts >= self.cfg.escape.backout_max:
            return None
        i_near = int(np.argmin(np.einsum("ij,ij->i", trail - p0_W, trail - p0_W)))
        # path vertex q >= 1 is trail point i_near - (q - 1); its loops (the trail
        # went on and came back) are cut, so no stretch of it is flown twice, and
        # it is flown up to backout_m
        full = np.vstack([p0_W, trail[i_near::-1]])
        q = untangle(full, _TRAIL_LOOP_M)
        reach = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(full[q], axis=0), axis=1))])
        q = q[: min(int(np.searchsorted(reach, self.cfg.escape.backout_m)) + 1, len(q))]
        if state.seen is not None and len(state.seen):
            # the trail was checked against the frames it was planned with; what has
            # been seen since (an obstacle it passes close by) ends the back-out short
            r = state.seen.radius_m + _BACKOUT_MARGIN_M
            hit = first_intrusion(state.seen.distance(full[q], r), r)
            if hit is not None:
                q = q[:hit]
        path = full[q]
        length = float(np.sum(np.linalg.norm(np.diff(path, axis=0), axis=1))) if len(q) > 1 else 0.0
        if length < _TRAIL_STEP_M:
            return None
        patch = retrace(
            path,
            t0_s,
            self.cfg.t_s_s,
            min(self.cfg.escape.backout_speed_m_s, self.cfg.limits.v_max_m_s),
            self.cfg.limits.a_max_m_s2 / 2.0,
            yaw0_rad if (self.yawing and yaw0_rad is not None) else self.yaw_rad,
        )
        memory = self._recall(state, now)
        if state.mode is Mode.ESCAPE:
            memory = memory + ((now, self._escape_point(state)),)
        events.append(BackedOut(now, state.mode, path[-1].copy(), length))
        # the trail up to the back-out's end stays (a further back-out continues it)
        new_trail = trail[: i_near - int(q[-1]) + 2]
        # going back is the way on: the progress clock restarts from the retrace's end
        # (at most backout_max times, so a pocket cannot be re-entered forever)
        state = _evolve(
            state,
            last_ok_s=now,
            memory=memory,
            trail_W=new_trail,
            tail=None,
            stop=None,
            backouts=state.backouts + 1,
            queued=None,
            scans=0,
            best_distance_m=float(np.linalg.norm(state.goal.p_W - path[-1])),
            last_progress_s=float(patch.t_s[-1]),
        )
        return state, patch

    def _stuck_check(
        self, state: HybridState, now: float, patch: Trajectory | None, events: list[Event]
    ) -> tuple[HybridState, Trajectory | None, tuple[Event, ...]]:
        found = stuck_reason(now, state.last_ok_s, state.last_progress_s, self.cfg.stuck_timeout_s)
        if found is None:
            return state, patch, tuple(events)
        events.append(Stuck(now, found[0], found[1]))
        return _evolve(state, outcome=Outcome.STUCK), None, tuple(events)


def _state_vector(p_W: NDArray[np.float64], v_W: NDArray[np.float64]) -> NDArray[np.float64]:
    """The double integrator's state x = (p_x, v_x, p_y, v_y, p_z, v_z)."""
    x = np.empty(6)
    x[0::2] = p_W
    x[1::2] = v_W
    return x


def _extend_trail(trail_W: NDArray[np.float64], p_W: NDArray[np.float64]) -> NDArray[np.float64]:
    """``trail_W`` (M, 3) with the points of ``p_W`` (N, 3) that lie a trail step on, capped."""
    last = trail_W[-1] if trail_W.shape[0] else np.full(3, math.nan)
    picked = trail_pick_kernel(p_W, np.ascontiguousarray(last, dtype=float), _TRAIL_STEP_M**2)
    if not picked.size:
        return trail_W
    return np.concatenate([trail_W, p_W[picked]])[-_TRAIL_POINTS:]
