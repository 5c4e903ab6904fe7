"""Receding-horizon patches (thesis section 4.1).

From the end state of the trajectory already queued, the current mode's closed loop
``u = -K (x - x_ref)`` is rolled forward on the ZOH double integrator for
``T_h + T_safety``; the whole rollout is collision-checked against the latest depth
frame and, when it is FREE, its first ``T_h`` is kept and queued. The tail
``T_safety`` is checked but not kept: it is where the vehicle would still be safe if
the next patch came late, and the next rollout in the same mode starts on it.

Alone, the LQR commands huge accelerations toward a far goal (tens of m/s^2 for a
goal 20 m away), so the configured limits act inside the rollout: the commanded
acceleration is clipped to ``|a| <= a_max`` and the velocity to a horizontal speed
``<= v_max`` and ``|v_z| <= v_z_max`` (the velocity change of a step is the clipped
one, so the acceleration limit still holds). With a jerk limit ``j_max`` the command
also changes by at most ``j_max T`` a step, from the queued end's acceleration on,
and its horizontal part along the velocity tapers to zero as the speed nears
``v_max``: PX4 tilts the vehicle at a finite rate, and a plan that asks a step of
tilt is flown late, off the path that was checked. A thrust budget bounds what the
horizontal thrust must give, ``|a_h + D v_h| <= g tan(tilt_max)`` with D the
vehicle's linear drag: at speed the drag takes most of the tilt, and a plan that
accelerates hard at 5 m/s asks more than PX4's tilt limit, so the vehicle falls
behind it, its velocity integrator winds up, and it overshoots what was checked
(the command is scaled down along its direction to the budget's edge; braking,
which the drag helps, is rarely cut). The budget's rate is bounded too: the demand
``a + D v`` changes by at most ``onset T`` a step (PX4 SITL follows its
acceleration setpoint at about MPC_JERK_MAX). Every sample keeps time, position,
velocity and the acceleration applied from it, consistent with the ZOH update
``p' = p + v T + a T^2 / 2``, ``v' = v + a T``: the streamer sends all three.

The rollout is a short scalar loop (about 100 steps) that the saturation makes
nonlinear (no matrix power applies), and at this size numpy's per-call overhead
would dominate: it is compiled (:mod:`app.planning.kernels`).
"""

from __future__ import annotations

import math
import weakref
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from app.config import LimitsConfig, PlannerConfig, ShieldConfig
from app.errors import PerceptionError, PlanningError
from app.perception.camera import CameraModel, DepthFrame
from app.perception.collision import CollisionChecker, CollisionState, View
from app.perception.memory import PointMemory
from app.planning.kernels import (
    F_HALF_PSI,
    F_MEM_CELL,
    F_NEAR_DEPTH,
    F_NEAR_EDGES,
    F_P_WB,
    F_R_MEM,
    F_SEEN,
    F_USE_MEM,
    F_USE_SEEN,
    N_F_PARAMS,
    check_rollouts_kernel,
    follow_yaw_kernel,
    rollout_kernel,
    rollouts_kernel,
    s_curve_kernel,
    stop_reach_kernel,
)
from app.planning.lqr import LawMode, LqrDesign, LqrLaw
from app.planning.route import SeenMap
from app.planning.trajectory import Trajectory

__all__ = [
    "Rollout",
    "RolloutEngine",
    "RolloutCheck",
    "check_rollout",
    "check_rollouts",
    "follow_yaw",
    "horizon_steps",
    "retrace",
    "stop_along",
    "stop_fits",
    "stop_limits",
    "stop_reach",
    "turn_in_place",
    "untangle",
]


def horizon_steps(duration_s: float, t_s_s: float) -> int:
    """Number of T_s steps in ``duration_s`` (rounded; at least 1)."""
    return max(1, int(round(duration_s / t_s_s)))


@dataclass(frozen=True, eq=False)
class Rollout:
    """A closed-loop rollout of N + 1 samples; sample 0 is the start state.

    Attributes
    ----------
    mode : LawMode
    t_s : (N + 1,) ndarray
        Times, seconds (``t_0 + k T_s``).
    p_W, v_W : (N + 1, 3) ndarray
        Positions (m) and velocities (m/s) in F_W.
    a_W : (N + 1, 3) ndarray
        Acceleration applied from each sample to the next, m/s^2 (the last one is the
        command at the final state, for continuity).
    reference_W : (3,) ndarray
        Position reference of the law (zero velocity), metres.
    """

    mode: LawMode
    t_s: NDArray[np.float64]
    p_W: NDArray[np.float64]
    v_W: NDArray[np.float64]
    a_W: NDArray[np.float64]
    reference_W: NDArray[np.float64]

    def __len__(self) -> int:
        return len(self.t_s)

    def patch(self, stop: int, yaw_rad: float | NDArray[np.float64], start: int = 1) -> Trajectory:
        """Samples ``start .. stop`` (inclusive) as a Trajectory: sample 0 is already queued.

        ``yaw_rad`` is one heading for every sample, or (N + 1,) headings of all the
        rollout's samples (radians in F_W, e.g. from :func:`follow_yaw`).
        """
        if not 1 <= start <= stop < len(self.t_s):
            raise PlanningError(f"patch {start}..{stop} outside the rollout (1..{len(self.t_s) - 1})")
        s = np.s_[start : stop + 1]
        yaw = np.asarray(yaw_rad, dtype=float)
        yaw = np.full(stop - start + 1, float(yaw)) if yaw.ndim == 0 else yaw[s].copy()
        return Trajectory(self.t_s[s].copy(), self.p_W[s].copy(), self.v_W[s].copy(), self.a_W[s].copy(), yaw)


