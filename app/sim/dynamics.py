"""Quadrotor dynamics (thesis section 2.1) under a PX4-like cascaded controller.

All in F_W (x forward/north, y left, z up) and F_B (FLU); the fake PX4 converts to
NED at its MAVLink edge.

The model is the 12-state nonlinear model of the thesis, state
``x = (p_W, v_W, (phi, theta, psi), omega_B)``:

* eq. 2.4   ``m dv/dt = R_WB (0, 0, T) - m g e_z - k_v (v - w)``: thrust, gravity
  and a first-order drag against the air (PX4 SIH's SIH_KDV; ``w`` the wind);
* eq. 2.5   rotor forces F_1..F_4 (a "+" layout: 1 front, 2 left, 3 back, 4 right)
  to collective thrust and body torques. The rows are derived here from
  ``r_i x F_i`` with body y to the left: ``tau_x = L (F_2 - F_4)``,
  ``tau_y = L (F_3 - F_1)``, ``tau_z = k_M (F_1 - F_2 + F_3 - F_4)``; the
  printed torque rows are not copied (they carry sign/index typos);
* eq. 2.6   ``I domega/dt = tau - omega x I omega`` (diagonal inertia);
* eq. 2.7   ZXY Euler rates from body rates (the inverse of
  ``omega_B = [[c th, 0, -c ph s th], [0, 1, s ph], [s th, 0, c ph c th]] (dphi, dtheta, dpsi)``);
* eq. 2.8   the state-space form of the above, integrated here with a semi-implicit
  Euler step of ``dt_s`` (4 ms, SIH's 250 Hz).

Rotor thrusts follow their commands with a first-order lag (SIH_T_TAU, 0.05 s) and
are limited to [0, max_thrust_n / 4]; the body rates see SIH's angular damping
(SIH_KDW / SIH_IXX = 1 /s). The ground z = 0 is a contact without bounce:
the vehicle rests level on it until its thrust lifts it.

PX4 response calibration
------------------------
The controller (:mod:`app.sim.controller`) is PX4 v1.16's cascade with PX4's default
gains. Three elements of the PX4 SITL (SIH) loop around it were identified from the
figures measured on a real PX4 v1.16 SITL on its offboard link:

1. SIH's first-order drag, ``SIH_KDV / SIH_MASS = 1 /s`` (:data:`SIH_KDV_PER_KG`):
   against it the velocity P gain alone settles at 1.8 / (1.8 + 1) = 64 % of the
   setpoint and the integrator (MPC_XY_VEL_I_ACC 0.4) closes the rest with a slow
   closed-loop pole at about -0.15 /s. That is the slow "90 % in 6 s" velocity step
   and the slow convergence of the line after its overshoot.
2. A slew limit on the horizontal acceleration setpoint at MPC_JERK_MAX (8 m/s^3):
   the acceleration onset of the SITL is slower than an ideal cascade's (a step of
   1.5 m/s asks 2.7 m/s^2 at once). It raises the line's lag after 2 s and the
   figure eight's start transient (its maximum error) and makes the integrator wind
   up more, hence the overshoot to ~1.8 m/s on the line.
3. A setpoint-to-response latency of 0.07 s (:data:`SITL_LATENCY_S`: MAVLink in and
   out and the estimator): a constant 1.5 m/s x 0.07 s = 0.1 m of the line's lag after
   8 s, and part of the figure eight's best time shift.

Without 2 and 3 (``SimVehicle(sitl_latency_s=0, sitl_jerk_limit=False)``, the ideal
cascade) the line is 0.12 m behind after 8 s, 0.72 m after 2 s, peak 1.69 m/s, the
figure eight max error 0.77 m: outside 30 % on two figures. The position-only figure
eight's RMSE is the P loop's lag v / MPC_XY_P (about 1.1 m/s RMS / 0.95) in any case.

Measured by :func:`app.sim.lockstep.px4_response_figures` (LoboDrone v2.0 defaults,
PX4 default gains; ``tests/unit/test_px4_response.py`` asserts each within 30 %):

=================================================  ================  ========  =====
figure                                              PX4 v1.16 SIH     this sim  dev
=================================================  ================  ========  =====
1 m/s velocity step: speed after 6 s                ~0.90 m/s         0.872     -3 %
line 1.5 m/s (p+v): behind after 2 s                0.92-1.00 m       0.922      0 %
line 1.5 m/s (p+v): behind after 8 s                0.18-0.23 m       0.209      0 %
line 1.5 m/s (p+v): peak speed                      1.86-1.89 m/s     1.779     -4 %
figure eight 6x3 m, 17.8 s, p+v+a: RMSE             0.55-0.57 m       0.615     +8 %
figure eight p+v+a: max error                       1.13 m            1.004    -11 %
figure eight position only: RMSE                    1.45-1.57 m       1.448      0 %
figure eight p+v+a: best time shift                 0.5-0.6 s         0.60       0 %
=================================================  ================  ========  =====

(dev: to the nearest end of the measured range.) Not modelled: the "0.69-0.75 m when
flown after other manoeuvres" figure-eight RMSE (integrator history of a whole
session), PX4's hover-thrust estimator (MPC_THR_HOVER is taken as exact), sensor
noise and the EKF.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from app.config import VehicleConfig
from app.errors import ConfigError, VehicleError
from app.sim.controller import G_M_S2, Px4Controller, Px4Params, Setpoint

__all__ = [
    "Setpoint",
    "Px4Params",
    "QuadState",
    "SimVehicle",
    "SimDivergedError",
    "SIH_KDV_PER_KG",
    "SIH_T_TAU_S",
    "SITL_LATENCY_S",
]

# PX4 SIH's first-order drag SIH_KDV = 1.0 N/(m/s) on its 1.0 kg vehicle (SIH_MASS):
# 1 /s of deceleration per m/s. It is what makes PX4's velocity loop slow in SITL.
SIH_KDV_PER_KG = 1.0
# SIH_T_TAU: rotor thrust time constant, seconds
SIH_T_TAU_S = 0.05
# angular damping SIH_KDW / SIH_IXX = 0.025 / 0.025: 1 /s
SIH_KDW_PER_INERTIA = 1.0
# setpoint-to-response latency of the PX4 SITL offboard link (MAVLink in and out,
# estimator), identified from the tracking figures (see the table above)
SITL_LATENCY_S = 0.07


class SimDivergedError(VehicleError):
    """The simulated vehicle left the model's domain (tumbled past 85 deg of roll)."""


