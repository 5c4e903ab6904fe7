"""The sweep instrument: seeds, world variation, records, aggregates, table, plots, executors.

The flights use a tiny field (goal 8 m away, 4 obstacles, quarter-resolution camera,
12 s limit); whether the planner arrives does not matter here, the bookkeeping does.
"""

from __future__ import annotations

import json
import re
import math
import os
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import yaml

from app.cli import main
from app.config import CameraConfig, ObstacleFieldMission, PlannerKind, load_mission
from app.errors import UsageError
from app.eval.aggregate import OUTCOMES, aggregate, summarize, table_markdown, wilson_interval
from app.eval.sweep import (
    A_MAX_CAP_M_S2,
    SweepSpec,
    TimedPlanner,
    derive_seed,
    parse_seeds,
    run_one,
    run_sweep,
    vary_mission,
)
from app.perception.camera import CameraModel
from app.sim.lockstep import FlightOutcome, LazyDepthFrame, fly_lockstep

ROOT = Path(__file__).resolve().parents[2]
# wall-clock keys of a record: everything else is a function of the run's spec
TIMING_KEYS = {"wall_time_s", "realtime_factor", "plan_time_mean_ms", "plan_time_p99_ms", "plan_time_max_ms"}

TINY = {
    "mission": "obstacle_field",
    "start_W_m": [0.0, 0.0, 1.5],
    "goal_x_m": 8.0,
    "timeout_s": 12.0,
    "geofence_min_W_m": [-3.0, -5.0, 0.0],
    "geofence_max_W_m": [12.0, 5.0, 5.0],
    "world": {
        "bounds_min_W_m": [-3.0, -5.0, 0.0],
        "bounds_max_W_m": [12.0, 5.0, 5.0],
        "random_fields": [
            {
                "seed": 3,
                "count": 4,
                "kinds": ["cylinder", "box"],
                "radius_range_m": [0.2, 0.3],
                "region_min_W_m": [3.0, -2.0],
                "region_max_W_m": [6.0, 2.0],
                "clear_radius_m": 1.0,
            }
        ],
    },
}


@pytest.fixture
def tiny() -> ObstacleFieldMission:
    return ObstacleFieldMission.model_validate(TINY)


@pytest.fixture
def tiny_yaml(tmp_path: Path) -> Path:
    path = tmp_path / "tiny.yaml"
    path.write_text(yaml.safe_dump(TINY))
    return path


def _spec(mission: ObstacleFieldMission, **kw) -> SweepSpec:
    return SweepSpec(mission=mission, camera_scale=0.25, **kw)


def _untimed(record: dict) -> dict:
    return {k: v for k, v in record.items() if k not in TIMING_KEYS}


def _read_jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines()]


# --------------------------------------------------------------------------- seeds and variation


def test_derived_seeds_are_deterministic_distinct_and_non_negative():
    seeds = [derive_seed(7, k) for k in range(100)]
    assert seeds == [derive_seed(7, k) for k in range(100)]
    assert len(set(seeds)) == 100
    assert all(0 <= s < 2**63 for s in seeds)
    assert derive_seed(7, 0) != derive_seed(8, 0)
    assert derive_seed(-1, 0) >= 0


def test_variation_replaces_field_seeds_and_noise_seed_and_sets_the_planner(tiny):
    a, noise_a, rho = vary_mission(tiny, "apf", 5)
    b, noise_b, _ = vary_mission(tiny, "hybrid", 5)
    c, noise_c, _ = vary_mission(tiny, "hybrid", 6)
    assert a.planner.kind is PlannerKind.APF and b.planner.kind is PlannerKind.HYBRID
    # the same run seed gives every planner the same world and noise: a paired comparison
    assert a.world == b.world and noise_a == noise_b
    assert c.world.random_fields[0].seed != b.world.random_fields[0].seed and noise_c != noise_b
    assert b.world.random_fields[0].seed == derive_seed(3, 5)
    assert rho == pytest.approx(4 / 12.0)
    assert tiny.world.random_fields[0].seed == 3  # the input is not touched


