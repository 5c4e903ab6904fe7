"""PNG plots of a sweep: time-to-goal distributions, success against density and speed.

Matplotlib's object API on an Agg canvas (``Figure`` + ``FigureCanvasAgg``), not
pyplot: no global backend switch, no figure registry, safe in any process.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Any

__all__ = ["PLOT_FILES", "write_plots"]

# every file write_plots may write into a sweep's directory
PLOT_FILES = ("time_to_goal.png", "success_vs_density.png", "success_vs_speed.png")


def _figure(width_in: float = 6.4, height_in: float = 4.0) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width_in, height_in), dpi=110, layout="constrained")
    FigureCanvasAgg(fig)
    return fig


def _time_to_goal(records: Sequence[dict[str, Any]], planners: Sequence[str], path: Path) -> Path:
    fig = _figure()
    ax = fig.add_subplot()
    data = [[r["time_to_goal_s"] for r in records if r["planner"] == p and r["outcome"] == "success"] for p in planners]
    positions = list(range(1, len(planners) + 1))
    filled = [(pos, d) for pos, d in zip(positions, data) if d]
    if filled:
        ax.boxplot([d for _, d in filled], positions=[pos for pos, _ in filled], widths=0.5, showfliers=False)
        for pos, d in filled:
            # a deterministic spread of the points (golden-ratio sequence), colour per planner
            jitter = [pos + 0.12 * ((i * 0.618) % 1.0 - 0.5) for i in range(len(d))]
            ax.plot(jitter, d, "o", ms=3, alpha=0.6, color=f"C{pos - 1}")
    ax.set_xlim(0.5, len(planners) + 0.5)
    ax.set_xticks(positions, [f"{p}\n({len(d)} arrived)" for p, d in zip(planners, data)])
    ax.set_ylabel("time to goal (s)")
    ax.set_title("time to goal of the successful runs")
    ax.grid(True, axis="y", alpha=0.3)
    fig.savefig(path)
    return path


def _rate_against(series: dict[str, list[dict[str, Any]]], x_key: str, x_label: str, title: str, path: Path) -> Path:
    fig = _figure()
    ax = fig.add_subplot()
    for i, (planner, rows) in enumerate(series.items()):
        rows = [r for r in rows if r[x_key] is not None]
        xs = [r[x_key] for r in rows]
        ys = [100.0 * r["success_rate"] for r in rows]
        lo = [100.0 * (r["success_rate"] - r["success_ci95"][0]) for r in rows]
        hi = [100.0 * (r["success_ci95"][1] - r["success_rate"]) for r in rows]
        ax.errorbar(xs, ys, yerr=[lo, hi], marker="o", capsize=3, color=f"C{i}", label=f"{planner} success")
        cs = [100.0 * r["collision_rate"] for r in rows]
        ax.plot(xs, cs, linestyle=":", marker="x", color=f"C{i}", label=f"{planner} collision")
    ax.set_xlabel(x_label)
    ax.set_ylabel("rate over runs (%), 95 % Wilson interval")
    ax.set_ylim(-3, 103)
    ax.set_title(title)
    ax.grid(True, alpha=0.3)
    ax.legend(fontsize="small")
    fig.savefig(path)
    return path


def write_plots(records: Sequence[dict[str, Any]], summary: dict[str, Any], out_dir: str | Path) -> list[Path]:
    """Write the sweep's PNGs into ``out_dir``; return their paths.

    * ``time_to_goal.png``: box plot and points of the successful runs' time to goal
      per planner;
    * ``success_vs_density.png``: success and collision rates against the nominal
      obstacle density (obstacles per m^2 of field region), with the runs of all
      speeds pooled; only when the sweep has two densities or more (``--densities``);
    * ``success_vs_speed.png``: the same against the cruise speed limit v_max
      (``--speeds``).

    Parameters
    ----------
    records : sequence of dict
        Run records.
    summary : dict
        :func:`app.eval.aggregate.summarize` of the records.
    out_dir : path
    """
    out = Path(out_dir)
    planners = list(summary["planners"])
    paths = [_time_to_goal(records, planners, out / PLOT_FILES[0])]
    for key, x_key, x_label, title, name in (
        ("by_density", "density_per_m2", "nominal obstacle density (1/m^2 of field region)",
         "success against obstacle density", PLOT_FILES[1]),
        ("by_speed", "v_max_m_s", "cruise speed limit v_max (m/s)", "success against cruise speed",
         PLOT_FILES[2]),
    ):
        values = {row[x_key] for rows in summary[key].values() for row in rows if row[x_key] is not None}
        path = out / name
        if len(values) >= 2:
            paths.append(_rate_against(summary[key], x_key, x_label, title, path))
        else:  # one density or speed: nothing to plot against (and no stale plot left)
            path.unlink(missing_ok=True)
    return paths
