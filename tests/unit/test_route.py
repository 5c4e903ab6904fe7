"""The seen map and the route over it: hand-built maps with known shortest ways."""

from __future__ import annotations

import math

import numpy as np
import pytest

from app.config import RouteConfig
from app.errors import PlanningError
from app.planning.route import SeenMap, find_route

CFG = RouteConfig()
Z = 1.5
START = np.array([0.0, 0.0, Z])
GOAL = np.array([20.0, 0.0, Z])


def _map(points_xy, z: float = Z) -> SeenMap:
    p = np.asarray(points_xy, dtype=float).reshape(-1, 2)
    return SeenMap(CFG.cell_m, Z, CFG.band_m).add(np.column_stack([p, np.full(len(p), z)]))


def _wall(x: float, y0: float, y1: float) -> np.ndarray:
    ys = np.arange(y0, y1 + 1e-9, 0.05)
    return np.column_stack([np.full_like(ys, x), ys])


def _clear(seen: SeenMap, a, b, r: float) -> bool:
    """No mapped cell centre within r of the segment a -> b (x-y)."""
    c = (seen.cells() + 0.5) * seen.cell_m
    a, b = np.asarray(a, float)[:2], np.asarray(b, float)[:2]
    d = b - a
    t = np.clip(((c - a) @ d) / float(d @ d), 0.0, 1.0)
    return bool(np.all(np.linalg.norm(c - (a + t[:, None] * d), axis=1) >= r))


def test_with_nothing_seen_the_route_is_the_straight_line_and_the_aim_the_goal() -> None:
    r = find_route(_map(np.empty((0, 2))), START, GOAL, CFG)
    assert r is not None and r.direct
    np.testing.assert_array_equal(r.aim_W, GOAL)
    # straight along +x on the grid: 20 m, to within a cell
    assert r.length_m == pytest.approx(20.0, abs=CFG.cell_m)
    assert np.abs(r.path_W[:, 1]).max() <= CFG.cell_m


def test_a_wall_across_the_line_is_passed_round_its_nearer_end() -> None:
    seen = _map(_wall(5.0, -3.0, 2.0))  # its +y end is the nearer one
    r = find_route(seen, START, GOAL, CFG)
    assert r is not None and not r.direct
    # the way round the end at y = 2 + inflate_m, and back to the goal line (the
    # lateral cost pulls it there): the Euclidean lower bound, and the 8-connected
    # grid's at most 8 % more
    e = CFG.inflate_m
    lower = math.hypot(5.0, 2.0 + e) + math.hypot(15.0, 2.0 + e)
    assert lower - 2 * CFG.cell_m <= r.length_m <= 1.09 * lower
    assert r.path_W[:, 1].max() >= 2.0 + e - CFG.cell_m
    # the aim: beside the wall's end, and in straight sight past the grown returns
    assert r.aim_W[1] >= 2.0 + e - 2 * CFG.cell_m and r.aim_W[2] == Z
    assert _clear(seen, START, r.aim_W, e - CFG.cell_m)
    # the route never passes nearer a return than the inflation (to within a cell)
    assert _clear(seen, r.path_W[1], r.path_W[-1], 0.0)
    c = (seen.cells() + 0.5) * seen.cell_m
    gaps = np.linalg.norm(r.path_W[1:, None, :] - c[None, :, :], axis=2).min(axis=1)
    assert gaps.min() >= e - 1.5 * CFG.cell_m


def test_the_aim_is_at_most_lookahead_along_the_route() -> None:
    cfg = CFG.model_copy(update={"lookahead_m": 2.0})
    r = find_route(_map(_wall(5.0, -3.0, 2.0)), START, GOAL, cfg)
    assert r is not None and not r.direct
    assert np.linalg.norm(r.aim_W[:2] - START[:2]) <= 2.0 + 1e-9


def test_returns_outside_the_band_are_not_mapped() -> None:
    above = _map(_wall(5.0, -3.0, 3.0), z=Z + CFG.band_m + 0.05)
    assert len(above) == 0
    r = find_route(above, START, GOAL, CFG)
    assert r is not None and r.direct


def test_adding_nothing_new_returns_the_same_map() -> None:
    seen = _map(_wall(5.0, -1.0, 1.0))
    again = seen.add(np.array([[5.0, 0.0, Z]]))
    assert again is seen and len(seen) > 0