@dataclass(frozen=True, eq=False)
class QuadState:
    """The true state of the simulated vehicle.

    Attributes
    ----------
    p_W : (3,) ndarray
        Position, metres, F_W.
    v_W : (3,) ndarray
        Velocity, m/s, F_W.
    R_WB : (3, 3) ndarray
        Attitude, body (FLU) to world.
    omega_B : (3,) ndarray
        Body rates, rad/s, F_B.
    thrust_n : float
        Collective rotor thrust, newtons.
    t_s : float
        Simulated time, seconds.
    euler_rad : tuple of 3 floats
        (phi, theta, psi), ZXY Euler angles of eq. 2.1.
    """

    p_W: NDArray[np.float64]
    v_W: NDArray[np.float64]
    R_WB: NDArray[np.float64]
    omega_B: NDArray[np.float64]
    thrust_n: float
    t_s: float
    euler_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def yaw_rad(self) -> float:
        return self.euler_rad[2]


def _R_zxy(phi: float, theta: float, psi: float) -> tuple[float, ...]:
    """Row-major R_WB = R_z(psi) R_x(phi) R_y(theta), eq. 2.1, in scalar math."""
    cph, sph = math.cos(phi), math.sin(phi)
    cth, sth = math.cos(theta), math.sin(theta)
    cps, sps = math.cos(psi), math.sin(psi)
    return (
        cps * cth - sph * sps * sth,
        -cph * sps,
        cps * sth + cth * sph * sps,
        cth * sps + cps * sph * sth,
        cph * cps,
        sps * sth - cps * cth * sph,
        -cph * sth,
        sph,
        cph * cth,
    )


