"""Run-time depth lookup: (u, v, disparity) -> (X, Y, Z) through the dense table.

One lookup is a fixed number of reads: a bilinear read of the disparity at
z_min (4 values) and a trilinear interpolation of the (X, Y, Z) volume at
the disparity offset (8 x 3 values). The kernel reads the memory-mapped
tables in place (``readonly`` arrays); its plain-numpy twin is
:func:`prismdepth.calib.build.dense_lookup_numpy` (the calibration's own
leave-one-distance-out check uses it), against which the tests check it.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import numba as nb
import numpy as np
from numba import types
from numpy.typing import NDArray

from ..formats.tables import END_TOLERANCE_PX, BandTables
from ._arrays import readonly as _readonly

__all__ = ["lookup_dense", "lookup_dense_slope", "NodeGrid", "DepthGrid"]


class NodeGrid(NamedTuple):
    """A table's node grid as the kernels read it: node (i, j) is at ``(u0 + j step, v0 + i step)``, px."""

    u0: float
    v0: float
    step: float

    @classmethod
    def of(cls, grid) -> NodeGrid:
        """The NodeGrid of a :class:`~prismdepth.formats.tables.GridSpec`."""
        return cls(float(grid.u0), float(grid.v0), float(grid.step))


class DepthGrid(NamedTuple):
    """What the dense lookup reads besides the arrays: the node grid and the disparity axis of the depth table."""

    u0: float
    v0: float
    step: float
    disp_step: float  #: px of disparity offset between the depth table's layers
    disp_sign: float  #: +1 if disparity grows with z, -1 if it shrinks
    end_tolerance_px: float  #: this close beyond z_min or z_max counts as at it (END_TOLERANCE_PX)


_NODE_GRID_T = nb.typeof(NodeGrid(0.0, 0.0, 1.0))
_DEPTH_GRID_T = nb.typeof(DepthGrid(0.0, 0.0, 1.0, 1.0, 1.0, 0.0))

_ro4 = types.Array(types.float32, 4, "C", readonly=True)
_ro2 = types.Array(types.float32, 2, "C", readonly=True)
_f8 = types.Array(types.float64, 1, "C")
_out = types.Array(types.float64, 2, "C")


@nb.njit(types.void(_ro4, _ro2, _ro2, _DEPTH_GRID_T, _f8, _f8, _f8, _out, _f8), cache=True, nogil=True)
def _lookup_kernel(xyz, disp0, off_max, grid, u, v, d, out, dz_dd):  # pragma: no cover - compiled
    # grid: a DepthGrid. dz_dd (N,) gets |dZ/d disparity| (mm/px) of the trilinear cell used: the
    # difference of its two disparity layers over disp_step (NaN with out).
    J, nv, nu = xyz.shape[0], xyz.shape[1], xyz.shape[2]
    for n in range(u.size):
        out[n, 0] = out[n, 1] = out[n, 2] = math.nan
        dz_dd[n] = math.nan
        fu = (u[n] - grid.u0) / grid.step
        fv = (v[n] - grid.v0) / grid.step
        if not (fu >= 0.0 and fv >= 0.0 and fu <= nu - 1 and fv <= nv - 1):
            continue
        i = min(int(fv), nv - 2)
        j = min(int(fu), nu - 2)
        wv = fv - i
        wu = fu - j
        d0 = ((disp0[i, j] * (1 - wu) + disp0[i, j + 1] * wu) * (1 - wv)
              + (disp0[i + 1, j] * (1 - wu) + disp0[i + 1, j + 1] * wu) * wv)
        if not math.isfinite(d0):
            continue
        top = ((off_max[i, j] * (1 - wu) + off_max[i, j + 1] * wu) * (1 - wv)
               + (off_max[i + 1, j] * (1 - wu) + off_max[i + 1, j + 1] * wu) * wv) / grid.disp_step
        off = grid.disp_sign * (d[n] - d0) / grid.disp_step
        tol = grid.end_tolerance_px / grid.disp_step
        if off < 0.0 and off > -tol:
            off = 0.0  # within END_TOLERANCE_PX of z_min counts as at it
        if off > top and off < top + tol:
            off = top
        if not (off >= 0.0 and off <= J - 1 and off <= top):
            continue  # outside the calibrated distances: nothing is reported
        k = min(int(off), J - 2)
        wk = off - k
        for c in range(3):
            a = ((xyz[k, i, j, c] * (1 - wu) + xyz[k, i, j + 1, c] * wu) * (1 - wv)
                 + (xyz[k, i + 1, j, c] * (1 - wu) + xyz[k, i + 1, j + 1, c] * wu) * wv)
            b = ((xyz[k + 1, i, j, c] * (1 - wu) + xyz[k + 1, i, j + 1, c] * wu) * (1 - wv)
                 + (xyz[k + 1, i + 1, j, c] * (1 - wu) + xyz[k + 1, i + 1, j + 1, c] * wu) * wv)
            out[n, c] = a * (1 - wk) + b * wk  # NaN if any corner is outside the calibration
            if c == 2:
                dz_dd[n] = abs(b - a) / grid.disp_step


