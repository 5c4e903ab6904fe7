"""``depthpilot bench``: options are checked before anything runs."""

from __future__ import annotations

import numpy as np
import pytest

from app.cli import main


@pytest.mark.parametrize(
    "argv, message",
    [
        (["bench", "planner", "--spin-ms", "2"], "--spin-ms applies to 'bench stream' only"),
        (["bench", "stream", "--spin-ms", "50"], "--spin-ms must be between 0 and 20 ms"),
        (["bench", "stream", "--spin-ms", "-1"], "--spin-ms must be between 0 and 20 ms"),
        (["bench", "stream", "--spin-ms", "nan"], "--spin-ms must be between 0 and 20 ms"),
        (["bench", "planner", "--planner-in", "process"], "--planner-in applies to 'bench stream' only"),
        (["bench", "planner", "--streamer-in", "loop"], "--streamer-in applies to 'bench stream' only"),
        (["bench", "stream", "--realtime-priority", "120"], "--realtime-priority must be 0 (off) or 1-99"),
        (["bench", "stream", "--spin-ms", "1"], "--spin-ms applies to the event-loop streamer"),
        (["bench", "stream", "--streamer-in", "loop", "--realtime-priority", "5"], "not --streamer-in loop"),
        (["run", "missions/obstacle_field.yaml", "--realtime-priority", "-3"], "--realtime-priority must be 0 (off) or 1-99"),
    ],
)
def test_a_bad_bench_or_priority_option_is_a_usage_error(argv: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(argv) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize(
    "choice, cpus, placed",
    [("auto", 2, "thread"), ("auto", 4, "process"), ("auto", 8, "process"), ("thread", 8, "thread"), ("process", 1, "process")],
)
def test_the_planner_runs_in_a_process_only_with_cores_to_spare(choice: str, cpus: int, placed: str) -> None:
    from app.launch import planner_placement

    assert planner_placement(choice, cpus) == placed


def test_an_unknown_planner_placement_is_a_usage_error() -> None:
    from app.errors import UsageError
    from app.launch import planner_placement

    with pytest.raises(UsageError, match="auto, process or thread"):
        planner_placement("gpu", 8)


def test_distinct_setpoints_drops_only_a_close_identical_copy() -> None:
    import numpy as np

    from app.bench.stream import distinct_setpoints

    t = np.array([0.0, 0.02, 0.02004, 0.04, 0.06, 0.11])
    sp = np.array([[0.0], [1.0], [1.0], [1.0], [2.0], [2.0]])
    # the copy 40 us behind its twin goes; the same content a period later (a hold) and
    # MAVSDK's 50 ms re-send of a stale setpoint stay
    assert distinct_setpoints(t, sp).tolist() == [True, True, False, True, True, True]
    assert distinct_setpoints(t, np.array([[0.0], [1.0], [1.5], [1.0], [2.0], [2.0]])).all()


def test_the_planner_benchmark_times_escaping_and_free_cycles_of_each_planner() -> None:
    import math

    from app.bench.planner import run

    out = run(quick=True)
    assert out["cycles"] == 2 * 2 * 20 and out["frame_px"] == [640, 360]
    # the blocked scenes make the hybrid planner switch to ESCAPE and still queue a patch
    assert out["escape_cycle_fraction"] == 0.5 and out["patch_fraction"] == 1.0
    for key in ("plan_cycle_p50_ms", "plan_cycle_p99_ms", "plan_free_cycle_p99_ms", "plan_escape_cycle_p99_ms", "apf_cycle_p99_ms", "route_p50_ms"):
        assert math.isfinite(out[key]) and out[key] > 0.0, key
    assert out["plan_cycle_p50_ms"] <= out["plan_cycle_p99_ms"] <= out["plan_cycle_max_ms"]
    assert out["route_direct"] is False  # the blocked scenes' returns are in the way
    # a 6 s flight of the dense field: frames read and planned, others skipped
    assert out["flight_outcomes"] == ["timeout"]
    assert out["flight_cycles"] > 10 and out["flight_steps_without_frame"] > 0
    assert 0.0 < out["flight_plan_cycle_p50_ms"] <= out["flight_plan_cycle_p99_ms"] <= out["flight_plan_cycle_max_ms"]
    assert out["flight_plan_cycle_with_prepare_p99_ms"] > out["flight_plan_cycle_p99_ms"] * 0.999
    assert out["flight_frame_prepare_p50_ms"] > 0.0


def test_the_planner_benchmark_flies_the_obstacle_field_missions_dense_field() -> None:
    from app.bench.planner import dense_mission
    from app.config import load_mission

    shipped = load_mission("missions/obstacle_field.yaml").model_dump()
    built = dense_mission(7, timeout_s=shipped["timeout_s"]).model_dump()
    assert built == shipped


def test_the_flight_timer_leaves_out_render_and_preparation_and_counts_only_frames_read() -> None:
    import time

    from app.bench.planner import _FlightTimer
    from app.config import CameraConfig
    from app.perception.camera import CameraModel
    from app.sim.lockstep import LazyDepthFrame

    camera = CameraModel.from_config(CameraConfig(width_px=64, height_px=36))

    class Renderer:
        def __init__(self) -> None:
            self.camera = camera

        def render(self, R_WB, p_W, noise=True):
            time.sleep(0.05)
            return np.full((36, 64), 5.0, dtype=np.float32)

    class Checker:
        def prepare(self, frame):
            frame.depth_m  # the render happens here, as in the collision checker
            time.sleep(0.05)

    class Planner:
        checker = Checker()

        def step(self, state, vehicle_state, frame, queue_end):
            if state == "read":
                self.checker.prepare(frame)
                time.sleep(0.02)
            return state, None, ()

    timer = _FlightTimer(Planner())
    timer.step("read", None, LazyDepthFrame(Renderer(), 1.0, np.eye(3), np.zeros(3), seq=1), None)
    timer.step("skip", None, LazyDepthFrame(Renderer(), 1.1, np.eye(3), np.zeros(3), seq=2), None)
    assert timer.skipped == 1 and len(timer.cycle_s) == len(timer.prepare_s) == 1
    assert 0.02 <= timer.cycle_s[0] < 0.045  # neither the 50 ms render nor the 50 ms preparation
    assert 0.05 <= timer.prepare_s[0] < 0.095  # the preparation without the render


def test_the_stream_benchmark_refuses_a_priority_for_the_event_loop_streamer() -> None:
    from app.bench.stream import run
    from app.errors import DepthpilotError

    with pytest.raises(DepthpilotError, match="streamer thread's"):
        run(quick=True, streamer_in="loop", realtime_priority=10)


@pytest.mark.parametrize(
    "depth, message",
    [
        ("bogus:1", "expected tcp://HOST:PORT or replay:FILE"),
        ("tcp://127.0.0.1:99999", "expected tcp://HOST:PORT or replay:FILE"),
        ("replay:/nonexistent/depth.rec", "not found"),
        ("replay:", "no file named (replay:FILE)"),
        ("replay:/tmp", "'/tmp' is a directory, not a recording"),
    ],
)
def test_a_bad_depth_source_is_refused_before_a_simulator_starts(depth: str, message: str, tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    run_dir = tmp_path / "run"
    assert main(["run", "missions/obstacle_field.yaml", "--depth", depth, "--log", str(run_dir)]) == 2
    err = capsys.readouterr().err
    assert message in err and "starting the built-in simulator" not in err
    assert not run_dir.exists()


@pytest.mark.parametrize("content, message", [(b"not a recording", "bad magic"), (b"", "bad magic")])
def test_a_replay_that_is_not_a_depth_recording_is_refused_before_a_simulator_starts(content: bytes, message: str, tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = tmp_path / "depth.rec"
    rec.write_bytes(content)
    run_dir = tmp_path / "run"
    assert main(["run", "missions/obstacle_field.yaml", "--depth", f"replay:{rec}", "--log", str(run_dir)]) == 2
    err = capsys.readouterr().err
    assert message in err and "starting the built-in simulator" not in err
    assert not run_dir.exists()


def test_recording_a_replayed_depth_source_is_refused_before_a_simulator_starts(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    rec = tmp_path / "depth.rec"
    rec.write_bytes(b"")
    assert main(["run", "missions/obstacle_field.yaml", "--depth", f"replay:{rec}", "--record", "--log", str(tmp_path / "run")]) == 2
    assert "cannot record a replayed depth source" in capsys.readouterr().err
    assert not (tmp_path / "run").exists()


@pytest.mark.parametrize(
    "url",
    ["foo://bar", "udpin://:14540", "udpin://0.0.0.0", "udpin://0.0.0.0:99999", "udpin://0.0.0.0:abc", "tcpout://host:0", "serial://ttyUSB0", "serial:///dev/ttyUSB0:fast", "0.0.0.0:14540"],
)
def test_a_bad_vehicle_url_is_refused_before_anything_starts(url: str, tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    run_dir = tmp_path / "run"
    assert main(["run", "missions/figure_eight.yaml", "--connect", url, "--log", str(run_dir)]) == 2
    err = capsys.readouterr().err
    assert "--connect" in err and "expected udpin://HOST:PORT" in err
    assert not run_dir.exists()


@pytest.mark.parametrize(
    "url",
    ["udpin://0.0.0.0:14540", "udpout://127.0.0.1:14580", "tcpin://0.0.0.0:5760", "tcpout://px4.local:5760", "udp://:14540", "tcp://127.0.0.1:5760", "serial:///dev/ttyACM0:921600", "serial_flowcontrol:///dev/ttyUSB0", "serial://COM3:57600"],
)
def test_the_vehicle_url_forms_mavsdk_parses_pass_the_check(url: str) -> None:
    from app.runtime.vehicle import check_connection_url

    check_connection_url(url)


def test_an_obstacle_mission_on_a_vehicle_without_a_depth_source_is_refused_before_anything_starts(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    run_dir = tmp_path / "run"
    assert main(["run", "missions/obstacle_field.yaml", "--connect", "udpin://0.0.0.0:14540", "--log", str(run_dir)]) == 2
    assert "needs a depth source" in capsys.readouterr().err
    assert not run_dir.exists()


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--fault", "bogus"], "--fault 'bogus': unknown fault"),
        (["--boot-delay", "nan"], "--boot-delay must be 0 to 600 s"),
        (["--boot-delay", "-5"], "--boot-delay must be 0 to 600 s"),
        (["--connect", "udpin://0.0.0.0:14540", "--boot-delay", "3"], "--boot-delay applies to the built-in simulator only"),
        (["--keys", "/nonexistent-keys"], "--keys /nonexistent-keys: CURVE key file /nonexistent-keys/server.key_secret not found"),
        (["--world", "missions/obstacle_field.yaml"], "mission: a mission file, not a world file"),
    ],
)
def test_bad_run_options_are_refused_before_the_simulator_starts(extra: list[str], message: str, tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    run_dir = tmp_path / "run"
    assert main(["run", "missions/figure_eight.yaml", *extra, "--log", str(run_dir)]) == 2
    err = capsys.readouterr().err
    assert message in err and "starting the built-in simulator" not in err
    assert not run_dir.exists()


def test_a_run_directory_holding_other_files_is_refused_and_left_as_it_was(tmp_path, capsys: pytest.CaptureFixture[str]) -> None:
    run_dir = tmp_path / "run"
    run_dir.mkdir()
    (run_dir / "run.json").write_text("important\n")
    assert main(["run", "missions/figure_eight.yaml", "--log", str(run_dir)]) == 2
    err = capsys.readouterr().err
    assert "is not empty; a run directory must be new or empty" in err and "starting the built-in simulator" not in err
    assert (run_dir / "run.json").read_text() == "important\n" and len(list(run_dir.iterdir())) == 1
    assert main(["run", "missions/figure_eight.yaml", "--log", ""]) == 2
    assert "--log: the run directory's name is empty" in capsys.readouterr().err


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--seed", "-1"], "--seed must be >= 0"),
        (["--boot-delay", "inf"], "--boot-delay must be 0 to 600 s"),
        (["--mavlink", "udpout://127.0.0.1:0"], "port 0 is no port"),
        (["--status", "/nonexistent-dir/s.json"], "is not a directory"),
        (["--param", "MPC_XY_P=1", "--param", "MPC_XY_P=2"], "--param MPC_XY_P: given twice (1, then 2)"),
        (["--depth", "tcp://127.0.0.1:5601"], "--depth with --no-camera: there is no camera"),
        (["--depth", ""], "--depth: the address is empty"),
        # the status is renamed over its path: never over a device
        (["--status", "/dev/null"], "--status /dev/null: exists and is not a regular file"),
    ],
)
def test_bad_sim_options_are_one_line(extra: list[str], message: str, capsys: pytest.CaptureFixture[str]) -> None:
    assert main(["sim", "--no-camera", *extra]) == 2
    assert message in capsys.readouterr().err


@pytest.mark.parametrize(
    "extra, flags",
    [
        (["--param", "MPC_XY_P=1"], "--param applies"),
        (["--fault", "loss=0.5", "--boot-delay", "3"], "--fault, --boot-delay apply"),
        (["--no-camera"], "--no-camera applies"),
    ],
)
def test_the_camera_alone_refuses_what_only_the_full_simulator_does(extra, flags, capsys) -> None:
    assert main(["sim", "camera", "--world", "missions/obstacle_field.yaml", *extra]) == 2
    assert capsys.readouterr().err.strip() == (
        f"depthpilot: depthpilot sim camera: {flags} to the full simulator only (the camera follows a real autopilot)"
    )


def test_sim_status_replaces_an_earlier_status_but_no_other_file(tmp_path, capsys) -> None:
    from app.sim.server import _check_status_path

    other = tmp_path / "notes.json"
    other.write_text("my notes\n")
    assert main(["sim", "--no-camera", "--status", str(other)]) == 2
    assert "exists and is not a simulator status; give a new file" in capsys.readouterr().err
    assert other.read_text() == "my notes\n"
    earlier = tmp_path / "status.json"
    earlier.write_text('{"running": false, "min_clearance_m": 0.4, "collisions": 0}')
    _check_status_path(earlier)  # (the simulator's own: replaced)
    _check_status_path(tmp_path / "new.json")
