"""navllm.sim.grid on small hand-built masks with known distances."""
import math

import numpy as np
import pytest

from navllm.sim.grid import descend, distance_field, grid_graph, wrap_angle

SQRT2 = math.sqrt(2)


def _one(shape, cell):
    mask = np.zeros(shape, bool)
    mask[cell] = True
    return mask


def test_straight_corridor():
    corridor = np.ones((1, 6), bool)
    field = distance_field(corridor, _one(corridor.shape, (0, 0)), 0.5)
    assert field.tolist() == [[0.0, 0.5, 1.0, 1.5, 2.0, 2.5]]


def test_diagonal_and_cell_size():
    free = np.ones((4, 4), bool)
    field = distance_field(free, _one(free.shape, (0, 0)))
    assert field[3, 3] == pytest.approx(3 * SQRT2)
    assert field[3, 1] == pytest.approx(SQRT2 + 2)  # one diagonal, then straight
    assert field[0, 3] == 3.0
    metres = distance_field(free, _one(free.shape, (0, 0)), 0.05)
    np.testing.assert_allclose(metres, field * 0.05, rtol=1e-12)


def test_no_corner_cutting():
    # . #      the diagonal (0,0)->(1,1) would cut the blocked corner (0,1): go round via (1,0)
    # . .
    free = np.array([[True, False], [True, True]])
    field = distance_field(free, _one(free.shape, (0, 0)))
    assert field[1, 1] == 2.0
    assert math.isinf(field[0, 1])
    # Both orthogonal cells blocked: the diagonal neighbours are not connected at all.
    free = np.array([[True, False], [False, True]])
    assert math.isinf(distance_field(free, _one(free.shape, (0, 0)))[1, 1])
    graph = grid_graph(free)
    assert graph.nnz == 0


def test_graph_stores_each_edge_once():
    graph = grid_graph(np.ones((2, 2), bool), 0.1)
    # 2 horizontal + 2 vertical + 2 diagonal edges, node k = k-th cell in row-major order
    assert graph.nnz == 6
    assert graph[0, 1] == pytest.approx(0.1) and graph[0, 3] == pytest.approx(0.1 * SQRT2)
    assert graph[1, 2] == pytest.approx(0.1 * SQRT2) and graph[1, 0] == 0


def test_the_symmetric_graph_is_the_one_way_graph_both_ways_and_gives_the_same_fields():
    """distance_field without a graph searches grid_graph(symmetric=True) directed; its fields
    equal, to the bit, the undirected search of the one-way graph (the nav grid's)."""
    from scipy.sparse.csgraph import dijkstra

    rng = np.random.default_rng(0)
    for _ in range(50):
        free = rng.random((rng.integers(1, 30), rng.integers(1, 30))) > rng.uniform(0.1, 0.5)
        one_way, both = grid_graph(free, 0.05), grid_graph(free, 0.05, symmetric=True)
        assert (abs(both - (one_way + one_way.T)) > 0).nnz == 0
        sources = rng.random(free.shape) < 0.05
        src = np.flatnonzero(sources[free])
        if not len(src):
            continue
        want = np.full(free.shape, np.inf)
        want[free] = dijkstra(one_way, directed=False, indices=src, min_only=True)
        np.testing.assert_array_equal(distance_field(free, sources, 0.05), want)


def test_unreachable_and_impassable_cells_are_inf():
    free = np.ones((5, 5), bool)
    free[:, 2] = False  # a wall cuts the grid in two
    field = distance_field(free, _one(free.shape, (2, 0)))
    assert np.isfinite(field[:, :2]).all()
    assert np.isinf(field[:, 2:]).all()
    # Sources on impassable cells are ignored; no source at all gives inf everywhere.
    assert np.isinf(distance_field(free, _one(free.shape, (2, 2)))).all()
    assert np.isinf(distance_field(free, np.zeros_like(free))).all()
    with pytest.raises(ValueError, match="shape"):
        distance_field(free, np.zeros((4, 5), bool))


def test_several_sources_take_the_nearest():
    corridor = np.ones((1, 7), bool)
    sources = np.zeros_like(corridor)
    sources[0, [0, 6]] = True
    assert distance_field(corridor, sources).tolist() == [[0, 1, 2, 3, 2, 1, 0]]


def test_predecessors_lead_to_a_source():
    free = np.ones((3, 4), bool)
    field, pred = distance_field(free, _one(free.shape, (0, 0)), return_predecessors=True)
    cells = np.argwhere(free)  # node -> cell
    assert pred[0, 0] == -9999
    cell, steps = (2, 3), 0
    while pred[cell] >= 0:
        nxt = tuple(cells[pred[cell]])
        assert field[nxt] < field[cell]
        cell, steps = nxt, steps + 1
    assert cell == (0, 0) and steps == 3  # two diagonals and one straight step


def test_distance_field_and_descent_go_round_a_wall():
    passable = np.ones((30, 30), bool)
    passable[0:25, 15] = False  # wall with a gap at rows 25..29
    src = _one(passable.shape, (5, 25))
    field = distance_field(passable, src, 0.05)
    assert field[5, 25] == 0.0
    assert np.isinf(field[~passable]).all()
    assert field[5, 5] > 20 * 2 * 0.05  # must detour through the gap, not 20 cells straight
    path = descend(field, (5, 5))
    assert path[0] == (5, 5) and path[-1] == (5, 25)
    assert all(passable[r, c] for r, c in path)
    assert any(r >= 25 for r, c in path)  # through the gap
    assert all(field[b] < field[a] for a, b in zip(path, path[1:]))
    sealed = passable.copy()
    sealed[25:, 15] = False
    assert np.isinf(distance_field(sealed, src, 0.05)[5, 5])
    assert descend(distance_field(sealed, src, 0.05), (5, 5)) == []


def test_descent_limits_and_ties():
    corridor = np.ones((1, 10), bool)
    field = distance_field(corridor, _one(corridor.shape, (0, 0)))
    assert descend(field, (0, 9), max_steps=3) == [(0, 9), (0, 8), (0, 7), (0, 6)]
    assert descend(field, (0, 0)) == [(0, 0)]  # already at the source
    assert descend(field, (3, 0)) == []  # outside the field
    # Equal neighbours: the first in row-major order wins.
    flat = np.array([[0.0, 5.0, 0.0], [5.0, 9.0, 5.0], [0.0, 5.0, 0.0]])
    assert descend(flat, (1, 1)) == [(1, 1), (0, 0)]


def test_wrap_angle():
    assert wrap_angle(0.0) == 0.0
    assert wrap_angle(math.pi) == -math.pi  # [-pi, pi): +pi wraps to -pi
    assert wrap_angle(-math.pi) == -math.pi
    assert wrap_angle(3 * math.pi / 2) == pytest.approx(-math.pi / 2)
    assert wrap_angle(-3 * math.pi / 2) == pytest.approx(math.pi / 2)
    assert wrap_angle(2 * math.pi) == pytest.approx(0.0, abs=1e-15)
    assert wrap_angle(7.0) == pytest.approx(7.0 - 2 * math.pi)
    a = np.array([0.0, math.pi, -math.pi, 7.0, -7.0, 100.0])
    np.testing.assert_array_equal(wrap_angle(a), [wrap_angle(float(x)) for x in a])
    assert np.all((wrap_angle(a) >= -math.pi) & (wrap_angle(a) < math.pi))
