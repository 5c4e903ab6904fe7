"""Config loading: typed models, defaults equal to config/vehicle.yaml, file:line errors."""

from __future__ import annotations

from pathlib import Path

import pytest

from app.cli import main
from app.config import (
    PlannerConfig,
    VehicleConfig,
    check_file,
    load_mission,
    load_vehicle,
)
from app.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]


def write(tmp_path: Path, text: str, name: str = "m.yaml") -> Path:
    p = tmp_path / name
    p.write_text(text)
    return p


def test_vehicle_yaml_restates_the_built_in_defaults() -> None:
    assert load_vehicle(ROOT / "config" / "vehicle.yaml") == VehicleConfig()


def test_camera_default_is_a_90_degree_640x360_stream() -> None:
    cam = VehicleConfig().camera
    assert (cam.width_px, cam.height_px) == (640, 360)
    assert cam.fx_px == pytest.approx(320.0)
    assert (cam.min_range_m, cam.max_range_m) == (0.1, 12.0)


@pytest.mark.parametrize(
    "text, line, field, message",
    [
        ("mission: obstacle_field\nplanner:\n  t_h_s: 0.5\n  t_safety_s: 0.6\n", 4, "planner.t_safety_s", "must be < t_h_s"),
        ("mission: obstacle_field\nplanner:\n  t_h_s: 1.5\n  foo: 1\n", 4, "planner.foo", "unknown key"),
        ("mission: obstacle_field\ngoal_x_m: -3\n", 2, "goal_x_m", "must be ahead"),
        (
            "mission: obstacle_field\nplanner:\n  views:\n    keep_s: 1.0\n    every_s: 2.0\n",
            5,
            "planner.views.every_s",
            "must be <= keep_s",
        ),
        (
            "mission: obstacle_field\nplanner:\n  limits:\n    v_max_m_s: 8.0\n",
            4,
            "planner.limits.v_max_m_s",
            "cruising at 8 m/s against drag_per_s 1 needs 8.00 m/s^2 of thrust",
        ),
        (
            "mission: obstacle_field\nplanner:\n  limits:\n    a_max_m_s2: 8.0\n    tilt_max_deg: 30\n",
            4,
            "planner.limits.a_max_m_s2",
            "beyond the 5.66 m/s^2 that tilt_max_deg 30 allows",
        ),
        ("mission: obstacle_field\nplanner:\n  flown:\n    deviation_m: 0\n", 4, "planner.flown.deviation_m", "greater than 0"),
        ("mission: obstacle_field\nplanner:\n  flown:\n    delay_s: 2.0\n", 4, "planner.flown.delay_s", "less than or equal to 1"),
        ("mission: obstacle_field\nplanner:\n  flown:\n    enabled: 'yes'\n", 4, "planner.flown.enabled", "valid boolean"),
        ("mission: figure_eight\nvehicle:\n  camera:\n    width_px: -3\n", 4, "vehicle.camera.width_px", "greater than or equal"),
        ("mission: square_gates\ngates:\n  - center_W_m: [1, 2, x]\n", 3, "gates[0].center_W_m[2]", "valid number"),
        ("mission: figure_eight\nperiod_s: .nan\n", 2, "period_s", ""),
        ("mission: figure_eight\nlaps: 2.5\n", 2, "laps", ""),
        # a number is a number, a switch a switch: no YAML true for 1 s, no "30" for 30
        ("mission: figure_eight\ntimeout_s: true\n", 2, "timeout_s", "valid number"),
        ("mission: figure_eight\ntimeout_s: '30'\n", 2, "timeout_s", "valid number"),
        ("mission: figure_eight\nlaps: true\n", 2, "laps", "valid integer"),
        ("mission: figure_eight\nlag_compensation: 1\n", 2, "lag_compensation", "valid boolean"),
        ("mission: figure_eight\nlag_compensation: 'on'\n", 2, "lag_compensation", "valid boolean"),
        ("mission: figure_eight\ncenter_W_m: [0, '1', 2]\n", 2, "center_W_m[1]", "valid number"),
        # what the mission flies stays inside its geofence and above the ground
        ("mission: figure_eight\ncenter_W_m: [0, 0, -3]\n", 2, "center_W_m", "outside the geofence"),
        ("mission: figure_eight\ncenter_W_m: [0, 0, 0.2]\n", 2, "center_W_m", "below the 0.5 m"),
        ("mission: figure_eight\nsize_x_m: 200\n", 2, "size_x_m", "reaches x = -100 m, outside the geofence"),
        ("mission: figure_eight\nperiod_s: 0.5\n", 2, "period_s", "m/s^2 of thrust against the drag"),
        ("mission: obstacle_field\ngoal_x_m: 200\n", 2, "goal_x_m", "outside the geofence"),
        ("mission: obstacle_field\ncruise_altitude_m: 50\n", 2, "cruise_altitude_m", "outside the geofence"),
        ("mission: obstacle_field\nstart_W_m: [0, 0, 1.5]\ngoal_x_m: 9\ngeofence_min_W_m: [5, -1, 0]\n", 2, "start_W_m", "reaches x = 0 m, outside the geofence (5 to 50 m)"),
        ("mission: figure_eight\ntakeoff_altitude_m: 30\n", 2, "takeoff_altitude_m", "above the geofence's top"),
        ("mission: square_gates\ngates:\n  - center_W_m: [500, 0, 1.5]\n", 3, "gates[0].center_W_m", "reaches x = 500 m, outside the geofence"),
        ("mission: figure_eight\nworld:\n  bounds_min_W_m: [5, 0, 0]\n  bounds_max_W_m: [1, 9, 9]\n", 4, "world.bounds_max_W_m", "must be > bounds_min_W_m"),
        ("mission: obstacle_field\nworld:\n  random_fields:\n    - {count: 5, seed: -1}\n", 4, "world.random_fields[0].seed", "greater than or equal"),
        # a density no field can be placed at (it would take hours), as for count
        (
            "mission: obstacle_field\nworld:\n  random_fields:\n    - {density_per_m2: 1.0e+9}\n",
            4,
            "world.random_fields[0].density_per_m2",
            "1e+09 over the region's 140 m^2 makes 140,000,000,000 obstacles; a field holds at most 10,000",
        ),
        ("mission: figure_eight\nplanner: {kind: apf}\n", 2, "planner", "kind apf applies to obstacle_field missions"),
        ("mission: obstacle_field\nplanner:\n  escape:\n    turn_aim_deg: [30, 15]\n", 4, "planner.escape.turn_aim_deg", "the angles must increase"),
        ("mission: obstacle_field\nplanner:\n  escape:\n    turn_aim_deg: [0, 15]\n", 4, "planner.escape.turn_aim_deg[0]", "greater than 0"),
        ("mission: obstacle_field\nplanner:\n  escape:\n    turn_aim_deg: [15, 95]\n", 4, "planner.escape.turn_aim_deg[1]", "less than or equal to 90"),
        ("mission: obstacle_field\nplanner:\n  escape:\n    turn_aim_deg: [5, 10, 15, 20, 25, 30, 35, 40, 45]\n", 4, "planner.escape.turn_aim_deg", "at most 8 angles, got 9"),
        ("mission: obstacle_field\nplanner:\n  escape:\n    turn_aim_deg: 30\n", 4, "planner.escape.turn_aim_deg", "valid tuple"),
    ],
)
def test_bad_values_name_file_line_and_field(tmp_path, text, line, field, message) -> None:
    path = write(tmp_path, text)
    with pytest.raises(ConfigError) as info:
        load_mission(path)
    err = info.value
    assert err.path == str(path)
    assert err.line == line
    assert err.field == field
    assert message in err.message


