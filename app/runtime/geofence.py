"""The geofence at the streamer's edge: no setpoint outside it is ever sent.

The mission YAML's ``geofence_min_W_m`` / ``geofence_max_W_m`` give an axis-aligned
box in F_W. :meth:`Geofence.clip` is applied to every setpoint the streamer (and the
offboard start) sends, after the plan, the brake or the hold has produced it: the
position is clamped into the box, and on a face where the position was clamped the
velocity and acceleration components pointing out of the box are zeroed, so PX4's
feed-forward does not push the vehicle through the face it is held at. Planning
stays unaware of the fence (the planners never see it); the fence is the last word.

Pure: numpy in, numpy out, no clock, no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import ArrayLike, NDArray

from app.errors import SetpointError
from app.planning.trajectory import TrajectorySample

__all__ = ["Geofence"]


@dataclass(frozen=True, eq=False)
class Geofence:
    """An axis-aligned box in F_W, metres.

    Attributes
    ----------
    min_W_m, max_W_m : (3,) ndarray
        Corners, F_W, ``max > min`` on every axis.
    """

    min_W_m: NDArray[np.float64]
    max_W_m: NDArray[np.float64]

    def __post_init__(self) -> None:
        lo = np.asarray(self.min_W_m, dtype=float).reshape(3)
        hi = np.asarray(self.max_W_m, dtype=float).reshape(3)
        if not (np.isfinite(lo).all() and np.isfinite(hi).all() and (hi > lo).all()):
            raise SetpointError(f"geofence needs finite corners with max > min, got {lo} .. {hi}")
        object.__setattr__(self, "min_W_m", lo)
        object.__setattr__(self, "max_W_m", hi)

    @classmethod
    def from_mission(cls, cfg: object) -> "Geofence":
        """The fence of a validated mission (its ``geofence_min_W_m`` / ``geofence_max_W_m``)."""
        return cls(np.asarray(cfg.geofence_min_W_m, dtype=float), np.asarray(cfg.geofence_max_W_m, dtype=float))  # type: ignore[attr-defined]

    def contains(self, p_W: ArrayLike) -> bool:
        """True if the point (metres, F_W) is inside or on the box."""
        p = np.asarray(p_W, dtype=float).reshape(3)
        return bool(np.isfinite(p).all() and (p >= self.min_W_m).all() and (p <= self.max_W_m).all())

    def clip(self, s: TrajectorySample) -> tuple[TrajectorySample, bool]:
        """The sample held inside the fence, and whether it had to be changed.

        Parameters
        ----------
        s : TrajectorySample
            A setpoint in F_W (p metres, v m/s, a m/s^2).

        Returns
        -------
        sample, clipped : TrajectorySample, bool
            ``p`` clamped into the box; on each axis where ``p`` is at or beyond a face,
            the ``v`` and ``a`` components pointing outward are set to 0.

        Raises
        ------
        SetpointError
            A non-finite position (it cannot be placed in the fence).
        """
        p = np.asarray(s.p_W, dtype=float)
        if not np.isfinite(p).all():
            raise SetpointError("setpoint position is not finite")
        lo, hi = self.min_W_m, self.max_W_m
        p_c = np.clip(p, lo, hi)
        v = np.array(s.v_W, dtype=float)
        a = np.array(s.a_W, dtype=float)
        at_lo = p <= lo
        at_hi = p >= hi
        out_v = (at_lo & (v < 0)) | (at_hi & (v > 0))
        out_a = (at_lo & (a < 0)) | (at_hi & (a > 0))
        changed = bool((p_c != p).any() or out_v.any() or out_a.any())
        if not changed:
            return s, False
        v[out_v] = 0.0
        a[out_a] = 0.0
        return TrajectorySample(s.t_s, p_c, v, a, s.yaw_rad), True