class RolloutEngine:
    """Saturated closed-loop rollouts of both laws, with the matrices precomputed.

    Parameters
    ----------
    cfg : PlannerConfig
        Gives T_s, T_h, T_safety and the limits.
    design : LqrDesign
        The two LQR laws at ``cfg.t_s_s``.
    """

    def __init__(self, cfg: PlannerConfig, design: LqrDesign) -> None:
        if abs(design.goal.t_s_s - cfg.t_s_s) > 1e-12:
            raise PlanningError("the LQR design and the planner config disagree on T_s")
        self.t_s_s = cfg.t_s_s
        self.limits: LimitsConfig = cfg.limits
        self.n_h = horizon_steps(cfg.t_h_s, cfg.t_s_s)
        self.n_safety = horizon_steps(cfg.t_safety_s, cfg.t_s_s)
        self.n_total = self.n_h + self.n_safety
        self.design = design
        # the compiled loop's per-law, per-axis gains (k_p; k_v) and limits
        self._gains = {
            mode: np.array([law.k_p, law.k_v], dtype=float)
            for mode, law in ((LawMode.GOAL, design.goal), (LawMode.ESCAPE, design.escape))
        }
        lim = self.limits
        j_max = math.nan if lim.j_max_m_s3 is None else lim.j_max_m_s3
        onset = math.nan if lim.onset_jerk_m_s3 is None else lim.onset_jerk_m_s3
        self._limits = np.array(
            [self.t_s_s, lim.a_max_m_s2, lim.v_max_m_s, lim.v_z_max_m_s, j_max, lim.drag_per_s, lim.thrust_budget_m_s2(), onset]
        )

    def law(self, mode: LawMode) -> LqrLaw:
        return self.design.law(mode)

    def rollout(
        self,
        mode: LawMode,
        t0_s: float,
        p0_W: ArrayLike,
        v0_W: ArrayLike,
        reference_W: ArrayLike,
        n_steps: int | None = None,
        a0_W: ArrayLike | None = None,
    ) -> Rollout:
        """Roll the saturated closed loop of ``mode`` forward from (p0, v0).

        Parameters
        ----------
        mode : LawMode
        t0_s : float
            Time of the start state, seconds.
        p0_W, v0_W : (3,) array_like
            Start position (m) and velocity (m/s) in F_W.
        reference_W : (3,) array_like
            Position to converge to (at zero velocity), metres.
        n_steps : int, optional
            Steps to roll; default ``T_h + T_safety`` in steps.
        a0_W : (3,) array_like, optional
            The acceleration the start state was reached with (the queued end's),
            m/s^2: with a jerk limit, the first command changes from it by at most
            ``j_max T``. None: the first command is free (no acceleration known).

        Returns
        -------
        Rollout
            ``n_steps + 1`` samples.
        """
        p0 = finite3("p0_W", p0_W)
        v0 = finite3("v0_W", v0_W)
        ref = finite3("reference_W", reference_W)
        if not math.isfinite(t0_s):
            raise PlanningError(f"t0_s must be finite, got {t0_s!r}")
        n = self.n_total if n_steps is None else int(n_steps)
        if n < 1:
            raise PlanningError(f"n_steps must be >= 1, got {n}")
        a0 = _NO_ACCELERATION if a0_W is None else finite3("a0_W", a0_W)
        t, P, V, A = rollout_kernel(float(t0_s), p0, v0, ref, self._gains[mode], a0, n, self._limits)
        return Rollout(mode=mode, t_s=t, p_W=P, v_W=V, a_W=A, reference_W=ref)

    def rollouts(
        self,
        mode: LawMode,
        t0_s: float,
        p0_W: ArrayLike,
        v0_W: ArrayLike,
        references_W: list[NDArray[np.float64]],
        a0_W: ArrayLike | None = None,
    ) -> list[Rollout]:
        """:meth:`rollout` toward each of ``references_W`` from the same start (the start checked once)."""
        if not references_W:
            return []
        p0 = finite3("p0_W", p0_W)
        v0 = finite3("v0_W", v0_W)
        if not math.isfinite(t0_s):
            raise PlanningError(f"t0_s must be finite, got {t0_s!r}")
        a0 = _NO_ACCELERATION if a0_W is None else finite3("a0_W", a0_W)
        try:
            refs = np.array(references_W, dtype=float)
        except (TypeError, ValueError):  # ragged, or not numbers: finite3 below names the one
            refs = np.empty(0)
        if refs.shape != (len(references_W), 3) or not np.isfinite(refs).all():
            for r in references_W:
                finite3("reference_W", r)
        t, P, V, A = rollouts_kernel(float(t0_s), p0, v0, refs, self._gains[mode], a0, self.n_total, self._limits)
        # one start, one clock: the rollouts share the times (nothing writes a rollout's arrays)
        return [Rollout(mode, t, P[i], V[i], A[i], refs[i]) for i in range(refs.shape[0])]


_NO_ACCELERATION = np.full(3, math.nan)  # the kernel's "unknown" (it never writes its inputs)


def finite3(name: str, x: ArrayLike) -> NDArray[np.float64]:
    """``x`` as a new contiguous float (3,) array; PlanningError naming ``name`` unless a finite 3-vector."""
    a = np.array(x, dtype=float)
    if a.shape != (3,) or not all(map(math.isfinite, a.tolist())):
        raise PlanningError(f"{name} must be a finite 3-vector, got {a!r}")
    return a


