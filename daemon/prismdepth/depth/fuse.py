"""Fuse the depths of the three bands of one R/G/B cycle into one point set.

Glass dispersion moves a scene point's image by pixels from band to band, so
the bands do not sample the same pixels; they are joined in the scene
instead: at each point of the anchor band (green, in the middle of the
dispersion), every other band contributes the depth its own points give at
the same (X, Y). A band whose Z is further than ``reject_sigma`` of its
expected error from the median of the bands is rejected as an outlier, and
the rest are averaged with inverse-variance weights. Paper section 4.1: "depth
maps derived from each band can be reliably averaged to increase depth
accuracy". The neighbour searches are numba kernels (GIL released); their
numpy twins are in tests/reference.py.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba as _nb
import numpy as np
from numba import types as _nt
from numpy.typing import NDArray

from ..formats.bands import BANDS
from ._arrays import finite_bbox
from ._arrays import readonly as _ro
from ._threads import share
from .buckets import BUCKETS_TYPE, MAX_CELLS_ACROSS, Buckets, axis_cell, bucket, cell_span

__all__ = ["BandPoints", "FusedPoints", "fuse_bands", "fusion_order", "ANCHOR_BAND"]

#: The band whose points anchor the fused groups: green, in the middle of the dispersion.
ANCHOR_BAND = "green"


def fusion_order(bands) -> list[str]:
    """The bands among ``bands`` (any iterable or mapping of band names) in fusion order: the anchor first, then
    the others in :data:`~prismdepth.formats.bands.BANDS` order (green, red, blue)."""
    have = set(bands)
    return [b for b in (ANCHOR_BAND, *(b for b in BANDS if b != ANCHOR_BAND)) if b in have]


@dataclass(frozen=True)
class BandPoints:
    """Depth points of one band frame (all arrays (N,))."""

    band: str
    u_px: NDArray[np.float64]
    v_px: NDArray[np.float64]
    xyz_mm: NDArray[np.float64]  #: (N, 3)
    sigma_rel: float  #: expected 1-sigma |dZ|/Z of this band (from calibration)
    #: (N,) each point's own expected 1-sigma |dZ|, mm (the matcher's error grows as Z^2, the
    #: calibration's as Z); None: ``sigma_rel * Z`` for every point
    sigma_mm: NDArray[np.float64] | None = None

    def __len__(self) -> int:
        return int(self.u_px.size)

    def sigmas_mm(self) -> NDArray[np.float64]:
        """(N,) the points' 1-sigma |dZ|, mm: ``sigma_mm``, or ``sigma_rel * Z`` where it is not given or not finite."""
        fallback = max(self.sigma_rel, 1e-6) * np.abs(self.xyz_mm[:, 2].astype(np.float64))
        if self.sigma_mm is None:
            return fallback
        own = np.asarray(self.sigma_mm, dtype=np.float64)
        return np.where(np.isfinite(own) & (own > 0), own, fallback)


@dataclass(frozen=True)
class FusedPoints:
    u_px: NDArray[np.float32]
    v_px: NDArray[np.float32]
    xyz_mm: NDArray[np.float32]  #: (N, 3)
    n_bands: NDArray[np.uint8]
    sigma_mm: NDArray[np.float32]
    #: which of the input bands each point's (u, v) belongs to (index into the list given to fuse_bands)
    source: NDArray[np.uint8] | None = None

    def __len__(self) -> int:
        return int(self.u_px.size)

    def select(self, keep: NDArray[np.bool_]) -> FusedPoints:
        """The points where ``keep`` (shape (N,), bool) is true, in the same order."""
        keep = np.asarray(keep, dtype=bool)
        if keep.shape != (len(self),):
            raise ValueError(f"FusedPoints.select expects a bool mask of shape ({len(self)},), got {keep.shape}")
        return FusedPoints(self.u_px[keep], self.v_px[keep], self.xyz_mm[keep], self.n_bands[keep],
                           self.sigma_mm[keep], None if self.source is None else self.source[keep])


