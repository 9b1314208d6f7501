"""One R/G/B cycle: the depths of its band frames, fused, with the points at depth edges dropped.

The bands of one cycle see the scene through a dispersive prism, so their
points differ; :func:`fuse_results` joins them in the scene
(:mod:`~prismdepth.depth.fuse`, green anchors the groups) and then drops the
fused points that straddle a depth edge (:mod:`~prismdepth.depth.edges`). The
daemon computes the bands on different workers and fuses with
:func:`fuse_results`; offline, :func:`depth_cycle` does both.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..formats.tables import Tables
from .band import BandLookup, BandResult, depth_band
from .edges import default_guard_radius_px, guard_depth_edges
from .fuse import BandPoints, FusedPoints, fuse_bands, fusion_order
from .params import DepthParams

__all__ = ["depth_cycle", "fuse_results"]


def depth_cycle(tables: Tables, images: dict[str, NDArray], params: DepthParams = DepthParams(),
                cache: dict | None = None, lookup: BandLookup | None = None
                ) -> tuple[FusedPoints, dict[str, BandResult]]:
    """Depth of one R/G/B cycle (``{band: RGB image}``): every band's points, then fused (green anchors the groups).

    ``cache`` and ``lookup`` as :func:`~prismdepth.depth.band.depth_band`'s.
    """
    order = [b for b in fusion_order(images) if b in tables.bands]
    cache = {} if cache is None else cache
    per_band = {b: depth_band(tables, b, images[b], params, cache, lookup=lookup) for b in order}
    return fuse_results(per_band, params), per_band


def fuse_results(per_band: dict[str, BandResult], params: DepthParams = DepthParams(),
                 threads: int = 1) -> FusedPoints:
    """Fuse the band results of one R/G/B cycle (green anchors the groups).

    Split from :func:`depth_cycle` so that the daemon, which computes the bands
    on different workers, fuses the same way. Then, unless
    ``params.edge_guard`` is off, the points at depth edges are dropped
    (:func:`prismdepth.depth.edges.guard_depth_edges`). ``threads`` share the
    neighbour searches of both (their kernels release the GIL); the result
    does not depend on it.
    """
    order = fusion_order(per_band)
    pts = []  # every band point: the edge guard's evidence
    certain = []  # those certain enough to fuse
    for b in order:
        r = per_band[b]
        rel = np.where(r.xyz_mm[:, 2] > 0, r.sigma_mm / r.xyz_mm[:, 2], np.nan)
        p = BandPoints(b, r.u_px, r.v_px, r.xyz_mm, float(np.nanmedian(rel)) if rel.size else 0.002,
                       sigma_mm=r.sigma_mm)
        pts.append(p)
        if not params.max_disparity_sigma_px or r.disparity_sigma_px is None:
            certain.append(p)
        else:
            keep = r.disparity_sigma_px <= params.max_disparity_sigma_px
            certain.append(BandPoints(b, r.u_px[keep], r.v_px[keep], r.xyz_mm[keep], p.sigma_rel,
                                      sigma_mm=r.sigma_mm[keep]))
    fused = fuse_bands(certain, radius_mm=params.fuse_radius_mm, min_bands=min(params.min_bands, len(certain)),
                       threads=threads)
    if not params.edge_guard:
        return fused
    # Every band's points are the evidence, also those fusion dropped (seen by one band only):
    # near an edge they are often the only points of the far surface.
    radius = (params.edge_radius_px if params.edge_radius_px is not None
              else default_guard_radius_px(params.patch_radius_px, params.cell_px))
    return fused.select(guard_depth_edges(fused, pts, radius, params.edge_tol_rel, params.edge_min_points,
                                          threads=threads))

