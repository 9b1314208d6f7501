"""Sparse matching between the two half-images, along calibrated curves.

A scene point seen at ``(u, v)`` in one half of the sensor is seen in the
other half somewhere on a *curve*: the positions its match takes at the K
calibrated distances, piecewise linear in between. Matching is therefore a
1-D search: the patch around ``(u, v)`` is compared by zero-mean normalised
cross-correlation (ZNCC) with patches sampled along the curve, the best one is
refined to sub-pixel precision and re-expressed as the fractional curve
parameter ``t`` (``t = k`` at the k-th calibrated distance), which the lookup
stage turns into depth.

The stage, in the order the daemon calls it:

1. :func:`texture_score` -- Shi-Tomasi corner strength, normalised for
   illumination, at every pixel;
2. :func:`select_points` -- at most one well-textured point per grid cell;
3. :func:`match_along_curves` -- ZNCC search along each point's curve;
4. :func:`left_right_check` -- keep matches that the reverse search confirms.

Pixels are ``(u, v)`` = (column, row), pixel centres at integers (as in
:mod:`prismdepth.optics`); images are indexed ``img[v, u]``.

References: J. Shi and C. Tomasi, "Good features to track", CVPR 1994 (the
minimum eigenvalue criterion); the curves come from the model-free
calibration of Dissanayaka et al., "Calibration of Bi-prism Stereo Systems: A
Model Free Approach".
"""

from __future__ import annotations

import itertools
import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import numba as _nb
import numpy as np
from numba import types as _nt
from numba.extending import intrinsic as _intrinsic
from numpy.typing import NDArray

__all__ = [
    "texture_score",
    "select_points",
    "MatchParams",
    "Matches",
    "match_along_curves",
    "left_right_check",
    "MATCH_OK",
    "MATCH_NAN",
    "MATCH_SRC_OUTSIDE",
    "MATCH_FLAT",
    "MATCH_DST_OUTSIDE",
    "MATCH_OUT_OF_RANGE",
    "MATCH_LOW_SCORE",
    "MATCH_AMBIGUOUS",
    "FLAT_REL_STD",
    "FLAT_ABS_STD",
]

# Why a match was rejected (Matches.reason). The tests run in the order of
# match_along_curves' docstring and the first that fails is reported.
MATCH_OK = 0  #: accepted
MATCH_NAN = 1  #: the point or a curve vertex is NaN, or the curve has zero length
MATCH_SRC_OUTSIDE = 2  #: the source patch leaves the source image
MATCH_FLAT = 3  #: the source patch is flat (no texture to correlate)
MATCH_DST_OUTSIDE = 4  #: the dst patch at the peak, or at a sample the refinement needs, leaves dst
MATCH_OUT_OF_RANGE = 5  #: the peak is outside the curve (in the margin) or at the end of the search
MATCH_LOW_SCORE = 6  #: the peak's ZNCC is below ``min_zncc``
MATCH_AMBIGUOUS = 7  #: another peak of the profile scores above ``uniqueness`` times the best

#: A patch counts as flat when its standard deviation is at most
#: ``FLAT_REL_STD * |mean| + FLAT_ABS_STD`` (intensity units). Relative, so the
#: test does not depend on exposure; one 8-bit quantum in an 81-pixel patch of
#: mean 255 is still 4x above it. The absolute term only guards black patches.
FLAT_REL_STD = 1e-4
FLAT_ABS_STD = 1e-12


# ---------------------------------------------------------------------------
# Texture score and point selection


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


# ---------------------------------------------------------------------------
# ZNCC along the curves


@dataclass(frozen=True)
class MatchParams:
    """Parameters of :func:`match_along_curves`.

    Attributes
    ----------
    radius_px : int
        Patch half-size: patches are ``(2 radius_px + 1)^2`` pixels.
    step_px : float
        Spacing of the candidates along the curve, px of arc length.
    margin_px : float
        The search extends this far (arc length, px) beyond both ends of the
        curve, along the end segments, so that a profile still rising at an
        end is seen to peak *outside* the calibrated range and rejected
        rather than clamped to the end. Should be >= ``step_px`` for a peak
        exactly at an end to have a neighbour on both sides.
    min_zncc : float
        Lowest accepted ZNCC at the peak.
    uniqueness : float
        Reject when another peak of the profile -- a local maximum other
        than the best sample, hence at least two steps from it -- scores
        more than ``uniqueness`` times the best. Local maxima rather than
        "every sample more than 1.5 steps away", because a smooth texture's
        main peak is several steps wide and its own flanks must not count
        as competitors.
    lr_tolerance_px : float
        Tolerance of :func:`left_right_check`, px (the caller passes it on).
    refine_px : float
        Half-spacing, px of arc length, of a second parabola fitted around
        the first one's vertex; 0 keeps the first parabola only. At most
        ``step_px / 2``. Why: the correlation profile of a real patch is not
        symmetric about its peak, and a parabola through samples 1 px apart
        errs by up to ~0.25 px (0.05 px rms) on blurred random texture;
        three more samples 0.25 px apart bring that to ~0.04 px max, for
        three more ZNCCs per point that passed every other test.
    """

    radius_px: int = 4
    step_px: float = 1.0
    margin_px: float = 2.0
    min_zncc: float = 0.8
    uniqueness: float = 0.9
    lr_tolerance_px: float = 1.0
    refine_px: float = 0.25

    def __post_init__(self):
        if self.radius_px < 1:
            raise ValueError(f"MatchParams.radius_px must be >= 1, got {self.radius_px}")
        if not self.step_px > 0:
            raise ValueError(f"MatchParams.step_px must be > 0, got {self.step_px}")
        if not self.margin_px >= 0:
            raise ValueError(f"MatchParams.margin_px must be >= 0, got {self.margin_px}")
        if not 0 <= self.refine_px <= 0.5 * self.step_px:
            raise ValueError(
                f"MatchParams.refine_px must be in [0, step_px / 2] = [0, {0.5 * self.step_px}], "
                f"got {self.refine_px}; the finer samples must stay between the coarse ones"
            )


@dataclass(frozen=True)
class Matches:
    """Result of :func:`match_along_curves`; all arrays have N rows, one per point.

    Attributes
    ----------
    u_px, v_px : ndarray, shape (N,), float64
        Sub-pixel position of the match in the other image (NaN where not ok).
    t : ndarray, shape (N,), float64
        Fractional curve parameter in [0, K-1]: ``t = k`` exactly at the k-th
        curve vertex, linear in arc length in between (NaN where not ok).
    score : ndarray, shape (N,), float32
        Highest ZNCC sampled at the peak -- the best candidate or one of the
        three refinement samples; not the parabola's vertex value -- in
        [-1, 1]. Also given for points rejected after the search (out of
        range, low score, ambiguous), NaN for those rejected before it.
    ok : ndarray, shape (N,), bool
        True where every test passed.
    reason : ndarray, shape (N,), int8, optional
        ``MATCH_*`` code: why the point was rejected (``MATCH_OK`` if not).
    curvature : ndarray, shape (N,), float64, optional
        Second difference of the ZNCC profile at its best sample, per px^2
        of arc length (negative at a peak): how sharply the match is
        located. With the peak's ZNCC it predicts the match's error (see
        :func:`prismdepth.depth.disparity_sigma_px`). NaN for points
        rejected before the sub-pixel stage.
    """

    u_px: NDArray[np.float64]
    v_px: NDArray[np.float64]
    t: NDArray[np.float64]
    score: NDArray[np.float32]
    ok: NDArray[np.bool_]
    reason: NDArray[np.int8] | None = None
    curvature: NDArray[np.float64] | None = None


@_nb.njit(cache=True, nogil=True, inline="always")
def _patch_inside(x, y, r, width, height):  # pragma: no cover - compiled
    # Bilinear taps of the patch centred on (x, y) stay within the image
    # (a sample exactly on the last column/row uses the tap pair before it).
    return x - r >= 0.0 and y - r >= 0.0 and x + r <= width - 1.0 and y + r <= height - 1.0


