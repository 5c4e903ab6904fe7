"""Each mission flown by ``depthpilot run`` through the real mavsdk library against the
built-in fake PX4 process, exactly as against PX4 SITL (the simulator runs as its own
process on free ports; depth comes over ZMQ)."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]

pytestmark = pytest.mark.integration


def run_mission(mission: Path, tmp_path: Path, *extra: str, timeout_s: float = 240.0) -> tuple[int, dict, str]:
    """Run ``depthpilot run MISSION --json`` and return (exit code, result, stderr)."""
    proc = subprocess.run(
        [sys.executable, "-m", "app", "run", str(mission), "--json", "--boot-delay", "1",
         "--log", str(tmp_path / "run"), *extra],
        capture_output=True,
        text=True,
        timeout=timeout_s,
        cwd=ROOT,
    )
    lines = [line for line in proc.stdout.splitlines() if line.startswith("{")]
    assert lines, f"no JSON result; stderr:\n{proc.stderr[-3000:]}"
    return proc.returncode, json.loads(lines[-1]), proc.stderr


def test_figure_eight_is_tracked_with_compensation(tmp_path: Path) -> None:
    # one shorter lap of the shipped mission's eight keeps the test short
    text = (ROOT / "missions" / "figure_eight.yaml").read_text()
    text = text.replace("laps: 2", "laps: 1")
    mission = tmp_path / "figure_eight.yaml"
    mission.write_text(text)
    code, result, err = run_mission(mission, tmp_path)
    assert result["outcome"] == "success", err[-3000:]
    assert code == 0
    assert result["mission"] == "figure_eight"
    # the bar; the raw reference flies at about 0.6 m
    assert result["tracking_rmse_m"] <= 0.25
    assert result["collisions"] == 0
    assert result["path_length_m"] > 18.0  # one lap of a 6 x 3 m eight is about 19.6 m
    log = (tmp_path / "run" / "log.jsonl").read_text().splitlines()
    kinds = {json.loads(line)["type"] for line in log}
    assert {"setpoint", "telemetry", "trajectory", "event"} <= kinds
    # the setpoints went out from the streamer's own thread, at real-time priority
    # where this machine allows it, and the result says which
    path = result["health"]["setpoint_path"]
    assert path["streamer_in_thread"] and path["priority"] == 10
    if path["refused"] is None:
        assert path["streamer_realtime"] and path["link_realtime"]
    else:
        assert not (path["streamer_realtime"] and path["link_realtime"])


@pytest.mark.parametrize("planner_in", ["thread", "process"])
def test_square_gates_passes_every_gate_without_touching_a_frame(tmp_path: Path, planner_in: str) -> None:
    # the gate detector sees every depth frame: in its own process, over the pipe
    code, result, err = run_mission(ROOT / "missions" / "square_gates.yaml", tmp_path, "--planner-in", planner_in)
    assert result["outcome"] == "success", err[-3000:]
    assert code == 0
    assert result["planner_in"] == planner_in
    assert result["gates_passed"] == result["gates_total"] == 3
    assert result["collisions"] == 0
    assert result["min_clearance_m"] > 0.0


def test_obstacle_field_reaches_the_goal_plane_without_collision(tmp_path: Path) -> None:
    # time-shared, as where no real-time priority is granted
    code, result, err = run_mission(ROOT / "missions" / "obstacle_field.yaml", tmp_path, "--realtime-priority", "0")
    assert result["outcome"] == "success", err[-3000:]
    assert code == 0
    assert result["collisions"] == 0
    assert result["mode_switches"] >= 1  # the straight line collides: it had to escape
    path = result["health"]["setpoint_path"]
    assert path["streamer_in_thread"] and path["priority"] is None
    assert not path["streamer_realtime"] and not path["link_realtime"]
    # the startup heap (numpy, scipy, MAVSDK, the compiled loops) was frozen before
    # the flight: a full pass, if one ran, visited only what was made since (over
    # the whole heap one takes 130 ms and more)
    gc_run = result["collector"]
    assert gc_run["frozen_objects"] > 100_000
    assert len(gc_run["passes"]) == len(gc_run["longest_ms"]) == 3
    assert gc_run["passes"][2] == 0 or gc_run["longest_ms"][2] < 50.0


def test_a_bad_mission_file_flies_nothing_and_exits_2(tmp_path: Path) -> None:
    bad = tmp_path / "bad.yaml"
    bad.write_text("mission: obstacle_field\nplanner:\n  t_h_s: 0.5\n  t_safety_s: 0.6\n")
    proc = subprocess.run(
        [sys.executable, "-m", "app", "run", str(bad), "--json"],
        capture_output=True, text=True, timeout=60, cwd=ROOT,
    )
    assert proc.returncode == 2
    assert proc.stderr.strip().splitlines() == [f"depthpilot: {bad}:4 planner.t_safety_s: must be < t_h_s"]
    assert proc.stdout == ""
