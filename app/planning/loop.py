"""PX4's closed position loop as a model, identified from telemetry, and its inverse.

PX4's multicopter position controller (v1.16, offboard) takes a position, velocity
and acceleration setpoint and flies ``a_cmd = PID(p, v) + a_sp``; the vehicle's drag,
attitude lag and the link's dead time make the flown path lag a consistent
trajectory by about half a second at a few m/s (see :class:`LoopModel`). Two uses:

* the figure-eight mission divides each harmonic of its reference by the loop's
  frequency response (:meth:`LoopModel.response`);
* any planned trajectory (an obstacle-field patch, a gate approach) gets the
  acceleration feed-forward that makes the loop's output follow it
  (:func:`feedforward`), so the trajectory that was checked is the one that is
  flown, not one half a second behind it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
from numpy.typing import NDArray
from scipy.optimize import least_squares
from scipy.signal import cont2discrete, lfilter

from app.frames import G_M_S2
from app.planning.kernels import flown_kernel
from app.planning.trajectory import Trajectory

__all__ = ["Px4PositionGains", "LoopModel", "FlownPath", "identify_loop", "feedforward"]

@dataclass(frozen=True)
class Px4PositionGains:
    """PX4 v1.16 multicopter position-control defaults (the known part of the model).

    The ``*_vel_*`` gains are PX4's ``MPC_*_VEL_*_ACC`` (m/s^2 per m/s).
    """

    xy_p: float = 0.95  # MPC_XY_P, 1/s
    xy_vel_p: float = 1.8  # MPC_XY_VEL_P_ACC
    xy_vel_i: float = 0.4  # MPC_XY_VEL_I_ACC
    xy_vel_d: float = 0.2  # MPC_XY_VEL_D_ACC
    z_p: float = 1.0  # MPC_Z_P
    z_vel_p: float = 4.0  # MPC_Z_VEL_P_ACC
    z_vel_i: float = 2.0  # MPC_Z_VEL_I_ACC
    z_vel_d: float = 0.0  # MPC_Z_VEL_D_ACC


@dataclass(frozen=True)
class LoopModel:
    """PX4's closed position loop per axis, from a consistent p+v+a setpoint to position.

    With ``v_cmd = K_p (p_sp - p) + v_sp``,
    ``a_cmd = (K_v + K_i / s) (v_cmd - v) - K_d s v + a_sp`` (PX4 puts the D term on
    the measured velocity), an attitude/thrust lag ``1 / (1 + tau s)`` from ``a_cmd``
    to the thrust acceleration, a linear drag ``-D v`` the feed-forward knows nothing
    of (PX4 SIH's SIH_KDV / mass is 1 /s) and a dead time ``d``, and with
    ``p_sp = P``, ``v_sp = s P``, ``a_sp = s^2 P``::

        H(s) = e^{-s d} (s^3 + K_v s^2 + (K_v K_p + K_i) s + K_i K_p)
               / (tau s^4 + (1 + D tau + K_d) s^3 + (D + K_v) s^2 + (K_v K_p + K_i) s + K_i K_p)

    H(0) = 1 (the integrator); the drag is what makes the feed-forward fall short and
    the flown path lag about half a second at the figure eight's frequencies.

    Attributes
    ----------
    gains : Px4PositionGains
    drag_per_s : float
        D, 1/s (linear drag per unit mass).
    attitude_tau_s : float
        tau, seconds.
    delay_s : float
        d, seconds (telemetry and link latency).
    residual_m : float
        RMS fit residual when identified from telemetry, metres (nan for the prior).
    """

    gains: Px4PositionGains = Px4PositionGains()
    drag_per_s: float = 1.0
    attitude_tau_s: float = 0.1
    delay_s: float = 0.0
    residual_m: float = math.nan

    def polynomials(self, vertical: bool = False) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        """(num, den) of H(s) without the dead time, highest power first."""
        g = self.gains
        if vertical:
            kp, kv, ki, kd = g.z_p, g.z_vel_p, g.z_vel_i, g.z_vel_d
        else:
            kp, kv, ki, kd = g.xy_p, g.xy_vel_p, g.xy_vel_i, g.xy_vel_d
        tau, drag = self.attitude_tau_s, self.drag_per_s
        num = np.array([1.0, kv, kv * kp + ki, ki * kp])
        den = np.array([tau, 1.0 + drag * tau + kd, drag + kv, kv * kp + ki, ki * kp])
        return num, den

    def response(self, omega_rad_s: NDArray[np.float64] | float, vertical: bool = False) -> NDArray[np.complex128]:
        """H(i w) at angular frequencies ``omega_rad_s`` (rad/s, any shape)."""
        w = np.asarray(omega_rad_s, dtype=float)
        num, den = self.polynomials(vertical)
        s = 1j * w
        return np.polyval(num, s) / np.polyval(den, s) * np.exp(-s * self.delay_s)

    def simulate(self, t_s: NDArray[np.float64], sp: NDArray[np.float64], vertical: bool = False) -> NDArray[np.float64]:
        """Response (N, k) to a setpoint record (N, k) at a fixed period that starts at rest."""
        dt = float(np.median(np.diff(t_s)))
        num, den = self.polynomials(vertical)
        bd, ad, _ = cont2discrete((num, den), dt, method="bilinear")
        base = sp[0]
        y = lfilter(np.ravel(bd), ad, sp - base, axis=0) + base
        if self.delay_s > 0:
            out = np.empty_like(y)
            for j in range(y.shape[1]):
                out[:, j] = np.interp(t_s - self.delay_s, t_s, y[:, j], left=base[j])
            y = out
        return y


def identify_loop(
    t_s: NDArray[np.float64],
    sp_W: NDArray[np.float64],
    t_meas_s: NDArray[np.float64],
    p_meas_W: NDArray[np.float64],
    gains: Px4PositionGains = Px4PositionGains(),
) -> LoopModel:
    """Identify drag, attitude lag and dead time of :class:`LoopModel` from telemetry.

    The PX4 gains are known (its parameters); D, tau and d are fitted by least squares
    of the model's response to the setpoint record against the flown positions: a
    coarse grid over (D, d) (the error is not convex in d), then
    :func:`scipy.optimize.least_squares` over all three.

    Parameters
    ----------
    t_s : (N,) ndarray
        Setpoint times at a fixed period, seconds; the record starts at rest.
    sp_W : (N, k) ndarray
        Setpoint positions, metres, F_W (k horizontal axes).
    t_meas_s : (M,) ndarray
        Telemetry stamps, seconds, within the record.
    p_meas_W : (M, k) ndarray
        Flown positions, metres.

    Raises
    ------
    ValueError
        The record is too short or does not move (nothing to identify).
    """
    t_s = np.asarray(t_s, dtype=float)
    sp = np.asarray(sp_W, dtype=float)
    tm = np.asarray(t_meas_s, dtype=float)
    pm = np.asarray(p_meas_W, dtype=float)
    if len(t_s) < 10 or len(tm) < 10:
        raise ValueError("identification record too short")
    if float(np.max(np.ptp(sp, axis=0))) < 0.3:
        raise ValueError("identification record does not move (< 0.3 m)")

    def residuals(x: NDArray[np.float64]) -> NDArray[np.float64]:
        model = LoopModel(gains, float(x[0]), float(x[1]), float(x[2]))
        y = model.simulate(t_s, sp)
        pred = np.stack([np.interp(tm, t_s, y[:, j]) for j in range(sp.shape[1])], axis=1)
        return (pred - pm).ravel()

    best = (math.inf, np.array([1.0, 0.1, 0.0]))
    for drag in np.arange(0.0, 3.01, 0.2):
        for delay in np.arange(0.0, 0.41, 0.1):
            x = np.array([drag, 0.1, delay])
            e = float(np.sum(residuals(x) ** 2))
            if e < best[0]:
                best = (e, x)
    # the response is simulated at the record's period and delayed by interpolation,
    # so it is smooth in (D, tau, d) only at steps well above rounding: a relative
    # finite-difference step of 1e-4, not least_squares' default of about 1e-8, whose
    # Jacobian sees the steps of the discretisation and stalls short of the optimum
    fit = least_squares(residuals, best[1], bounds=([0.0, 0.005, 0.0], [5.0, 1.0, 1.0]), diff_step=1e-4)
    d, tau, delay = (float(v) for v in fit.x)
    rms = math.sqrt(float(np.mean(fit.fun**2)))
    return LoopModel(gains, d, tau, delay, rms)


def feedforward(traj: Trajectory, model: LoopModel, jerk_max_m_s3: float | None = None) -> Trajectory:
    """The setpoint whose flown path, through ``model``, is ``traj`` itself.

    Keeping ``p_sp = P`` and ``v_sp = P'`` and sending the acceleration
    feed-forward

    ``a_sp = (1 + K_d + tau D) P'' + D P' + tau P'''``

    turns the loop's error equation homogeneous: with ``e = P - p``,
    ``den(s) e = 0`` (the denominator of :class:`LoopModel`, stable), so a vehicle
    that starts on the trajectory stays on it. The D term cancels the drag the
    plain feed-forward knows nothing of, the ``tau`` terms the attitude lag, ``K_d``
    PX4's derivative on the measured acceleration. Dead time is not advanced (it
    would need the next patch); the identified ones are tens of milliseconds.

    The jerk ``P'''`` is the central difference of the trajectory's accelerations
    (one-sided at the ends), its norm clipped at ``jerk_max_m_s3`` when given (a
    trapezoidal move's corner steps its acceleration: no autopilot flies that jerk,
    and a one-sample spike of the feed-forward would only shake the vehicle).
    Position, velocity, yaw and times are unchanged.

    Parameters
    ----------
    traj : Trajectory
        What the vehicle should fly (a checked patch, a move), at a fixed period.
    model : LoopModel
        The autopilot's closed loop (the prior, or identified).
    jerk_max_m_s3 : float, optional
        Clip of the jerk term, m/s^3.

    Returns
    -------
    Trajectory
        The same samples with the compensated ``a_W``.
    """
    n = len(traj)
    if n == 0:
        return traj
    a = traj.a_W
    if n >= 2:
        dt = float(traj.t_s[1] - traj.t_s[0])
        jerk = np.gradient(a, dt, axis=0)
        if jerk_max_m_s3 is not None:
            norm = np.linalg.norm(jerk, axis=1, keepdims=True)
            jerk = jerk * np.minimum(1.0, jerk_max_m_s3 / np.maximum(norm, 1e-12))
    else:
        jerk = np.zeros_like(a)
    g = model.gains
    tau, drag = model.attitude_tau_s, model.drag_per_s
    kd = np.array([g.xy_vel_d, g.xy_vel_d, g.z_vel_d])
    a_sp = (1.0 + kd + tau * drag) * a + drag * traj.v_W + tau * jerk
    return replace(traj, a_W=a_sp)


@dataclass(frozen=True)
class FlownPath:
    """Where the vehicle will be, flying queued setpoints from the state it is in now.

    A plan is checked where it runs; the vehicle flies it a few tenths of a metre
    off at speed, most where one plan joins the next while the vehicle still turns
    or lags the last one (each contact with an obstacle the lockstep sweeps traced
    at 4-6 m/s was the vehicle 0.3-0.6 m off a plan checked clear). This model
    rolls PX4's cascade forward from the vehicle's state over the setpoints it will
    be sent, the mission's feed-forward included (:func:`feedforward`, whose jerk
    term it leaves out), per step ``T``:

    * ``v_c = v_sp + K_p (p_sp - p)``,
      ``a_c = (1 + K_d + tau D) a_sp + D v_sp + K_v (v_c - v) - K_d a_m``, with
      ``a_m`` the measured acceleration (PX4's derivative acts on the measurement;
      vertically ``K_d`` = 0);
    * the horizontal command slews at ``onset_jerk_m_s3`` (PX4 SITL's measured
      acceleration onset, see :mod:`app.sim.dynamics`) and tilts no further than
      ``tilt_max_deg`` (MPC_TILTMAX_AIR);
    * the thrust's acceleration follows with the lag ``attitude_tau_s``; the
      vehicle accelerates by it less the drag ``D v``;
    * each setpoint acts ``delay_s`` after it is sent (the link and the estimator).

    The thrust's acceleration at the start is the attitude's: ``g`` times the
    horizontal part of the body's z axis over its vertical part (level thrust
    holding the altitude). The velocity integrators are taken as settled (the
    feed-forward of the drag leaves them little to hold). A model, not PX4: what it
    is for is the path's shape after a join, in the tenths of a metre the shield's
    margins do not cover. The simulator's cascade (:class:`app.sim.controller.Px4Controller`
    with its attitude and rate loops) is the fuller model, but costs tens of
    microseconds a step in the interpreter; this one is a compiled loop of about
    100 steps a plan (:func:`app.planning.kernels.flown_kernel`, about 12 us with
    its call), cheap enough for every check.
    """

    gains: Px4PositionGains = Px4PositionGains()
    drag_per_s: float = 1.0
    attitude_tau_s: float = 0.1
    delay_s: float = 0.07
    onset_jerk_m_s3: float = 8.0
    tilt_max_deg: float = 45.0

    def __post_init__(self) -> None:
        for name in ("drag_per_s", "delay_s"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v >= 0.0):
                raise ValueError(f"FlownPath.{name} must be finite and >= 0, got {v!r}")
        for name in ("attitude_tau_s", "onset_jerk_m_s3"):
            v = getattr(self, name)
            if not (math.isfinite(v) and v > 0.0):
                raise ValueError(f"FlownPath.{name} must be finite and > 0, got {v!r}")
        if not 0.0 < self.tilt_max_deg < 90.0:
            raise ValueError(f"FlownPath.tilt_max_deg must be in (0, 90), got {self.tilt_max_deg!r}")

    def params(self, t_s_s: float) -> NDArray[np.float64]:
        """The kernel's parameter vector at the setpoint period ``t_s_s``."""
        g = self.gains
        a_lim = G_M_S2 * math.tan(math.radians(self.tilt_max_deg))
        return np.array(
            [
                t_s_s,
                g.xy_p,
                g.xy_vel_p,
                g.xy_vel_d,
                g.z_p,
                g.z_vel_p,
                self.drag_per_s,
                self.onset_jerk_m_s3,
                a_lim,
                self.attitude_tau_s,
                G_M_S2,
            ]
        )

    def fly(
        self,
        stamp_s: float,
        p_W: NDArray[np.float64],
        v_W: NDArray[np.float64],
        R_WB: NDArray[np.float64],
        t_s: NDArray[np.float64],
        P: NDArray[np.float64],
        V: NDArray[np.float64],
        A: NDArray[np.float64],
        lead: tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]] | None = None,
        params: NDArray[np.float64] | None = None,
    ) -> tuple[NDArray[np.float64], float]:
        """(positions, largest distance to the plan): the vehicle at each of a plan's samples.

        The plan: positions ``P``, velocities ``V``, accelerations ``A`` (n, 3) at the
        times ``t_s`` (n,), a fixed period apart, as planned (the model adds the
        feed-forward). ``lead``: the (m, 3) setpoints queued before it, the last a
        period before ``t_s[0]``. The vehicle's state (``p_W``, ``v_W``, ``R_WB``) at
        ``stamp_s`` is carried at its velocity to the first setpoint at or after it,
        and flown from there; plan samples already past are where it is. The
        setpoint that acts in each step is the one sent ``delay_s`` earlier (in whole
        periods, a half rounded up), the first one for steps before it. ``params``:
        :meth:`params` at the period, if already made; its period is then the one
        stepped at.

        Raises
        ------
        ValueError
            Fewer than two plan samples, or no setpoint at or after ``stamp_s``.
        """
        n = len(t_s)
        if n < 2:
            raise ValueError("FlownPath: a plan needs at least two samples")
        # the period: the parameters' (the planner's T_s), not the difference of two
        # stamps, which rounding moves by ulps
        dt = float(t_s[1] - t_s[0]) if params is None else float(params[0])
        LP, LV, LA = (_NO_SETPOINTS,) * 3 if lead is None else lead
        m = len(LP)
        t_first = float(t_s[0]) - m * dt
        k = max(0, math.ceil((stamp_s - t_first) / dt - 1e-6))
        if k >= m + n:
            raise ValueError(f"FlownPath: no setpoint at or after t = {stamp_s:.3f} s (last {float(t_s[-1]):.3f} s)")
        carry = t_first + k * dt - stamp_s
        prm = self.params(dt) if params is None else params
        # the delay in whole periods, a half rounded up (0.07 s at 50 Hz is 3.5 periods,
        # and the stamps' rounding must not decide between 3 and 4)
        lag = int(math.floor(self.delay_s / dt + 0.5 + 1e-6))
        out, dev2 = flown_kernel(p_W, v_W, R_WB, LP, LV, LA, P, V, A, k, carry, lag, prm)
        return out, math.sqrt(dev2)


_NO_SETPOINTS = np.zeros((0, 3))
_NO_SETPOINTS.flags.writeable = False