@_nb.njit(cache=True, nogil=True, inline="always")
def _tap_origin(x, y, r, width, height):  # pragma: no cover - compiled
    """Top-left pixel (x0, y0) of the bilinear taps of a patch centred on (x, y).

    ``floor`` of the position, except that a sample exactly on the last
    column (row) takes the tap pair before it, so that the taps stay inside
    the image (``_patch_inside`` allows a centre up to ``width - 1 - r``).
    """
    x0 = int(math.floor(x))
    y0 = int(math.floor(y))
    if x0 + r >= width - 1:
        x0 -= 1
    if y0 + r >= height - 1:
        y0 -= 1
    return x0, y0


@_nb.njit(cache=True, nogil=True, inline="always")
def _curve_at(curve, cum, first_seg, last_seg, s, k):  # pragma: no cover - compiled
    """Point (u, v), parameter t and segment at arc length s along the polyline, extended beyond its ends.

    ``k`` is where to start looking for the segment: 0, or the segment
    returned for a smaller ``s`` (the candidates come in increasing ``s``).
    On a vertex the earlier segment is taken; zero-length segments are never
    taken (except the first, at ``s = 0``, where ``t = 0``).
    """
    k_last = curve.shape[0] - 1
    total = cum[k_last]
    if s < 0.0:
        g = first_seg
        f = s / (cum[g + 1] - cum[g])
        return (curve[0, 0] + f * (curve[g + 1, 0] - curve[g, 0]),
                curve[0, 1] + f * (curve[g + 1, 1] - curve[g, 1]), f, k)
    if s > total:
        g = last_seg
        f = (s - total) / (cum[g + 1] - cum[g])
        return (curve[k_last, 0] + f * (curve[g + 1, 0] - curve[g, 0]),
                curve[k_last, 1] + f * (curve[g + 1, 1] - curve[g, 1]), k_last + f, k)
    while k < k_last - 1 and s > cum[k + 1]:
        k += 1
    seg = cum[k + 1] - cum[k]
    f = (s - cum[k]) / seg if seg > 0.0 else 0.0
    if f > 1.0:
        f = 1.0
    return (curve[k, 0] + f * (curve[k + 1, 0] - curve[k, 0]),
            curve[k, 1] + f * (curve[k + 1, 1] - curve[k, 1]), k + f, k)


@_nb.njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})
def _zncc_at(flat, width, x, y, r, a_hat, offsets):  # pragma: no cover - compiled
    """ZNCC of the unit, zero-mean source patch with the dst patch sampled bilinearly at (x, y).

    ``flat`` is dst raveled (row stride ``width``), ``(x, y)`` must pass
    ``_patch_inside``, ``a_hat`` (n,) is the source patch raveled with zero
    mean and unit norm, ``offsets`` (n,) the flat offsets ``dy * width + dx``
    of the patch pixels from its top-left one. Readable form::

        b = bilinear(dst, x + dx, y + dy) for dy, dx in [-r, r]^2
        zncc = sum(a_hat * b) / sqrt(sum((b - mean(b))^2))

    ``sum(a_hat * b)`` needs no mean subtraction because ``a_hat`` sums to
    zero. The sums run in float32 on ``b - c``, ``c`` a dst pixel at the
    patch centre: the variance and the ZNCC do not change, and the shift
    removes most of the cancellation in ``sum(b^2) - sum(b)^2 / n`` on bright
    patches. One flat loop over precomputed offsets, rather than rows of
    2r+1 (too short for LLVM's loop vectoriser, and numba leaves the SLP
    vectoriser off), lets LLVM vectorise it with gathers; ``reassoc`` lets it
    split the three reductions. About 1.6x faster than the row loop in a
    micro-benchmark (45 000 patches, r = 4).
    """
    height = flat.shape[0] // width
    x0, y0 = _tap_origin(x, y, r, width, height)
    fx = np.float32(x - x0)
    fy = np.float32(y - y0)
    w00 = (np.float32(1.0) - fx) * (np.float32(1.0) - fy)
    w01 = fx * (np.float32(1.0) - fy)
    w10 = (np.float32(1.0) - fx) * fy
    w11 = fx * fy
    c = flat[y0 * width + x0]
    # Unsigned indices: numba then emits no negative-index wraparound, which
    # would stop the vectoriser.
    i00 = _nb.uint64((y0 - r) * width + x0 - r)
    i01 = i00 + _nb.uint64(1)
    i10 = i00 + _nb.uint64(width)
    i11 = i10 + _nb.uint64(1)
    sb = np.float32(0.0)
    sbb = np.float32(0.0)
    sab = np.float32(0.0)
    n = a_hat.shape[0]
    for q in range(n):
        o = _nb.uint64(offsets[q])
        b = w00 * flat[i00 + o] + w01 * flat[i01 + o] + w10 * flat[i10 + o] + w11 * flat[i11 + o] - c
        sb += b
        sbb += b * b
        sab += a_hat[q] * b
    ssd = float(sbb) - float(sb) * float(sb) / n
    mean = float(sb) / n + c
    thr = FLAT_REL_STD * abs(mean) + FLAT_ABS_STD
    if ssd <= thr * thr * n:
        return 0.0  # flat candidate: the correlation is undefined, count it as none
    return float(sab) / math.sqrt(ssd)


# ---------------------------------------------------------------------------
# Fast path: the bilinear ZNCC from integer-position correlations and box sums
#
# Bilinear sampling is linear, so for a dst patch at (x0 + fx, y0 + fy), with
# corner weights w00 = (1-fx)(1-fy), w01 = fx(1-fy), w10 = (1-fx)fy, w11 = fx fy:
#
#   sum a_hat b = w00 C(x0, y0) + w01 C(x0+1, y0) + w10 C(x0, y0+1) + w11 C(x0+1, y0+1)
#
# with C(x, y) = sum a_hat[dy, dx] D[y + dy, x + dx] the correlation at an
# *integer* centre, and sum b, sum b^2 follow from six box sums of D, D^2 and
# the products of D with its right, lower and diagonal neighbours (which one
# frame-wide pass gives, _box_kernel). Candidates 1 px apart along a curve
# that drifts < 1.5 px in v share their corners: a point needs C on a block of
# about 2-3 rows x 20 columns instead of 4 x 169 bilinear taps per candidate.
# The profile is the same as the direct one (_zncc_at) to rounding (~1e-6).

_VW = 8  #: float32 lanes of one AVX2 vector


