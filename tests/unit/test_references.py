"""Figure-eight reference: geometry and analytic derivatives."""

from __future__ import annotations

import numpy as np
import pytest

from app.config import FigureEightMission
from app.errors import ConfigError
from app.planning.references import FigureEight


def _eight() -> FigureEight:
    return FigureEight((1.0, -2.0, 2.5), size_x_m=6.0, size_y_m=3.0, period_s=17.8, laps=2)


def test_the_eight_starts_and_crosses_at_its_centre_and_closes_after_one_period() -> None:
    ref = _eight()
    p = ref.evaluate([0.0, ref.period_s / 2, ref.period_s]).p_W
    np.testing.assert_allclose(p, np.tile([1.0, -2.0, 2.5], (3, 1)), atol=1e-12)


def test_the_eight_spans_its_configured_extents_at_constant_altitude() -> None:
    ref = _eight()
    p = ref.evaluate(np.linspace(0, ref.period_s, 20001)).p_W
    assert p[:, 0].max() - p[:, 0].min() == pytest.approx(6.0, abs=1e-6)
    assert p[:, 1].max() - p[:, 1].min() == pytest.approx(3.0, abs=1e-6)
    np.testing.assert_array_equal(p[:, 2], 2.5)


@pytest.mark.parametrize("order", [1, 2, 3, 4])
def test_derivatives_match_central_differences_of_the_previous_order(order: int) -> None:
    ref = _eight()
    t = np.linspace(0.3, 30.0, 50)
    h = 1e-4
    names = ["p_W", "v_W", "a_W", "j_W", "s_W"]
    lo = getattr(ref.evaluate(t - h), names[order - 1])
    hi = getattr(ref.evaluate(t + h), names[order - 1])
    np.testing.assert_allclose(getattr(ref.evaluate(t), names[order]), (hi - lo) / (2 * h), atol=1e-5)


def test_peak_speed_is_at_the_centre_crossing() -> None:
    ref = _eight()
    w = 2 * np.pi / 17.8
    assert ref.peak_speed_m_s == pytest.approx(w * np.hypot(3.0, 3.0))
    v = np.linalg.norm(ref.evaluate(np.linspace(0, 17.8, 10001)).v_W, axis=1)
    assert v.max() == pytest.approx(ref.peak_speed_m_s, rel=1e-6)


def test_trajectory_samples_at_t_s_with_feed_forward_on_the_callers_clock() -> None:
    ref = _eight()
    traj = ref.trajectory(1.0, 0.02, 50, offset_s=100.0)
    assert len(traj) == 50
    np.testing.assert_allclose(traj.t_s, 101.0 + 0.02 * np.arange(50))
    e = ref.evaluate(1.0 + 0.02 * np.arange(50))
    np.testing.assert_allclose(traj.v_W, e.v_W)
    np.testing.assert_allclose(traj.a_W, e.a_W)
    np.testing.assert_array_equal(traj.yaw_rad, 0.0)
    assert ref.duration_s == pytest.approx(2 * 17.8)


def test_from_mission_takes_size_period_laps_and_altitude_from_the_yaml_model() -> None:
    m = FigureEightMission(mission="figure_eight", center_W_m=(0, 0, 3.0), size_x_m=4, size_y_m=2, period_s=10, laps=3)
    ref = FigureEight.from_mission(m)
    assert (ref.size_x_m, ref.size_y_m, ref.period_s, ref.laps, ref.center_W_m[2]) == (4, 2, 10, 3, 3.0)


@pytest.mark.parametrize("kw", [{"size_x_m": 0.0}, {"period_s": -1.0}, {"size_y_m": float("nan")}, {"laps": 0}])
def test_invalid_geometry_is_a_config_error(kw: dict) -> None:
    args = dict(center_W_m=(0.0, 0.0, 2.0), size_x_m=6.0, size_y_m=3.0, period_s=17.8, laps=1)
    args.update(kw)
    with pytest.raises(ConfigError):
        FigureEight(**args)