def test_density_scale_multiplies_count_or_density():
    counted = ObstacleFieldMission.model_validate(TINY)
    m, _, rho = vary_mission(counted, "hybrid", 0, density_scale=2.5)
    assert m.world.random_fields[0].count == 10 and rho == pytest.approx(10 / 12.0)
    field = {k: v for k, v in TINY["world"]["random_fields"][0].items() if k != "count"} | {"density_per_m2": 0.5}
    dense = ObstacleFieldMission.model_validate(TINY | {"world": TINY["world"] | {"random_fields": [field]}})
    m, _, rho = vary_mission(dense, "hybrid", 0, density_scale=2.0)
    assert m.world.random_fields[0].density_per_m2 == pytest.approx(1.0) and rho == pytest.approx(1.0)


def test_speed_sets_v_max_and_scales_a_max_up_to_the_cap(tiny):
    lim = tiny.planner.limits
    m, _, _ = vary_mission(tiny, "hybrid", 0, v_max_m_s=3.0)
    assert m.planner.limits.v_max_m_s == 3.0
    assert m.planner.limits.a_max_m_s2 == pytest.approx(lim.a_max_m_s2 * 3.0 / lim.v_max_m_s)
    m, _, _ = vary_mission(tiny, "hybrid", 0, v_max_m_s=6.0)
    assert m.planner.limits.a_max_m_s2 == pytest.approx(A_MAX_CAP_M_S2)


def test_a_speed_the_thrust_budget_cannot_hold_is_a_usage_error(tiny):
    # 7 m/s against 1 /s of drag needs 7 m/s^2 of thrust, beyond g tan(35 deg) = 6.87
    with pytest.raises(UsageError, match="v_max_m_s: cruising at 7 m/s") as err:
        vary_mission(tiny, "hybrid", 0, v_max_m_s=7.0)
    # one line that names the option and the field, without pydantic's own report
    msg = str(err.value)
    assert "\n" not in msg and "pydantic" not in msg
    assert msg.startswith("the mission varied by --speeds 7 is invalid: planner.limits.v_max_m_s: ")


def test_a_fast_flight_flies_the_plan_that_was_checked():
    # the default field at 6 m/s, world seed 1: the plan accelerated into the drag and
    # stopped harder than the autopilot can follow (1.9 m behind, then 2.0 m past a
    # checked stop's end); budgeted, the vehicle keeps within a few decimetres of it
    mission = load_mission(ROOT / "missions" / "obstacle_field.yaml")
    m, noise_seed, _ = vary_mission(mission, "hybrid", 1, v_max_m_s=6.0)
    res = fly_lockstep(m, camera_scale=0.5, seed=noise_seed)
    assert res.outcome is FlightOutcome.SUCCESS and res.collisions == 0
    assert res.tracking_max_m < 0.8


def test_mission_without_random_fields_varies_only_the_noise(tiny):
    fixed = ObstacleFieldMission.model_validate(TINY | {"world": {"obstacles": [
        {"kind": "cylinder", "center_xy_W_m": [4.0, 0.0], "radius_m": 0.3, "height_m": 4.0}]}})
    a, noise_a, rho = vary_mission(fixed, "hybrid", 1)
    b, noise_b, _ = vary_mission(fixed, "hybrid", 2)
    assert a.world == b.world == fixed.world and noise_a != noise_b and rho is None
    with pytest.raises(UsageError, match="no random fields"):
        SweepSpec(mission=fixed, seeds=range(2), densities=(0.5, 1.0))


@pytest.mark.parametrize("text", ["", "5:5", "3:1", "a:b", "-1:4", "1:2:3"])
def test_bad_seed_ranges_are_usage_errors(text):
    with pytest.raises(UsageError, match="--seeds"):
        parse_seeds(text)