@pytest.mark.parametrize(
    "content, message",
    [
        (b"", "empty"),
        (b"\x00\x01\x02binary", "binary"),
        (b"mission: [\n", "invalid YAML"),
        (b"\xff\xfe\xfa", "UTF-8"),
        (b"- a\n- b\n", "mapping"),
        (b"planner: {}\n", "mission"),
    ],
)
def test_unusable_files_get_one_clear_error(tmp_path, content, message) -> None:
    p = tmp_path / "m.yaml"
    p.write_bytes(content)
    with pytest.raises(ConfigError, match=message):
        load_mission(p)


def test_check_command_prints_one_line_and_exits_2(tmp_path, capsys) -> None:
    p = write(tmp_path, "mission: obstacle_field\nplanner:\n  t_h_s: 0.5\n  t_safety_s: 0.6\n")
    assert main(["check", str(p)]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert err == [f"depthpilot: {p}:4 planner.t_safety_s: must be < t_h_s"]


def test_included_vehicle_file_errors_name_the_included_file(tmp_path) -> None:
    write(tmp_path, "vehicle:\n  mass_kg: -1\n", "v.yaml")
    m = write(tmp_path, "mission: figure_eight\nvehicle: v.yaml\n")
    with pytest.raises(ConfigError) as info:
        load_mission(m)
    assert info.value.path.endswith("v.yaml")
    assert info.value.line == 2


def test_a_section_beside_vehicle_in_a_vehicle_file_is_an_error_not_ignored(tmp_path) -> None:
    # camera: meant under vehicle:, written at the top level
    v = write(tmp_path, "vehicle:\n  name: X\ncamera:\n  width_px: 320\n", "v.yaml")
    for load in (load_vehicle, lambda _: load_mission(write(tmp_path, "mission: figure_eight\nvehicle: v.yaml\n"))):
        with pytest.raises(ConfigError) as info:
            load(v)
        assert (info.value.path, info.value.line, info.value.field) == (str(v), 3, "camera")
        assert "a vehicle file holds only 'vehicle:'" in info.value.message


def test_models_are_frozen() -> None:
    cfg = PlannerConfig()
    with pytest.raises(Exception):
        cfg.t_h_s = 3.0  # type: ignore[misc]


def test_check_accepts_the_shipped_vehicle_file() -> None:
    assert "ok" in check_file(ROOT / "config" / "vehicle.yaml")


def test_a_key_given_twice_is_an_error_not_the_last_one_silently(tmp_path) -> None:
    path = write(tmp_path, "mission: figure_eight\ntimeout_s: 10\nlaps: 1\ntimeout_s: 500\n")
    with pytest.raises(ConfigError) as info:
        load_mission(path)
    assert info.value.line == 4 and "key 'timeout_s' given twice (first on line 2)" in info.value.message
    # in a nested mapping too; the same key in two mappings is fine
    path = write(tmp_path, "mission: obstacle_field\nplanner:\n  limits: {v_max_m_s: 2}\n  views: {keep_s: 2}\n  limits: {a_max_m_s2: 2}\n")
    with pytest.raises(ConfigError, match="key 'limits' given twice"):
        load_mission(path)
    load_mission(write(tmp_path, "mission: obstacle_field\nplanner:\n  views: {enabled: true}\n  route: {enabled: true}\n"))


def test_an_exponent_without_a_dot_or_a_sign_is_a_number_as_in_yaml_1_2(tmp_path) -> None:
    # YAML 1.1 (PyYAML) reads 1e-2 and 1.0e308 as text
    m = load_mission(write(tmp_path, "mission: figure_eight\ntimeout_s: 1.2e2\nvehicle: {camera: {noise_k_per_m: 1e-2}}\n"))
    assert m.timeout_s == 120.0 and m.vehicle.camera.noise_k_per_m == 0.01
    assert load_mission(write(tmp_path, "mission: figure_eight\ntimeout_s: 5E+1\n")).timeout_s == 50.0
    # what is not a number stays text, and a number field says so
    with pytest.raises(ConfigError, match="timeout_s"):
        load_mission(write(tmp_path, "mission: figure_eight\ntimeout_s: 1e\n"))
    with pytest.raises(ConfigError, match="timeout_s"):
        load_mission(write(tmp_path, "mission: figure_eight\ntimeout_s: 1e400\n"))  # inf


def test_check_reports_every_file_and_fails_if_any_is_bad(tmp_path, capsys) -> None:
    bad = write(tmp_path, "mission: figure_eight\ntimeout_s: true\n", "bad.yaml")
    worse = write(tmp_path, "mission: figure_eight\nlaps: 0\n", "worse.yaml")
    assert main(["check", str(bad), "missions/figure_eight.yaml", str(worse)]) == 2
    out, err = capsys.readouterr()
    assert "missions/figure_eight.yaml: ok" in out
    assert "bad.yaml:2 timeout_s" in err and "worse.yaml:2 laps" in err and len(err.strip().splitlines()) == 2


def test_check_places_the_random_fields_as_the_simulator_would(tmp_path, capsys) -> None:
    p = write(tmp_path, "mission: obstacle_field\nworld: {random_fields: [{count: 50, region_min_W_m: [-0.5, -0.5], region_max_W_m: [0.5, 0.5], clear_radius_m: 3}]}\n")
    assert main(["check", str(p)]) == 2
    assert "world: random field 0: placed only 0 of 50 obstacles" in capsys.readouterr().err
