"""Depth of one band frame: channel, rectified halves, candidates, matches, lookup, sigma.

Paper section 3.5.1. For one band frame: the band's channel of the RGB
frame, both halves rectified from the tables (:mod:`~prismdepth.depth.rectify`),
recognisable points of the left half (:mod:`~prismdepth.depth.candidates`),
each matched along its row and confirmed by matching back
(:mod:`~prismdepth.depth.match`), and its (u, v, disparity) converted to
(X, Y, Z) by the dense table (:mod:`~prismdepth.depth.lookup`). The bands of
one R/G/B cycle are then fused (:mod:`~prismdepth.depth.cycle`).
"""

from __future__ import annotations

import math
import threading
from collections.abc import Callable
from dataclasses import dataclass, replace

import numba as _nb
import numpy as np
from numba import types as _nt
from numpy.typing import NDArray

from ..formats.bands import CHANNEL, band_channel
from ..formats.tables import BandTables, Tables
from ._threads import cached, scratch, share
from .candidates import select_row_candidates
from .lookup import lookup_dense_slope
from .match import match_rows
from .params import DepthParams
from .rectify import build_rectification, flatten_illumination, remap

__all__ = ["BandResult", "BandLookup", "depth_band", "lookup_dense_band", "rectified_halves", "disparity_sigma_px",
           "MATCH_SIGMA_K", "REFINED_SIGMA_K"]

#: ``lookup(tables, band, u, v, disparity) -> (xyz (N, 3), dz_dd (N,))``: (X, Y, Z) of the points and the slope
#: of Z in disparity there (mm per px), for their sigma.
BandLookup = Callable[[Tables, str, NDArray, NDArray, NDArray], tuple[NDArray, NDArray]]


def lookup_dense_band(tables: Tables, band: str, u: NDArray, v: NDArray, disparity_px: NDArray):
    """The dense table's lookup (:func:`~prismdepth.depth.lookup.lookup_dense_slope`): one trilinear cell gives
    (X, Y, Z) and dZ/dd."""
    return lookup_dense_slope(tables.bands[band], u, v, disparity_px)


#: How a match's correlation peak predicts its disparity error (see disparity_sigma_px), for matches the
#: search's own patch places (refine_radius_px <= patch_radius_px). Measured on both bench rigs
#: (scripts/bench_accuracy.py's renders, every band, true disparity from the renderer):
#: 1.4826 x the median |disparity error| over the median predictor was 0.29-0.37 on the planes at 650
#: and 1130 mm and on the low-texture plane, whose predictor and error are both 2-3x the textured planes'.
MATCH_SIGMA_K = 0.33
#: The same scale for matches placed by the larger refinement patch on the flattened halves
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
    :data:`REFINED_SIGMA_K` for matches placed by the larger refinement patch). At least
    MATCH_SIGMA_MIN_PX; inf where the profile does not curve down.
    """
    rho = np.asarray(score, dtype=np.float64)
    c = np.asarray(curvature, dtype=np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        sigma = k * np.sqrt(np.maximum(1.0 - rho, 0.0) / -c)
    return np.where(c < 0, np.maximum(sigma, MATCH_SIGMA_MIN_PX), np.inf)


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


_U8_3D_RO = _nt.Array(_nt.uint8, 3, "C", readonly=True)
_U16_3D_RO = _nt.Array(_nt.uint16, 3, "C", readonly=True)


@_nb.njit([_nt.void(img, _nt.int64, _nt.float32, _nt.int64, _nt.int64, _nt.int64, _nt.int64, _nt.float32[:, ::1])
           for img in (_U8_3D_RO, _U16_3D_RO)], cache=True, nogil=True)
def _channel_kernel(image, c, scale, v0, v1, u0, u1, out):  # pragma: no cover - compiled
    """``out[v, u] = float32(image[v, u, c]) * scale`` for v in [v0, v1), u in [u0, u1).

    The numpy twin is :func:`prismdepth.formats.bands.band_channel` on the same rectangle.
    """
    for v in range(v0, v1):
        for u in range(u0, u1):
            out[v, u] = np.float32(image[v, u, c]) * scale


_SCRATCH = threading.local()  # per thread: the channel buffer _Channel reuses


class _Channel:
    """The band's channel as float32 in [0, 1], converted only where it is read.

    The rectification reads about a quarter of the frame (the calibrated
    region of the left half, where the curves run in the right half, and
    around them), and converting all of it cost about 2 ms of a 1640x1232
    frame. :meth:`claim` and :meth:`convert` convert what of a rectangle no
    earlier one did. ``data`` is this
    thread's buffer, reused from frame to frame: outside the rectangles it
    holds an earlier frame, which no stage reads (the tests compare with the
    whole channel converted). Why reused: a fresh 8 MB array per frame is
    mapped, faulted in and unmapped each time, and two threads doing that at
    once serialise on the process's memory map (reusing such buffers took a
    frame on two threads from ~45 to ~32 ms, bench-a; see _threads.scratch).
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

    def claim(self, u_lo: float, u_hi: float, v_lo: float, v_hi: float) -> list[tuple[int, int, int, int]]:
        """The pieces (v0, v1, u0, u1) of the rectangle that no earlier one claimed, now claimed.

        :meth:`convert` them before reading the rectangle. A caller that
        shares the conversion between threads claims on its own thread (the
        bookkeeping is not thread-safe) and converts the pieces on any, as
        they are disjoint.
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


def _rectification(t: BandTables, shape: tuple[int, int], params: DepthParams, cache: dict):
    """The band's :class:`~prismdepth.depth.rectify.Rectification`, built on first use, then shared."""
    # The window and the span check cover both searches: the reverse one runs lr_margin_px past its span.
    margin = max(params.margin_px, params.lr_margin_px)

    def build():
        entry = build_rectification(t, shape, params.patch_radius_px, margin, params.refine_radius_px)
        for a in (entry.left_map, entry.right_map, entry.s_px, entry.mask, entry.h_left):
            a.flags.writeable = False  # shared between threads: read-only by construction
        return entry

    return cached(cache, ("rectification", t.band, shape, params.patch_radius_px, margin, params.refine_radius_px),
                  build)


