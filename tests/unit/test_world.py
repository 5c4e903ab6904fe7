"""World geometry: signed distances, sphere and segment queries, gates, random fields, YAML worlds."""

from __future__ import annotations

import math
from collections import deque
from pathlib import Path

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from app.config import (
    BoxSpec,
    CylinderSpec,
    GateSpec,
    RandomFieldSpec,
    VehicleConfig,
    WorldConfig,
    check_file,
    load_world,
)
from app.errors import ConfigError, SimulationError
from app.sim.world import BoxArray, ClearanceTracker, CylinderArray, World

WORLDS = Path(__file__).resolve().parents[2] / "missions" / "worlds"
START_W = np.array([0.0, 0.0, 1.5])
GOAL_W = np.array([20.0, 0.0, 1.5])
SHIELD_HALF_WIDTH_M = VehicleConfig().shield.psi_y_m  # 0.35 m


def _world(*obstacles, **kw) -> World:
    return World.from_config(WorldConfig(obstacles=tuple(obstacles)), **kw)


# --------------------------------------------------------------------------- signed distance


BOX = BoxSpec(center_W_m=(5.0, 0.0, 1.0), size_m=(2.0, 4.0, 2.0))  # x 4..6, y -2..2, z 0..2


@pytest.mark.parametrize(
    "p,expected",
    [
        ((3.0, 0.0, 1.0), 1.0),  # in front of the x face
        ((5.0, 3.5, 1.0), 1.5),  # beside the y face
        ((5.0, 0.0, 2.5), 0.5),  # above the top
        ((3.0, 3.0, 1.0), math.sqrt(2.0)),  # off the vertical edge
        ((3.0, 3.0, 3.0), math.sqrt(3.0)),  # off the corner
        ((5.0, 0.0, 1.0), -1.0),  # centre: 1 m from the x faces and the top/bottom
        ((4.2, 0.0, 1.0), -0.2),  # just inside the x face
    ],
)
def test_box_signed_distance_matches_hand_values(p, expected):
    assert _world(BOX).distance(p, include_ground=False) == pytest.approx(expected, abs=1e-12)


def test_yawed_box_distance_is_measured_in_its_own_frame():
    # a 2 x 0.2 x 2 slab turned by 90 deg: now thin along world x
    boxes = BoxArray(np.array([[0.0, 0.0, 5.0]]), np.array([[1.0, 0.1, 1.0]]), np.array([math.pi / 2]))
    w = World(boxes=boxes, ground=False)
    assert w.distance([0.5, 0.0, 5.0]) == pytest.approx(0.4)
    assert w.distance([0.0, 0.5, 5.0]) == pytest.approx(-0.1)  # inside: 0.1 from the x faces


CYL = CylinderSpec(center_xy_W_m=(10.0, 1.0), radius_m=0.5, height_m=3.0, base_z_m=0.5)  # z 0.5..3.5


@pytest.mark.parametrize(
    "p,expected",
    [
        ((8.0, 1.0, 2.0), 1.5),  # radial
        ((10.0, 1.0, 4.0), 0.5),  # above the top cap
        ((10.0, 1.0, 0.0), 0.5),  # below the raised base
        ((10.0 + 0.5 + 0.3, 1.0, 3.5 + 0.4), 0.5),  # off the rim: 3-4-5 triangle
        ((10.0, 1.0, 2.0), -0.5),  # on the axis, radius 0.5 away
        ((10.0, 1.0, 3.3), -0.2),  # near the top, inside
    ],
)
def test_cylinder_signed_distance_matches_hand_values(p, expected):
    assert _world(CYL).distance(p, include_ground=False) == pytest.approx(expected, abs=1e-12)


def test_ground_counts_unless_excluded_and_empty_world_is_infinitely_far():
    w = _world()
    assert w.distance([3.0, 4.0, 1.25]) == pytest.approx(1.25)
    assert w.distance([3.0, 4.0, -0.5]) == pytest.approx(-0.5)
    assert w.distance([3.0, 4.0, 1.25], include_ground=False) == math.inf


