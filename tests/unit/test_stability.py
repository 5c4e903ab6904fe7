"""Lyapunov matrices, the switching check and `depthpilot analyze`."""

from __future__ import annotations

import json
import math

import control
import numpy as np
import pytest

from app.config import PlannerConfig
from app.errors import ConfigError
from app.planning.lqr import design
from app.planning.stability import analyze, analyze_command, lyapunov_matrix


@pytest.mark.parametrize("t_s", [0.01, 0.02, 0.1])
def test_lyapunov_matrix_solves_the_discrete_lyapunov_equation(t_s: float) -> None:
    d = design(PlannerConfig(t_s_s=t_s, t_h_s=1.0, t_safety_s=0.9))
    for law in (d.goal, d.escape):
        P = lyapunov_matrix(law.A_cl, law.Q)
        residual = law.A_cl.T @ P @ law.A_cl - P + law.Q
        assert np.max(np.abs(residual)) < 1e-8 * np.max(np.abs(P))
        assert np.all(np.linalg.eigvalsh(P) > 0)


def test_lyapunov_with_the_lqr_stage_cost_is_the_riccati_solution() -> None:
    # hand identity: S = A_cl^T S A_cl + Q + K^T R K for the DARE solution S
    d = design(PlannerConfig())
    for law in (d.goal, d.escape):
        P = lyapunov_matrix(law.A_cl, law.Q + law.K.T @ law.R @ law.K)
        _, S, _ = control.dlqr(law.A_d, law.B_d, law.Q, law.R)
        np.testing.assert_allclose(P, S, rtol=1e-6, atol=1e-8 * np.max(np.abs(S)))


def test_lyapunov_matrix_refuses_a_q_that_is_not_symmetric() -> None:
    law = design(PlannerConfig()).goal
    Q = law.Q.copy()
    Q[0, 1] = 0.5
    with pytest.raises(ValueError, match="symmetric"):
        lyapunov_matrix(law.A_cl, Q)


def test_analyze_reports_gains_spectra_and_eigenvalues_for_the_configured_t_s() -> None:
    out = analyze(PlannerConfig())
    json.dumps(out)  # JSON-ready
    assert out["t_s"] == 0.02
    d = design(PlannerConfig())
    np.testing.assert_allclose(out["K_goal"], d.goal.K)
    np.testing.assert_allclose(out["K_escape"], d.escape.K)
    assert np.array(out["K_goal"]).shape == (3, 6)
    assert out["spectral_radius_goal"] == pytest.approx(max(abs(np.linalg.eigvals(d.goal.A_cl))))
    assert 0 < out["spectral_radius_escape"] < 1 and 0 < out["spectral_radius_goal"] < 1
    assert len(out["eig_P_goal"]) == 6 and min(out["eig_P_escape"]) > 0
    assert out["stable"] is True


def test_switching_check_is_consistent_with_its_own_bounds() -> None:
    out = analyze(PlannerConfig())
    sw = out["switching"]
    P_g, P_e = np.array(out["P_goal"]), np.array(out["P_escape"])
    np.testing.assert_allclose(sorted(sw["eig_P_goal_minus_P_escape"]), np.linalg.eigvalsh(P_g - P_e), rtol=1e-9)
    # mu is the largest ratio V_e / V_g: no random state exceeds it, some come close
    rng = np.random.default_rng(1)
    e = rng.standard_normal((5000, 6))
    ratio = np.einsum("ni,ij,nj->n", e, P_e, e) / np.einsum("ni,ij,nj->n", e, P_g, e)
    assert ratio.max() <= sw["mu_goal_to_escape"] * (1 + 1e-9)
    # the minimum dwell is the smallest N with mu_cycle (rho_g rho_e)^N < 1
    n = sw["min_dwell_steps"]
    rho = sw["rho_goal"] * sw["rho_escape"]
    assert sw["mu_cycle"] * rho**n < 1 <= sw["mu_cycle"] * rho ** (n - 1)
    assert sw["min_dwell_s"] == pytest.approx(n * out["t_s"])
    if sw["definiteness"] == "positive_definite":
        assert sw["fraction_goal_to_escape_nonincreasing"] == 1.0


def test_analyze_command_reads_the_mission_planner_and_the_t_s_override(tmp_path) -> None:
    path = tmp_path / "m.yaml"
    path.write_text("mission: obstacle_field\nplanner:\n  t_s_s: 0.05\n")
    assert analyze_command(str(path), None)["t_s"] == 0.05
    assert analyze_command(str(path), 0.01)["t_s"] == 0.01
    assert analyze_command(None, None)["t_s"] == PlannerConfig().t_s_s
    # the gains depend on T_s: they are computed, not copied
    assert analyze_command(None, 0.1)["K_goal"][0][0] != analyze_command(None, 0.02)["K_goal"][0][0]


@pytest.mark.parametrize("t_s", [0.0, -1.0, 0.6, math.inf, math.nan, 1e-9, 0.0009])
def test_analyze_command_rejects_a_bad_t_s(t_s: float) -> None:
    # (below 1 ms the gains' numerics, not the configuration, would be blamed)
    with pytest.raises(ConfigError, match=r"--t-s: must be in \[0.001, 0.5\] seconds"):
        analyze_command(None, t_s)
    analyze_command(None, 0.001)
