"""Navigation grid: free cells, all-pairs geodesics around obstacles, first-leg directions."""

from __future__ import annotations

import heapq
import math

import jax.numpy as jnp
import numpy as np
import pytest

from stigmax.core import navigation
from stigmax.core.navigation import UNREACHABLE, build_nav_grid, cell_index, geodesic

# A 10 m x 6 m map cut into 1 m cells, with a wall rising from the bottom edge: x in [4, 6],
# y in [0, 4]. At clearance 0.5 the wall blocks columns 4, 5 of rows 0..3; rows 4, 5 are the gap.
W, H = 10.0, 6.0
WALL = np.array([[4.0, 0.0, 6.0, 4.0]], np.float32)
COLS = 10


def idx(row: int, col: int) -> int:
    return row * COLS + col


@pytest.fixture(scope="module")
def nav():
    return build_nav_grid(W, H, 1.0, WALL, clearance=0.5)


def ref_dist(free: np.ndarray, src: tuple[int, int]) -> np.ndarray:
    """Dijkstra over 8-connected free cells, diagonals only with both side cells free."""
    rows, cols = free.shape
    out = np.full(free.shape, np.inf)
    out[src] = 0.0
    heap = [(0.0, src)]
    while heap:
        d, (r, c) = heapq.heappop(heap)
        if d > out[r, c]:
            continue
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                rr, cc = r + dr, c + dc
                if (dr, dc) == (0, 0) or not (0 <= rr < rows and 0 <= cc < cols):
                    continue
                if not free[rr, cc]:
                    continue
                if dr and dc and not (free[r + dr, c] and free[r, c + dc]):
                    continue
                nd = d + (math.sqrt(2.0) if dr and dc else 1.0)
                if nd < out[rr, cc]:
                    out[rr, cc] = nd
                    heapq.heappush(heap, (nd, (rr, cc)))
    return out


def test_free_cells_keep_the_clearance(nav):
    assert nav.shape == (6, 10) and nav.cell == 1.0 and nav.num_cells == 60
    expected = np.ones((6, 10), bool)
    expected[0:4, 4:6] = False
    np.testing.assert_array_equal(nav.free, expected)
    np.testing.assert_array_equal(nav.free_cells, np.flatnonzero(expected.reshape(-1)))
    np.testing.assert_allclose(nav.centres[idx(2, 7)], [7.5, 2.5])
    # A larger clearance also drops the cells along the outer walls and next to the wall, which
    # closes the gap above it: the two sides are cut apart.
    tight = build_nav_grid(W, H, 1.0, WALL, clearance=0.6)
    assert not tight.free[:, 0].any() and not tight.free[0, :].any()
    assert not tight.free[0:4, 3].any() and tight.free[4, 3]  # the wall's corner is 0.71 m off
    assert not tight.free[:, 4:6].any()
    assert tight.dist[idx(2, 1), idx(2, 8)] == UNREACHABLE


def test_clearance_zero_never_frees_a_cell_inside_an_obstacle():
    grid = build_nav_grid(W, H, 1.0, WALL, clearance=0.0)
    assert not grid.free[0:4, 4:6].any()
    assert grid.free[4:, :].all()


def test_path_around_the_wall_matches_hand_and_dijkstra(nav):
    # (row 0, col 2) to (row 0, col 7): up to row 4 (one diagonal, three straight), across the
    # gap's two cells, one step past it, and down again: 2 (3 + sqrt 2) + 2 + 1.
    hand = 9.0 + 2.0 * math.sqrt(2.0)
    assert nav.dist[idx(0, 2), idx(0, 7)] == pytest.approx(hand, abs=1e-4)
    assert nav.dist[idx(0, 2), idx(0, 7)] > 5.0 + 1.0  # far longer than the straight line (5 m)
    for src in [(0, 0), (0, 3), (3, 6), (5, 9), (2, 8)]:
        ref = ref_dist(nav.free, src)
        got = nav.dist[idx(*src)].reshape(6, 10)
        reach = np.isfinite(ref)
        np.testing.assert_allclose(got[reach], ref[reach], atol=1e-4)
        assert (got[~reach] == UNREACHABLE).all()


def test_dist_is_symmetric_and_blocked_cells_are_unreachable(nav):
    np.testing.assert_allclose(nav.dist, nav.dist.T, atol=1e-5)
    blocked = ~nav.free.reshape(-1)
    assert (nav.dist[blocked] == UNREACHABLE).all()
    assert (nav.dist[:, blocked] == UNREACHABLE).all()
    free = ~blocked
    assert (np.diag(nav.dist)[free] == 0).all() and (
        np.diag(nav.dist)[blocked] == UNREACHABLE
    ).all()
    assert (nav.dist[np.ix_(free, free)] < UNREACHABLE).all()  # one connected region


