"""Drop fused points at depth discontinuities: a guard band around depth edges.

A point's depth comes from a (2 r + 1)^2 patch (r = ``DepthParams.patch_radius_px``).
Where that patch straddles a depth edge, the matcher takes the depth of
whichever surface dominates the patch: a wall pixel beside an object gets
the object's depth ("foreground fattening"). Where the wall behind the
object is hidden from the other half's viewpoint, its pixels match
whatever they can find, usually the object (the half-occluded band). On
the benchmark's sphere-and-box scene these points are a few per cent of
the points, and most of the RMS error. Their own depth looks fine: two or
three bands agree on it, because every band sees the same patch.

What gives them away is their neighbourhood in the image. Within a guard
radius of such a point there are points of the *other* surface: correct
points on the far side of the edge, whose own patches do not reach the
edge. A point at most one patch reach (r + 1 px, the bilinear taps) from
an edge has the nearest far-side point whose patch clears the edge within
2 (r + 1) px, and, one candidate point per ``cell_px`` block, within
another ``cell_px``. Hence the default guard radius 2 (r + 1) + cell_px
(19 px with the defaults).

The test, per fused point: count the band points (every band's, before
fusion, including points that only one band found) within the guard
radius whose depth differs from the point's by more than ``tol_rel`` of it.
If at least ``min_points`` do, the point is dropped, not replaced: near an
edge nothing says which surface the point's own pixel is on.
``min_points`` is one more than the number of bands, so that one false
match repeated in every band (three band points at one wrong depth) does
not remove its neighbours; the false match itself is removed by its many
disagreeing neighbours. ``tol_rel`` (10 %) is above the matcher's noise
(on the benchmark planes, 0-0.7 % of a band's points are off by more
than 8 %) and below the depth steps that cause the damage (the sphere and
the box are 345-450 mm, 30-40 % of the wall's distance, nearer than the
wall). A 10 % difference over the guard radius is also the depth change
across 19 px of a surface inclined ~80 deg to the view (at a 1250 px focal
length): only grazing surfaces are cut.

The nearest relative in dense stereo is the speckle filter (OpenCV's
``filterSpeckles``, which the virtual-stereo baseline runs): it removes
small regions whose disparity differs from their surroundings by more than
a step. This guard also removes those (an isolated false match has many
disagreeing neighbours), and in addition the band on *both* sides of every
step, where the region is not small but the patch straddles. The count
kernel is numba (GIL released); its numpy twin is in tests/reference.py.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba as _nb
import numpy as np
from numba import types as _nt
from numpy.typing import NDArray

from ._arrays import readonly as _ro
from ._threads import share
from .buckets import BUCKETS_TYPE, MAX_CELLS_ACROSS, Buckets, axis_cell, bucket, cell_key, row_cells
from .fuse import BandPoints, FusedPoints

__all__ = ["default_guard_radius_px", "edge_conflicts", "guard_depth_edges"]

#: Relative depth difference beyond which a neighbour counts as another surface (see the module docstring).
DEFAULT_TOL_REL = 0.10


def default_guard_radius_px(radius_px: int, cell_px: int) -> float:
    """Guard radius for patches of half-size ``radius_px`` and one candidate per ``cell_px`` block, px.

    ``2 (radius_px + 1) + cell_px``: see the module docstring.
    """
    return 2.0 * (radius_px + 1) + cell_px


_F8_1D_RO = _nt.Array(_nt.float64, 1, "C", readonly=True)
_F8_2D_RO = _nt.Array(_nt.float64, 2, "C", readonly=True)

#: Cells of side radius / _CELLS_PER_RADIUS (at least 1/MAX_CELLS_ACROSS of the extent). Smaller cells
#: fit the disc better but make shorter loops; on bench-a's sphere-box-wall and plane-980 (~13,000 band
#: points, 3,300-4,000 queries), fastest CPU of 41 at a load average of 3-4: 1 -> 1.6-2.0 ms,
#: 2 -> 1.5-1.8, 4 -> 1.8-2.1, 6 -> 2.2-2.7.
_CELLS_PER_RADIUS = 2
#: edge_conflicts gives a thread at least this many queries: below, the thread costs more than it saves.
_MIN_CHUNK_QUERIES = 500


class _Evidence(NamedTuple):
    """The reference points, bucketed (:mod:`~prismdepth.depth.buckets`) for the count: their (u, v) in
    bucket order are ``cells.points``; their depths in that order, and each cell's depth range. All
    arrays read-only."""

    cells: Buckets
    z: NDArray[np.float64]  #: (M,) the depths of the finite references in bucket order, mm (NaN allowed)
    #: (cells,) each cell's least and greatest depth, NaN depths left out (inf, -inf: none)
    z_lo: NDArray[np.float64]
    z_hi: NDArray[np.float64]


_EVIDENCE_TYPE = _nt.NamedTuple((BUCKETS_TYPE,) + (_F8_1D_RO,) * 3, _Evidence)


@_nb.njit(_nt.UniTuple(_nt.float64[::1], 3)(_F8_1D_RO, BUCKETS_TYPE), cache=True, nogil=True)
def _evidence_kernel(ref_z, cells):  # pragma: no cover - compiled
    """``(z, z_lo, z_hi)`` of :class:`_Evidence`: the references' depths in bucket order, and each cell's
    depth range (a query whose tolerance band holds a cell's whole range needs none of its points,
    which on a smooth surface is most cells)."""
    order, start = cells.order, cells.start
    sz = np.empty(start[-1])
    z_lo = np.full(start.shape[0] - 1, np.inf)
    z_hi = np.full(start.shape[0] - 1, -np.inf)
    for k in range(start.shape[0] - 1):
        lo, hi = np.inf, -np.inf
        for s in range(start[k], start[k + 1]):
            z = ref_z[order[s]]
            sz[s] = z
            if z < lo:  # False for NaN: left out
                lo = z
            if z > hi:
                hi = z
        z_lo[k] = lo
        z_hi[k] = hi
    return sz, z_lo, z_hi


def _evidence(ref_uv: NDArray[np.float64], ref_z: NDArray[np.float64], radius: float) -> _Evidence:
    """The references, (u, v) (N, 2) px and depths (N,) mm, bucketed in cells of side
    ``radius / _CELLS_PER_RADIUS`` (at least 1/MAX_CELLS_ACROSS of their extent); those whose u or v
    is not finite are left out (nobody's neighbour)."""
    cells = bucket(ref_uv, radius / _CELLS_PER_RADIUS, max_across=MAX_CELLS_ACROSS)
    return _Evidence(cells, *(_ro(a, np.float64) for a in _evidence_kernel(ref_z, cells)))


@_nb.njit(_nt.void(_EVIDENCE_TYPE, _F8_2D_RO, _F8_1D_RO, _nt.float64, _nt.float64, _nt.int64[::1]),
          cache=True, nogil=True)
def _conflicts_kernel(ev, q_uv, q_z, radius, tol_rel, out):  # pragma: no cover - compiled
    """Per query: how many reference points within ``radius`` lie more than ``tol_rel * |z|`` from its depth.

    In each row of cells within reach of the query, reads the cells under
    the disc's chord at the row's nearest v (consecutive cells: one span of
    the references in bucket order), skipping each cell whose depth range
    lies within the tolerance of the query's. Squared distances:
    ``du^2 + dv^2 <= radius^2``, as the twin computes them. A query whose
    u or v is not finite counts 0; a NaN depth never counts, as every
    comparison with it is false.
    """
    g, start, uv = ev.cells.grid, ev.cells.start, ev.cells.points
    sz, z_lo, z_hi = ev.z, ev.z_lo, ev.z_hi
    side = g.cell
    reach = int(math.ceil(radius / side))
    r2 = radius * radius
    # The spans are widened by a hair so that rounding cannot skip a point at exactly ``radius``.
    r2_cells = r2 * (1.0 + 1e-9) + 1e-9
    for i in range(q_uv.shape[0]):
        out[i] = 0
        pu, pv, pz = q_uv[i, 0], q_uv[i, 1], q_z[i]
        b = axis_cell(pv, side, g.iy0, g.ny)
        if not (math.isfinite(pu) and b >= -reach and b < g.ny + reach):
            continue  # not finite (axis_cell puts a NaN v far outside), or no reference within reach
        ov = pv - (g.iy0 + b) * side  # the query's offset within its row of cells, px
        limit = tol_rel * abs(pz)
        # A cell is skipped only when its range is inside the band by more than rounding: one with a
        # depth at the very limit is tested point by point, as the twin does.
        z_ok_lo = pz - limit * (1.0 - 1e-9)
        z_ok_hi = pz + limit * (1.0 - 1e-9)
        count = 0
        for cb in range(max(b - reach, 0), min(b + reach, g.ny - 1) + 1):
            db = cb - b
            gv = 0.0 if db == 0 else (db * side - ov if db > 0 else ov - (db + 1) * side)
            if gv * gv > r2_cells:
                continue
            # The disc's chord at this row's nearest v: the row's cells from ca_lo to ca_hi are
            # consecutive in memory, so one span of points.
            half = math.sqrt(r2_cells - gv * gv) * (1.0 + 1e-9)
            ca_lo, ca_hi = row_cells(g, pu - half, pu + half)
            for ca in range(ca_lo, ca_hi + 1):
                k = cell_key(g, ca, cb, 0)
                if z_lo[k] >= z_ok_lo and z_hi[k] <= z_ok_hi:
                    continue  # no depth in this cell differs by more than the tolerance (or it is empty)
                for s in range(start[k], start[k + 1]):
                    # The depth test first: it is false for most neighbours, which then need no distance.
                    if abs(sz[s] - pz) > limit:
                        du = uv[s, 0] - pu
                        dv = uv[s, 1] - pv
                        if du * du + dv * dv <= r2:
                            count += 1
        out[i] = count


def edge_conflicts(q_uv_px: NDArray[np.float64], q_z_mm: NDArray[np.float64], ref_uv_px: NDArray[np.float64],
                   ref_z_mm: NDArray[np.float64], radius_px: float, tol_rel: float,
                   threads: int = 1) -> NDArray[np.int64]:
    """Count, per query point, the reference points of another depth within ``radius_px`` in the image.

    Parameters
    ----------
    q_uv_px : ndarray, shape (N, 2), float
        Query points (u, v), px.
    q_z_mm : ndarray, shape (N,), float
        Their depths, mm.
    ref_uv_px : ndarray, shape (M, 2), float
        Reference points (u, v), px (every band's points, for the guard).
    ref_z_mm : ndarray, shape (M,), float
        Their depths, mm.
    radius_px : float
        Neighbourhood radius in the image, px (> 0).
    tol_rel : float
        A reference point counts when ``|z_ref - z_q| > tol_rel * |z_q|`` (> 0).
    threads : int
        Threads sharing the queries, in contiguous chunks (the references are
        bucketed once, before, and the chunks share the buckets). The counts do
        not depend on it.

    Returns
    -------
    ndarray, shape (N,), int64
        The counts. NaN depths never count.
    """
    q_uv = np.ascontiguousarray(q_uv_px, dtype=np.float64).reshape(-1, 2)
    ref_uv = np.ascontiguousarray(ref_uv_px, dtype=np.float64).reshape(-1, 2)
    q_z = np.ascontiguousarray(q_z_mm, dtype=np.float64).ravel()
    ref_z = np.ascontiguousarray(ref_z_mm, dtype=np.float64).ravel()
    if q_z.shape[0] != q_uv.shape[0] or ref_z.shape[0] != ref_uv.shape[0]:
        raise ValueError(f"edge_conflicts expects one depth per point: {q_uv.shape[0]} query points with "
                         f"{q_z.shape[0]} depths, {ref_uv.shape[0]} reference points with {ref_z.shape[0]} depths")
    if not (radius_px > 0 and math.isfinite(radius_px)):
        raise ValueError(f"edge guard radius must be a finite number of px > 0, got {radius_px!r}; "
                         f"the default is 2 (match radius + 1) + cell_px")
    if not (tol_rel > 0 and math.isfinite(tol_rel)):
        raise ValueError(f"edge guard tolerance must be a finite fraction of the depth > 0, got {tol_rel!r}; "
                         f"the default is {DEFAULT_TOL_REL}")
    n = q_uv.shape[0]
    out = np.empty(n, dtype=np.int64)
    ref_uv, ref_z, q_uv, q_z = (_ro(a, np.float64) for a in (ref_uv, ref_z, q_uv, q_z))
    if n == 0:
        return out
    ev = _evidence(ref_uv, ref_z, float(radius_px))
    n_chunks = max(1, min(int(threads), n // _MIN_CHUNK_QUERIES))
    bounds = [n * k // n_chunks for k in range(n_chunks + 1)]

    def run(k):
        lo, hi = bounds[k], bounds[k + 1]
        if hi > lo:
            _conflicts_kernel(ev, q_uv[lo:hi], q_z[lo:hi], float(radius_px), float(tol_rel), out[lo:hi])

    share(run, n_chunks, int(threads))
    return out


def guard_depth_edges(fused: FusedPoints, bands: list[BandPoints], radius_px: float,
                      tol_rel: float = DEFAULT_TOL_REL, min_points: int | None = None,
                      threads: int = 1) -> NDArray[np.bool_]:
    """Which fused points to keep: those with fewer than ``min_points`` band points of another depth near.

    Parameters
    ----------
    fused : FusedPoints
        The fused points of one cycle (their (u, v) in their own band's frame).
    bands : list of BandPoints
        Every band's points of the same cycle, before fusion.
    radius_px : float
        Guard radius in the image, px; see :func:`default_guard_radius_px`.
    tol_rel : float
        Relative depth difference beyond which a band point is another surface.
    min_points : int, optional
        Drop a fused point when at least this many band points within
        ``radius_px`` are another surface. Default: the number of bands + 1.
    threads : int
        Threads sharing the count (:func:`edge_conflicts`); the result does not depend on it.

    Returns
    -------
    ndarray, shape (len(fused),), bool
        True for the points to keep.

    Notes
    -----
    The bands' (u, v) are pooled although glass dispersion shifts a scene
    point's image by a pixel or two from band to band: small against the
    19 px radius.
    """
    if min_points is None:
        min_points = len(bands) + 1
    if int(min_points) < 1:
        raise ValueError(f"edge guard min_points must be >= 1, got {min_points}; the default is the number of "
                         f"bands + 1 ({len(bands) + 1})")
    if len(fused) == 0 or not bands:
        return np.ones(len(fused), dtype=bool)
    ref_uv = np.concatenate([np.column_stack([b.u_px, b.v_px]) for b in bands]).astype(np.float64)
    ref_z = np.concatenate([b.xyz_mm[:, 2] for b in bands]).astype(np.float64)
    counts = edge_conflicts(np.column_stack([fused.u_px, fused.v_px]), fused.xyz_mm[:, 2], ref_uv, ref_z,
                            radius_px, tol_rel, threads)
    return counts < int(min_points)