def test_a_start_inside_a_grown_return_routes_from_the_nearest_free_cell() -> None:
    seen = _map(_wall(0.3, -3.0, 3.0))  # 0.3 m in front: inside the 0.4 m inflation
    r = find_route(seen, START, GOAL, CFG)
    assert r is not None and not r.direct
    np.testing.assert_array_equal(r.path_W[0], START[:2])
    assert np.linalg.norm(r.path_W[1] - START[:2]) <= CFG.inflate_m + 2 * CFG.cell_m
    assert r.path_W[-1][0] >= GOAL[0] - CFG.cell_m


def test_a_vehicle_walled_in_has_no_route() -> None:
    a = np.linspace(0, 2 * np.pi, 400, endpoint=False)
    ring = np.column_stack([1.5 * np.cos(a), 1.5 * np.sin(a)])
    assert find_route(_map(ring), START, GOAL, CFG) is None


def test_a_goal_beyond_the_grid_limit_is_a_clear_error() -> None:
    with pytest.raises(PlanningError, match="raise planner.route.cell_m"):
        find_route(_map(np.empty((0, 2))), START, np.array([500.0, 0.0, Z]), CFG)


@pytest.mark.parametrize("z0, climb_deg", [(0.7, 15.0), (2.4, 15.0), (0.7, 30.0), (1.4, 15.0)])
def test_the_aim_climbs_toward_the_goal_altitude_no_steeper_than_allowed(z0: float, climb_deg: float) -> None:
    # a vehicle that escaped low (or high) just short of a wall's end: the aim, a
    # metre or two ahead, is not at the goal's altitude but on the allowed slope
    cfg = RouteConfig(max_climb_deg=climb_deg)
    seen = _map(_wall(5.0, -3.0, 2.0))
    start = np.array([4.0, 2.8, z0])
    r = find_route(seen, start, GOAL, cfg)
    assert r is not None
    d = float(np.hypot(*(r.aim_W[:2] - start[:2])))
    rise = d * math.tan(math.radians(climb_deg))
    expected = z0 + float(np.clip(Z - z0, -rise, rise))
    assert r.aim_W[2] == pytest.approx(expected)
    assert abs(r.aim_W[2] - z0) <= rise + 1e-9
    if abs(Z - z0) > rise:  # the slope binds: not at the goal's altitude yet, but toward it
        assert abs(r.aim_W[2] - Z) < abs(z0 - Z)
    else:
        assert r.aim_W[2] == pytest.approx(Z)


@pytest.mark.parametrize("seed", range(5))
def test_adding_gives_the_sorted_union_of_the_cells(seed) -> None:
    rng = np.random.default_rng(seed)
    cell = CFG.cell_m
    # a map added to is sorted; one given its keys may not be
    keys = np.array([], dtype=np.int64) if seed % 2 else rng.integers((1 << 30) * ((1 << 31) + 1), (1 << 30) * ((1 << 31) + 1) + 1000, 40)
    m = SeenMap(cell, Z, CFG.band_m, keys)
    for _ in range(6):
        p = np.concatenate([rng.uniform([-3, -3, Z - 1.0], [3, 3, Z + 1.0], (int(rng.integers(0, 300)), 3)), np.full((2, 3), [1.0, 1.0, Z])])
        inside = p[np.abs(p[:, 2] - Z) <= CFG.band_m]
        k = np.floor(inside[:, :2] / cell).astype(np.int64) + (1 << 30)
        want = np.union1d(m.keys, (k[:, 0] << 31) | k[:, 1])
        m = m.add(p)
        np.testing.assert_array_equal(m.keys, want)


def test_a_return_too_far_from_the_origin_to_map_is_refused() -> None:
    with pytest.raises(PlanningError, match="too far"):
        SeenMap(0.1, Z, 0.4).add(np.array([[1.0e9, 0.0, Z]]))
    with pytest.raises(PlanningError, match="too far"):
        SeenMap(0.1, Z, 0.4).add(np.array([[np.nan, 0.0, Z]]))


def test_with_their_depths_only_returns_within_range_are_mapped() -> None:
    rng = np.random.default_rng(4)
    p = rng.uniform([-3, -3, Z - 0.5], [3, 3, Z + 0.5], (400, 3))
    depth = rng.uniform(0.2, 8.0, 400)
    m = SeenMap(CFG.cell_m, Z, CFG.band_m)
    np.testing.assert_array_equal(m.add(p, depth, 4.0).keys, m.add(p[depth <= 4.0]).keys)
    with pytest.raises(PlanningError, match="one depth per return"):
        m.add(p, depth[:3], 4.0)


