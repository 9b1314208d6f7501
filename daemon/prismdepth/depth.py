"""Depth from band frames: select points, match them on their calibrated curves, look up, fuse.

Paper section 3.5.1. For one band frame: recognisable points (Shi-Tomasi
texture score, one per cell) are picked in the left half's calibrated
region, each is matched to a point of its calibrated epipolar curve in the
right half -- by default on both halves rectified from the tables, along one
image row (``matcher="rows"``, :mod:`prismdepth.rowmatch`), or along the curve
itself with a warped patch (``matcher="curves"``,
:func:`prismdepth.match.match_along_curves`) --, confirmed by matching
back, and its (u, v, disparity) converted to
(X, Y, Z) by the dense table (``lookup="dense"``) or by the paper's 8-sample
lookup in C_P (``lookup="paper"``). The bands of one R/G/B cycle are then
fused (:func:`prismdepth.fuse.fuse_bands`).
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass, field, replace

import numba as _nb
import numpy as np
from numba import types as _nt
from numpy.typing import NDArray

from .calib import CHANNEL, BandTables, band_channel, paper_lookup
from .fuse import BandPoints, FusedPoints, fuse_bands
from .lookup import _sample, lookup_dense_slope
from .match import (MATCH_OK, Matches, MatchParams, _share, finite_bbox, left_right_check, match_along_curves,
                    select_points, texture_score)
from .rowmatch import (MAX_REFINE_RADIUS_PX, build_rectification, flatten_illumination, frame_matches, integrals,
                       inv_norms, remap, row_search, row_spans, scratch)
from .tables import Tables

__all__ = ["DepthParams", "BandResult", "depth_band", "depth_cycle", "fuse_results", "match_points",
           "rectified_halves", "select_row_candidates", "match_rows",
           "disparity_sigma_px", "MATCH_SIGMA_K", "REFINED_SIGMA_K"]

#: How a match's correlation peak predicts its disparity error (see disparity_sigma_px). Measured on
#: both bench rigs (scripts/bench_accuracy.py's renders, every band, true disparity from the renderer):
#: 1.4826 x the median |disparity error| over the median predictor was 0.29-0.37 on the planes at 650
#: and 1130 mm and on the low-texture plane, whose predictor and error are both 2-3x the textured planes'.
MATCH_SIGMA_K = 0.33
#: The same scale for the rows matcher with its larger refinement patch and the flattened halves
#: (DepthParams' defaults): its matches are placed better than the search's peak shape says. Measured
#: as above (bench-a and bench-b, planes at 650 and 1130 mm and the low-texture plane, every band):
#: 1.4826 x the median |dZ| over the median predicted sigma was 0.27-0.52 (median 0.33) with
#: MATCH_SIGMA_K, so 0.33 x 0.33. Green's matches are the worst placed (0.42-0.52), red's the best.
REFINED_SIGMA_K = 0.11
#: ... and no match is trusted to better than this, px (the predictor's 1 - rho -> 0 without noise).
MATCH_SIGMA_MIN_PX = 0.01


def disparity_sigma_px(score: NDArray, curvature: NDArray, k: float = MATCH_SIGMA_K) -> NDArray[np.float64]:
    """Expected 1-sigma disparity error of matches, px, from the shape of their correlation peak.

    ``k * sqrt((1 - rho) / -c)``, with ``rho`` the peak's ZNCC
    (``Matches.score``) and ``c`` the profile's curvature there
    (``Matches.curvature``, per px^2): a low peak on a flat profile is
    located poorly, a high and sharp one well. The square root is the
    Cramer-Rao form of a correlation peak's location error (noise variance
    over curvature); the scale ``k`` is measured (:data:`MATCH_SIGMA_K`, or
    :data:`REFINED_SIGMA_K` for the rows matcher with its larger refinement patch). At least
    MATCH_SIGMA_MIN_PX; inf where the profile does not curve down.
    """
    rho = np.asarray(score, dtype=np.float64)
    c = np.asarray(curvature, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        sigma = k * np.sqrt(np.maximum(1.0 - rho, 0.0) / -c)
    return np.where(c < 0, np.maximum(sigma, MATCH_SIGMA_MIN_PX), np.inf)


@dataclass(frozen=True)
class DepthParams:
    """Parameters of point selection, matching and fusion."""

    cell_px: int = 5  #: one candidate point per cell_px x cell_px block
    min_score: float = 0.02  #: texture threshold (px^-2 of relative gradient, see texture_score)
    #: Radius 6, 13 x 13 patches (on the sim rig, 9 x 9 left 0.26 px of disparity spread (IQR), 15 x 15 0.20).
    #: The search runs 4 px past both ends of the curve: with 2 px, the flank of a
    #: true peak just beyond z_min let 5 false points through on a plane at 480 mm.
    match: MatchParams = field(default_factory=lambda: MatchParams(radius_px=6, margin_px=4.0))
    lr_check: bool = True
    #: The reverse search of the left-right check runs this far past the ends of its curve (px of
    #: arc length) instead of ``match.margin_px``: the forward search has already put the peak inside
    #: the calibrated range, the reverse one only confirms that the match is mutual, and one step each
    #: side lets its parabola fit at an end. 1 px against 4: a third fewer candidates in the reverse
    #: search and the same accuracy, outliers and zero points outside the range on both benchmark rigs
    #: (scripts/bench_accuracy.py, every scene).
    lr_margin_px: float = 1.0
    #: Band points whose expected disparity error (disparity_sigma_px: from the correlation peak's
    #: height and sharpness) is larger than this, px, are left out of fusion; they stay evidence for
    #: the depth-edge guard, which needs the far surface's points near an edge however poorly they
    #: match. None: every point is fused (the uncertain ones weigh little). 0.2 with the rows
    #: matcher's defaults (REFINED_SIGMA_K): against 0.13, which fuses the points that 0.4 px of the
    #: search's own scale did, 3-19 % more points on the textured planes and twice as many on the
    #: low-texture one, medians +0.00-0.07 points, outliers <= 0.46 % (scripts/bench_accuracy.py).
    max_sigma_px: float | None = 0.2
    lookup: str = "dense"  #: "dense" or "paper"
    #: "rows": both halves rectified once per frame, one row per search (prismdepth.rowmatch);
    #: "curves": the search along each point's calibrated curve with a warped source patch
    #: (prismdepth.match). On the benchmark rigs "rows" took a band frame from 36.3 to 19.1 ms of CPU
    #: (bench-a; bench-b 23.1 to 13.8) and gave lower fused medians on every scene of both (README,
    #: "Accuracy and performance").
    matcher: str = "rows"
    #: The rows matcher's second parabola: samples this far either side of the first vertex, px.
    #: Its fractional samples blend two columns of an already resampled half, whose smoothing
    #: depends on the blend; 0.5 px located matches best (bench-a / bench-b, green, 980 mm, with a
    #: 4 px margin: median |disparity error| 0.078 / 0.097 px against 0.093 / 0.133 at 0.25 px and
    #: 0.084 / 0.109 without the second parabola; scripts/bench_budget.py).
    rows_refine_px: float = 0.5
    #: The rows matcher's search runs this far past both ends of the curve, px (``match.margin_px``
    #: for the curves matcher). With 4 px, as the curves matcher, 19 band points and 2 fused ones
    #: got through on bench-a's plane at 480 mm: a texture's secondary peak inside the range with
    #: the true one beyond the search. With 6 px no fused point on either rig's planes outside the
    #: range (single bands: at most 5 of ~4,500 candidates), at the same cost (three AVX2 vectors
    #: of candidates either way).
    rows_margin_px: float = 6.0
    #: The rows matcher's second parabola uses a (2 r + 1)^2 patch of this radius, re-centred until
    #: it settles (prismdepth.rowmatch.row_search); the search keeps match.radius_px. At or below
    #: match.radius_px the search's patch refines. Fused medians of the benchmark planes (both rigs,
    #: halves flattened, scripts/bench_accuracy.py): 0.28-0.53 % with the search's 13 x 13 patch,
    #: 0.20-0.40 % with radius 9, 0.18-0.33 % with 12, 0.17-0.29 % with 15. Radius 12 and the
    #: flattening together: +45 % CPU for match + lookup on bench-a, +70 % on bench-b
    #: (scripts/bench_speed.py; the forward search alone 3.4 -> 7.4 ms, radius 9 6.2 ms).
    rows_refine_radius_px: int = 12
    #: The rows matcher divides both rectified halves by their local mean, the image reduced to one
    #: pixel per this many px (a power of two) and blurred (prismdepth.rowmatch.flatten_illumination);
    #: 0: not. Each half's vignetting and the prism's transmission differ, so the ratio of the
    #: halves' brightness changes across a patch, which ZNCC (a gain and an offset per patch) does
    #: not remove. With the radius-12 refinement it took the planes' fused medians from 0.34-0.49 %
    #: to 0.18-0.33 % and the low-texture plane's from 2.1 to 0.31 % (both rigs); blocks of 8 and
    #: 32 px did about as well on the planes, 32 worse on bench-b's low-texture plane (0.83 %).
    rows_illumination_block_px: int = 16
    fuse_radius_mm: float | None = None  #: None: 1.5 x the anchor band's median point spacing
    #: points must be confirmed by this many bands: a false match in one band
    #: (0.1 % of candidates on a plane beyond z_max) is almost never repeated in another
    min_bands: int = 2
    #: depth-edge guard (prismdepth.edges): drop a fused point when at least edge_min_points band
    #: points within edge_radius_px of it in the image are more than edge_tol_rel from its depth.
    #: On sphere-box-wall it took the fused RMS from 6.1 to 1.4 % (bench-a) and 8.5 to 1.5 % (bench-b),
    #: keeping 79 and 74 % of the points; the planes keep >= 99 % (README, conventional-stereo baselines).
    edge_guard: bool = True
    edge_radius_px: float | None = None  #: None: 2 (match.radius_px + 1) + cell_px (19 px)
    edge_tol_rel: float = 0.10
    edge_min_points: int | None = None  #: None: the number of bands + 1

    def __post_init__(self):
        if self.matcher not in ("curves", "rows"):
            raise ValueError(f"DepthParams.matcher must be 'curves' or 'rows', got {self.matcher!r}")
        if not self.rows_margin_px >= 1:
            raise ValueError(f"DepthParams.rows_margin_px must be >= 1 px, got {self.rows_margin_px}")
        if not 1 <= self.rows_refine_radius_px <= MAX_REFINE_RADIUS_PX:
            raise ValueError(f"DepthParams.rows_refine_radius_px must be in [1, {MAX_REFINE_RADIUS_PX}] px, got "
                             f"{self.rows_refine_radius_px}")
        b = self.rows_illumination_block_px
        if not (b == 0 or (2 <= b <= 256 and b & (b - 1) == 0)):
            raise ValueError(f"DepthParams.rows_illumination_block_px must be 0 (off) or a power of two in "
                             f"[2, 256] px, got {b}")
        if not 0 <= self.rows_refine_px <= 0.5:
            raise ValueError(f"DepthParams.rows_refine_px must be in [0, 0.5] px, got {self.rows_refine_px}")
        if not self.lr_margin_px >= 0:
            raise ValueError(f"DepthParams.lr_margin_px must be >= 0 px, got {self.lr_margin_px}")
        if self.max_sigma_px is not None and not self.max_sigma_px > 0:
            raise ValueError(f"DepthParams.max_sigma_px must be > 0 px or None, got {self.max_sigma_px}")


@dataclass(frozen=True)
class BandResult:
    """Points of one band frame; ``xyz_mm`` NaN-free (rejected points are dropped)."""

    band: str
    u_px: NDArray[np.float64]
    v_px: NDArray[np.float64]
    disparity_px: NDArray[np.float64]
    xyz_mm: NDArray[np.float64]
    sigma_mm: NDArray[np.float64]
    candidates: int  #: points selected before matching
    #: (N,) each point's expected disparity error, px (disparity_sigma_px); None: not known
    disparity_sigma_px: NDArray[np.float64] | None = None

    def __post_init__(self):
        n = np.shape(self.u_px)[0]
        fields = {"v_px": self.v_px, "disparity_px": self.disparity_px, "xyz_mm": self.xyz_mm,
                  "sigma_mm": self.sigma_mm, "disparity_sigma_px": self.disparity_sigma_px}
        bad = [f"{k} {np.shape(v)[0]}" for k, v in fields.items() if v is not None and np.shape(v)[0] != n]
        if bad:
            raise ValueError(f"BandResult({self.band!r}): every array needs one row per point, u_px has {n}; "
                             f"got {', '.join(bad)} (filter them all with the same mask)")

    def select(self, keep: NDArray[np.bool_]) -> BandResult:
        """The points where ``keep`` (N,) is true, every per-point array filtered alike."""
        keep = np.asarray(keep, dtype=bool)
        return replace(self, u_px=self.u_px[keep], v_px=self.v_px[keep], disparity_px=self.disparity_px[keep],
                       xyz_mm=self.xyz_mm[keep], sigma_mm=self.sigma_mm[keep],
                       disparity_sigma_px=None if self.disparity_sigma_px is None else self.disparity_sigma_px[keep])


def _cell_mask(t: BandTables, shape: tuple[int, int]) -> NDArray[np.bool_]:
    """Pixels of the frame whose four surrounding grid nodes are all calibrated."""
    g = t.grid
    ok = np.isfinite(t.disp0)
    quad = ok[:-1, :-1] & ok[1:, :-1] & ok[:-1, 1:] & ok[1:, 1:]
    h, w = shape
    v, u = np.mgrid[0:h, 0:w]
    fu = (u - g.u0) / g.step
    fv = (v - g.v0) / g.step
    inside = (fu >= 0) & (fv >= 0) & (fu < g.nu - 1) & (fv < g.nv - 1)
    mask = np.zeros(shape, dtype=bool)
    mask[inside] = quad[fv[inside].astype(int), fu[inside].astype(int)]
    return mask


def _jacobian_table(t: BandTables) -> NDArray[np.float64]:
    """(nv, nu, 4) local Jacobian d(u_R, v_R)/d(u_L, v_L) at the middle calibrated distance.

    How the right half's image of a surface near that distance is scaled and
    sheared against the left half's: the matcher samples its left patch on the
    parallelogram this maps the right patch to.
    """
    k = t.epi.shape[0] // 2
    epi = np.asarray(t.epi[k], dtype=np.float64)
    du = np.gradient(epi, t.grid.step, axis=1)  # d/d u_L
    dv = np.gradient(epi, t.grid.step, axis=0)  # d/d v_L
    return np.stack([du[..., 0], dv[..., 0], du[..., 1], dv[..., 1]], axis=-1)


def _affines(jac: NDArray[np.float64], grid, uv: NDArray[np.float64]) -> NDArray[np.float64]:
    """Per point Jacobian (N, 4) = (du_R/du_L, du_R/dv_L, dv_R/du_L, dv_R/dv_L), identity where unknown."""
    a = _sample(jac.reshape((1,) + jac.shape), grid, uv)[:, 0]
    bad = ~np.all(np.isfinite(a), axis=1)
    a[bad] = (1.0, 0.0, 0.0, 1.0)
    return a


def _inverse2(a: NDArray[np.float64]) -> NDArray[np.float64]:
    det = a[:, 0] * a[:, 3] - a[:, 1] * a[:, 2]
    return np.column_stack([a[:, 3], -a[:, 1], -a[:, 2], a[:, 0]]) / det[:, None]


_U8_3D_RO = _nt.Array(_nt.uint8, 3, "C", readonly=True)
_U16_3D_RO = _nt.Array(_nt.uint16, 3, "C", readonly=True)


@_nb.njit([_nt.void(img, _nt.int64, _nt.float32, _nt.int64, _nt.int64, _nt.int64, _nt.int64, _nt.float32[:, ::1])
           for img in (_U8_3D_RO, _U16_3D_RO)], cache=True, nogil=True)
def _channel_kernel(image, c, scale, v0, v1, u0, u1, out):  # pragma: no cover - compiled
    """``out[v, u] = float32(image[v, u, c]) * scale`` for v in [v0, v1), u in [u0, u1).

    The numpy twin is :func:`prismdepth.calib.band_channel` on the same rectangle.
    """
    for v in range(v0, v1):
        for u in range(u0, u1):
            out[v, u] = np.float32(image[v, u, c]) * scale


_SCRATCH = threading.local()  # per thread: the channel buffer _Channel reuses


class _Channel:
    """The band's channel as float32 in [0, 1], converted only where it is read.

    The stages read about a quarter of the frame (the calibrated region of
    the left half, where the curves run in the right half, and around them),
    and converting all of it cost about 2 ms of a 1640x1232 frame. ``need``
    converts what of a rectangle no earlier one did. ``data`` is this
    thread's buffer, reused from frame to frame: outside the rectangles it
    holds an earlier frame, which no stage reads (the tests compare with the
    whole channel converted). Why reused: a fresh 8 MB array per frame is
    mapped, faulted in and unmapped each time, and two threads doing that at
    once serialise on the process's memory map (the same for the box sums'
    buffers, see prismdepth.match._SCRATCH: reusing those took a frame on
    two threads from ~45 to ~32 ms, bench-a).
    """

    def __init__(self, image: NDArray, band: str, full: bool = False):
        if image.ndim != 3 or image.shape[2] < 3 or image.dtype not in (np.uint8, np.uint16):
            raise ValueError(f"depth_band expects an (H, W, 3) uint8 or uint16 RGB image, got shape {image.shape} "
                             f"and dtype {image.dtype}")
        if full:
            self.data = band_channel(image, band)
            self._image = None
            return
        image = np.ascontiguousarray(image)
        if image.flags.writeable:
            image = image.view()
            image.flags.writeable = False  # the kernel's signature takes read-only arrays
        self._image = image
        self._c = CHANNEL[band]
        self._scale = np.float32(1.0 / (65535.0 if image.dtype == np.uint16 else 255.0))
        buf = getattr(_SCRATCH, "channel", None)
        if buf is None or buf.shape != image.shape[:2]:
            buf = _SCRATCH.channel = np.zeros(image.shape[:2], dtype=np.float32)
        self.data = buf
        self._done: list[tuple[int, int, int, int]] = []  # (v0, v1, u0, u1) converted so far

    def need(self, u_lo: float, u_hi: float, v_lo: float, v_hi: float) -> None:
        """Convert (at least) the pixels with u_lo <= u <= u_hi and v_lo <= v <= v_hi, clipped to the frame."""
        self.convert(self.claim(u_lo, u_hi, v_lo, v_hi))

    def claim(self, u_lo: float, u_hi: float, v_lo: float, v_hi: float) -> list[tuple[int, int, int, int]]:
        """The pieces (v0, v1, u0, u1) of the rectangle that no earlier one claimed, now claimed.

        :meth:`convert` them before reading the rectangle: :meth:`need` does
        both; a caller that shares the conversion between threads claims on
        its own thread (the bookkeeping is not thread-safe) and converts the
        pieces on any, as they are disjoint.
        """
        if self._image is None:
            return []
        h, w = self.data.shape
        u0, u1 = max(0, int(math.floor(u_lo))), min(w, int(math.ceil(u_hi)) + 1)
        v0, v1 = max(0, int(math.floor(v_lo))), min(h, int(math.ceil(v_hi)) + 1)
        pieces = [(v0, v1, u0, u1)] if u1 > u0 and v1 > v0 else []
        # The stages' rectangles overlap much (each half is asked for twice):
        # convert only what no earlier rectangle did.
        for done in self._done:
            pieces = [p for piece in pieces for p in _rect_minus(piece, done)]
        self._done.extend(pieces)
        return pieces

    def convert(self, pieces: list[tuple[int, int, int, int]]) -> None:
        """Convert the claimed ``pieces`` (see :meth:`claim`); the kernel releases the GIL."""
        for v0, v1, u0, u1 in pieces:
            _channel_kernel(self._image, self._c, self._scale, v0, v1, u0, u1, self.data)

    def need_around(self, uv: NDArray[np.float64], pad_px: float) -> None:
        """Convert the bounding box of the finite points ``uv`` (..., 2), widened by ``pad_px``."""
        if self._image is None:
            return
        box = finite_bbox(uv)
        if box is not None:
            self.need(box[0] - pad_px, box[1] + pad_px, box[2] - pad_px, box[3] + pad_px)


def _rect_minus(a: tuple[int, int, int, int], b: tuple[int, int, int, int]) -> list[tuple[int, int, int, int]]:
    """The half-open rectangle ``a`` = (v0, v1, u0, u1) minus ``b``, as up to four disjoint rectangles."""
    av0, av1, au0, au1 = a
    bv0, bv1, bu0, bu1 = b
    if bv0 >= av1 or bv1 <= av0 or bu0 >= au1 or bu1 <= au0:
        return [a]
    out = []
    if av0 < bv0:
        out.append((av0, bv0, au0, au1))
    if bv1 < av1:
        out.append((bv1, av1, au0, au1))
    mv0, mv1 = max(av0, bv0), min(av1, bv1)
    if au0 < bu0:
        out.append((mv0, mv1, au0, bu0))
    if bu1 < au1:
        out.append((mv0, mv1, bu1, au1))
    return out


def _patch_reach_px(affine: NDArray[np.float64], radius_px: int) -> float:
    """How far from its centre a (warped) patch reads, px: its parallelogram's extent plus the bilinear tap."""
    if affine.size == 0:
        return radius_px + 2.0
    a = np.abs(affine)
    return float(radius_px * max(np.max(a[:, 0] + a[:, 1]), np.max(a[:, 2] + a[:, 3]))) + 2.0


