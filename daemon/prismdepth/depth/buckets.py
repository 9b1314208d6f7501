"""Points bucketed in square (2-D) or cubic (3-D) cells: the neighbour grid of fusion, the edge guard and nearest.

Every neighbour search of the depth path asks "which points lie within r of
this one?" of a few thousand points. A grid of cells of side at least r
answers it by reading the query's cell and its neighbours only. The points
are bucketed by a stable counting sort: the finite points of cell ``k`` are
``order[start[k]:start[k + 1]]``, in ascending index. The cells are laid out
row by row (x fastest), so the cells of one row from column ``a_lo`` to
``a_hi`` are one span of ``order`` (:func:`row_span`).

Cell ``(a, b, c)`` holds the points with ``floor(x / cell) - ix0 == a``,
``floor(y / cell) - iy0 == b`` and ``floor(z / cell) - iz0 == c`` (``z``
and ``c`` 0 for 2-D points): the cell boundaries are multiples of ``cell``,
wherever the points are. :class:`Grid` carries that geometry by name, and
:class:`Buckets` the grid with its two index arrays; numba types both
(:data:`GRID_TYPE`, :data:`BUCKETS_TYPE`), so kernels take them as one
argument each and read ``buckets.grid.cell``, not ``geo[0]``.

The kernels that search the buckets use the inline helpers below
(:func:`axis_cell`, :func:`cell_span`, :func:`row_cells`, :func:`row_span`);
:func:`bucket` builds the buckets. A kernel takes its arrays out of the
named tuple once, before its loops (``order = cells.order``), and hands the
helpers the grid and ``start``: an array read from the tuple inside a loop
is a new reference each time, and the reference counting made the fusion
searches twice as slow. The numpy twin of the sort is
``tests/reference.py``'s ``bucket_reference``.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba as _nb
import numpy as np
from numba import types as _nt
from numpy.typing import NDArray

from ._arrays import readonly as _ro

__all__ = ["Grid", "Buckets", "GRID_TYPE", "BUCKETS_TYPE", "MAX_CELLS", "MAX_CELLS_ACROSS", "bucket", "grid_of",
           "bounds", "axis_cell", "cell_key", "cell_span", "row_cells", "row_span"]

#: A grid never has more cells than this: ``start`` is 8 bytes a cell, and a prefix sum over
#: it costs ~1 ms per million cells. :func:`grid_of` widens the cells to stay below.
MAX_CELLS = 1 << 22

#: What fusion and the edge guard pass as ``max_across``: cells of at least 1/2000 of the points'
#: extent, so that a tiny search radius cannot ask for a huge grid.
MAX_CELLS_ACROSS = 2000

#: Cell indices are computed in float64 before they become integers: beyond this they are not exact.
_MAX_INDEX = float(1 << 52)


class Grid(NamedTuple):
    """The geometry of a grid of square (2-D) or cubic (3-D) cells.

    Cell ``(a, b, c)``, ``0 <= a < nx`` etc., holds the points with
    ``floor(x / cell) - ix0 == a``, ``floor(y / cell) - iy0 == b``,
    ``floor(z / cell) - iz0 == c``. A 2-D grid has ``iz0 = 0, nz = 1``; one
    over no finite point has ``nx = ny = nz = 0``.
    """

    cell: float  #: side of a cell, in the points' unit
    ix0: int  #: ``floor(x / cell)`` of the first column of cells
    iy0: int  #: ``floor(y / cell)`` of the first row
    iz0: int  #: ``floor(z / cell)`` of the first layer (0 in 2-D)
    nx: int  #: columns
    ny: int  #: rows
    nz: int  #: layers (1 in 2-D)


class Buckets(NamedTuple):
    """Points bucketed in the cells of ``grid`` (see the module docstring)."""

    grid: Grid
    #: (M,) int64, read-only: the indices of the M finite points, cell after cell (x fastest, then y,
    #: then z), ascending within a cell
    order: NDArray[np.int64]
    #: (nx * ny * nz + 1,) int64, read-only: cell k's points are ``order[start[k]:start[k + 1]]``
    start: NDArray[np.int64]
    #: (M, D) float64, read-only: the points in bucket order, ``points[s] == input[order[s]]``, so that
    #: a kernel reading cell after cell reads consecutive memory
    points: NDArray[np.float64]


#: numba's type of a :class:`Grid` (a named tuple of a float64 and six int64).
GRID_TYPE = _nt.NamedTuple((_nt.float64,) + (_nt.int64,) * 6, Grid)
_I8_1D_RO = _nt.Array(_nt.int64, 1, "C", readonly=True)
#: numba's type of a :class:`Buckets` as :func:`bucket` returns it (read-only arrays).
_F8_2D_RO = _nt.Array(_nt.float64, 2, "C", readonly=True)
BUCKETS_TYPE = _nt.NamedTuple((GRID_TYPE, _I8_1D_RO, _I8_1D_RO, _F8_2D_RO), Buckets)


# ---------------------------------------------------------------------------
# Inline helpers for the kernels that search buckets (compiled into each caller)


@_nb.njit(cache=True, nogil=True, inline="always")
def axis_cell(x, cell, i0, n):  # pragma: no cover - compiled
    """The cell index along one axis (of ``n`` cells) of the coordinate ``x``: ``floor(x / cell) - i0``.

    Clamped to ``-2**40 .. n + 2**40`` (NaN: ``-2**40``), so that a coordinate
    far outside the grid, or not finite, gets an index that is outside it,
    still outside after any offset a look-up adds, and fits an int64.
    """
    f = np.floor(x / cell) - i0
    if f >= n + 1099511627776.0:  # 2**40
        return n + 1099511627776
    if f > -1099511627776.0:  # False for NaN
        return int(f)
    return -1099511627776


@_nb.njit(cache=True, nogil=True, inline="always")
def cell_key(grid, a, b, c):  # pragma: no cover - compiled
    """The index into ``start`` of cell ``(a, b, c)`` (inside the grid)."""
    return (c * grid.ny + b) * grid.nx + a


@_nb.njit(cache=True, nogil=True, inline="always")
def cell_span(grid, start, a, b, c):  # pragma: no cover - compiled
    """``(lo, hi)``: cell ``(a, b, c)``'s points are ``order[lo:hi]`` (``start``: the buckets'); ``(0, 0)``
    outside the grid."""
    if a < 0 or b < 0 or c < 0 or a >= grid.nx or b >= grid.ny or c >= grid.nz:
        return 0, 0
    k = cell_key(grid, a, b, c)
    return start[k], start[k + 1]


@_nb.njit(cache=True, nogil=True, inline="always")
def row_cells(grid, x_lo, x_hi):  # pragma: no cover - compiled
    """``(a_lo, a_hi)``: the columns of cells that ``[x_lo, x_hi]`` touches, clipped to the grid; ``(0, -1)``
    when it touches none (or is not finite).

    In float, with one test, before any integer is made: the edge guard
    calls this for every row of cells of every query, and two axis_cell
    calls with their clamps took 6 % of its time.
    """
    f_lo = np.floor(x_lo / grid.cell) - grid.ix0
    f_hi = np.floor(x_hi / grid.cell) - grid.ix0
    if not (f_lo <= f_hi and f_hi >= 0.0 and f_lo <= grid.nx - 1.0):  # False for NaN
        return 0, -1
    return int(max(f_lo, 0.0)), int(min(f_hi, grid.nx - 1.0))


@_nb.njit(cache=True, nogil=True, inline="always")
def row_span(grid, start, a_lo, a_hi, b, c):  # pragma: no cover - compiled
    """``(lo, hi)``: the points of the cells ``a_lo..a_hi`` (clipped) of row ``b`` of layer ``c``, which are
    consecutive: ``order[lo:hi]``; ``(0, 0)`` when none of those cells is in the grid."""
    a_lo = max(a_lo, 0)
    a_hi = min(a_hi, grid.nx - 1)
    if a_lo > a_hi or b < 0 or c < 0 or b >= grid.ny or c >= grid.nz:
        return 0, 0
    return start[cell_key(grid, a_lo, b, c)], start[cell_key(grid, a_hi, b, c) + 1]


# ---------------------------------------------------------------------------
# Building the buckets


@_nb.njit(_nt.float64[:, ::1](_F8_2D_RO), cache=True, nogil=True)
def _bounds_kernel(points):  # pragma: no cover - compiled
    """(2, D): per axis the least and the greatest coordinate of the points (rows) whose D coordinates are all
    finite; (inf, -inf) when none is. One pass: numpy's reductions along an (N, D) array's first axis
    are slow, and would need the finite mask first. A loop per D, with the coordinates in scalars: a
    loop over the axes inside took 3x as long (0.07 ms for 14,000 points in 2-D, against 0.02)."""
    d = points.shape[1]
    x_lo = y_lo = z_lo = np.inf
    x_hi = y_hi = z_hi = -np.inf
    if d == 2:
        for i in range(points.shape[0]):
            x, y = points[i, 0], points[i, 1]
            if math.isfinite(x) and math.isfinite(y):
                x_lo, x_hi = min(x_lo, x), max(x_hi, x)
                y_lo, y_hi = min(y_lo, y), max(y_hi, y)
    else:
        for i in range(points.shape[0]):
            x, y, z = points[i, 0], points[i, 1], points[i, 2]
            if math.isfinite(x) and math.isfinite(y) and math.isfinite(z):
                x_lo, x_hi = min(x_lo, x), max(x_hi, x)
                y_lo, y_hi = min(y_lo, y), max(y_hi, y)
                z_lo, z_hi = min(z_lo, z), max(z_hi, z)
    out = np.empty((2, d))
    out[0, 0], out[1, 0], out[0, 1], out[1, 1] = x_lo, x_hi, y_lo, y_hi
    if d == 3:
        out[0, 2], out[1, 2] = z_lo, z_hi
    return out


@_nb.njit(_nt.int64(_F8_2D_RO, GRID_TYPE, _nt.int64[::1], _nt.int64[::1], _nt.float64[:, ::1]),
          cache=True, nogil=True)
def _bucket_kernel(points, grid, order, start, placed):  # pragma: no cover - compiled
    """Counting sort of the finite points (N, D = 2 or 3) by cell into ``order`` (N,; the first M filled),
    ``start`` (cells + 1, zeros on entry) and ``placed`` (N, D; the first M rows: the points in bucket
    order); returns M. Stable: ascending index within a cell. O(N + cells).

    numpy's argsort and searchsorted took ~0.5 ms a call at 4,400 points, this ~0.02. ``start`` serves
    as the fill pointers and is shifted back after: a copy of it (8 bytes a cell) allocated in the
    kernel cost 1 ms a call for the 150,000 cells of a 3-D grid, the whole sort 0.25. The points are
    copied as they are placed (read in order, written scattered), the way the edge guard's own
    sort did: gathering them afterwards through ``order`` is a random read per point.
    """
    n, d = points.shape
    key = np.empty(n, dtype=np.int64)
    cell, nx, ny, nz = grid.cell, grid.nx, grid.ny, grid.nz
    # Finite points are inside by construction (grid_of); the others fail the range tests (NaN
    # compares false), in float, so that no index is made of them. axis_cell's clamps are for
    # queries, which may be anywhere: here they cost a third of the sort.
    if d == 2:
        for i in range(n):
            fa = np.floor(points[i, 0] / cell) - grid.ix0
            fb = np.floor(points[i, 1] / cell) - grid.iy0
            if 0 <= fa < nx and 0 <= fb < ny:
                key[i] = int(fb) * nx + int(fa)
                start[key[i] + 1] += 1
            else:
                key[i] = -1
    else:
        for i in range(n):
            fa = np.floor(points[i, 0] / cell) - grid.ix0
            fb = np.floor(points[i, 1] / cell) - grid.iy0
            fc = np.floor(points[i, 2] / cell) - grid.iz0
            if 0 <= fa < nx and 0 <= fb < ny and 0 <= fc < nz:
                key[i] = (int(fc) * ny + int(fb)) * nx + int(fa)
                start[key[i] + 1] += 1
            else:
                key[i] = -1
    for k in range(start.shape[0] - 1):
        start[k + 1] += start[k]
    # start[k] is where cell k begins; each point placed moves it on, to where cell k + 1 begins ...
    for i in range(n):
        k = key[i]
        if k >= 0:
            s = start[k]
            order[s] = i
            placed[s, 0] = points[i, 0]
            placed[s, 1] = points[i, 1]
            if d == 3:
                placed[s, 2] = points[i, 2]
            start[k] = s + 1
    # ... so that start[k] now holds what start[k + 1] should: shifted back by one cell.
    for k in range(start.shape[0] - 1, 0, -1):
        start[k] = start[k - 1]
    start[0] = 0
    return start[-1]


def bounds(points: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]] | None:
    """``(lo, hi)``, each (D,): the least and the greatest coordinate per axis of the points (N, 2 or 3) whose
    coordinates are all finite; None if none are. (One pass in numba: ``points.min(axis=0)`` and
    ``max`` took 0.5 ms for 4,000 points in 3-D, this 0.03.)"""
    b = _bounds_kernel(_as_points(points))
    return None if not b[0, 0] <= b[1, 0] else (b[0], b[1])


def _as_points(points: NDArray) -> NDArray[np.float64]:
    p = np.asarray(points)
    if p.ndim != 2 or p.shape[1] not in (2, 3):
        raise ValueError(f"bucket expects points of shape (N, 2) or (N, 3), got {p.shape}; pass x, y (and z) "
                         f"as columns, e.g. np.column_stack([x, y])")
    return _ro(p, np.float64)


def grid_of(points: NDArray[np.float64], cell: float, max_across: int | None = None,
            max_cells: int = MAX_CELLS) -> Grid:
    """The smallest grid of cells of side ``cell`` (or wider, see below) that holds every finite point.

    Parameters
    ----------
    points : ndarray, shape (N, 2) or (N, 3), float
        The points; rows with a coordinate that is not finite are left out.
    cell : float
        Side of a cell (>= 0), in the points' unit: the radius of a 3 x 3 (3 x 3 x 3) look-up. 0 only
        with ``max_across`` and points that do not all coincide.
    max_across : int, optional
        The side is at least the points' largest extent (over the axes) / ``max_across``, so that
        a tiny ``cell`` cannot ask for a huge grid: ``max(cell, extent / max_across)``.
    max_cells : int
        Cells are widened until the grid has at most this many (a no-op for any realistic
        ``cell``; it bounds the memory a degenerate cloud could ask for).

    Returns
    -------
    Grid
        ``cell`` is the side chosen (``>= cell``); for no finite point, ``nx = ny = nz = 0``.
    """
    p = _as_points(points)
    if not (cell >= 0 and math.isfinite(cell)):
        raise ValueError(f"bucket cell must be a finite length >= 0 in the points' unit, got {cell!r}; it is "
                         f"the search radius of the caller (fusion radius, guard radius, link distance)")
    bounds = _bounds_kernel(p)
    d = p.shape[1]
    if not bounds[0, 0] <= bounds[1, 0]:  # no finite point
        return Grid(max(float(cell), 1.0), 0, 0, 0, 0, 0, 0)
    lo = [float(v) for v in bounds[0]]
    hi = [float(v) for v in bounds[1]]
    side = float(cell)
    if max_across:
        side = max(side, max(h - low for low, h in zip(lo, hi)) / max_across)
    if not side > 0:
        raise ValueError(f"bucket: cell {cell!r} for points that all coincide (extent 0) makes cells of side 0; "
                         "give a cell > 0")
    while True:
        i_lo = [math.floor(v / side) for v in lo]
        i_hi = [math.floor(v / side) for v in hi]
        if max(abs(v) for v in i_lo + i_hi) >= _MAX_INDEX:
            raise ValueError(f"bucket: coordinates up to {max(map(abs, lo + hi)):.6g} are more than 2**52 cells "
                             f"of side {side:.6g} from the origin, beyond exact cell indices; give the points in "
                             f"a frame near them or a larger cell")
        counts = [h - low + 1 for low, h in zip(i_lo, i_hi)]
        total = math.prod(counts)
        if total <= max_cells:
            break
        side *= (total / max_cells) ** (1.0 / d) * (1.0 + 1e-9)  # usually one step; the loop makes sure
    if d == 2:
        return Grid(side, i_lo[0], i_lo[1], 0, counts[0], counts[1], 1)
    return Grid(side, i_lo[0], i_lo[1], i_lo[2], counts[0], counts[1], counts[2])


def bucket(points: NDArray[np.float64], cell: float, max_across: int | None = None,
           max_cells: int = MAX_CELLS) -> Buckets:
    """Bucket the finite points in the cells of :func:`grid_of` ``(points, cell, max_across, max_cells)``.

    Parameters
    ----------
    points : ndarray, shape (N, 2) or (N, 3), float
        The points, in any unit (mm for fusion and nearest, px for the edge guard).
    cell, max_across, max_cells
        As :func:`grid_of`'s.

    Returns
    -------
    Buckets
        The grid; ``order`` (M,) and ``start`` (cells + 1,), int64: cell ``k``'s points are
        ``order[start[k]:start[k + 1]]``, ascending; and ``points`` (M, D), float64, the points
        in that order. All read-only (the kernels' signatures take read-only arrays, and
        threads share them).
    """
    p = _as_points(points)
    grid = grid_of(p, cell, max_across, max_cells)
    order = np.empty(p.shape[0], dtype=np.int64)
    start = np.zeros(grid.nx * grid.ny * grid.nz + 1, dtype=np.int64)
    placed = np.empty(p.shape)
    m = _bucket_kernel(p, grid, order, start, placed)
    return Buckets(grid, _ro(order[:m], np.int64), _ro(start, np.int64), _ro(placed[:m], np.float64))