def test_distances_is_the_vectorised_distance():
    w = _world(BOX, CYL)
    pts = np.random.default_rng(0).uniform([-2, -5, -1], [15, 5, 5], size=(50, 3))
    assert np.allclose(w.distances(pts), [w.distance(p) for p in pts])


def test_collides_sphere_at_the_touching_radius():
    w = _world(BOX)
    assert not w.collides_sphere([3.0, 0.0, 1.0], 0.99)
    assert w.collides_sphere([3.0, 0.0, 1.0], 1.01)
    assert w.collides_sphere([0.0, 0.0, 0.1], 0.17)  # the ground


@pytest.mark.parametrize(
    "query",
    [
        lambda w: w.distance([1.0, 2.0]),
        lambda w: w.distance([[1.0, 2.0, 3.0]]),
        lambda w: w.distances([1.0, 2.0, 3.0, 4.0, 5.0, 6.0]),
        lambda w: w.distances(np.zeros((4, 2))),
        lambda w: w.distances(1.0),
        lambda w: w.collides_sphere([1.0, 2.0], 0.1),
        lambda w: w.segment_distance([0.0, 0.0, 1.0], [1.0, 0.0]),
        lambda w: w.segment_clear(np.zeros((2, 3)), [1.0, 0.0, 1.0], 0.1),
        lambda w: w.in_bounds([0.0, 0.0, 1.0, 1.0]),
    ],
)
def test_geometric_queries_reject_wrongly_shaped_points_with_simulation_error(query):
    with pytest.raises(SimulationError, match="shape"):
        query(_world(BOX))


# --------------------------------------------------------------------------- segments


def test_segment_through_a_thin_wall_is_not_clear_though_both_ends_are():
    wall = BoxSpec(center_W_m=(5.0, 0.0, 2.0), size_m=(0.02, 4.0, 4.0))
    w = _world(wall)
    a, b = [3.0, 0.0, 1.5], [7.0, 0.0, 1.5]
    assert w.distance(a, include_ground=False) > 1.9 and w.distance(b, include_ground=False) > 1.9
    assert not w.segment_clear(a, b, 0.17)
    assert w.segment_distance(a, b, include_ground=False) == pytest.approx(-0.01, abs=1e-9)


def test_segment_passing_a_cylinder_reports_the_closest_approach():
    w = _world(CylinderSpec(center_xy_W_m=(5.0, 1.0), radius_m=0.3, height_m=4.0))
    d = w.segment_distance([0.0, 0.0, 1.5], [10.0, 0.0, 1.5], include_ground=False)
    assert d == pytest.approx(0.7, abs=1e-9)
    assert w.segment_clear([0.0, 0.0, 1.5], [10.0, 0.0, 1.5], 0.69)
    assert not w.segment_clear([0.0, 0.0, 1.5], [10.0, 0.0, 1.5], 0.71)


def test_degenerate_segment_is_the_point_distance():
    w = _world(BOX, CYL)
    p = [2.0, 1.0, 1.0]
    assert w.segment_distance(p, p) == pytest.approx(w.distance(p), abs=1e-12)


@settings(max_examples=40, deadline=None)
@given(
    a=st.tuples(st.floats(-2, 14), st.floats(-4, 4), st.floats(0.2, 4)),
    b=st.tuples(st.floats(-2, 14), st.floats(-4, 4), st.floats(0.2, 4)),
)
def test_segment_distance_agrees_with_dense_sampling(a, b):
    gate = GateSpec(center_W_m=(8.0, 0.5, 1.5), yaw_deg=20.0, inner_size_m=1.2)
    w = _world(BOX, CYL, gate)
    a, b = np.array(a), np.array(b)
    n = 4001
    samples = w.distances(a + np.linspace(0, 1, n)[:, None] * (b - a))
    d = w.segment_distance(a, b)
    step = float(np.linalg.norm(b - a)) / (n - 1)
    # exact minimum: never above a sample, and (1-Lipschitz) at most half a step below
    assert d <= samples.min() + 1e-9
    assert d >= samples.min() - step / 2 - 1e-9