@dataclass(frozen=True, eq=False)
class RolloutCheck:
    """The collision verdict on a whole rollout.

    Attributes
    ----------
    state : CollisionState
        FREE when every checked sample is FREE; otherwise the state of the first sample
        that is not (COLLISION or OUT_OF_VIEW).
    index : int or None
        That first sample's index in the rollout (None when FREE).
    states : (N + 1,) int8 ndarray
        Per-sample states as the checker returned them (FREE where an earlier view
        showed a sample the frame could not), up to the first COLLISION; -1 (not
        checked) after it, where no sample can decide any more.
    blind : int
        Number of leading samples in the near field (see :func:`check_rollout`).
    remembered : bool
        The deciding sample is a COLLISION with a remembered return (the point
        memory), not with the current image.
    recalled : int
        Samples checked OUT_OF_VIEW in the frame that an earlier view showed FREE.
    flown : bool
        The COLLISION is on the path the vehicle is predicted to fly, off the
        rollout (``planner.flown``); ``index`` is the rollout's sample at that time.
    """

    state: CollisionState
    index: int | None
    states: NDArray[np.int8]
    blind: int
    remembered: bool = False
    recalled: int = 0
    flown: bool = False


def check_rollout(
    checker: CollisionChecker,
    frame: DepthFrame,
    rollout: Rollout,
    memory: PointMemory | None = None,
    seen_map: SeenMap | None = None,
    views: Sequence[View] = (),
) -> RolloutCheck:
    """Batch collision check of every rollout sample against one depth frame.

    Samples are checked in one call, in order up to the first COLLISION; the first
    sample that is not FREE decides.
    Leading samples that are OUT_OF_VIEW while they lie in the camera's near field
    (:meth:`~app.perception.collision.CollisionChecker.near_field`: the square's
    plane nearer than :func:`~app.perception.collision.near_field_depth_m`, or the
    body sphere too near the camera for its offset, bounded however the body is
    tilted) are the vehicle's immediate surroundings, which no camera of this field
    of view can show whole and which the previous patch's T_safety tail was checked
    through from an earlier frame: they are skipped, not treated as OUT_OF_VIEW, as
    long as they stay within half a shield (psi_y / 2, psi_z / 2) of the vehicle's
    position at capture or of the rollout's start (the queued end: checked, from an
    earlier frame, with the patch it ends). A rollout blind all the way is FREE only
    if every sample is near by the depth of its square's plane (``NEAR_DEPTH`` of
    :meth:`~app.perception.collision.CollisionChecker.near_field_kind`): one that
    creeps off the axis, with samples near only because their body sphere meets the
    view's edge, is OUT_OF_VIEW unless it reaches a sample that is checked FREE,
    since the side it moves along may be in no frame.

    With a point ``memory`` (:class:`app.perception.memory.PointMemory`), every
    sample, the near field included, is also checked against the returns of recent
    frames: one nearer than the memory's ``radius_m`` to a remembered return, and
    nearer to it than the rollout's start is, is a COLLISION (a rollout that starts
    close to an obstacle may still move away).

    The memory forgets in ``keep_s``, and the near field is flown on the strength of
    a checked tail that a turn in place or a start from rest does not have: a creep
    from rest toward an obstacle that has been beside the vehicle, out of view, for
    longer than that was FREE (a lockstep flight grazed so at 0.3 m/s). With the
    flight's ``seen_map`` (:class:`app.planning.route.SeenMap`, every return near the
    cruise altitude since take-off), the near-field samples are also held to the
    memory's rule against its cells, by horizontal distance.

    With earlier ``views`` (:class:`app.perception.collision.View`, the checker's
    own), a rollout the frame leaves OUT_OF_VIEW is looked at again: each of its
    samples after the near field that the frame cannot show and a view older than
    the frame showed FREE (newest first) is FREE, and the rule above decides on
    those states, the memory's included. So a rollout the drag's pitch or a turn
    takes out of the frame's view, through space seen free a moment ago, is flown;
    one that meets what the frame does show is a COLLISION there, and the escape
    search starts from it.

    Parameters
    ----------
    checker : CollisionChecker
    frame : DepthFrame
    rollout : Rollout
    memory : PointMemory, optional
    seen_map : SeenMap, optional
        Used only with a ``memory`` (its radius).
    views : sequence of View, optional
        Earlier frames, oldest first; those not older than ``frame`` are not used.
    """
    return check_rollouts(checker, frame, [rollout], memory, seen_map, views)[0]