def rectified_halves(t: BandTables, ch: "_Channel", params: DepthParams, cache: dict, threads: int | None = None):
    """The band's rectification (cached) and both rectified halves of this frame: ``(rect, left, right)``.

    ``threads`` share the channel's conversion, then one half each (its remap
    and flattening; the kernels and OpenCV release the GIL). The result does
    not depend on it.
    """
    rect = _rectification(t, ch.data.shape, params, cache)
    # This thread's buffers (_threads.scratch): the halves live for one frame only. Taken here, on the
    # calling thread, also when pool threads fill them: a pool thread's own buffers may be another
    # caller's by the time this frame reads them.
    halves = (scratch("rect_left", rect.shape, np.float32), scratch("rect_right", rect.shape, np.float32))
    maps = (rect.left_map, rect.right_map)
    pieces = [ch.claim(*box) for box in rect.read_boxes]
    block = params.illumination_block_px

    def rectify(k):
        remap(ch.data, maps[k], out=halves[k])
        if block:
            flatten_illumination(halves[k], block, out=halves[k])

    threads = 1 if threads is None else int(threads)
    # Two steps: a half's map may read pixels of the other half's rectangle (they overlap at the centre).
    share(lambda k: ch.convert(pieces[k]), len(pieces), threads)
    share(rectify, 2, threads)
    return rect, halves[0], halves[1]


def depth_band(tables: Tables, band: str, image: NDArray, params: DepthParams = DepthParams(),
               cache: dict | None = None, threads: int | None = None,
               lookup: BandLookup | None = None) -> BandResult:
    """Depth points of one band frame (an RGB image lit by ``band``'s LED).

    The band's channel, both halves rectified (:func:`rectified_halves`),
    candidate points picked on the left one, matched along their rows and
    confirmed by the reverse search (:func:`~prismdepth.depth.match.match_rows`),
    then looked up: ``lookup(tables, band, u, v, disparity) -> (xyz, dz_dd)``,
    by default the dense table (:func:`lookup_dense_band`); the paper's
    8-sample lookup is a baseline (``prismdepth.baselines.paper_lookup``).
    Each point's sigma combines its match's expected disparity error
    (:func:`disparity_sigma_px`) through the table's slope with the
    calibration's own error (its leave-one-distance-out median).

    ``cache`` (a dict kept by the caller, one per table set) holds per-band
    work that depends on the tables only (the rectification): filled on a
    band's first frame under a lock, then only read, so one dict may be
    shared by threads calling this at once. ``threads`` share the texture
    score, the rectification and the searches (default 1: no internal pool,
    for a caller that runs band frames in parallel itself); the result does
    not depend on it. The kernels release the GIL; about 3-5 ms of a bench-a
    frame (selection, the tables' sampling, the lookup) stays on the calling
    thread. The channel goes to a buffer of the calling thread, reused from
    frame to frame (see :class:`_Channel`).
    """
    return _depth_band(tables, band, image, params, cache, threads, lookup=lookup)


def _depth_band(tables: Tables, band: str, image: NDArray, params: DepthParams, cache: dict | None,
                threads: int | None, full_channel: bool = False, lookup: BandLookup | None = None) -> BandResult:
    """:func:`depth_band`; ``full_channel`` converts the whole channel first (the tests compare both ways)."""
    t = tables.bands[band]
    ch = _Channel(image, band, full_channel)
    cache = {} if cache is None else cache
    rect, left, right = rectified_halves(t, ch, params, cache, threads)
    xy = select_row_candidates(rect, left, params, threads)
    pts, m, ok = match_rows(t, rect, left, right, xy, params, cache, threads)
    n_cand = pts.shape[0]
    u, v = pts[ok, 0], pts[ok, 1]
    d = m.u_px[ok] - u
    xyz, dz_dd = (lookup or lookup_dense_band)(tables, band, u, v, d)
    calib_rel = cached(cache, ("calibration_sigma_rel", band), lambda: _calibration_sigma_rel(tables, band))
    refined = params.refine_radius_px > params.patch_radius_px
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