# --------------------------------------------------------------------------- gates


@pytest.mark.parametrize("yaw_deg", [0.0, 15.0, -40.0])
def test_gate_opening_centre_is_half_the_inner_size_from_the_frame(yaw_deg):
    g = GateSpec(center_W_m=(6.0, 1.0, 1.8), yaw_deg=yaw_deg, inner_size_m=1.2, frame_width_m=0.1)
    w = _world(g)
    assert w.distance([6.0, 1.0, 1.8]) == pytest.approx(0.6, abs=1e-12)
    assert len(w.gates) == 1 and w.gates[0].inner_size_m == 1.2
    n = w.gates[0].normal_W
    c = np.array(g.center_W_m)
    # straight through along the normal: clear for the body, not for a 0.65 m sphere
    assert w.segment_clear(c - 3 * n, c + 3 * n, 0.5)
    assert not w.segment_clear(c - 3 * n, c + 3 * n, 0.65)
    # through the frame bar (0.65 m to the side of the centre, along the gate plane)
    side = np.array([-n[1], n[0], 0.0])
    assert not w.segment_clear(c + 0.65 * side - 3 * n, c + 0.65 * side + 3 * n, 0.01)


def test_gate_stands_on_posts_down_to_the_ground_unless_disabled():
    g = GateSpec(center_W_m=(5.0, 0.0, 2.0), inner_size_m=1.0, frame_width_m=0.1)
    post_point = [5.0, 0.55, 0.3]  # under the left bar
    assert _world(g).distance(post_point, include_ground=False) < 0
    no_posts = g.model_copy(update={"posts": False})
    assert _world(no_posts).distance(post_point, include_ground=False) > 1.0
    assert len(_world(g).boxes) == 6 and len(_world(no_posts).boxes) == 4


# --------------------------------------------------------------------------- random fields


def _field(**kw) -> RandomFieldSpec:
    base = dict(seed=7, count=40, kinds=("cylinder", "box"))
    base.update(kw)
    return RandomFieldSpec(**base)


def test_random_field_is_deterministic_in_its_seed():
    cfg = WorldConfig(random_fields=(_field(),))
    a = World.from_config(cfg, START_W, GOAL_W)
    b = World.from_config(cfg, START_W, GOAL_W)
    c = World.from_config(WorldConfig(random_fields=(_field(seed=8),)), START_W, GOAL_W)
    assert np.array_equal(a.cylinders.center_xy_W_m, b.cylinders.center_xy_W_m)
    assert np.array_equal(a.boxes.center_W_m, b.boxes.center_W_m)
    assert not np.array_equal(a.cylinders.center_xy_W_m, c.cylinders.center_xy_W_m)


def test_random_field_places_count_obstacles_inside_region_and_size_ranges():
    spec = _field(radius_range_m=(0.2, 0.4), height_range_m=(2.0, 3.0))
    w = World.from_config(WorldConfig(random_fields=(spec,)), START_W, GOAL_W)
    assert w.n_primitives == 40
    assert len(w.boxes) > 0 and len(w.cylinders) > 0  # both kinds drawn
    cyl = w.cylinders
    assert ((cyl.radius_m >= 0.2) & (cyl.radius_m <= 0.4)).all()
    assert ((cyl.z_max_m - cyl.z_min_m >= 2.0) & (cyl.z_max_m - cyl.z_min_m <= 3.0)).all()
    xy = np.concatenate([cyl.center_xy_W_m, w.boxes.center_W_m[:, :2]])
    assert (xy >= spec.region_min_W_m).all() and (xy <= spec.region_max_W_m).all()
    assert (w.boxes.center_W_m[:, 2] == w.boxes.half_m[:, 2]).all()  # boxes stand on the ground


