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
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray

__all__ = ["NearestObject", "nearest_object"]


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
        Points closer than this belong to one region (default: 3x the median
        nearest-neighbour spacing).
    min_points : int
        Smaller regions are noise.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    x, y, z = (np.asarray(a, dtype=np.float64).ravel() for a in (x_mm, y_mm, z_mm))
    if not x.shape == y.shape == z.shape:
        raise ValueError(f"x_mm, y_mm, z_mm must have one length; found {x.shape}, {y.shape}, {z.shape}")
    if band_mm <= 0 or min_points < 1:
        raise ValueError(f"band_mm must be > 0 and min_points >= 1; found {band_mm}, {min_points}")
    keep = np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
    if z_min_mm is not None:
        keep &= z >= z_min_mm
    if z_max_mm is not None:
        keep &= z <= z_max_mm
    idx = np.flatnonzero(keep)
    if idx.size < min_points:
        return NOTHING
    p = np.column_stack([x[idx], y[idx], z[idx]])
    tree = cKDTree(p)
    if link_mm is None:
        d, _ = tree.query(p, k=2)
        link_mm = 3.0 * float(np.median(d[:, 1]))
    pairs = tree.query_pairs(link_mm, output_type="ndarray")
    n = p.shape[0]
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n)) if len(pairs) else \
        coo_matrix((n, n))
    _, labels = connected_components(graph, directed=False)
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
