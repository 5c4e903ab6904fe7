"""Stability of the switched closed loops (thesis section 4.3).

Each mode i of the automaton runs the discrete closed loop ``e_{k+1} = A_i e_k`` with
``A_i = A_d - B_d K_i`` on its error ``e = x - x_ref``. Its Lyapunov matrix P_i solves
the discrete Lyapunov equation (``control.dlyap``)::

    A_i^T P_i A_i - P_i + Q = 0        V_i(e) = e^T P_i e

with Q the LQR state weight. At a switch from mode 1 to mode 2 at the state x_s the
planner records ``V_1(x_s) - V_2(x_s)`` (eq. 4.13): a switch that does not increase
the active Lyapunov function has ``V_1(x_s) - V_2(x_s) >= 0``.

The switching-domain check of :func:`switching_check` says where in the state space
that holds (the sign structure of ``P_1 - P_2``), how much V can jump at worst
(``mu``), how fast each V decays per step (``rho``) and hence the minimum dwell time
per mode after which any GOAL/ESCAPE switching sequence still decreases V at
successive entries into a mode (multiple Lyapunov functions, Branicky 1998:
``mu_12 mu_21 (rho_1 rho_2)^N < 1``).
"""

from __future__ import annotations

import math
from typing import Any

import control
import numpy as np
import scipy.linalg
from numpy.typing import NDArray

from app.config import PlannerConfig, load_mission
from app.errors import ConfigError
from app.planning.lqr import LqrDesign, LqrLaw, design

__all__ = [
    "lyapunov_matrix",
    "lyapunov_value",
    "switching_check",
    "analyze",
    "analyze_command",
]


def lyapunov_matrix(A_cl: NDArray[np.float64], Q: NDArray[np.float64]) -> NDArray[np.float64]:
    """P solving ``A_cl^T P A_cl - P + Q = 0`` (symmetrised).

    Parameters
    ----------
    A_cl : (n, n) ndarray
        Discrete closed loop; must be Schur stable for P to be positive definite.
    Q : (n, n) ndarray
        Symmetric positive definite weight; symmetric to rounding is enough (a sum
        such as ``Q + K^T R K`` is symmetric only to the last bits, and
        python-control from 0.10.2 refuses such a Q).

    Returns
    -------
    P : (n, n) ndarray

    Raises
    ------
    ValueError
        ``Q`` is not symmetric.
    """
    Q = np.asarray(Q, dtype=float)
    if Q.ndim != 2 or Q.shape[0] != Q.shape[1] or not np.allclose(Q, Q.T, rtol=1e-9, atol=1e-12 * np.max(np.abs(Q))):
        raise ValueError(f"Q must be a symmetric square matrix, got shape {Q.shape}")
    # control.dlyap(A, Q) solves A X A^T - X + Q = 0, hence the transpose
    P = np.asarray(control.dlyap(A_cl.T, 0.5 * (Q + Q.T)), dtype=float)
    return 0.5 * (P + P.T)


def lyapunov_value(P: NDArray[np.float64], e: NDArray[np.float64]) -> float:
    """``V(e) = e^T P e`` for an error state e (6,)."""
    return float(e @ P @ e)


def _decay_per_step(law: LqrLaw, P: NDArray[np.float64]) -> float:
    """rho = max over e of V(A e) / V(e) = 1 - lambda_min(P^-1 Q)."""
    # generalised symmetric eigenproblem (A^T P A) v = lambda P v
    lam = scipy.linalg.eigh(law.A_cl.T @ P @ law.A_cl, P, eigvals_only=True)
    return float(np.max(lam))


def _jump(P_from: NDArray[np.float64], P_to: NDArray[np.float64]) -> float:
    """mu = max over e of V_to(e) / V_from(e) = lambda_max(P_from^-1 P_to)."""
    return float(np.max(scipy.linalg.eigh(P_to, P_from, eigvals_only=True)))


