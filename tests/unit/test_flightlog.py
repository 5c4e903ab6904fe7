"""Flight log: writer/reader round trip, damaged logs, plots, the `plot` command."""

from __future__ import annotations

import json

import numpy as np
import pytest

from app.cli import main
from app.config import load_mission
from app.errors import FlightLogError
from app.flightlog import FlightLogWriter, read_run
from app.flightlog.plot import plot_run
from app.planning.trajectory import Trajectory
from app.state import FlightMode, VehicleState


def _write(run_dir, n=50):
    cfg = load_mission("missions/obstacle_field.yaml")
    header = {"mission": cfg.model_dump(mode="json", exclude={"world"}), "world": cfg.world}
    with FlightLogWriter(run_dir, header, flush_every=7) as w:
        for k in range(n):
            t = 0.1 * k
            p = np.array([0.2 * k, np.sin(t), 1.5])
            w.telemetry(VehicleState(stamp_s=t, p_W=p, v_W=np.array([2.0, 0.0, 0.0]), armed=True, flight_mode=FlightMode.OFFBOARD))
            w.setpoint(t, p + [0.1, 0.0, 0.0], [2.0, 0.0, 0.0], [0.0, 0.0, 0.0], 0.0)
            if k % 10 == 0:
                tr = Trajectory(t + 0.02 * np.arange(5), np.tile(p, (5, 1)), np.zeros((5, 3)), np.zeros((5, 3)), np.zeros(5))
                w.trajectory(t, tr, kind="patch", mode="goal")
        w.mode_switch(1.0, "goal", "escape", delta_v=0.5)
        w.event(0.0, "phase", **{"from": "preflight", "to": "takeoff"})
        w.event(2.0, "phase", **{"from": "takeoff", "to": "running"})
        w.collision_check(1.0, [1.0, 0.0, 1.5], "collision", mode="goal")
    return cfg


def test_written_records_read_back_with_their_values(tmp_path):
    _write(tmp_path / "run")
    log = read_run(tmp_path / "run")
    assert log.header["format"] == "depthpilot.flightlog.v1"
    assert log.header["mission"]["mission"] == "obstacle_field"
    assert len(log.telemetry) == 50 and len(log.setpoints) == 50
    np.testing.assert_allclose(log.telemetry.p_W[10], [2.0, np.sin(1.0), 1.5], atol=1e-5)
    np.testing.assert_allclose(log.setpoints.p_W[:, 0] - log.telemetry.p_W[:, 0], 0.1, atol=1e-5)
    assert len(log.of("trajectory")) == 5
    assert log.of("mode_switch")[0]["target"] == "escape"
    assert log.of("telemetry")[0]["flight_mode"] == "offboard"
    assert [r["data"]["to"] for r in log.events("phase")] == ["takeoff", "running"]
    assert log.truncated_lines == 0


def test_every_line_is_one_json_object_with_t_s_and_type(tmp_path):
    _write(tmp_path / "run")
    for line in (tmp_path / "run" / "log.jsonl").read_text().splitlines():
        rec = json.loads(line)
        assert isinstance(rec["t_s"], float | int) and isinstance(rec["type"], str)


def test_a_truncated_last_line_is_skipped_and_counted(tmp_path):
    _write(tmp_path / "run")
    with open(tmp_path / "run" / "log.jsonl", "a") as f:
        f.write('{"t_s": 9.0, "type": "telem')
    log = read_run(tmp_path / "run")
    assert log.truncated_lines == 1 and len(log.telemetry) == 50


def test_a_malformed_line_in_the_middle_names_its_line(tmp_path):
    _write(tmp_path / "run", n=3)
    path = tmp_path / "run" / "log.jsonl"
    lines = path.read_text().splitlines(keepends=True)
    lines.insert(2, "not json\n")
    path.write_text("".join(lines))
    with pytest.raises(FlightLogError, match=r"log.jsonl:3: not a JSON record"):
        read_run(tmp_path / "run")


def test_writer_refuses_to_overwrite_a_log_and_to_write_after_close(tmp_path):
    _write(tmp_path / "run", n=2)
    with pytest.raises(FlightLogError, match="already holds"):
        FlightLogWriter(tmp_path / "run", {})
    w = FlightLogWriter(tmp_path / "other", {})
    w.close()
    w.close()
    with pytest.raises(FlightLogError, match="closed"):
        w.event(0.0, "late")


