"""Each mission flown by ``depthpilot run`` through the real mavsdk library against the
built-in fake PX4 process, exactly as against PX4 SITL (the simulator runs as its own
process on free ports; depth comes over ZMQ)."""

from __future__ import annotations

import json
import os
import socket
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


def _simulators_of(run_dir: Path) -> list[int]:
    """Live processes of the built-in simulator that writes its status into ``run_dir`` (Linux /proc)."""
    mark = str(run_dir / "sim_status.json").encode()
    out = []
    for cmdline in Path("/proc").glob("[0-9]*/cmdline"):
        try:
            parts = cmdline.read_bytes().split(b"\0")
            state = (cmdline.parent / "stat").read_text().rsplit(")", 1)[1].split()[0]
        except OSError:
            continue
        if b"app.sim" in parts and mark in parts and state != "Z":
            out.append(int(cmdline.parent.name))
    return out


def _sigterms_in_the_air(run_dir: Path, gaps_s: tuple[float, ...]) -> tuple[subprocess.Popen[str], str, str, list[int]]:
    """Fly the figure eight; once armed, SIGTERM it after each of ``gaps_s``.

    (the process, its stdout, its stderr, the simulators still running 15 s after it ended)
    """
    import signal
    import time

    proc = subprocess.Popen(
        [sys.executable, "-m", "app", "run", str(ROOT / "missions" / "figure_eight.yaml"), "--json",
         "--boot-delay", "1", "--log", str(run_dir)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, cwd=ROOT,
    )
    try:
        # in the air: the log holds telemetry with the vehicle armed
        deadline = time.monotonic() + 120.0
        log = run_dir / "log.jsonl"
        while time.monotonic() < deadline and proc.poll() is None:
            if log.exists() and '"armed":true' in log.read_text():
                break
            time.sleep(0.2)
        assert proc.poll() is None and _simulators_of(run_dir), "the run did not get into the air"
        for gap_s in gaps_s:
            time.sleep(gap_s)
            proc.send_signal(signal.SIGTERM)
        out, err = proc.communicate(timeout=120)
        deadline = time.monotonic() + 15.0
        while _simulators_of(run_dir) and time.monotonic() < deadline:
            time.sleep(0.2)
        return proc, out, err, _simulators_of(run_dir)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.communicate()
        for pid in _simulators_of(run_dir):
            os.kill(pid, signal.SIGKILL)


@pytest.mark.skipif(not Path("/proc/self/cmdline").exists(), reason="reads the process table from /proc")
def test_sigterm_in_flight_lands_and_stops_the_simulator_as_ctrl_c_does(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    proc, out, err, left = _sigterms_in_the_air(run_dir, (0.0,))
    assert not left, f"the simulator {left} still runs after the run ended"
    result = json.loads([line for line in out.splitlines() if line.startswith("{")][-1])
    assert proc.returncode == 1 and result["outcome"] == "aborted" and result["error"] == "interrupted", err[-2000:]
    assert "safe stop: landing" in err
    assert json.loads((run_dir / "result.json").read_text())["outcome"] == "aborted"


@pytest.mark.skipif(not Path("/proc/self/cmdline").exists(), reason="reads the process table from /proc")
def test_a_second_sigterm_interrupts_the_safe_stop_as_a_second_ctrl_c_does(tmp_path: Path) -> None:
    run_dir = tmp_path / "run"
    # the second half a second into the safe stop (its landing takes seconds)
    proc, out, err, left = _sigterms_in_the_air(run_dir, (0.0, 0.5))
    assert not left, f"the simulator {left} still runs after the run ended"
    assert proc.returncode == 130 and err.strip().splitlines()[-1] == "depthpilot: interrupted", err[-2000:]
    assert "Traceback" not in err and out == ""
    # the log is whole, every line a record
    assert all(json.loads(line)["type"] for line in (run_dir / "log.jsonl").read_text().splitlines())


def test_a_run_that_never_hears_the_autopilot_keeps_no_run_directory(tmp_path: Path) -> None:
    # nothing answers on the port: the link times out (20 s), nothing is flown, and
    # the same --log can be given again
    with socket.socket(socket.AF_INET, socket.SOCK_DGRAM) as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    run_dir = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "app", "run", str(ROOT / "missions" / "figure_eight.yaml"), "--json",
         "--connect", f"udpin://127.0.0.1:{port}", "--log", str(run_dir)],
        capture_output=True, text=True, timeout=120, cwd=ROOT,
    )
    result = json.loads([line for line in proc.stdout.splitlines() if line.startswith("{")][-1])
    assert proc.returncode == 1 and result["outcome"] == "error"
    assert result["error"].startswith(f"no autopilot heard on udpin://127.0.0.1:{port}") and result["log_dir"] is None
    assert not run_dir.exists()
