"""Figure-eight tracking (thesis section 5.1, Fig. 5.1) with autopilot lag compensation.

Take off, go to the start, fly N laps of the Lissajous reference of
:class:`app.planning.references.FigureEight`, hold, land; report the tracking RMSE
and the maximum error of the *flown* path (telemetry) against the reference.

Why compensation
----------------
Streaming the reference itself as p+v+a setpoints makes PX4 fly it about half a
second late (RMSE 0.55-0.75 m on a 6 m x 3 m eight at 1.5 m/s in PX4 v1.16 SITL): its
closed loop H(s) from a consistent setpoint to the position is not 1. The reference
is a sum of sinusoids at k * w (x at w, y at 2 w), so the setpoint that makes the
*output* follow it in steady state is the same sum with every harmonic divided by
the loop's frequency response::

    r(t)  = c + sum_k Im(r_k exp(i k w t))
    sp(t) = c + sum_k Im(r_k / H(i k w) exp(i k w t))        (a pre-filter H^-1)

with its velocity and acceleration analytic. H comes from three sources, best last:

1. :class:`LoopModel`, PX4's cascade with its default gains plus drag, attitude lag
   and dead time at prior values;
2. the same model with drag, attitude lag and dead time identified from telemetry
   on the two moves to the start (:func:`identify_loop`; the second move is a probe
   that exists for it);
3. iterative learning between laps: the flown path's harmonics over the last lap
   correct each commanded harmonic, ``c_k += (r_k - y_k) / H(i k w)``.

The setpoint blends in from rest before the first lap, between coefficient sets at
lap boundaries and out to rest after the last lap (quintic blends, so p, v and a
stay continuous). Tracking errors are counted from the lap start to the end of the
last lap.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace
from enum import Enum
from typing import Any

import numpy as np
from numpy.typing import NDArray

from app.config import FigureEightMission
from app.missions.base import (
    Command,
    Event,
    Observation,
    Outcome,
    Phase,
    PhasedMission,
    Queue,
    RunResult,
    min_jerk_trajectory,
    move_duration_s,
)
from app.planning.loop import LoopModel, identify_loop
from app.planning.references import FigureEight as FigureEightReference
from app.planning.trajectory import Trajectory

__all__ = [
    "HarmonicSetpoint",
    "fit_harmonics",
    "FigureEight",
    "FigureEightState",
]

HARMONICS = (0, 1, 2, 3)  # DC and the first three multiples of w
LEAD_IN_S = 4.0  # blend from rest into the compensated curve
LEAD_OUT_S = 4.0  # blend from the curve back to rest
LAP_BLEND_S = 2.0  # blend between coefficient sets at a lap boundary
CHUNK_S = 2.0  # queue this much at a time ...
AHEAD_S = 1.0  # ... when less than this is left
PROBE_OFFSET_W_M = np.array([-1.2, 1.2, 0.0])  # probe start, relative to the lap start
SETTLE_S = 2.5  # record after the probe move, for the fit


# --------------------------------------------------------------------------- setpoints


def _smoothstep(u: NDArray[np.float64], duration_s: float) -> tuple[NDArray[np.float64], ...]:
    """Quintic 0 -> 1 blend and its first two time derivatives at ``u`` in [0, 1]."""
    u = np.clip(u, 0.0, 1.0)
    b = 10 * u**3 - 15 * u**4 + 6 * u**5
    db = 30 * u**2 * (1 - u) ** 2 / duration_s
    ddb = 60 * u * (1 - u) * (1 - 2 * u) / duration_s**2
    return b, db, ddb


@dataclass(frozen=True, eq=False)
class HarmonicSetpoint:
    """``p(t) = sum_k Im(c_k exp(i k w (t - t0)))`` per axis (k = 0 is the constant term).

    Attributes
    ----------
    t0_s : float
        Phase origin (the lap start), seconds.
    omega_rad_s : float
        Fundamental w, rad/s.
    coeffs : (K, 3) complex ndarray
        Coefficients for ``HARMONICS`` per axis of F_W, metres; the k = 0 row holds
        the constant position in its real part.
    """

    t0_s: float
    omega_rad_s: float
    coeffs: NDArray[np.complex128]

    def evaluate(self, t_s: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
        """(p, v, a), each (N, 3), at times ``t_s`` (N,)."""
        tau = np.asarray(t_s, dtype=float)[:, None] - self.t0_s
        p = np.zeros((tau.shape[0], 3))
        v = np.zeros_like(p)
        a = np.zeros_like(p)
        for row, k in enumerate(HARMONICS):
            c = self.coeffs[row][None, :]
            if k == 0:
                p += c.real
                continue
            wk = k * self.omega_rad_s
            e = c * np.exp(1j * wk * tau)
            p += e.imag
            v += (1j * wk * e).imag
            a += (-(wk**2) * e).imag
        return p, v, a


def reference_coeffs(ref: FigureEightReference) -> NDArray[np.complex128]:
    """The Lissajous reference as (K, 3) harmonic coefficients (see HarmonicSetpoint)."""
    c = np.zeros((len(HARMONICS), 3), dtype=complex)
    c[HARMONICS.index(0)] = np.asarray(ref.center_W_m, dtype=float)
    c[HARMONICS.index(1), 0] = ref.size_x_m / 2.0  # x = a sin(w t)
    c[HARMONICS.index(2), 1] = ref.size_y_m / 2.0  # y = b sin(2 w t)
    return c


def fit_harmonics(
    t_s: NDArray[np.float64], p_W: NDArray[np.float64], t0_s: float, omega_rad_s: float
) -> NDArray[np.complex128]:
    """Least-squares harmonic coefficients (K, 3) of a flown record (same convention)."""
    tau = np.asarray(t_s, dtype=float) - t0_s
    cols = []
    for k in HARMONICS:
        if k == 0:
            cols.append(np.ones_like(tau))
        else:
            cols += [np.sin(k * omega_rad_s * tau), np.cos(k * omega_rad_s * tau)]
    A = np.stack(cols, axis=1)
    sol, *_ = np.linalg.lstsq(A, np.asarray(p_W, dtype=float), rcond=None)
    out = np.zeros((len(HARMONICS), 3), dtype=complex)
    i = 0
    for row, k in enumerate(HARMONICS):
        if k == 0:
            out[row] = sol[i]
            i += 1
        else:
            # Im(c e^{i k w t}) = Re(c) sin + Im(c) cos
            out[row] = sol[i] + 1j * sol[i + 1]
            i += 2
    return out


# --------------------------------------------------------------------------- mission


class Step(Enum):
    """Sub-steps of TO_START and RUNNING."""

    TO_PROBE = "to_probe"
    PROBE = "probe"
    LAPS = "laps"


@dataclass(frozen=True, eq=False)
class FigureEightState:
    """Inner state of the figure-eight mission.

    Attributes
    ----------
    step : Step
    step_end_s : float
        When the current move (to the probe point, the probe) ends, seconds.
    moves : tuple of Trajectory
        The moves queued on the way to the start (the identification input).
    rec_t_s, rec_p_W : tuple
        Telemetry recorded for identification or the current lap's learning.
    lag : LoopModel or None
        The identified model (None: prior or no compensation).
    t_lap0_s : float
        Start of the first lap, seconds (nan before RUNNING).
    sets : tuple of (K, 3) complex ndarray
        The commanded coefficient set of each lap so far.
    queued_until_s : float
        Time of the last sample queued, seconds.
    sq_err_sum_m2, n_err : float, int
        Running sum of squared tracking errors and its count.
    max_err_m : float
    last_stamp_s : float
        Last telemetry stamp counted.
    lap_rmse_m : tuple of float
        Per-lap RMSE, metres.
    lap_sq : float, lap_n : int
        Current lap's running sums.
    """

    step: Step = Step.TO_PROBE
    step_end_s: float = 0.0
    moves: tuple[Trajectory, ...] = ()
    rec_t_s: tuple[float, ...] = ()
    rec_p_W: tuple[tuple[float, float, float], ...] = ()
    lag: LoopModel | None = None
    t_lap0_s: float = math.nan
    sets: tuple[NDArray[np.complex128], ...] = ()
    queued_until_s: float = -math.inf
    sq_err_sum_m2: float = 0.0
    n_err: int = 0
    max_err_m: float = 0.0
    last_stamp_s: float = -math.inf
    lap_rmse_m: tuple[float, ...] = ()
    lap_sq: float = 0.0
    lap_n: int = 0
    lap_index: int = 0


class FigureEight(PhasedMission[FigureEightState]):
    """The figure-eight mission (see the module docstring).

    Parameters
    ----------
    cfg : FigureEightMission
    prior : LoopModel, optional
        The prior model of the autopilot (PX4's default gains).
    """

    def __init__(self, cfg: FigureEightMission, prior: LoopModel = LoopModel()) -> None:
        super().__init__(cfg.takeoff_altitude_m, cfg.timeout_s, cfg.planner.t_s_s, hold_s=2.0)
        self.cfg = cfg
        self.ref = FigureEightReference.from_mission(cfg)
        self.prior = prior
        self.limits = cfg.planner.limits
        self.r_coeffs = reference_coeffs(self.ref)
        self.omega = self.ref.omega_rad_s

    # ------------------------------------------------------------- compensation

    def loop_response(self, model: LoopModel | None) -> NDArray[np.complex128]:
        """H(i k w) per harmonic and axis, (K, 3): the identified model, else the prior."""
        w = np.array([k * self.omega for k in HARMONICS])
        h = np.ones((len(HARMONICS), 3), dtype=complex)
        if not self.cfg.lag_compensation:
            return h
        m = model if model is not None else self.prior
        h[:, 0] = h[:, 1] = m.response(w)
        h[:, 2] = m.response(w, vertical=True)
        return h

    def compensated(self, lag: LoopModel | None) -> NDArray[np.complex128]:
        """First-lap setpoint coefficients: each reference harmonic over H(i k w)."""
        return self.r_coeffs / self.loop_response(lag)

    def _setpoints(self, st: FigureEightState, t_s: NDArray[np.float64]) -> tuple[NDArray[np.float64], ...]:
        """The setpoint (p, v, a), each (N, 3), at times ``t_s`` during RUNNING."""
        t_s = np.asarray(t_s, dtype=float)
        t0 = st.t_lap0_s
        period = self.ref.period_s
        t_end = t0 + period * self.cfg.laps
        sets = st.sets
        p, v, a = HarmonicSetpoint(t0, self.omega, sets[0]).evaluate(t_s)
        # lap boundaries: blend set j-1 -> j over LAP_BLEND_S from t0 + j P
        for j in range(1, len(sets)):
            d_p, d_v, d_a = HarmonicSetpoint(t0, self.omega, sets[j] - sets[j - 1]).evaluate(t_s)
            b, db, ddb = _smoothstep((t_s - (t0 + j * period)) / LAP_BLEND_S, LAP_BLEND_S)
            b, db, ddb = b[:, None], db[:, None], ddb[:, None]
            p = p + b * d_p
            v = v + db * d_p + b * d_v
            a = a + ddb * d_p + 2 * db * d_v + b * d_a
        # lead-in from rest at q0 and lead-out to rest at q_end
        q0 = HarmonicSetpoint(t0, self.omega, sets[0]).evaluate(np.array([t0 - LEAD_IN_S]))[0][0]
        for anchor, t_a, dur, rising in ((q0, t0 - LEAD_IN_S, LEAD_IN_S, True), (self._q_end(st), t_end, LEAD_OUT_S, False)):
            b, db, ddb = _smoothstep((t_s - t_a) / dur, dur)
            if not rising:
                b, db, ddb = 1.0 - b, -db, -ddb
            b, db, ddb = b[:, None], db[:, None], ddb[:, None]
            rel = p - anchor
            p = anchor + b * rel
            a = ddb * rel + 2 * db * v + b * a
            v = db * rel + b * v
        return p, v, a

    def _q_end(self, st: FigureEightState) -> NDArray[np.float64]:
        """Where the vehicle comes to rest after the laps: the eight's centre."""
        return np.asarray(self.ref.center_W_m, dtype=float)

    def lap_start_W(self, lag: LoopModel | None) -> NDArray[np.float64]:
        """q0: where the lead-in starts (the compensated curve LEAD_IN_S before the lap)."""
        hs = HarmonicSetpoint(0.0, self.omega, self.compensated(lag))
        return hs.evaluate(np.array([-LEAD_IN_S]))[0][0]

    # ------------------------------------------------------------- phases

    def begin(self, obs: Observation) -> tuple[FigureEightState, tuple[Command, ...]]:
        q0 = self.lap_start_W(None)
        p_h = np.asarray(obs.vehicle.p_W, dtype=float)
        if self.cfg.lag_compensation:
            target = q0 + PROBE_OFFSET_W_M
            step = Step.TO_PROBE
        else:
            target = q0
            step = Step.PROBE  # no identification: the move to q0 is the last one
        dur = move_duration_s(float(np.linalg.norm(target - p_h)), self.limits.v_max_m_s, self.limits.a_max_m_s2)
        move = min_jerk_trajectory(obs.t_s + self.t_s_s, p_h, target, dur, self.t_s_s, obs.vehicle.yaw_rad, self.ref.yaw_rad)
        st = FigureEightState(step=step, moves=(move,), step_end_s=float(move.t_s[-1]) + (max(1.0, self.cfg.hover_before_s) if step is Step.TO_PROBE else SETTLE_S))
        return st, (Queue(move, replace=True), Event("figure_eight", {"step": step.value, "target_W": target.tolist()}))

    def run(
        self, st: FigureEightState, obs: Observation
    ) -> tuple[FigureEightState, tuple[Command, ...], Phase, RunResult | None]:
        t = obs.t_s
        veh = obs.vehicle
        if st.step in (Step.TO_PROBE, Step.PROBE) and veh.stamp_s > st.last_stamp_s and veh.stamp_s >= st.moves[0].t_s[0]:
            st = replace(
                st,
                rec_t_s=st.rec_t_s + (float(veh.stamp_s),),
                rec_p_W=st.rec_p_W + (tuple(float(x) for x in veh.p_W),),  # type: ignore[arg-type]
                last_stamp_s=float(veh.stamp_s),
            )
        if st.step is Step.TO_PROBE:
            if t < st.step_end_s:
                return st, (), Phase.TO_START, None
            # the identification move: probe point -> q0 (prior)
            q0 = self.lap_start_W(None)
            p_from = np.asarray(veh.p_W, dtype=float) if obs.queue_end is None else np.asarray(obs.queue_end.p_W)
            dur = move_duration_s(float(np.linalg.norm(q0 - p_from)), self.limits.v_max_m_s, self.limits.a_max_m_s2)
            probe = min_jerk_trajectory(t + self.t_s_s, p_from, q0, dur, self.t_s_s, self.ref.yaw_rad)
            st = replace(st, step=Step.PROBE, moves=st.moves + (probe,), step_end_s=float(probe.t_s[-1]) + SETTLE_S)
            return st, (Queue(probe, replace=True), Event("figure_eight", {"step": "probe"})), Phase.TO_START, None

        if st.step is Step.PROBE:
            if t < st.step_end_s:
                return st, (), Phase.TO_START, None
            return self._start_laps(st, obs)

        return self._laps(st, obs)

    def _start_laps(
        self, st: FigureEightState, obs: Observation
    ) -> tuple[FigureEightState, tuple[Command, ...], Phase, RunResult | None]:
        events: list[Command] = []
        lag: LoopModel | None = None
        if self.cfg.lag_compensation and len(st.moves) > 1 and len(st.rec_t_s) > 1:
            # the setpoints streamed since the first move began (each move, then its end held)
            t_rec = st.moves[0].t_s[0] + self.t_s_s * np.arange(int((st.rec_t_s[-1] - st.moves[0].t_s[0]) / self.t_s_s) + 2)
            sp_rec = _held_moves(st.moves, t_rec)
            try:
                lag = identify_loop(t_rec, sp_rec[:, :2], np.array(st.rec_t_s), np.array(st.rec_p_W)[:, :2], self.prior.gains)
                events.append(
                    Event(
                        "loop_identified",
                        {"drag_per_s": lag.drag_per_s, "attitude_tau_s": lag.attitude_tau_s, "delay_s": lag.delay_s, "residual_m": lag.residual_m},
                    )
                )
            except ValueError as err:
                events.append(Event("lag_identification_failed", {"reason": str(err)}))
        coeffs = self.compensated(lag)
        # the lap starts once the lead-in from q0 (where we hover) is over
        q0_now = self.lap_start_W(lag)
        t_lap0 = obs.t_s + self.t_s_s + LEAD_IN_S
        st = replace(st, step=Step.LAPS, lag=lag, t_lap0_s=t_lap0, sets=(coeffs,), rec_t_s=(), rec_p_W=(), lap_index=0)
        # if identification moved q0, glide there as part of the lead-in (short move)
        p_from = np.asarray(obs.vehicle.p_W) if obs.queue_end is None else np.asarray(obs.queue_end.p_W)
        cmds: list[Command] = list(events)
        gap = float(np.linalg.norm(q0_now - p_from))
        if gap > 0.02:
            dur = move_duration_s(gap, self.limits.v_max_m_s, self.limits.a_max_m_s2)
            glide = min_jerk_trajectory(obs.t_s + self.t_s_s, p_from, q0_now, dur, self.t_s_s, self.ref.yaw_rad)
            t_lap0 = float(glide.t_s[-1]) + LEAD_IN_S
            st = replace(st, t_lap0_s=t_lap0)
            cmds.append(Queue(glide, replace=True))
            st = replace(st, queued_until_s=float(glide.t_s[-1]))
        else:
            st = replace(st, queued_until_s=obs.t_s)
        cmds.append(Event("figure_eight", {"step": "laps", "t_lap0_s": t_lap0, "coeffs": _coeff_record(coeffs)}))
        st, more = self._queue_ahead(st, obs.t_s)
        return st, tuple(cmds) + more, Phase.RUNNING, None

    def _queue_ahead(self, st: FigureEightState, t_now_s: float) -> tuple[FigureEightState, tuple[Command, ...]]:
        t_stop = st.t_lap0_s + self.ref.period_s * self.cfg.laps + LEAD_OUT_S
        if st.queued_until_s >= t_stop or st.queued_until_s - t_now_s > AHEAD_S:
            return st, ()
        start = max(st.queued_until_s, t_now_s) + self.t_s_s
        # never queue past the next lap boundary before its coefficients are learnt
        horizon = min(start + CHUNK_S, t_stop)
        next_boundary = st.t_lap0_s + self.ref.period_s * len(st.sets)
        if self.cfg.lag_compensation and len(st.sets) < self.cfg.laps:
            horizon = min(horizon, next_boundary)
        if horizon <= start:
            return st, ()
        t = start + self.t_s_s * np.arange(int(math.floor((horizon - start) / self.t_s_s + 1e-9)) + 1)
        p, v, a = self._setpoints(st, t)
        traj = Trajectory(t, p, v, a, np.full(len(t), self.ref.yaw_rad))
        return replace(st, queued_until_s=float(t[-1])), (Queue(traj, replace=True),)

    def _laps(
        self, st: FigureEightState, obs: Observation
    ) -> tuple[FigureEightState, tuple[Command, ...], Phase, RunResult | None]:
        t = obs.t_s
        veh = obs.vehicle
        period = self.ref.period_s
        t0 = st.t_lap0_s
        t_end = t0 + period * self.cfg.laps
        cmds: list[Command] = []
        stamp = float(veh.stamp_s)
        if stamp > st.last_stamp_s:
            st = replace(st, last_stamp_s=stamp)
            if t0 <= stamp <= t_end:
                r = self.ref.evaluate(np.array([stamp - t0])).p_W[0]
                err = float(np.linalg.norm(np.asarray(veh.p_W) - r))
                lap = min(int((stamp - t0) // period), self.cfg.laps - 1)
                if lap > st.lap_index:
                    st = replace(st, lap_rmse_m=st.lap_rmse_m + (math.sqrt(st.lap_sq / max(st.lap_n, 1)),), lap_sq=0.0, lap_n=0, lap_index=lap)
                st = replace(
                    st,
                    sq_err_sum_m2=st.sq_err_sum_m2 + err * err,
                    n_err=st.n_err + 1,
                    max_err_m=max(st.max_err_m, err),
                    lap_sq=st.lap_sq + err * err,
                    lap_n=st.lap_n + 1,
                )
                # learning record: the steady part of the current coefficient set
                set_start = t0 + period * (len(st.sets) - 1) + (LAP_BLEND_S if len(st.sets) > 1 else 1.0)
                if stamp >= set_start:
                    st = replace(
                        st,
                        rec_t_s=st.rec_t_s + (stamp,),
                        rec_p_W=st.rec_p_W + (tuple(float(x) for x in veh.p_W),),  # type: ignore[arg-type]
                    )
        # learn the next lap's coefficients just before its samples must be queued
        next_boundary = t0 + period * len(st.sets)
        if self.cfg.lag_compensation and len(st.sets) < self.cfg.laps and st.queued_until_s >= next_boundary - self.t_s_s * 1.5:
            st, ev = self._learn(st)
            cmds.extend(ev)
        st, more = self._queue_ahead(st, t)
        cmds.extend(more)
        if t >= t_end + LEAD_OUT_S:
            lap_rmse = st.lap_rmse_m + ((math.sqrt(st.lap_sq / st.lap_n),) if st.lap_n else ())
            st = replace(st, lap_rmse_m=lap_rmse)
            return st, tuple(cmds), Phase.RUNNING, RunResult(Outcome.SUCCESS, {})
        return st, tuple(cmds), Phase.RUNNING, None

    def _learn(self, st: FigureEightState) -> tuple[FigureEightState, tuple[Command, ...]]:
        """Iterative learning: correct each harmonic by the last lap's flown error."""
        current = st.sets[-1]
        if len(st.rec_t_s) < 50:
            new = current
            ev: tuple[Command, ...] = (Event("lap_learning_skipped", {"samples": len(st.rec_t_s)}),)
        else:
            y = fit_harmonics(np.array(st.rec_t_s), np.array(st.rec_p_W), st.t_lap0_s, self.omega)
            h = self.loop_response(st.lag)
            new = current + (self.r_coeffs - y) / h
            ev = (Event("lap_learning", {"lap": len(st.sets), "coeffs": _coeff_record(new), "flown": _coeff_record(y)}),)
        return replace(st, sets=st.sets + (new,), rec_t_s=(), rec_p_W=()), ev

    def progress(self, inner: FigureEightState, obs: Observation) -> str:
        rmse = math.sqrt(inner.sq_err_sum_m2 / inner.n_err) if inner.n_err else float("nan")
        return f"step={inner.step.value} lap={min(inner.lap_index + 1, self.cfg.laps)}/{self.cfg.laps} rmse={rmse:.3f} m"

    def extra_report(self, inner: FigureEightState | None) -> dict[str, Any]:
        out: dict[str, Any] = {
            "mode_switches": 0,
            "laps": self.cfg.laps,
            "size_m": [self.cfg.size_x_m, self.cfg.size_y_m],
            "peak_reference_speed_m_s": round(self.ref.peak_speed_m_s, 3),
            "lag_compensation": self.cfg.lag_compensation,
        }
        if inner is None or inner.n_err == 0:
            out.update(tracking_rmse_m=None, tracking_max_error_m=None)
            return out
        out["tracking_rmse_m"] = round(math.sqrt(inner.sq_err_sum_m2 / inner.n_err), 4)
        out["tracking_max_error_m"] = round(inner.max_err_m, 4)
        out["tracking_samples"] = inner.n_err
        out["lap_rmse_m"] = [round(x, 4) for x in inner.lap_rmse_m]
        if inner.lag is not None:
            out["identified_drag_per_s"] = round(inner.lag.drag_per_s, 3)
            out["identified_attitude_tau_s"] = round(inner.lag.attitude_tau_s, 3)
            out["identified_delay_s"] = round(inner.lag.delay_s, 3)
        return out


def _held_moves(moves: tuple[Trajectory, ...], t_s: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, 3) the setpoint positions at ``t_s`` when each move replaced the last one
    at its start and its end was held afterwards."""
    out = np.empty((len(t_s), 3))
    for i, t in enumerate(t_s):
        active = moves[0]
        for m in moves:
            if m.t_s[0] <= t:
                active = m
        for j in range(3):
            out[i, j] = np.interp(t, active.t_s, active.p_W[:, j])
    return out


def _coeff_record(c: NDArray[np.complex128]) -> dict[str, list[list[float]]]:
    """JSON form of a coefficient set: per harmonic, [re, im] per axis."""
    return {f"k{k}": [[round(float(z.real), 5), round(float(z.imag), 5)] for z in c[row]] for row, k in enumerate(HARMONICS)}