def fuse_bands(points: list[BandPoints], radius_mm: float | None = None, reject_sigma: float = 3.0,
               min_bands: int = 1, threads: int = 1) -> FusedPoints:
    """Fuse the bands at the anchor band's points (see module docstring).

    Each anchor point (the first band's) takes, from every other band, the
    depth that band's points give at the anchor's (X, Y): a local plane
    through that band's points within ``radius_mm`` (the nearest one if there
    are fewer than three), with the mean of those points' own sigmas. A band
    further than ``reject_sigma`` of its expected error from the median of
    the bands is rejected; the rest are averaged with inverse-variance
    weights, each point's from its own sigma (``BandPoints.sigma_mm``).
    ``sigma_mm`` of a fused point is the larger of the weights' combined
    sigma and the spread of the kept bands (their standard error). Points of the other bands with no
    anchor within ``radius_mm`` are reported as they are, so fusing never
    loses coverage.

    Parameters
    ----------
    points : list of BandPoints
        The first is the anchor band.
    radius_mm : float, optional
        Neighbourhood, in X and Y, from which another band's depth is taken.
        Default: 1.5 times the anchor points' median spacing (so that the nearest
        points of each other band are used, whatever the sampling density),
        at least 1 mm.
    reject_sigma : float
        Outlier threshold in expected sigmas.
    min_bands : int
        Points with fewer agreeing bands are not reported.
    threads : int
        Threads sharing the neighbour searches (each other band's depths at
        the anchor points, and which of its points have an anchor near): the
        kernels release the GIL. The result does not depend on it.
    """
    if not points:
        return FusedPoints(np.zeros(0, np.float32), np.zeros(0, np.float32), np.zeros((0, 3), np.float32),
                           np.zeros(0, np.uint8), np.zeros(0, np.float32), np.zeros(0, np.uint8))
    anchor = points[0]
    n = len(anchor)
    anchor_xy = _ro(anchor.xyz_mm[:, :2], np.float64)
    if radius_mm is None:
        radius_mm = max(1.0, 1.5 * _median_spacing(anchor_xy))
    others = points[1:]
    # One grid of the anchor's points serves every other band's look-up; built before the tasks share it.
    anchor_cells = _anchor_cells(anchor_xy, radius_mm) if others else None
    depth_at: list = [None] * len(others)
    near: list = [None] * len(others)

    def task(k):  # 2 per other band: its depths at the anchor points, then which of its points have one near
        b, which = divmod(k, 2)
        if which == 0:
            depth_at[b] = _depth_at(others[b], anchor_xy, radius_mm)
        else:
            near[b] = _near_any(others[b].xyz_mm[:, :2], anchor_xy, radius_mm, anchor_cells)[0]

    share(task, 2 * len(others), int(threads))
    zs = [anchor.xyz_mm[:, 2].astype(np.float64)]
    sigs = [anchor.sigmas_mm()]
    for z_at, sig_at, _used in depth_at:
        zs.append(z_at)
        sigs.append(np.where(np.isfinite(sig_at), sig_at, 1.0))  # 1.0 where z_at is NaN: never kept
    z = np.stack(zs, axis=1)  # (n, B)
    sig = np.stack(sigs, axis=1)
    z_f, sigma, n_b = _combine_rows(z, sig, float(reject_sigma))
    # X, Y follow the fused Z along the anchor pixel's ray (X, Y proportional to Z near the axis).
    scale = z_f / anchor.xyz_mm[:, 2]
    xyz = np.column_stack([anchor.xyz_mm[:, 0] * scale, anchor.xyz_mm[:, 1] * scale, z_f])
    u = [anchor.u_px]
    v = [anchor.v_px]
    out_xyz = [xyz]
    out_n = [n_b]
    out_sigma = [sigma]
    out_src = [np.zeros(n, dtype=np.uint8)]
    for b, (other, (_z, _s, used), near_b) in enumerate(zip(others, depth_at, near), start=1):
        alone = ~used & ~near_b
        u.append(other.u_px[alone])
        v.append(other.v_px[alone])
        out_xyz.append(other.xyz_mm[alone])
        out_n.append(np.ones(int(alone.sum()), dtype=int))
        out_sigma.append(other.sigmas_mm()[alone])
        out_src.append(np.full(int(alone.sum()), b, dtype=np.uint8))
    keep_all = np.concatenate(out_n) >= min_bands
    return FusedPoints(np.concatenate(u).astype(np.float32)[keep_all], np.concatenate(v).astype(np.float32)[keep_all],
                       np.concatenate(out_xyz).astype(np.float32)[keep_all],
                       np.concatenate(out_n).astype(np.uint8)[keep_all],
                       np.concatenate(out_sigma).astype(np.float32)[keep_all], np.concatenate(out_src)[keep_all])