def _dijkstra_from_the_plane(free: np.ndarray, jg: int, exit_cost: np.ndarray, cell: float) -> np.ndarray:
    """Every cell's shortest distance out through column ``jg`` (scipy's Dijkstra over the grid's graph)."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import dijkstra

    ny, nx = free.shape
    n = nx * ny
    idx = np.arange(n).reshape(ny, nx)
    rows, cols, wts = [], [], []
    for di, dj, w in ((0, 1, 1.0), (1, 0, 1.0), (1, 1, math.sqrt(2.0)), (1, -1, math.sqrt(2.0))):
        a = idx[: ny - di, max(0, -dj) : nx - max(0, dj)].ravel()
        b = idx[di:, max(0, dj) : nx + min(0, dj)].ravel()
        ok = free.ravel()[a] & free.ravel()[b]
        rows.append(a[ok])
        cols.append(b[ok])
        wts.append(np.full(int(ok.sum()), w * cell))
    gi = np.flatnonzero(np.isfinite(exit_cost))
    rows.append(np.full(gi.size, n))
    cols.append(idx[gi, jg])
    wts.append(exit_cost[gi])
    graph = coo_matrix((np.concatenate(wts), (np.concatenate(rows), np.concatenate(cols))), shape=(n + 1, n + 1))
    return dijkstra(graph.tocsr(), directed=False, indices=n)[:n].reshape(ny, nx)


@pytest.mark.parametrize("seed", range(8))
def test_the_compiled_search_finds_a_shortest_way_out_through_the_plane(seed) -> None:
    from app.planning.kernels import route_search_kernel

    rng = np.random.default_rng(seed)
    ny, nx, cell = int(rng.integers(5, 40)), int(rng.integers(5, 60)), 0.1
    free = rng.random((ny, nx)) > rng.uniform(0.0, 0.45)
    jg = int(rng.integers(0, nx))
    yc = (np.arange(ny) + 0.5) * cell
    exit_cost = np.where(free[:, jg], 1e-9 + 0.5 * np.abs(yc - yc[ny // 2]), np.inf)
    want = _dijkstra_from_the_plane(free, jg, exit_cost, cell)
    starts = [(int(i), int(j)) for i, j in zip(*np.nonzero(free))]
    for si, sj in [starts[k] for k in rng.choice(len(starts), min(25, len(starts)), replace=False)]:
        total, cells = route_search_kernel(free, si, sj, jg, exit_cost, cell)
        if not np.isfinite(want[si, sj]):
            assert total == np.inf and cells.size == 0
            continue
        assert total == pytest.approx(want[si, sj], rel=1e-12, abs=1e-12)
        # the way itself: from the start, free cells one step apart, out where it costs what it says
        i, j = cells // nx, cells % nx
        assert (i[0], j[0]) == (si, sj) and j[-1] == jg and free[i, j].all()
        steps = np.hypot(np.diff(i), np.diff(j))
        assert np.all((steps == 1.0) | (steps == math.sqrt(2.0)))
        assert float(np.sum(steps) * cell + exit_cost[i[-1]]) == pytest.approx(total, rel=1e-12)


@pytest.mark.parametrize("seed", range(6))
def test_the_seen_cells_grow_by_the_inflation_as_the_distance_transform_says(seed) -> None:
    from scipy import ndimage

    from app.planning.kernels import grow_cells_kernel

    rng = np.random.default_rng(seed)
    ny, nx, cell = int(rng.integers(1, 50)), int(rng.integers(1, 80)), float(rng.choice([0.1, 0.05, 0.25]))
    occ = rng.random((ny, nx)) < rng.choice([0.002, 0.02, 0.2])
    occ[rng.integers(0, ny), rng.integers(0, nx)] = True
    ii, jj = np.nonzero(occ)
    # radii on the boundary of an offset (sqrt 5 and 4 cells exactly), and between
    for radius in (math.sqrt(5.0) * cell, 4.0 * cell, float(rng.uniform(0.05, 1.0)), 1e-3):
        want = ndimage.distance_transform_edt(~occ) * cell < radius
        got = grow_cells_kernel(ii.astype(np.int64), jj.astype(np.int64), ny, nx, cell, radius)
        np.testing.assert_array_equal(got, want)


def _one_blocked_cell() -> np.ndarray:
    """A 10 x 10 grid of 1 m cells from the origin, blocked only at x 5..6, y 5..6."""
    blocked = np.zeros((10, 10), dtype=bool)
    blocked[5, 5] = True
    return blocked


@pytest.mark.parametrize(
    ("a", "b", "skip", "clear"),
    [
        ((0.5, 5.5), (9.5, 5.5), 0.0, False),  # straight through the cell
        ((0.5, 2.5), (9.5, 2.5), 0.0, True),  # beside it
        ((5.5, 0.5), (5.5, 9.5), 0.0, False),  # across it the other way
        ((0.5, 5.5), (5.2, 5.5), 0.0, False),  # ending inside it: the end is sampled
        ((0.5, 5.5), (4.9, 5.5), 0.0, True),  # ending short of it
        ((4.9, 5.5), (9.5, 5.5), 0.5, False),  # its samples start at x 5.4, inside
        ((4.9, 5.5), (9.5, 5.5), 2.0, True),  # ... at x 6.9, past it
        ((5.5, 5.5), (5.6, 5.5), 0.5, True),  # no longer than the skip: nothing to see
        ((-5.0, -5.0), (-1.0, 20.0), 0.0, True),  # outside the grid is clear
        ((-5.0, 5.5), (20.0, 5.5), 0.0, False),  # from outside, through it, out again
    ],
)
def test_a_segment_is_clear_unless_a_sample_lies_in_a_blocked_cell(a, b, skip, clear) -> None:
    from app.planning.kernels import segment_clear

    assert segment_clear(_one_blocked_cell(), 0.0, 0.0, 1.0, *a, *b, skip) is clear


def test_the_route_aims_at_its_last_point_before_the_first_out_of_sight() -> None:
    from app.planning.kernels import in_sight_kernel

    # a path up the y axis at x 0.5, then right along y 9.5. From (0.5, 0.5) the
    # points up the axis are in sight. The sight line to (x, 9.5) runs through
    # y 5..6 at x 0.5 + (x - 0.5) (4.5 .. 5.5) / 9: below x 4.8 for x = 7.5, into
    # the blocked cell (x 5..6) for x = 8.5
    path = np.array([[0.5, y + 0.5] for y in range(10)] + [[x + 0.5, 9.5] for x in range(1, 10)])
    p = np.array([0.5, 0.5])
    last = in_sight_kernel(_one_blocked_cell(), 0.0, 0.0, 1.0, p, path, len(path), 0.0)
    assert path[last].tolist() == [7.5, 9.5]
    assert in_sight_kernel(_one_blocked_cell(), 0.0, 0.0, 1.0, p, path, 12, 0.0) == 11  # the search ends there
    assert in_sight_kernel(_one_blocked_cell(), 0.0, 0.0, 1.0, p, path, 1, 0.0) == 1  # nothing to search


def _segment_clear_numpy(blocked, x0, y0, cell, a, b, skip) -> bool:
    """The definition: samples every half cell from ``skip`` (np.arange) and the end."""
    d = np.subtract(b, a)
    n = float(np.hypot(d[0], d[1]))
    if n <= skip:
        return True
    s = np.minimum(np.arange(skip, n + 0.5 * cell, 0.5 * cell), n)
    pts = np.asarray(a)[None, :] + (s / n)[:, None] * d[None, :]
    j = np.floor((pts[:, 0] - x0) / cell).astype(np.int64)
    i = np.floor((pts[:, 1] - y0) / cell).astype(np.int64)
    inside = (i >= 0) & (i < blocked.shape[0]) & (j >= 0) & (j < blocked.shape[1])
    return not bool(np.any(blocked[i[inside], j[inside]]))


@pytest.mark.parametrize("seed", range(3))
def test_the_compiled_segment_test_samples_as_the_numpy_definition(seed) -> None:
    from app.planning.kernels import segment_clear

    rng = np.random.default_rng(seed)
    blocked = rng.random((40, 60)) < 0.03
    x0, y0, cell = -1.3, -7.1, 0.2
    clear = 0
    for _ in range(2000):
        a = rng.uniform([-3.0, -9.0], [12.0, 2.0])
        b = rng.uniform([-3.0, -9.0], [12.0, 2.0])
        skip = float(rng.choice([0.0, 0.35, 0.45, rng.uniform(0.0, 3.0)]))
        want = _segment_clear_numpy(blocked, x0, y0, cell, a, b, skip)
        assert segment_clear(blocked, x0, y0, cell, *map(float, a), *map(float, b), skip) is want
        clear += want
    assert 100 < clear < 1900  # both answers were asked for
