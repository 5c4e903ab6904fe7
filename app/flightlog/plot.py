"""``depthpilot plot RUN_DIR``: PNGs of a flight log (like thesis Figs. 5.7, 5.9, 5.12).

Writes into ``--out`` (default: the run directory):

- ``top.png``: x-y view of the obstacles, the planned patches (every queued
  trajectory), the setpoints sent and the flown path;
- ``side.png``: the same in the x-z plane;
- ``positions.png``: x, y, z of the flown path and the setpoints against time;
- ``modes.png``: mission phases and planner modes over time.

Obstacles come from the header's ``world`` (the world config, random fields expanded
with the mission's start and goal, as the simulator does).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from app.errors import DepthpilotError, FlightLogError
from app.flightlog.reader import HEADER_NAME, FlightLog, read_run

__all__ = ["plot_run"]


def _world_geometry(header: dict[str, Any], path: Path) -> Any:
    """The header's world as :class:`app.sim.world.World`, or None if it has none (``path``: the header's file)."""
    world = header.get("world")
    if not world:
        return None
    from pydantic import ValidationError

    from app.config import WorldConfig, validation_summary
    from app.sim.world import World

    mission = header.get("mission") or {}
    start = mission.get("start_W_m")
    goal = None
    if "goal_x_m" in mission:
        goal = (mission["goal_x_m"], mission.get("goal_y_m", 0.0), mission.get("cruise_altitude_m", 1.5))
    try:
        return World.from_config(WorldConfig.model_validate(world), start_W=start, goal_W=goal)
    except ValidationError as err:  # a header from another version, or edited
        raise FlightLogError(f"{path}: the world cannot be rebuilt: {validation_summary(err, world)}") from None
    except DepthpilotError as err:
        raise FlightLogError(f"{path}: the world cannot be rebuilt: {err}") from None


def _draw_obstacles(ax: Any, world: Any, view: str) -> None:
    from matplotlib.patches import Circle, Polygon, Rectangle

    if world is None:
        return
    style = dict(facecolor="0.6", edgecolor="0.3", alpha=0.6, linewidth=0.5)
    if len(world.boxes):
        corners = world.boxes.corners_W()  # (N, 8, 3)
        for c in corners:
            if view == "top":
                pts = c[:, :2]
                # convex hull of the 8 corners' footprint: 4 distinct points for a yawed box
                centre = pts.mean(axis=0)
                ang = np.arctan2(pts[:, 1] - centre[1], pts[:, 0] - centre[0])
                ax.add_patch(Polygon(pts[np.argsort(ang)], closed=True, **style))
            else:
                lo, hi = c.min(axis=0), c.max(axis=0)
                ax.add_patch(Rectangle((lo[0], lo[2]), hi[0] - lo[0], hi[2] - lo[2], **style))
    cyl = world.cylinders
    for i in range(len(cyl)):
        (cx, cy), r = cyl.center_xy_W_m[i], cyl.radius_m[i]
        if view == "top":
            ax.add_patch(Circle((cx, cy), r, **style))
        else:
            ax.add_patch(Rectangle((cx - r, cyl.z_min_m[i]), 2 * r, cyl.z_max_m[i] - cyl.z_min_m[i], **style))


def _plan_paths(log: FlightLog) -> list[np.ndarray]:
    return [np.asarray(r["p_W"], dtype=float).reshape(-1, 3) for r in log.of("trajectory") if r.get("p_W")]


def _view(log: FlightLog, world: Any, view: str, path: Path) -> None:
    import matplotlib.pyplot as plt

    j = 1 if view == "top" else 2
    fig, ax = plt.subplots(figsize=(10, 6))
    _draw_obstacles(ax, world, view)
    for k, p in enumerate(_plan_paths(log)):
        ax.plot(p[:, 0], p[:, j], color="tab:green", linewidth=0.6, alpha=0.5, label="planned patches" if k == 0 else None)
    sp = log.setpoints
    if len(sp):
        ax.plot(sp.p_W[:, 0], sp.p_W[:, j], "--", color="tab:orange", linewidth=1.0, label="setpoints sent")
    tm = log.telemetry
    if len(tm):
        ax.plot(tm.p_W[:, 0], tm.p_W[:, j], color="tab:blue", linewidth=2.0, label="flown")
        ax.plot(tm.p_W[0, 0], tm.p_W[0, j], "o", color="tab:blue")
    for r in log.events("collision"):
        q = r.get("data", {}).get("p_W")
        if q:
            ax.plot(q[0], q[j], "x", color="red", markersize=10)
    mission = log.header.get("mission") or {}
    if view == "top" and "goal_x_m" in mission:
        ax.axvline(mission["goal_x_m"], color="tab:red", linestyle=":", label="goal plane")
    ax.set_xlabel("x [m] (F_W, toward the goal)")
    ax.set_ylabel("y [m] (left)" if view == "top" else "z [m] (up)")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    ax.set_title(f"{mission.get('mission', 'run')}: {'top' if view == 'top' else 'side'} view")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _positions(log: FlightLog, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(3, 1, figsize=(10, 7), sharex=True)
    for j, (ax, name) in enumerate(zip(axes, "xyz")):
        if len(log.setpoints):
            ax.plot(log.setpoints.t_s, log.setpoints.p_W[:, j], "--", color="tab:orange", linewidth=1.0, label="setpoint")
        if len(log.telemetry):
            ax.plot(log.telemetry.t_s, log.telemetry.p_W[:, j], color="tab:blue", linewidth=1.5, label="flown")
        ax.set_ylabel(f"{name} [m]")
        ax.grid(True, alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _modes(log: FlightLog, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(10, 3.5))
    rows: dict[str, list[tuple[float, str]]] = {"phase": [], "planner mode": [], "flight mode": []}
    for r in log.events("phase"):
        rows["phase"].append((r["t_s"], str(r.get("data", {}).get("to"))))
    for r in log.of("mode_switch"):
        rows["planner mode"].append((r["t_s"], str(r.get("target"))))
    last = None
    for r in log.of("telemetry"):
        fm = r.get("flight_mode")
        if fm != last:
            rows["flight mode"].append((r["t_s"], str(fm)))
            last = fm
    t_end = max([r[-1][0] for r in rows.values() if r] + [float(log.telemetry.t_s[-1]) if len(log.telemetry) else 0.0])
    labels: list[str] = []
    for y, (name, changes) in enumerate(rows.items()):
        labels.append(name)
        for k, (t0, value) in enumerate(changes):
            t1 = changes[k + 1][0] if k + 1 < len(changes) else t_end
            colour = plt.cm.tab10(hash(value) % 10)
            ax.broken_barh([(t0, max(t1 - t0, 1e-3))], (y - 0.4, 0.8), facecolors=colour, edgecolor="k", linewidth=0.3)
            ax.text(t0, y, f" {value}", va="center", fontsize=7, clip_on=True)
    ax.set_yticks(range(len(labels)), labels)
    ax.set_xlabel("t [s]")
    ax.grid(True, axis="x", alpha=0.3)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_run(run_dir: str | Path, out_dir: str | Path | None = None) -> list[Path]:
    """Write the PNGs of a run; return their paths.

    Parameters
    ----------
    run_dir : str or Path
        A run directory (``run.json`` + ``log.jsonl``).
    out_dir : str or Path, optional
        Where to write; the run directory by default (created if missing).

    Raises
    ------
    FlightLogError
        Not a run directory, malformed log, or nothing flown to plot.
    """
    if out_dir is not None and not str(out_dir).strip():
        raise FlightLogError("the output directory's name is empty")
    import matplotlib

    matplotlib.use("Agg")
    log = read_run(run_dir)
    if not len(log.telemetry) and not len(log.setpoints):
        raise FlightLogError(f"{run_dir}: the log has no telemetry and no setpoints to plot")
    out = Path(out_dir) if out_dir is not None else Path(run_dir)
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as err:
        raise FlightLogError(f"{out}: cannot create the output directory: {err.strerror}") from None
    world = _world_geometry(log.header, Path(run_dir) / HEADER_NAME)
    paths = [out / "top.png", out / "side.png", out / "positions.png", out / "modes.png"]
    try:
        _view(log, world, "top", paths[0])
        _view(log, world, "side", paths[1])
        _positions(log, paths[2])
        _modes(log, paths[3])
    except OSError as err:
        raise FlightLogError(f"{out}: cannot write the plots: {err.strerror or err}") from None
    return paths