# ---------------------------------------------------------------------------
# The bands' depths at each anchor point, combined (numba); numpy twin in tests/reference.py


@_nb.njit(_nt.void(_nt.Array(_nt.float64, 2, "C", readonly=True), _nt.Array(_nt.float64, 2, "C", readonly=True),
                   _nt.float64, _nt.float64[::1], _nt.float64[::1], _nt.int64[::1]), cache=True, nogil=True)
def _combine_kernel(z, sig, reject_sigma, z_f, sigma, n_b):  # pragma: no cover - compiled
    """Per row (anchor point): the median of the finite depths; the bands within ``reject_sigma`` of it kept
    (of two that disagree, the anchor alone; none kept: the anchor); their inverse-variance mean, its sigma
    and the kept bands' standard error, the larger of the two. One loop over rows of 2-3 values: numpy's
    per-row reductions took ~3 ms a bench-a cycle (4,400 rows), this ~0.1."""
    n, nb = z.shape
    vals = np.empty(nb)
    keep = np.empty(nb, dtype=np.bool_)
    for i in range(n):
        k = 0
        for b in range(nb):
            if math.isfinite(z[i, b]):
                vals[k] = z[i, b]
                k += 1
        # Insertion sort in place: a few values, and np.sort would allocate per row.
        for a in range(1, k):
            x = vals[a]
            c = a - 1
            while c >= 0 and vals[c] > x:
                vals[c + 1] = vals[c]
                c -= 1
            vals[c + 1] = x
        med = np.nan
        if k > 0:
            med = vals[(k - 1) // 2] if k % 2 == 1 else 0.5 * (vals[k // 2 - 1] + vals[k // 2])
        n_keep = 0
        for b in range(nb):
            keep[b] = math.isfinite(z[i, b]) and abs(z[i, b] - med) <= reject_sigma * sig[i, b]
            if keep[b]:
                n_keep += 1
        if k == 2 and n_keep < 2:  # two bands that disagree: trust the anchor alone
            for b in range(nb):
                keep[b] = False
            keep[0] = True
            n_keep = 1
        if n_keep == 0:
            keep[0] = True
            n_keep = 1
        w_sum = 0.0
        wz_sum = 0.0
        z_sum = 0.0
        for b in range(nb):
            if keep[b]:
                w = 1.0 / (sig[i, b] * sig[i, b])
                w_sum += w
                wz_sum += w * z[i, b]  # NaN when the anchor is kept without a depth: as numpy's nansum of it
                z_sum += z[i, b]
        z_f[i] = wz_sum / w_sum
        s = math.sqrt(1.0 / w_sum)
        if n_keep >= 2:
            mean_k = z_sum / n_keep
            var_k = 0.0
            for b in range(nb):
                if keep[b]:
                    var_k += (z[i, b] - mean_k) ** 2
            spread = math.sqrt(var_k / (n_keep - 1)) / math.sqrt(n_keep)
            if spread > s:
                s = spread
        sigma[i] = s
        n_b[i] = n_keep


def _combine_rows(z: NDArray[np.float64], sig: NDArray[np.float64],
                  reject_sigma: float) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.int64]]:
    """``(z_f, sigma, n_bands)`` of each row of ``z`` (n, B; NaN where a band has no depth) with 1-sigma ``sig``."""
    n = z.shape[0]
    z_f, sigma, n_b = np.empty(n), np.empty(n), np.empty(n, dtype=np.int64)
    _combine_kernel(_ro(z, np.float64), _ro(sig, np.float64), reject_sigma, z_f, sigma, n_b)
    return z_f, sigma, n_b


