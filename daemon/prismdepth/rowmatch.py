"""Matching on rectified halves: each point's candidates are consecutive pixels of one row.

The calibrated curves (see :mod:`prismdepth.match`) are short and nearly
straight, and the curves of neighbouring pixels run side by side: the halves
are, to a fraction of a pixel, two views of one epipolar geometry. This
module resamples both halves once per frame so that every curve becomes a
piece of an image row, and the search of :mod:`prismdepth.match` becomes the
one of rectified stereo: integer patches, integer candidates, box sums from
integral images, one row of correlations per point in SIMD registers.

The rectification is built from the tables alone (:func:`build_rectification`),
once per band:

1. a fundamental matrix from the calibrated correspondences (every grid node
   of the left half with its match at every calibrated distance) and the two
   homographies that make its epipolar lines horizontal
   (``cv2.stereoRectifyUncalibrated``), scaled and sheared back -- by a map
   that keeps rows rows -- so that the rectified left half keeps the original
   resolution;
2. the rows of the rectified *right* half follow the calibrated curves, not the
   homography: the homography leaves 0.05-0.3 px of vertical disagreement
   (the prism is not a pinhole pair), and a smooth field fitted to the
   curves takes it to 0.015 px median, 0.12 px p99 (bench-a; ``row_error_px``);
3. along each of its rows, the rectified right half is parametrised by the left
   column whose match lies there at the middle calibrated distance: at that
   distance a surface looks the same size in both rectified halves, which is
   what the other matcher's warped source patch achieved per point.

Each rectified left pixel keeps the rectified columns of its K calibrated
matches (``s_k``, px from its own column): the search covers their span plus a
margin. The result goes back through the pixel's own calibrated curve, so the
lookup stays model-free: the rectification only decides where the pixels of
the patches are sampled.
"""

from __future__ import annotations

import math
import threading
from dataclasses import dataclass
from functools import cached_property

import cv2
import numba as _nb
import numpy as np
from numba import types as _nt
from numpy.typing import NDArray

from ._arrays import readonly as _readonly
from .lookup import _bilinear_at, _sample
from .match import (_PLAIN_CORR, _VW, FLAT_ABS_STD, FLAT_REL_STD, MATCH_DST_OUTSIDE, MATCH_NAN, MATCH_OK,
                    MATCH_OUT_OF_RANGE, MatchParams, _make_corr_block, _second_peak, _share, _vertex)

__all__ = ["Rectification", "build_rectification", "row_search", "row_search_numpy", "row_spans", "frame_matches",
           "integrals", "integrals_numpy", "inv_norms", "remap", "scratch", "release_scratch"]

# Per thread: buffers reused from frame to frame (see scratch). A fresh 6 MB array per frame is mapped,
# faulted in and unmapped each time, and two daemon workers doing that at once serialise on the
# process's memory map (the same lesson as prismdepth.match's box sums).
_SCRATCH = threading.local()


def scratch(name: str, shape: tuple[int, ...], dtype) -> NDArray:
    """This thread's reusable buffer ``name`` of ``shape`` and ``dtype`` (contents undefined).

    The caller owns it until its next call with the same name on the same
    thread: use it for what one frame computes and drops, never for results.
    One block per name and dtype, grown to the largest shape asked for: the
    bands' rectified windows differ by a few pixels, and frames cycle
    through the bands.
    """
    bufs = getattr(_SCRATCH, "bufs", None)
    if bufs is None:
        bufs = _SCRATCH.bufs = {}
    key = (name, np.dtype(dtype))
    n = math.prod(shape)  # not np.prod: this runs a dozen times a frame, holding the GIL
    buf = bufs.get(key)
    if buf is None or buf.size < n:
        buf = bufs[key] = np.empty(n, dtype=dtype)
    return buf[:n].reshape(shape)


def release_scratch() -> None:
    """Drop this thread's :func:`scratch` buffers (e.g. after a warm-up on a thread that then only waits)."""
    _SCRATCH.bufs = {}


#: Degree of the polynomial field that bends the rectified right rows onto the curves.
_FIELD_DEGREE = 5
#: Degree of the polynomial that continues the right rows' parametrisation beyond the calibrated region.
_EXTEND_DEGREE = 3
#: Largest number of candidates per point: blocks of up to four AVX2 vectors (32 candidates) each.
#: The benchmark rigs need ~22 (a 9-10 px span and a 6 px margin either side); a rig with curves
#: longer than this, less the margins, is refused by build_rectification.
MAX_CANDIDATES = 16 * _VW
#: Largest patch radius of the refinement (row_search's refine_radius_px): 31 x 31 taps.
MAX_REFINE_RADIUS_PX = 15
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


def _apply_h(h: NDArray[np.float64], x: NDArray[np.float64], y: NDArray[np.float64]):
    w = h[2, 0] * x + h[2, 1] * y + h[2, 2]
    return (h[0, 0] * x + h[0, 1] * y + h[0, 2]) / w, (h[1, 0] * x + h[1, 1] * y + h[1, 2]) / w


def _poly_terms(x: NDArray[np.float64], y: NDArray[np.float64], degree: int) -> NDArray[np.float64]:
    return np.stack([x ** i * y ** j for i in range(degree + 1) for j in range(degree + 1 - i)], axis=-1)


@dataclass(frozen=True)
class _Poly2:
    """A 2-D polynomial on normalised coordinates, fitted by least squares."""

    coef: NDArray[np.float64]
    centre: tuple[float, float]
    scale: float
    degree: int

    @classmethod
    def fit(cls, x, y, value, degree: int) -> _Poly2:
        cx, cy = float(np.mean(x)), float(np.mean(y))
        scale = float(max(np.std(x), np.std(y), 1.0))
        a = _poly_terms((x - cx) / scale, (y - cy) / scale, degree)
        coef = np.linalg.lstsq(a, value, rcond=None)[0]
        return cls(coef, (cx, cy), scale, degree)

    def __call__(self, x, y):
        # Horner in y inside powers of x: no (N, terms) matrix (building it cost ~1 s per band)
        xn = (np.asarray(x, dtype=np.float64) - self.centre[0]) / self.scale
        yn = (np.asarray(y, dtype=np.float64) - self.centre[1]) / self.scale
        out = np.zeros(np.broadcast(xn, yn).shape)
        xp = np.ones_like(out)
        k = 0
        for i in range(self.degree + 1):
            n_j = self.degree + 1 - i
            inner = np.full(out.shape, self.coef[k + n_j - 1])
            for j in range(n_j - 2, -1, -1):
                inner *= yn
                inner += self.coef[k + j]
            out += xp * inner
            xp = xp * xn
            k += n_j
        return out