def test_seed_range_excludes_its_end():
    assert parse_seeds("0:20") == range(20) and parse_seeds("4") == range(4, 5)


def test_unknown_planner_is_a_usage_error(tiny):
    with pytest.raises(UsageError, match="unknown"):
        SweepSpec(mission=tiny, seeds=range(2), planners=("hybrid", "rrt"))


# --------------------------------------------------------------------------- one run


def test_same_seed_gives_the_same_world_and_the_same_record(tiny):
    spec_a, spec_b = _spec(tiny, seeds=range(4, 6), planners=("hybrid",)).runs()
    first, again, other = run_one(spec_a), run_one(spec_a), run_one(spec_b)
    assert first["error"] is None and first["outcome"] in OUTCOMES
    assert _untimed(first) == _untimed(again)
    assert first["world_digest"] != other["world_digest"]
    assert first["obstacles"] == 4 and first["plan_steps"] == first["frames"] > 0
    assert first["plan_time_p99_ms"] >= first["plan_time_mean_ms"] > 0
    if first["outcome"] == "success":
        assert first["time_to_goal_s"] == first["flight_time_s"]
    else:
        assert first["time_to_goal_s"] is None


class _SlowRenderer:
    """A renderer whose image takes render_s of wall time."""

    def __init__(self, camera: CameraModel, render_s: float) -> None:
        self.camera = camera
        self.render_s = render_s

    def render(self, R_WB, p_WB_W, noise=True):
        time.sleep(self.render_s)
        return np.full((self.camera.height_px, self.camera.width_px), 5.0, dtype=np.float32)


class _ReadingPlanner:
    def initial_state(self, vehicle_state, goal):
        return "s0"

    def step(self, state, vehicle_state, frame, queue_end):
        assert frame.depth_m.shape == (frame.camera.height_px, frame.camera.width_px)
        return state, None, ()


def test_plan_time_excludes_rendering_the_lazy_frame_and_the_frame_counts_as_rendered():
    camera = CameraModel.from_config(CameraConfig(width_px=64, height_px=36))
    frame = LazyDepthFrame(_SlowRenderer(camera, 0.2), 1.0, np.eye(3), np.zeros(3), seq=1)
    planner = TimedPlanner(_ReadingPlanner())
    t0 = time.perf_counter()
    planner.step("s0", None, frame, None)
    assert time.perf_counter() - t0 >= 0.2
    assert planner.plan_s[0] < 0.1
    assert frame.rendered  # fly_lockstep's frames_rendered still counts it


# --------------------------------------------------------------------------- aggregates


def _rec(planner, outcome, t=None, clear=0.5, p99=2.0, passable=True, **kw):
    return {"planner": planner, "outcome": outcome, "time_to_goal_s": t, "path_length_m": 10.0 if t else 5.0,
            "mean_speed_m_s": 10.0 / t if t else 0.5, "min_clearance_m": clear, "collisions": int(outcome == "collision"),
            "mode_switches": 2, "plan_time_p99_ms": p99, "plan_time_max_ms": 2 * p99, "passable": passable,
            "density_scale": 1.0, "density_per_m2": 0.3, "v_max_m_s": 1.5, "a_max_m_s2": 2.0, "seed": 0} | kw


def test_aggregate_rates_and_figures_match_hand_counts():
    recs = [_rec("h", "success", 10.0), _rec("h", "success", 20.0, clear=0.1), _rec("h", "collision", clear=-0.05),
            _rec("h", "stuck", passable=False), _rec("h", "timeout", p99=9.0)]
    a = aggregate(recs)
    assert a["runs"] == 5
    assert (a["success_rate"], a["collision_rate"], a["stuck_rate"], a["timeout_rate"]) == (0.4, 0.2, 0.2, 0.2)
    assert sum(a[f"{o}_rate"] for o in OUTCOMES) == pytest.approx(1.0)
    assert a["mean_time_to_goal_s"] == 15.0 and a["median_time_to_goal_s"] == 15.0
    assert a["mean_path_length_m"] == 10.0 and a["min_clearance_m"] == -0.05 and a["collisions"] == 1
    assert a["plan_time_p99_ms"] == 2.0 and a["plan_time_max_ms"] == 18.0
    assert a["passable_rate"] == 0.8 and a["success_rate_passable"] == 0.5