# ---------------------------------------------------------------------------
# Neighbour searches on the shared grid of cells (depth/buckets.py; numba); numpy twins in tests/reference.py

_F8_1D_RO = _nt.Array(_nt.float64, 1, "C", readonly=True)
_F8_2D_RO = _nt.Array(_nt.float64, 2, "C", readonly=True)


def _span_max(xy: NDArray[np.float64]) -> tuple[float, float]:
    """The points' (N, 2) extent in X and Y (``np.ptp`` along axis 0, which numpy computes slowly)."""
    box = finite_bbox(xy)
    return (0.0, 0.0) if box is None else (box[1] - box[0], box[3] - box[2])


@_nb.njit(
    _nt.void(_F8_2D_RO, _F8_1D_RO, _F8_1D_RO, BUCKETS_TYPE, _F8_2D_RO, _nt.float64,
             _nt.float64[::1], _nt.float64[::1], _nt.bool_[::1]),
    cache=True, nogil=True,
)
def _depth_at_kernel(pxy, pz, psig, cells, qxy, radius, out, out_sig, used):  # pragma: no cover - compiled
    """Per query (X, Y): the local plane through the points within ``radius``, and their mean sigma; see _depth_at.

    ``cells``: ``pxy`` bucketed in cells of side >= ``radius``, so that the 3 x 3 cells around the
    query's hold every point within it. The neighbours are summed in the order they are found (the
    columns of cells in ascending X, each in ascending Y, each cell's points in ascending index): a
    plane fit's last bits depend on that order, and fused depths are compared bit for bit.
    """
    nb = np.empty(64, dtype=np.int64)
    r2 = radius * radius
    g, order, start, placed = cells.grid, cells.order, cells.start, cells.points
    for i in range(qxy.shape[0]):
        out[i] = np.nan
        out_sig[i] = np.nan
        px, py = qxy[i, 0], qxy[i, 1]
        a = axis_cell(px, g.cell, g.ix0, g.nx)
        b = axis_cell(py, g.cell, g.iy0, g.ny)
        n = 0
        for da in range(-1, 2):
            for db in range(-1, 2):
                lo, hi = cell_span(g, start, a + da, b + db, 0)
                for s in range(lo, hi):
                    j = order[s]
                    dx = placed[s, 0] - px  # == pxy[j, 0], from memory read in order
                    dy = placed[s, 1] - py
                    if dx * dx + dy * dy <= r2:  # squared: math.hypot is a libm call, ~10x dearer
                        if n == nb.shape[0]:
                            grown = np.empty(2 * n, dtype=np.int64)
                            grown[:n] = nb
                            nb = grown
                        nb[n] = j
                        n += 1
        if n == 0:
            continue
        zmin = np.inf
        zmax = -np.inf
        sig_sum = 0.0
        for m in range(n):
            used[nb[m]] = True
            zmin = min(zmin, pz[nb[m]])
            zmax = max(zmax, pz[nb[m]])
            sig_sum += psig[nb[m]]
        if n >= 3:
            # Least squares z = c0 + c1 dx + c2 dy by the normal equations (3 x 3, Cramer).
            s1 = sx = sy = sxx = sxy = syy = sz = sxz = syz = 0.0
            for m in range(n):
                j = nb[m]
                dx = pxy[j, 0] - px
                dy = pxy[j, 1] - py
                z = pz[j]
                s1 += 1.0
                sx += dx
                sy += dy
                sxx += dx * dx
                sxy += dx * dy
                syy += dy * dy
                sz += z
                sxz += dx * z
                syz += dy * z
            det = s1 * (sxx * syy - sxy * sxy) - sx * (sx * syy - sxy * sy) + sy * (sx * sxy - sxx * sy)
            scale = (s1 + sxx + syy) ** 3
            if det > 1e-12 * scale:  # full rank (lstsq's rank == 3 but for near-collinear points)
                c0 = (sz * (sxx * syy - sxy * sxy) - sx * (sxz * syy - sxy * syz) + sy * (sxz * sxy - sxx * syz)) / det
                # A robust guard: the plane must not leave the neighbours' range (edges, outliers).
                if zmin - 1e-6 <= c0 <= zmax + 1e-6:
                    out[i] = c0
                    # The mean, not sigma / sqrt(n): neighbouring points' patches overlap,
                    # so their errors are not independent.
                    out_sig[i] = sig_sum / n
                    continue
        best = np.inf
        for m in range(n):
            j = nb[m]
            dx = pxy[j, 0] - px
            dy = pxy[j, 1] - py
            d = dx * dx + dy * dy
            if d < best:
                best = d
                out[i] = pz[j]
                out_sig[i] = psig[j]


