"""Rectification: both halves resampled so that every calibrated curve is a piece of one image row.

A scene point seen at ``(u, v)`` in the left half is seen in the right half
somewhere on a *curve*: the positions its match takes at the K calibrated
distances (the tables' ``epi``), piecewise linear in between. The curves are
short (8-9 px over 600-1200 mm) and nearly straight, and the curves of
neighbouring pixels run side by side: the halves are, to a fraction of a
pixel, two views of one epipolar geometry. This module resamples both halves
once per frame so that every curve becomes a piece of an image row, and the
search (:mod:`prismdepth.depth.match`) becomes the one of rectified stereo:
integer patches, integer candidates, box sums from integral images, one row
of correlations per point in SIMD registers.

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
   distance a surface looks the same size in both rectified halves, so one
   patch shape serves every point.

Each rectified left pixel keeps the rectified columns of its K calibrated
matches (``s_k``, px from its own column): the search covers their span plus a
margin. The result goes back through the pixel's own calibrated curve, so the
lookup stays model-free: the rectification only decides where the pixels of
the patches are sampled.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from functools import cached_property

import cv2
import numpy as np
from numpy.typing import NDArray

from ._threads import scratch
from .corr import _VW, MAX_CANDIDATES
from .lookup import _sample

__all__ = ["Rectification", "build_rectification", "remap", "flatten_illumination"]

#: Degree of the polynomial field that bends the rectified right rows onto the curves.
_FIELD_DEGREE = 5


#: Degree of the polynomial that continues the right rows' parametrisation beyond the calibrated region.
_EXTEND_DEGREE = 3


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
        raise ValueError(f"band {t.band!r}: the matcher needs curves of >= 2 calibrated distances, got {n_k}; "
                         f"calibrate at more distances")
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
                         f"recalibrate (check the calibration report's coverage)")
    ok, h1, h2 = cv2.stereoRectifyUncalibrated(p1, p2, f_mat, (shape[1], shape[0]))
    if not ok:
        raise ValueError(f"band {t.band!r}: cv2.stereoRectifyUncalibrated failed on the calibrated curves; "
                         f"recalibrate (check the calibration report's coverage)")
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
        raise ValueError(f"band {t.band!r}: the calibrated curves span up to {span:.1f} px; the matcher "
                         f"searches at most {MAX_CANDIDATES} columns, {MAX_CANDIDATES - 2 * margin_px - 1:.0f} px "
                         f"of curve with a {margin_px:g} px margin either side; use a smaller [depth] margin_px, or "
                         f"calibrate over a narrower range of distances")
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
    optics did. Why it matters (scripts/bench_accuracy.py, both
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

