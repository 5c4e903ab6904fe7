"""Thousands of mutated mission files never show a traceback: each one loads, or is a
ConfigError naming the file (and, for a field problem, its line and field); and a bad
mission makes ``depthpilot run`` exit 2 before anything flies."""

from __future__ import annotations

import random
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import pytest
import yaml
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from app.config import load_mission
from app.errors import ConfigError

ROOT = Path(__file__).resolve().parents[2]
MISSIONS = sorted((ROOT / "missions").glob("*.yaml"))
WORK = Path(tempfile.mkdtemp(prefix="depthpilot-fuzz-"))
shutil.copytree(ROOT / "missions" / "worlds", WORK / "worlds")

WEIRD_VALUES = [
    None, True, "nope", "", 0, -1, 1e308, -1e308, 1e400, float("nan"), "nan", ".inf", 10**40,
    [], [1, 2], [[[[[]]]]], {}, {"a": 1}, "obstacle_field", "square_gates", [0.0, 0.0], [1.0, 2.0, 3.0, 4.0],
]


def _paths(data, prefix=()):
    """Every (path, value) in a nested YAML document."""
    yield prefix, data
    if len(prefix) > 12:  # do not walk the deep nests this fuzzer itself made
        return
    if isinstance(data, dict):
        for k, v in data.items():
            yield from _paths(v, prefix + (k,))
    elif isinstance(data, list):
        for i, v in enumerate(data):
            yield from _paths(v, prefix + (i,))


def _set(data, path, value):
    if not path:
        return value
    cur = data
    for k in path[:-1]:
        cur = cur[k]
    cur[path[-1]] = value
    return data


def _delete(data, path):
    if not path:
        return data
    cur = data
    for k in path[:-1]:
        cur = cur[k]
    del cur[path[-1]]
    return data


def _mutate_tree(text: str, rng: random.Random, n: int) -> str:
    data = yaml.safe_load(text)
    for _ in range(n):
        paths = list(_paths(data))
        path, value = rng.choice(paths)
        op = rng.randrange(5)
        if op == 0 and path:
            data = _delete(data, path)
        elif op == 1:
            data = _set(data, path, rng.choice(WEIRD_VALUES))
        elif op == 2 and isinstance(value, (int, float)) and not isinstance(value, bool):
            data = _set(data, path, value * rng.choice([-1, 0, 1e6, 1e-6, 10**30]))
        elif op == 3 and isinstance(data, dict):
            data[rng.choice(["unknown_key", "geofence_max_W_m", "planner", "failsafe", "mision"])] = rng.choice(WEIRD_VALUES)
        else:
            nested = value
            for _ in range(rng.randrange(1, 60)):
                nested = [nested] if rng.random() < 0.5 else {"x": nested}
            data = _set(data, path, nested)
    return yaml.safe_dump(data, sort_keys=False) if not isinstance(data, str) else data


def _mutate_text(text: str, rng: random.Random) -> bytes:
    raw = bytearray(text.encode())
    op = rng.randrange(6)
    if op == 0:  # truncation
        return bytes(raw[: rng.randrange(len(raw) + 1)])
    if op == 1:  # random bytes somewhere
        i = rng.randrange(len(raw) + 1)
        return bytes(raw[:i] + bytes(rng.randrange(256) for _ in range(rng.randrange(1, 16))) + raw[i:])
    if op == 2:  # a duplicated line (duplicate keys)
        lines = text.splitlines(keepends=True)
        i = rng.randrange(len(lines))
        return "".join(lines[: i + 1] + [lines[i]] + lines[i + 1 :]).encode()
    if op == 3:  # deep flow nesting
        depth = rng.choice([10, 100, 400])
        return (text + "\nplanner: " + "[" * depth + "]" * depth + "\n").encode()
    if op == 4:  # a line's indentation broken
        lines = text.splitlines(keepends=True)
        i = rng.randrange(len(lines))
        lines[i] = " " * rng.randrange(1, 5) + lines[i]
        return "".join(lines).encode()
    return bytes(rng.randrange(256) for _ in range(rng.randrange(0, 200)))  # garbage file


def _check(path: Path) -> None:
    try:
        load_mission(path)
    except ConfigError as err:
        assert err.path is not None and Path(err.path).name in {path.name, *(p.name for p in (WORK / "worlds").iterdir())}
        assert str(err).startswith(err.path) and len(str(err).splitlines()) == 1
        if err.field is not None:
            assert err.line is not None, str(err)


@settings(max_examples=600, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.sampled_from(MISSIONS), st.integers(0, 2**32 - 1), st.integers(1, 4))
def test_tree_mutations_of_shipped_missions_load_or_raise_a_located_config_error(mission, seed, n):
    rng = random.Random(seed)
    text = mission.read_text()
    out = WORK / f"t_{mission.name}"
    out.write_text(_mutate_tree(text, rng, n))
    _check(out)


@settings(max_examples=600, deadline=None, suppress_health_check=list(HealthCheck))
@given(st.sampled_from(MISSIONS), st.integers(0, 2**32 - 1))
def test_byte_mutations_of_shipped_missions_load_or_raise_a_config_error_with_the_file(mission, seed):
    rng = random.Random(seed)
    out = WORK / f"b_{mission.name}"
    out.write_bytes(_mutate_text(mission.read_text(), rng))
    _check(out)


@pytest.mark.parametrize(
    "text, where",
    [
        ("mission: nope\n", ":1 mission: must be one of"),
        ("mission: obstacle_field\nplanner:\n  t_h_s: 0.5\n  t_safety_s: 0.9\n", ":4 planner.t_safety_s: must be < t_h_s"),
        ("mission: obstacle_field\ngoal_x_m: -3\n", ":2 goal_x_m: must be ahead"),
        ("mission: obstacle_field\nfailsafe: {depth_lost_land_s: 0.1}\n", ":2 failsafe.depth_lost_land_s: must be >"),
        ("mission: obstacle_field\nfailsafe: {battery_land_fraction: 2}\n", ":2 failsafe.battery_land_fraction:"),
        ("mission: obstacle_field\nworld:\n  obstacles:\n    - {kind: cone}\n", ":4 world.obstacles[0].kind: must be one of"),
        ("", ":1: file is empty"),
    ],
)
def test_bad_missions_name_file_line_and_field(tmp_path, text, where):
    p = tmp_path / "bad.yaml"
    p.write_text(text)
    with pytest.raises(ConfigError) as info:
        load_mission(p)
    assert str(info.value).startswith(str(p) + where), str(info.value)


def test_run_of_a_bad_mission_exits_2_with_one_line_and_starts_no_simulator(tmp_path):
    p = tmp_path / "bad.yaml"
    p.write_bytes(b"mission: obstacle_field\nplanner: {t_h_s: \x00}\n")
    proc = subprocess.run([sys.executable, "-m", "app", "run", str(p), "--log", str(tmp_path / "run")],
                          capture_output=True, text=True, timeout=60, cwd=ROOT)
    assert proc.returncode == 2
    assert proc.stderr.strip() == f"depthpilot: {p}: binary file, not YAML"
    assert "simulator" not in proc.stdout + proc.stderr and "Traceback" not in proc.stderr