def check_rollouts(
    checker: CollisionChecker,
    frame: DepthFrame,
    rollouts: list[Rollout],
    memory: PointMemory | None = None,
    seen_map: SeenMap | None = None,
    views: Sequence[View] = (),
    until_free: bool = False,
) -> list[RolloutCheck]:
    """:func:`check_rollout` for several rollouts with a single batch call of the checker.

    With ``until_free``, for a caller that flies the first FREE rollout in order:
    the check stops at the first one the frame shows FREE, and the list ends there
    (with the earlier views, one before it may still turn FREE; none after it could
    come first). Otherwise one verdict per rollout.
    """
    if not rollouts:
        return []
    lengths = np.array([len(r) for r in rollouts], dtype=np.int64)
    p_all = np.concatenate([r.p_W for r in rollouts])
    fprm = _frame_params(checker, frame).copy()
    mem_pts, mem_keys = _NO_POINTS, _NO_KEYS
    seen_keys = _NO_KEYS
    if memory is not None:
        fprm[F_R_MEM] = memory.radius_m
        fprm[F_USE_MEM] = 1.0
        if len(memory):
            fprm[F_MEM_CELL], mem_pts, mem_keys = memory.grid(memory.radius_m)
        else:
            fprm[F_MEM_CELL] = 1.0
        if seen_map is not None and len(seen_map):
            # the near field (and each rollout's start, the rule's reference) against
            # everything seen near the cruise altitude since take-off
            fprm[F_USE_SEEN] = 1.0
            fprm[F_SEEN : F_SEEN + 5] = (seen_map.cell_m, seen_map.z_m, seen_map.band_m, SeenMap.KEY_BITS, SeenMap.KEY_OFFSET)
            seen_keys = seen_map.keys
    inputs = checker.kernel_inputs(frame)
    states_all, verdicts, finite = check_rollouts_kernel(
        p_all, lengths, *inputs, fprm, mem_pts, mem_keys, seen_keys, _NO_STATES, until_free
    )
    if not finite:
        raise PerceptionError("q_W contains NaN or inf")
    if until_free:
        checked = int(np.count_nonzero(verdicts[:, 0] >= 0))  # (those after the first FREE are -1)
        lengths, verdicts = lengths[:checked], verdicts[:checked]
        p_all, states_all = p_all[: int(lengths.sum())], states_all[: int(lengths.sum())]
    recalled = _recall_views(checker, frame, p_all, lengths, states_all, verdicts, views)
    if recalled is not None:
        # the rule again, on the recalled states, for the rollouts with a sample recalled
        again, sel, counts = recalled
        _, redone, _ = check_rollouts_kernel(
            p_all[sel], lengths[again], *inputs, fprm, mem_pts, mem_keys, seen_keys, states_all[sel], False
        )
        verdicts[again] = redone
    else:
        counts = None
    out: list[RolloutCheck] = []
    start = 0
    recalled_each = [0] * lengths.shape[0] if counts is None else counts.tolist()
    for (state, index, blind, remembered), n, recalled_m in zip(verdicts.tolist(), lengths.tolist(), recalled_each):
        # (a few a cycle: built without the frozen dataclass's per-field setattr)
        check = object.__new__(RolloutCheck)
        check.__dict__.update(
            state=_STATES[state],
            index=None if index < 0 else index,
            states=states_all[start : start + n],
            blind=blind,
            remembered=bool(remembered),
            recalled=recalled_m,
            flown=False,
        )
        out.append(check)
        start += n
    return out


_STATES = tuple(sorted(CollisionState, key=int))  # by value


def _frame_params(checker: CollisionChecker, frame: DepthFrame) -> NDArray[np.float64]:
    """The frame's part of :func:`check_rollouts_kernel`'s parameter vector (the rest zero), once a prepared frame.

    Read-only; :func:`check_rollouts` fills a copy with the memory's part.
    """
    pf = checker.prepare(frame)
    cached = _FRAME_PARAMS.get(checker)
    if cached is not None and cached[0] is pf:
        return cached[1]
    sh = checker.shield
    fprm = np.zeros(N_F_PARAMS)
    fprm[F_P_WB : F_P_WB + 3] = frame.p_WB_W
    fprm[F_NEAR_DEPTH] = pf.near_edges_depth_m
    a_h, a_v = pf.near_edges_rad
    fprm[F_NEAR_EDGES : F_NEAR_EDGES + 4] = (math.sin(a_h), math.cos(a_h), math.sin(a_v), math.cos(a_v))
    # the blind box: within half a shield of where the vehicle was at capture, or of
    # the rollout's start (the queued end, checked with the patch that ends there),
    # sideways and vertically, so that a sideways move is never flown blind (the
    # autopilot lags the plan by tenths of a metre in a turn, which would otherwise
    # make every rollout from the queued end leave the view); and not behind either:
    # a rollout along the shield's -x axis (away from where the camera looks, as
    # after a yaw scan turned it) stays within half a shield sideways of where it
    # starts, and is blind all the way (:func:`app.planning.kernels.rollout_verdicts_kernel`)
    fprm[F_HALF_PSI : F_HALF_PSI + 3] = (0.5 * sh.psi_x_m, 0.5 * sh.psi_y_m, 0.5 * sh.psi_z_m)
    fprm.flags.writeable = False
    _FRAME_PARAMS[checker] = (pf, fprm)
    return fprm


# per checker, its last prepared frame's parameters (a checker prepares one frame at a time)
_FRAME_PARAMS: "weakref.WeakKeyDictionary[CollisionChecker, tuple[object, NDArray[np.float64]]]" = weakref.WeakKeyDictionary()


def _recall_views(
    checker: CollisionChecker,
    frame: DepthFrame,
    p_all: NDArray[np.float64],
    lengths: NDArray[np.int64],
    states_all: NDArray[np.int8],
    verdicts: NDArray[np.int64],
    views: Sequence[View],
) -> tuple[NDArray[np.intp], NDArray[np.intp], NDArray[np.int64]] | None:
    """What earlier ``views`` showed FREE of the OUT_OF_VIEW rollouts' unseen samples.

    Sets those samples FREE in ``states_all`` (in place) and returns (the rollouts
    with a sample changed, the indices of all their samples, the count changed per
    rollout), or None when nothing changed.
    """
    stamp = float(frame.stamp_s)
    older = [v for v in reversed(views) if v.stamp_s < stamp]
    for v in older:
        if v.checker is not checker:
            raise PerceptionError("a view is used only with the collision checker that prepared it")
    if not older:
        return None
    oov = np.flatnonzero((verdicts[:, 0] == int(CollisionState.OUT_OF_VIEW)) & (verdicts[:, 2] < lengths))
    if not oov.size:
        return None
    starts = np.concatenate(([0], np.cumsum(lengths)[:-1]))
    # each such rollout's samples from its near field's end on that the frame cannot show
    idx = np.concatenate([np.arange(starts[m] + verdicts[m, 2], starts[m] + lengths[m]) for m in oov])
    idx = idx[states_all[idx] == int(CollisionState.OUT_OF_VIEW)]
    q = np.ascontiguousarray(p_all[idx])
    pending = np.ones(idx.size, dtype=bool)
    for v in older:  # newest first
        todo = np.flatnonzero(pending)
        if not todo.size:
            break
        free = todo[v.check(q[todo]) == int(CollisionState.FREE)]
        pending[free] = False
    seen = idx[~pending]
    if not seen.size:
        return None
    states_all[seen] = int(CollisionState.FREE)
    owner = np.searchsorted(starts, seen, side="right") - 1
    counts = np.bincount(owner, minlength=lengths.shape[0])
    again = np.flatnonzero(counts)
    return again, np.concatenate([np.arange(starts[m], starts[m] + lengths[m]) for m in again]), counts


