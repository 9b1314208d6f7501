"""The matcher: each left point's match searched along one row of the rectified right half.

Paper section 3.5.1. For one band frame, after :mod:`~prismdepth.depth.rectify`
has resampled both halves so that every calibrated curve lies along a row,
and :mod:`~prismdepth.depth.candidates` has picked the recognisable points of
the left half:

1. :func:`row_spans` -- each point's calibrated span: the columns its match
   takes at the K calibrated distances;
2. :func:`row_search` -- ZNCC of the point's patch with every candidate of its
   row within the span plus a margin, the sharp and unique peak refined to
   sub-pixel precision (:mod:`~prismdepth.depth.corr` has the kernels);
3. the left-right check -- the reverse search from the match must land on
   the point (:func:`match_rows`);
4. :func:`frame_matches` -- back to the frame through the point's own
   calibrated curve, so the lookup stays model-free.

Pixels are ``(u, v)`` = (column, row) in the frame, pixel centres at integers;
``(x, y)`` in a rectified window. Images are indexed ``img[v, u]``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import numba as _nb
import numpy as np
from numba import types as _nt
from numpy.typing import NDArray

from ..formats.tables import BandTables
from ._arrays import readonly as _readonly
from ._threads import cached, scratch, share
from .corr import (
    _PLAIN_CORR,  # noqa: F401  (read by the kernel)
    _VW,
    MAX_CANDIDATES,
    _patch_norm,
    _refine_step,
    _row_corr,
    _row_corr_1_sets4,
    _second_peak,
    _vertex,
    integrals,
    inv_norms,
)
from .lookup import _NODE_GRID_T, NodeGrid, _bilinear_at
from .params import MAX_REFINE_RADIUS_PX, DepthParams
from .rectify import Rectification

__all__ = ["SearchParams", "search_params", "Matches", "row_search", "row_spans", "frame_matches", "match_rows",
           "MATCH_OK", "MATCH_NAN", "MATCH_SRC_OUTSIDE", "MATCH_FLAT", "MATCH_DST_OUTSIDE", "MATCH_OUT_OF_RANGE",
           "MATCH_LOW_SCORE", "MATCH_AMBIGUOUS"]

# Why a match was rejected (Matches.reason). The tests run in the order of row_search's docstring and the
# first that fails is reported.
MATCH_OK = 0  #: accepted
MATCH_NAN = 1  #: the point's calibrated span is NaN or empty, or longer than the search can take
MATCH_SRC_OUTSIDE = 2  #: the source patch leaves the source image
MATCH_FLAT = 3  #: the source patch is flat (no texture to correlate)
MATCH_DST_OUTSIDE = 4  #: the dst patch at the peak, or at a sample the refinement needs, leaves dst
MATCH_OUT_OF_RANGE = 5  #: the peak is outside the span (in the margin) or at the end of the search
MATCH_LOW_SCORE = 6  #: the peak's ZNCC is below ``min_zncc``
MATCH_AMBIGUOUS = 7  #: another peak of the profile scores above ``uniqueness`` times the best

#: The larger patch's parabola is re-centred on its vertex at most this many times, and stops
#: once it moves less than REFINE_TOLERANCE_PX. Before the halves were flattened, one parabola
#: left bench-b's planes' fused medians at 0.41-0.60 %, two at 0.39-0.50, four at 0.38-0.49 and
#: eight the same (13 px search patch, 25 px refinement patch; scripts/bench_accuracy.py); with
#: them flattened, two against four put the low-texture plane at 0.48 / 0.64 % against
#: 0.38 / 0.47 % (bench-a / bench-b) for ~0.45 ms less per band frame.
REFINE_ITERATIONS = 4
REFINE_TOLERANCE_PX = 0.01


#: The larger patch's estimate is kept only within this many px of the search's own: one that
#: settles further away sees something else (a feature at its rim). 0.5 px against 1 px (halves
#: flattened): the sphere scene's fused outliers 0.23 / 0.13 % against 0.03 / 0.13 % (bench-a /
#: bench-b), bench-b's low-texture plane 0.53 against 0.47 %.
REFINE_MAX_SHIFT_PX = 1.0

@dataclass(frozen=True)
class Matches:
    """The matches of N points (:func:`match_rows`): every array has N rows, one per point.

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