@dataclass(frozen=True)
class Rectification:
    """How one band's halves are resampled into row-aligned images, and each left pixel's search span.

    Rectified images cover the window ``origin`` + [0, width) x [0, height)
    of rectified coordinates; array index ``[y, x]`` of a rectified image is
    that window's pixel (x, y). Both halves use the same window.

    Attributes
    ----------
    origin : (int, int)
        Rectified coordinates of the window's pixel (0, 0).
    left_map, right_map : ndarray, shape (height, width, 2), float32
        For each window pixel, the frame position (u, v) the rectified left
        and right images sample (``cv2.remap``'s map).
    s_px : ndarray, shape (K, height, width), float32
        Rectified column of each window pixel's match at the K calibrated
        distances, minus the pixel's own column; NaN where the pixel's frame
        position has no calibrated curve.
    mask : ndarray, shape (height, width), bool
        Window pixels whose curve is known (every ``s_px`` finite) and whose
        patch and candidates lie inside the window.
    h_left : ndarray, shape (3, 3)
        Frame (u, v) of the left half -> rectified (x, y).
    row_error_px : dict
        How far the calibrated matches lie off their rectified rows
        (``p50``, ``p99``, ``max``, px): what the row search ignores.
    read_boxes : tuple
        The frame rectangles (u_lo, u_hi, v_lo, v_hi) the two maps read, each
        widened by the bilinear tap: what a lazily converted channel must hold.
    """

    origin: tuple[int, int]
    left_map: NDArray[np.float32]
    right_map: NDArray[np.float32]
    s_px: NDArray[np.float32]
    mask: NDArray[np.bool_]
    h_left: NDArray[np.float64]
    row_error_px: dict
    read_boxes: tuple = ()
    frame_shape: tuple = ()  #: (H, W) of the frames it was built for

    @property
    def shape(self) -> tuple[int, int]:
        return self.mask.shape

    @cached_property
    def h_left_inv(self) -> NDArray[np.float64]:
        """Rectified (x, y) -> frame (u, v) of the left half, read-only (once: numpy's inv of a 3 x 3 is ~20 us)."""
        inv = np.linalg.inv(self.h_left)
        inv.flags.writeable = False
        return inv

    @cached_property
    def mask_box(self) -> tuple[int, int, int, int] | None:
        """``(y0, y1, x0, x1)``: the smallest window rows [y0, y1) and columns [x0, x1) holding every masked
        pixel; None if none is masked."""
        rows = np.flatnonzero(self.mask.any(axis=1))
        cols = np.flatnonzero(self.mask.any(axis=0))
        if rows.size == 0:
            return None
        return int(rows[0]), int(rows[-1]) + 1, int(cols[0]), int(cols[-1]) + 1

    def to_frame(self, x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
        """Frame (u, v) (N, 2) of rectified left pixels given as *window* coordinates (x, y)."""
        u, v = _apply_h(self.h_left_inv, np.asarray(x, np.float64) + self.origin[0],
                        np.asarray(y, np.float64) + self.origin[1])
        return np.column_stack([u, v])


def _sample_grid(table: NDArray[np.float64], grid, u: NDArray[np.float64], v: NDArray[np.float64]):
    """Bilinear read of a (nv, nu, D) grid table at frame points (any shape); NaN outside or beside a NaN node."""
    shape = np.broadcast(u, v).shape
    uv = np.column_stack([np.broadcast_to(u, shape).reshape(-1), np.broadcast_to(v, shape).reshape(-1)])
    return _sample(np.asarray(table, dtype=np.float64)[None], grid, uv)[:, 0].reshape(shape + (table.shape[2],))


def build_rectification(t, shape: tuple[int, int], radius_px: int, margin_px: float,
                        refine_radius_px: int | None = None) -> Rectification:
    """The :class:`Rectification` of one band's tables (``BandTables``) for frames of ``shape`` (H, W).

    ``radius_px`` and ``margin_px`` size the window: every masked pixel's
    patch, and every candidate of its search (its ``s_px`` span plus
    ``margin_px``) with its patch and the SIMD block's overrun, lie inside.
    The window is padded for ``refine_radius_px`` patches too (default
    ``radius_px``), so that row_search's larger refinement patch fits
    wherever the search's does, up to the margin.
    Raises ValueError when the tables give no usable geometry, or curves longer
    than :data:`MAX_CANDIDATES` columns with ``margin_px`` either side.
    """
    g = t.grid
    epi = np.asarray(t.epi, dtype=np.float64)
    n_k = epi.shape[0]
    if n_k < 2:
        raise ValueError(f"band {t.band!r}: the rows matcher needs curves of >= 2 calibrated distances, got {n_k}; "
                         f"calibrate at more distances, or use the curves matcher ([depth] matcher = \"curves\")")
    uu = g.u0 + g.step * np.arange(g.nu)
    vv = g.v0 + g.step * np.arange(g.nv)
    grid_u, grid_v = np.meshgrid(uu, vv)
    known = np.all(np.isfinite(epi), axis=(0, 3))
    if known.sum() < 16:
        raise ValueError(f"band {t.band!r}: {int(known.sum())} grid nodes calibrated at every distance, the "
                         f"rectification needs >= 16; check the calibration report's coverage and recalibrate")
    left_pts = np.column_stack([grid_u[known], grid_v[known]])
    right_pts = epi[:, known, :]  # (K, P, 2)
    p1 = np.repeat(left_pts[None], n_k, axis=0).reshape(-1, 2)
    p2 = right_pts.reshape(-1, 2)
    f_mat, _ = cv2.findFundamentalMat(p1, p2, cv2.FM_8POINT)
    if f_mat is None or f_mat.shape != (3, 3):
        raise ValueError(f"band {t.band!r}: no fundamental matrix from the calibrated curves (degenerate tables?); "
                         f"recalibrate, or use the curves matcher ([depth] matcher = \"curves\")")
    ok, h1, h2 = cv2.stereoRectifyUncalibrated(p1, p2, f_mat, (shape[1], shape[0]))
    if not ok:
        raise ValueError(f"band {t.band!r}: cv2.stereoRectifyUncalibrated failed on the calibrated curves; "
                         f"use the curves matcher ([depth] matcher = \"curves\")")
    # Rows-preserving normalisation: at the calibrated region's centre the rectified left half has
    # the frame's scale, no shear along rows, and the centre stays where it is.
    c = left_pts.mean(axis=0)
    e = 0.5
    xp, yp = _apply_h(h1, np.array([c[0] + e, c[0] - e, c[0], c[0]]), np.array([c[1], c[1], c[1] + e, c[1] - e]))
    jac = np.array([[xp[0] - xp[1], xp[2] - xp[3]], [yp[0] - yp[1], yp[2] - yp[3]]]) / (2 * e)
    # S = [[a, b], [0, d]] with S @ jac = [[1, 0], [*, *]] and d = 1 / jac[1, 1]
    a, b = np.linalg.solve(jac.T, np.array([1.0, 0.0]))
    d = 1.0 / jac[1, 1]
    s_lin = np.array([[a, b], [0.0, d]])
    cx, cy = _apply_h(h1, np.array([c[0]]), np.array([c[1]]))
    shift = c - s_lin @ np.array([cx[0], cy[0]])
    s_mat = np.array([[a, b, shift[0]], [0.0, d, shift[1]], [0.0, 0.0, 1.0]])
    hl = s_mat @ h1
    hr = s_mat @ h2
    # The field that bends the right rows onto the curves: in hr's frame, a match's height minus its left pixel's.
    lx, ly = _apply_h(hl, left_pts[:, 0], left_pts[:, 1])
    rx, ry = _apply_h(hr, right_pts[..., 0], right_pts[..., 1])
    # Every other node each way: the field is smooth, and the fit costs a quarter.
    nodes = np.zeros(known.shape, dtype=bool)
    nodes[::2, ::2] = True
    fit_sel = nodes[known]
    field = _Poly2.fit(rx[:, fit_sel].ravel(), ry[:, fit_sel].ravel(), (ry - ly[None])[:, fit_sel].ravel(),
                       _FIELD_DEGREE)
    row_err = np.abs(ry - ly[None] - field(rx, ry))
    # The window: the calibrated region's rectified bounding box, padded by the search and the patches.
    k_ref = n_k // 2
    s_nodes = rx - rx[k_ref][None]  # roughly s_k (hr's columns; refined below)
    reach = float(np.nanmax(np.abs(s_nodes))) + margin_px + 1.0
    pad_r = max(radius_px, refine_radius_px or 0)
    pad_x = int(math.ceil(reach)) + pad_r + _VW + 2
    pad_y = pad_r + 2
    x0 = int(math.floor(lx.min())) - pad_x
    y0 = int(math.floor(ly.min())) - pad_y
    width = int(math.ceil(lx.max())) + pad_x - x0 + 1
    height = int(math.ceil(ly.max())) + pad_y - y0 + 1
    wx, wy = np.meshgrid(np.arange(width, dtype=np.float64) + x0, np.arange(height, dtype=np.float64) + y0)
    inv_l = np.linalg.inv(hl)
    fu, fv = _apply_h(inv_l, wx, wy)
    left_map = np.stack([fu, fv], axis=-1)
    # Right rows: column x' of row y is where the match of left pixel (x', y) lies at z_ref, in hr's columns ...
    ref = _sample_grid(epi[k_ref], g, fu, fv)
    gx, _gy = _apply_h(hr, ref[..., 0], ref[..., 1])
    fin = np.isfinite(gx)
    # ... continued beyond the calibrated region by a smooth fit (only patches and the searches' margins read there)
    sub = np.zeros_like(fin)
    sub[::4, ::4] = True  # a smooth fit: every 16th pixel is plenty, and 16x faster
    ext = _Poly2.fit(wx[fin & sub], wy[fin & sub], gx[fin & sub], _EXTEND_DEGREE)
    gx = np.where(fin, gx, ext(wx, wy))
    gy = wy + field(gx, wy)
    inv_r = np.linalg.inv(hr)
    ru, rv = _apply_h(inv_r, gx, gy)
    right_map = np.stack([ru, rv], axis=-1)
    # Each window pixel's matches at the K distances, as rectified right columns: invert gx along its row.
    s_px = np.full((n_k, height, width), np.nan, dtype=np.float32)
    xs = np.arange(width, dtype=np.float64)
    err_rows = []
    for k in range(n_k):
        ck = _sample_grid(epi[k], g, fu, fv)
        kx, ky = _apply_h(hr, ck[..., 0], ck[..., 1])
        for y in range(height):
            row = gx[y]
            ok_row = np.isfinite(kx[y])
            if not ok_row.any():
                continue
            # gx along a row is monotonic (a rectified epipolar line); np.interp wants it increasing.
            if row[-1] < row[0]:
                col = np.interp(kx[y, ok_row], row[::-1], xs[::-1])
            else:
                col = np.interp(kx[y, ok_row], row, xs)
            s_px[k, y, ok_row] = (col - xs[ok_row]).astype(np.float32)
        # How far the match lies off its row (a diagnostic: every 4th pixel each way is plenty)
        err = ky[::4, ::4] - (wy[::4, ::4] + field(kx[::4, ::4], wy[::4, ::4]))
        err_rows.append(err[np.isfinite(err)])
    err_all = np.abs(np.concatenate(err_rows)) if err_rows else np.zeros(1)
    known_px = np.all(np.isfinite(s_px), axis=0)
    span = float(np.max((s_px.max(axis=0) - s_px.min(axis=0))[known_px])) if known_px.any() else 0.0
    if span + 2 * margin_px + 1 > MAX_CANDIDATES:
        raise ValueError(f"band {t.band!r}: the calibrated curves span up to {span:.1f} px; the rows matcher "
                         f"searches at most {MAX_CANDIDATES} columns, {MAX_CANDIDATES - 2 * margin_px - 1:.0f} px "
                         f"of curve with a {margin_px:g} px margin either side; use the curves matcher "
                         f"([depth] matcher = \"curves\") or a smaller margin")
    # Masked: the curve is known, and the patch and the whole search stay inside the window.
    s_lo = s_px.min(axis=0)  # NaN wherever a distance is missing: those pixels are not masked anyway
    s_hi = s_px.max(axis=0)
    with np.errstate(invalid="ignore"):
        cand_lo = xs[None, :] + s_lo - margin_px - radius_px
        cand_hi = xs[None, :] + s_hi + margin_px + radius_px + _VW
        mask = (known_px & (cand_lo >= 0) & (cand_hi <= width - 1)
                & (xs[None, :] >= radius_px) & (xs[None, :] < width - radius_px)
                & (np.arange(height)[:, None] >= radius_px) & (np.arange(height)[:, None] < height - radius_px))
    boxes = tuple((float(m[..., 0].min()) - 1, float(m[..., 0].max()) + 1,
                   float(m[..., 1].min()) - 1, float(m[..., 1].max()) + 1) for m in (left_map, right_map))
    left_map = left_map.astype(np.float32)
    right_map = right_map.astype(np.float32)
    return Rectification(
        read_boxes=boxes, frame_shape=(int(shape[0]), int(shape[1])),
        origin=(x0, y0), left_map=left_map, right_map=right_map,
        s_px=s_px, mask=mask, h_left=hl,
        row_error_px={"p50": float(np.percentile(err_all, 50)), "p99": float(np.percentile(err_all, 99)),
                      "max": float(err_all.max()), "field_fit_p99": float(np.percentile(row_err, 99))},
    )


def remap(channel: NDArray[np.float32], rect_map: NDArray[np.float32], out: NDArray[np.float32] | None = None
          ) -> NDArray[np.float32]:
    """A rectified half: ``channel`` sampled bilinearly at ``rect_map`` ((H, W, 2) float32), into ``out``.

    Float maps, not ``cv2.convertMaps``' fixed-point ones: those were slower
    here (0.34 against 0.21 ms for 60,000 pixels) and round positions to 1/32 px.
    """
    if out is None:
        return cv2.remap(channel, rect_map, None, cv2.INTER_LINEAR, borderMode=cv2.BORDER_REPLICATE)
    return cv2.remap(channel, rect_map, None, cv2.INTER_LINEAR, dst=out, borderMode=cv2.BORDER_REPLICATE)


#: flatten_illumination's local mean is blurred by a Gaussian of this many blocks (sigma).
LOCAL_MEAN_BLUR_BLOCKS = 1.5


def flatten_illumination(img: NDArray[np.float32], block_px: int, out: NDArray[np.float32] | None = None
                         ) -> NDArray[np.float32]:
    """``img`` divided by its local mean, into ``out`` (may be ``img``).

    The local mean is ``img`` reduced to one pixel per ``block_px`` (a power
    of two: that many halvings of ``cv2.pyrDown``), blurred by a Gaussian of
    :data:`LOCAL_MEAN_BLUR_BLOCKS` blocks and resized back bilinearly: a
    smooth field that follows each half's vignetting and the prism's
    transmission, which differ between the halves. ZNCC cancels a gain and an
    offset per patch, not a gain that changes across it; divided by its own
    local mean, each half has the same (unit) gain everywhere, whatever its
    optics did. Why it matters (scripts/bench_accuracy.py, rows matcher, both
    rigs): weak texture under a brightness ratio that drifts across the
    patch was put 1.3 % too far (fused median, signed), and the larger
    refinement patch made it worse. The pyramid costs a quarter of an
    ``INTER_AREA`` reduction at these sizes (0.1 against 0.34 ms for
    728 x 357 px). Local means below 1e-3 of the brightest one (the dark band
    between the halves) are raised to it, so nothing is divided by ~0.
    """
    levels = int(block_px).bit_length() - 1
    if img.ndim != 2 or block_px < 2 or block_px != 1 << levels:
        raise ValueError(f"flatten_illumination needs a 2-D image and block_px a power of two >= 2, got shape "
                         f"{img.shape} and {block_px}")
    height, width = img.shape
    small = img
    for _ in range(levels):
        if min(small.shape) < 2:
            break
        small = cv2.pyrDown(small)
    small = cv2.GaussianBlur(small, (0, 0), LOCAL_MEAN_BLUR_BLOCKS)
    np.maximum(small, np.float32(1e-3 * max(float(small.max()), 1e-30)), out=small)
    mean = cv2.resize(small, (width, height), dst=scratch("local_mean", (height, width), np.float32),
                      interpolation=cv2.INTER_LINEAR)
    if out is None:
        out = np.empty_like(img)
    return cv2.divide(img, mean, dst=out)


@_nb.njit(_nt.void(_nt.Array(_nt.float32, 2, "C", readonly=True), _nt.float64[:, :, ::1]), cache=True, nogil=True)
def _integrals_kernel(img, out):  # pragma: no cover - compiled
    height, width = img.shape
    for q in range(3):
        for x in range(width + 1):
            out[q, 0, x] = 0.0
    for y in range(height):
        s = 0.0
        sq = 0.0
        sp = 0.0
        out[0, y + 1, 0] = 0.0
        out[1, y + 1, 0] = 0.0
        out[2, y + 1, 0] = 0.0
        for x in range(width):
            a = np.float64(img[y, x])
            if x + 1 < width:
                p = a * np.float64(img[y, x + 1])
            elif x > 0:
                p = np.float64(img[y, x - 1]) * a  # the last column repeats the one before
            else:
                p = 0.0
            s += a
            sq += a * a
            sp += p
            out[0, y + 1, x + 1] = out[0, y, x + 1] + s
            out[1, y + 1, x + 1] = out[1, y, x + 1] + sq
            out[2, y + 1, x + 1] = out[2, y, x + 1] + sp


def integrals(img: NDArray[np.float32], out: NDArray[np.float64] | None = None) -> NDArray[np.float64]:
    """(3, H+1, W+1) integral images of ``img``, ``img**2`` and ``img[:, x] * img[:, x+1]`` (float64).

    ``out[q, y, x]`` sums rows < y and columns < x. The product's last column
    (no right neighbour) repeats the one before. The numpy twin is
    :func:`integrals_numpy`. ``out``: a buffer to fill (e.g. :func:`scratch`).
    """
    img = np.ascontiguousarray(img, dtype=np.float32)
    if img.flags.writeable:
        img = img.view()
        img.flags.writeable = False
    want = (3, img.shape[0] + 1, img.shape[1] + 1)
    if out is None:
        out = np.empty(want)
    elif out.shape != want:  # the kernel writes unchecked
        raise ValueError(f"integrals of a {img.shape} image need out of shape {want}, got {out.shape}; "
                         f"ask scratch() for this shape")
    _integrals_kernel(img, out)
    return out


def integrals_numpy(img: NDArray[np.float32]) -> NDArray[np.float64]:
    """Plain-numpy twin of :func:`integrals`."""
    a = np.asarray(img, dtype=np.float64)
    prod = np.empty_like(a)
    prod[:, :-1] = a[:, :-1] * a[:, 1:]
    prod[:, -1] = prod[:, -2] if a.shape[1] > 1 else 0.0
    out = np.zeros((3, a.shape[0] + 1, a.shape[1] + 1))
    for q, v in enumerate((a, a * a, prod)):
        out[q, 1:, 1:] = v.cumsum(axis=0).cumsum(axis=1)
    return out


@_nb.njit(cache=True, nogil=True, inline="always")
def _is_flat(v, s, n_pix):  # pragma: no cover - compiled
    """Whether a patch of ``n_pix`` pixels, sum ``s`` and ``v`` = sum of squared deviations, is flat.

    The source patch's test of _row_search_kernel (std <= FLAT_REL_STD |mean| + FLAT_ABS_STD), and at
    least the absolute floor 1e-12 per pixel. Relative, because ``v`` comes from float64 integral
    images, whose box differences lose ~eps times the integral's value to cancellation: a flat patch
    near the far corner of a bright 1100 x 1200 window has ``v`` ~ 1e-10, not 0, and with an absolute
    floor alone its 1 / norm was ~6e4 and its ZNCCs anything (7.6 was accepted as a match).
    """
    lim = FLAT_REL_STD * abs(s) / n_pix + FLAT_ABS_STD
    return v <= max(1e-12 * n_pix, n_pix * lim * lim)


@_nb.njit(_nt.void(_nt.Array(_nt.float64, 3, "C", readonly=True), _nt.int64, _nt.float32[:, ::1]),
          cache=True, nogil=True, error_model="numpy")
def _inv_norm_kernel(integ, r, out):  # pragma: no cover - compiled
    """``out[y, x]`` = 1 / ||patch - mean|| of the (2r+1)^2 window centred on (x, y); 0 where flat (_is_flat) or
    cut off."""
    height, width = out.shape
    n_pix = (2 * r + 1) * (2 * r + 1)
    inv_n = 1.0 / n_pix
    tiny = 1e-12 * n_pix
    out[:, :] = 0.0
    for y in range(r, height - r):
        # Branch-free over the row so that LLVM vectorises it: four shifted row reads per quantity.
        s_hi = integ[0, y + r + 1]
        s_lo = integ[0, y - r]
        q_hi = integ[1, y + r + 1]
        q_lo = integ[1, y - r]
        for x in range(r, width - r):
            s = s_hi[x + r + 1] - s_lo[x + r + 1] - s_hi[x - r] + s_lo[x - r]
            q = q_hi[x + r + 1] - q_lo[x + r + 1] - q_hi[x - r] + q_lo[x - r]
            v = q - s * s * inv_n
            flat = _is_flat(v, s, n_pix)
            out[y, x] = np.float32(0.0 if flat else 1.0) / np.float32(math.sqrt(max(v, tiny)))


def inv_norms(integ: NDArray[np.float64], radius_px: int, out: NDArray[np.float32] | None = None
              ) -> NDArray[np.float32]:
    """(H, W) per window centre, 1 / ||patch - mean|| from :func:`integrals` (0: not inside, or flat: std at most
    ``FLAT_REL_STD`` times the mean, as the source patches' test)."""
    integ = np.ascontiguousarray(integ, dtype=np.float64)
    if integ.flags.writeable:
        integ = integ.view()
        integ.flags.writeable = False
    # The kernel indexes unchecked: the integrals must have their three planes, and out the image's shape.
    if integ.ndim != 3 or integ.shape[0] != 3:
        raise ValueError(f"inv_norms needs integrals() of an (H, W) image, shape (3, H + 1, W + 1), got {integ.shape}")
    want = (integ.shape[1] - 1, integ.shape[2] - 1)
    if out is None:
        out = np.empty(want, dtype=np.float32)
    elif out.shape != want:
        raise ValueError(f"inv_norms of integrals {integ.shape} need out of shape {want}, got {out.shape}; "
                         f"ask scratch() for this shape")
    _inv_norm_kernel(integ, int(radius_px), out)
    return out


# One row of candidates, two accumulator sets (see prismdepth.match._make_corr_block's tap_row_sets), the
# source patch read in place from the source half (strided_patch)
_row_corr_1, _row_corr_2, _row_corr_3, _row_corr_4 = (_make_corr_block(1, n, tap_row_sets=2, strided_patch=True)
                                                      for n in (1, 2, 3, 4))
_row_corr_1_sets4 = _make_corr_block(1, 1, tap_row_sets=4, strided_patch=True)


@_nb.njit(_nt.void(_nt.float32[::1], _nt.int64, _nt.int64, _nt.Array(_nt.float32, 1, "C", readonly=True), _nt.int64,
                   _nt.int64, _nt.float32, _nt.float32, _nt.int64, _nt.float32[::1], _nt.int64),
          cache=True, nogil=True)
def _row_corr(dl, dl_off, ldw, a, a_off, a_ld, a_mean, a_scale, size, out, n_vec):  # pragma: no cover - compiled
    """``8 n_vec`` (n_vec 1..4) correlations of one row with the unit patch of ``a`` at ``a_off`` (rows ``a_ld``
    apart): ``out[x] = a_scale * sum((a[patch] - a_mean) * dl[patch at column x])``."""
    if _PLAIN_CORR:
        for x in range(_VW * n_vec):
            s = np.float32(0.0)
            for dy in range(size):
                for dx in range(size):
                    s += (a[a_off + dy * a_ld + dx] - a_mean) * dl[dl_off + dy * ldw + dx + x]
            out[x] = s * a_scale
    elif n_vec == 4:
        _row_corr_4(dl, dl_off, ldw, a, a_off, a_ld, a_mean, a_scale, size, out, 0, 0)
    elif n_vec == 3:
        _row_corr_3(dl, dl_off, ldw, a, a_off, a_ld, a_mean, a_scale, size, out, 0, 0)
    elif n_vec == 2:
        _row_corr_2(dl, dl_off, ldw, a, a_off, a_ld, a_mean, a_scale, size, out, 0, 0)
    else:
        _row_corr_1(dl, dl_off, ldw, a, a_off, a_ld, a_mean, a_scale, size, out, 0, 0)


_F4_2D_RO = _nt.Array(_nt.float32, 2, "C", readonly=True)
_F8_3D_RO = _nt.Array(_nt.float64, 3, "C", readonly=True)
_F8_2D_RO = _nt.Array(_nt.float64, 2, "C", readonly=True)
_I8_2D_RO = _nt.Array(_nt.int64, 2, "C", readonly=True)
_F8_1D_RO = _nt.Array(_nt.float64, 1, "C", readonly=True)


@_nb.njit(cache=True, nogil=True, inline="always")
def _box(integ, q, x, y, r):  # pragma: no cover - compiled
    """Sum of quantity ``q`` of :func:`integrals` over the (2r+1)^2 window centred on (x, y)."""
    return (integ[q, y + r + 1, x + r + 1] - integ[q, y - r, x + r + 1]
            - integ[q, y + r + 1, x - r] + integ[q, y - r, x - r])


@_nb.njit(cache=True, nogil=True, inline="always")
def _frac_zncc(cw, j0, integ, xf, y, r, n_pix):  # pragma: no cover - compiled
    """ZNCC at the fractional column ``xf``: the patch blended linearly from columns x0 and x0 + 1.

    Linear in the patch, so the numerator blends the two integer
    correlations ``cw`` (column ``j0 + j`` at ``cw[j]``) and the variance the
    box sums of the two columns and of their product.
    """
    x0 = int(math.floor(xf))
    w = xf - x0
    # On a column exactly (w == 0) only that column: x0 + 1 may be past the search (an exact tie of
    # the first parabola puts a refinement sample on the last candidate), and its weight is 0 anyway.
    x1 = x0 + 1 if w > 0.0 else x0
    num = (1.0 - w) * cw[x0 - j0] + w * cw[x1 - j0]
    s = (1.0 - w) * _box(integ, 0, x0, y, r) + w * _box(integ, 0, x1, y, r)
    q = ((1.0 - w) * (1.0 - w) * _box(integ, 1, x0, y, r) + 2.0 * w * (1.0 - w) * _box(integ, 2, x0, y, r)
         + w * w * _box(integ, 1, x1, y, r))
    var = q - s * s / n_pix
    return 0.0 if _is_flat(var, s, n_pix) else num / math.sqrt(var)


@_nb.njit(cache=True, nogil=True, inline="always")
def _refine_step(cw, j0, integ, x, y, r, n_pix, fine):  # pragma: no cover - compiled
    """One parabola through the ZNCCs at ``x`` and ``fine`` px either side (see _frac_zncc's ``cw``, ``j0``).

    Returns the move to its vertex, px (within +-fine), and the best of the three samples.
    """
    g_m = _frac_zncc(cw, j0, integ, x - fine, y, r, n_pix)
    g_0 = _frac_zncc(cw, j0, integ, x, y, r, n_pix)
    g_p = _frac_zncc(cw, j0, integ, x + fine, y, r, n_pix)
    return _vertex(g_m, g_0, g_p, 1.0) * fine, max(g_m, g_0, g_p)


@_nb.njit(cache=True, nogil=True, inline="always")
def _patch_norm(src_integ, x, y, r):  # pragma: no cover - compiled
    """``(mean, 1 / norm)`` of the (2r+1)^2 patch of the source at (x, y), float32, from its integrals;
    ``(mean, 0)`` if it is flat. With them _row_corr correlates the zero-mean, unit-norm patch in place."""
    size = 2 * r + 1
    n_pix = size * size
    mean = _box(src_integ, 0, x, y, r) / n_pix
    var = max(_box(src_integ, 1, x, y, r) / n_pix - mean * mean, 0.0)
    if math.sqrt(var) <= FLAT_REL_STD * abs(mean) + FLAT_ABS_STD:
        return np.float32(mean), np.float32(0.0)
    return np.float32(mean), np.float32(1.0 / math.sqrt(var * n_pix))


@_nb.njit(
    _nt.void(_F4_2D_RO, _F8_3D_RO, _nt.float32[:, ::1], _F8_3D_RO, _F4_2D_RO, _I8_2D_RO, _F8_2D_RO, _F8_1D_RO,
             _nt.float64[::1], _nt.float32[::1], _nt.int8[::1], _nt.float64[::1]),
    cache=True, nogil=True,
)
def _row_search_kernel(src, src_integ, dst, integ, inv, pts, ranges, prm, out_x, out_score, out_reason,
                       out_curv):  # pragma: no cover - compiled
    """ZNCC search along one row per point; see row_search (its numpy twin is row_search_numpy).

    ``prm`` = (radius_px, margin_px, min_zncc, uniqueness, refine_px, refine_radius_px, refine_iterations,
    refine_max_shift_px);
    ``src_integ`` = integrals(src), ``integ`` = integrals(dst), ``inv`` = inv_norms(integ, r);
    ``pts`` (N, 2) integer (x, y) in src;
    ``ranges`` (N, 2) the curve's ends (x_lo, x_hi) in dst columns.
    """
    r = int(prm[0])
    margin = prm[1]
    min_zncc = prm[2]
    uniq = prm[3]
    fine = prm[4]
    rb = int(prm[5])
    n_iter = int(prm[6])
    max_shift = prm[7]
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
            out_reason[i] = 1  # MATCH_NAN
            continue
        if x < r or y < r or x + r >= width or y + r >= height:
            out_reason[i] = 2  # MATCH_SRC_OUTSIDE
            continue
        # --- the source patch's mean and norm: _row_corr correlates (a - mean) / ||a - mean||
        a_mean, a_scale = _patch_norm(src_integ, x, y, r)
        if a_scale == 0.0:
            out_reason[i] = 3  # MATCH_FLAT
            continue
        # --- the candidates: every integer column within margin of the curve
        j0 = int(math.ceil(c_lo - margin))
        j1 = int(math.floor(c_hi + margin))
        n_cand = j1 - j0 + 1
        if n_cand < 3:
            out_reason[i] = 5  # MATCH_OUT_OF_RANGE: any best of < 3 samples is at an end of the search
            continue
        if n_cand > MAX_CANDIDATES:
            out_reason[i] = 1  # MATCH_NAN: no usable span (build_rectification refuses longer ones)
            continue
        n_vec = (n_cand + _VW - 1) // _VW
        if j0 - r < 0 or j0 - r + _VW * n_vec + size - 1 > d_width or y - r < 0 or y + r >= dst.shape[0]:
            out_reason[i] = 4  # MATCH_DST_OUTSIDE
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
            out_reason[i] = 5  # MATCH_OUT_OF_RANGE: still rising at the end of the search
            continue
        if best < min_zncc:
            out_reason[i] = 6  # MATCH_LOW_SCORE
            continue
        if _second_peak(prof, all_valid, n_cand, j_best) > uniq * best:
            out_reason[i] = 7  # MATCH_AMBIGUOUS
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
            out_reason[i] = 5  # MATCH_OUT_OF_RANGE: the peak is in the margin
            continue
        out_x[i] = x_peak
        out_reason[i] = 0


#: Points per chunk of row_search (a chunk is one kernel call; threads share the chunks).
_CHUNK_PTS = 2048


def row_search(src: NDArray[np.float32], src_integ: NDArray[np.float64], dst: NDArray[np.float32],
               integ: NDArray[np.float64], pts_xy: NDArray[np.int64], ranges: NDArray[np.float64], params: MatchParams,
               margin_px: float | None = None, threads: int = 1, refine_radius_px: int | None = None,
               dst_inv: NDArray[np.float32] | None = None):
    """Match integer points of ``src`` along their row of ``dst`` by ZNCC, to sub-pixel precision.

    For point ``(x, y)`` the ``(2r+1)^2`` patch of ``src`` around it is
    compared with the patches of ``dst`` row ``y`` at every integer column
    within ``margin_px`` (default ``params.margin_px``) of ``ranges[i]`` =
    (x_lo, x_hi), the curve's ends. Then, as
    :func:`prismdepth.match.match_along_curves`: the best must not be at an
    end of the search, must reach ``min_zncc``, must beat every other local
    maximum by ``uniqueness``; a parabola through it and its neighbours, a
    second one through samples ``refine_px`` either side of the first vertex
    (columns blended linearly), and the peak must lie within [x_lo, x_hi].

    With ``refine_radius_px`` larger than ``params.radius_px`` a third stage
    places the match with the larger patch: its correlations at the eight
    columns around the second vertex, then parabolas through samples
    ``refine_px`` either side of the estimate, re-centred until a step is
    under :data:`REFINE_TOLERANCE_PX` (at most :data:`REFINE_ITERATIONS`
    times); kept if it settles within :data:`REFINE_MAX_SHIFT_PX` of the
    second vertex. Why: the search needs a patch small enough to be cheap at
    ~20 candidates and distinct on a curved surface, but a sub-pixel position
    from 13 x 13 pixels carries their noise and texture
    (scripts/bench_accuracy.py, halves flattened: 25 x 25 took the benchmark
    planes' fused medians from 0.28-0.53 % to 0.18-0.33 %). Where the larger
    patch does not fit (the window's edge) or is flat, the second vertex
    stands. Scores and curvatures are the search patch's either way.

    ``src_integ`` and ``integ`` are :func:`integrals` of ``src`` and ``dst``;
    ``dst_inv``, if given, is ``inv_norms(integ, params.radius_px)``, computed
    by the caller (e.g. beside the integrals, on another thread, into its
    :func:`scratch` buffer); else it is computed here. Returns ``(x, score, reason,
    curvature)``: the sub-pixel dst column (NaN where rejected), the best ZNCC
    sampled, the ``MATCH_*`` code and the integer profile's second
    difference at its best sample (per px^2).
    """
    r = params.radius_px
    margin = params.margin_px if margin_px is None else float(margin_px)
    # The kernel's refinement reads the correlations of the columns either side of its samples, unchecked:
    # they exist only while the samples stay within half a candidate (1 px here, whatever step_px says).
    if not 0 <= params.refine_px <= 0.5:
        raise ValueError(f"row_search needs refine_px in [0, 0.5] px (its candidates are 1 px apart), got "
                         f"{params.refine_px}; pass replace(params, refine_px=...) with at most 0.5")
    src = np.ascontiguousarray(src, dtype=np.float32)
    dst = np.ascontiguousarray(dst, dtype=np.float32)
    if src.flags.writeable:
        src = src.view()
        src.flags.writeable = False
    # dst stays writable-typed: the SIMD block's signature (shared with prismdepth.match) takes mutable arrays;
    # nothing writes to it.
    if not dst.flags.writeable:
        dst = dst.copy()
    pts_xy = np.ascontiguousarray(pts_xy, dtype=np.int64)
    ranges = np.ascontiguousarray(ranges, dtype=np.float64)
    integ = np.ascontiguousarray(integ, dtype=np.float64)
    src_integ = np.ascontiguousarray(src_integ, dtype=np.float64)
    n = pts_xy.shape[0]
    if pts_xy.shape != (n, 2) or ranges.shape != (n, 2):
        raise ValueError(f"row_search needs pts_xy and ranges of shape (N, 2), got {pts_xy.shape} and {ranges.shape}")
    for name, img, ii in (("src_integ", src, src_integ), ("integ", dst, integ)):
        if ii.shape != (3, img.shape[0] + 1, img.shape[1] + 1):
            want = (3, img.shape[0] + 1, img.shape[1] + 1)
            raise ValueError(f"{name} must be integrals() of its image, shape {want}, got {ii.shape}")
    if dst_inv is None:
        inv = inv_norms(integ, r)
    elif dst_inv.shape != dst.shape or dst_inv.dtype != np.float32 or not dst_inv.flags.c_contiguous:
        raise ValueError(f"dst_inv must be inv_norms() of dst's integrals: C-contiguous float32 of shape {dst.shape}, "
                         f"got {dst_inv.dtype} of shape {dst_inv.shape}"
                         f"{'' if dst_inv.flags.c_contiguous else ', not C-contiguous'}")
    else:
        inv = dst_inv
    inv = inv.view()
    inv.flags.writeable = False
    rb = r if refine_radius_px is None else int(refine_radius_px)
    if not 1 <= rb <= MAX_REFINE_RADIUS_PX:
        raise ValueError(f"row_search needs refine_radius_px in [1, {MAX_REFINE_RADIUS_PX}], got {refine_radius_px}")
    prm = np.array([r, margin, params.min_zncc, params.uniqueness, params.refine_px, rb, REFINE_ITERATIONS,
                    REFINE_MAX_SHIFT_PX], dtype=np.float64)
    # Read-only views (the kernel's signature): never the caller's arrays themselves, which may be
    # buffers it fills again next frame.
    pts_xy, ranges, integ, src_integ, prm = (a.view() for a in (pts_xy, ranges, integ, src_integ, prm))
    for a in (pts_xy, ranges, integ, src_integ, prm):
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
        _row_search_kernel(src, src_integ, dst, integ, inv, pts_xy[lo:hi], ranges[lo:hi], prm, out_x[lo:hi],
                           score[lo:hi], reason[lo:hi], curv[lo:hi])

    _share(run, n_chunks, threads)
    return out_x, score, reason, curv


# ---------------------------------------------------------------------------
# Around the searches: each point's span before, its match on its calibrated curve in the frame after.
# One kernel each, not a dozen numpy passes: those held the GIL ~3.5 ms a band frame, and the other
# worker waited for it (tests/reference.py has the numpy twins).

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


@_nb.njit(_nt.void(_I8_2D_RO, _F8_1D_RO, _F8_2D_RO, _F8_2D_RO, _F8_1D_RO, _F8_4D_RO, _F8_1D_RO,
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
        fu = (u - grid[0]) / grid[2]
        fv = (v - grid[1]) / grid[2]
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
    grid_f8 = _readonly([grid.u0, grid.v0, grid.step], np.float64)
    _frame_matches_kernel(_readonly(pts_xy, np.int64), _readonly(x_match, np.float64), _readonly(s_k, np.float64),
                          h_inv, origin, _readonly(epi, np.float64), grid_f8, out_uv, out_t, out_match)
    return out_uv, out_t, out_match


def row_search_numpy(src, dst, pts_xy, ranges, params: MatchParams, margin_px: float | None = None,
                     refine_radius_px: int | None = None):
    """Plain-numpy twin of :func:`row_search`: every patch sampled and correlated directly (slow).

    It does not model the kernel's SIMD overrun: within 8 px of ``dst``'s right
    edge the kernel reports ``MATCH_DST_OUTSIDE`` where this one matches (the
    rectification's mask keeps points away from there).
    """
    r = params.radius_px
    rb = r if refine_radius_px is None else int(refine_radius_px)
    margin = params.margin_px if margin_px is None else float(margin_px)
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    n = len(pts_xy)
    out_x = np.full(n, np.nan)
    score = np.full(n, np.nan, dtype=np.float32)
    reason = np.zeros(n, dtype=np.int8)
    curv = np.full(n, np.nan)

    def zncc(a, p):
        a = a - a.mean()
        b = p - p.mean()
        bb = (b * b).sum()
        lim = FLAT_REL_STD * abs(p.mean()) + FLAT_ABS_STD  # the kernel's _is_flat
        if bb <= max(1e-12 * b.size, b.size * lim * lim):
            return 0.0
        return float((a * b).sum() / np.sqrt((a * a).sum() * bb))

    def patch_at(xf, y, r=r):
        x0 = int(math.floor(xf))
        w = xf - x0
        p0 = dst[y - r:y + r + 1, x0 - r:x0 + r + 1]
        if w == 0.0:
            return p0
        return (1 - w) * p0 + w * dst[y - r:y + r + 1, x0 - r + 1:x0 + r + 2]

    def flat(a):
        return a.std() <= FLAT_REL_STD * abs(a.mean()) + FLAT_ABS_STD

    def refine_step(a, xc, y, rr, fine):  # the kernel's _refine_step
        g = [zncc(a, patch_at(xc + h * fine, y, rr)) for h in (-1, 0, 1)]
        c2 = g[0] - 2 * g[1] + g[2]
        return (float(np.clip(0.5 * (g[0] - g[2]) / c2, -1, 1)) if c2 < 0 else 0.0) * fine, max(g)

    for i, ((x, y), (c_lo, c_hi)) in enumerate(zip(pts_xy, ranges)):
        if not np.isfinite(c_lo) or not np.isfinite(c_hi) or not c_hi > c_lo:
            reason[i] = MATCH_NAN
            continue
        if x < r or y < r or x + r >= src.shape[1] or y + r >= src.shape[0]:
            reason[i] = 2
            continue
        a = src[y - r:y + r + 1, x - r:x + r + 1]
        if flat(a):
            reason[i] = 3
            continue
        j0, j1 = int(math.ceil(c_lo - margin)), int(math.floor(c_hi + margin))
        if j1 - j0 + 1 < 3:
            reason[i] = MATCH_OUT_OF_RANGE
            continue
        if j0 - r < 0 or j1 + r >= dst.shape[1] or y + r >= dst.shape[0]:
            reason[i] = MATCH_DST_OUTSIDE
            continue
        prof = np.array([zncc(a, patch_at(float(cx), y)) for cx in range(j0, j1 + 1)])
        jb = int(np.argmax(prof))
        best = prof[jb]
        score[i] = best
        if jb in (0, len(prof) - 1):
            reason[i] = 5
            continue
        if best < params.min_zncc:
            reason[i] = 6
            continue
        peaks = [prof[j] for j in range(len(prof)) if j != jb and (j == 0 or prof[j] > prof[j - 1])
                 and (j == len(prof) - 1 or prof[j] >= prof[j + 1])]
        if peaks and max(peaks) > params.uniqueness * best:
            reason[i] = 7
            continue
        c = prof[jb - 1] - 2 * best + prof[jb + 1]
        curv[i] = c
        delta = float(np.clip(0.5 * (prof[jb - 1] - prof[jb + 1]) / c, -0.5, 0.5)) if c < 0 else 0.0
        xp = j0 + jb + delta
        fine = params.refine_px
        if fine > 0:
            step, g_best = refine_step(a, xp, y, r, fine)
            xp += step
            score[i] = max(best, g_best)
        k0 = int(math.floor(xp)) - 3  # the kernel's eight columns of the larger patch
        a_big = src[y - rb:y + rb + 1, x - rb:x + rb + 1]
        if (fine > 0 and rb > r and x - rb >= 0 and y - rb >= 0 and x + rb < src.shape[1] and y + rb < src.shape[0]
                and k0 - rb >= 0 and k0 + 8 + rb < dst.shape[1] and y + rb < dst.shape[0] and not flat(a_big)):
            x_big = xp
            for _ in range(REFINE_ITERATIONS):
                if x_big - fine < k0 or x_big + fine >= k0 + 7:
                    break
                step, _g_best = refine_step(a_big, x_big, y, rb, fine)
                x_big += step
                if abs(step) < REFINE_TOLERANCE_PX:
                    break
            if abs(x_big - xp) <= REFINE_MAX_SHIFT_PX:
                xp = x_big
        if xp < c_lo or xp > c_hi:
            reason[i] = 5
            continue
        out_x[i] = xp
        reason[i] = MATCH_OK
    return out_x, score, reason, curv