_NO_POINTS = np.empty((0, 3))
_NO_KEYS = np.empty(0, dtype=np.int64)
_NO_POINTS.flags.writeable = False
_NO_KEYS.flags.writeable = False
# no states given: the check computes them
_NO_STATES = np.empty(0, dtype=np.int8)
_NO_STATES.flags.writeable = False
# how many times harder than a_max and j_max a stop may brake to end on its path
STOP_MAX_BOOST = 3.0


def _polyline(P: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.intp]] | None:
    """(unit directions, cumulative arc length, start vertex) of the non-degenerate segments."""
    seg = np.diff(P, axis=0)
    seg_len = np.linalg.norm(seg, axis=1)
    keep = seg_len > 1e-9
    if not keep.any():
        return None
    seg, seg_len = seg[keep], seg_len[keep]
    return seg / seg_len[:, None], np.concatenate([[0.0], np.cumsum(seg_len)]), np.flatnonzero(keep)


def _on_polyline(
    P: NDArray[np.float64], geo: tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.intp]], s: NDArray[np.float64]
) -> tuple[NDArray[np.intp], NDArray[np.float64]]:
    """(segment index, point) at arc lengths ``s`` along ``P`` (past the end: on along the last segment)."""
    u, s_cum, vert = geo
    k = np.clip(np.searchsorted(s_cum, s, side="right") - 1, 0, u.shape[0] - 1)
    return k, P[vert[k]] + u[k] * (s - s_cum[k])[:, None]


def retrace(
    path_W: ArrayLike,
    t0_s: float,
    t_s_s: float,
    v_max_m_s: float,
    a_max_m_s2: float,
    yaw_rad: float,
    corner_deg: float = 30.0,
) -> Trajectory:
    """A rest-to-rest trajectory along a polyline, at trapezoidal speed profiles.

    Used to back out along the path already flown (every vertex was on a patch that
    was collision-checked when it was planned), where a straight-line law could cut
    a corner into an obstacle the camera no longer sees. The polyline is cut at every
    vertex where it turns by more than ``corner_deg``, and each piece is flown rest
    to rest: a trail turns that sharply only where the vehicle stopped and set off
    another way, and flown at speed such a corner (a reversal at worst) is overshot
    by the autopilot, off the path that was checked.

    Parameters
    ----------
    path_W : (M, 3) array_like
        Vertices in F_W, metres, in the order to fly them (M >= 2).
    t0_s : float
        Time of the start (sample 0, at vertex 0 at rest, is not included), seconds.
    t_s_s : float
        Sample period, seconds.
    v_max_m_s, a_max_m_s2 : float
        Cruise speed along the path (m/s) and the acceleration of the ramps (m/s^2).
    yaw_rad : float
        Heading of every sample in F_W.
    corner_deg : float
        Turns sharper than this, degrees, are flown from rest to rest.

    Returns
    -------
    Trajectory
        Samples at ``t0 + k T_s``, k >= 1, ending at the last vertex at rest; the
        acceleration is the along-path one (the gentle turns left are not fed
        forward: the speeds are low).
    """
    P = np.asarray(path_W, dtype=float)
    if P.ndim != 2 or P.shape[0] < 2 or P.shape[1] != 3 or not np.isfinite(P).all():
        raise PlanningError(f"path_W must be a finite (M >= 2, 3) array, got shape {P.shape}")
    if not (v_max_m_s > 0 and a_max_m_s2 > 0 and t_s_s > 0 and math.isfinite(t0_s)):
        raise PlanningError("retrace needs v_max, a_max, T_s > 0 and a finite t0")
    if not 0.0 < corner_deg <= 180.0:
        raise PlanningError(f"corner_deg must be in (0, 180], got {corner_deg!r}")
    geo = _polyline(P)
    if geo is None:
        raise PlanningError("path_W has no length")
    u, _, vert = geo
    # the vertices where consecutive segments turn by more than corner_deg
    cos_turn = np.einsum("ij,ij->i", u[:-1], u[1:])
    cuts = vert[1:][cos_turn < math.cos(math.radians(corner_deg))]
    bounds = [0, *cuts.tolist(), P.shape[0] - 1]
    parts: list[tuple[NDArray[np.float64], ...]] = []
    k0 = 0  # samples flown before the piece
    for a, b in zip(bounds[:-1], bounds[1:]):
        piece = P[a : b + 1]
        g = _polyline(piece)
        assert g is not None, "every piece holds a kept segment (cuts are at their ends)"
        t, p, v, acc = _trapezoid(piece, g, t_s_s, v_max_m_s, a_max_m_s2)
        parts.append((t + k0 * t_s_s, p, v, acc))
        k0 += len(t)
    t, p, v, acc = (np.concatenate(x) for x in zip(*parts))
    return Trajectory(t0_s + t, p, v, acc, np.full(len(t), float(yaw_rad)))


