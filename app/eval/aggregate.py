"""Aggregates of sweep records: outcome rates, flight figures, the comparison table.

Pure: records (the dicts of :func:`app.eval.sweep.run_one`, as read back from
``runs.jsonl``) in, dicts and Markdown out. Every rate is a fraction of the runs of
its group, and the outcome rates of a group sum to 1 (each run has exactly one of
:data:`OUTCOMES`). Figures over an empty set (the time to goal of a planner that
never arrived) are ``None``, never a made-up number.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Hashable, Iterable, Sequence
from typing import Any

import numpy as np

from app.errors import DepthpilotError

__all__ = ["OUTCOMES", "aggregate", "group", "paired", "summarize", "table_markdown", "wilson_interval"]

# every outcome a run can end with: the lockstep flight's (app.sim.lockstep.FlightOutcome)
# and ``error`` for a run that raised (its message is in the record)
OUTCOMES: tuple[str, ...] = ("success", "collision", "stuck", "timeout", "diverged", "error")


def wilson_interval(successes: int, n: int, z: float = 1.96) -> tuple[float, float] | None:
    """Wilson score interval of a binomial proportion (95 % for z = 1.96); None if n = 0.

    Better than the normal approximation at the rates we care about (near 0 or 1)
    with tens to hundreds of runs.
    """
    if n <= 0:
        return None
    p = successes / n
    denom = 1.0 + z * z / n
    centre = (p + z * z / (2 * n)) / denom
    half = z * math.sqrt(p * (1 - p) / n + z * z / (4 * n * n)) / denom
    return (max(0.0, centre - half), min(1.0, centre + half))


def _mean(xs: Sequence[float]) -> float | None:
    return float(np.mean(xs)) if len(xs) else None


def _median(xs: Sequence[float]) -> float | None:
    return float(np.median(xs)) if len(xs) else None


def _finite(xs: Iterable[Any]) -> list[float]:
    return [float(x) for x in xs if x is not None and math.isfinite(float(x))]


def aggregate(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Aggregate the runs of one group (one planner, density or speed).

    Parameters
    ----------
    records : sequence of dict
        Run records with at least ``outcome``; the flight figures are read when present.

    Returns
    -------
    dict
        ``runs``; ``<outcome>_rate`` for each of :data:`OUTCOMES` (summing to 1);
        ``success_ci95`` (Wilson interval); ``mean_time_to_goal_s`` and
        ``median_time_to_goal_s``, ``mean_path_length_m`` and ``mean_speed_m_s`` over
        the successful runs; ``min_clearance_m`` (smallest over all runs) and
        ``median_min_clearance_m``; ``collisions`` (truth-contact periods, summed);
        ``mean_mode_switches``; ``plan_time_p99_ms`` (median over runs of each run's
        p99 planning-step time) and ``plan_time_max_ms`` (largest single step);
        ``passable_rate`` and ``success_rate_passable`` (success among the worlds
        that have a geometric way through for the shield).
    """
    unknown = {r["outcome"] for r in records} - set(OUTCOMES)
    if unknown:
        raise DepthpilotError(f"sweep records with unknown outcomes {sorted(unknown)}; known: {', '.join(OUTCOMES)}")
    n = len(records)
    out: dict[str, Any] = {"runs": n}
    for o in OUTCOMES:
        out[f"{o}_rate"] = (sum(r["outcome"] == o for r in records) / n) if n else None
    ok = [r for r in records if r["outcome"] == "success"]
    out["success_ci95"] = wilson_interval(len(ok), n)
    t_goal = _finite(r.get("time_to_goal_s") for r in ok)
    out["mean_time_to_goal_s"] = _mean(t_goal)
    out["median_time_to_goal_s"] = _median(t_goal)
    out["mean_path_length_m"] = _mean(_finite(r.get("path_length_m") for r in ok))
    out["mean_speed_m_s"] = _mean(_finite(r.get("mean_speed_m_s") for r in ok))
    clear = _finite(r.get("min_clearance_m") for r in records)
    out["min_clearance_m"] = min(clear) if clear else None
    out["median_min_clearance_m"] = _median(clear)
    out["collisions"] = int(sum(r.get("collisions") or 0 for r in records))
    out["mean_mode_switches"] = _mean(_finite(r.get("mode_switches") for r in records))
    out["plan_time_p99_ms"] = _median(_finite(r.get("plan_time_p99_ms") for r in records))
    p_max = _finite(r.get("plan_time_max_ms") for r in records)
    out["plan_time_max_ms"] = max(p_max) if p_max else None
    known = [r for r in records if r.get("passable") is not None]
    passable = [r for r in known if r["passable"]]
    out["passable_rate"] = len(passable) / len(known) if known else None
    out["success_rate_passable"] = (
        sum(r["outcome"] == "success" for r in passable) / len(passable) if passable else None
    )
    return out


def group(records: Iterable[dict[str, Any]], key: Callable[[dict[str, Any]], Hashable]) -> dict[Hashable, list[dict[str, Any]]]:
    """Records by ``key(record)``, groups in order of first appearance."""
    out: dict[Hashable, list[dict[str, Any]]] = {}
    for r in records:
        out.setdefault(key(r), []).append(r)
    return out


