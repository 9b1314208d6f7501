"""Array helpers the numba stages share."""

from __future__ import annotations

import math

import numba as _nb
import numpy as np
from numba import types as _nt
from numpy.typing import NDArray

_F8_2D_RO = _nt.Array(_nt.float64, 2, "C", readonly=True)


def readonly(a: NDArray, dtype) -> NDArray:
    """``a`` as a C-contiguous, read-only array of ``dtype`` (a view when it already is one).

    The kernels' explicit signatures take read-only arrays, so that memory
    maps and the caches the daemon's workers share can be passed as they are;
    numba types a writeable array differently, so writeable inputs are viewed
    read-only here (no copy) rather than compiled twice.
    """
    a = np.ascontiguousarray(a, dtype=dtype)
    if a.flags.writeable:
        a = a.view()
        a.flags.writeable = False
    return a


@_nb.njit(_nt.UniTuple(_nt.float64, 4)(_F8_2D_RO), cache=True, nogil=True)
def _finite_bbox_kernel(uv):  # pragma: no cover - compiled
    """(u_min, u_max, v_min, v_max) over the rows of ``uv`` (M, 2) with both finite; (inf, -inf, inf, -inf) if none."""
    u_min = v_min = np.inf
    u_max = v_max = -np.inf
    for i in range(uv.shape[0]):
        u = uv[i, 0]
        v = uv[i, 1]
        if math.isfinite(u) and math.isfinite(v):
            u_min = min(u_min, u)
            u_max = max(u_max, u)
            v_min = min(v_min, v)
            v_max = max(v_max, v)
    return u_min, u_max, v_min, v_max


def finite_bbox(uv: NDArray[np.float64]) -> tuple[float, float, float, float] | None:
    """``(u_min, u_max, v_min, v_max)`` of the points ``uv`` (..., 2) whose u and v are finite; None if none are.

    A kernel because numpy's reductions over an (M, 2) array's first axis
    are slow (~2 ms for the 45,000 curve vertices of a frame, against ~0.05).
    """
    flat = np.ascontiguousarray(uv, dtype=np.float64).reshape(-1, 2).view()
    flat.flags.writeable = False  # the kernel takes read-only arrays (memory maps, shared caches)
    box = _finite_bbox_kernel(flat)
    return None if box[0] > box[1] else box
