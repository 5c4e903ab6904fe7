"""Reference trajectories: the figure-eight (Lissajous) of thesis section 5.1.

The figure eight is the 1:2 Lissajous curve in the horizontal plane of F_W::

    x(t) = c_x + (size_x / 2) sin(w t)
    y(t) = c_y + (size_y / 2) sin(2 w t)        w = 2 pi / period
    z(t) = c_z

It starts at the centre, crosses it again at half a period and closes after one.
Its derivatives are analytic, so the streamer gets exact velocity and acceleration
feed-forward, and a lag compensator can use jerk and snap.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from app.config import FigureEightMission
from app.errors import ConfigError
from app.planning.trajectory import Trajectory

__all__ = ["ReferenceSample", "FigureEight"]


@dataclass(frozen=True, eq=False)
class ReferenceSample:
    """A reference and its time derivatives at N times, in F_W.

    Attributes
    ----------
    t_s : (N,) ndarray
        Times, seconds since the start of the reference.
    p_W, v_W, a_W, j_W, s_W : (N, 3) ndarray
        Position (m), velocity (m/s), acceleration (m/s^2), jerk (m/s^3), snap (m/s^4).
    """

    t_s: NDArray[np.float64]
    p_W: NDArray[np.float64]
    v_W: NDArray[np.float64]
    a_W: NDArray[np.float64]
    j_W: NDArray[np.float64]
    s_W: NDArray[np.float64]


@dataclass(frozen=True)
class FigureEight:
    """The Lissajous figure eight of section 5.1.

    Attributes
    ----------
    center_W_m : (3,) tuple
        Centre (crossing point) of the eight, metres; its z is the altitude.
    size_x_m, size_y_m : float
        Full extents along x and y, metres (> 0).
    period_s : float
        Time of one lap, seconds (> 0).
    laps : int
        Number of laps (>= 1).
    yaw_rad : float
        Constant heading, radians (the camera keeps facing +x).
    """

    center_W_m: tuple[float, float, float]
    size_x_m: float
    size_y_m: float
    period_s: float
    laps: int = 1
    yaw_rad: float = 0.0

    def __post_init__(self) -> None:
        for name in ("size_x_m", "size_y_m", "period_s"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value > 0):
                raise ConfigError(f"{name}: must be a finite value > 0, got {value!r}")
        if len(self.center_W_m) != 3 or not np.all(np.isfinite(self.center_W_m)):
            raise ConfigError(f"center_W_m: must be 3 finite values, got {self.center_W_m!r}")
        if int(self.laps) != self.laps or self.laps < 1:
            raise ConfigError(f"laps: must be an integer >= 1, got {self.laps!r}")

    @classmethod
    def from_mission(cls, mission: FigureEightMission) -> "FigureEight":
        return cls(
            tuple(float(c) for c in mission.center_W_m),  # type: ignore[arg-type]
            mission.size_x_m,
            mission.size_y_m,
            mission.period_s,
            mission.laps,
        )

    @property
    def duration_s(self) -> float:
        """Total time of all laps, seconds."""
        return self.period_s * self.laps

    @property
    def omega_rad_s(self) -> float:
        return 2.0 * np.pi / self.period_s

    @property
    def peak_speed_m_s(self) -> float:
        """Largest speed along the curve (reached at the centre crossing), m/s."""
        # at t = 0 the speed is w * hypot(a, 2 b) and that is its maximum since
        # |v|^2 = (a w cos wt)^2 + (2 b w cos 2wt)^2 peaks where both cosines are 1
        a = self.size_x_m / 2.0
        b = self.size_y_m / 2.0
        return float(self.omega_rad_s * np.hypot(a, 2.0 * b))

    @property
    def peak_acceleration_m_s2(self) -> float:
        """Largest acceleration magnitude along the curve, m/s^2 (sampled finely)."""
        t = np.linspace(0.0, self.period_s, 4001)
        return float(np.max(np.linalg.norm(self.evaluate(t).a_W, axis=1)))

    def evaluate(self, t_s: ArrayLike) -> ReferenceSample:
        """The reference and its derivatives at times ``t_s`` (seconds, any shape -> (N,)).

        Times are not clamped: past ``duration_s`` the curve keeps going round.
        """
        t = np.atleast_1d(np.asarray(t_s, dtype=float)).ravel()
        if not np.all(np.isfinite(t)):
            raise ValueError("t_s must be finite")
        w = self.omega_rad_s
        a = self.size_x_m / 2.0
        b = self.size_y_m / 2.0
        n = t.shape[0]
        out = [np.zeros((n, 3)) for _ in range(5)]
        sx, cx = np.sin(w * t), np.cos(w * t)
        sy, cy = np.sin(2 * w * t), np.cos(2 * w * t)
        # k-th derivative of A sin(f t): A f^k sin(f t + k pi / 2), written out
        wy = 2.0 * w
        x_terms = (a * sx, a * w * cx, -a * w**2 * sx, -a * w**3 * cx, a * w**4 * sx)
        y_terms = (b * sy, b * wy * cy, -b * wy**2 * sy, -b * wy**3 * cy, b * wy**4 * sy)
        for k in range(5):
            out[k][:, 0] = x_terms[k]
            out[k][:, 1] = y_terms[k]
        out[0] += np.asarray(self.center_W_m, dtype=float)
        return ReferenceSample(t, *out)

    def trajectory(self, t0_s: float, t_s_s: float, n: int, offset_s: float = 0.0) -> Trajectory:
        """``n`` samples every ``t_s_s`` from reference time ``t0_s``.

        Parameters
        ----------
        t0_s : float
            Reference time of the first sample, seconds.
        t_s_s : float
            Sample period, seconds (> 0).
        n : int
            Number of samples (>= 1).
        offset_s : float
            Added to the sample times of the returned trajectory, so that they are on
            the caller's clock (e.g. the stamp at which the lap starts).
        """
        if not (t_s_s > 0 and n >= 1):
            raise ValueError("t_s_s must be > 0 and n >= 1")
        t = t0_s + t_s_s * np.arange(n)
        ref = self.evaluate(t)
        return Trajectory(t + offset_s, ref.p_W, ref.v_W, ref.a_W, np.full(n, self.yaw_rad))