def test_random_field_density_gives_density_times_area_obstacles():
    spec = RandomFieldSpec(density_per_m2=0.25, region_min_W_m=(3, -5), region_max_W_m=(17, 5))
    assert World.from_config(WorldConfig(random_fields=(spec,))).n_primitives == round(0.25 * 14 * 10)


def test_random_field_keeps_the_clear_radius_around_start_and_goal():
    # start and goal inside the region, so the clear radius really has work to do
    spec = _field(count=150, region_min_W_m=(-3, -3), region_max_W_m=(23, 3), clear_radius_m=2.0)
    w = World.from_config(WorldConfig(random_fields=(spec,)), START_W, GOAL_W)
    for p in (START_W, GOAL_W):
        assert w.distance(p, include_ground=False) >= 2.0 - 1e-9
    # without start and goal nothing is cleared: the same seed then lands inside the radius
    w0 = World.from_config(WorldConfig(random_fields=(spec,)))
    assert min(w0.distance(START_W, include_ground=False), w0.distance(GOAL_W, include_ground=False)) < 2.0


def test_random_field_that_cannot_keep_clear_of_start_raises():
    spec = _field(count=5, region_min_W_m=(-1, -1), region_max_W_m=(1, 1), clear_radius_m=3.0)
    with pytest.raises(ConfigError, match="random field 0"):
        World.from_config(WorldConfig(random_fields=(spec,)), START_W, GOAL_W)


def test_bounds_are_inclusive_and_not_obstacles():
    w = World.from_config(WorldConfig(bounds_min_W_m=(-1, -2, 0), bounds_max_W_m=(30, 2, 5)))
    assert w.in_bounds([0.0, 0.0, 1.0]) and w.in_bounds([30.0, 2.0, 5.0])
    assert not w.in_bounds([0.0, 2.5, 1.0]) and not w.in_bounds([-1.5, 0.0, 1.0])
    assert w.distance([0.0, 1.99, 1.0]) == pytest.approx(1.0)  # only the ground is near


def test_primitive_arrays_reject_bad_sizes():
    with pytest.raises(ConfigError):
        BoxArray(np.zeros((1, 3)), np.array([[1.0, 0.0, 1.0]]), np.zeros(1))
    with pytest.raises(ConfigError):
        CylinderArray(np.zeros((1, 2)), np.array([0.3]), np.array([2.0]), np.array([1.0]))


def test_aabbs_bound_every_primitive():
    w = _world(BOX, CYL, GateSpec(center_W_m=(8.0, 0.0, 1.5), yaw_deg=30.0))
    lo, hi = w.aabbs_W()
    assert len(lo) == w.n_primitives
    corners = w.boxes.corners_W()
    assert (corners >= lo[: len(w.boxes), None] - 1e-12).all()
    assert (corners <= hi[: len(w.boxes), None] + 1e-12).all()
    np.testing.assert_allclose(lo[-1], [9.5, 0.5, 0.5])
    np.testing.assert_allclose(hi[-1], [10.5, 1.5, 3.5])


# --------------------------------------------------------------------------- truth collisions


def test_tracker_records_min_clearance_past_a_cylinder_without_collision():
    w = _world(CylinderSpec(center_xy_W_m=(5.0, 1.0), radius_m=0.3, height_m=4.0))
    tr = ClearanceTracker(w, 0.17, include_ground=False)
    for k, x in enumerate(np.linspace(0.0, 10.0, 11)):  # 1 m steps: the segment finds the minimum
        assert tr.update(0.1 * k, [x, 0.0, 1.5]) is None
    assert tr.first_collision is None
    assert tr.min_clearance_m == pytest.approx(1.0 - 0.3 - 0.17, abs=1e-9)
    assert tr.min_clearance_t_s == pytest.approx(0.5)


