"""Candidate points: the recognisable points of a rectified left half, at most one per cell.

Paper section 3.5.1 picks "recognisable points" to match. Here that is the
Shi-Tomasi corner strength normalised for illumination (:func:`texture_score`)
and, per ``cell_px`` x ``cell_px`` cell of the half, the best-scoring pixel above
a threshold (:func:`select_points`), inside the rectification's mask
(:func:`select_row_candidates`).

Pixels are ``(u, v)`` = (column, row), pixel centres at integers; images are
indexed ``img[v, u]``.

References: J. Shi and C. Tomasi, "Good features to track", CVPR 1994 (the
minimum eigenvalue criterion).
"""

from __future__ import annotations

import math

import numba as _nb
import numpy as np
from numba import types as _nt
from numpy.typing import NDArray

from ._threads import share
from .params import DepthParams

__all__ = ["texture_score", "select_points", "select_row_candidates"]

def texture_score(img: NDArray[np.float32], radius_px: int) -> NDArray[np.float32]:
    """Shi-Tomasi corner strength per pixel, independent of the illumination.

    .. math::

        J = \\sum_{w} \\begin{pmatrix} I_u^2 & I_u I_v \\\\ I_u I_v & I_v^2 \\end{pmatrix},
        \\qquad
        s = \\frac{\\lambda_{min}(J)}{\\bar I_w^2}

    where the sums run over the ``(2 radius_px + 1)^2`` window ``w`` centred on
    the pixel, ``I_u, I_v`` are 3x3 Sobel derivatives scaled to intensity per
    pixel, and ``\\bar I_w`` is the window's mean intensity. Dividing by the
    squared mean makes ``s`` invariant to a gain ``I -> g I``, so vignetting and
    the LED's falloff do not decide which points are selected (the mean varies
    slowly across the frame, so the gain is locally constant).

    Parameters
    ----------
    img : ndarray, shape (H, W), float32 (other dtypes are converted)
        Intensity, any linear unit; not negative.
    radius_px : int
        Half-size of the window, >= 1; use the matcher's patch radius.

    Returns
    -------
    ndarray, shape (H, W), float32
        Score in px^-2 (sum over the window of squared *relative* gradients
        along the weakest direction). 0 where the window's mean is 0.
        Near the border the window is completed by reflection
        (``cv2.BORDER_REFLECT_101``); points there usually cannot be matched
        anyway because their patch leaves the image.

    Notes
    -----
    ``cv2.cornerMinEigenVal`` computes the same eigenvalue with an
    aperture- and block-size-dependent scale; it is written out here so the
    unit is stated and the window sum and the normalisation use one window.
    """
    if radius_px < 1:
        raise ValueError(f"radius_px must be >= 1, got {radius_px}")
    img = np.ascontiguousarray(img, dtype=np.float32)
    if img.ndim != 2:
        raise ValueError(f"texture_score expects a single-channel (H, W) image, got shape {img.shape}")
    out = np.empty(img.shape, dtype=np.float32)
    if img.size:
        _texture_kernel(img, int(radius_px), out)
    return out


@_nb.njit(cache=True, nogil=True, inline="always")
def _reflect101(i, n):  # pragma: no cover - compiled
    """Index ``i`` folded into ``[0, n)`` the way cv2.BORDER_REFLECT_101 does (``-1 -> 1``, ``n -> n - 2``)."""
    if n == 1:
        return 0
    while i < 0 or i >= n:
        i = -i if i < 0 else 2 * n - 2 - i
    return i


@_nb.njit(_nt.void(_nt.Array(_nt.float32, 2, "C", readonly=True), _nt.int64, _nt.float32[:, ::1]),
          cache=True, nogil=True)