@dataclass(frozen=True)
class _BandCache:
    """What depth_band needs per band that depends on the tables only; built once, then only read."""

    mask: NDArray[np.bool_]  #: (H, W) pixels whose four grid nodes are calibrated
    roi: tuple[slice, slice]  #: bounding box of ``mask``, padded by the patch radius
    jac: NDArray[np.float64]  #: (nv, nu, 4) Jacobian table (_jacobian_table)
    epi: NDArray[np.float64]  #: (K, nv, nu, 2) the forward curves, float64 C-contiguous
    epi_back: NDArray[np.float64]  #: (K, nv', nu', 2) the reverse curves


# Serialises building a band's cache entry: two daemon workers that meet a new
# band at once build it once; afterwards the dict is only read (a dict lookup
# needs no lock).
_CACHE_LOCK = threading.Lock()


def _cached(cache: dict, key, build):
    """``cache[key]``, built by ``build()`` under _CACHE_LOCK the first time (later reads take no lock)."""
    entry = cache.get(key)
    if entry is not None:
        return entry
    with _CACHE_LOCK:
        entry = cache.get(key)
        if entry is None:
            entry = cache[key] = build()
    return entry


def _band_cache(t: BandTables, shape: tuple[int, int], params: DepthParams,
                cache: dict) -> _BandCache:
    return _cached(cache, (t.band, shape, params.match.radius_px), lambda: _build_band_cache(t, shape, params))


