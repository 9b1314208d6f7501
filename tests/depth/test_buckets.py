"""The shared grid of cells (prismdepth.depth.buckets): the counting sort against its numpy twin, the grid's
geometry, the kernels' look-up helpers, and what it refuses."""

from __future__ import annotations

import numba
import numpy as np
import pytest

from prismdepth.depth.buckets import MAX_CELLS, axis_cell, bucket, cell_span, grid_of, row_cells, row_span
from reference import bucket_reference


def _cloud(rng, n, d, cell):
    """Points over about 100 units with the awkward cases: on cell boundaries, duplicates, NaN and infinities."""
    p = rng.uniform(-40.0, 60.0, (n, d))
    p[:20] = np.round(p[:20] / cell) * cell  # exactly on cell boundaries (multiples of the side)
    p[20:25] = p[25]  # duplicates
    p[30, 0] = np.nan
    p[31, d - 1] = np.inf
    p[32, 1] = -np.inf
    return p


@pytest.mark.parametrize("d", [2, 3])
@pytest.mark.parametrize("cell", [0.37, 3.0, 25.0, 500.0])
def test_counting_sort_matches_reference(rng, d, cell):
    p = _cloud(rng, 3000, d, cell)
    b = bucket(p, cell)
    order, start, placed = bucket_reference(p, b.grid)
    np.testing.assert_array_equal(b.order, order)
    np.testing.assert_array_equal(b.start, start)
    np.testing.assert_array_equal(b.points, placed)
    assert b.order.dtype == b.start.dtype == np.int64 and b.points.dtype == np.float64
    assert not any(a.flags.writeable for a in b[1:])  # as the kernels' signatures take them
    assert b.order.size == 3000 - 3  # the three rows with a coordinate that is not finite are nobody's
    g = b.grid
    assert g.nx * g.ny * g.nz <= MAX_CELLS
    finite = p[np.all(np.isfinite(p), axis=1)]
    if (np.ptp(finite, axis=0) / cell + 2).prod() < MAX_CELLS:
        assert g.cell == cell  # fits: the side asked for
    else:
        assert g.cell > cell  # 0.37 in 3-D: ~2e7 cells, widened to stay under MAX_CELLS
    # The grid is the tightest that holds the points: its first and last cells on each axis are occupied.
    idx = np.floor(finite / g.cell).astype(np.int64)
    origin = (g.ix0, g.iy0, g.iz0)[:d]
    size = (g.nx, g.ny, g.nz)[:d]
    assert tuple(idx.min(axis=0)) == origin
    assert tuple(idx.max(axis=0) - idx.min(axis=0) + 1) == size
    if d == 2:
        assert (g.iz0, g.nz) == (0, 1)


def test_cells_are_widened_to_max_across_and_max_cells(rng):
    p = np.column_stack([rng.uniform(0, 1000, 500), rng.uniform(0, 10, 500)])
    extent = max(np.ptp(p[:, 0]), np.ptp(p[:, 1]))
    # A tiny cell: at least the extent / max_across (what fusion and the edge guard ask for).
    g = grid_of(p, 0.01, max_across=2000)
    assert g.cell == max(0.01, extent / 2000)
    assert g.nx <= 2002  # extent / cell cells, and one more for each end off a cell boundary
    # A bound on the cells: widened until the grid fits, and still every point placed.
    b = bucket(p, 0.01, max_cells=50)
    assert b.grid.nx * b.grid.ny * b.grid.nz <= 50 and b.order.size == 500
    np.testing.assert_array_equal(b.order, bucket_reference(p, b.grid)[0])
    # Cell 0 is only meaningful with max_across (fusion's radius 0 searches duplicates).
    assert grid_of(p, 0.0, max_across=10).cell == extent / 10


def test_no_finite_point_makes_an_empty_grid():
    for p in (np.zeros((0, 2)), np.full((4, 3), np.nan)):
        b = bucket(p, 2.0)
        assert (b.grid.nx, b.grid.ny, b.grid.nz) == (0, 0, 0)
        assert b.order.size == 0 and b.start.tolist() == [0] and b.points.shape == (0, p.shape[1])
    one = bucket(np.array([[5.0, -7.0]]), 2.0)  # one point: one cell
    assert (one.grid.ix0, one.grid.iy0, one.grid.nx, one.grid.ny) == (2, -4, 1, 1)
    assert one.order.tolist() == [0] and one.start.tolist() == [0, 1] and one.points.tolist() == [[5.0, -7.0]]


