"""The obstacle missions fly to success in lockstep: dense field and the thesis's 5.4 scenarios.

Each mission's straight line to the goal collides with its world (so the planner has
to escape), and the hybrid planner with its default settings crosses it with no
truth collision, on a few depth-noise seeds, at half the camera resolution (the same
field of view, four times fewer pixels) to keep the test fast.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from app.config import load_mission
from app.planning.protocol import Goal
from app.sim.lockstep import FlightOutcome, fly_lockstep
from app.sim.world import World

MISSIONS = Path(__file__).resolve().parents[2] / "missions"
SCENARIOS = [
    ("obstacle_field.yaml", (0, 1)),
    ("obstacle_thin_tall.yaml", (0,)),
    ("obstacle_low_wide.yaml", (0,)),
    ("obstacle_two_consecutive.yaml", (0, 1)),
]
# flight time allowed, in straight-line times at cruise speed: the thesis's scenarios
# are one or two escapes; in the dense field the planner also stops to look beside
# itself (yaw scans) and backs out of pockets (over 50 redrawn worlds its median time
# to the goal is about twice the straight-line time)
DETOUR = {"obstacle_field.yaml": 3.0}


def _world(mission) -> World:
    return World.from_config(mission.world, start_W=np.array(mission.start_W_m), goal_W=Goal.from_mission(mission).p_W)


@pytest.mark.parametrize("name", [s[0] for s in SCENARIOS])
def test_the_straight_line_to_the_goal_collides(name: str) -> None:
    m = load_mission(MISSIONS / name)
    start = np.array(m.start_W_m, dtype=float)
    goal = np.array([m.goal_x_m, m.goal_y_m, m.cruise_altitude_m])
    assert not _world(m).segment_clear(start, goal, m.vehicle.body_radius_m)


@pytest.mark.parametrize("name, seed", [(n, s) for n, seeds in SCENARIOS for s in seeds])
def test_the_mission_reaches_the_goal_with_no_collision(name: str, seed: int) -> None:
    m = load_mission(MISSIONS / name)
    r = fly_lockstep(m, camera_scale=0.5, seed=seed)
    assert r.outcome is FlightOutcome.SUCCESS, r
    assert r.collisions == 0 and r.min_clearance_m > 0.0
    assert r.final_p_W[0] >= m.goal_x_m - m.planner.goal_tolerance_m
    assert r.mode_switches >= 2  # at least one escape and back (then DONE)
    # reasonably direct: within twice (thrice in the dense field) the straight-line
    # time at cruise speed
    straight_s = (m.goal_x_m - m.start_W_m[0]) / m.planner.limits.v_max_m_s
    assert r.flight_time_s <= DETOUR.get(name, 2.0) * straight_s