def test_tracker_catches_a_step_that_tunnels_through_a_thin_bar():
    bar = BoxSpec(center_W_m=(5.0, 0.0, 1.5), size_m=(0.05, 2.0, 0.1))
    tr = ClearanceTracker(_world(bar), VehicleConfig().body_radius_m)
    assert tr.update(0.0, [4.0, 0.0, 1.5]) is None
    event = tr.update(0.02, [6.0, 0.0, 1.5])  # 100 m/s for one step
    assert event is not None and tr.first_collision == event
    assert event.t_s == 0.02 and event.distance_m < 0.17
    assert tr.min_clearance_m < 0


def test_tracker_keeps_the_first_collision():
    tr = ClearanceTracker(_world(BOX), 0.17)
    tr.update(0.0, [5.0, 0.0, 1.0])
    tr.update(1.0, [5.0, 0.5, 1.0])
    assert tr.first_collision is not None and tr.first_collision.t_s == 0.0


# --------------------------------------------------------------------------- YAML worlds


@pytest.mark.parametrize(
    "name", ["dense_field", "thin_tall", "low_wide", "two_consecutive", "gates"]
)
def test_world_file_validates(name):
    assert "ok (world" in check_file(WORLDS / f"{name}.yaml")


def _passable_xy(world: World, z_m: float, inflate_m: float, y_lim_m: float, cell_m: float = 0.05) -> bool:
    """BFS on an xy grid at height z: can a disc of ``inflate_m`` go from x=0 to x=20?"""
    xs = np.arange(-0.5, 20.5 + cell_m, cell_m)
    ys = np.arange(-y_lim_m, y_lim_m + cell_m, cell_m)
    X, Y = np.meshgrid(xs, ys, indexing="ij")
    pts = np.column_stack([X.ravel(), Y.ravel(), np.full(X.size, z_m)])
    free = (world.distances(pts, include_ground=False) > inflate_m).reshape(X.shape)
    i0, j0 = int(np.argmin(np.abs(xs - 0.0))), int(np.argmin(np.abs(ys)))
    assert free[i0, j0]
    seen = np.zeros_like(free)
    seen[i0, j0] = True
    queue = deque([(i0, j0)])
    while queue:
        i, j = queue.popleft()
        if xs[i] >= 20.0:
            return True
        for di, dj in ((1, 0), (-1, 0), (0, 1), (0, -1)):
            a, b = i + di, j + dj
            if 0 <= a < len(xs) and 0 <= b < len(ys) and free[a, b] and not seen[a, b]:
                seen[a, b] = True
                queue.append((a, b))
    return False


def _mission_world(name: str) -> World:
    return World.from_config(load_world(WORLDS / f"{name}.yaml"), START_W, GOAL_W)


def test_dense_field_blocks_the_straight_line_but_is_passable_for_the_shield():
    w = _mission_world("dense_field")
    assert w.n_primitives >= 30
    assert not w.segment_clear(START_W, GOAL_W, SHIELD_HALF_WIDTH_M)
    # passable inside the field itself (|y| <= 4.5) with the shield's half width plus margin
    assert _passable_xy(w, 1.5, SHIELD_HALF_WIDTH_M + 0.1, y_lim_m=4.5)
    # but not for something twice as wide: the field is dense, not a formality
    assert not _passable_xy(w, 1.5, 1.0, y_lim_m=4.5)


def test_dense_field_is_the_same_world_with_or_without_start_and_goal():
    # the field's region keeps clear of start and goal by itself, so a simulator that
    # builds the world without them renders exactly what lockstep collides against
    cfg = load_world(WORLDS / "dense_field.yaml")
    a, b = World.from_config(cfg, START_W, GOAL_W), World.from_config(cfg)
    assert np.array_equal(a.cylinders.center_xy_W_m, b.cylinders.center_xy_W_m)
    assert np.array_equal(a.boxes.center_W_m, b.boxes.center_W_m)