class SearchParams(NamedTuple):
    """What :func:`row_search`'s kernel reads, by name (numba takes a NamedTuple as one typed argument).

    Built from :class:`~prismdepth.depth.params.DepthParams` by :func:`search_params`, which is where the
    values come from; the fields mean what the DepthParams fields of the same names do.
    """

    radius_px: int
    margin_px: float
    min_zncc: float
    uniqueness: float
    refine_px: float
    refine_radius_px: int
    refine_iterations: int
    refine_max_shift_px: float


def search_params(params: DepthParams, *, margin_px: float | None = None,
                  refine_px: float | None = None) -> SearchParams:
    """The forward search's :class:`SearchParams` of ``params``; ``margin_px`` and ``refine_px`` override its
    own (the reverse search of the left-right check runs ``lr_margin_px`` past its span, first parabola only)."""
    return SearchParams(
        radius_px=int(params.patch_radius_px),
        margin_px=float(params.margin_px if margin_px is None else margin_px),
        min_zncc=float(params.min_zncc),
        uniqueness=float(params.uniqueness),
        refine_px=float(params.refine_px if refine_px is None else refine_px),
        refine_radius_px=int(params.refine_radius_px),
        refine_iterations=int(REFINE_ITERATIONS),
        refine_max_shift_px=float(REFINE_MAX_SHIFT_PX),
    )


_SEARCH_T = _nb.typeof(SearchParams(1, 1.0, 1.0, 1.0, 1.0, 1, 1, 1.0))