def _trapezoid(
    P: NDArray[np.float64],
    geo: tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.intp]],
    t_s_s: float,
    v_max_m_s: float,
    a_max_m_s2: float,
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """(t from the start, p, v, a) at k T_s, k >= 1, rest to rest along one polyline."""
    u = geo[0]
    length = float(geo[1][-1])
    # trapezoid (a triangle when the path is too short to reach v_max)
    v_top = min(v_max_m_s, math.sqrt(a_max_m_s2 * length))
    t_ramp = v_top / a_max_m_s2
    t_total = 2.0 * t_ramp + (length - v_top * t_ramp) / v_top
    n = max(1, int(math.ceil(t_total / t_s_s - 1e-9)))
    t_grid = t_s_s * np.arange(1, n + 1)
    t = np.minimum(t_grid, t_total)
    s = np.where(
        t < t_ramp,
        0.5 * a_max_m_s2 * t**2,
        np.where(
            t < t_total - t_ramp,
            0.5 * v_top * t_ramp + v_top * (t - t_ramp),
            length - 0.5 * a_max_m_s2 * (t_total - t) ** 2,
        ),
    )
    s_dot = np.where(t < t_ramp, a_max_m_s2 * t, np.where(t < t_total - t_ramp, v_top, a_max_m_s2 * (t_total - t)))
    s_ddot = np.where(t < t_ramp, a_max_m_s2, np.where(t < t_total - t_ramp, 0.0, -a_max_m_s2))
    s_ddot[-1] = 0.0
    k, p = _on_polyline(P, geo, np.clip(s, 0.0, length))
    return t_grid, p, u[k] * s_dot[:, None], u[k] * s_ddot[:, None]


def untangle(path_W: ArrayLike, radius_m: float) -> NDArray[np.intp]:
    """The vertices of a polyline that remain when its loops are cut out.

    From each vertex the path goes on to the last later vertex within ``radius_m``
    of it, so a stretch that leaves a place and comes back to it (a trail that went
    forward and backed out again, or overshot a stop and returned) is skipped. The
    chords this adds are at most ``radius_m`` long, between vertices of the path.

    Parameters
    ----------
    path_W : (M, 3) array_like
        Vertices in F_W, metres (M >= 1).
    radius_m : float
        How close a later vertex must come to close a loop, metres (> 0).

    Returns
    -------
    (K,) ndarray of int
        Indices of the kept vertices, increasing; the first and the last are kept.
    """
    P = np.asarray(path_W, dtype=float)
    if P.ndim != 2 or P.shape[0] < 1 or P.shape[1] != 3 or not np.isfinite(P).all():
        raise PlanningError(f"path_W must be a finite (M >= 1, 3) array, got shape {P.shape}")
    if not radius_m > 0:
        raise PlanningError(f"radius_m must be > 0, got {radius_m!r}")
    keep = [0]
    i, n = 0, P.shape[0]
    while i < n - 1:
        d2 = np.einsum("ij,ij->i", P[i + 1 :] - P[i], P[i + 1 :] - P[i])
        near = np.flatnonzero(d2 <= radius_m * radius_m)
        i = i + 1 + (int(near[-1]) if near.size else 0)
        keep.append(i)
    return np.array(keep, dtype=np.intp)