def _make_corr_block(n_rows: int, n_vec: int, tap_row_sets: int = 1, strided_patch: bool = False):
    """An intrinsic computing ``n_rows`` x ``8 n_vec`` integer-position correlations.

    ``corr(dl, dl_off, ldw, a, size, out, out_off, out_ld)`` does, readably::

        for rr in range(n_rows):
            for x in range(8 * n_vec):
                out[out_off + rr * out_ld + x] = sum(a[dy * size + dx] * dl[dl_off + (rr + dy) * ldw + dx + x]
                                                     for dy in range(size) for dx in range(size))

    (float32, FMA). Why an intrinsic: that loop nest is what numba generates
    well only with the 8 n_vec x n_rows sums held in vector registers across
    all the taps, and numba's loop vectoriser cannot keep them there (its
    inner loop of ~20 columns reloads and stores them per tap: 4x slower in a
    micro-benchmark) and its SLP vectoriser is off. Up to 8 accumulators, so
    the FMA latency (4 cycles) is hidden. ``tap_row_sets = 2`` keeps a second
    set for the patch's odd rows, added at the end: with one row of
    candidates (prismdepth.rowmatch) there are only ``n_vec`` sums, and each
    FMA waited for the one before on the same sum (13 x 13 taps: ~850 cycles
    a point where the loads allow ~350); ``tap_row_sets = 4`` keeps four, for
    a single vector of candidates with a large patch (prismdepth.rowmatch's
    refinement: 25 x 25 taps; its added time for 4,160 points went from
    2.9 to 2.4 ms against two sets). Callers must keep every read inside
    ``dl`` and every write inside ``out``: nothing is bounds-checked.

    ``strided_patch = True`` makes ``corr(dl, dl_off, ldw, a, a_off, a_ld,
    a_mean, a_scale, size, out, out_off, out_ld)``: the patch is read in
    place, ``a[a_off + dy * a_ld + dx]`` (an image's pixels, ``a_ld`` its
    row length), each tap less ``a_mean``, the sums times ``a_scale`` (both
    float32): the correlations with the unit patch, without first copying
    it out normalised (prismdepth.rowmatch, whose source patches are whole
    pixels; numba's copy loop, with its negative-index checks, cost more
    than the correlations of a 25 x 25 patch).
    """
    if tap_row_sets not in (1, 2, 4):
        raise ValueError(f"tap_row_sets must be 1, 2 or 4, got {tap_row_sets}")

    @_intrinsic
    def corr(typingctx, dl, dl_off, ldw, a, size, out, out_off, out_ld):
        sig = _nt.void(dl, dl_off, ldw, a, size, out, out_off, out_ld)
        return sig, _codegen

    @_intrinsic
    def corr_strided(typingctx, dl, dl_off, ldw, a, a_off, a_ld, a_mean, a_scale, size, out, out_off, out_ld):
        sig = _nt.void(dl, dl_off, ldw, a, a_off, a_ld, a_mean, a_scale, size, out, out_off, out_ld)
        return sig, _codegen

    def _codegen(context, builder, signature, args):
        from llvmlite import ir
        from numba.core import cgutils

        st = signature.args
        i64 = ir.IntType(64)
        vec = ir.VectorType(ir.FloatType(), _VW)

        def as_i64(k):
            return context.cast(builder, args[k], st[k], _nt.int64)

        if strided_patch:  # (dl, dl_off, ldw, a, a_off, a_ld, a_mean, a_scale, size, out, out_off, out_ld)
            i_out = 9
            a_off, a_ld, size = as_i64(4), as_i64(5), as_i64(8)
            a_mean = context.cast(builder, args[6], st[6], _nt.float32)
            a_scale = context.cast(builder, args[7], st[7], _nt.float32)
        else:  # (dl, dl_off, ldw, a, size, out, out_off, out_ld)
            i_out = 5
            a_off, a_ld, size = ir.Constant(i64, 0), as_i64(4), as_i64(4)
        dl_data = context.make_array(st[0])(context, builder, args[0]).data
        a_data = context.make_array(st[3])(context, builder, args[3]).data
        out_data = context.make_array(st[i_out])(context, builder, args[i_out]).data
        dl_off, ldw, out_off, out_ld = as_i64(1), as_i64(2), as_i64(i_out + 1), as_i64(i_out + 2)
        fma = cgutils.get_or_insert_function(builder.module, ir.FunctionType(vec, [vec, vec, vec]),
                                             "llvm.fma.v8f32")
        undef = ir.Constant(vec, ir.Undefined)
        lane0 = ir.Constant(ir.IntType(32), 0)
        zeros = ir.Constant(ir.VectorType(ir.IntType(32), _VW), [0] * _VW)

        def broadcast(x):  # a float32 in every lane
            return builder.shuffle_vector(builder.insert_element(undef, x, lane0), undef, zeros)

        scale = broadcast(a_scale) if strided_patch else None
        acc = [[[cgutils.alloca_once_value(builder, ir.Constant(vec, [0.0] * _VW)) for _ in range(n_vec)]
                for _ in range(n_rows)] for _ in range(tap_row_sets)]

        def taps(dy, which):
            row = builder.add(dl_off, builder.mul(dy, ldw))
            a_row = builder.add(a_off, builder.mul(dy, a_ld))
            with cgutils.for_range(builder, size) as loop_dx:
                dx = loop_dx.index
                w = builder.load(builder.gep(a_data, [builder.add(a_row, dx)]))
                if strided_patch:
                    w = builder.fsub(w, a_mean)
                wv = broadcast(w)
                base = builder.add(row, dx)
                for rr in range(n_rows):
                    rbase = builder.add(base, builder.mul(ir.Constant(i64, rr), ldw))
                    for v in range(n_vec):
                        p = builder.gep(dl_data, [builder.add(rbase, ir.Constant(i64, _VW * v))])
                        x = builder.load(builder.bitcast(p, vec.as_pointer()), align=4, typ=vec)
                        slot = acc[which][rr][v]
                        builder.store(builder.call(fma, [wv, x, builder.load(slot, typ=vec)]), slot)

        if tap_row_sets == 1:
            with cgutils.for_range(builder, size) as loop_dy:
                taps(loop_dy.index, 0)
        else:
            n_sets = ir.Constant(i64, tap_row_sets)
            n_groups = builder.sdiv(size, n_sets)
            with cgutils.for_range(builder, n_groups) as loop_g:
                dy0 = builder.mul(loop_g.index, n_sets)
                for j in range(tap_row_sets):
                    taps(builder.add(dy0, ir.Constant(i64, j)), j)
            done = builder.mul(n_groups, n_sets)
            with cgutils.for_range(builder, builder.sub(size, done)) as loop_rest:
                taps(builder.add(done, loop_rest.index), 0)
        for rr in range(n_rows):
            for v in range(n_vec):
                o = builder.add(builder.add(out_off, builder.mul(ir.Constant(i64, rr), out_ld)),
                                ir.Constant(i64, _VW * v))
                p = builder.gep(out_data, [o])
                total = builder.load(acc[0][rr][v], typ=vec)
                for extra in acc[1:]:
                    total = builder.fadd(total, builder.load(extra[rr][v], typ=vec))
                if strided_patch:
                    total = builder.fmul(total, scale)
                builder.store(total, builder.bitcast(p, vec.as_pointer()), align=4)
        return context.get_dummy_value()

    return corr_strided if strided_patch else corr


_corr_1x1, _corr_1x2, _corr_1x3, _corr_1x4 = (_make_corr_block(1, n) for n in (1, 2, 3, 4))
_corr_2x1, _corr_2x2, _corr_2x3, _corr_2x4 = (_make_corr_block(2, n) for n in (1, 2, 3, 4))
#: With NUMBA_DISABLE_JIT=1 (coverage runs) there is no LLVM to emit the intrinsic: plain loops instead.
_PLAIN_CORR = bool(_nb.config.DISABLE_JIT)


_F4_1D = _nt.float32[::1]


@_nb.njit(_nt.void(_F4_1D, _nt.int64, _nt.int64, _F4_1D, _nt.int64, _F4_1D, _nt.int64, _nt.int64, _nt.int64,
                   _nt.int64), cache=True, nogil=True)
def _corr_rows(dl, dl_off, ldw, a, size, out, out_off, out_ld, n_rows, n_vec):  # pragma: no cover - compiled
    """``n_rows`` (1 or 2) x ``8 n_vec`` (n_vec 1..4) correlations; see _make_corr_block."""
    if _PLAIN_CORR:
        for rr in range(n_rows):
            for x in range(_VW * n_vec):
                s = np.float32(0.0)
                for dy in range(size):
                    for dx in range(size):
                        s += a[dy * size + dx] * dl[dl_off + (rr + dy) * ldw + dx + x]
                out[out_off + rr * out_ld + x] = s
    elif n_rows == 2:
        if n_vec == 4:
            _corr_2x4(dl, dl_off, ldw, a, size, out, out_off, out_ld)
        elif n_vec == 3:
            _corr_2x3(dl, dl_off, ldw, a, size, out, out_off, out_ld)
        elif n_vec == 2:
            _corr_2x2(dl, dl_off, ldw, a, size, out, out_off, out_ld)
        else:
            _corr_2x1(dl, dl_off, ldw, a, size, out, out_off, out_ld)
    else:
        if n_vec == 4:
            _corr_1x4(dl, dl_off, ldw, a, size, out, out_off, out_ld)
        elif n_vec == 3:
            _corr_1x3(dl, dl_off, ldw, a, size, out, out_off, out_ld)
        elif n_vec == 2:
            _corr_1x2(dl, dl_off, ldw, a, size, out, out_off, out_ld)
        else:
            _corr_1x1(dl, dl_off, ldw, a, size, out, out_off, out_ld)