def test_non_finite_values_become_null_and_unknown_types_are_rejected(tmp_path):
    with FlightLogWriter(tmp_path / "run", {}) as w:
        w.event(0.0, "x", value=float("nan"))
        with pytest.raises(FlightLogError, match="cannot log"):
            w.event(0.0, "x", value=object())
    assert read_run(tmp_path / "run").events("x")[0]["data"]["value"] is None


def test_plot_writes_four_pngs_with_the_obstacles(tmp_path):
    _write(tmp_path / "run")
    paths = plot_run(tmp_path / "run", tmp_path / "png")
    assert [p.name for p in paths] == ["top.png", "side.png", "positions.png", "modes.png"]
    for p in paths:
        assert p.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n" and p.stat().st_size > 10_000


def test_plot_command_prints_the_files_and_fails_cleanly_on_a_missing_run(tmp_path, capsys):
    _write(tmp_path / "run", n=5)
    assert main(["plot", str(tmp_path / "run")]) == 0
    assert "top.png" in capsys.readouterr().out
    assert main(["plot", str(tmp_path / "nope")]) == 1
    err = capsys.readouterr().err
    assert err.startswith("depthpilot: ") and "no such run directory" in err and "Traceback" not in err
    # an empty --out (an unset shell variable) is not the current directory
    assert main(["plot", str(tmp_path / "run"), "--out", ""]) == 2
    assert capsys.readouterr().err.strip() == "depthpilot: --out: the directory's name is empty"


def test_records_from_several_threads_are_each_written_whole(tmp_path):
    import threading

    w = FlightLogWriter(tmp_path / "run", {}, flush_every=3)

    def write(source: str) -> None:
        for i in range(500):
            w.setpoint(float(i), [i, 0.0, 1.5], [0.0, 0.0, 0.0], [0.0, 0.0, 0.0], 0.0, source=source)

    threads = [threading.Thread(target=write, args=(name,)) for name in ("plan", "brake", "hold")]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    w.close()
    log = read_run(tmp_path / "run")  # a malformed line would raise here
    assert log.truncated_lines == 0
    assert len(log.of("setpoint")) == 1500 == w.records
    assert {r["source"] for r in log.of("setpoint")} == {"plan", "brake", "hold"}


@pytest.mark.parametrize(
    "line, message",
    [
        (b"\xff\xfe{}\n", r"log.jsonl:4: not UTF-8 text"),
        (b'{"t_s": 1, "type": "telemetry", "p_W": "abc"}\n', r"log.jsonl:4: a 'telemetry' record's 'p_W' must be 3 numbers"),
        (b'{"t_s": 1, "type": "telemetry", "v_W": 5}\n', r"log.jsonl:4: a 'telemetry' record's 'v_W' must be 3 numbers"),
        (b'{"t_s": 1, "type": "setpoint", "p_W": [1, 2]}\n', r"log.jsonl:4: a 'setpoint' record's 'p_W' must be 3 numbers"),
        (b'{"t_s": 1, "type": "trajectory", "p_W": [[1, 2, 3], [1]]}\n', r"log.jsonl:4: a 'trajectory' record's 'p_W' must be a list"),
        (b'{"t_s": 1, "type": "event", "kind": "phase", "data": "x"}\n', r"log.jsonl:4: an 'event' record's 'data' must be an object"),
    ],
)
def test_a_damaged_record_names_its_line_and_what_is_wrong(tmp_path, line, message):
    with FlightLogWriter(tmp_path / "run", {}) as w:
        for k in range(3):
            w.event(0.1 * k, "x")
    with open(tmp_path / "run" / "log.jsonl", "ab") as f:
        f.write(line)
    with pytest.raises(FlightLogError, match=message):
        read_run(tmp_path / "run")


def test_a_damaged_header_or_output_is_one_clear_error(tmp_path, capsys):
    _write(tmp_path / "run", n=5)
    head = tmp_path / "run" / "run.json"
    good = json.loads(head.read_text())
    head.write_text(json.dumps({**good, "mission": "x"}))
    with pytest.raises(FlightLogError, match="'mission' must be an object, not str"):
        plot_run(tmp_path / "run")
    head.write_text(json.dumps({**good, "world": {"obstacles": "x"}}))
    with pytest.raises(FlightLogError, match=r"run.json: the world cannot be rebuilt: obstacles: input should be a valid tuple$"):
        plot_run(tmp_path / "run")
    head.write_text(json.dumps(good))
    (tmp_path / "png" / "top.png").mkdir(parents=True)
    with pytest.raises(FlightLogError, match="cannot write the plots"):
        plot_run(tmp_path / "run", tmp_path / "png")
    assert main(["plot", str(head)]) == 1
    assert "is a file, not a run directory" in capsys.readouterr().err