@pytest.mark.parametrize("points, cell, kwargs, pattern", [
    (np.zeros((5, 4)), 1.0, {}, r"shape \(N, 2\) or \(N, 3\), got \(5, 4\)"),
    (np.zeros(5), 1.0, {}, r"shape \(N, 2\) or \(N, 3\), got \(5,\)"),
    (np.zeros((5, 2)), float("nan"), {}, "finite length >= 0 in the points' unit, got nan"),
    (np.zeros((5, 2)), -1.0, {}, "finite length >= 0"),
    (np.zeros((5, 2)), float("inf"), {}, "finite length >= 0"),
    (np.zeros((5, 2)), 0.0, {"max_across": 100}, "all coincide .* side 0; give a cell > 0"),
    (np.array([[1e300, 0.0]]), 1.0, {}, r"more than 2\*\*52 cells"),
])
def test_bad_buckets_are_refused(points, cell, kwargs, pattern):
    with pytest.raises(ValueError, match=pattern):
        bucket(points, cell, **kwargs)


@numba.njit
def _around(buckets, q, reach):  # pragma: no cover - compiled
    """Per query: the points of the cells within ``reach`` of its cell on each axis, counted cell by cell
    (cell_span) and row by row (row_span); and row_cells of the query's row from x - reach cells to x + reach."""
    g, start = buckets.grid, buckets.start
    d = q.shape[1]
    out = np.zeros((q.shape[0], 4), dtype=np.int64)
    for i in range(q.shape[0]):
        a = axis_cell(q[i, 0], g.cell, g.ix0, g.nx)
        b = axis_cell(q[i, 1], g.cell, g.iy0, g.ny)
        c = axis_cell(q[i, 2], g.cell, g.iz0, g.nz) if d == 3 else 0
        rc = reach if d == 3 else 0
        for dc in range(-rc, rc + 1):
            for db in range(-reach, reach + 1):
                lo, hi = row_span(g, start, a - reach, a + reach, b + db, c + dc)
                out[i, 1] += hi - lo
                for da in range(-reach, reach + 1):
                    lo, hi = cell_span(g, start, a + da, b + db, c + dc)
                    out[i, 0] += hi - lo
        out[i, 2], out[i, 3] = row_cells(g, q[i, 0] - reach * g.cell, q[i, 0] + reach * g.cell)
    return out


@pytest.mark.parametrize("d", [2, 3])
def test_lookup_helpers_read_the_cells_around_a_query(rng, d):
    cell = 4.0
    p = _cloud(rng, 2000, d, cell)
    b = bucket(p, cell)
    q = rng.uniform(-60, 80, (300, d))  # inside, beside and beyond the grid
    q[:3] = np.nan
    q[3:6, 0] = (np.inf, -np.inf, 1e30)
    q[6:9] = p[40:43]  # on points
    got = _around(b, q, 1)
    finite = p[np.all(np.isfinite(p), axis=1)]
    idx = np.floor(finite / cell)
    for i in range(q.shape[0]):
        if not np.all(np.isfinite(q[i])) or abs(q[i, 0]) > 1e6:
            assert got[i, :2].tolist() == [0, 0]
            continue
        want = int(np.sum(np.all(np.abs(idx - np.floor(q[i] / cell)) <= 1, axis=1)))
        assert got[i, 0] == got[i, 1] == want, i
    # row_cells: the columns a query's [x - cell, x + cell] touches, clipped to the grid.
    for i in range(q.shape[0]):
        want = []
        if np.isfinite(q[i, 0]) and abs(q[i, 0]) < 1e6:
            a = int(np.floor(q[i, 0] / cell)) - b.grid.ix0
            want = [k for k in range(a - 1, a + 2) if 0 <= k < b.grid.nx]
        assert list(range(got[i, 2], got[i, 3] + 1)) == want, i  # none for a query not finite or far away