def _texture_kernel(img, r, out):  # pragma: no cover - compiled
    """texture_score in one pass; its twin (Sobel and boxFilter of OpenCV) is in tests/reference.py.

    Per row of the image padded by ``r`` (reflected, as cv2.boxFilter pads):
    the Sobel derivatives of its pixels (the image reflected by one more, as
    cv2.Sobel pads), in float32 as OpenCV computes them; then running column
    sums of I_u^2, I_v^2, I_u I_v and I over the window in float64, and
    running sums along the row. Four OpenCV filters and six numpy passes over
    the frame became one: 4.5 -> ~1 ms a bench-a band frame.
    """
    h, w = img.shape
    size = 2 * r + 1
    wp = w + 2 * r
    inv_n = 1.0 / (size * size)
    col = np.zeros((4, wp))  # column sums over the window's rows: I_u^2, I_v^2, I_u I_v, I
    rows = np.empty((4, size, wp))  # the window's rows' quantities, to take out again (a ring)
    xs = np.empty(wp, dtype=np.int64)
    xm = np.empty(wp, dtype=np.int64)
    xq = np.empty(wp, dtype=np.int64)
    for xp in range(wp):
        x = _reflect101(xp - r, w)
        xs[xp] = x
        xm[xp] = _reflect101(x - 1, w)
        xq[xp] = _reflect101(x + 1, w)
    eighth = np.float32(0.125)
    two = np.float32(2.0)
    for yp in range(h + 2 * r):
        y = _reflect101(yp - r, h)
        top = img[_reflect101(y - 1, h)]
        mid = img[y]
        low = img[_reflect101(y + 1, h)]
        slot = yp % size
        q = rows[:, slot]  # this padded row's four quantities replace the row that leaves the window
        if yp >= size:
            for k in range(4):
                ck = col[k]
                qk = q[k]
                for xp in range(wp):
                    ck[xp] -= qk[xp]
        q0, q1, q2, q3 = q[0], q[1], q[2], q[3]
        for xp in range(wp):
            # Inner columns in a loop of their own, with plain neighbours: it vectorises.
            if xp == r + 1 and w > 2:
                for xi in range(1, w - 1):
                    gu = eighth * ((top[xi + 1] + two * mid[xi + 1] + low[xi + 1]) - (top[xi - 1] + two * mid[xi - 1]
                                                                                     + low[xi - 1]))
                    gv = eighth * ((low[xi - 1] + two * low[xi] + low[xi + 1]) - (top[xi - 1] + two * top[xi]
                                                                                 + top[xi + 1]))
                    q0[xi + r] = gu * gu
                    q1[xi + r] = gv * gv
                    q2[xi + r] = gu * gv
                    q3[xi + r] = mid[xi]
            if r + 1 <= xp < r + w - 1:
                continue
            a, c = xm[xp], xq[xp]
            gu = eighth * ((top[c] + two * mid[c] + low[c]) - (top[a] + two * mid[a] + low[a]))
            x = xs[xp]
            gv = eighth * ((low[a] + two * low[x] + low[c]) - (top[a] + two * top[x] + top[c]))
            q0[xp] = gu * gu
            q1[xp] = gv * gv
            q2[xp] = gu * gv
            q3[xp] = mid[x]
        for k in range(4):
            ck = col[k]
            qk = q[k]
            for xp in range(wp):
                ck[xp] += qk[xp]
        if yp < size - 1:
            continue
        yo = yp - 2 * r  # the output row whose window ends on this padded row
        s0 = s1 = s2 = s3 = 0.0
        for j in range(size):
            s0 += col[0, j]
            s1 += col[1, j]
            s2 += col[2, j]
            s3 += col[3, j]
        for x in range(w):
            if x > 0:
                s0 += col[0, x + size - 1] - col[0, x - 1]
                s1 += col[1, x + size - 1] - col[1, x - 1]
                s2 += col[2, x + size - 1] - col[2, x - 1]
                s3 += col[3, x + size - 1] - col[3, x - 1]
            half_trace = 0.5 * (s0 + s1)
            lam_min = half_trace - math.sqrt(0.25 * (s0 - s1) ** 2 + s2 * s2)
            mean = s3 * inv_n
            mean2 = mean * mean
            out[yo, x] = max(lam_min, 0.0) / mean2 if mean2 > 0 else 0.0


@_nb.njit(
    _nt.int64(
        _nt.Array(_nt.float32, 2, "C", readonly=True),
        _nt.Array(_nt.bool_, 2, "C", readonly=True),
        _nt.int64,
        _nt.float64,
        _nt.Array(_nt.int32, 2, "C"),
    ),
    cache=True, nogil=True,
)
def _select_kernel(score, mask, cell_px, min_score, out_uv):  # pragma: no cover - compiled
    height, width = score.shape
    n = 0
    for by in range(0, height, cell_px):
        y1 = min(by + cell_px, height)
        for bx in range(0, width, cell_px):
            x1 = min(bx + cell_px, width)
            best = -np.inf
            bu = -1
            bv = -1
            for y in range(by, y1):
                for x in range(bx, x1):
                    # NaN scores fail the comparison and are never chosen.
                    if mask[y, x] and score[y, x] > best:
                        best = score[y, x]
                        bu = x
                        bv = y
            if bu >= 0 and best >= min_score:
                out_uv[n, 0] = bu
                out_uv[n, 1] = bv
                n += 1
    return n