def test_aggregate_of_a_planner_that_never_arrives_has_no_time_to_goal():
    a = aggregate([_rec("a", "stuck"), _rec("a", "stuck")])
    assert a["success_rate"] == 0.0 and a["mean_time_to_goal_s"] is None and a["mean_speed_m_s"] is None
    assert a["success_ci95"][0] == 0.0 and 0.5 < a["success_ci95"][1] < 0.9


def test_wilson_interval_matches_the_textbook_value():
    lo, hi = wilson_interval(19, 20)
    assert lo == pytest.approx(0.7639, abs=1e-3) and hi == pytest.approx(0.9911, abs=1e-3)
    assert wilson_interval(0, 0) is None


def test_summary_groups_by_speed_and_the_table_lists_each_planner_and_speed():
    recs = [_rec("h", "success", 10.0, v_max_m_s=1.0), _rec("h", "stuck", v_max_m_s=3.0),
            _rec("a", "success", 12.0, v_max_m_s=1.0), _rec("a", "success", 9.0, v_max_m_s=3.0)]
    s = summarize(recs)
    assert [r["v_max_m_s"] for r in s["by_speed"]["h"]] == [1.0, 3.0]
    assert [r["success_rate"] for r in s["by_speed"]["h"]] == [1.0, 0.0]
    table = table_markdown(s)
    assert "| h | 2 | 50 %" in table and "| a | 2 | 100 %" in table
    assert "| 3 | 0 % / 0 % / – (n=1) | 100 % / 0 % / 1.11 (n=1) |" in table


# --------------------------------------------------------------------------- the sweep


def test_sweep_command_writes_records_table_plots_and_a_json_last_line(tiny_yaml, tmp_path, capsys):
    out = tmp_path / "sweep"
    code = main(["sweep", str(tiny_yaml), "--seeds", "0:2", "--planner", "hybrid,apf", "--densities", "0.5,1",
                 "--workers", "1", "--camera-scale", "0.25", "--out", str(out), "--json"])
    assert code == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out.strip().splitlines()[-1])
    assert "sweep [" in captured.err and "8/8" in captured.err
    records = _read_jsonl(out / "runs.jsonl")
    assert len(records) == 8
    assert {(r["planner"], r["seed"], r["density_scale"]) for r in records} == {
        (p, s, d) for p in ("hybrid", "apf") for s in (0, 1) for d in (0.5, 1.0)}
    assert {r["obstacles"] for r in records} == {2, 4}
    for planner in ("hybrid", "apf"):
        a = summary["planners"][planner]
        mine = [r for r in records if r["planner"] == planner]
        assert a["runs"] == len(mine) == 4
        assert sum(a[f"{o}_rate"] for o in OUTCOMES) == pytest.approx(1.0)
        for o in OUTCOMES:
            assert a[f"{o}_rate"] == sum(r["outcome"] == o for r in mine) / 4
        arrived = [r["time_to_goal_s"] for r in mine if r["outcome"] == "success"]
        assert a["mean_time_to_goal_s"] == (pytest.approx(np.mean(arrived)) if arrived else None)
        assert [row["density_scale"] for row in summary["by_density"][planner]] == [0.5, 1.0]
    assert json.loads((out / "summary.json").read_text())["planners"] == summary["planners"]
    table = (out / "table.md").read_text()
    assert "| hybrid | 4 |" in table and "| apf | 4 |" in table
    for png in ("time_to_goal.png", "success_vs_density.png"):
        assert (out / png).read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert not (out / "success_vs_speed.png").exists()  # one speed: nothing to plot against


