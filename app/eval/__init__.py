"""Evaluation at scale: seeded lockstep sweeps, their aggregates, tables and plots.

``depthpilot sweep MISSION.yaml --seeds 0:200 --planner hybrid,apf --out DIR`` flies
an obstacle-field mission over seeded random worlds on the lockstep simulator
(:func:`app.sim.lockstep.fly_lockstep`, no sockets), in parallel on a local process
pool or on Dask distributed, and writes:

* ``DIR/runs.jsonl``: one record per flight (:func:`app.eval.sweep.run_one`);
* ``DIR/summary.json``: aggregates per planner, per density and per speed
  (:func:`app.eval.aggregate.summarize`);
* ``DIR/table.md``: the comparison table (thesis Table 5.1, measured);
* ``DIR/*.png``: time-to-goal distributions, success against density and speed.

This package is a tool around the simulator, like :mod:`app.bench`: it imports
:mod:`app.sim` and is never imported by the pure core or the runtime.
"""

from __future__ import annotations

from app.eval.aggregate import OUTCOMES, aggregate, summarize, table_markdown
from app.eval.sweep import RunSpec, SweepSpec, derive_seed, run_one, run_sweep, vary_mission

__all__ = [
    "OUTCOMES",
    "RunSpec",
    "SweepSpec",
    "aggregate",
    "derive_seed",
    "run_one",
    "run_sweep",
    "summarize",
    "table_markdown",
    "vary_mission",
]