def summarize(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """The sweep's summary: per planner, and per planner and density / speed.

    Returns
    -------
    dict
        ``planners``: {planner: :func:`aggregate` of all its runs}; ``by_density``:
        {planner: [aggregate + ``density_scale``, ``density_per_m2``], ascending};
        ``by_speed``: {planner: [aggregate + ``v_max_m_s``, ``a_max_m_s2``]}. A
        planner's ``planners`` entry pools every density and speed it flew.
    """
    by_planner = group(records, lambda r: r["planner"])
    summary: dict[str, Any] = {"planners": {p: aggregate(rs) for p, rs in by_planner.items()}}
    summary["by_density"] = {
        p: [
            {"density_scale": d, "density_per_m2": rs_d[0].get("density_per_m2"), **aggregate(rs_d)}
            for d, rs_d in sorted(group(rs, lambda r: r["density_scale"]).items())
        ]
        for p, rs in by_planner.items()
    }
    summary["by_speed"] = {
        p: [
            {"v_max_m_s": v, "a_max_m_s2": rs_v[0].get("a_max_m_s2"), **aggregate(rs_v)}
            for v, rs_v in sorted(group(rs, lambda r: r["v_max_m_s"]).items())
        ]
        for p, rs in by_planner.items()
    }
    summary["paired"] = paired(records)
    return summary


def paired(records: Sequence[dict[str, Any]]) -> dict[str, Any]:
    """Planners compared on the same worlds: runs matched by seed, density and speed.

    Returns
    -------
    dict
        ``"A vs B"`` for each pair of planners (in order of appearance): ``pairs``
        (matched runs), ``both_success``, ``only_A``, ``only_B`` (runs only one of
        them finished), and ``mean_time_to_goal_s`` {A, B} over the runs both
        finished (None if there are none): a comparison of speed that is not biased
        by one planner finishing only the easy worlds.
    """
    key = lambda r: (r["seed"], r["density_scale"], r["v_max_m_s"])  # noqa: E731
    by_planner = {p: {key(r): r for r in rs} for p, rs in group(records, lambda r: r["planner"]).items()}
    names = list(by_planner)
    out: dict[str, Any] = {}
    for i, a in enumerate(names):
        for b in names[i + 1 :]:
            common = sorted(set(by_planner[a]) & set(by_planner[b]))
            ok_a = {k for k in common if by_planner[a][k]["outcome"] == "success"}
            ok_b = {k for k in common if by_planner[b][k]["outcome"] == "success"}
            both = sorted(ok_a & ok_b)
            out[f"{a} vs {b}"] = {
                "pairs": len(common),
                "both_success": len(both),
                f"only_{a}": len(ok_a - ok_b),
                f"only_{b}": len(ok_b - ok_a),
                "mean_time_to_goal_s": {
                    p: _mean([by_planner[p][k]["time_to_goal_s"] for k in both]) for p in (a, b)
                },
            }
    return out


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100.0 * x:.0f} %"


def _num(x: float | None, fmt: str = ".1f") -> str:
    return "–" if x is None else format(x, fmt)


def table_markdown(summary: dict[str, Any]) -> str:
    """The comparison table of a :func:`summarize` result, one row per planner (Markdown).

    Like thesis Table 5.1, but every cell is measured over the sweep's runs.
    """
    head = (
        "| planner | runs | success (95 % CI) | collision | stuck | timeout | other |"
        " time to goal mean / median (s) | path (m) | mean speed (m/s) |"
        " min clearance (m) | mode switches | plan p99 (ms) |\n"
        "|---|---:|---|---:|---:|---:|---:|---|---:|---:|---:|---:|---:|\n"
    )
    rows = []
    for name, a in summary["planners"].items():
        ci = a["success_ci95"]
        ci_s = "" if ci is None else f" ({100 * ci[0]:.0f}-{100 * ci[1]:.0f})"
        other = None if a["runs"] == 0 else a["diverged_rate"] + a["error_rate"]
        rows.append(
            f"| {name} | {a['runs']} | {_pct(a['success_rate'])}{ci_s} | {_pct(a['collision_rate'])} |"
            f" {_pct(a['stuck_rate'])} | {_pct(a['timeout_rate'])} | {_pct(other)} |"
            f" {_num(a['mean_time_to_goal_s'])} / {_num(a['median_time_to_goal_s'])} |"
            f" {_num(a['mean_path_length_m'])} | {_num(a['mean_speed_m_s'], '.2f')} |"
            f" {_num(a['min_clearance_m'], '.2f')} | {_num(a['mean_mode_switches'])} |"
            f" {_num(a['plan_time_p99_ms'], '.1f')} |"
        )
    text = head + "\n".join(rows) + "\n"
    pairs = summary.get("paired", {})
    if pairs:
        text += "\nOn the same worlds (runs matched by seed):\n\n"
        for name, c in pairs.items():
            a, b = name.split(" vs ")
            t = c["mean_time_to_goal_s"]
            times = "" if c["both_success"] == 0 else f"; mean time to goal there {_num(t[a])} s ({a}) vs {_num(t[b])} s ({b})"
            text += (
                f"- {name}: both arrive in {c['both_success']} of {c['pairs']}, only {a} in {c[f'only_{a}']},"
                f" only {b} in {c[f'only_{b}']}{times}\n"
            )
    for key, label, unit in (("by_density", "density_per_m2", "obstacles/m^2"), ("by_speed", "v_max_m_s", "v_max m/s")):
        series = summary.get(key, {})
        values = sorted({row[label] for rows_p in series.values() for row in rows_p if row[label] is not None})
        if len(values) < 2:
            continue
        names = list(series)
        text += f"\n| {unit} | " + " | ".join(f"{p}: success / collision / mean speed m/s" for p in names) + " |\n"
        text += "|---:|" + "---|" * len(names) + "\n"
        for v in values:
            cells = []
            for p in names:
                row = next((r for r in series[p] if r[label] == v), None)
                cells.append(
                    "–"
                    if row is None
                    else f"{_pct(row['success_rate'])} / {_pct(row['collision_rate'])} / "
                    f"{_num(row['mean_speed_m_s'], '.2f')} (n={row['runs']})"
                )
            text += f"| {v:.3g} | " + " | ".join(cells) + " |\n"
    return text