def _build_band_cache(t: BandTables, shape: tuple[int, int], params: DepthParams) -> _BandCache:
    mask = _cell_mask(t, shape)
    rows, cols = np.flatnonzero(mask.any(axis=1)), np.flatnonzero(mask.any(axis=0))
    pad = params.match.radius_px + 2
    roi = ((slice(max(0, rows[0] - pad), rows[-1] + pad + 1), slice(max(0, cols[0] - pad), cols[-1] + pad + 1))
           if rows.size else (slice(0, 0), slice(0, 0)))
    entry = _BandCache(mask, roi, np.ascontiguousarray(_jacobian_table(t)),
                       np.ascontiguousarray(t.epi, dtype=np.float64),
                       np.ascontiguousarray(t.epi_back, dtype=np.float64))
    for a in (entry.mask, entry.jac, entry.epi, entry.epi_back):
        a.flags.writeable = False  # shared between threads: read-only by construction
    return entry


#: The texture score is computed in this many bands of rows (each with a
#: halo of the window's reach), whatever the threads, so that the points do
#: not depend on them.
_SCORE_BANDS = 2


def select_candidates(t: BandTables, channel: NDArray[np.float32], params: DepthParams,
                      cache: dict, threads: int | None = None) -> NDArray[np.float64]:
    """Recognisable points (N, 2) of the left half's calibrated region, one per cell at most.

    Texture is scored only over the calibrated region's bounding box (about a
    sixth of the frame): nothing outside it could be looked up. ``cache``
    keeps, per band, what depends on the tables only (see _BandCache).
    ``threads`` share the bands of rows of the score (OpenCV and numpy
    release the GIL); default 1.
    """
    c = _band_cache(t, channel.shape, params, cache)
    score = _banded_texture_score(channel[c.roi], params.match.radius_px, threads)
    pts = select_points(score, c.mask[c.roi], params.cell_px, params.min_score).astype(np.float64)
    return pts + (c.roi[1].start, c.roi[0].start)


