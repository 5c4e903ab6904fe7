"""A PX4-like cascaded multicopter controller, in F_W (x forward/north, y left, z up).

The structure follows PX4 v1.16's ``mc_pos_control`` (PositionControl, ControlMath)
and ``mc_att_control`` / ``mc_rate_control``, re-derived here in the world's z-up
frame (PX4 works in NED; the sign of every vertical quantity flips):

1. position P loop: ``v_sp = v_ff + MPC_XY_P (p_sp - p)``, the horizontal velocity
   limited to MPC_XY_VEL_MAX with priority to the position part over the
   feed-forward (ControlMath::constrainXY), vertical to MPC_Z_VEL_MAX_UP/DN;
2. velocity PID: ``a_sp = a_ff + P e_v + I int(e_v) - D dv/dt`` (derivative on the
   measured, 5 Hz low-passed velocity: MPC_VELD_LP), with PX4's anti-windup: vertical
   conditional integration at the thrust limits, horizontal tracking anti-windup
   (gain 2 / MPC_XY_VEL_P_ACC) against the produced acceleration;
3. acceleration to thrust: tilt ``(a_x, a_y, g)`` limited to MPC_TILTMAX_AIR,
   collective thrust scaled by MPC_THR_HOVER and projected on the body axis, vertical
   thrust prioritised with a horizontal margin MPC_THR_XY_MARG, limits
   MPC_THR_MIN..MPC_THR_MAX;
4. attitude P (reduced attitude first, yaw weighted by MC_YAW_WEIGHT) to body rates,
   limited to MC_ROLLRATE_MAX, MC_PITCHRATE_MAX, MC_YAWRATE_MAX;
5. rate PID with derivative on the measurement, output a normalised torque in [-1, 1].

One element is not PX4's own: with ``jerk_limit=True`` the horizontal acceleration
setpoint is slew-limited at MPC_JERK_MAX before the thrust is formed. It stands for
the slower acceleration onset of the PX4 SITL loop measured on its offboard link
(see the calibration table of :mod:`app.sim.dynamics`); PX4 itself applies no jerk
limit to offboard setpoints.

NaN components of a setpoint are not controlled, as in PX4's ``trajectory_setpoint``:
a NaN position leaves the velocity feed-forward alone, a NaN velocity and position
leaves the acceleration alone.

The code is written with Python floats, not numpy, because one step must cost a few
tens of microseconds (the simulator runs it at 250 Hz, in lockstep far faster).
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass, field, fields, replace
from typing import Any, Mapping

import numpy as np
from numpy.typing import ArrayLike, NDArray

from app.errors import ConfigError, SetpointError
from app.frames import G_M_S2

__all__ = ["G_M_S2", "Setpoint", "Px4Params", "Px4Controller", "ControlOutput"]


_NAN3 = (math.nan, math.nan, math.nan)


def _vec3(name: str, value: ArrayLike | None) -> tuple[NDArray[np.float64], tuple[float, float, float]]:
    """A read-only (3,) copy and its float tuple (the controller's fast path reads the tuple)."""
    if value is None:
        return np.full(3, np.nan), _NAN3
    arr = np.array(value, dtype=float).reshape(-1)
    if arr.shape != (3,):
        raise SetpointError(f"setpoint {name} must have 3 components, got {arr.shape[0]}")
    t = tuple(arr.tolist())
    if math.isinf(t[0]) or math.isinf(t[1]) or math.isinf(t[2]):
        raise SetpointError(f"setpoint {name} must be finite or NaN, got {list(t)}")
    arr.flags.writeable = False
    return arr, t  # type: ignore[return-value]


@dataclass(frozen=True, eq=False)
class Setpoint:
    """A trajectory setpoint like PX4's ``trajectory_setpoint``, in F_W.

    Attributes
    ----------
    p_W : (3,) ndarray
        Position, metres; NaN components are not controlled.
    v_W : (3,) ndarray
        Velocity feed-forward (or the setpoint, when the position is NaN), m/s.
    a_W : (3,) ndarray
        Acceleration feed-forward, m/s^2.
    yaw_rad : float
        Heading in F_W (counter-clockwise from x); NaN keeps the current heading.
    yaw_rate_rad_s : float
        Yaw rate feed-forward, rad/s; NaN means 0.

    Raises
    ------
    SetpointError
        A vector is not 3 long or holds an infinity, an axis has no finite component
        at all, or x and y are not given in pairs (PX4 rejects such a setpoint too).
    """

    p_W: NDArray[np.float64] = field(default_factory=lambda: np.full(3, np.nan))
    v_W: NDArray[np.float64] = field(default_factory=lambda: np.full(3, np.nan))
    a_W: NDArray[np.float64] = field(default_factory=lambda: np.full(3, np.nan))
    yaw_rad: float = math.nan
    yaw_rate_rad_s: float = math.nan

    def __post_init__(self) -> None:
        p, pt = _vec3("p_W", self.p_W)
        v, vt = _vec3("v_W", self.v_W)
        a, at = _vec3("a_W", self.a_W)
        object.__setattr__(self, "p_W", p)
        object.__setattr__(self, "v_W", v)
        object.__setattr__(self, "a_W", a)
        object.__setattr__(self, "_pva", (pt, vt, at))
        for name in ("yaw_rad", "yaw_rate_rad_s"):
            value = float(getattr(self, name))
            if math.isinf(value):
                raise SetpointError(f"setpoint {name} must be finite or NaN")
            object.__setattr__(self, name, value)
        isnan = math.isnan
        for axis in range(3):
            if isnan(pt[axis]) and isnan(vt[axis]) and isnan(at[axis]):
                raise SetpointError(
                    f"setpoint controls nothing on axis {'xyz'[axis]}: position, velocity"
                    " and acceleration are all NaN"
                )
        for t, name in ((pt, "p_W"), (vt, "v_W"), (at, "a_W")):
            if isnan(t[0]) != isnan(t[1]):
                raise SetpointError(f"setpoint {name}: x and y must be both given or both NaN")

    @classmethod
    def position(cls, p_W: ArrayLike, yaw_rad: float = math.nan) -> "Setpoint":
        """Hold or go to ``p_W`` (metres, F_W)."""
        return cls(p_W=p_W, yaw_rad=yaw_rad)

    @classmethod
    def velocity(cls, v_W: ArrayLike, yaw_rad: float = math.nan) -> "Setpoint":
        """Fly the velocity ``v_W`` (m/s, F_W) with no position control."""
        return cls(v_W=v_W, yaw_rad=yaw_rad)

    @classmethod
    def pva(
        cls, p_W: ArrayLike, v_W: ArrayLike, a_W: ArrayLike | None = None, yaw_rad: float = math.nan
    ) -> "Setpoint":
        """Position with velocity (and optionally acceleration) feed-forward."""
        return cls(p_W=p_W, v_W=v_W, a_W=a_W if a_W is not None else np.full(3, np.nan), yaw_rad=yaw_rad)


@dataclass(frozen=True)
class Px4Params:
    """PX4 v1.16 multicopter parameters, PX4 names and PX4 units (degrees where PX4 uses them).

    Defaults are PX4's defaults, except MPC_THR_HOVER, which the LoboDrone's thrust
    (twice its weight) makes 0.5 (PX4's default too).
    """

    # position and velocity loops (mc_pos_control)
    MPC_XY_P: float = 0.95
    MPC_XY_VEL_P_ACC: float = 1.8
    MPC_XY_VEL_I_ACC: float = 0.4
    MPC_XY_VEL_D_ACC: float = 0.2
    MPC_Z_P: float = 1.0
    MPC_Z_VEL_P_ACC: float = 4.0
    MPC_Z_VEL_I_ACC: float = 2.0
    MPC_Z_VEL_D_ACC: float = 0.0
    MPC_VELD_LP: float = 5.0  # Hz, low-pass of the velocity derivative
    MPC_XY_VEL_MAX: float = 12.0  # m/s
    MPC_Z_VEL_MAX_UP: float = 3.0  # m/s
    MPC_Z_VEL_MAX_DN: float = 1.5  # m/s
    MPC_TILTMAX_AIR: float = 45.0  # deg
    MPC_THR_HOVER: float = 0.5
    MPC_THR_MIN: float = 0.12
    MPC_THR_MAX: float = 1.0
    MPC_THR_XY_MARG: float = 0.3
    # smoothing of auto modes (takeoff, land, hold), not of offboard setpoints
    MPC_ACC_HOR: float = 3.0  # m/s^2
    MPC_ACC_UP_MAX: float = 4.0  # m/s^2
    MPC_ACC_DOWN_MAX: float = 3.0  # m/s^2
    MPC_JERK_MAX: float = 8.0  # m/s^3
    MPC_TKO_SPEED: float = 1.5  # m/s
    MPC_LAND_SPEED: float = 0.7  # m/s
    MIS_TAKEOFF_ALT: float = 2.5  # m
    # attitude loop (mc_att_control)
    MC_ROLL_P: float = 6.5
    MC_PITCH_P: float = 6.5
    MC_YAW_P: float = 2.8
    MC_YAW_WEIGHT: float = 0.4
    MC_ROLLRATE_MAX: float = 220.0  # deg/s
    MC_PITCHRATE_MAX: float = 220.0  # deg/s
    MC_YAWRATE_MAX: float = 200.0  # deg/s
    # rate loop (mc_rate_control), output: normalised torque
    MC_ROLLRATE_P: float = 0.15
    MC_ROLLRATE_I: float = 0.2
    MC_ROLLRATE_D: float = 0.003
    MC_PITCHRATE_P: float = 0.15
    MC_PITCHRATE_I: float = 0.2
    MC_PITCHRATE_D: float = 0.003
    MC_YAWRATE_P: float = 0.2
    MC_YAWRATE_I: float = 0.1
    MC_YAWRATE_D: float = 0.0
    MC_RR_INT_LIM: float = 0.3
    MC_PR_INT_LIM: float = 0.3
    MC_YR_INT_LIM: float = 0.3

    def __post_init__(self) -> None:
        for f in fields(self):
            value = getattr(self, f.name)
            if isinstance(value, bool) or not isinstance(value, (int, float)) or not math.isfinite(value):
                raise ConfigError(f"must be a finite number, got {value!r}", field=f.name)
            if value < 0:
                raise ConfigError(f"must be >= 0, got {value}", field=f.name)
            object.__setattr__(self, f.name, float(value))
        if not 0 < self.MPC_THR_HOVER < 1:
            raise ConfigError("must be in (0, 1)", field="MPC_THR_HOVER")
        if not self.MPC_THR_MIN < self.MPC_THR_HOVER < self.MPC_THR_MAX <= 1.0:
            raise ConfigError("need MPC_THR_MIN < MPC_THR_HOVER < MPC_THR_MAX <= 1", field="MPC_THR_MAX")
        if not 0 < self.MPC_TILTMAX_AIR < 90:
            raise ConfigError("must be in (0, 90) degrees", field="MPC_TILTMAX_AIR")
        for name in ("MPC_XY_VEL_P_ACC", "MPC_JERK_MAX", "MPC_VELD_LP"):
            if getattr(self, name) <= 0:
                raise ConfigError("must be > 0", field=name)

    def with_overrides(self, overrides: Mapping[str, Any]) -> "Px4Params":
        """A copy with some parameters changed; unknown names raise ConfigError."""
        known = {f.name for f in fields(self)}
        unknown = sorted(set(overrides) - known)
        if unknown:
            raise ConfigError(f"unknown PX4 parameter(s): {', '.join(unknown)}")
        return replace(self, **dict(overrides))

    def as_dict(self) -> dict[str, float]:
        return asdict(self)


@dataclass
class ControlOutput:
    """What the controller asks of the vehicle for one step.

    Attributes
    ----------
    thrust : float
        Collective thrust, normalised to [0, 1] of the vehicle's maximum.
    torque : tuple of 3 floats
        Normalised body torques about F_B x, y, z, each in [-1, 1].
    """

    thrust: float = 0.0
    torque: tuple[float, float, float] = (0.0, 0.0, 0.0)


def _constrain_xy(v0x: float, v0y: float, v1x: float, v1y: float, vmax: float) -> tuple[float, float]:
    """Limit |v0 + v1| to vmax, keeping v0 (the position part) first, like ControlMath::constrainXY."""
    sx, sy = v0x + v1x, v0y + v1y
    if math.hypot(sx, sy) <= vmax:
        return sx, sy
    n0 = math.hypot(v0x, v0y)
    if n0 >= vmax:
        return v0x / n0 * vmax, v0y / n0 * vmax
    n1 = math.hypot(v1x, v1y)
    if n1 < 1e-6:
        return v0x, v0y
    if n0 < 1e-6:
        return v1x / n1 * vmax, v1y / n1 * vmax
    # the largest s with |v0 + s u1| = vmax, u1 = v1 / |v1|
    ux, uy = v1x / n1, v1y / n1
    b = v0x * ux + v0y * uy
    s = -b + math.sqrt(max(b * b - n0 * n0 + vmax * vmax, 0.0))
    return v0x + s * ux, v0y + s * uy


def _quat_from_R(R: tuple[float, ...]) -> tuple[float, float, float, float]:
    """Unit quaternion (w, x, y, z) of a row-major 3x3 rotation (Shepperd's method)."""
    r00, r01, r02, r10, r11, r12, r20, r21, r22 = R
    tr = r00 + r11 + r22
    if tr > 0.0:
        s = 2.0 * math.sqrt(tr + 1.0)
        return 0.25 * s, (r21 - r12) / s, (r02 - r20) / s, (r10 - r01) / s
    if r00 > r11 and r00 > r22:
        s = 2.0 * math.sqrt(1.0 + r00 - r11 - r22)
        return (r21 - r12) / s, 0.25 * s, (r01 + r10) / s, (r02 + r20) / s
    if r11 > r22:
        s = 2.0 * math.sqrt(1.0 + r11 - r00 - r22)
        return (r02 - r20) / s, (r01 + r10) / s, 0.25 * s, (r12 + r21) / s
    s = 2.0 * math.sqrt(1.0 + r22 - r00 - r11)
    return (r10 - r01) / s, (r02 + r20) / s, (r12 + r21) / s, 0.25 * s


def _clamp(x: float, lo: float, hi: float) -> float:
    return lo if x < lo else (hi if x > hi else x)


def _qmul(a: tuple[float, ...], b: tuple[float, ...]) -> tuple[float, float, float, float]:
    aw, ax, ay, az = a
    bw, bx, by, bz = b
    return (
        aw * bw - ax * bx - ay * by - az * bz,
        aw * bx + ax * bw + ay * bz - az * by,
        aw * by - ax * bz + ay * bw + az * bx,
        aw * bz + ax * by - ay * bx + az * bw,
    )


def _qconj(q: tuple[float, ...]) -> tuple[float, float, float, float]:
    return q[0], -q[1], -q[2], -q[3]


def _quat_between(ax: float, ay: float, az: float, bx: float, by: float, bz: float) -> tuple[float, ...]:
    """Shortest rotation taking unit vector a to unit vector b."""
    cx, cy, cz = ay * bz - az * by, az * bx - ax * bz, ax * by - ay * bx
    d = ax * bx + ay * by + az * bz
    if d < -0.99999:
        # opposite: any axis perpendicular to a
        px, py, pz = (0.0, -az, ay) if abs(ax) < 0.9 else (-az, 0.0, ax)
        n = math.sqrt(px * px + py * py + pz * pz)
        return 0.0, px / n, py / n, pz / n
    w = 1.0 + d
    n = math.sqrt(w * w + cx * cx + cy * cy + cz * cz)
    return w / n, cx / n, cy / n, cz / n


class Px4Controller:
    """The cascade of PX4's position, velocity, attitude and rate controllers.

    Parameters
    ----------
    params : Px4Params
    dt_s : float
        Step of every loop, seconds (PX4 runs its loops at 250 Hz and more; running
        the position loop at the rate loop's period is the small idealisation).
    jerk_limit : bool
        Slew-limit the horizontal acceleration setpoint at MPC_JERK_MAX (the SITL
        onset element of the calibration; off gives PX4's bare cascade).
    """

    def __init__(self, params: Px4Params, dt_s: float, jerk_limit: bool = False) -> None:
        if not dt_s > 0:
            raise ConfigError(f"controller step must be > 0 s, got {dt_s}")
        self.dt_s = float(dt_s)
        self.jerk_limit = bool(jerk_limit)
        self.set_params(params)
        self.reset()

    def set_params(self, params: Px4Params) -> None:
        """Take new parameters (integrators are kept, as PX4 does)."""
        p = params
        self.params = p
        self._kp = (p.MPC_XY_P, p.MPC_XY_P, p.MPC_Z_P)
        self._kv_p = (p.MPC_XY_VEL_P_ACC, p.MPC_XY_VEL_P_ACC, p.MPC_Z_VEL_P_ACC)
        self._kv_i = (p.MPC_XY_VEL_I_ACC, p.MPC_XY_VEL_I_ACC, p.MPC_Z_VEL_I_ACC)
        self._kv_d = (p.MPC_XY_VEL_D_ACC, p.MPC_XY_VEL_D_ACC, p.MPC_Z_VEL_D_ACC)
        self._tilt_max = math.radians(p.MPC_TILTMAX_AIR)
        self._att_p = (p.MC_ROLL_P, p.MC_PITCH_P, p.MC_YAW_P)
        self._rate_max = tuple(math.radians(x) for x in (p.MC_ROLLRATE_MAX, p.MC_PITCHRATE_MAX, p.MC_YAWRATE_MAX))
        self._rate_p = (p.MC_ROLLRATE_P, p.MC_PITCHRATE_P, p.MC_YAWRATE_P)
        self._rate_i = (p.MC_ROLLRATE_I, p.MC_PITCHRATE_I, p.MC_YAWRATE_I)
        self._rate_d = (p.MC_ROLLRATE_D, p.MC_PITCHRATE_D, p.MC_YAWRATE_D)
        self._rate_int_lim = (p.MC_RR_INT_LIM, p.MC_PR_INT_LIM, p.MC_YR_INT_LIM)
        # first-order low-pass of the velocity derivative (MPC_VELD_LP)
        self._veld_alpha = 1.0 - math.exp(-2.0 * math.pi * p.MPC_VELD_LP * self.dt_s)

    def reset(self) -> None:
        """Clear integrators and filters (PX4 does this while landed)."""
        self._vel_int = [0.0, 0.0, 0.0]
        self._rate_int = [0.0, 0.0, 0.0]
        self._vel_prev: tuple[float, float, float] | None = None
        self._vel_dot = [0.0, 0.0, 0.0]
        self._rate_prev: tuple[float, float, float] | None = None
        self._acc_prev = (0.0, 0.0)
        # last outputs, for telemetry and tests
        self.acc_sp_W = (0.0, 0.0, 0.0)
        self.vel_sp_W = (0.0, 0.0, 0.0)
        self.thrust_sp_W = (0.0, 0.0, 0.0)
        self.rate_sp_B = (0.0, 0.0, 0.0)

    # ------------------------------------------------------------------ position + velocity

    def position_velocity(
        self,
        sp: Setpoint,
        p_W: tuple[float, float, float],
        v_W: tuple[float, float, float],
        yaw_sp_rad: float,
        integrate: bool = True,
    ) -> tuple[float, float, float]:
        """Position P and velocity PID loops; returns the thrust vector in F_W.

        Parameters
        ----------
        sp : Setpoint
        p_W, v_W : 3-tuples
            Position (m) and velocity (m/s) estimates in F_W.
        yaw_sp_rad : float
            Unused here; attitude generation takes it (kept for symmetry with PX4).
        integrate : bool
            False freezes the velocity integrators (on the ground).

        Returns
        -------
        3-tuple
            Thrust vector in F_W, normalised (1 = full thrust); z is up.
        """
        dt = self.dt_s
        # velocity derivative, low-passed (the D term acts on the measurement)
        if self._vel_prev is None:
            self._vel_prev = v_W
        a = self._veld_alpha
        vd = self._vel_dot
        for i in range(3):
            vd[i] += a * ((v_W[i] - self._vel_prev[i]) / dt - vd[i])
        self._vel_prev = v_W

        spp, spv, spa = sp._pva  # type: ignore[attr-defined]
        vel_sp = [0.0, 0.0, 0.0]
        vel_pos = [0.0, 0.0, 0.0]
        for i in range(3):
            pp = self._kp[i] * (spp[i] - p_W[i])  # NaN if the position is uncontrolled
            ff = spv[i]
            if math.isnan(ff):
                vel_sp[i] = pp
            elif math.isnan(pp):
                vel_sp[i] = ff
            else:
                vel_sp[i] = ff + pp
            vel_pos[i] = 0.0 if math.isnan(pp) else pp
        # horizontal speed limit, the position part first (ControlMath::constrainXY)
        if not math.isnan(vel_sp[0]):
            vel_sp[0], vel_sp[1] = _constrain_xy(
                vel_pos[0],
                vel_pos[1],
                vel_sp[0] - vel_pos[0],
                vel_sp[1] - vel_pos[1],
                self.params.MPC_XY_VEL_MAX,
            )
        if not math.isnan(vel_sp[2]):
            vel_sp[2] = _clamp(vel_sp[2], -self.params.MPC_Z_VEL_MAX_DN, self.params.MPC_Z_VEL_MAX_UP)

        # velocity PID
        vel_err = [0.0, 0.0, 0.0]
        acc_sp = [0.0, 0.0, 0.0]
        vint = self._vel_int
        for i in range(3):
            e = vel_sp[i] - v_W[i]
            acc_v = self._kv_p[i] * e + vint[i] - self._kv_d[i] * vd[i]
            ff = spa[i]
            if math.isnan(ff):
                acc_sp[i] = acc_v
            elif math.isnan(acc_v):
                acc_sp[i] = ff
            else:
                acc_sp[i] = ff + acc_v
            vel_err[i] = 0.0 if math.isnan(e) else e

        if self.jerk_limit:
            jerk = self.params.MPC_JERK_MAX
            # slew-limit the horizontal acceleration setpoint (the SITL's effective onset lag)
            prev = self._acc_prev
            dax, day = acc_sp[0] - prev[0], acc_sp[1] - prev[1]
            dn = math.hypot(dax, day)
            step = jerk * dt
            if dn > step:
                acc_sp[0] = prev[0] + dax / dn * step
                acc_sp[1] = prev[1] + day / dn * step
            self._acc_prev = (acc_sp[0], acc_sp[1])
        thr = self._acceleration_to_thrust(acc_sp)
        p = self.params
        thr_min, thr_max = max(p.MPC_THR_MIN, 1e-3), p.MPC_THR_MAX

        # vertical anti-windup: no integration further into a thrust limit
        if (thr[2] <= thr_min and vel_err[2] <= 0.0) or (thr[2] >= thr_max and vel_err[2] >= 0.0):
            vel_err[2] = 0.0
        # vertical priority with a horizontal margin
        thr_xy = math.hypot(thr[0], thr[1])
        alloc_xy = min(thr_xy, p.MPC_THR_XY_MARG)
        thr[2] = min(thr[2], math.sqrt(max(thr_max * thr_max - alloc_xy * alloc_xy, 0.0)))
        max_xy_sq = thr_max * thr_max - thr[2] * thr[2]
        max_xy = math.sqrt(max_xy_sq) if max_xy_sq > 0.0 else 0.0
        if thr_xy > max_xy:
            thr[0] *= max_xy / thr_xy
            thr[1] *= max_xy / thr_xy
        # horizontal tracking anti-windup (Rundqwist): drive the integrator out of saturation
        g_over_th = G_M_S2 / p.MPC_THR_HOVER
        prod_x, prod_y = thr[0] * g_over_th, thr[1] * g_over_th
        if acc_sp[0] * acc_sp[0] + acc_sp[1] * acc_sp[1] > prod_x * prod_x + prod_y * prod_y:
            arw = 2.0 / self._kv_p[0]
            vel_err[0] -= arw * (acc_sp[0] - prod_x)
            vel_err[1] -= arw * (acc_sp[1] - prod_y)
        if integrate:
            for i in range(3):
                e = vel_err[i]
                if not math.isnan(e):
                    vint[i] += self._kv_i[i] * e * dt
            vint[2] = _clamp(vint[2], -G_M_S2, G_M_S2)

        self.vel_sp_W = (vel_sp[0], vel_sp[1], vel_sp[2])
        self.acc_sp_W = (acc_sp[0], acc_sp[1], acc_sp[2])
        self.thrust_sp_W = (thr[0], thr[1], thr[2])
        return self.thrust_sp_W

    def _acceleration_to_thrust(self, acc_sp: list[float]) -> list[float]:
        """PX4's acceleration control: tilt from (a_x, a_y, g), thrust from a_z and hover thrust."""
        bx, by, bz = acc_sp[0], acc_sp[1], G_M_S2
        n = math.sqrt(bx * bx + by * by + bz * bz)
        bx, by, bz = bx / n, by / n, bz / n
        # limit the tilt of the body z axis to MPC_TILTMAX_AIR
        tilt = math.acos(_clamp(bz, -1.0, 1.0))
        if tilt > self._tilt_max:
            h = math.hypot(bx, by)
            s = math.sin(self._tilt_max)
            bx, by, bz = bx / h * s, by / h * s, math.cos(self._tilt_max)
        th = self.params.MPC_THR_HOVER
        collective = (acc_sp[2] + G_M_S2) * (th / G_M_S2) / bz
        collective = max(collective, max(self.params.MPC_THR_MIN, 1e-3))
        return [bx * collective, by * collective, bz * collective]

    # ------------------------------------------------------------------ attitude + rates

    def attitude_rates(
        self,
        thrust_W: tuple[float, float, float],
        yaw_sp_rad: float,
        yaw_rate_ff_rad_s: float,
        R_WB: tuple[float, ...],
        omega_B: tuple[float, float, float],
        integrate: bool = True,
    ) -> ControlOutput:
        """Attitude P and rate PID loops.

        Parameters
        ----------
        thrust_W : 3-tuple
            Normalised thrust vector in F_W (z up), from :meth:`position_velocity`.
        yaw_sp_rad : float
            Heading setpoint in F_W, radians (finite).
        yaw_rate_ff_rad_s : float
            Yaw rate feed-forward, rad/s (finite).
        R_WB : 9-tuple
            Current attitude, row-major body-to-world rotation.
        omega_B : 3-tuple
            Body rates, rad/s, F_B (FLU).
        integrate : bool
            False freezes the rate integrators (on the ground).
        """
        tx, ty, tz = thrust_W
        tn = math.sqrt(tx * tx + ty * ty + tz * tz)
        if tn < 1e-6:
            zx, zy, zz = 0.0, 0.0, 1.0
        else:
            zx, zy, zz = tx / tn, ty / tn, tz / tn
        # desired attitude from body z and yaw (ControlMath::bodyzToAttitude, z-up form)
        ycx, ycy = -math.sin(yaw_sp_rad), math.cos(yaw_sp_rad)
        # x = y_C x z
        xx, xy, xz = ycy * zz, -ycx * zz, ycx * zy - ycy * zx
        if zz < 0.0:
            xx, xy, xz = -xx, -xy, -xz
        xn = math.sqrt(xx * xx + xy * xy + xz * xz)
        xx, xy, xz = xx / xn, xy / xn, xz / xn
        # y = z x x
        yx, yy, yz = zy * xz - zz * xy, zz * xx - zx * xz, zx * xy - zy * xx
        qd = _quat_from_R((xx, yx, zx, xy, yy, zy, xz, yz, zz))
        q = _quat_from_R(R_WB)

        # reduced attitude first: the shortest rotation of the thrust axis (mc_att_control)
        ez = (R_WB[2], R_WB[5], R_WB[8])  # current body z in F_W
        q_red = _qmul(_quat_between(ez[0], ez[1], ez[2], zx, zy, zz), q)
        q_mix = _qmul(_qconj(q_red), qd)
        if q_mix[0] < 0.0:
            q_mix = (-q_mix[0], -q_mix[1], -q_mix[2], -q_mix[3])
        w = self.params.MC_YAW_WEIGHT
        mw, mz = _clamp(q_mix[0], -1.0, 1.0), _clamp(q_mix[3], -1.0, 1.0)
        qd = _qmul(q_red, (math.cos(w * math.acos(mw)), 0.0, 0.0, math.sin(w * math.asin(mz))))
        qe = _qmul(_qconj(q), qd)
        if qe[0] < 0.0:
            qe = (-qe[0], -qe[1], -qe[2], -qe[3])
        rate_sp = [2.0 * qe[1] * self._att_p[0], 2.0 * qe[2] * self._att_p[1], 2.0 * qe[3] * self._att_p[2]]
        # yaw rate feed-forward about world z, expressed in the body
        rate_sp[0] += R_WB[6] * yaw_rate_ff_rad_s
        rate_sp[1] += R_WB[7] * yaw_rate_ff_rad_s
        rate_sp[2] += R_WB[8] * yaw_rate_ff_rad_s
        for i in range(3):
            m = self._rate_max[i]
            r = rate_sp[i]
            rate_sp[i] = -m if r < -m else (m if r > m else r)

        # rate PID, derivative on the measurement
        dt = self.dt_s
        if self._rate_prev is None:
            self._rate_prev = omega_B
        torque = [0.0, 0.0, 0.0]
        rint = self._rate_int
        for i in range(3):
            e = rate_sp[i] - omega_B[i]
            d = (omega_B[i] - self._rate_prev[i]) / dt
            u = self._rate_p[i] * e + rint[i] - self._rate_d[i] * d
            torque[i] = -1.0 if u < -1.0 else (1.0 if u > 1.0 else u)
            if integrate and abs(u) < 1.0:
                lim = self._rate_int_lim[i]
                r = rint[i] + self._rate_i[i] * e * dt
                rint[i] = -lim if r < -lim else (lim if r > lim else r)
        self._rate_prev = omega_B
        self.rate_sp_B = (rate_sp[0], rate_sp[1], rate_sp[2])
        # collective thrust along the current body z (PX4 takes the norm of the vector)
        return ControlOutput(min(tn, 1.0), (torque[0], torque[1], torque[2]))
