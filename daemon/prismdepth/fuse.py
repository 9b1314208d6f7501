"""Fuse the depths of the three bands of one R/G/B cycle into one point set.

Glass dispersion moves a scene point's image by pixels from band to band, so
the bands do not sample the same pixels; they are joined in the scene
instead: at each point of the anchor band (green, in the middle of the
dispersion), every other band contributes the depth its own points give at
the same (X, Y). A band whose Z is further than ``reject_sigma`` of its
expected error from the median of the bands is rejected as an outlier, and
the rest are averaged with inverse-variance weights. Paper section 4.1: "depth
maps derived from each band can be reliably averaged to increase depth
accuracy". Pure numpy.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["BandPoints", "FusedPoints", "fuse_bands"]


@dataclass(frozen=True)
class BandPoints:
    """Depth points of one band frame (all arrays (N,))."""

    band: str
    u_px: NDArray[np.float64]
    v_px: NDArray[np.float64]
    xyz_mm: NDArray[np.float64]  #: (N, 3)
    sigma_rel: float  #: expected 1-sigma |dZ|/Z of this band (from calibration)

    def __len__(self) -> int:
        return int(self.u_px.size)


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


def fuse_bands(points: list[BandPoints], radius_mm: float | None = None, reject_sigma: float = 3.0,
               min_bands: int = 1) -> FusedPoints:
    """Fuse the bands at the anchor band's points (see module docstring).

    Each anchor point (the first band's) takes, from every other band, the
    depth that band's points give at the anchor's (X, Y): a local plane
    through that band's points within ``radius_mm`` (the nearest one if there
    are fewer than three). A band further than ``reject_sigma`` of the
    expected error from the median of the bands is rejected; the rest are
    averaged with inverse-variance weights. Points of the other bands with no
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
    """
    if not points:
        return FusedPoints(np.zeros(0, np.float32), np.zeros(0, np.float32), np.zeros((0, 3), np.float32),
                           np.zeros(0, np.uint8), np.zeros(0, np.float32), np.zeros(0, np.uint8))
    anchor = points[0]
    n = len(anchor)
    if radius_mm is None:
        radius_mm = max(1.0, 1.5 * _median_spacing(anchor.xyz_mm[:, :2]))
    zs = [anchor.xyz_mm[:, 2].astype(np.float64)]
    sig_rel = [np.full(n, max(anchor.sigma_rel, 1e-6))]
    used_other = []
    for other in points[1:]:
        z_at, used = _depth_at(other, anchor.xyz_mm[:, :2], radius_mm)
        zs.append(z_at)
        sig_rel.append(np.full(n, max(other.sigma_rel, 1e-6)))
        used_other.append(used)
    z = np.stack(zs, axis=1)  # (n, B)
    sig = np.stack(sig_rel, axis=1) * np.where(np.isfinite(z), z, 1.0)
    med = np.nanmedian(z, axis=1)
    keep = np.isfinite(z) & (np.abs(z - med[:, None]) <= reject_sigma * sig)
    # Two bands that disagree: trust the anchor alone.
    two = np.isfinite(z).sum(axis=1) == 2
    clash = two & (keep.sum(axis=1) < 2)
    keep[clash] = False
    keep[clash, 0] = True
    keep[:, 0] |= keep.sum(axis=1) == 0
    w = np.where(keep, 1.0 / sig**2, 0.0)
    z_f = np.nansum(np.where(keep, z, 0.0) * w, axis=1) / w.sum(axis=1)
    sigma = np.sqrt(1.0 / w.sum(axis=1))
    n_b = keep.sum(axis=1)
    spread = np.zeros(n)
    multi = n_b >= 2
    if multi.any():
        spread[multi] = np.nanstd(np.where(keep, z, np.nan)[multi], axis=1, ddof=1) / np.sqrt(n_b[multi])
    sigma = np.maximum(sigma, np.nan_to_num(spread))
    # X, Y follow the fused Z along the anchor pixel's ray (X, Y proportional to Z near the axis).
    scale = z_f / anchor.xyz_mm[:, 2]
    xyz = np.column_stack([anchor.xyz_mm[:, 0] * scale, anchor.xyz_mm[:, 1] * scale, z_f])
    u = [anchor.u_px]
    v = [anchor.v_px]
    out_xyz = [xyz]
    out_n = [n_b]
    out_sigma = [sigma]
    out_src = [np.zeros(n, dtype=np.uint8)]
    for b, (other, used) in enumerate(zip(points[1:], used_other), start=1):
        alone = ~used & ~_near_any(other.xyz_mm[:, :2], anchor.xyz_mm[:, :2], radius_mm)
        u.append(other.u_px[alone])
        v.append(other.v_px[alone])
        out_xyz.append(other.xyz_mm[alone])
        out_n.append(np.ones(int(alone.sum()), dtype=int))
        out_sigma.append(other.sigma_rel * other.xyz_mm[alone, 2])
        out_src.append(np.full(int(alone.sum()), b, dtype=np.uint8))
    keep_all = np.concatenate(out_n) >= min_bands
    return FusedPoints(np.concatenate(u).astype(np.float32)[keep_all], np.concatenate(v).astype(np.float32)[keep_all],
                       np.concatenate(out_xyz).astype(np.float32)[keep_all],
                       np.concatenate(out_n).astype(np.uint8)[keep_all],
                       np.concatenate(out_sigma).astype(np.float32)[keep_all], np.concatenate(out_src)[keep_all])


def _grid_index(xy: NDArray[np.float64], cell: float) -> dict[tuple[int, int], list[int]]:
    buckets: dict[tuple[int, int], list[int]] = {}
    for i, (a, b) in enumerate(np.floor(xy / cell).astype(np.int64)):
        buckets.setdefault((int(a), int(b)), []).append(i)
    return buckets


def _neighbours(buckets, xy_all, p, radius):
    a, b = (int(x) for x in np.floor(p / radius))
    cand = [j for da in (-1, 0, 1) for db in (-1, 0, 1) for j in buckets.get((a + da, b + db), ())]
    if not cand:
        return np.zeros(0, dtype=np.int64)
    cand = np.asarray(cand)
    d = np.hypot(*(xy_all[cand] - p).T)
    return cand[d <= radius]


def _depth_at(band: BandPoints, xy: NDArray[np.float64], radius: float) -> tuple[NDArray[np.float64], NDArray[np.bool_]]:
    """Depth of ``band``'s surface at each (X, Y): a local plane fit, NaN where it has no point near."""
    out = np.full(xy.shape[0], np.nan)
    used = np.zeros(len(band), dtype=bool)
    if len(band) == 0:
        return out, used
    pxy = band.xyz_mm[:, :2]
    pz = band.xyz_mm[:, 2]
    buckets = _grid_index(pxy, radius)
    for i, p in enumerate(xy):
        nb = _neighbours(buckets, pxy, p, radius)
        if nb.size == 0:
            continue
        used[nb] = True
        if nb.size >= 3:
            a = np.column_stack([np.ones(nb.size), pxy[nb] - p])
            coef, _, rank, _ = np.linalg.lstsq(a, pz[nb], rcond=None)
            if rank == 3:
                # A robust guard: the plane must not leave the neighbours' range (edges, outliers).
                if pz[nb].min() - 1e-6 <= coef[0] <= pz[nb].max() + 1e-6:
                    out[i] = coef[0]
                    continue
        out[i] = pz[nb[np.argmin(np.hypot(*(pxy[nb] - p).T))]]
    return out, used