@_nb.njit(_nt.void(BUCKETS_TYPE, _F8_2D_RO, _nt.float64, _nt.bool_[::1]), cache=True, nogil=True)
def _near_any_kernel(cells, qxy, radius, out):  # pragma: no cover - compiled
    """Per query: is any reference point within ``radius``? (``cells``: the references, of side >= ``radius``.)"""
    r2 = radius * radius
    g, start, placed = cells.grid, cells.start, cells.points
    for i in range(qxy.shape[0]):
        out[i] = False
        px, py = qxy[i, 0], qxy[i, 1]
        a = axis_cell(px, g.cell, g.ix0, g.nx)
        b = axis_cell(py, g.cell, g.iy0, g.ny)
        for da in range(-1, 2):
            for db in range(-1, 2):
                if out[i]:
                    continue
                lo, hi = cell_span(g, start, a + da, b + db, 0)
                for s in range(lo, hi):
                    dx = placed[s, 0] - px
                    dy = placed[s, 1] - py
                    if dx * dx + dy * dy <= r2:
                        out[i] = True
                        break


@_nb.njit(_nt.void(_F8_2D_RO, BUCKETS_TYPE, _nt.int64, _nt.float64[::1]), cache=True, nogil=True)
def _nearest_kernel(xy, cells, step, out):  # pragma: no cover - compiled
    """Per ``step``-th point (into ``out[i // step]``): distance to the nearest other point in the first ring of
    cells (1..3) that has one, else inf. (An estimate for a spacing: a nearer point one ring further out is
    not looked for; nearest.py needs, and has, the exact search.)"""
    g, order, start = cells.grid, cells.order, cells.start
    for i in range(0, xy.shape[0], step):
        out[i // step] = np.inf
        px, py = xy[i, 0], xy[i, 1]
        a = axis_cell(px, g.cell, g.ix0, g.nx)
        b = axis_cell(py, g.cell, g.iy0, g.ny)
        for ring in range(1, 4):
            best = np.inf
            for da in range(-ring, ring + 1):
                for db in range(-ring, ring + 1):
                    lo, hi = cell_span(g, start, a + da, b + db, 0)
                    for s in range(lo, hi):
                        j = order[s]
                        if j != i:
                            dx = xy[j, 0] - px
                            dy = xy[j, 1] - py
                            best = min(best, dx * dx + dy * dy)
            if best < np.inf:
                out[i // step] = math.sqrt(best)
                break


def _depth_at(band: BandPoints, xy: NDArray[np.float64],
              radius: float) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.bool_]]:
    """Depth of ``band``'s surface at each (X, Y): a local plane fit, NaN where it has no point near.

    The plane is the least-squares ``z = c0 + c1 dX + c2 dY`` through the
    band's points within ``radius`` (at least three, not collinear); where it
    leaves those points' Z range, or there are fewer, the nearest point's Z.
    Returns ``(z, sigma, used)``: the depths, their 1-sigma (the mean of the
    plane's points' own sigmas, or the nearest point's), and which of the
    band's points were used.
    """
    out = np.full(xy.shape[0], np.nan)
    out_sig = np.full(xy.shape[0], np.nan)
    used = np.zeros(len(band), dtype=bool)
    if len(band) == 0 or xy.shape[0] == 0:
        return out, out_sig, used
    pxy = _ro(band.xyz_mm[:, :2], np.float64)
    # Cells at least the radius (a 3 x 3 look-up then sees every neighbour), and
    # no more than ~2000 across, so that a tiny radius cannot ask for a huge grid.
    cells = bucket(pxy, radius, max_across=MAX_CELLS_ACROSS)
    _depth_at_kernel(pxy, _ro(band.xyz_mm[:, 2], np.float64), _ro(band.sigmas_mm(), np.float64), cells,
                     _ro(xy, np.float64), float(radius), out, out_sig, used)
    return out, out_sig, used


