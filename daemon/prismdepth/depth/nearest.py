"""The nearest object in a depth frame (paper 001, section IV), on sparse 3-D points.

Paper 001 segments its target from a dense point cloud: keep the points
within a depth band (the ROI), binarise, fill holes, clean with a
morphological opening (diamond element), then take the region's centre of
gravity. prismdepth's frames are sparse points (one per 5 x 5 pixel cell),
so the equivalent is done on the points themselves:

1. **ROI**: keep the points with ``z_min_mm <= Z <= z_max_mm`` (optional).
2. **Regions**: link every two points closer than ``link_mm`` in 3-D and take
   the connected components. Linking across gaps of up to ``link_mm`` is
   the hole filling; dropping components of fewer than ``min_points`` is
   the opening (isolated false matches vanish).
3. **Nearest**: the component whose near surface (its 10th percentile of Z)
   is nearest wins.
4. **Depth band**: of that component, keep the points within ``band_mm``
   behind its near surface, so an object touching the wall behind it is not
   merged with the whole wall.
5. Report the centre of gravity (mean X, Y, Z), the extent (5th..95th
   percentile per axis: a stray point does not stretch it) and the count.

``link_mm=None`` takes 3x the median nearest-neighbour spacing of the
points, so the same call works at any resolution.

Both neighbour searches run on the shared cubic cells of
:mod:`~prismdepth.depth.buckets` (numba, no scipy on the daemon's path): the
nearest-neighbour distances by shells of cells around each point, widened
until no unread cell can hold a nearer point; the links in cells of side
``link_mm``, where a point's 27 cells hold every point within ``link_mm``,
joined by a union-find. They give what ``scipy.spatial.cKDTree``'s
``query(p, k=2)`` and ``query_pairs(link_mm)`` with
``scipy.sparse.csgraph.connected_components`` gave (the same squared
distances, ``dx^2 + dy^2 + dz^2 <= link_mm^2``, and components numbered in
the order of their first point); ``tests/reference.py`` keeps that scipy
version as the twin.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numba as _nb
import numpy as np
from numba import types as _nt
from numpy.typing import NDArray

from ._arrays import readonly as _ro
from .buckets import BUCKETS_TYPE, Buckets, axis_cell, bounds, bucket, cell_span, row_span

__all__ = ["NearestObject", "nearest_object", "nearest_distances", "link_components"]


@dataclass(frozen=True)
class NearestObject:
    """The nearest object of a frame. ``found`` False (and NaNs, count 0) when there is none.

    Attributes
    ----------
    centroid_mm : (X, Y, Z)
        Centre of gravity of the object's points, mm, camera frame.
    extent_min_mm, extent_max_mm : (X, Y, Z)
        5th and 95th percentiles of the object's points per axis, mm.
    near_mm : float
        Z of the object's near surface (10th percentile), mm.
    points : int
        How many points the object has.
    indices : tuple of int
        Indices of those points in the input arrays (not in :meth:`to_dict`).
    """

    found: bool
    centroid_mm: tuple[float, float, float]
    extent_min_mm: tuple[float, float, float]
    extent_max_mm: tuple[float, float, float]
    near_mm: float
    points: int
    indices: tuple[int, ...] = ()

    def to_dict(self) -> dict:
        """A small JSON-ready dict (what the daemon's ``nearest`` topic would carry)."""
        d = asdict(self)
        d.pop("indices")
        for k in ("centroid_mm", "extent_min_mm", "extent_max_mm"):
            d[k] = [None if not np.isfinite(v) else float(v) for v in d[k]]
        d["near_mm"] = None if not np.isfinite(self.near_mm) else float(self.near_mm)
        return d


_NAN3 = (float("nan"),) * 3
NOTHING = NearestObject(False, _NAN3, _NAN3, _NAN3, float("nan"), 0)


def nearest_object(x_mm: NDArray, y_mm: NDArray, z_mm: NDArray, *, z_min_mm: float | None = None,
                   z_max_mm: float | None = None, band_mm: float = 150.0, link_mm: float | None = None,
                   min_points: int = 20) -> NearestObject:
    """Segment the nearest object of one frame's points and report its centroid, extent and size.

    Parameters
    ----------
    x_mm, y_mm, z_mm : ndarray, shape (N,)
        The frame's points (e.g. one ``seq`` of a depth file); NaNs are ignored.
    z_min_mm, z_max_mm : float, optional
        The region of interest in Z (paper 001's depth band for its target).
    band_mm : float
        Depth of an object behind its near surface, mm.
    link_mm : float, optional
        Points at most this far apart, mm, belong to one region (default: 3x
        the median nearest-neighbour spacing).
    min_points : int
        Smaller regions are noise.
    """
    x, y, z = (np.asarray(a, dtype=np.float64).ravel() for a in (x_mm, y_mm, z_mm))
    if not x.shape == y.shape == z.shape:
        raise ValueError(f"x_mm, y_mm, z_mm must have one length; found {x.shape}, {y.shape}, {z.shape}")
    if band_mm <= 0 or min_points < 1:
        raise ValueError(f"band_mm must be > 0 and min_points >= 1; found {band_mm}, {min_points}")
    if link_mm is not None and not link_mm >= 0:
        raise ValueError(f"link_mm must be a distance >= 0 mm, or None for 3x the median spacing; found {link_mm}")
    keep = np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
    if z_min_mm is not None:
        keep &= z >= z_min_mm
    if z_max_mm is not None:
        keep &= z <= z_max_mm
    idx = np.flatnonzero(keep)
    if idx.size < min_points:
        return NOTHING
    p = _ro(np.column_stack([x[idx], y[idx], z[idx]]), np.float64)
    if link_mm is None:
        link_mm = 3.0 * float(np.median(nearest_distances(p)))
    labels = link_components(p, float(link_mm))
    counts = np.bincount(labels)
    best, best_near = -1, np.inf
    for lab in np.flatnonzero(counts >= min_points):
        near = float(np.percentile(p[labels == lab, 2], 10))
        if near < best_near:
            best, best_near = lab, near
    if best < 0:
        return NOTHING
    sel = (labels == best) & (p[:, 2] <= best_near + band_mm)
    q = p[sel]
    if q.shape[0] < min_points:
        return NOTHING
    lo = np.percentile(q, 5, axis=0)
    hi = np.percentile(q, 95, axis=0)
    return NearestObject(True, tuple(float(v) for v in q.mean(axis=0)), tuple(float(v) for v in lo),
                         tuple(float(v) for v in hi), best_near, int(q.shape[0]), tuple(int(i) for i in idx[sel]))


# ---------------------------------------------------------------------------
# The neighbour searches (numba, on the shared cells); their scipy twin is in tests/reference.py

#: The cells of the nearest-neighbour search are this many times the spacing the points would have
#: if they covered their box's X-Y extent evenly (a depth frame's points are a surface seen along Z).
#: Medians of 45 on bench-a's fused sphere-box-wall / slanted-30deg (4,144 / 5,586 points), load ~2
#: on 2 cores: 1 -> 3.9 / 3.8 ms, 1.5 -> 2.6 / 3.1, 2 -> 2.4 / 3.0, 3 -> 2.4 / 3.1.
_NN_CELL_SPACINGS = 2.0


def _cells_of(p: NDArray[np.float64], cell: float) -> Buckets:
    """``p`` (N, 3) bucketed in cells of side ``cell``; every point must be finite (the kernels work on
    positions in bucket order, ``cells.points``, and ``cells.order`` takes a position back to an index)."""
    cells = bucket(p, cell)
    if cells.order.shape[0] != p.shape[0]:
        raise ValueError(f"nearest: expected finite points, found {p.shape[0] - cells.order.shape[0]} of "
                         f"{p.shape[0]} with a coordinate that is not; drop them first (nearest_object does)")
    return cells


@_nb.njit(cache=True, nogil=True, inline="always")
def _closer(sp, lo, hi, s, best):  # pragma: no cover - compiled
    """The least of ``best`` and the squared distances from ``sp[s]`` to ``sp[lo:hi]`` but itself."""
    x, y, z = sp[s, 0], sp[s, 1], sp[s, 2]
    mid = min(max(s, lo), hi)  # s itself is skipped by splitting the span, not by a test per point
    for t in range(lo, mid):
        dx = sp[t, 0] - x
        dy = sp[t, 1] - y
        dz = sp[t, 2] - z
        best = min(best, dx * dx + dy * dy + dz * dz)  # in this order: cKDTree's sum, bit for bit
    for t in range(max(mid, s + 1), hi):
        dx = sp[t, 0] - x
        dy = sp[t, 1] - y
        dz = sp[t, 2] - z
        best = min(best, dx * dx + dy * dy + dz * dz)
    return best


@_nb.njit(cache=True, nogil=True, inline="always")
def _wall(x, side, i0, a):  # pragma: no cover - compiled
    """Distance from ``x`` to the nearer boundary of its cell ``a`` along one axis."""
    return min(x - (i0 + a) * side, (i0 + a + 1) * side - x)


@_nb.njit(_nt.void(BUCKETS_TYPE, _nt.float64[::1]), cache=True, nogil=True)
def _nearest_distances_kernel(cells, out):  # pragma: no cover - compiled
    """Per point (``cells``: every point): the distance to its nearest other point (inf for a lone point),
    exactly, into ``out`` at the point's index.

    Reads the shells of cells around the point's cell (Chebyshev ring 0, 1,
    ...) until the nearest found is nearer than any unread cell can be:
    after ring R, its distance to the boundary of its own cell plus R
    sides (less a hair for rounding in the cell boundaries). A point alone
    in a wide empty region would read many empty cells: once the cells read
    outnumber the points, it reads every point instead.
    """
    g, order, start, sp = cells.grid, cells.order, cells.start, cells.points
    side = g.cell
    n = sp.shape[0]
    n_rings = max(g.nx, max(g.ny, g.nz))
    for s in range(n):
        x, y, z = sp[s, 0], sp[s, 1], sp[s, 2]
        a = axis_cell(x, side, g.ix0, g.nx)
        b = axis_cell(y, side, g.iy0, g.ny)
        c = axis_cell(z, side, g.iz0, g.nz)
        wall = min(_wall(x, side, g.ix0, a), min(_wall(y, side, g.iy0, b), _wall(z, side, g.iz0, c)))
        wall -= 1e-9 * (side + abs(x) + abs(y) + abs(z))
        best = np.inf
        read = 0
        for ring in range(n_rings + 1):
            if read > n:
                best = _closer(sp, 0, n, s, best)
                break
            for dc in range(-ring, ring + 1):
                for db in range(-ring, ring + 1):
                    if abs(dc) == ring or abs(db) == ring:  # a whole row of the shell: one span
                        lo, hi = row_span(g, start, a - ring, a + ring, b + db, c + dc)
                        best = _closer(sp, lo, hi, s, best)
                    else:  # a row through the shell's inside: its two end cells only
                        lo, hi = cell_span(g, start, a - ring, b + db, c + dc)
                        best = _closer(sp, lo, hi, s, best)
                        lo, hi = cell_span(g, start, a + ring, b + db, c + dc)
                        best = _closer(sp, lo, hi, s, best)
            read += (2 * ring + 1) ** 3 - (2 * ring - 1) ** 3 if ring > 0 else 1
            reach = wall + ring * side
            if reach > 0 and best <= reach * reach:
                break
        out[order[s]] = math.sqrt(best)


def nearest_distances(p: NDArray[np.float64]) -> NDArray[np.float64]:
    """Distance from each point to its nearest other point, mm (inf for a lone point; 0 for a duplicate).

    Parameters
    ----------
    p : ndarray, shape (N, 3), float
        Points, mm, all finite.

    Returns
    -------
    ndarray, shape (N,), float64
        As ``cKDTree(p).query(p, k=2)[0][:, 1]``, bit for bit.
    """
    p = _ro(p, np.float64)
    n = p.shape[0]
    out = np.empty(n)
    if n == 0:
        return out
    box = bounds(p)
    if box is None:
        raise ValueError(f"nearest: expected finite points, found none of {n}; drop them first (nearest_object "
                         f"does)")
    e = box[1] - box[0]
    # The spacing over the X-Y extent; a degenerate box falls back to its longest side per point.
    area = float(e[0] * e[1])
    spacing = math.sqrt(area / n) if area > 0 else float(e.max()) / n
    cells = _cells_of(p, _NN_CELL_SPACINGS * spacing if spacing > 0 else 1.0)
    _nearest_distances_kernel(cells, out)
    return out


@_nb.njit(cache=True, nogil=True, inline="always")
def _root(parent, i):  # pragma: no cover - compiled
    """The root of ``i``'s tree, halving the path on the way (each node visited then points to its grandparent)."""
    while parent[i] != i:
        parent[i] = parent[parent[i]]
        i = parent[i]
    return i


@_nb.njit(_nt.void(BUCKETS_TYPE, _nt.float64, _nt.int64[::1]), cache=True, nogil=True)
def _link_kernel(cells, link, labels):  # pragma: no cover - compiled
    """Connected components of the points linked when ``dx^2 + dy^2 + dz^2 <= link^2``, into ``labels``.

    ``cells``: every point, in cells of side >= ``link``, so that the 27
    cells around a point's hold all its links (the three cells of a row are
    one span). A union-find over positions in bucket order, each pair once
    (from its earlier position); then ``labels`` (by index) numbers the
    components 0, 1, ... in the order of their least index, as scipy's
    connected_components does.
    """
    g, order, start, sp = cells.grid, cells.order, cells.start, cells.points
    n = sp.shape[0]
    link2 = link * link
    parent = np.arange(n)
    for s in range(n):
        a = axis_cell(sp[s, 0], g.cell, g.ix0, g.nx)
        b = axis_cell(sp[s, 1], g.cell, g.iy0, g.ny)
        c = axis_cell(sp[s, 2], g.cell, g.iz0, g.nz)
        for dc in range(-1, 2):
            for db in range(-1, 2):
                lo, hi = row_span(g, start, a - 1, a + 1, b + db, c + dc)
                for t in range(max(lo, s + 1), hi):  # the pairs (s, t > s): each once, and no branch
                    dx = sp[t, 0] - sp[s, 0]
                    dy = sp[t, 1] - sp[s, 1]
                    dz = sp[t, 2] - sp[s, 2]
                    if dx * dx + dy * dy + dz * dz <= link2:
                        rs = _root(parent, s)
                        rt = _root(parent, t)
                        if rs < rt:
                            parent[rt] = rs
                        elif rt < rs:
                            parent[rs] = rt
    position = np.empty(n, dtype=np.int64)
    for s in range(n):
        position[order[s]] = s
    label_of_root = np.full(n, -1, dtype=np.int64)
    k = 0
    for i in range(n):  # by index: a component is numbered when its least index comes
        r = _root(parent, position[i])
        if label_of_root[r] < 0:
            label_of_root[r] = k
            k += 1
        labels[i] = label_of_root[r]


def link_components(p: NDArray[np.float64], link_mm: float) -> NDArray[np.int64]:
    """Label the connected components of the points linked when at most ``link_mm`` apart.

    Parameters
    ----------
    p : ndarray, shape (N, 3), float
        Points, mm, all finite.
    link_mm : float
        Link distance, mm (>= 0; inf links every point).

    Returns
    -------
    ndarray, shape (N,), int64
        Component of each point, numbered 0, 1, ... in the order of their
        least index: scipy's ``connected_components`` of the graph of
        ``cKDTree(p).query_pairs(link_mm)``.
    """
    p = _ro(p, np.float64)
    n = p.shape[0]
    if n < 2 or link_mm == math.inf:
        return np.zeros(n, dtype=np.int64)
    labels = np.empty(n, dtype=np.int64)
    # A hair over link_mm: a pair exactly link_mm apart can then not fall two cells apart by rounding.
    cells = _cells_of(p, link_mm * (1.0 + 1e-9) if link_mm > 0 else 1.0)
    _link_kernel(cells, float(link_mm), labels)
    return labels
