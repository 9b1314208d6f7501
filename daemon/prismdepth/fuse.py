"""Fuse the depths of the three bands of one R/G/B cycle into one point set.

Glass dispersion moves a scene point's image by pixels from band to band, so
the bands do not sample the same pixels; they are joined in the scene
instead. Points of the bands are grouped when their (X, Y) lie within
``radius_mm`` of each other (one point per band at most, the nearest);
within a group, a band whose Z is further than ``reject_sigma`` of its
expected error from the group's median is rejected as an outlier, and the
rest are averaged with inverse-variance weights. Paper section 4.1: "depth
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

    def __len__(self) -> int:
        return int(self.u_px.size)


def fuse_bands(points: list[BandPoints], radius_mm: float = 1.0, reject_sigma: float = 4.0,
               min_bands: int = 1) -> FusedPoints:
    """Group and average the bands' points (see module docstring).

    Parameters
    ----------
    points : list of BandPoints
        The first band is the anchor order: groups are seeded from its points
        first, so its (u, v) are the ones reported where it took part.
    radius_mm : float
        Largest (X, Y) distance between two bands' points of one group.
    reject_sigma : float
        A band further than this many expected sigmas from the group median is dropped.
    min_bands : int
        Groups with fewer agreeing bands are not reported.
    """
    all_xyz = np.concatenate([p.xyz_mm for p in points]) if points else np.zeros((0, 3))
    band_of = np.concatenate([np.full(len(p), i) for i, p in enumerate(points)]) if points else np.zeros(0, int)
    uv = np.concatenate([np.column_stack([p.u_px, p.v_px]) for p in points]) if points else np.zeros((0, 2))
    sig_rel = np.array([p.sigma_rel for p in points]) if points else np.zeros(0)
    n = all_xyz.shape[0]
    if n == 0:
        return FusedPoints(*(np.zeros(0, dt) for dt in (np.float32, np.float32)), np.zeros((0, 3), np.float32),
                           np.zeros(0, np.uint8), np.zeros(0, np.float32))
    cell = np.floor(all_xyz[:, :2] / radius_mm).astype(np.int64)
    buckets: dict[tuple[int, int], list[int]] = {}
    for i, (a, b) in enumerate(cell):
        buckets.setdefault((int(a), int(b)), []).append(i)
    used = np.zeros(n, dtype=bool)
    out_uv, out_xyz, out_n, out_sigma = [], [], [], []
    for i in range(n):  # anchor band first: points are concatenated in band order
        if used[i]:
            continue
        used[i] = True
        members = [i]
        a, b = cell[i]
        for band in range(len(points)):
            if band == band_of[i]:
                continue
            best, best_d = -1, radius_mm
            for da in (-1, 0, 1):
                for db in (-1, 0, 1):
                    for j in buckets.get((int(a + da), int(b + db)), ()):
                        if used[j] or band_of[j] != band:
                            continue
                        dist = float(np.hypot(*(all_xyz[j, :2] - all_xyz[i, :2])))
                        if dist <= best_d:
                            best, best_d = j, dist
            if best >= 0:
                members.append(best)
                used[best] = True
        m = np.asarray(members)
        z = all_xyz[m, 2]
        sig = np.maximum(sig_rel[band_of[m]], 1e-6) * z
        if m.size >= 3:
            med = np.median(z)
            keep = np.abs(z - med) <= reject_sigma * sig
        elif m.size == 2:
            keep = np.full(2, abs(z[0] - z[1]) <= reject_sigma * np.hypot(sig[0], sig[1]))
            if not keep.any():
                keep = np.array([True, False])  # disagreeing pair: keep the anchor, count one band
        else:
            keep = np.ones(1, dtype=bool)
        if keep.sum() < min_bands:
            continue
        w = 1.0 / sig[keep] ** 2
        xyz = (all_xyz[m[keep]] * w[:, None]).sum(axis=0) / w.sum()
        sigma = float(np.sqrt(1.0 / w.sum()))
        if keep.sum() >= 2:
            # The bands' own spread, where it exceeds what calibration expects.
            sigma = max(sigma, float(np.std(z[keep], ddof=1) / np.sqrt(keep.sum())))
        out_uv.append(uv[m[keep][0]])
        out_xyz.append(xyz)
        out_n.append(int(keep.sum()))
        out_sigma.append(sigma)
    uv_a = np.asarray(out_uv, dtype=np.float32).reshape(-1, 2)
    return FusedPoints(uv_a[:, 0].copy(), uv_a[:, 1].copy(), np.asarray(out_xyz, dtype=np.float32).reshape(-1, 3),
                       np.asarray(out_n, dtype=np.uint8), np.asarray(out_sigma, dtype=np.float32))