def test_speed_sweep_records_each_speed_and_reports_success_against_it(tiny, tmp_path):
    s = run_sweep(_spec(tiny, seeds=range(1), planners=("hybrid",), speeds_m_s=(1.0, 2.5)), tmp_path)
    assert (tmp_path / "success_vs_speed.png").read_bytes()[:4] == b"\x89PNG"
    rows = s["by_speed"]["hybrid"]
    assert [r["v_max_m_s"] for r in rows] == [1.0, 2.5] and all(r["runs"] == 1 for r in rows)
    recs = _read_jsonl(tmp_path / "runs.jsonl")
    assert [r["a_max_m_s2"] for r in recs] == pytest.approx([2.0 / 1.5, 2.0 * 2.5 / 1.5])
    assert len({r["world_digest"] for r in recs}) == 1  # the same world at every speed


def test_process_pool_gives_the_records_of_the_in_process_run(tiny, tmp_path):
    spec = _spec(tiny, seeds=range(2), planners=("hybrid",))
    run_sweep(spec, tmp_path / "one", workers=1, plots=False)
    run_sweep(spec, tmp_path / "pool", workers=2, plots=False)
    one, pool = (_read_jsonl(tmp_path / d / "runs.jsonl") for d in ("one", "pool"))
    assert [_untimed(r) for r in one] == [_untimed(r) for r in pool]


def test_dask_executor_on_a_local_cluster_gives_the_same_records(tiny, tmp_path):
    import distributed  # in the test extra: the scale-out is tested, not skipped
    spec = _spec(tiny, seeds=range(2), planners=("hybrid",))
    run_sweep(spec, tmp_path / "local", workers=1, plots=False)
    with distributed.LocalCluster(n_workers=1, threads_per_worker=1, processes=False, dashboard_address=None) as cluster:
        s = run_sweep(spec, tmp_path / "dask", executor="dask", scheduler=cluster.scheduler_address, plots=False)
    assert s["planners"]["hybrid"]["runs"] == 2
    local, dask = (_read_jsonl(tmp_path / d / "runs.jsonl") for d in ("local", "dask"))
    assert [_untimed(r) for r in local] == [_untimed(r) for r in dask]


def test_dask_executor_without_dask_installed_is_a_one_line_error(tiny_yaml, tmp_path, capsys, monkeypatch):
    monkeypatch.setitem(sys.modules, "distributed", None)  # import distributed -> ImportError
    code = main(["sweep", str(tiny_yaml), "--seeds", "0:2", "--executor", "dask", "--out", str(tmp_path)])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert err[0].startswith("depthpilot: --executor dask needs Dask distributed") and "pip install" in err[0]
    assert not (tmp_path / "runs.jsonl").exists()


def test_sweep_rejects_a_mission_that_is_not_an_obstacle_field(tmp_path, capsys):
    code = main(["sweep", "missions/figure_eight.yaml", "--seeds", "0:2", "--out", str(tmp_path)])
    assert code == 2 and "obstacle_field" in capsys.readouterr().err


def test_default_mission_sweep_varies_the_dense_field():
    m = load_mission("missions/obstacle_field.yaml")
    runs = SweepSpec(mission=m, seeds=range(3), planners=("hybrid",)).runs()
    seeds = [r.mission["world"]["random_fields"][0]["seed"] for r in runs]
    assert len(set(seeds)) == 3 and math.isclose(runs[0].density_per_m2, 40 / 140)


def test_paired_comparison_matches_runs_by_seed_and_times_only_common_successes():
    recs = [_rec("h", "success", 10.0, seed=0), _rec("h", "success", 30.0, seed=1), _rec("h", "stuck", seed=2),
            _rec("a", "success", 14.0, seed=0), _rec("a", "stuck", seed=1), _rec("a", "success", 9.0, seed=2)]
    c = summarize(recs)["paired"]["h vs a"]
    assert (c["pairs"], c["both_success"], c["only_h"], c["only_a"]) == (3, 1, 1, 1)
    assert c["mean_time_to_goal_s"] == {"h": 10.0, "a": 14.0}
    assert "- h vs a: both arrive in 1 of 3" in table_markdown(summarize(recs))