def switching_check(
    design_: LqrDesign, P_goal: NDArray[np.float64], P_escape: NDArray[np.float64], samples: int = 20000
) -> dict[str, Any]:
    """The switching-domain check of section 4.3 for the two laws.

    Parameters
    ----------
    design_ : LqrDesign
    P_goal, P_escape : (6, 6) ndarray
        Lyapunov matrices of the two closed loops.
    samples : int
        Number of seeded random state directions used to measure the fraction of the
        state space where each switch does not increase V (the exact sign structure
        is given by the eigenvalues of ``P_goal - P_escape``).

    Returns
    -------
    dict
        ``eig_P_goal_minus_P_escape``, ``definiteness``, fractions of states where
        GOAL->ESCAPE and ESCAPE->GOAL do not increase V, ``mu_goal_to_escape``,
        ``mu_escape_to_goal``, ``rho_goal``, ``rho_escape`` (per-step decay of V),
        ``mu_cycle``, ``min_dwell_steps`` and ``min_dwell_s`` (per mode, or None when
        no dwell suffices).
    """
    D = P_goal - P_escape
    eig_D = np.linalg.eigvalsh(0.5 * (D + D.T))
    scale = max(float(np.max(np.abs(eig_D))), 1e-300)
    tol = 1e-9 * scale
    if np.all(eig_D > tol):
        definiteness = "positive_definite"
    elif np.all(eig_D >= -tol):
        definiteness = "positive_semidefinite"
    elif np.all(eig_D < -tol):
        definiteness = "negative_definite"
    elif np.all(eig_D <= tol):
        definiteness = "negative_semidefinite"
    else:
        definiteness = "indefinite"
    rng = np.random.default_rng(0)
    e = rng.standard_normal((samples, 6))
    dv = np.einsum("ni,ij,nj->n", e, D, e)  # V_goal(e) - V_escape(e)
    mu_ge = _jump(P_goal, P_escape)
    mu_eg = _jump(P_escape, P_goal)
    rho_g = _decay_per_step(design_.goal, P_goal)
    rho_e = _decay_per_step(design_.escape, P_escape)
    # multiple Lyapunov functions over one GOAL -> ESCAPE -> GOAL cycle: V jumps by at
    # most mu at each switch and shrinks by at least rho per step in between, so with
    # a dwell of N steps in each mode V at successive entries into a mode decreases if
    # mu_ge * mu_eg * (rho_g * rho_e)^N < 1
    mu_cycle = mu_ge * mu_eg
    rho_cycle = rho_g * rho_e
    if rho_cycle >= 1.0:
        n_dwell: int | None = None
    elif mu_cycle <= 1.0:
        n_dwell = 0
    else:
        n_dwell = int(math.floor(math.log(mu_cycle) / -math.log(rho_cycle))) + 1
    t_s = design_.goal.t_s_s
    return {
        "eig_P_goal_minus_P_escape": eig_D.tolist(),
        "definiteness": definiteness,
        "fraction_goal_to_escape_nonincreasing": float(np.mean(dv >= 0.0)),
        "fraction_escape_to_goal_nonincreasing": float(np.mean(dv <= 0.0)),
        "mu_goal_to_escape": mu_ge,
        "mu_escape_to_goal": mu_eg,
        "rho_goal": rho_g,
        "rho_escape": rho_e,
        "mu_cycle": mu_cycle,
        "min_dwell_steps": n_dwell,
        "min_dwell_s": None if n_dwell is None else n_dwell * t_s,
    }


def analyze(cfg: PlannerConfig, t_s_s: float | None = None) -> dict[str, Any]:
    """Gains, closed-loop spectra, Lyapunov matrices and the switching check.

    Parameters
    ----------
    cfg : PlannerConfig
    t_s_s : float, optional
        Overrides ``cfg.t_s_s``, seconds.

    Returns
    -------
    dict
        JSON-ready: ``t_s``, ``K_goal``, ``K_escape`` (3x6), ``spectral_radius_goal``,
        ``spectral_radius_escape``, ``closed_loop_eigenvalues_*`` (as [re, im]),
        ``P_goal``, ``P_escape``, ``eig_P_goal``, ``eig_P_escape``, ``stable`` and
        ``switching`` (see :func:`switching_check`).
    """
    d = design(cfg, t_s_s)
    P_goal = lyapunov_matrix(d.goal.A_cl, d.goal.Q)
    P_escape = lyapunov_matrix(d.escape.A_cl, d.escape.Q)
    eig_pg = np.linalg.eigvalsh(P_goal)
    eig_pe = np.linalg.eigvalsh(P_escape)

    def eigs(law: LqrLaw) -> list[list[float]]:
        ev = law.closed_loop_eigenvalues
        ev = ev[np.lexsort((ev.imag, ev.real))]
        return [[float(z.real), float(z.imag)] for z in ev]

    stable = bool(
        d.goal.spectral_radius < 1.0
        and d.escape.spectral_radius < 1.0
        and eig_pg.min() > 0.0
        and eig_pe.min() > 0.0
    )
    return {
        "t_s": d.goal.t_s_s,
        "q_diag": list(cfg.lqr.q_diag),
        "r_goal": cfg.lqr.r_goal,
        "r_escape": cfg.lqr.r_escape,
        "K_goal": d.goal.K.tolist(),
        "K_escape": d.escape.K.tolist(),
        "spectral_radius_goal": d.goal.spectral_radius,
        "spectral_radius_escape": d.escape.spectral_radius,
        "closed_loop_eigenvalues_goal": eigs(d.goal),
        "closed_loop_eigenvalues_escape": eigs(d.escape),
        "P_goal": P_goal.tolist(),
        "P_escape": P_escape.tolist(),
        "eig_P_goal": eig_pg.tolist(),
        "eig_P_escape": eig_pe.tolist(),
        "stable": stable,
        "switching": switching_check(d, P_goal, P_escape),
    }


def analyze_command(config_path: str | None, t_s_s: float | None) -> dict[str, Any]:
    """``depthpilot analyze``: :func:`analyze` for a mission file's planner (or defaults).

    Raises
    ------
    ConfigError
        Unreadable or invalid mission file, or a bad ``--t-s``.
    """
    cfg = PlannerConfig() if config_path is None else load_mission(config_path).planner
    if t_s_s is not None and not (math.isfinite(t_s_s) and 0.001 <= t_s_s <= 0.5):
        raise ConfigError(f"--t-s: must be in [0.001, 0.5] seconds (setpoints at 1 kHz to 2 Hz), got {t_s_s:g}")
    return analyze(cfg, t_s_s)
