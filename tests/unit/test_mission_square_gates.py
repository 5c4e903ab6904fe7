"""Square-gates mission: image-space alignment and a full flight through displaced gates."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.config import load_mission
from app.missions import make_mission
from app.missions.base import Outcome
from app.missions.square_gates import align_velocity_W
from app.perception.camera import CameraModel
from app.sim.camera import DepthRenderer
from app.sim.world import World
from test_mission_figure_eight import fly


@pytest.mark.parametrize(
    "error_px, yaw_deg, expected_dir_W",
    [
        ((50.0, 0.0), 0.0, (0.0, -1.0, 0.0)),  # gate right of centre: move right (-y)
        ((-50.0, 0.0), 0.0, (0.0, 1.0, 0.0)),
        ((0.0, 50.0), 0.0, (0.0, 0.0, -1.0)),  # gate below centre: move down
        ((50.0, 0.0), 90.0, (1.0, 0.0, 0.0)),  # facing +y, right is +x
    ],
)
def test_alignment_moves_toward_the_gate_centre(error_px, yaw_deg, expected_dir_W):
    v = align_velocity_W(np.array(error_px), 0.004, math.radians(yaw_deg), 0.5)
    np.testing.assert_allclose(v / np.linalg.norm(v), expected_dir_W, atol=1e-9)
    assert np.linalg.norm(v) == pytest.approx(0.2)


def test_alignment_speed_is_clamped():
    v = align_velocity_W(np.array([400.0, 300.0]), 0.004, 0.0, 0.5)
    assert np.linalg.norm(v) == pytest.approx(0.5)


@pytest.fixture(scope="module")
def gates_flight():
    cfg = load_mission("missions/square_gates.yaml")
    world = World.from_config(cfg.world)
    renderer = DepthRenderer(CameraModel.from_config(cfg.vehicle.camera).scaled(0.5), world, cfg.vehicle.camera)
    nxt = {"t": 0.0, "seq": 0}

    def frame_fn(t, s):
        if t + 1e-9 < nxt["t"]:
            return None
        nxt["t"] += 1.0 / cfg.vehicle.camera.rate_hz
        nxt["seq"] += 1
        return renderer.frame(s.R_WB, s.p_W, t, nxt["seq"])

    clearance = {"min": math.inf}

    def on_step(t, s, st):
        clearance["min"] = min(clearance["min"], world.distance(s.p_W, include_ground=False))

    finish, _, log = fly(make_mission(cfg), t_max_s=200.0, frame_fn=frame_fn, on_step=on_step)
    return cfg, world, finish, log, clearance["min"]


def test_gates_yaml_places_every_gate_within_its_stated_uncertainty(gates_flight):
    cfg, world, *_ = gates_flight
    assert len(cfg.gates) >= 3
    displaced = 0
    for believed, true in zip(cfg.gates, world.gates):
        off = np.linalg.norm(np.subtract(true.center_W_m, believed.center_W_m))
        dyaw = abs(math.degrees(true.yaw_rad) - believed.yaw_deg)
        assert off <= believed.position_uncertainty_m and dyaw <= believed.yaw_uncertainty_deg
        displaced += off > 0.3 and dyaw >= 10.0
    assert displaced == len(cfg.gates)  # really displaced, not at the believed poses


def test_all_gates_are_passed_without_touching_a_frame(gates_flight):
    cfg, _, finish, log, min_clearance_m = gates_flight
    assert finish is not None and finish.outcome is Outcome.SUCCESS
    assert finish.report["gates_passed"] == finish.report["gates_total"] == len(cfg.gates)
    assert min_clearance_m > cfg.vehicle.body_radius_m
    crossed = [e for e in log["events"] if e[1] == "gate_crossed"]
    assert [e[2]["gate"] for e in crossed] == [0, 1, 2] and all(e[2]["inside"] for e in crossed)


def test_a_gate_that_is_never_seen_ends_the_mission_stuck():
    cfg = load_mission("missions/square_gates.yaml")
    # an empty world: nothing to detect
    empty = World.from_config(cfg.world.model_copy(update={"obstacles": ()}))
    renderer = DepthRenderer(CameraModel.from_config(cfg.vehicle.camera).scaled(0.25), empty, cfg.vehicle.camera)
    nxt = {"t": 0.0}

    def frame_fn(t, s):
        if t + 1e-9 < nxt["t"]:
            return None
        nxt["t"] += 0.1
        return renderer.frame(s.R_WB, s.p_W, t)

    finish, _, _ = fly(make_mission(cfg), t_max_s=80.0, frame_fn=frame_fn)
    assert finish is not None and finish.outcome is Outcome.STUCK
    assert "not detected" in finish.report["reason"] and finish.report["gates_passed"] == 0


def _passing(mission, side_m: float, t_s: float):
    """The mission in its PASS step at the first gate, the vehicle ``side_m`` from the plane, the pass over."""
    from app.missions.base import Observation
    from app.missions.square_gates import GateStep, SquareGatesState
    from app.state import VehicleState

    g = np.asarray(mission.cfg.gates[0].center_W_m, dtype=float)
    st = SquareGatesState(step=GateStep.PASS, step_end_s=t_s - 0.1, gate_center_W=g, pass_dir_W=np.array([1.0, 0.0, 0.0]), side_m=side_m, pass_tries=1)
    vs = VehicleState(stamp_s=t_s, p_W=g + np.array([side_m, 0.0, 0.0]), v_W=np.zeros(3))
    return st, Observation(t_s, vs)


def test_a_pass_that_stops_short_of_the_gate_is_flown_again_then_given_up():
    # a hold on stale depth replaced the queued pass: the vehicle stands 2 m short
    from app.missions.base import Queue
    from app.missions.square_gates import PASS_TRIES

    mission = make_mission(load_mission("missions/square_gates.yaml"))
    st, obs = _passing(mission, -2.0, 30.0)
    for k in range(2, PASS_TRIES + 1):
        st, cmds, _, result = mission._pass(st, obs)
        assert result is None and st.gate == 0 and st.pass_tries == k and len(st.passed) == 0
        moves = [c for c in cmds if isinstance(c, Queue)]
        assert len(moves) == 1
        start, end = moves[0].trajectory.p_W[0], moves[0].trajectory.p_W[-1]
        # from where the vehicle stands, through the gate, on past it
        assert np.linalg.norm(start - obs.vehicle.p_W) < 0.05 and end[0] > st.gate_center_W[0]
        st = type(st)(**{**st.__dict__, "step_end_s": obs.t_s - 0.1})
    # the last try ends short too: the gate is missed, the next one is flown to
    st, cmds, _, result = mission._pass(st, obs)
    assert result is None and st.gate == 1 and st.passed == (False,) and math.isnan(st.crossing_offsets_m[0])


def test_a_missed_gate_is_reported_as_not_crossed():
    from app.missions.square_gates import PASS_TRIES

    mission = make_mission(load_mission("missions/square_gates.yaml"))
    n = len(mission.cfg.gates)
    # the second gate missed, the last one crossed inside at this step
    st, obs = _passing(mission, 0.5, 60.0)
    st = type(st)(**{**st.__dict__, "gate": n - 1, "passed": (True,) * (n - 2) + (False,), "crossing_offsets_m": (0.1,) * (n - 2) + (math.nan,), "pass_tries": PASS_TRIES, "side_m": -0.5})
    st, _, _, result = mission._pass(st, obs)
    assert result is not None and result.outcome is Outcome.ERROR
    assert result.report["reason"] == f"gate {n - 1} not crossed after {PASS_TRIES} passes"