def lookup_dense(t: BandTables, u_px: NDArray[np.float64], v_px: NDArray[np.float64],
                 disparity_px: NDArray[np.float64]) -> NDArray[np.float64]:
    """(X, Y, Z) in mm, shape (N, 3), of left-half points (u, v) matched at ``disparity_px``.

    NaN rows lie outside the calibrated volume (outside the tables' grid, the
    dots' quads or the calibrated distances).
    """
    return lookup_dense_slope(t, u_px, v_px, disparity_px)[0]


def lookup_dense_slope(t: BandTables, u_px: NDArray[np.float64], v_px: NDArray[np.float64],
                       disparity_px: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """:func:`lookup_dense` and ``|dZ/d disparity|`` (N,), mm/px, from the same lookup.

    The slope is that of the trilinear cell the point falls in (Z is linear
    in disparity within it), so no second lookup at a nearby disparity is
    needed; NaN where the point is not looked up.
    """
    u = np.ascontiguousarray(u_px, dtype=np.float64).ravel()
    v = np.ascontiguousarray(v_px, dtype=np.float64).ravel()
    d = np.ascontiguousarray(disparity_px, dtype=np.float64).ravel()
    out = np.empty((u.size, 3))
    dz_dd = np.empty(u.size)
    grid = DepthGrid(float(t.grid.u0), float(t.grid.v0), float(t.grid.step), float(t.disp_step), float(t.disp_sign),
                     float(END_TOLERANCE_PX))
    _lookup_kernel(_readonly(t.xyz, np.float32), _readonly(t.disp0, np.float32), _readonly(t.off_max, np.float32),
                   grid, u, v, d, out, dz_dd)
    return out, dz_dd


# ---------------------------------------------------------------------------
# Bilinear reads of the per-node tables (the curves) at frame points


@nb.njit(cache=True, nogil=True, inline="always")
def _bilinear_at(table, layer, i, j, wu, wv, c):  # pragma: no cover - compiled
    """``table[layer, :, :, c]`` (L, nv, nu, D) read bilinearly in cell (i, j) at weights (wu, wv)."""
    return ((table[layer, i, j, c] * (1 - wu) + table[layer, i, j + 1, c] * wu) * (1 - wv)
            + (table[layer, i + 1, j, c] * (1 - wu) + table[layer, i + 1, j + 1, c] * wu) * wv)


@nb.njit(
    types.void(types.Array(types.float64, 4, "C", readonly=True), _NODE_GRID_T,
             types.Array(types.float64, 2, "C", readonly=True), types.float64[:, :, ::1]),
    cache=True, nogil=True,
)
def _bilinear_kernel(table, grid, uv, out):  # pragma: no cover - compiled
    """``out[n, l] = table[l]`` read bilinearly at point ``uv[n]``; NaN outside the grid or beside a NaN node.

    ``table`` (L, nv, nu, D) on the :class:`NodeGrid` ``grid``; the numpy
    twin is ``prismdepth.calib.lattice.bilinear`` per layer.
    """
    n_layers, nv, nu, n_dim = table.shape
    for n in range(uv.shape[0]):
        fu = (uv[n, 0] - grid.u0) / grid.step
        fv = (uv[n, 1] - grid.v0) / grid.step
        if not (fu >= 0.0 and fv >= 0.0 and fu <= nu - 1 and fv <= nv - 1):
            for layer in range(n_layers):
                for c in range(n_dim):
                    out[n, layer, c] = math.nan
            continue
        i = min(int(math.floor(fv)), nv - 2)
        j = min(int(math.floor(fu)), nu - 2)
        wv = fv - i
        wu = fu - j
        for layer in range(n_layers):
            for c in range(n_dim):
                out[n, layer, c] = _bilinear_at(table, layer, i, j, wu, wv, c)


def _sample(table: NDArray[np.float64], grid, uv: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, L, D) of a (L, nv, nu, D) float64 table (read-only, C-contiguous) at the points (N, 2).

    ``grid`` a :class:`~prismdepth.formats.tables.GridSpec` (the table's nodes); the rectification's build reads
    the curves with it.
    """
    uv = _readonly(uv, np.float64)
    out = np.empty((uv.shape[0], table.shape[0], table.shape[3]))
    _bilinear_kernel(_readonly(table, np.float64), NodeGrid.of(grid), uv, out)
    return out
