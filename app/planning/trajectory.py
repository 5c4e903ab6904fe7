"""Sampled trajectories: what the planner produces and the streamer sends."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
from numpy.typing import NDArray

__all__ = ["Trajectory", "TrajectorySample", "same_point"]


def same_point(a: NDArray[np.float64], b: NDArray[np.float64], atol_m: float) -> bool:
    """``np.allclose(a, b, atol=atol_m)`` of two 3-vectors, without numpy's cost per call.

    Called every planning step to tell whether the queue still ends where a patch
    did; ``np.allclose`` costs tens of microseconds there. The same test (and numpy's
    default relative tolerance, 1e-5 of ``b``) for finite coordinates; a NaN or an
    infinite coordinate is never close here.
    """
    pa, pb = np.asarray(a, dtype=float).tolist(), np.asarray(b, dtype=float).tolist()
    return all(abs(x - y) <= atol_m + 1e-5 * abs(y) for x, y in zip(pa, pb, strict=True))


@dataclass(frozen=True, eq=False)
class TrajectorySample:
    """One sample of a trajectory in F_W: what the streamer sends at one tick.

    Attributes
    ----------
    t_s : float
        Time on the planner's clock, seconds.
    p_W, v_W, a_W : (3,) ndarray
        Position (m), velocity (m/s) and acceleration (m/s^2).
    yaw_rad : float
        Heading in F_W, radians.
    """

    t_s: float
    p_W: NDArray[np.float64]
    v_W: NDArray[np.float64]
    a_W: NDArray[np.float64] = field(default_factory=lambda: np.zeros(3))
    yaw_rad: float = 0.0


@dataclass(frozen=True, eq=False)
class Trajectory:
    """N samples at a fixed period, in F_W.

    Attributes
    ----------
    t_s : (N,) ndarray
        Sample times, seconds, on the planner's clock (strictly increasing).
    p_W : (N, 3) ndarray
        Positions, metres.
    v_W : (N, 3) ndarray
        Velocities, m/s.
    a_W : (N, 3) ndarray
        Accelerations, m/s^2 (feed-forward).
    yaw_rad : (N,) ndarray
        Heading in F_W, radians.
    """

    t_s: NDArray[np.float64]
    p_W: NDArray[np.float64]
    v_W: NDArray[np.float64]
    a_W: NDArray[np.float64]
    yaw_rad: NDArray[np.float64]

    def __post_init__(self) -> None:
        n = len(self.t_s)
        for name in ("p_W", "v_W", "a_W"):
            if getattr(self, name).shape != (n, 3):
                raise ValueError(f"{name} must be ({n}, 3)")
        if self.yaw_rad.shape != (n,):
            raise ValueError(f"yaw_rad must be ({n},)")

    def __len__(self) -> int:
        return len(self.t_s)

    def sample(self, i: int) -> TrajectorySample:
        """Sample ``i`` (negative indices count from the end)."""
        return TrajectorySample(
            float(self.t_s[i]),
            self.p_W[i].copy(),
            self.v_W[i].copy(),
            self.a_W[i].copy(),
            float(self.yaw_rad[i]),
        )

    def end(self) -> TrajectorySample:
        """The last sample: where the next patch starts."""
        return self.sample(-1)

    def slice(self, start: int, stop: int | None = None) -> "Trajectory":
        s = np.s_[start:stop]
        return Trajectory(self.t_s[s], self.p_W[s], self.v_W[s], self.a_W[s], self.yaw_rad[s])

    @staticmethod
    def concat(parts: "list[Trajectory]") -> "Trajectory":
        return Trajectory(
            np.concatenate([p.t_s for p in parts]),
            np.concatenate([p.p_W for p in parts]),
            np.concatenate([p.v_W for p in parts]),
            np.concatenate([p.a_W for p in parts]),
            np.concatenate([p.yaw_rad for p in parts]),
        )

    @staticmethod
    def hold(t_s: float, p_W: NDArray[np.float64], yaw_rad: float) -> "Trajectory":
        """A single zero-velocity sample: hold at ``p_W``."""
        return Trajectory(
            np.array([t_s]),
            np.asarray(p_W, dtype=float).reshape(1, 3),
            np.zeros((1, 3)),
            np.zeros((1, 3)),
            np.array([yaw_rad]),
        )