def select_points(score: NDArray[np.float32], mask: NDArray[np.bool_], cell_px: int,
                  min_score: float) -> NDArray[np.int32]:
    """At most one point per ``cell_px`` x ``cell_px`` block: its best-scoring pixel inside ``mask``.

    The image is tiled from the top-left corner (the last row and column of
    blocks may be smaller). In each block the pixel with the highest score
    among those with ``mask`` True is taken (the first in raster order on a
    tie), and kept if its score is ``>= min_score``.

    Parameters
    ----------
    score : ndarray, shape (H, W), float32
        From :func:`texture_score`, px^-2. NaN never wins.
    mask : ndarray, shape (H, W), bool
        Where points may be chosen (e.g. the left half-image minus the band).
    cell_px : int
        Block size in pixels, >= 1.
    min_score : float
        Threshold on ``score``, px^-2.

    Returns
    -------
    ndarray, shape (N, 2), int32
        ``(u, v)`` of the chosen pixels, blocks in raster order.
    """
    score = np.ascontiguousarray(score, dtype=np.float32)
    mask = np.ascontiguousarray(mask, dtype=np.bool_)
    if score.ndim != 2 or mask.shape != score.shape:
        raise ValueError(f"score and mask must be (H, W) of the same shape, got {score.shape} and {mask.shape}")
    if cell_px < 1:
        raise ValueError(f"cell_px must be >= 1, got {cell_px}")
    height, width = score.shape
    n_cells = -(-height // cell_px) * -(-width // cell_px)
    out = np.empty((n_cells, 2), dtype=np.int32)
    n = _select_kernel(score, mask, int(cell_px), float(min_score), out)
    return out[:n].copy()



#: The texture score is computed in this many bands of rows (each with a
#: halo of the window's reach), whatever the threads, so that the points do
#: not depend on them.
_SCORE_BANDS = 2


def _banded_texture_score(region: NDArray[np.float32], r: int, threads: int | None) -> NDArray[np.float32]:
    """texture_score of ``region`` in _SCORE_BANDS bands of rows, each with a halo, shared by ``threads``."""
    score = np.empty(region.shape, dtype=np.float32)
    cuts = [region.shape[0] * k // _SCORE_BANDS for k in range(_SCORE_BANDS + 1)]
    halo = r + 2  # the Sobel's row and the window's r rows, and one to spare

    def run(k):
        lo, hi = cuts[k], cuts[k + 1]
        a, b = max(0, lo - halo), min(region.shape[0], hi + halo)
        score[lo:hi] = texture_score(region[a:b], r)[lo - a:hi - a]

    share(run, _SCORE_BANDS, 1 if threads is None else int(threads))
    return score


def select_row_candidates(rect, left: NDArray[np.float32], params: DepthParams,
                          threads: int | None = None) -> NDArray[np.int64]:
    """Recognisable points (N, 2) of the rectified left half ``left``, integer window (x, y).

    ``rect`` is the band's :class:`~prismdepth.depth.rectify.Rectification`.
    The score is computed over the mask's bounding box only, with a halo that
    its window and Sobel reach (a quarter to a third of the window lies
    outside the box: the searches' margins), and the cells are cut from a
    corner on the half's own cell grid, so the points are those of scoring
    and tiling the whole half.
    """
    box = rect.mask_box
    if box is None:
        return np.zeros((0, 2), dtype=np.int64)
    y0, y1, x0, x1 = box
    cell = params.cell_px
    height, width = left.shape
    halo = params.patch_radius_px + 2  # the window's r, the Sobel's pixel, and one to spare
    ya, xa = y0 // cell * cell, x0 // cell * cell  # the first cells holding masked pixels, as whole cells
    sy0, sx0 = max(0, min(ya, y0 - halo)), max(0, min(xa, x0 - halo))
    sy1, sx1 = min(height, y1 + halo), min(width, x1 + halo)
    score = _banded_texture_score(left[sy0:sy1, sx0:sx1], params.patch_radius_px, threads)
    pts = select_points(score[ya - sy0:y1 - sy0, xa - sx0:x1 - sx0], rect.mask[ya:y1, xa:x1], cell,
                        params.min_score).astype(np.int64)
    return pts + np.array([xa, ya], dtype=np.int64)