_F4_2D_RO = _nt.Array(_nt.float32, 2, "C", readonly=True)
_F8_3D_RO = _nt.Array(_nt.float64, 3, "C", readonly=True)
_F8_2D_RO = _nt.Array(_nt.float64, 2, "C", readonly=True)
_I8_2D_RO = _nt.Array(_nt.int64, 2, "C", readonly=True)
_F8_1D_RO = _nt.Array(_nt.float64, 1, "C", readonly=True)
@_nb.njit(
    _nt.void(_F4_2D_RO, _F8_3D_RO, _nt.float32[:, ::1], _F8_3D_RO, _F4_2D_RO, _I8_2D_RO, _F8_2D_RO, _SEARCH_T,
             _nt.float64[::1], _nt.float32[::1], _nt.int8[::1], _nt.float64[::1]),
    cache=True, nogil=True,
)
def _row_search_kernel(src, src_integ, dst, integ, inv, pts, ranges, search, out_x, out_score, out_reason,
                       out_curv):  # pragma: no cover - compiled
    """ZNCC search along one row per point; see row_search (its numpy twin is tests/reference.py's row_search).

    ``search`` a :class:`SearchParams`;
    ``src_integ`` = integrals(src), ``integ`` = integrals(dst), ``inv`` = inv_norms(integ, r);
    ``pts`` (N, 2) integer (x, y) in src;
    ``ranges`` (N, 2) the curve's ends (x_lo, x_hi) in dst columns.
    """
    r = search.radius_px
    margin = search.margin_px
    min_zncc = search.min_zncc
    uniq = search.uniqueness
    fine = search.refine_px
    rb = search.refine_radius_px
    n_iter = search.refine_iterations
    max_shift = search.refine_max_shift_px
    size = 2 * r + 1
    n_pix = size * size
    size_b = 2 * rb + 1
    n_big = size_b * size_b
    cw_big = np.empty(_VW, dtype=np.float32)
    height, width = src.shape
    d_width = dst.shape[1]
    flat = dst.reshape(-1)
    src_flat = src.reshape(-1)  # the source patches are read in place (_row_corr)
    cw = np.empty(MAX_CANDIDATES, dtype=np.float32)
    prof = np.empty(MAX_CANDIDATES)
    all_valid = np.ones(MAX_CANDIDATES, dtype=np.bool_)  # every candidate of a row search is inside dst
    for i in range(pts.shape[0]):
        out_x[i] = np.nan
        out_score[i] = np.nan
        out_curv[i] = np.nan
        x = pts[i, 0]
        y = pts[i, 1]
        c_lo = ranges[i, 0]
        c_hi = ranges[i, 1]
        if math.isnan(c_lo) or math.isnan(c_hi) or not c_hi > c_lo:
            out_reason[i] = MATCH_NAN
            continue
        if x < r or y < r or x + r >= width or y + r >= height:
            out_reason[i] = MATCH_SRC_OUTSIDE
            continue
        # --- the source patch's mean and norm: _row_corr correlates (a - mean) / ||a - mean||
        a_mean, a_scale = _patch_norm(src_integ, x, y, r)
        if a_scale == 0.0:
            out_reason[i] = MATCH_FLAT
            continue
        # --- the candidates: every integer column within margin of the curve
        j0 = int(math.ceil(c_lo - margin))
        j1 = int(math.floor(c_hi + margin))
        n_cand = j1 - j0 + 1
        if n_cand < 3:
            out_reason[i] = MATCH_OUT_OF_RANGE  # any best of < 3 samples is at an end of the search
            continue
        if n_cand > MAX_CANDIDATES:
            out_reason[i] = MATCH_NAN  # no usable span (build_rectification refuses longer ones)
            continue
        n_vec = (n_cand + _VW - 1) // _VW
        if j0 - r < 0 or j0 - r + _VW * n_vec + size - 1 > d_width or y - r < 0 or y + r >= dst.shape[0]:
            out_reason[i] = MATCH_DST_OUTSIDE
            continue
        for c0 in range(0, n_vec * _VW, 4 * _VW):
            _row_corr(flat, (y - r) * d_width + (j0 - r) + c0, d_width, src_flat, (y - r) * width + (x - r), width,
                      a_mean, a_scale, size, cw[c0:],
                      min(4, n_vec - c0 // _VW))
        best = -np.inf
        j_best = -1
        for j in range(n_cand):
            z = cw[j] * inv[y, j0 + j]
            prof[j] = z
            if z > best:
                best = z
                j_best = j
        out_score[i] = best
        if j_best == 0 or j_best == n_cand - 1:
            out_reason[i] = MATCH_OUT_OF_RANGE  # still rising at the end of the search
            continue
        if best < min_zncc:
            out_reason[i] = MATCH_LOW_SCORE
            continue
        if _second_peak(prof, all_valid, n_cand, j_best) > uniq * best:
            out_reason[i] = MATCH_AMBIGUOUS
            continue
        f_m = prof[j_best - 1]
        f_p = prof[j_best + 1]
        out_curv[i] = f_m - 2.0 * best + f_p
        x_peak = j0 + j_best + _vertex(f_m, best, f_p, 0.5)
        if fine > 0.0:
            step, g_best = _refine_step(cw, j0, integ, x_peak, y, r, n_pix, fine)
            x_peak += step
            out_score[i] = max(best, g_best)
        k0 = int(math.floor(x_peak)) - 3  # the refinement patch's 8 columns: k0 .. k0 + 7
        b_mean = b_scale = np.float32(0.0)
        if (fine > 0.0 and rb > r and x - rb >= 0 and y - rb >= 0 and x + rb < width and y + rb < height
                and k0 - rb >= 0 and k0 + _VW + rb < d_width and y + rb < dst.shape[0]):
            b_mean, b_scale = _patch_norm(src_integ, x, y, rb)  # b_scale 0: the larger patch is flat
        if b_scale != 0.0:
            # The search found the peak; the larger patch places it: its correlations at the eight
            # columns around it, once, then parabolas through samples refine_px either side of the
            # estimate, re-centred until they settle (the samples blend those columns).
            b_off = (y - rb) * width + (x - rb)
            if _PLAIN_CORR:
                _row_corr(flat, (y - rb) * d_width + (k0 - rb), d_width, src_flat, b_off, width, b_mean, b_scale,
                          size_b, cw_big, 1)
            else:
                _row_corr_1_sets4(flat, (y - rb) * d_width + (k0 - rb), d_width, src_flat, b_off, width, b_mean,
                                  b_scale, size_b, cw_big, 0, 0)
            x_big = x_peak
            for _ in range(n_iter):
                if x_big - fine < k0 or x_big + fine >= k0 + _VW - 1:
                    break  # walked off the eight columns: keep the estimate so far
                step, _g_best = _refine_step(cw_big, k0, integ, x_big, y, rb, n_big, fine)
                x_big += step
                if abs(step) < REFINE_TOLERANCE_PX:
                    break
            # A larger patch that settles far from the search's peak is seeing something else (weak
            # texture: a feature at its rim); the search's own estimate stands.
            if abs(x_big - x_peak) <= max_shift:
                x_peak = x_big
        if x_peak < c_lo or x_peak > c_hi:
            out_reason[i] = MATCH_OUT_OF_RANGE  # the peak is in the margin
            continue
        out_x[i] = x_peak
        out_reason[i] = MATCH_OK


#: Points per chunk of row_search (a chunk is one kernel call; threads share the chunks).
_CHUNK_PTS = 2048


def row_search(src: NDArray[np.float32], src_integ: NDArray[np.float64], dst: NDArray[np.float32],
               integ: NDArray[np.float64], pts_xy: NDArray[np.int64], ranges: NDArray[np.float64],
               search: SearchParams, threads: int = 1, dst_inv: NDArray[np.float32] | None = None):
    """Match integer points of ``src`` along their row of ``dst`` by ZNCC, to sub-pixel precision.

    For point ``(x, y)`` the ``(2r+1)^2`` patch of ``src`` around it
    (``r = search.radius_px``) is compared with the patches of ``dst`` row
    ``y`` at every integer column within ``search.margin_px`` of
    ``ranges[i]`` = (x_lo, x_hi), the ends of the point's calibrated span. The
    best must not be at an end of the search, must reach ``min_zncc``, must
    beat every other local maximum of the profile by ``uniqueness``; then a
    parabola through it and its neighbours, a second one through samples
    ``refine_px`` either side of the first vertex (columns blended
    linearly), and the peak must lie within [x_lo, x_hi]. The tests run in
    that order, and the first that fails is the point's ``MATCH_*`` reason.

    With ``search.refine_radius_px`` larger than ``radius_px`` a third stage
    places the match with the larger patch: its correlations at the eight
    columns around the second vertex, then parabolas through samples
    ``refine_px`` either side of the estimate, re-centred until a step is
    under :data:`REFINE_TOLERANCE_PX` (at most ``refine_iterations``
    times); kept if it settles within ``refine_max_shift_px`` of the
    second vertex. Why: the search needs a patch small enough to be cheap at
    ~20 candidates and distinct on a curved surface, but a sub-pixel position
    from 13 x 13 pixels carries their noise and texture
    (scripts/bench_accuracy.py, halves flattened: 25 x 25 took the benchmark
    planes' fused medians from 0.28-0.53 % to 0.18-0.33 %). Where the larger
    patch does not fit (the window's edge) or is flat, the second vertex
    stands. Scores and curvatures are the search patch's either way.

    ``src_integ`` and ``integ`` are :func:`~prismdepth.depth.corr.integrals`
    of ``src`` and ``dst``; ``dst_inv``, if given, is ``inv_norms(integ,
    radius_px)``, computed by the caller (e.g. beside the integrals, on
    another thread, into its scratch buffer); else it is computed here.
    Returns ``(x, score, reason, curvature)``: the sub-pixel dst column (NaN
    where rejected), the best ZNCC sampled, the ``MATCH_*`` code and the
    integer profile's second difference at its best sample (per px^2).
    """
    if not isinstance(search, SearchParams):
        raise TypeError(f"row_search needs a SearchParams (search_params(DepthParams(...))), got "
                        f"{type(search).__name__}")
    r = search.radius_px
    # The kernel's refinement reads the correlations of the columns either side of its samples, unchecked:
    # they exist only while the samples stay within half a candidate (1 px).
    if not 0 <= search.refine_px <= 0.5:
        raise ValueError(f"row_search needs refine_px in [0, 0.5] px (its candidates are 1 px apart), got "
                         f"{search.refine_px}")
    if not 1 <= search.refine_radius_px <= MAX_REFINE_RADIUS_PX:
        raise ValueError(f"row_search needs refine_radius_px in [1, {MAX_REFINE_RADIUS_PX}], got "
                         f"{search.refine_radius_px}")
    src = np.ascontiguousarray(src, dtype=np.float32)
    dst = np.ascontiguousarray(dst, dtype=np.float32)
    if src.flags.writeable:
        src = src.view()
        src.flags.writeable = False
    # dst stays writable-typed: the SIMD block's signature takes mutable arrays; nothing writes to it.
    if not dst.flags.writeable:
        dst = dst.copy()
    n = np.shape(pts_xy)[0]
    if np.shape(pts_xy) != (n, 2) or np.shape(ranges) != (n, 2):
        raise ValueError(f"row_search needs pts_xy and ranges of shape (N, 2), got {np.shape(pts_xy)} and "
                         f"{np.shape(ranges)}")
    for name, img, ii in (("src_integ", src, src_integ), ("integ", dst, integ)):
        if np.shape(ii) != (3, img.shape[0] + 1, img.shape[1] + 1):
            want = (3, img.shape[0] + 1, img.shape[1] + 1)
            raise ValueError(f"{name} must be integrals() of its image, shape {want}, got {np.shape(ii)}")
    if dst_inv is None:
        inv = inv_norms(integ, r)
    elif dst_inv.shape != dst.shape or dst_inv.dtype != np.float32 or not dst_inv.flags.c_contiguous:
        raise ValueError(f"dst_inv must be inv_norms() of dst's integrals: C-contiguous float32 of shape {dst.shape}, "
                         f"got {dst_inv.dtype} of shape {dst_inv.shape}"
                         f"{'' if dst_inv.flags.c_contiguous else ', not C-contiguous'}")
    else:
        inv = dst_inv
    # Read-only views (the kernel's signature): never the caller's arrays themselves, which may be
    # buffers it fills again next frame.
    inv = _readonly(inv, np.float32)
    pts_xy = _readonly(pts_xy, np.int64).view()
    ranges = _readonly(ranges, np.float64).view()
    integ = _readonly(integ, np.float64).view()
    src_integ = _readonly(src_integ, np.float64).view()
    for a in (pts_xy, ranges, integ, src_integ, inv):
        a.flags.writeable = False
    out_x = np.empty(n)
    score = np.empty(n, dtype=np.float32)
    reason = np.empty(n, dtype=np.int8)
    curv = np.empty(n)
    # One kernel call per thread's share; with one thread one call (each call holds the GIL while
    # numba checks its twelve arguments).
    n_chunks = max(1, -(-n // _CHUNK_PTS)) if threads > 1 else 1
    n_chunks += n_chunks % 2 if n_chunks > 1 else 0
    bounds = [n * k // n_chunks for k in range(n_chunks + 1)]

    def run(k):
        lo, hi = bounds[k], bounds[k + 1]
        _row_search_kernel(src, src_integ, dst, integ, inv, pts_xy[lo:hi], ranges[lo:hi], search, out_x[lo:hi],
                           score[lo:hi], reason[lo:hi], curv[lo:hi])

    share(run, n_chunks, threads)
    return out_x, score, reason, curv


_F4_3D_RO = _nt.Array(_nt.float32, 3, "C", readonly=True)
_F8_4D_RO = _nt.Array(_nt.float64, 4, "C", readonly=True)
@_nb.njit(_nt.void(_F4_3D_RO, _I8_2D_RO, _nt.float64[:, ::1], _nt.float64[:, ::1]), cache=True, nogil=True)
def _row_spans_kernel(s_px, pts, s_k, ranges):  # pragma: no cover - compiled
    """``s_k[i] = s_px[:, y, x]`` of point i = (x, y); ``ranges[i]`` = x + (min, max) of it (NaN if any is)."""
    n_k = s_px.shape[0]
    for i in range(pts.shape[0]):
        x = pts[i, 0]
        y = pts[i, 1]
        lo = math.inf
        hi = -math.inf
        for k in range(n_k):
            v = np.float64(s_px[k, y, x])
            s_k[i, k] = v
            if math.isnan(v):
                lo = hi = math.nan
            elif not math.isnan(lo):
                lo = min(lo, v)
                hi = max(hi, v)
        ranges[i, 0] = x + lo
        ranges[i, 1] = x + hi


def row_spans(rect: Rectification, pts_xy: NDArray[np.int64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Each window point's calibrated offsets ``s_k`` (N, K) and its search span ``ranges`` (N, 2), dst columns.

    ``pts_xy`` (N, 2) integer window (x, y), inside the window (unchecked
    beyond numba's own: the caller's points come from ``rect.mask``).
    """
    pts_xy = np.ascontiguousarray(pts_xy, dtype=np.int64)
    if pts_xy.ndim != 2 or pts_xy.shape[1] != 2:
        raise ValueError(f"row_spans needs points of shape (N, 2), got {pts_xy.shape}")
    h, w = rect.shape
    if pts_xy.size and not (0 <= pts_xy[:, 0].min() and pts_xy[:, 0].max() < w
                            and 0 <= pts_xy[:, 1].min() and pts_xy[:, 1].max() < h):
        raise ValueError(f"row_spans: points outside the {w} x {h} rectified window; pass window (x, y) of "
                         f"pixels in rect.mask, as select_row_candidates gives them")
    n = pts_xy.shape[0]
    s_k = np.empty((n, rect.s_px.shape[0]))
    ranges = np.empty((n, 2))
    _row_spans_kernel(_readonly(rect.s_px, np.float32), _readonly(pts_xy, np.int64), s_k, ranges)
    return s_k, ranges


@_nb.njit(cache=True, nogil=True, inline="always")
def _curve_param(s_k, i, s):  # pragma: no cover - compiled
    """Fractional index along point i's monotonic offsets ``s_k[i]`` where they reach ``s``; NaN outside."""
    n_k = s_k.shape[1]
    sign = 1.0 if s_k[i, n_k - 1] >= s_k[i, 0] else -1.0
    v = s * sign
    for k in range(n_k - 1):
        lo = s_k[i, k] * sign
        hi = s_k[i, k + 1] * sign
        if v >= lo and v <= hi and hi > lo:
            return k + (v - lo) / (hi - lo)
    return math.nan


@_nb.njit(_nt.void(_I8_2D_RO, _F8_1D_RO, _F8_2D_RO, _F8_2D_RO, _F8_1D_RO, _F8_4D_RO, _NODE_GRID_T,
                   _nt.float64[:, ::1], _nt.float64[::1], _nt.float64[:, ::1]), cache=True, nogil=True)
def _frame_matches_kernel(pts, x_match, s_k, h_inv, origin, epi, grid, out_uv, out_t,
                          out_match_uv):  # pragma: no cover - compiled
    """Per point: its frame position, the match's parameter on its curve and the match's frame position."""
    n_k, nv, nu, _ = epi.shape
    for i in range(pts.shape[0]):
        xw = pts[i, 0] + origin[0]
        yw = pts[i, 1] + origin[1]
        wh = h_inv[2, 0] * xw + h_inv[2, 1] * yw + h_inv[2, 2]
        u = (h_inv[0, 0] * xw + h_inv[0, 1] * yw + h_inv[0, 2]) / wh
        v = (h_inv[1, 0] * xw + h_inv[1, 1] * yw + h_inv[1, 2]) / wh
        out_uv[i, 0] = u
        out_uv[i, 1] = v
        t = _curve_param(s_k, i, x_match[i] - pts[i, 0])
        out_t[i] = t
        out_match_uv[i, 0] = math.nan
        out_match_uv[i, 1] = math.nan
        fu = (u - grid.u0) / grid.step
        fv = (v - grid.v0) / grid.step
        if math.isnan(t) or not (fu >= 0.0 and fv >= 0.0 and fu <= nu - 1 and fv <= nv - 1):
            continue
        # The point's own curve (the node table read bilinearly at the point, as lookup._sample) at its
        # two calibrated distances either side of t, blended linearly.
        k0 = min(max(int(math.floor(t)), 0), n_k - 2)
        wt = t - k0
        r = min(int(math.floor(fv)), nv - 2)
        c = min(int(math.floor(fu)), nu - 2)
        wv = fv - r
        wu = fu - c
        for d in range(2):
            out_match_uv[i, d] = (_bilinear_at(epi, k0, r, c, wu, wv, d) * (1 - wt)
                                  + _bilinear_at(epi, k0 + 1, r, c, wu, wv, d) * wt)


def frame_matches(rect: Rectification, pts_xy: NDArray[np.int64], x_match: NDArray[np.float64],
                  s_k: NDArray[np.float64], epi: NDArray[np.float64], grid
                  ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """The window points and their row matches in the frame: ``(pts_uv, t, match_uv)``.

    ``pts_uv`` (N, 2): each point's frame (u, v) (``rect.to_frame``);
    ``t`` (N,): the fractional index of its match ``x_match`` (dst column,
    NaN for none) along its offsets ``s_k`` (:func:`row_spans`), NaN outside
    them; ``match_uv`` (N, 2): the point's calibrated curve, the tables'
    ``epi`` (K, nv, nu, 2) read bilinearly at ``pts_uv`` on ``grid``, at
    ``t``: the match in frame coordinates (NaN where ``t`` is, off the grid,
    or beside a NaN node).
    """
    pts_xy = np.ascontiguousarray(pts_xy, dtype=np.int64)
    n = pts_xy.shape[0]
    x_match = np.ascontiguousarray(x_match, dtype=np.float64)
    s_k = np.ascontiguousarray(s_k, dtype=np.float64)
    if pts_xy.shape != (n, 2) or x_match.shape != (n,) or s_k.ndim != 2 or s_k.shape[0] != n:
        raise ValueError(f"frame_matches needs pts_xy (N, 2), x_match (N,) and s_k (N, K), got {pts_xy.shape}, "
                         f"{x_match.shape} and {s_k.shape}")
    if epi.ndim != 4 or epi.shape[0] != s_k.shape[1] or epi.shape[3] != 2:
        raise ValueError(f"frame_matches needs epi of shape (K={s_k.shape[1]}, nv, nu, 2), got {epi.shape}")
    out_uv, out_t, out_match = np.empty((n, 2)), np.empty(n), np.empty((n, 2))
    h_inv = rect.h_left_inv
    origin = _readonly(rect.origin, np.float64)
    _frame_matches_kernel(_readonly(pts_xy, np.int64), _readonly(x_match, np.float64), _readonly(s_k, np.float64),
                          h_inv, origin, _readonly(epi, np.float64), NodeGrid.of(grid), out_uv, out_t, out_match)
    return out_uv, out_t, out_match


def match_rows(t: BandTables, rect: Rectification, left: NDArray[np.float32], right: NDArray[np.float32],
               xy: NDArray[np.int64], params: DepthParams, cache: dict,
               threads: int | None = None) -> tuple[NDArray[np.float64], Matches, NDArray[np.bool_]]:
    """Match rectified left points ``xy`` along their rows, confirm them by the reverse search, back to the frame.

    ``t`` is the band's tables, ``rect`` its rectification, ``left`` and
    ``right`` this frame's rectified halves, ``xy`` (N, 2) integer window
    points (:func:`~prismdepth.depth.candidates.select_row_candidates`).
    Returns ``(pts_uv, matches, ok)``: the points in frame coordinates, their
    :class:`Matches` (the match on the point's own calibrated curve, ``t`` on
    it) and which passed every test, the left-right check included unless
    ``params.lr_check`` is off. ``cache`` keeps what depends on the tables
    only (see :func:`~prismdepth.depth._threads.cached`); ``threads`` share
    the integral images and the searches.
    """
    epi = cached(cache, ("epi", t.band), lambda: _readonly(t.epi, np.float64))
    threads = 1 if threads is None else int(threads)
    x, y = xy[:, 0], xy[:, 1]
    s_k, fwd = row_spans(rect, xy)  # (N, K) offsets at the calibrated distances, (N, 2) the search spans
    forward = search_params(params)
    ii_shape = (3, left.shape[0] + 1, left.shape[1] + 1)
    halves = (left, right)
    # This thread's buffers, also when a pool thread fills them (see band.rectified_halves)
    ii = (scratch("integ_left", ii_shape, np.float64), scratch("integ_right", ii_shape, np.float64))
    inv = (scratch("inv_norms_left", left.shape, np.float32), scratch("inv_norms_right", left.shape, np.float32))

    def integrate(k):  # a half's integral images, and its window norms where it is searched
        integrals(halves[k], out=ii[k])
        if k == 1 or params.lr_check:  # the left half is searched by the reverse search only
            inv_norms(ii[k], forward.radius_px, out=inv[k])

    share(integrate, 2, threads)
    left_ii, right_ii = ii
    xm, zncc, reason, curv = row_search(left, left_ii, right, right_ii, xy, fwd, forward, threads=threads,
                                        dst_inv=inv[1])
    ok = reason == MATCH_OK
    if params.lr_check and ok.any():
        idx = np.flatnonzero(ok)
        xr = np.rint(xm[idx]).astype(np.int64)
        back_xy = np.column_stack([xr, y[idx]])
        back_rng = xr[:, None] - (fwd[idx, ::-1] - x[idx, None])  # the same span, seen from the match
        # The first parabola only: the check's 1 px tolerance does not need the second's tenths of a
        # pixel (without it: the same fused medians on every bench_accuracy scene, <= 1 % fewer points).
        backward = search_params(params, margin_px=params.lr_margin_px, refine_px=0.0)
        xb, _zb, reason_b, _cb = row_search(right, right_ii, left, left_ii, back_xy, back_rng, backward,
                                            threads=threads, dst_inv=inv[0])
        # Mutual: the reverse search from the match's pixel lands on the point, within the tolerance
        with np.errstate(invalid="ignore"):
            ok[idx] = ((reason_b == MATCH_OK)
                       & (np.abs((xr - xb) - (xm[idx] - x[idx])) <= params.lr_tolerance_px))
    # The point and, on its own calibrated curve in the frame, its match.
    pts, t_par, right_uv = frame_matches(rect, xy, xm, s_k, epi, t.grid)
    good = reason == MATCH_OK
    ok &= good & np.all(np.isfinite(right_uv), axis=1)
    m = Matches(u_px=right_uv[:, 0], v_px=right_uv[:, 1], t=t_par, score=zncc, ok=good, reason=reason,
                curvature=curv)
    return pts, m, ok
