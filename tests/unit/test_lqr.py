"""LQR laws: gains equal control.dlqr on the hand-derived ZOH model; loops stable."""

from __future__ import annotations

import control
import numpy as np
import pytest

from app.config import LqrConfig, PlannerConfig
from app.errors import ConfigError
from app.planning.lqr import LawMode, design, discretise_zoh, double_integrator


def _hand_zoh(t_s: float) -> tuple[np.ndarray, np.ndarray]:
    # exact ZOH of p' = v, v' = u: [[1, T], [0, 1]], [[T^2 / 2], [T]] per axis
    A1 = np.array([[1.0, t_s], [0.0, 1.0]])
    B1 = np.array([[t_s**2 / 2], [t_s]])
    return np.kron(np.eye(3), A1), np.kron(np.eye(3), B1)


@pytest.mark.parametrize("t_s", [0.01, 0.02, 0.05, 0.1])
def test_zoh_discretisation_matches_the_hand_derived_double_integrator(t_s: float) -> None:
    A_d, B_d = discretise_zoh(*double_integrator(), t_s)
    A_h, B_h = _hand_zoh(t_s)
    np.testing.assert_allclose(A_d, A_h, atol=1e-14)
    np.testing.assert_allclose(B_d, B_h, atol=1e-14)


@pytest.mark.parametrize("t_s", [0.01, 0.02, 0.05, 0.1])
def test_gains_equal_dlqr_on_the_discretised_model_with_the_thesis_weights(t_s: float) -> None:
    d = design(PlannerConfig(t_s_s=t_s, t_h_s=1.0, t_safety_s=0.9))
    A_h, B_h = _hand_zoh(t_s)
    Q = np.diag([1, 0.1, 1, 0.1, 1, 0.1])
    K_goal, _, _ = control.dlqr(A_h, B_h, Q, 3.0 * np.eye(3))
    K_esc, _, _ = control.dlqr(A_h, B_h, Q, 0.1 * np.eye(3))
    np.testing.assert_allclose(d.goal.K, K_goal, rtol=1e-9, atol=1e-12)
    np.testing.assert_allclose(d.escape.K, K_esc, rtol=1e-9, atol=1e-12)
    assert d.goal.K.shape == (3, 6)
    # per-axis gains are the block-diagonal entries
    np.testing.assert_allclose(d.goal.k_p, np.diag(K_goal[:, 0::2]))
    np.testing.assert_allclose(d.goal.k_v, np.diag(K_goal[:, 1::2]))


@pytest.mark.parametrize("t_s", [0.005, 0.02, 0.1, 0.5])
def test_both_closed_loops_are_schur_stable(t_s: float) -> None:
    d = design(PlannerConfig(t_s_s=t_s, t_h_s=2.0, t_safety_s=1.0, replan_lead_s=0.5))
    assert d.goal.spectral_radius < 1.0
    assert d.escape.spectral_radius < 1.0
    np.testing.assert_allclose(d.goal.A_cl, d.goal.A_d - d.goal.B_d @ d.goal.K)


def test_escape_law_is_stiffer_than_goal_law() -> None:
    d = design(PlannerConfig())
    assert np.all(d.escape.k_p > d.goal.k_p)
    assert np.all(d.escape.k_v > d.goal.k_v)
    assert d.escape.spectral_radius < d.goal.spectral_radius


def test_weights_come_from_config() -> None:
    cfg = PlannerConfig(lqr=LqrConfig(q_diag=(2, 0.2, 2, 0.2, 5, 0.5), r_goal=1.0, r_escape=0.5))
    d = design(cfg)
    A_h, B_h = _hand_zoh(cfg.t_s_s)
    K, _, _ = control.dlqr(A_h, B_h, np.diag([2, 0.2, 2, 0.2, 5, 0.5]), np.eye(3))
    np.testing.assert_allclose(d.goal.K, K, rtol=1e-9, atol=1e-12)
    assert d.goal.k_p[2] > d.goal.k_p[0]  # heavier z weight, stiffer z


@pytest.mark.parametrize("t_s", [0.0, -0.02, float("nan")])
def test_bad_sample_period_is_a_config_error(t_s: float) -> None:
    with pytest.raises(ConfigError):
        discretise_zoh(*double_integrator(), t_s)


@pytest.mark.parametrize(
    "lqr",
    [
        LqrConfig(r_goal=1e20),  # the solver's reordering fails
        LqrConfig(r_escape=1e300),  # no finite solution
        LqrConfig(q_diag=(1e300,) * 6, r_goal=1e-300, r_escape=1e-300),
    ],
)
def test_weights_the_riccati_solver_cannot_take_are_a_config_error(lqr: LqrConfig) -> None:
    with pytest.raises(ConfigError, match=r"planner.lqr: no LQR gain for q_diag .* the Riccati solver failed"):
        design(PlannerConfig(lqr=lqr))


def test_check_and_run_refuse_such_weights_before_anything_starts(tmp_path, capsys) -> None:
    from app.cli import main

    bad = tmp_path / "m.yaml"
    bad.write_text("mission: obstacle_field\nplanner: {lqr: {r_goal: 1.0e+20}}\n")
    for argv in (["check", str(bad)], ["run", str(bad), "--log", str(tmp_path / "run")]):
        assert main(argv) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and err[0].startswith(f"depthpilot: {bad}") and "the Riccati solver failed" in err[0]
    assert not (tmp_path / "run").exists()


def test_law_lookup_by_mode() -> None:
    d = design(PlannerConfig())
    assert d.law(LawMode.GOAL) is d.goal and d.law(LawMode.ESCAPE) is d.escape