def test_thin_tall_obstacle_blocks_the_line_and_cannot_be_overflown_inside_the_bounds():
    w = _mission_world("thin_tall")
    assert not w.segment_clear(START_W, GOAL_W, SHIELD_HALF_WIDTH_M)
    top = max(w.cylinders.z_max_m.max(initial=0), (w.boxes.center_W_m[:, 2] + w.boxes.half_m[:, 2]).max(initial=0))
    assert top >= w.bounds_max_W_m[2]  # around, not over
    assert _passable_xy(w, 1.5, SHIELD_HALF_WIDTH_M + 0.1, y_lim_m=4.0)


def test_low_wide_obstacle_blocks_around_but_can_be_overflown():
    w = _mission_world("low_wide")
    assert not w.segment_clear(START_W, GOAL_W, SHIELD_HALF_WIDTH_M)
    # no way around within +-4 m at cruise altitude ...
    assert not _passable_xy(w, 1.5, SHIELD_HALF_WIDTH_M, y_lim_m=4.0)
    # ... but clear over the top
    top = (w.boxes.center_W_m[:, 2] + w.boxes.half_m[:, 2]).max()
    over = top + 0.25 + 0.3  # shield half height plus margin
    assert over < w.bounds_max_W_m[2]
    assert w.segment_clear([0.0, 0.0, over], [20.0, 0.0, over], 0.25)


def test_two_consecutive_obstacles_each_block_the_line():
    w = _mission_world("two_consecutive")
    assert w.n_primitives == 2
    lo, hi = w.aabbs_W()
    order = np.argsort(lo[:, 0])
    gap_x = lo[order[1], 0] - hi[order[0], 0]
    assert gap_x > 2.0  # two separate obstacles, one after the other
    for k in order:  # each alone blocks the straight line
        one = World(
            boxes=BoxArray(w.boxes.center_W_m[[k]], w.boxes.half_m[[k]], w.boxes.yaw_rad[[k]])
            if k < len(w.boxes)
            else BoxArray(),
            cylinders=CylinderArray()
            if k < len(w.boxes)
            else CylinderArray(
                w.cylinders.center_xy_W_m[[k - len(w.boxes)]],
                w.cylinders.radius_m[[k - len(w.boxes)]],
                w.cylinders.z_min_m[[k - len(w.boxes)]],
                w.cylinders.z_max_m[[k - len(w.boxes)]],
            ),
        )
        assert not one.segment_clear(START_W, GOAL_W, SHIELD_HALF_WIDTH_M)
    assert _passable_xy(w, 1.5, SHIELD_HALF_WIDTH_M + 0.1, y_lim_m=4.0)


# nominal gate poses of the square_gates mission (x, y, z, yaw_deg); the world moves each
GATES_NOMINAL = [(4.0, 0.0, 1.5, 0.0), (8.0, 0.0, 1.5, 0.0), (12.0, 0.0, 1.5, 0.0)]


def test_gates_world_has_three_gates_within_the_stated_displacement_of_nominal():
    w = World.from_config(load_world(WORLDS / "gates.yaml"))
    assert len(w.gates) == 3
    for g, (x, y, z, yaw) in zip(sorted(w.gates, key=lambda g: g.center_W_m[0]), GATES_NOMINAL):
        assert g.inner_size_m == pytest.approx(1.2)
        assert np.linalg.norm(np.subtract(g.center_W_m, (x, y, z))) <= 0.5 + 1e-9
        assert abs(math.degrees(g.yaw_rad) - yaw) <= 15.0 + 1e-9
        c = np.array(g.center_W_m)
        assert w.segment_clear(c - 1.0 * g.normal_W, c + 1.0 * g.normal_W, VehicleConfig().body_radius_m)
    assert any(np.linalg.norm(np.subtract(g.center_W_m, n[:3])) > 0.2 for g, n in zip(w.gates, GATES_NOMINAL))