def test_an_earlier_sweep_is_replaced_only_with_overwrite(tiny, tmp_path) -> None:
    spec = _spec(tiny, seeds=range(1), planners=("hybrid",))
    out = tmp_path / "s"
    run_sweep(spec, out, workers=1, plots=False)
    before = (out / "runs.jsonl").read_text()
    with pytest.raises(UsageError, match=r"holds an earlier sweep \(runs.jsonl, summary.json, table.md\); give another directory, or --overwrite"):
        run_sweep(spec, out, workers=1, plots=False)
    assert (out / "runs.jsonl").read_text() == before
    run_sweep(spec, out, workers=1, plots=False, overwrite=True)


def test_a_sweep_that_flies_nothing_touches_no_earlier_sweep_and_makes_no_directory(tiny, tmp_path) -> None:
    spec = _spec(tiny, seeds=range(1), planners=("hybrid",))
    out = tmp_path / "s"
    run_sweep(spec, out, workers=1, plots=True)
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    # a varied mission that is invalid (refused before --out is touched) ...
    fast = _spec(tiny, seeds=range(1), planners=("hybrid",), speeds_m_s=(100.0,))
    with pytest.raises(UsageError, match="the mission varied by --speeds 100 is invalid"):
        run_sweep(fast, out, workers=1, overwrite=True)
    with pytest.raises(UsageError, match="the mission varied by --speeds 100 is invalid"):
        run_sweep(fast, tmp_path / "new", workers=1)
    # ... a Dask scheduler address without a port (refused up front) ...
    for address in ("foo", "tcp://:8786"):
        with pytest.raises(UsageError, match=re.escape(f"--scheduler {address}: not a Dask scheduler address")):
            run_sweep(spec, out, workers=1, executor="dask", scheduler=address, overwrite=True)
    # ... and one that is not there (refused when the sweep connects, in 20 s, before
    # its first record)
    with pytest.raises(UsageError, match=re.escape("--scheduler tcp://127.0.0.1:1: cannot reach the Dask scheduler")):
        run_sweep(spec, out, workers=1, executor="dask", scheduler="tcp://127.0.0.1:1", overwrite=True)
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    assert not (tmp_path / "new").exists()


def test_the_directories_a_sweep_made_go_again_when_it_flies_nothing(tiny, tmp_path, monkeypatch) -> None:
    import app.eval.sweep as sweep_module

    def unreachable(specs, workers):
        raise UsageError("the executor is gone")
        yield  # (a generator, as the executors are)

    monkeypatch.setattr(sweep_module, "_map_process", unreachable)
    spec = _spec(tiny, seeds=range(1), planners=("hybrid",))
    with pytest.raises(UsageError, match="the executor is gone"):
        run_sweep(spec, tmp_path / "a" / "b", workers=2)
    assert list(tmp_path.iterdir()) == []
    # one that was there stays, empty or not
    (tmp_path / "kept").mkdir()
    with pytest.raises(UsageError, match="the executor is gone"):
        run_sweep(spec, tmp_path / "kept" / "c", workers=2)
    assert [p.name for p in tmp_path.iterdir()] == ["kept"] and not any((tmp_path / "kept").iterdir())


def test_an_empty_output_name_and_a_worker_count_no_machine_runs_are_refused(tiny, tmp_path, monkeypatch) -> None:
    spec = _spec(tiny, seeds=range(1), planners=("hybrid",))
    monkeypatch.chdir(tmp_path)
    with pytest.raises(UsageError, match="--out: the directory's name is empty"):
        run_sweep(spec, "", workers=1)
    with pytest.raises(UsageError, match=r"--workers: 100000 is more than 8 a CPU"):
        run_sweep(spec, tmp_path / "s", workers=100_000)
    assert list(tmp_path.iterdir()) == []