def test_a_wall_across_the_map_disconnects_the_two_sides():
    grid = build_nav_grid(W, H, 1.0, np.array([[4.0, 0.0, 6.0, 6.0]]), clearance=0.5)
    assert grid.dist[idx(2, 1), idx(2, 8)] == UNREACHABLE
    assert grid.dist[idx(2, 1), idx(5, 3)] == pytest.approx(1.0 + 2.0 * math.sqrt(2.0), abs=1e-5)
    length, _ = geodesic(
        grid, jnp.asarray(grid.dist), jnp.array([[1.5, 2.5]]), jnp.array([[8.5, 2.5]])
    )
    assert float(length[0]) == UNREACHABLE


def test_no_diagonal_step_cuts_a_corner(nav):
    free = nav.free
    rows, cols = free.shape
    checked = 0
    for r in range(rows - 1):
        for c in range(cols):
            for dc in (-1, 1):
                if not 0 <= c + dc < cols or not (free[r, c] and free[r + 1, c + dc]):
                    continue
                d = nav.dist[idx(r, c), idx(r + 1, c + dc)]
                if free[r + 1, c] and free[r, c + dc]:
                    assert d == pytest.approx(math.sqrt(2.0), abs=1e-5)
                else:
                    checked += 1
                    assert d >= 2.0 - 1e-5, (r, c, dc)
    assert checked >= 2  # the wall's two top corners: (3, 3)-(4, 4) and (3, 6)-(4, 5)
    assert nav.dist[idx(3, 3), idx(4, 4)] == pytest.approx(2.0)


def test_cell_index_is_row_major_and_clipped(nav):
    pts = jnp.array([[2.7, 0.2], [9.99, 5.99], [-1.0, 100.0], [0.0, 0.0], [7.5, 2.5]])
    np.testing.assert_array_equal(cell_index(nav, pts), [2, 59, 50, 0, idx(2, 7)])


def test_geodesic_length_and_first_leg_go_around_the_wall(nav):
    dist = jnp.asarray(nav.dist)
    pts = jnp.array([[2.5, 0.5], [7.5, 0.5], [2.3, 0.7], [2.5, 0.5], [7.2, 0.9], [3.0, 5.0]])
    goals = jnp.array([[7.5, 0.5], [2.5, 0.5], [7.5, 0.5], [2.5, 0.5], [7.5, 0.5], [4.5, 1.5]])
    length, direction = geodesic(nav, dist, pts, goals)
    length, direction = np.asarray(length), np.asarray(direction)
    hand = 9.0 + 2.0 * math.sqrt(2.0)
    assert length[0] == pytest.approx(hand, abs=1e-4)
    assert length[1] == pytest.approx(length[0], abs=1e-5)  # symmetric
    # Off a cell centre: within one cell of the centre's value, and never the straight line.
    assert abs(length[2] - hand) < 1.0 and length[2] > 6.0
    # The first leg points up, round the wall, not along +x through it.
    assert direction[0][1] > 0.6 and direction[0][0] < 0.75
    assert direction[1][1] > 0.6 and direction[1][0] > -0.75
    np.testing.assert_allclose(np.linalg.norm(direction[:3], axis=1), 1.0, atol=1e-5)
    # On the goal: length 0 and no direction; in the goal's cell: straight at the goal.
    assert length[3] == 0.0 and (direction[3] == 0).all()
    assert length[4] == pytest.approx(math.hypot(0.3, 0.4), abs=1e-5)
    np.testing.assert_allclose(direction[4], [0.6, -0.8], atol=1e-5)
    # A point exactly on a cell centre still gets a direction (its own cell loses the tie).
    centre_len, centre_dir = geodesic(nav, dist, jnp.array([[1.5, 0.5]]), jnp.array([[1.5, 5.5]]))
    assert float(centre_len[0]) == pytest.approx(5.0)
    np.testing.assert_allclose(centre_dir[0], [0.0, 1.0], atol=1e-6)
    # A goal inside the wall cannot be reached.
    assert length[5] == UNREACHABLE
    # Passing the goals' cells gives the same answer.
    again, _ = geodesic(nav, dist, pts, goals, cell_index(nav, goals))
    np.testing.assert_array_equal(np.asarray(again), length)


def test_bad_cell_and_no_free_cell_raise():
    with pytest.raises(ValueError, match="'cell' must be > 0"):
        build_nav_grid(W, H, 0.0, WALL, clearance=0.5)
    with pytest.raises(ValueError, match="'cell' must be > 0"):
        build_nav_grid(W, H, -1.0, WALL, clearance=0.5)
    with pytest.raises(ValueError, match="no free cell"):
        build_nav_grid(W, H, 1.0, np.array([[0.0, 0.0, 10.0, 6.0]]), clearance=0.5)
    with pytest.raises(ValueError, match="no free cell"):
        build_nav_grid(W, H, 1.0, np.zeros((0, 4)), clearance=4.0)


def test_rect_clearance_is_zero_inside_and_euclidean_outside():
    pts = np.array([[5.0, 2.0], [3.0, 2.0], [7.0, 5.0], [5.0, 4.0]])
    np.testing.assert_allclose(
        navigation.rect_clearance(pts, WALL), [0.0, 1.0, math.sqrt(2.0), 0.0], atol=1e-6
    )
    assert np.isinf(navigation.rect_clearance(pts, np.zeros((0, 4)))).all()