def _s_curve(
    v0: float, a0: float, t_s_s: float, a_lim: float, j: float, drag: float = 0.0, onset: float = math.inf
) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Arc lengths, speeds and accelerations (each the one applied from its sample) of a stop.

    An S-curve from speed ``v0`` and along-path acceleration ``a0``: the deceleration
    ramps up, holds at ``a_lim`` and eases off at ``j`` so that it reaches zero with
    the speed (no step of tilt at the end either). It ramps up at ``j``, but no
    faster than the autopilot follows (its ``onset``, :class:`app.config.LimitsConfig`):
    at most ``onset`` while the acceleration is still forward, then at most
    ``onset - drag |a|``, since holding a deceleration ``|a|`` against a falling drag
    already takes ``drag |a|`` of the rate at which the thrust demand ``a + drag v``
    may change. The loop is compiled (:func:`app.planning.kernels.s_curve_kernel`):
    each kept patch asks whether a stop from its end fits.
    """
    ss, vs, reached = s_curve_kernel(float(v0), float(a0), float(t_s_s), float(a_lim), float(j), float(drag), float(onset))
    applied = np.empty_like(reached)
    applied[:-1] = reached[1:]
    applied[-1:] = 0.0
    return ss, vs, applied


def stop_along(
    path: Trajectory,
    a_max_m_s2: float,
    j_max_m_s3: float | None = None,
    max_boost: float = STOP_MAX_BOOST,
    latest: bool = False,
    drag_per_s: float = 0.0,
    onset_jerk_m_s3: float | None = None,
    budget_m_s2: float = math.inf,
) -> Trajectory:
    """Brake to rest along a checked path: the safe end of a plan that found no successor.

    ``path`` is a checked trajectory from the queued end (sample 0, already queued)
    on, typically the T_safety tail of the last rollout that was FREE. Flown as it
    is, it ends at speed, and the streamer's brake from there goes straight on into
    space no frame has shown; flown as here, the vehicle keeps to the checked
    positions and slows to rest in an S-curve: the deceleration ramps at ``j_max``
    (from the along-path acceleration it starts with) to ``a_max`` and eases off at
    ``j_max`` to reach zero with the speed. With ``latest`` the path is first flown
    as it is, up to its last sample from which such a stop still ends on it; else the
    stop starts at once. A path too short to stop on is stopped on harder (both limits
    scaled), up to ``max_boost`` times; past that the stop runs on along the path's
    last direction (the only part not checked). The stop asks no more of the
    autopilot than it can fly, however boosted: its deceleration stays within
    ``budget_m_s2`` and its ramp within ``onset_jerk_m_s3`` (see :func:`_s_curve`); a
    harder stop would not be flown but overrun, past the positions that were checked.

    Parameters
    ----------
    path : Trajectory
        At least 2 samples at a fixed period; sample 0 is the start (not returned).
    a_max_m_s2 : float
        Deceleration, m/s^2 (> 0).
    j_max_m_s3 : float, optional
        Rate of the deceleration's ramp, m/s^3 (None: a step).
    max_boost : float
        Largest multiple of ``a_max`` used to stop within the path (>= 1).
    latest : bool
        Fly the path as it is before braking, as long as the stop still fits.
    drag_per_s : float
        The vehicle's linear drag per unit mass, 1/s.
    onset_jerk_m_s3 : float, optional
        Largest rate of the thrust demand ``a + drag v``, m/s^3 (None: none).
    budget_m_s2 : float
        Largest deceleration, m/s^2, whatever the boost.

    Returns
    -------
    Trajectory
        Samples from one period after ``path``'s start to rest (the last has zero
        velocity and acceleration), with the heading of the path's vertex passed.
    """
    if len(path) < 2:
        raise PlanningError(f"stop_along needs a path of at least 2 samples, got {len(path)}")
    if not (a_max_m_s2 > 0 and max_boost >= 1.0) or (j_max_m_s3 is not None and not j_max_m_s3 > 0):
        raise PlanningError("stop_along needs a_max > 0, j_max > 0 (or None) and max_boost >= 1")
    if not (drag_per_s >= 0 and budget_m_s2 > 0) or (onset_jerk_m_s3 is not None and not onset_jerk_m_s3 > 0):
        raise PlanningError("stop_along needs drag_per_s >= 0, budget_m_s2 > 0 and onset_jerk_m_s3 > 0 (or None)")
    T = float(path.t_s[1] - path.t_s[0])
    j = math.inf if j_max_m_s3 is None else float(j_max_m_s3)
    shape = (float(drag_per_s), math.inf if onset_jerk_m_s3 is None else float(onset_jerk_m_s3), float(budget_m_s2))

    def fits(k: int) -> bool:
        """A stop from sample k at a_max ends on the rest of the path."""
        stop_m, rest_m = stop_reach_kernel(path.p_W, path.v_W, path.a_W, k, T, a_max_m_s2, j, shape[0], shape[1])
        return stop_m <= rest_m

    if latest and len(path) > 2:
        lo, hi, best = 1, len(path) - 2, 0
        while lo <= hi:  # the stop distance barely changes along a tail, the rest shrinks
            mid = (lo + hi) // 2
            if fits(mid):
                best, lo = mid, mid + 1
            else:
                hi = mid - 1
        if best > 0:
            return Trajectory.concat([path.slice(1, best + 1), _stop_from(path.slice(best), T, a_max_m_s2, j, max_boost, shape)])
    return _stop_from(path, T, a_max_m_s2, j, max_boost, shape)


def stop_fits(path: Rollout | Trajectory, limits: LimitsConfig, start: int = 0, max_boost: float = STOP_MAX_BOOST) -> bool:
    """Whether :func:`stop_along` at ``limits`` from ``path``'s sample ``start`` ends on the rest of it.

    That is, whether the hardest stop it may fly (boosted ``max_boost`` times, within
    the autopilot's thrust budget and onset) ends there. A plan must never commit to
    a state from which it cannot stop on positions that were checked: the planner
    keeps of each rollout no more than the samples from whose last this holds (the
    rest is the checked tail the stop is flown on).
    """
    stop_m, rest_m = stop_reach(path, limits, start, max_boost)
    return stop_m <= rest_m


def stop_reach(
    path: Rollout | Trajectory, limits: LimitsConfig, start: int = 0, max_boost: float = STOP_MAX_BOOST
) -> tuple[float, float]:
    """(length of the stop, length of the rest of ``path``) from its sample ``start``, metres.

    The stop is the one :func:`stop_fits` asks about (``max_boost`` 1: :func:`stop_along`
    at ``limits`` unboosted), along the path's direction there; from its last sample,
    0 at rest and inf in motion (nothing is left to stop on).
    """
    if not 0 <= start < len(path):
        raise PlanningError(f"stop: start {start} outside the path (0..{len(path) - 1})")
    if not max_boost >= 1.0:
        raise PlanningError(f"stop: max_boost must be >= 1, got {max_boost!r}")
    if start == len(path) - 1:
        return (math.inf if bool(np.any(path.v_W[start])) else 0.0), 0.0
    T = float(path.t_s[1] - path.t_s[0])
    a_lim, j_lim, drag, onset = stop_limits(limits, max_boost)
    return stop_reach_kernel(path.p_W, path.v_W, path.a_W, start, T, a_lim, j_lim, drag, onset)


def stop_limits(limits: LimitsConfig, max_boost: float = STOP_MAX_BOOST) -> tuple[float, float, float, float]:
    """(deceleration, ramp, drag, onset) of the stop :func:`stop_fits` asks about; ramp and onset inf when unlimited."""
    j = math.inf if limits.j_max_m_s3 is None else float(limits.j_max_m_s3)
    onset = math.inf if limits.onset_jerk_m_s3 is None else float(limits.onset_jerk_m_s3)
    a_lim, j_lim = _boosted(limits.a_max_m_s2, j, max_boost, limits.thrust_budget_m_s2())
    return a_lim, j_lim, float(limits.drag_per_s), onset


def _boosted(a_max: float, j: float, boost: float, budget: float) -> tuple[float, float]:
    """(deceleration, ramp) of a stop boosted ``boost`` times, its deceleration within ``budget``."""
    return min(boost * a_max, budget), boost * j


def _stop_from(
    path: Trajectory, T: float, a_max_m_s2: float, j: float, max_boost: float, shape: tuple[float, float, float]
) -> Trajectory:
    """:func:`stop_along` starting at once from ``path``'s sample 0."""
    P = np.asarray(path.p_W, dtype=float)
    t0 = float(path.t_s[0])
    geo = _polyline(P)
    if geo is None:
        return Trajectory(np.array([t0 + T]), P[:1].copy(), np.zeros((1, 3)), np.zeros((1, 3)), path.yaw_rad[:1].copy())
    u, s_cum, vert = geo
    length = float(s_cum[-1])
    v0 = max(0.0, float(path.v_W[0] @ u[0]))
    a0 = float(path.a_W[0] @ u[0])
    drag, onset, budget = shape
    boost = 1.0
    ss, vs, as_ = _s_curve(v0, a0, T, a_max_m_s2, j, drag, onset)
    while ss.size and ss[-1] > length and boost < max_boost:
        boost = min(max_boost, boost * 1.25)
        ss, vs, as_ = _s_curve(v0, a0, T, *_boosted(a_max_m_s2, j, boost, budget), drag, onset)
    if not ss.size:
        ss, vs, as_ = np.zeros(1), np.zeros(1), np.zeros(1)
    k, p = _on_polyline(P, geo, ss)
    v = u[k] * vs[:, None]
    a = u[k] * as_[:, None]  # the last is zero: the S-curve ends at rest
    n = ss.size
    yaw = np.asarray(path.yaw_rad, dtype=float)[vert[k]]
    return Trajectory(t0 + T * np.arange(1, n + 1), p, v, a, yaw)


def _wrap(a: float) -> float:
    """Angle in (-pi, pi]."""
    return math.atan2(math.sin(a), math.cos(a))


def follow_yaw(v_W: ArrayLike, yaw0_rad: float, follow_speed_m_s: float, rate_max_rad_s: float, t_s_s: float) -> NDArray[np.float64]:
    """Headings that turn toward the horizontal velocity, rate-limited.

    Sample 0 has ``yaw0_rad``; each later sample turns from the previous one toward
    ``atan2(v_y, v_x)`` of its own velocity by at most ``rate_max_rad_s * t_s_s``
    (the short way round) when its horizontal speed exceeds ``follow_speed_m_s``,
    and holds the previous heading otherwise (at rest, or braking to it).

    Parameters
    ----------
    v_W : (N, 3) array_like
        Velocities of the samples in F_W, m/s.
    yaw0_rad : float
        Heading of sample 0 (the queued end), radians in F_W.
    follow_speed_m_s, rate_max_rad_s, t_s_s : float
        Speed above which the heading follows (m/s), yaw rate limit (rad/s) and the
        sample period (s).

    Returns
    -------
    (N,) ndarray
        Headings in F_W, radians, continuous (not wrapped) from ``yaw0_rad``.
    """
    v = np.asarray(v_W, dtype=float)
    if v.ndim != 2 or v.shape[1] != 3:
        raise PlanningError(f"v_W must have shape (N, 3), got {v.shape}")
    if not (math.isfinite(yaw0_rad) and follow_speed_m_s > 0 and rate_max_rad_s > 0 and t_s_s > 0):
        raise PlanningError("follow_yaw needs a finite yaw0 and follow speed, rate and T_s > 0")
    return follow_yaw_kernel(v, float(yaw0_rad), follow_speed_m_s * follow_speed_m_s, rate_max_rad_s * t_s_s)


def turn_in_place(
    p_W: ArrayLike, t0_s: float, t_s_s: float, yaw0_rad: float, yaw1_rad: float, rate_max_rad_s: float, settle_s: float
) -> Trajectory:
    """Hold ``p_W`` at rest and turn from ``yaw0_rad`` to ``yaw1_rad`` (the short way).

    The body is a sphere for the collision model, so a turn at rest occupies no new
    space: it only moves the camera's view.

    Parameters
    ----------
    p_W : (3,) array_like
        Position held, metres in F_W.
    t0_s : float
        Time of the start (not included), seconds.
    t_s_s : float
        Sample period, seconds.
    yaw0_rad, yaw1_rad : float
        Start and end heading, radians in F_W.
    rate_max_rad_s : float
        Turn rate, rad/s.
    settle_s : float
        Extra time held at the end heading, seconds.

    Returns
    -------
    Trajectory
        Samples at ``t0 + k T_s``, k >= 1, zero velocity and acceleration.
    """
    p = np.asarray(p_W, dtype=float)
    if p.shape != (3,) or not np.isfinite(p).all():
        raise PlanningError(f"p_W must be a finite 3-vector, got {p_W!r}")
    if not (rate_max_rad_s > 0 and t_s_s > 0 and settle_s >= 0 and math.isfinite(t0_s)):
        raise PlanningError("turn_in_place needs rate, T_s > 0, settle >= 0 and a finite t0")
    d = _wrap(float(yaw1_rad) - float(yaw0_rad))
    n_turn = int(math.ceil(abs(d) / (rate_max_rad_s * t_s_s) - 1e-9))
    n = max(1, n_turn + horizon_steps(settle_s, t_s_s) if settle_s > 0 else n_turn)
    k = np.arange(1, n + 1)
    yaw = float(yaw0_rad) + d * np.minimum(k / max(n_turn, 1), 1.0)
    return Trajectory(t0_s + t_s_s * k, np.tile(p, (n, 1)), np.zeros((n, 3)), np.zeros((n, 3)), yaw)
