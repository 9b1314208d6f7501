"""The paper's lookup (section 3.5.1, steps 6-7): depth from the 8 calibration samples around (u, v, d).

The baseline the dense table (:mod:`prismdepth.depth.lookup`) is measured
against: at run time the paper interpolates the sparse samples C_P directly,
where prismdepth reads a dense table built from them once. ``prismdepth depth
--lookup paper`` and the ``model-free-paper`` method of
:mod:`prismdepth.baselines.methods` pass :func:`lookup_paper_band` to
:func:`prismdepth.depth.band.depth_band`.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

from ..calib.build import shared_only
from ..calib.lattice import bilinear, invert
from ..formats.capture import Target
from ..formats.tables import BandSamples, Tables

__all__ = ["paper_lookup", "lookup_paper_band"]

#: dZ/dd of the paper's lookup (for the points' sigma) is the difference over this step of disparity, px.
SLOPE_STEP_PX = 0.1


def paper_lookup(samples: BandSamples, u: NDArray[np.float64], v: NDArray[np.float64],
                 disparity_px: NDArray[np.float64], target: Target) -> NDArray[np.float64]:
    """The paper's lookup (section 3.5.1, steps 6-7): the 8 C_P samples around (u, v, d).

    At each calibrated distance, the four dots of the quad that contains
    (u, v) give the disparity there (bilinear); the two distances whose
    disparities bracket d give Z by linear interpolation in d, and X, Y from
    the same quads. NaN outside the calibrated volume.
    """
    K = samples.z_mm.size
    pts = np.column_stack([u, v])
    disp = np.full((K, u.size), np.nan)
    xs = np.full((K, u.size), np.nan)
    ys = np.full((K, u.size), np.nan)
    for k in range(K):
        L = shared_only(samples.left[k], samples.right[k])
        R = shared_only(samples.right[k], samples.left[k])
        r, c = invert(L, pts)
        disp[k] = bilinear(R, r, c)[:, 0] - u
        x, y = target.dot_xy_mm(r, c)
        xs[k], ys[k] = x, y
    sign = 1.0 if np.nanmedian(np.diff(disp, axis=0)) > 0 else -1.0
    out = np.full((u.size, 3), np.nan)
    s = sign * disp
    d = sign * disparity_px
    for k in range(K - 1):
        sel = (s[k] <= d) & (d <= s[k + 1]) & np.isnan(out[:, 2])
        w = (d[sel] - s[k, sel]) / (s[k + 1, sel] - s[k, sel])
        out[sel, 2] = samples.z_mm[k] * (1 - w) + samples.z_mm[k + 1] * w
        out[sel, 0] = xs[k, sel] * (1 - w) + xs[k + 1, sel] * w
        out[sel, 1] = ys[k, sel] * (1 - w) + ys[k + 1, sel] * w
    return out


def lookup_paper_band(tables: Tables, band: str, u: NDArray, v: NDArray, disparity_px: NDArray):
    """The paper's lookup as a :data:`prismdepth.depth.band.BandLookup`: (X, Y, Z) and dZ/dd of the points."""
    s = tables.samples[band]
    t = tables.bands[band]
    xyz = paper_lookup(s, u, v, disparity_px, tables.target)
    xyz2 = paper_lookup(s, u, v, disparity_px + SLOPE_STEP_PX * t.disp_sign, tables.target)
    return xyz, np.abs(xyz2[:, 2] - xyz[:, 2]) / SLOPE_STEP_PX