#: The six box sums per window, last axis of _box_kernel's output.
BOX_D, BOX_DD, BOX_H, BOX_V, BOX_DIAG, BOX_ANTI = range(6)


@_nb.njit(cache=True, nogil=True)
def _box_row(img, yy, x_org, sign, col):  # pragma: no cover - compiled
    """Add (sign +1) or remove (-1) image row ``yy``'s six products to the column sums ``col`` (6, wc).

    Rows whose pixels and right and lower neighbours are all inside ``img``
    (all but the image's last row and column) take a loop without per-pixel
    tests, which LLVM vectorises; the rest test each pixel.
    """
    height, width = img.shape
    if yy < 0 or yy >= height:
        return
    wc = col.shape[1]
    if x_org >= 0 and x_org + wc < width and yy + 1 < height:
        top = img[yy, x_org:x_org + wc + 1]
        low = img[yy + 1, x_org:x_org + wc + 1]
        c0, c1, c2, c3, c4, c5 = col[0], col[1], col[2], col[3], col[4], col[5]
        for j in range(wc):
            d = np.float64(top[j])
            dr = np.float64(top[j + 1])
            dd = np.float64(low[j])
            ddr = np.float64(low[j + 1])
            c0[j] += sign * d
            c1[j] += sign * (d * d)
            c2[j] += sign * (d * dr)
            c3[j] += sign * (d * dd)
            c4[j] += sign * (d * ddr)
            c5[j] += sign * (dr * dd)
        return
    below = yy + 1 < height
    for j in range(wc):
        xx = x_org + j
        if xx < 0 or xx >= width:
            continue
        right = xx + 1 < width
        d = np.float64(img[yy, xx])
        dr = np.float64(img[yy, xx + 1]) if right else 0.0
        dd = np.float64(img[yy + 1, xx]) if below else 0.0
        ddr = np.float64(img[yy + 1, xx + 1]) if below and right else 0.0
        col[0, j] += sign * d
        col[1, j] += sign * (d * d)
        col[2, j] += sign * (d * dr)
        col[3, j] += sign * (d * dd)
        col[4, j] += sign * (d * ddr)
        col[5, j] += sign * (dr * dd)


@_nb.njit(
    _nt.void(_nt.Array(_nt.float32, 2, "C", readonly=True), _nt.int64, _nt.int64, _nt.int64,
             _nt.float64[:, :, ::1]),
    cache=True, nogil=True,
)
def _box_kernel(img, x_org, y_org, size, out):  # pragma: no cover - compiled
    """Six sums over every ``size`` x ``size`` window of ``img``, float64.

    ``out[y, x]`` (shape (Hb, Wb, 6)) is for the window whose top-left pixel
    is ``(x_org + x, y_org + y)``, with ``q`` over the window and ``ex``,
    ``ey`` the unit steps: sum D(q), sum D(q)^2, sum D(q) D(q+ex),
    sum D(q) D(q+ey), sum D(q) D(q+ex+ey), sum D(q+ex) D(q+ey) (the BOX_*
    order); pixels outside ``img`` count as 0. Running sums down the columns,
    then along the rows: O(1) per window and quantity, float64 so that
    ``sum b^2 - (sum b)^2 / n`` keeps its digits on bright patches. The
    column sums are quantity-major (6, columns), so that the row updates
    vectorise: 2.6x faster than pixel-major with per-pixel tests (bench-a).
    """
    hb, wb = out.shape[0], out.shape[1]
    col = np.zeros((6, wb + size - 1))
    c0, c1, c2, c3, c4, c5 = col[0], col[1], col[2], col[3], col[4], col[5]
    for yy in range(y_org, y_org + size - 1):
        _box_row(img, yy, x_org, 1.0, col)
    for y in range(hb):
        _box_row(img, y_org + y + size - 1, x_org, 1.0, col)
        # Six independent running sums side by side (one chain each would wait on its adds).
        s0 = s1 = s2 = s3 = s4 = s5 = 0.0
        for j in range(size):
            s0 += c0[j]
            s1 += c1[j]
            s2 += c2[j]
            s3 += c3[j]
            s4 += c4[j]
            s5 += c5[j]
        for x in range(wb):
            if x > 0:
                a = x + size - 1
                b = x - 1
                s0 += c0[a] - c0[b]
                s1 += c1[a] - c1[b]
                s2 += c2[a] - c2[b]
                s3 += c3[a] - c3[b]
                s4 += c4[a] - c4[b]
                s5 += c5[a] - c5[b]
            out[y, x, 0] = s0
            out[y, x, 1] = s1
            out[y, x, 2] = s2
            out[y, x, 3] = s3
            out[y, x, 4] = s4
            out[y, x, 5] = s5
        _box_row(img, y_org + y, x_org, -1.0, col)


@_nb.njit(cache=True, nogil=True, inline="always")
def _zncc_fast(x, y, r, n_pix, cw, nxp, xmin, ymin, nx, nyr, boxes, bx_org, by_org, shift, sum_a,
               d_width, d_height):  # pragma: no cover - compiled
    """The bilinear ZNCC at (x, y) from the correlation block ``cw`` and the box sums; NaN if they do not cover it.

    ``cw[yy * nxp + xx]`` is C at the integer centre (xmin + xx, ymin + yy),
    computed on ``D - shift``; ``sum_a`` is ``sum a_hat`` (float64: a_hat's
    mean is zero only to float32 rounding). Same tap convention and flat test
    as _zncc_at.
    """
    x0, y0 = _tap_origin(x, y, r, d_width, d_height)
    xx = x0 - xmin
    yy = y0 - ymin
    bx = x0 - r - bx_org
    by = y0 - r - by_org
    if not (xx >= 0 and xx + 1 < nx and yy >= 0 and yy + 1 < nyr and bx >= 0 and by >= 0
            and bx + 1 < boxes.shape[1] and by + 1 < boxes.shape[0]):
        return np.nan
    fx = x - x0
    fy = y - y0
    w00 = (1.0 - fx) * (1.0 - fy)
    w01 = fx * (1.0 - fy)
    w10 = (1.0 - fx) * fy
    w11 = fx * fy
    # Scalar reads, not row views: a view of ``boxes`` costs a reference count update.
    sb = (w00 * boxes[by, bx, 0] + w01 * boxes[by, bx + 1, 0] + w10 * boxes[by + 1, bx, 0]
          + w11 * boxes[by + 1, bx + 1, 0])
    sbb = (w00 * w00 * boxes[by, bx, 1] + w01 * w01 * boxes[by, bx + 1, 1] + w10 * w10 * boxes[by + 1, bx, 1]
           + w11 * w11 * boxes[by + 1, bx + 1, 1]
           + 2.0 * (w00 * w01 * boxes[by, bx, 2] + w10 * w11 * boxes[by + 1, bx, 2] + w00 * w10 * boxes[by, bx, 3]
                    + w01 * w11 * boxes[by, bx + 1, 3] + w00 * w11 * boxes[by, bx, 4] + w01 * w10 * boxes[by, bx, 5]))
    # A product, not two divisions: the reciprocal is loop-invariant once this is inlined in the profile loop.
    mean = sb * (1.0 / n_pix)
    ssd = sbb - sb * mean
    thr = FLAT_REL_STD * abs(mean) + FLAT_ABS_STD
    if ssd <= thr * thr * n_pix:
        return 0.0  # flat candidate, as in _zncc_at
    q = yy * nxp + xx
    sab = (w00 * cw[q] + w01 * cw[q + 1] + w10 * cw[q + nxp] + w11 * cw[q + nxp + 1]
           + (shift - mean) * sum_a)
    return sab / math.sqrt(ssd)


_F4_2D_RO = _nt.Array(_nt.float32, 2, "C", readonly=True)
_F8_1D_RO = _nt.Array(_nt.float64, 1, "C", readonly=True)
_F8_2D_RO = _nt.Array(_nt.float64, 2, "C", readonly=True)
_F8_3D_RO = _nt.Array(_nt.float64, 3, "C", readonly=True)
_I8_1D_RO = _nt.Array(_nt.int64, 1, "C", readonly=True)
#: How far inside the image's far edges a warped source patch must stay, px (see _source_patch).
_SRC_EDGE_PX = 1e-3