def _anchor_cells(ref: NDArray[np.float64], radius: float) -> Buckets | None:
    """The cells of ``ref`` that :func:`_near_any` builds for ``radius`` (None for no points), to pass to it."""
    if ref.shape[0] == 0:
        return None
    return bucket(ref, radius, max_across=MAX_CELLS_ACROSS)


def _near_any(xy: NDArray[np.float64], ref: NDArray[np.float64], radius: float,
              ref_cells: Buckets | None = None) -> tuple[NDArray[np.bool_], Buckets | None]:
    """Which of the points ``xy`` have a point of ``ref`` within ``radius``; and ``ref``'s cells, to pass back in.

    ``ref_cells`` is what an earlier call with the same ``ref`` and ``radius`` returned (None: build them).
    """
    near = np.zeros(xy.shape[0], dtype=bool)
    if ref.shape[0] == 0 or xy.shape[0] == 0:
        return near, ref_cells
    ref = _ro(ref, np.float64)
    if ref_cells is None:
        ref_cells = _anchor_cells(ref, radius)
    _near_any_kernel(ref_cells, _ro(xy, np.float64), float(radius), near)
    return near, ref_cells


#: _median_spacing's median is taken over at most about this many points (every k-th, all the others
#: searched): its nearest-neighbour searches were 1 ms of a bench-a cycle's ~7 ms of fusion, and the
#: median of a thousand spacings is the median of all to a few per cent.
SPACING_SAMPLE = 1024


def _median_spacing(xy: NDArray[np.float64], sample: int = SPACING_SAMPLE) -> float:
    """Median distance from a point to its nearest neighbour (0 for fewer than 2 points), over every k-th point
    (k = ceil(N / sample)) and each one's nearest among all."""
    if xy.shape[0] < 2:
        return 0.0
    span = _span_max(xy)
    cell = max(float(np.sqrt(span[0] * span[1] / xy.shape[0])), 1e-3) if span[0] > 0 and span[1] > 0 else 1.0
    xy = _ro(xy, np.float64)
    cells = bucket(xy, cell)
    step = max(1, -(-xy.shape[0] // max(1, int(sample))))
    nearest = np.empty(-(-xy.shape[0] // step))
    _nearest_kernel(xy, cells, step, nearest)
    finite = nearest[np.isfinite(nearest)]
    return float(np.median(finite)) if finite.size else 0.0