def _banded_texture_score(region: NDArray[np.float32], r: int, threads: int | None) -> NDArray[np.float32]:
    """texture_score of ``region`` in _SCORE_BANDS bands of rows, each with a halo, shared by ``threads``."""
    score = np.empty(region.shape, dtype=np.float32)
    cuts = [region.shape[0] * k // _SCORE_BANDS for k in range(_SCORE_BANDS + 1)]
    halo = r + 2  # the Sobel's row and the window's r rows, and one to spare

    def run(k):
        lo, hi = cuts[k], cuts[k + 1]
        a, b = max(0, lo - halo), min(region.shape[0], hi + halo)
        score[lo:hi] = texture_score(region[a:b], r)[lo - a:hi - a]

    _share(run, _SCORE_BANDS, 1 if threads is None else int(threads))
    return score


def match_points(t: BandTables, channel: NDArray[np.float32], pts: NDArray[np.float64], params: DepthParams,
                 cache: dict, threads: int | None = None, need=None) -> tuple[Matches, NDArray[np.bool_]]:
    """Match the left-half points ``pts`` (N, 2) along their curves, then confirm them by the reverse search.

    Returns the forward :class:`~prismdepth.match.Matches` and which points
    passed every test, the left-right check included (unless
    ``params.lr_check`` is off). The reverse search runs ``lr_margin_px``
    past its curve. ``need(uv, pad_px)``, if given, is told which pixels
    each search reads before it runs (depth_band converts the channel
    lazily).
    """
    c = _band_cache(t, channel.shape, params, cache)
    r = params.match.radius_px
    # What each search reads (see match_along_curves): each source patch's
    # parallelogram; the dst patches and their bilinear taps within margin_px
    # of the curves (one more pixel for the box sums' neighbour products).
    dst_pad = params.match.margin_px + r + 3.0
    curves = _sample(c.epi, t.grid, pts)
    jac_pts = _affines(c.jac, t.grid, pts)
    src_affine = _inverse2(jac_pts)
    if need is not None:
        need(pts, _patch_reach_px(src_affine, r))
        need(curves, dst_pad)
    m = match_along_curves(channel, channel, pts, curves, params.match, src_affine=src_affine, threads=threads)
    ok = m.ok.copy()
    if params.lr_check and ok.any():
        right = np.column_stack([m.u_px, m.v_px])
        idx = np.flatnonzero(ok)
        back_curves = _sample(c.epi_back, t.back_grid, right[idx])
        if need is not None:
            need(right[idx], _patch_reach_px(jac_pts[idx], r))
            need(back_curves, dst_pad)
        back = match_along_curves(channel, channel, right[idx], back_curves,
                                  replace(params.match, margin_px=params.lr_margin_px), src_affine=jac_pts[idx],
                                  threads=threads)
        full_back_u = np.full(pts.shape[0], np.nan)
        full_back_v = np.full(pts.shape[0], np.nan)
        full_back_ok = np.zeros(pts.shape[0], dtype=bool)
        full_back_u[idx], full_back_v[idx], full_back_ok[idx] = back.u_px, back.v_px, back.ok
        back_all = Matches(full_back_u, full_back_v, np.full(pts.shape[0], np.nan),
                           np.zeros(pts.shape[0], np.float32), full_back_ok)
        ok &= left_right_check(m, back_all, pts, params.match.lr_tolerance_px)
    return m, ok


def _rectification(t: BandTables, shape: tuple[int, int], params: DepthParams, cache: dict):
    """The band's :class:`~prismdepth.rowmatch.Rectification`, built on first use (like _band_cache)."""
    # The window and the span check cover both searches: the reverse one runs lr_margin_px past its span.
    margin = max(params.rows_margin_px, params.lr_margin_px)

    def build():
        entry = build_rectification(t, shape, params.match.radius_px, margin, params.rows_refine_radius_px)
        for a in (entry.left_map, entry.right_map, entry.s_px, entry.mask, entry.h_left):
            a.flags.writeable = False  # shared between threads: read-only by construction
        return entry

    return _cached(cache, ("rows", t.band, shape, params.match.radius_px, margin, params.rows_refine_radius_px),
                   build)


def rectified_halves(t: BandTables, ch: "_Channel", params: DepthParams, cache: dict, threads: int | None = None):
    """The band's rectification (cached) and both rectified halves of this frame: ``(rect, left, right)``.

    ``threads`` share the channel's conversion, then one half each (its remap
    and flattening; the kernels and OpenCV release the GIL). The result does
    not depend on it.
    """
    rect = _rectification(t, ch.data.shape, params, cache)
    # This thread's buffers (rowmatch.scratch): the halves live for one frame only. Taken here, on the
    # calling thread, also when pool threads fill them: a pool thread's own buffers may be another
    # caller's by the time this frame reads them.
    halves = (scratch("rect_left", rect.shape, np.float32), scratch("rect_right", rect.shape, np.float32))
    maps = (rect.left_map, rect.right_map)
    pieces = [ch.claim(*box) for box in rect.read_boxes]
    block = params.rows_illumination_block_px

    def rectify(k):
        remap(ch.data, maps[k], out=halves[k])
        if block:
            flatten_illumination(halves[k], block, out=halves[k])

    threads = 1 if threads is None else int(threads)
    # Two steps: a half's map may read pixels of the other half's rectangle (they overlap at the centre).
    _share(lambda k: ch.convert(pieces[k]), len(pieces), threads)
    _share(rectify, 2, threads)
    return rect, halves[0], halves[1]


def select_row_candidates(rect, left: NDArray[np.float32], params: DepthParams,
                          threads: int | None = None) -> NDArray[np.int64]:
    """Recognisable points (N, 2) of the rectified left half, integer window (x, y): :func:`select_candidates`'s
    counterpart for the rows matcher (the same texture score and cells, on the rectified pixels).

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
    halo = params.match.radius_px + 2  # the window's r, the Sobel's pixel, and one to spare
    ya, xa = y0 // cell * cell, x0 // cell * cell  # the first cells holding masked pixels, as whole cells
    sy0, sx0 = max(0, min(ya, y0 - halo)), max(0, min(xa, x0 - halo))
    sy1, sx1 = min(height, y1 + halo), min(width, x1 + halo)
    score = _banded_texture_score(left[sy0:sy1, sx0:sx1], params.match.radius_px, threads)
    pts = select_points(score[ya - sy0:y1 - sy0, xa - sx0:x1 - sx0], rect.mask[ya:y1, xa:x1], cell,
                        params.min_score).astype(np.int64)
    return pts + np.array([xa, ya], dtype=np.int64)


def match_rows(t: BandTables, rect, left: NDArray[np.float32], right: NDArray[np.float32], xy: NDArray[np.int64],
               params: DepthParams, cache: dict,
               threads: int | None = None) -> tuple[NDArray[np.float64], Matches, NDArray[np.bool_]]:
    """Match rectified left points ``xy`` along their rows, confirm them by the reverse search, back to the frame.

    The rows matcher's :func:`match_points` (see :mod:`prismdepth.rowmatch`).
    Returns ``(pts_uv, matches, ok)``: the points in frame coordinates, their
    :class:`~prismdepth.match.Matches` (the match on the point's own
    calibrated curve, ``t`` on it) and which passed every test, the
    left-right check included unless ``params.lr_check`` is off.
    """
    c = _band_cache(t, rect.frame_shape, params, cache)
    threads = 1 if threads is None else int(threads)
    x, y = xy[:, 0], xy[:, 1]
    s_k, fwd = row_spans(rect, xy)  # (N, K) offsets at the calibrated distances, (N, 2) the search spans
    # step_px = 1: the rows matcher's candidates are whole columns (MatchParams checks refine_px against it)
    mp = replace(params.match, step_px=1.0, refine_px=params.rows_refine_px, margin_px=params.rows_margin_px)
    ii_shape = (3, left.shape[0] + 1, left.shape[1] + 1)
    halves = (left, right)
    # This thread's buffers, also when a pool thread fills them (see rectified_halves)
    ii = (scratch("integ_left", ii_shape, np.float64), scratch("integ_right", ii_shape, np.float64))
    inv = (scratch("inv_norms_left", left.shape, np.float32), scratch("inv_norms_right", left.shape, np.float32))

    def integrate(k):  # a half's integral images, and its window norms where it is searched
        integrals(halves[k], out=ii[k])
        if k == 1 or params.lr_check:  # the left half is searched by the reverse search only
            inv_norms(ii[k], mp.radius_px, out=inv[k])

    _share(integrate, 2, threads)
    left_ii, right_ii = ii
    xm, zncc, reason, curv = row_search(left, left_ii, right, right_ii, xy, fwd, mp, threads=threads,
                                        refine_radius_px=params.rows_refine_radius_px, dst_inv=inv[1])
    ok = reason == MATCH_OK
    if params.lr_check and ok.any():
        idx = np.flatnonzero(ok)
        xr = np.rint(xm[idx]).astype(np.int64)
        back_xy = np.column_stack([xr, y[idx]])
        back_rng = xr[:, None] - (fwd[idx, ::-1] - x[idx, None])  # the same span, seen from the match
        # The first parabola only: the check's 1 px tolerance does not need the second's tenths of a
        # pixel (without it: the same fused medians on every bench_accuracy scene, <= 1 % fewer points).
        xb, _zb, reason_b, _cb = row_search(right, right_ii, left, left_ii, back_xy, back_rng,
                                            replace(mp, refine_px=0.0), margin_px=params.lr_margin_px,
                                            threads=threads, dst_inv=inv[0])
        # Mutual: the reverse search from the match's pixel lands on the point, within the tolerance
        with np.errstate(invalid="ignore"):
            ok[idx] = ((reason_b == MATCH_OK)
                       & (np.abs((xr - xb) - (xm[idx] - x[idx])) <= params.match.lr_tolerance_px))
    # The point and, on its own calibrated curve in the frame, its match.
    pts, t_par, right_uv = frame_matches(rect, xy, xm, s_k, c.epi, t.grid)
    good = reason == MATCH_OK
    ok &= good & np.all(np.isfinite(right_uv), axis=1)
    m = Matches(u_px=right_uv[:, 0], v_px=right_uv[:, 1], t=t_par, score=zncc, ok=good, reason=reason,
                curvature=curv)
    return pts, m, ok


def depth_band(tables: Tables, band: str, image: NDArray, params: DepthParams = DepthParams(),
               cache: dict | None = None, threads: int | None = None) -> BandResult:
    """Depth points of one band frame (an RGB image lit by ``band``'s LED).

    ``cache`` (a dict kept by the caller, one per table set) holds per-band
    work that depends on the tables only (see :class:`_BandCache`): filled on
    a band's first frame under a lock, then only read, so one dict may be
    shared by threads calling this at once. ``threads`` share the texture
    score and the matching (:func:`prismdepth.match.match_along_curves`;
    default ``match.DEFAULT_THREADS`` = 1: no internal pool, for a caller
    that runs band frames in parallel itself); the result does not depend on
    it. The kernels release the GIL; about 3-5 ms of a bench-a frame (the
    channel, point selection, the tables' sampling, the lookup) stays on the
    calling thread. The channel goes to a buffer of the calling thread,
    reused from frame to frame (see :class:`_Channel`).
    """
    return _depth_band(tables, band, image, params, cache, threads)


def _depth_band(tables: Tables, band: str, image: NDArray, params: DepthParams, cache: dict | None,
                threads: int | None, full_channel: bool = False) -> BandResult:
    """:func:`depth_band`; ``full_channel`` converts the whole channel first (the tests compare both ways)."""
    t = tables.bands[band]
    ch = _Channel(image, band, full_channel)
    channel = ch.data
    cache = {} if cache is None else cache
    c = _band_cache(t, channel.shape, params, cache)
    if params.matcher == "rows":
        rect, left, right = rectified_halves(t, ch, params, cache, threads)
        xy = select_row_candidates(rect, left, params, threads)
        pts, m, ok = match_rows(t, rect, left, right, xy, params, cache, threads)
        n_cand = pts.shape[0]
    else:
        ch.need(c.roi[1].start, c.roi[1].stop - 1, c.roi[0].start, c.roi[0].stop - 1)  # the texture score's window
        pts = select_candidates(t, channel, params, cache, threads)
        n_cand = pts.shape[0]
        m, ok = match_points(t, channel, pts, params, cache, threads, need=ch.need_around)
    u, v = pts[ok, 0], pts[ok, 1]
    d = m.u_px[ok] - u
    if params.lookup == "dense":
        # One lookup: dZ/dd, for the points' sigma, from the same trilinear cell.
        xyz, dz_dd = lookup_dense_slope(t, u, v, d)
    elif params.lookup == "paper":
        s = tables.samples[band]
        xyz = paper_lookup(s, u, v, d, tables.target)
        xyz2 = paper_lookup(s, u, v, d + 0.1 * t.disp_sign, tables.target)
        dz_dd = np.abs(xyz2[:, 2] - xyz[:, 2]) / 0.1
    else:
        raise ValueError(f"lookup must be 'dense' or 'paper', not {params.lookup!r}")
    calib_rel = _cached(cache, ("calibration_sigma_rel", band), lambda: _calibration_sigma_rel(tables, band))
    refined = params.matcher == "rows" and params.rows_refine_radius_px > params.match.radius_px
    sigma_d = disparity_sigma_px(m.score[ok], m.curvature[ok], REFINED_SIGMA_K if refined else MATCH_SIGMA_K)
    sigma = np.hypot(dz_dd * sigma_d, calib_rel * xyz[:, 2])
    # A profile that does not curve down at its best sample locates nothing (sigma_d inf): dropped.
    good = np.all(np.isfinite(xyz), axis=1) & np.isfinite(sigma_d)
    sigma = np.where(np.isfinite(sigma), sigma, calib_rel * xyz[:, 2])  # no slope at the table's edge
    return BandResult(band, u[good], v[good], d[good], xyz[good], sigma[good], n_cand, sigma_d[good])


def _calibration_sigma_rel(tables: Tables, band: str) -> float:
    rows = [r for r in tables.meta.get("quality", {}).get("leave_one_distance_out", [])
            if r.get("band") == band and r.get("points")]
    vals = [r["median_rel"] * 1.4826 for r in rows if np.isfinite(r.get("median_rel", np.nan))]
    return float(np.median(vals)) if vals else 0.002


def depth_cycle(tables: Tables, images: dict[str, NDArray], params: DepthParams = DepthParams(),
                cache: dict | None = None) -> tuple[FusedPoints, dict[str, BandResult]]:
    """Depth of one R/G/B cycle: every band's points, then fused (green anchors the groups)."""
    order = [b for b in ("green", "red", "blue") if b in images and b in tables.bands]
    cache = {} if cache is None else cache
    per_band = {b: depth_band(tables, b, images[b], params, cache) for b in order}
    return fuse_results(per_band, params), per_band


def fuse_results(per_band: dict[str, BandResult], params: DepthParams = DepthParams(),
                 threads: int = 1) -> FusedPoints:
    """Fuse the band results of one R/G/B cycle (green anchors the groups).

    Split from :func:`depth_cycle` so that the daemon, which computes the bands
    on different workers, fuses the same way. Then, unless
    ``params.edge_guard`` is off, the points at depth edges are dropped
    (:func:`prismdepth.edges.guard_depth_edges`). ``threads`` share the
    neighbour searches of both (their kernels release the GIL); the result
    does not depend on it.
    """
    order = [b for b in ("green", "red", "blue") if b in per_band]
    pts = []  # every band point: the edge guard's evidence
    certain = []  # those certain enough to fuse
    for b in order:
        r = per_band[b]
        rel = np.where(r.xyz_mm[:, 2] > 0, r.sigma_mm / r.xyz_mm[:, 2], np.nan)
        p = BandPoints(b, r.u_px, r.v_px, r.xyz_mm, float(np.nanmedian(rel)) if rel.size else 0.002,
                       sigma_mm=r.sigma_mm)
        pts.append(p)
        if params.max_sigma_px is None or r.disparity_sigma_px is None:
            certain.append(p)
        else:
            keep = r.disparity_sigma_px <= params.max_sigma_px
            certain.append(BandPoints(b, r.u_px[keep], r.v_px[keep], r.xyz_mm[keep], p.sigma_rel,
                                      sigma_mm=r.sigma_mm[keep]))
    fused = fuse_bands(certain, radius_mm=params.fuse_radius_mm, min_bands=min(params.min_bands, len(certain)),
                       threads=threads)
    if not params.edge_guard:
        return fused
    # Imported here: this function is the guard's one caller.
    from .edges import default_guard_radius_px, guard_depth_edges
    # Every band's points are the evidence, also those fusion dropped (seen by one band only):
    # near an edge they are often the only points of the far surface.
    radius = (params.edge_radius_px if params.edge_radius_px is not None
              else default_guard_radius_px(params.match.radius_px, params.cell_px))
    return fused.select(guard_depth_edges(fused, pts, radius, params.edge_tol_rel, params.edge_min_points,
                                          threads=threads))