@_nb.njit(cache=True, nogil=True, fastmath={"reassoc", "contract"})
def _source_patch(src, pu, pv, aff, r, tap_x, tap_y, a_hat, tap_fx, tap_fy, tap_k):  # pragma: no cover - compiled
    """Sample the source patch at (pu, pv) into ``a_hat`` and normalise it: zero mean, unit norm.

    ``aff`` (4,) maps a dst patch offset (dx, dy) to the src offset
    (a0 dx + a1 dy, a2 dx + a3 dy); (1, 0, 0, 1) samples a plain square
    patch; ``tap_x``, ``tap_y`` (n,) float32 are the taps' offsets
    ``(dx - r, dy - r)`` in raster order, ``tap_fx``, ``tap_fy`` (n,)
    float32 and ``tap_k`` (n,) uint32 scratch. Returns ``(status, mean, sum a_hat)``: status 0, or
    MATCH_SRC_OUTSIDE / MATCH_FLAT (then ``a_hat`` is not normalised).
    A function of its own, with its sums reassociated: inside the long
    match kernel the three 169-long reductions ran as serial float64 chains
    (about 3x slower).
    """
    s_height, s_width = src.shape
    size = 2 * r + 1
    n_pix = size * size
    a0, a1, a2, a3 = aff[0], aff[1], aff[2], aff[3]
    plain = a0 == 1.0 and a1 == 0.0 and a2 == 0.0 and a3 == 1.0
    if plain:
        if not _patch_inside(pu, pv, r, s_width, s_height):
            return 2, 0.0, 0.0  # MATCH_SRC_OUTSIDE
        x0, y0 = _tap_origin(pu, pv, r, s_width, s_height)
        fx = pu - x0
        fy = pv - y0
        for dy in range(size):
            yy = y0 - r + dy
            for dx in range(size):
                xx = x0 - r + dx
                a_hat[dy * size + dx] = ((1.0 - fy) * ((1.0 - fx) * src[yy, xx] + fx * src[yy, xx + 1])
                                         + fy * ((1.0 - fx) * src[yy + 1, xx] + fx * src[yy + 1, xx + 1]))
    else:
        # The warped patch is a parallelogram: its corners bound it. The
        # 1e-3 px inside the far edges keeps every tap in the image although
        # the taps' positions are float32 (rounding ~1e-6 px).
        ext_u = r * (abs(a0) + abs(a1))
        ext_v = r * (abs(a2) + abs(a3))
        if not (pu - ext_u >= _SRC_EDGE_PX and pv - ext_v >= _SRC_EDGE_PX
                and pu + ext_u < s_width - 1.0 - _SRC_EDGE_PX and pv + ext_v < s_height - 1.0 - _SRC_EDGE_PX):
            return 2, 0.0, 0.0  # MATCH_SRC_OUTSIDE
        # Sample src where the dst patch's pixels map back to: the two
        # halves see a surface with different scale and shear, and a
        # square patch in each would not show the same texture.
        # Readable form (left for reference; the float64 row loop it was, 2x slower)::
        #
        #     a_hat[dy, dx] = bilinear(src, pu + a0 ox + a1 oy, pv + a2 ox + a3 oy), (ox, oy) = (dx - r, dy - r)
        #
        # Flat loops over the taps (rows of 13 are too short for the
        # vectoriser), in float32 relative to the pixel (xb, yb) at the
        # parallelogram's top-left corner: positions stay small, exact to
        # ~1e-6 px, and no offset is negative. 2.1x faster than the float64
        # row loop (bench-a, 6,200 points: 1,170 -> 550 ns a patch).
        xb = int(math.floor(pu - ext_u))
        yb = int(math.floor(pv - ext_v))
        flat = src.reshape(-1)[yb * s_width + xb:]
        fu = np.float32(pu - xb)
        fv = np.float32(pv - yb)
        f0, f1, f2, f3 = np.float32(a0), np.float32(a1), np.float32(a2), np.float32(a3)
        w32 = _nb.uint32(s_width)
        zero = np.float32(0.0)
        # Two loops: the taps' positions and weights (vectorised: pure arithmetic), then
        # the reads (scalar: LLVM emits no gathers for this CPU, whose gathers are slow).
        for q in range(n_pix):
            # max: the corner tap is at >= 0 exactly, but float32 rounding may put it at -1e-7.
            su = max(fu + f0 * tap_x[q] + f1 * tap_y[q], zero)
            sv = max(fv + f2 * tap_x[q] + f3 * tap_y[q], zero)
            xf = np.floor(su)  # float32 (math.floor would give an int, and float64 arithmetic after it)
            yf = np.floor(sv)
            tap_fx[q] = su - xf
            tap_fy[q] = sv - yf
            tap_k[q] = _nb.uint32(yf) * w32 + _nb.uint32(xf)
        for q in range(n_pix):
            k = tap_k[q]
            fx = tap_fx[q]
            top = flat[k] + fx * (flat[k + _nb.uint32(1)] - flat[k])
            bot = flat[k + w32] + fx * (flat[k + w32 + _nb.uint32(1)] - flat[k + w32])
            a_hat[q] = top + tap_fy[q] * (bot - top)
    total_a = 0.0
    for q in range(n_pix):
        total_a += a_hat[q]
    mean_a = total_a / n_pix
    ssd_a = 0.0
    for q in range(n_pix):
        d = a_hat[q] - mean_a
        ssd_a += d * d
    thr = FLAT_REL_STD * abs(mean_a) + FLAT_ABS_STD
    if ssd_a <= thr * thr * n_pix:
        return 3, mean_a, 0.0  # MATCH_FLAT
    inv_norm = 1.0 / math.sqrt(ssd_a)
    sum_a = 0.0
    for q in range(n_pix):
        a_hat[q] = (a_hat[q] - mean_a) * inv_norm
        sum_a += a_hat[q]
    return 0, mean_a, sum_a


@_nb.njit(cache=True, nogil=True)
def _fill_block(dst, x_org, y_org, rows, cols, shift, dl):  # pragma: no cover - compiled
    """``dl[rr * cols + cc] = dst[y_org + rr, x_org + cc] - shift``, 0 outside ``dst``."""
    height, width = dst.shape
    if x_org >= 0 and y_org >= 0 and x_org + cols <= width and y_org + rows <= height:
        for rr in range(rows):
            base = rr * cols
            for cc in range(cols):
                dl[base + cc] = dst[y_org + rr, x_org + cc] - shift
        return
    for rr in range(rows):
        yy = y_org + rr
        for cc in range(cols):
            xx = x_org + cc
            if yy >= 0 and yy < height and xx >= 0 and xx < width:
                dl[rr * cols + cc] = dst[yy, xx] - shift
            else:
                dl[rr * cols + cc] = 0.0


#: Largest correlation block per point (columns x rows) the fast path takes;
#: bigger ones (a curve far from horizontal) use the direct ZNCC per candidate.
_BLOCK_MAX_COLS = 128
_BLOCK_MAX_ROWS = 16


@_nb.njit(cache=True, nogil=True, inline="always")
def _second_peak(prof, valid, n_cand, j_best):  # pragma: no cover - compiled
    """The uniqueness test's competitor: the best local maximum of the valid profile other than ``j_best``.

    A sample counts when it is not below its valid neighbours and strictly above the one before it
    (see MatchParams.uniqueness); -inf when there is none. Shared with prismdepth.rowmatch.
    """
    second = -np.inf
    for j in range(n_cand):
        if j == j_best or not valid[j]:
            continue
        z = prof[j]
        if j > 0 and valid[j - 1] and not z > prof[j - 1]:
            continue
        if j < n_cand - 1 and valid[j + 1] and not z >= prof[j + 1]:
            continue
        if z > second:
            second = z
    return second


