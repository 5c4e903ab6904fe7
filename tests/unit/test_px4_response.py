"""The simulated PX4 matches the tracking figures measured on a real PX4 v1.16 SITL.

All manoeuvres run in lockstep on simulated time (about a second of CPU in all).
"""

from __future__ import annotations

import pytest

from app.sim.dynamics import Setpoint, SimVehicle
from app.sim.lockstep import PX4_SITL_FIGURES, px4_response_figures

TOLERANCE = 0.30


@pytest.fixture(scope="module")
def figures() -> dict[str, float]:
    return px4_response_figures()


@pytest.mark.parametrize("name", sorted(PX4_SITL_FIGURES))
def test_figure_is_within_30_percent_of_px4_sitl(figures: dict[str, float], name: str) -> None:
    lo, hi = PX4_SITL_FIGURES[name]
    value = figures[name]
    # within 30 % of the nearest end of the measured range
    nearest = min(max(value, lo), hi)
    assert abs(value - nearest) <= TOLERANCE * nearest, f"{name}: {value:.3f} vs PX4 {lo}-{hi}"


def test_every_px4_figure_is_measured(figures: dict[str, float]) -> None:
    assert set(figures) == set(PX4_SITL_FIGURES)


def test_position_only_eight_lags_by_about_speed_over_position_gain(figures: dict[str, float]) -> None:
    # a pure P position loop trails a moving reference by v / MPC_XY_P: ~1.1 m RMS at ~1.1 m/s RMS
    assert figures["figure_eight_p_rmse_m"] > 2.0 * figures["figure_eight_pva_rmse_m"]


def test_without_sih_drag_the_velocity_step_is_fast() -> None:
    # the slow 90 %-in-6 s response comes from SIH's first-order drag against the integrator
    sim = SimVehicle()
    sim._kv = 0.0
    fast = _speed_after(sim, 2.0)
    slow = _speed_after(SimVehicle(), 2.0)
    assert fast > 0.95 and slow < 0.85


def _speed_after(sim: SimVehicle, t_s: float) -> float:
    sim.advance(6.0, Setpoint.position([0, 0, 2.5], 0.0), True)
    sp = Setpoint(p_W=[float("nan"), float("nan"), 2.5], v_W=[1.0, 0.0, float("nan")], yaw_rad=0.0)
    sim.advance(t_s, sp, True)
    return float(sim.state.v_W[0])


def test_latency_and_jerk_limit_off_give_the_ideal_cascade_which_misses_the_line_lag() -> None:
    ideal = px4_response_figures(sitl_latency_s=0.0, sitl_jerk_limit=False)
    lo, _ = PX4_SITL_FIGURES["line_lag_at_8s_m"]
    assert ideal["line_lag_at_8s_m"] < 0.7 * lo