def test_a_directory_that_cannot_take_the_records_is_refused_before_any_run(tiny, tmp_path) -> None:
    out = tmp_path / "s"
    (out / "runs.jsonl").mkdir(parents=True)
    with pytest.raises(UsageError, match="cannot write runs.jsonl"):
        run_sweep(_spec(tiny, seeds=range(1), planners=("hybrid",)), out, workers=1, plots=False, overwrite=True)


@pytest.mark.parametrize(
    "kw, message",
    [
        (dict(planners=("hybrid", "hybrid")), "--planner: hybrid given twice"),
        (dict(seeds=range(0, 10**9)), "--seeds 0:1000000000 makes 2,000,000,000 runs; a sweep flies at most 1,000,000"),
        (dict(camera_scale=0.02), "renders the 640x360 camera at 13x7, under 16 px a side"),
        (dict(speeds_m_s=(2.0, 3.0, 2.0)), "--speeds: 2 given twice"),
        (dict(densities=(1.0, 1.0)), "--densities: 1 given twice"),
        (dict(timeout_s=math.inf), "--timeout: must be a finite number > 0 s, got inf"),
    ],
)
def test_a_sweep_that_cannot_be_flown_is_refused_up_front(kw, message) -> None:
    mission = load_mission("missions/obstacle_field.yaml")
    with pytest.raises(UsageError, match=re.escape(message)):
        SweepSpec(mission=mission, **{"seeds": range(1), "camera_scale": 0.5, **kw})


def _children(pid: int) -> set[int]:
    """The live processes whose parent is ``pid`` (Linux /proc)."""
    out = set()
    for stat in Path("/proc").glob("[0-9]*/stat"):
        try:
            fields = stat.read_text().rsplit(")", 1)[1].split()
        except OSError:
            continue
        if int(fields[1]) == pid and fields[0] != "Z":
            out.add(int(stat.parent.name))
    return out


def _alive(pid: int) -> bool:
    try:
        return Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return False


@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads the process table from /proc")
def test_a_terminated_sweep_keeps_its_records_and_leaves_no_worker_running(tiny_yaml, tmp_path):
    import signal
    import subprocess

    out = tmp_path / "out"
    cmd = [sys.executable, "-m", "app", "sweep", str(tiny_yaml), "--seeds", "0:40", "--planner", "hybrid"]
    cmd += ["--workers", "2", "--camera-scale", "0.25", "--no-plots", "--out", str(out)]
    # stderr to a file: a worker left running would hold a pipe open
    log = tmp_path / "stderr.txt"
    workers: set[int] = set()
    with log.open("w") as err_file:
        proc = subprocess.Popen(cmd, cwd=ROOT, stdout=subprocess.DEVNULL, stderr=err_file)
        try:
            jsonl = out / "runs.jsonl"
            deadline = time.monotonic() + 300.0
            while not (jsonl.exists() and jsonl.read_text().count("\n") >= 1):
                assert proc.poll() is None, log.read_text()
                assert time.monotonic() < deadline, "no run finished in 300 s"
                time.sleep(0.2)
            workers = _children(proc.pid)
            assert workers  # the pool's processes (and its resource tracker)
            proc.send_signal(signal.SIGTERM)
            rc = proc.wait(timeout=120)
            deadline = time.monotonic() + 30.0
            while any(_alive(p) for p in workers) and time.monotonic() < deadline:
                time.sleep(0.2)
            left = [p for p in workers if _alive(p)]
        finally:
            if proc.poll() is None:
                proc.kill()
            for p in workers:
                if _alive(p):
                    os.kill(p, signal.SIGKILL)
    assert rc == 130 and "interrupted" in log.read_text()
    assert not left, f"worker processes {left} still running after the sweep ended"
    # what was flown before the stop is kept, one whole record a line
    records = _read_jsonl(out / "runs.jsonl")
    assert 1 <= len(records) < 40 and all(r["planner"] == "hybrid" for r in records)