@_nb.njit(cache=True, nogil=True, inline="always")
def _vertex(f_m, f_0, f_p, limit):  # pragma: no cover - compiled
    """Offset of the parabola through three equally spaced samples' vertex, in steps, within +-limit (0 if flat)."""
    curv = f_m - 2.0 * f_0 + f_p
    delta = 0.5 * (f_m - f_p) / curv if curv < 0.0 else 0.0
    return min(max(delta, -limit), limit)


@_nb.njit(
    _nt.void(_F4_2D_RO, _F4_2D_RO, _F8_2D_RO, _F8_3D_RO, _F8_2D_RO, _F8_1D_RO, _F8_3D_RO, _I8_1D_RO,
             _nt.float64[:, ::1], _nt.float32[::1], _nt.int8[::1], _nt.float64[::1]),
    cache=True, nogil=True,
)
def _match_kernel(src, dst, pts_uv, curves_uv, src_affine, prm, boxes, box_org, out_uvt, out_score,
                  out_reason, out_curv):  # pragma: no cover - compiled
    """ZNCC search along the curves for a chunk of points; see match_along_curves.

    ``src_affine`` (N, 4) maps a dst patch offset (dx, dy) to the src offset
    (a0 dx + a1 dy, a2 dx + a3 dy); all rows (1, 0, 0, 1) for a plain patch.
    ``prm`` = (radius_px, step_px, margin_px, min_zncc, uniqueness, refine_px);
    ``boxes`` (Hb, Wb, 6) are dst's box sums (_box_kernel) for windows with
    top-left ``box_org`` + (x, y); ``out_uvt`` (N, 3) gets (u, v, t),
    ``out_score`` (N,), ``out_reason`` (N,) and ``out_curv`` (N,) the rest.

    Each candidate's ZNCC comes from _zncc_fast (a block of integer-position
    correlations per point, _corr_rows, and the box sums); where those do not
    cover it, from _zncc_at directly: same value to rounding.
    """
    r = int(prm[0])
    step = prm[1]
    margin = prm[2]
    min_zncc = prm[3]
    uniq = prm[4]
    fine = prm[5]
    size = 2 * r + 1
    n_pix = size * size
    d_height, d_width = dst.shape
    bx_org = box_org[0]
    by_org = box_org[1]
    flat = dst.reshape(-1)
    offsets = np.empty(n_pix, dtype=np.int64)
    for dy in range(size):
        for dx in range(size):
            offsets[dy * size + dx] = dy * d_width + dx
    tap_x = np.empty(n_pix, dtype=np.float32)
    tap_y = np.empty(n_pix, dtype=np.float32)
    tap_fx = np.empty(n_pix, dtype=np.float32)  # scratch of _source_patch
    tap_fy = np.empty(n_pix, dtype=np.float32)
    tap_k = np.empty(n_pix, dtype=np.uint32)
    for dy in range(size):
        for dx in range(size):
            tap_x[dy * size + dx] = dx - r
            tap_y[dy * size + dx] = dy - r
    n_pts = pts_uv.shape[0]
    n_vert = curves_uv.shape[1]
    a_hat = np.empty(n_pix, dtype=np.float32)
    cum = np.empty(n_vert)
    prof = np.empty(64)
    valid = np.empty(64, dtype=np.bool_)
    cand_u = np.empty(64)
    cand_v = np.empty(64)
    # The dst pixels a point's candidates read, minus a constant, and their correlations with a_hat.
    ldw_max = _BLOCK_MAX_COLS + _VW + 2 * r
    dl = np.zeros((_BLOCK_MAX_ROWS + 2 * r + 1) * ldw_max, dtype=np.float32)
    cw = np.zeros(_BLOCK_MAX_ROWS * (_BLOCK_MAX_COLS + _VW), dtype=np.float32)
    for i in range(n_pts):
        out_uvt[i, 0] = np.nan
        out_uvt[i, 1] = np.nan
        out_uvt[i, 2] = np.nan
        out_score[i] = np.nan
        out_curv[i] = np.nan
        pu = pts_uv[i, 0]
        pv = pts_uv[i, 1]
        curve = curves_uv[i]
        # --- the curve: NaN vertices, arc length, non-degenerate end segments
        bad = math.isnan(pu) or math.isnan(pv)
        cum[0] = 0.0
        for k in range(n_vert):
            if math.isnan(curve[k, 0]) or math.isnan(curve[k, 1]):
                bad = True
            if k > 0:
                cum[k] = cum[k - 1] + math.hypot(curve[k, 0] - curve[k - 1, 0], curve[k, 1] - curve[k - 1, 1])
        total = cum[n_vert - 1]
        if bad or not total > 0.0:
            out_reason[i] = 1  # MATCH_NAN
            continue
        first_seg = 0
        while cum[first_seg + 1] - cum[first_seg] <= 0.0:
            first_seg += 1
        last_seg = n_vert - 2
        while cum[last_seg + 1] - cum[last_seg] <= 0.0:
            last_seg -= 1
        # --- the source patch, normalised once: a_hat = (a - mean) / ||a - mean||
        status, mean_a, sum_a = _source_patch(src, pu, pv, src_affine[i], r, tap_x, tap_y, a_hat, tap_fx, tap_fy,
                                              tap_k)
        if status != 0:
            out_reason[i] = status  # MATCH_SRC_OUTSIDE or MATCH_FLAT
            continue
        # --- the candidates: every `step` of arc length over [-margin, total + margin], centred
        n_cand = int(math.floor((total + 2.0 * margin) / step + 1e-9)) + 1
        if n_cand > prof.shape[0]:
            prof = np.empty(2 * n_cand)
            valid = np.empty(2 * n_cand, dtype=np.bool_)
            cand_u = np.empty(2 * n_cand)
            cand_v = np.empty(2 * n_cand)
        s_first = 0.5 * (total - (n_cand - 1) * step)
        seg = 0
        xmin = ymin = 1 << 40
        xmax = ymax = -(1 << 40)
        for j in range(n_cand):
            cu, cv, _t, seg = _curve_at(curve, cum, first_seg, last_seg, s_first + j * step, seg)
            cand_u[j] = cu
            cand_v[j] = cv
            valid[j] = _patch_inside(cu, cv, r, d_width, d_height)
            if valid[j]:
                x0, y0 = _tap_origin(cu, cv, r, d_width, d_height)
                xmin = min(xmin, x0)
                xmax = max(xmax, x0 + 1)
                ymin = min(ymin, y0)
                ymax = max(ymax, y0 + 1)
        # --- the correlation block: C at integer centres [xmin, xmax] x [ymin, ymax], on D - mean_a
        nx = xmax - xmin + 1
        nyr = ymax - ymin + 1
        if nx < 1 or nx > _BLOCK_MAX_COLS or nyr > _BLOCK_MAX_ROWS:
            nx = nyr = 0  # no block: every candidate goes the direct way
        n_vec = (nx + _VW - 1) // _VW
        nxp = _VW * n_vec
        ldw = nxp + 2 * r
        shift = np.float32(mean_a)
        if nx > 0:
            _fill_block(dst, xmin - r, ymin - r, nyr + 2 * r, ldw, shift, dl)
            for c0 in range(0, nxp, 4 * _VW):
                nv = min(4, (nxp - c0) // _VW)
                rr = 0
                while rr < nyr:
                    nr = 2 if rr + 1 < nyr else 1
                    _corr_rows(dl, rr * ldw + c0, ldw, a_hat, size, cw, rr * nxp + c0, nxp, nr, nv)
                    rr += nr
        # --- the profile
        best = -np.inf
        j_best = -1
        for j in range(n_cand):
            if valid[j]:
                z = _zncc_fast(cand_u[j], cand_v[j], r, n_pix, cw, nxp, xmin, ymin, nx, nyr, boxes, bx_org, by_org,
                               shift, sum_a, d_width, d_height)
                if math.isnan(z):
                    z = _zncc_at(flat, d_width, cand_u[j], cand_v[j], r, a_hat, offsets)
                prof[j] = z
                if z > best:
                    best = z
                    j_best = j
            else:
                prof[j] = np.nan
        if j_best < 0:
            out_reason[i] = 4  # MATCH_DST_OUTSIDE
            continue
        out_score[i] = best
        if j_best == 0 or j_best == n_cand - 1:
            out_reason[i] = 5  # MATCH_OUT_OF_RANGE: still rising at the end of the search
            continue
        if not (valid[j_best - 1] and valid[j_best + 1]):
            out_reason[i] = 4  # MATCH_DST_OUTSIDE: cannot tell whether it is a peak
            continue
        if best < min_zncc:
            out_reason[i] = 6  # MATCH_LOW_SCORE
            continue
        # --- uniqueness: the best other local maximum of the valid profile
        second = _second_peak(prof, valid, n_cand, j_best)
        if second > uniq * best:
            out_reason[i] = 7  # MATCH_AMBIGUOUS
            continue
        # --- sub-pixel: the parabola through the best sample and its neighbours ...
        f_m = prof[j_best - 1]
        f_p = prof[j_best + 1]
        out_curv[i] = (f_m - 2.0 * best + f_p) / (step * step)
        s_peak = s_first + (j_best + _vertex(f_m, best, f_p, 0.5)) * step
        # ... then a second one, `fine` px either side of the first vertex
        if fine > 0.0:
            g_m = g_0 = g_p = 0.0
            inside = True
            for h in range(3):
                cu, cv, _t, _k = _curve_at(curve, cum, first_seg, last_seg, s_peak + (h - 1) * fine, 0)
                if not _patch_inside(cu, cv, r, d_width, d_height):
                    inside = False
                    break
                z = _zncc_fast(cu, cv, r, n_pix, cw, nxp, xmin, ymin, nx, nyr, boxes, bx_org, by_org, shift,
                               sum_a, d_width, d_height)
                if math.isnan(z):
                    z = _zncc_at(flat, d_width, cu, cv, r, a_hat, offsets)
                if h == 0:
                    g_m = z
                elif h == 1:
                    g_0 = z
                else:
                    g_p = z
            if not inside:
                out_reason[i] = 4  # MATCH_DST_OUTSIDE (only where the curve bends sharply at the edge)
                continue
            s_peak += _vertex(g_m, g_0, g_p, 1.0) * fine
            out_score[i] = max(best, g_m, g_0, g_p)
        if s_peak < 0.0 or s_peak > total:
            out_reason[i] = 5  # MATCH_OUT_OF_RANGE: the peak is in the margin
            continue
        cu, cv, t, _k = _curve_at(curve, cum, first_seg, last_seg, s_peak, 0)
        out_uvt[i, 0] = cu
        out_uvt[i, 1] = cv
        out_uvt[i, 2] = min(max(t, 0.0), n_vert - 1.0)
        out_reason[i] = 0


#: Threads ``match_along_curves`` uses when not told: 1, no internal pool. The
#: daemon matches band frames in parallel on its own workers, and a pool inside
#: each call would put 4 busy threads on 2 cores. Offline callers may pass more.
DEFAULT_THREADS = 1
#: Points per chunk: each chunk (rows of points in raster order) takes the
#: box sums of its own curves' bounding box, so chunks split that work too;
#: the chunks depend on N only, never on ``threads``, so the results do not
#: either (the box sums' float64 rounding depends on where they start). At
#: most this many points a chunk, and an even number of chunks (when more than
#: one), so that two threads get the same share: 6,512 points made 5 chunks,
#: and one of two threads matched 3 of them.
_CHUNK_PTS = 1536
# One pool for the process, created on first use: starting threads costs about
# as much as matching a few hundred points. Calls from several threads share
# it; each call only waits for its own chunks.
_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def _pool() -> ThreadPoolExecutor:
    global _POOL
    with _POOL_LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(max_workers=max(2, os.cpu_count() or 1), thread_name_prefix="prismdepth-match")
        return _POOL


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


def _share(run, n_tasks: int, threads: int) -> None:
    """``run(k)`` for k in range(n_tasks), on the calling thread and ``threads - 1`` pool threads.

    Each thread takes the next task when it is done with one, so uneven
    chunks balance themselves, and the caller works too instead of waiting:
    with the pool busy (another caller's tasks), it still finishes alone.
    """
    if threads <= 1 or n_tasks <= 1:
        for k in range(n_tasks):
            run(k)
        return
    tasks = itertools.count()  # next() is atomic under the GIL
    errors = []

    def worker():
        for k in tasks:
            if k >= n_tasks:
                return
            try:
                run(k)
            except BaseException as exc:  # re-raised in the caller
                errors.append(exc)
                return

    futures = [_pool().submit(worker) for _ in range(min(threads, n_tasks) - 1)]
    worker()
    for fut in futures:
        fut.result()
    if errors:
        raise errors[0]


# Per thread, the buffer the box sums of its chunks go to: a chunk's (~2 MB)
# then stays in the core's L2 cache between _box_kernel and _match_kernel,
# and no thread maps, faults in and unmaps fresh pages per call (two threads
# doing that at once serialise on the process's memory map and shoot down
# each other's TLB).
_SCRATCH = threading.local()


def _scratch_f8(n: int) -> NDArray[np.float64]:
    buf = getattr(_SCRATCH, "f8", None)
    if buf is None or buf.size < n:
        buf = _SCRATCH.f8 = np.empty(n)
    return buf[:n]


def dst_box_sums(dst: NDArray[np.float32], curves_uv: NDArray[np.float64], radius_px: int,
                 margin_px: float, scratch: bool = False) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
    """Box sums of ``dst`` (see _box_kernel) over the windows the curves' candidates can use.

    Returns ``(boxes, origin)``: ``boxes`` (Hb, Wb, 6) float64 for the windows
    whose top-left pixel is ``origin + (x, y)``, covering the bounding box of
    the finite curve vertices widened by ``margin_px`` (the search's
    extension past the ends) and one pixel; empty if there is none. With
    ``scratch``, ``boxes`` is a view of this thread's scratch buffer, valid
    until the thread's next call with ``scratch``.
    """
    size = 2 * radius_px + 1
    height, width = dst.shape
    box = finite_bbox(curves_uv)
    origin = np.zeros(2, dtype=np.int64)
    if box is None:
        return np.zeros((0, 0, 6)), origin
    u_min, u_max, v_min, v_max = box
    pad = margin_px + 2.0
    x0 = max(0, int(math.floor(u_min - pad)) - radius_px)
    y0 = max(0, int(math.floor(v_min - pad)) - radius_px)
    x1 = min(width - size, int(math.ceil(u_max + pad)) - radius_px)
    y1 = min(height - size, int(math.ceil(v_max + pad)) - radius_px)
    if x1 < x0 or y1 < y0:
        return np.zeros((0, 0, 6)), origin
    shape = (y1 - y0 + 1, x1 - x0 + 1, 6)
    boxes = _scratch_f8(shape[0] * shape[1] * 6).reshape(shape) if scratch else np.empty(shape)
    _box_kernel(dst, x0, y0, size, boxes)
    origin[:] = (x0, y0)
    return boxes, origin


def _as_c(a, dtype):
    """C-contiguous array of ``dtype``; read-only arrays are fine (the kernels take them as such)."""
    return np.ascontiguousarray(a, dtype=dtype)


def match_along_curves(src: NDArray[np.float32], dst: NDArray[np.float32], pts_uv: NDArray[np.float64],
                       curves_uv: NDArray[np.float64], params: MatchParams = MatchParams(),
                       src_affine: NDArray[np.float64] | None = None, threads: int | None = None) -> Matches:
    """Find each point's match along its curve by ZNCC, to sub-pixel precision.

    For point ``i``, the ``(2r+1)^2`` patch of ``src`` centred on
    ``pts_uv[i]`` (bilinear when not on the pixel grid) is compared with
    ``dst`` patches sampled bilinearly at candidates along the polyline
    ``curves_uv[i]``: ``M = floor((L + 2 margin) / step) + 1`` candidates
    ``step`` px of arc length apart, centred on the curve of length ``L``,
    those beyond the ends on the end segments extended. The ZNCC

    .. math:: \\rho = \\frac{\\sum (a - \\bar a)(b - \\bar b)}
                          {\\sqrt{\\sum (a - \\bar a)^2 \\sum (b - \\bar b)^2}}

    is maximised over the candidates whose patch lies inside ``dst`` (the
    others are skipped). The parabola through the best sample and its two
    neighbours gives a sub-pixel arc length, a second parabola through three
    samples ``refine_px`` apart around it the final one (see
    :class:`MatchParams`), which is mapped back to ``(u, v)`` and ``t``.

    The tests, in order; the first that fails rejects the point (``ok``
    False, ``reason`` the ``MATCH_*`` code):

    1. ``MATCH_NAN``: the point or a curve vertex is NaN, or the curve has
       zero length;
    2. ``MATCH_SRC_OUTSIDE``: the source patch leaves ``src``;
    3. ``MATCH_FLAT``: the source patch is flat (see :data:`FLAT_REL_STD`);
    4. ``MATCH_DST_OUTSIDE``: no candidate patch lies inside ``dst``;
    5. ``MATCH_OUT_OF_RANGE``: the best is the first or last candidate;
    6. ``MATCH_DST_OUTSIDE``: a neighbour of the best is outside ``dst``;
    7. ``MATCH_LOW_SCORE``: the best ZNCC is below ``min_zncc``;
    8. ``MATCH_AMBIGUOUS``: another local maximum of the profile (a sample
       not below its valid neighbours, strictly above the one before it)
       exceeds ``uniqueness`` times the best;
    9. ``MATCH_DST_OUTSIDE``: a sample of the second parabola leaves ``dst``;
    10. ``MATCH_OUT_OF_RANGE``: the refined peak is outside the curve,
        i.e. ``t`` outside ``[0, K-1]`` (it lies in the margin).

    A candidate whose own dst patch is flat scores 0.

    Parameters
    ----------
    src, dst : ndarray, shape (H, W), float32
        The image the points are in and the one their matches are in
        (usually the same frame, the halves being told apart by the points
        and curves); intensity, any linear unit, finite.
    pts_uv : ndarray, shape (N, 2), float64
        ``(u, v)`` of the points in ``src``, px.
    curves_uv : ndarray, shape (N, K, 2), float64
        ``(u, v)`` in ``dst`` of each point's match at the K calibrated
        distances, K >= 2, px.
    params : MatchParams
    src_affine : ndarray, shape (N, 4), float64, optional
        Per point, the linear map ``(a0, a1, a2, a3)`` from a dst patch offset
        ``(dx, dy)`` to the src offset ``(a0 dx + a1 dy, a2 dx + a3 dy)``: the
        inverse of the local Jacobian d(dst)/d(src). The src patch is then
        sampled on that parallelogram so that both patches show the same piece
        of surface (the prism's halves image it with different scale and
        shear). Default: plain square patches.
    threads : int, optional
        Threads that match the chunks of points (``_CHUNK_PTS`` each, with
        their box sums): the calling thread and ``threads - 1`` of a shared
        pool (the kernels release the GIL); default :data:`DEFAULT_THREADS`
        (1: the calling thread only). The result does not depend on it.

    Returns
    -------
    Matches

    Notes
    -----
    Each candidate's ZNCC is computed without sampling its patch: bilinear
    sampling is linear, so the numerator is the bilinear blend of four
    correlations at integer positions, which neighbouring candidates share
    (one small block per point, in SIMD registers), and the patch's sum and
    sum of squares are blends of six box sums of ``dst`` computed once per
    call over the curves' bounding box. Same ZNCC as sampling the patch, to
    float rounding (~1e-6), about 10x fewer operations. Not
    ``parallel=True``: the daemon calls this from its own worker threads and
    numba's default workqueue threading layer must not be entered
    concurrently.
    """
    src = _as_c(src, np.float32)
    dst = _as_c(dst, np.float32)
    pts_uv = _as_c(pts_uv, np.float64)
    curves_uv = _as_c(curves_uv, np.float64)
    if src.ndim != 2 or dst.ndim != 2:
        raise ValueError(f"src and dst must be single-channel (H, W) images, got {src.shape} and {dst.shape}")
    if pts_uv.ndim != 2 or pts_uv.shape[1] != 2:
        raise ValueError(f"pts_uv must be (N, 2) as (u, v), got shape {pts_uv.shape}")
    n_pts = pts_uv.shape[0]
    if curves_uv.ndim != 3 or curves_uv.shape[0] != n_pts or curves_uv.shape[2] != 2 or curves_uv.shape[1] < 2:
        raise ValueError(
            f"curves_uv must be (N, K, 2) with N = {n_pts} (one curve per point) and K >= 2, "
            f"got shape {curves_uv.shape}"
        )
    if src_affine is None:
        src_affine = np.broadcast_to(np.array([1.0, 0.0, 0.0, 1.0]), (n_pts, 4))
    src_affine = _as_c(src_affine, np.float64)
    if src_affine.shape != (n_pts, 4):
        raise ValueError(f"src_affine must be (N, 4) with N = {n_pts}, got shape {src_affine.shape}")
    prm = np.array([params.radius_px, params.step_px, params.margin_px, params.min_zncc, params.uniqueness,
                    params.refine_px], dtype=np.float64)
    threads = DEFAULT_THREADS if threads is None else int(threads)
    if threads < 1:
        raise ValueError(f"threads must be >= 1, got {threads}")
    uvt = np.empty((n_pts, 3))
    score = np.empty(n_pts, dtype=np.float32)
    reason = np.empty(n_pts, dtype=np.int8)
    curv = np.empty(n_pts)
    n_chunks = -(-n_pts // _CHUNK_PTS)
    n_chunks += n_chunks % 2 if n_chunks > 1 else 0
    bounds = np.linspace(0, n_pts, n_chunks + 1).astype(np.int64)

    def run(k):
        lo, hi = bounds[k], bounds[k + 1]
        boxes, origin = dst_box_sums(dst, curves_uv[lo:hi], params.radius_px, params.margin_px, scratch=True)
        _match_kernel(src, dst, pts_uv[lo:hi], curves_uv[lo:hi], src_affine[lo:hi], prm, boxes, origin, uvt[lo:hi],
                      score[lo:hi], reason[lo:hi], curv[lo:hi])

    _share(run, n_chunks, threads)
    return Matches(u_px=uvt[:, 0].copy(), v_px=uvt[:, 1].copy(), t=uvt[:, 2].copy(), score=score,
                   ok=reason == MATCH_OK, reason=reason, curvature=curv)


def left_right_check(m: Matches, back: Matches, pts_uv: NDArray[np.float64], tol_px: float) -> NDArray[np.bool_]:
    """Keep matches that the reverse search confirms.

    Parameters
    ----------
    m : Matches
        Forward matches of ``pts_uv`` (src -> dst).
    back : Matches
        Reverse matches, row for row: the caller matched ``(m.u_px, m.v_px)``
        back from dst to src along the reverse curves with
        :func:`match_along_curves` (any row where ``m`` failed may hold
        anything; it is rejected regardless).
    pts_uv : ndarray, shape (N, 2), float64
        The original points in src, px.
    tol_px : float
        Largest accepted distance between a point and its reverse match, px.

    Returns
    -------
    ndarray, shape (N,), bool
        ``m.ok & back.ok & (|back - pts_uv| <= tol_px)``.
    """
    pts_uv = np.asarray(pts_uv, dtype=np.float64)
    n = m.ok.shape[0]
    if back.ok.shape[0] != n or pts_uv.shape != (n, 2):
        raise ValueError(
            f"left_right_check needs the same N everywhere: m has {n}, back {back.ok.shape[0]}, "
            f"pts_uv shape {pts_uv.shape}"
        )
    with np.errstate(invalid="ignore"):
        dist = np.hypot(back.u_px - pts_uv[:, 0], back.v_px - pts_uv[:, 1])
        return m.ok & back.ok & (dist <= tol_px)
