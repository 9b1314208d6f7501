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

import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numba as _nb
import numpy as np
from numba import types as _nt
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
    img = np.asarray(img, dtype=np.float32)
    if img.ndim != 2:
        raise ValueError(f"texture_score expects a single-channel (H, W) image, got shape {img.shape}")
    size = (2 * radius_px + 1, 2 * radius_px + 1)
    # Sobel 3x3 is [1 2 1]^T x [-1 0 1]: 8 x the derivative.
    gu = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gv = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    juu = cv2.boxFilter(gu * gu, cv2.CV_32F, size, normalize=False)
    jvv = cv2.boxFilter(gv * gv, cv2.CV_32F, size, normalize=False)
    juv = cv2.boxFilter(gu * gv, cv2.CV_32F, size, normalize=False)
    mean = cv2.boxFilter(img, cv2.CV_32F, size, normalize=True)
    half_trace = 0.5 * (juu + jvv)
    lam_min = half_trace - np.sqrt(0.25 * (juu - jvv) ** 2 + juv * juv)
    mean2 = mean * mean
    out = np.zeros_like(lam_min)
    np.divide(np.maximum(lam_min, 0.0), mean2, out=out, where=mean2 > 0)
    return out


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
    """

    u_px: NDArray[np.float64]
    v_px: NDArray[np.float64]
    t: NDArray[np.float64]
    score: NDArray[np.float32]
    ok: NDArray[np.bool_]
    reason: NDArray[np.int8] | None = None


@_nb.njit(cache=True, nogil=True, inline="always")
def _patch_inside(x, y, r, width, height):  # pragma: no cover - compiled
    # Bilinear taps of the patch centred on (x, y) stay within the image
    # (a sample exactly on the last column/row uses the tap pair before it).
    return x - r >= 0.0 and y - r >= 0.0 and x + r <= width - 1.0 and y + r <= height - 1.0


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
    x0 = int(math.floor(x))
    y0 = int(math.floor(y))
    # A sample exactly on the last column/row takes the tap pair before it.
    if x0 + r >= width - 1:
        x0 -= 1
    if y0 + r >= height - 1:
        y0 -= 1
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


_F4_2D_RO = _nt.Array(_nt.float32, 2, "C", readonly=True)
_F8_1D_RO = _nt.Array(_nt.float64, 1, "C", readonly=True)
_F8_2D_RO = _nt.Array(_nt.float64, 2, "C", readonly=True)
_F8_3D_RO = _nt.Array(_nt.float64, 3, "C", readonly=True)


@_nb.njit(
    _nt.void(_F4_2D_RO, _F4_2D_RO, _F8_2D_RO, _F8_3D_RO, _F8_2D_RO, _F8_1D_RO,
             _nt.float64[:, ::1], _nt.float32[::1], _nt.int8[::1]),
    cache=True, nogil=True,
)
def _match_kernel(src, dst, pts_uv, curves_uv, src_affine, prm, out_uvt, out_score, out_reason):  # pragma: no cover
    """ZNCC search along the curves for a chunk of points; see match_along_curves.

    ``src_affine`` (N, 4) maps a dst patch offset (dx, dy) to the src offset
    (a0 dx + a1 dy, a2 dx + a3 dy); all rows (1, 0, 0, 1) for a plain patch.
    ``prm`` = (radius_px, step_px, margin_px, min_zncc, uniqueness, refine_px);
    ``out_uvt`` (N, 3) gets (u, v, t), ``out_score`` (N,) and ``out_reason`` (N,) the rest.
    """
    r = int(prm[0])
    step = prm[1]
    margin = prm[2]
    min_zncc = prm[3]
    uniq = prm[4]
    fine = prm[5]
    size = 2 * r + 1
    n_pix = size * size
    s_height, s_width = src.shape
    d_height, d_width = dst.shape
    flat = dst.reshape(-1)
    offsets = np.empty(n_pix, dtype=np.int64)
    for dy in range(size):
        for dx in range(size):
            offsets[dy * size + dx] = dy * d_width + dx
    n_pts = pts_uv.shape[0]
    n_vert = curves_uv.shape[1]
    a_hat = np.empty(n_pix, dtype=np.float32)
    cum = np.empty(n_vert)
    prof = np.empty(64)
    valid = np.empty(64, dtype=np.bool_)
    for i in range(n_pts):
        out_uvt[i, 0] = np.nan
        out_uvt[i, 1] = np.nan
        out_uvt[i, 2] = np.nan
        out_score[i] = np.nan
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
        a0, a1, a2, a3 = src_affine[i, 0], src_affine[i, 1], src_affine[i, 2], src_affine[i, 3]
        plain = a0 == 1.0 and a1 == 0.0 and a2 == 0.0 and a3 == 1.0
        if plain:
            if not _patch_inside(pu, pv, r, s_width, s_height):
                out_reason[i] = 2  # MATCH_SRC_OUTSIDE
                continue
        else:
            # The warped patch is a parallelogram: its corners bound it.
            ext_u = r * (abs(a0) + abs(a1))
            ext_v = r * (abs(a2) + abs(a3))
            if not (pu - ext_u >= 0.0 and pv - ext_v >= 0.0 and pu + ext_u < s_width - 1.0
                    and pv + ext_v < s_height - 1.0):
                out_reason[i] = 2  # MATCH_SRC_OUTSIDE
                continue
        total_a = 0.0
        if plain:
            x0 = int(math.floor(pu))
            y0 = int(math.floor(pv))
            if x0 + r >= s_width - 1:
                x0 -= 1
            if y0 + r >= s_height - 1:
                y0 -= 1
            fx = pu - x0
            fy = pv - y0
            for dy in range(size):
                yy = y0 - r + dy
                for dx in range(size):
                    xx = x0 - r + dx
                    val = ((1.0 - fy) * ((1.0 - fx) * src[yy, xx] + fx * src[yy, xx + 1])
                           + fy * ((1.0 - fx) * src[yy + 1, xx] + fx * src[yy + 1, xx + 1]))
                    a_hat[dy * size + dx] = val
                    total_a += val
        else:
            # Sample src where the dst patch's pixels map back to: the two
            # halves see a surface with different scale and shear, and a
            # square patch in each would not show the same texture.
            for dy in range(size):
                oy = dy - r
                for dx in range(size):
                    ox = dx - r
                    su = pu + a0 * ox + a1 * oy
                    sv = pv + a2 * ox + a3 * oy
                    xx = int(math.floor(su))
                    yy = int(math.floor(sv))
                    fx = su - xx
                    fy = sv - yy
                    val = ((1.0 - fy) * ((1.0 - fx) * src[yy, xx] + fx * src[yy, xx + 1])
                           + fy * ((1.0 - fx) * src[yy + 1, xx] + fx * src[yy + 1, xx + 1]))
                    a_hat[dy * size + dx] = val
                    total_a += val
        mean_a = total_a / n_pix
        ssd_a = 0.0
        for q in range(n_pix):
            d = a_hat[q] - mean_a
            ssd_a += d * d
        thr = FLAT_REL_STD * abs(mean_a) + FLAT_ABS_STD
        if ssd_a <= thr * thr * n_pix:
            out_reason[i] = 3  # MATCH_FLAT
            continue
        inv_norm = 1.0 / math.sqrt(ssd_a)
        for q in range(n_pix):
            a_hat[q] = (a_hat[q] - mean_a) * inv_norm
        # --- the profile: candidates every `step` of arc length over [-margin, total + margin], centred
        n_cand = int(math.floor((total + 2.0 * margin) / step + 1e-9)) + 1
        if n_cand > prof.shape[0]:
            prof = np.empty(2 * n_cand)
            valid = np.empty(2 * n_cand, dtype=np.bool_)
        s_first = 0.5 * (total - (n_cand - 1) * step)
        best = -np.inf
        j_best = -1
        seg = 0
        for j in range(n_cand):
            cu, cv, _t, seg = _curve_at(curve, cum, first_seg, last_seg, s_first + j * step, seg)
            if _patch_inside(cu, cv, r, d_width, d_height):
                valid[j] = True
                z = _zncc_at(flat, d_width, cu, cv, r, a_hat, offsets)
                prof[j] = z
                if z > best:
                    best = z
                    j_best = j
            else:
                valid[j] = False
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
        if second > uniq * best:
            out_reason[i] = 7  # MATCH_AMBIGUOUS
            continue
        # --- sub-pixel: the parabola through the best sample and its neighbours ...
        f_m = prof[j_best - 1]
        f_p = prof[j_best + 1]
        curv = f_m - 2.0 * best + f_p
        delta = 0.5 * (f_m - f_p) / curv if curv < 0.0 else 0.0
        delta = min(max(delta, -0.5), 0.5)
        s_peak = s_first + (j_best + delta) * step
        # ... then a second one, `fine` px either side of the first vertex
        if fine > 0.0:
            cu, cv, _t, _k = _curve_at(curve, cum, first_seg, last_seg, s_peak - fine, 0)
            cu2, cv2, _t, _k = _curve_at(curve, cum, first_seg, last_seg, s_peak, 0)
            cu3, cv3, _t, _k = _curve_at(curve, cum, first_seg, last_seg, s_peak + fine, 0)
            if not (_patch_inside(cu, cv, r, d_width, d_height) and _patch_inside(cu2, cv2, r, d_width, d_height)
                    and _patch_inside(cu3, cv3, r, d_width, d_height)):
                out_reason[i] = 4  # MATCH_DST_OUTSIDE (only where the curve bends sharply at the edge)
                continue
            g_m = _zncc_at(flat, d_width, cu, cv, r, a_hat, offsets)
            g_0 = _zncc_at(flat, d_width, cu2, cv2, r, a_hat, offsets)
            g_p = _zncc_at(flat, d_width, cu3, cv3, r, a_hat, offsets)
            curv = g_m - 2.0 * g_0 + g_p
            delta = 0.5 * (g_m - g_p) / curv if curv < 0.0 else 0.0
            s_peak += min(max(delta, -1.0), 1.0) * fine
            out_score[i] = max(best, g_m, g_0, g_p)
        if s_peak < 0.0 or s_peak > total:
            out_reason[i] = 5  # MATCH_OUT_OF_RANGE: the peak is in the margin
            continue
        cu, cv, t, _k = _curve_at(curve, cum, first_seg, last_seg, s_peak, 0)
        out_uvt[i, 0] = cu
        out_uvt[i, 1] = cv
        out_uvt[i, 2] = min(max(t, 0.0), n_vert - 1.0)
        out_reason[i] = 0


def _n_workers() -> int:
    return min(4, os.cpu_count() or 1)


#: Fewer points than this per chunk are not worth a thread.
_MIN_CHUNK = 256
# One pool for the process, created on first use: starting threads costs about
# as much as matching a few hundred points, and this runs every frame. Calls
# from several daemon threads share it; each call only waits for its own chunks.
_POOL: ThreadPoolExecutor | None = None
_POOL_LOCK = threading.Lock()


def _pool() -> ThreadPoolExecutor:
    global _POOL
    with _POOL_LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(max_workers=_n_workers(), thread_name_prefix="prismdepth-match")
        return _POOL


def _as_c(a, dtype):
    """C-contiguous array of ``dtype``; read-only arrays are fine (the kernels take them as such)."""
    return np.ascontiguousarray(a, dtype=dtype)


def match_along_curves(src: NDArray[np.float32], dst: NDArray[np.float32], pts_uv: NDArray[np.float64],
                       curves_uv: NDArray[np.float64], params: MatchParams = MatchParams(),
                       src_affine: NDArray[np.float64] | None = None) -> Matches:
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

    Returns
    -------
    Matches

    Notes
    -----
    The search is one serial numba kernel per chunk of points, the chunks on
    a thread pool (the kernel releases the GIL). Not ``parallel=True``: the
    daemon calls this from its own worker threads and numba's default
    workqueue threading layer must not be entered concurrently.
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
    uvt = np.empty((n_pts, 3))
    score = np.empty(n_pts, dtype=np.float32)
    reason = np.empty(n_pts, dtype=np.int8)
    n_chunks = max(1, min(_n_workers(), n_pts // _MIN_CHUNK))
    bounds = np.linspace(0, n_pts, n_chunks + 1).astype(np.int64)

    def run(lo, hi):
        _match_kernel(src, dst, pts_uv[lo:hi], curves_uv[lo:hi], src_affine[lo:hi], prm, uvt[lo:hi], score[lo:hi],
                      reason[lo:hi])

    if n_chunks == 1:
        run(0, n_pts)
    else:
        futures = [_pool().submit(run, lo, hi) for lo, hi in zip(bounds[:-1], bounds[1:])]
        for fut in futures:
            fut.result()
    return Matches(u_px=uvt[:, 0].copy(), v_px=uvt[:, 1].copy(), t=uvt[:, 2].copy(), score=score,
                   ok=reason == MATCH_OK, reason=reason)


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