def _near_any(xy: NDArray[np.float64], ref: NDArray[np.float64], radius: float) -> NDArray[np.bool_]:
    near = np.zeros(xy.shape[0], dtype=bool)
    if ref.shape[0] == 0:
        return near
    buckets = _grid_index(ref, radius)
    for i, p in enumerate(xy):
        near[i] = _neighbours(buckets, ref, p, radius).size > 0
    return near


def _median_spacing(xy: NDArray[np.float64]) -> float:
    """Median distance from each point to its nearest neighbour (0 for fewer than 2 points)."""
    if xy.shape[0] < 2:
        return 0.0
    span = np.ptp(xy, axis=0)
    cell = max(float(np.sqrt(span[0] * span[1] / xy.shape[0])), 1e-3) if np.all(span > 0) else 1.0
    buckets = _grid_index(xy, cell)
    nearest = np.full(xy.shape[0], np.inf)
    for i, p in enumerate(xy):
        a, b = (int(x) for x in np.floor(p / cell))
        for ring in (1, 2, 3):
            cand = [j for da in range(-ring, ring + 1) for db in range(-ring, ring + 1)
                    for j in buckets.get((a + da, b + db), ()) if j != i]
            if cand:
                nearest[i] = float(np.min(np.hypot(*(xy[cand] - p).T)))
                break
    finite = nearest[np.isfinite(nearest)]
    return float(np.median(finite)) if finite.size else 0.0