class SimVehicle:
    """A quadrotor (eqs. 2.4-2.8) flown by a PX4-like cascade, stepped at ``dt_s``.

    Parameters
    ----------
    vehicle : VehicleConfig
        Mass, arm length, inertia, thrust, drag; the LoboDrone v2.0 by default.
    params : Px4Params
        PX4 parameters of the controller.
    p0_W : (3,) array_like
        Initial position, metres, F_W; z is clamped to the ground (>= 0).
    yaw0_rad : float
        Initial heading in F_W.
    dt_s : float
        Physics and control step, seconds (0.004 s: PX4 SIH's 250 Hz).
    wind_W : (3,) array_like
        Steady wind, m/s, F_W (the drag acts on the airspeed).
    sitl_latency_s : float, optional
        Setpoint-to-response latency, seconds; :data:`SITL_LATENCY_S` if None, 0 for
        none. A setpoint passed to :meth:`step` acts this much later.
    sitl_jerk_limit : bool
        Slew-limit the horizontal acceleration setpoint at MPC_JERK_MAX (see the
        calibration above). False with ``sitl_latency_s=0`` is PX4's bare cascade.
    """

    def __init__(
        self,
        vehicle: VehicleConfig | None = None,
        params: Px4Params | None = None,
        p0_W: ArrayLike = (0.0, 0.0, 0.0),
        yaw0_rad: float = 0.0,
        dt_s: float = 0.004,
        wind_W: ArrayLike = (0.0, 0.0, 0.0),
        sitl_latency_s: float | None = None,
        sitl_jerk_limit: bool = True,
    ) -> None:
        vehicle = vehicle if vehicle is not None else VehicleConfig()
        params = params if params is not None else Px4Params()
        if not (0 < dt_s <= 0.02):
            raise ConfigError(f"dt_s must be in (0, 0.02] s, got {dt_s}")
        p0 = np.asarray(p0_W, dtype=float).reshape(-1)
        if p0.shape != (3,) or not np.isfinite(p0).all():
            raise ConfigError(f"p0_W must be a finite 3-vector, got {p0_W!r}")
        self.vehicle = vehicle
        self.dt_s = float(dt_s)
        self._m = vehicle.mass_kg
        self._L = vehicle.arm_length_m
        self._Ix, self._Iy, self._Iz = vehicle.inertia_kg_m2
        self._kM = vehicle.drag_torque_coeff_m
        self._F_max = vehicle.max_thrust_n / 4.0
        self._kv = SIH_KDV_PER_KG * self._m
        self._kw = SIH_KDW_PER_INERTIA
        self._motor_alpha = 1.0 - math.exp(-self.dt_s / SIH_T_TAU_S)
        # normalised torque 1 = one rotor pair at full differential (roll, pitch) ...
        self._tau_max = (self._L * self._F_max, self._L * self._F_max, 2.0 * self._kM * self._F_max)
        if self._m * G_M_S2 >= vehicle.max_thrust_n:
            raise ConfigError("max_thrust_n must exceed the weight mass_kg * g", field="vehicle.max_thrust_n")
        self.controller = Px4Controller(params, self.dt_s, jerk_limit=sitl_jerk_limit)
        latency = SITL_LATENCY_S if sitl_latency_s is None else float(sitl_latency_s)
        if not 0.0 <= latency <= 1.0:
            raise ConfigError(f"sitl_latency_s must be in [0, 1] s, got {latency}")
        self.sitl_latency_s = latency
        # the setpoints of the last `latency` seconds, oldest applied (a ring buffer)
        self._sp_delay: list[Setpoint | None] = [None] * (int(round(latency / self.dt_s)) + 1)
        self._sp_delay_i = 0
        self.params = params
        self.set_wind(wind_W)

        self.t_s = 0.0
        self._p = [float(p0[0]), float(p0[1]), max(float(p0[2]), 0.0)]
        self._v = [0.0, 0.0, 0.0]
        self._eul = [0.0, 0.0, float(yaw0_rad)]  # phi, theta, psi
        self._w = [0.0, 0.0, 0.0]
        self._F = [0.0, 0.0, 0.0, 0.0]
        self._contact = self._p[2] <= 0.0
        self._contact_time_s = 1.0 if self._contact else 0.0
        self._low_thrust_time_s = 1.0
        self._hold_sp: Setpoint | None = None
        self._yaw_keep: float | None = None
        self._armed = False

    # ------------------------------------------------------------------ configuration

    def set_params(self, params: Px4Params) -> None:
        """Change PX4 parameters in flight (the controller keeps its integrators)."""
        self.params = params
        self.controller.set_params(params)

    def set_wind(self, wind_W: ArrayLike) -> None:
        """Set the steady wind, m/s in F_W."""
        w = np.asarray(wind_W, dtype=float).reshape(-1)
        if w.shape != (3,) or not np.isfinite(w).all():
            raise ConfigError(f"wind_W must be a finite 3-vector, got {wind_W!r}")
        self._wind = (float(w[0]), float(w[1]), float(w[2]))

    # ------------------------------------------------------------------ observation

    @property
    def state(self) -> QuadState:
        """A snapshot of the true state."""
        R = _R_zxy(*self._eul)
        return QuadState(
            p_W=np.array(self._p),
            v_W=np.array(self._v),
            R_WB=np.array(R).reshape(3, 3),
            omega_B=np.array(self._w),
            thrust_n=sum(self._F),
            t_s=self.t_s,
            euler_rad=(self._eul[0], self._eul[1], self._eul[2]),
        )

    @property
    def on_ground(self) -> bool:
        """In contact with the ground z = 0."""
        return self._contact

    @property
    def landed(self) -> bool:
        """PX4-like land detector: on the ground, low thrust, still, for 0.3 s."""
        return self._contact and self._contact_time_s >= 0.3 and self._low_thrust_time_s >= 0.3

    @property
    def armed(self) -> bool:
        return self._armed

    # ------------------------------------------------------------------ stepping

    def advance(self, duration_s: float, sp: Setpoint | None, armed: bool) -> None:
        """Step ``round(duration_s / dt_s)`` times with the same setpoint."""
        n = int(round(duration_s / self.dt_s))
        for _ in range(n):
            self.step(sp, armed)

    def step(self, sp: Setpoint | None, armed: bool) -> None:
        """Advance one ``dt_s``.

        Parameters
        ----------
        sp : Setpoint or None
            The setpoint to track. None while armed: idle thrust on the ground, hold
            the current position in the air.
        armed : bool
            False: motors off, the vehicle falls or rests on the ground.
        """
        dt = self.dt_s
        if len(self._sp_delay) > 1:
            buf, i = self._sp_delay, self._sp_delay_i
            buf[i] = sp
            i = (i + 1) % len(buf)
            self._sp_delay_i = i
            sp = buf[i]
        p, v, eul, w = self._p, self._v, self._eul, self._w
        # eq. 2.1, inlined: the same sines and cosines serve eq. 2.7 below
        cph, sph = math.cos(eul[0]), math.sin(eul[0])
        cth, sth = math.cos(eul[1]), math.sin(eul[1])
        cps, sps = math.cos(eul[2]), math.sin(eul[2])
        R = (
            cps * cth - sph * sps * sth,
            -cph * sps,
            cps * sth + cth * sph * sps,
            cth * sps + cps * sph * sth,
            cph * cps,
            sps * sth - cps * cth * sph,
            -cph * sth,
            sph,
            cph * cth,
        )
        ctrl = self.controller

        if armed and not self._armed:
            ctrl.reset()
        self._armed = armed

        if not armed:
            F_cmd = (0.0, 0.0, 0.0, 0.0)
            ctrl.reset()
            self._hold_sp = None
            self._yaw_keep = None
            thrust_norm = 0.0
        else:
            if sp is None:
                if self._contact:
                    sp = None
                else:
                    if self._hold_sp is None:
                        self._hold_sp = Setpoint.position(p, yaw_rad=eul[2])
                    sp = self._hold_sp
            else:
                self._hold_sp = None
            if sp is None:
                # armed on the ground without a setpoint: spin at idle
                ctrl.reset()
                thrust_norm = self.params.MPC_THR_MIN
                torque = (0.0, 0.0, 0.0)
            else:
                yaw_sp = sp.yaw_rad
                if math.isnan(yaw_sp):
                    if self._yaw_keep is None:
                        self._yaw_keep = eul[2]
                    yaw_sp = self._yaw_keep
                else:
                    self._yaw_keep = None
                yaw_rate_ff = 0.0 if math.isnan(sp.yaw_rate_rad_s) else sp.yaw_rate_rad_s
                if not math.isnan(sp.yaw_rate_rad_s) and math.isnan(sp.yaw_rad):
                    # a yaw-rate-only setpoint turns the kept heading along
                    self._yaw_keep = eul[2] + yaw_rate_ff * dt
                    yaw_sp = self._yaw_keep
                integrate = not (self._contact and self._contact_time_s > 0.0)
                thr_W = ctrl.position_velocity(sp, (p[0], p[1], p[2]), (v[0], v[1], v[2]), yaw_sp, integrate)
                out = ctrl.attitude_rates(thr_W, yaw_sp, yaw_rate_ff, R, (w[0], w[1], w[2]), integrate)
                thrust_norm, torque = out.thrust, out.torque
            F_cmd = self._mix(thrust_norm * self.vehicle.max_thrust_n, torque)

        # rotor lag (SIH_T_TAU)
        F = self._F
        a = self._motor_alpha
        for i in range(4):
            F[i] += a * (F_cmd[i] - F[i])
        T = F[0] + F[1] + F[2] + F[3]
        L, kM = self._L, self._kM
        tau_x = L * (F[1] - F[3])  # eq. 2.5
        tau_y = L * (F[2] - F[0])
        tau_z = kM * (F[0] - F[1] + F[2] - F[3])

        # eq. 2.4: translational dynamics
        m = self._m
        kv = self._kv
        wx, wy, wz = self._wind
        ax = (R[2] * T - kv * (v[0] - wx)) / m
        ay = (R[5] * T - kv * (v[1] - wy)) / m
        az = (R[8] * T - kv * (v[2] - wz)) / m - G_M_S2

        # eq. 2.6: rotational dynamics, diagonal inertia, with SIH's angular damping
        Ix, Iy, Iz = self._Ix, self._Iy, self._Iz
        kw = self._kw
        dwx = (tau_x - (Iz - Iy) * w[1] * w[2]) / Ix - kw * w[0]
        dwy = (tau_y - (Ix - Iz) * w[2] * w[0]) / Iy - kw * w[1]
        dwz = (tau_z - (Iy - Ix) * w[0] * w[1]) / Iz - kw * w[2]

        # semi-implicit Euler (eq. 2.8)
        px0, py0 = p[0], p[1]
        v[0] += ax * dt
        v[1] += ay * dt
        v[2] += az * dt
        p[0] += v[0] * dt
        p[1] += v[1] * dt
        p[2] += v[2] * dt
        w[0] += dwx * dt
        w[1] += dwy * dt
        w[2] += dwz * dt

        # eq. 2.7: ZXY Euler rates from body rates
        if cph < 0.0872:  # |phi| > 85 deg: the ZXY parametrisation is singular at 90
            raise SimDivergedError(f"vehicle tumbled at t = {self.t_s:.3f} s (roll {math.degrees(eul[0]):.0f} deg)")
        dphi = cth * w[0] + sth * w[2]
        dpsi = (-sth * w[0] + cth * w[2]) / cph
        dtheta = w[1] - sph * dpsi
        eul[0] += dphi * dt
        eul[1] += dtheta * dt
        eul[2] += dpsi * dt
        if eul[2] > math.pi:
            eul[2] -= 2.0 * math.pi
        elif eul[2] < -math.pi:
            eul[2] += 2.0 * math.pi

        # ground contact: no bounce, rest level while the thrust cannot lift
        if p[2] <= 0.0:
            lift = R[8] * T - m * G_M_S2
            if v[2] <= 0.0 or lift <= 0.0:
                # resting: friction holds it where it touched down
                p[0], p[1], p[2] = px0, py0, 0.0
                v[0] = v[1] = v[2] = 0.0
                eul[0] = eul[1] = 0.0
                w[0] = w[1] = w[2] = 0.0
            if not self._contact:
                self._contact_time_s = 0.0
            self._contact = True
            self._contact_time_s += dt
        else:
            self._contact = False
            self._contact_time_s = 0.0
        if T < 0.8 * m * G_M_S2:
            self._low_thrust_time_s += dt
        else:
            self._low_thrust_time_s = 0.0
        self.t_s += dt

    def _mix(self, T_n: float, torque: tuple[float, float, float]) -> tuple[float, float, float, float]:
        """Rotor forces for a collective thrust (N) and normalised torques (inverse of eq. 2.5).

        Torque is kept before thrust, like PX4's allocation without air mode: the
        collective is shifted (within the rotor range) to fit the differential.
        """
        tx = torque[0] * self._tau_max[0]
        ty = torque[1] * self._tau_max[1]
        tz = torque[2] * self._tau_max[2]
        L2, k4 = 2.0 * self._L, 4.0 * self._kM
        d0, d1, d2, d3 = -ty / L2 + tz / k4, tx / L2 - tz / k4, ty / L2 + tz / k4, -tx / L2 - tz / k4
        Fm = self._F_max
        hi = max(d0, d1, d2, d3)
        lo = min(d0, d1, d2, d3)
        if hi - lo > Fm:
            s = Fm / (hi - lo)
            d0, d1, d2, d3, hi, lo = d0 * s, d1 * s, d2 * s, d3 * s, hi * s, lo * s
        base = T_n / 4.0
        base = -lo if base < -lo else (Fm - hi if base > Fm - hi else base)
        # the shift keeps every rotor in [0, F_max] up to rounding
        return (
            min(max(base + d0, 0.0), Fm),
            min(max(base + d1, 0.0), Fm),
            min(max(base + d2, 0.0), Fm),
            min(max(base + d3, 0.0), Fm),
        )
