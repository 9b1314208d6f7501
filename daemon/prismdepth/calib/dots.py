"""Dot detection on calibration frames: pure functions of arrays.

The board is black dots on white, lit by one LED. Across the board the light
falls off strongly (inverse square, cos^4 vignetting, the prism's Fresnel
losses near the TIR band), so a global threshold fails near the edges. The
image is first divided by a local estimate of the white level -- a grey-level
morphological closing, which fills dark features smaller than its kernel --
so dots are dark against ~1 everywhere; then thresholded at one half,
components filtered by size and shape, and each dot's centre taken as the
intensity-weighted centroid of its darkness (sub-pixel).

Paper section 3.5, steps 3-7 ("inverted and thresholded ... targets were
identified in the left and right half images").
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

__all__ = ["Dots", "find_split", "detect_dots"]

#: A blob whose hole covers this fraction of its filled area may be the reference dot.
HOLE_FRACTION_MIN, HOLE_FRACTION_MAX = 0.08, 0.6


@dataclass(frozen=True)
class Dots:
    """Dots found in one half of a frame (full-frame pixel coordinates).

    Attributes
    ----------
    uv_px : ndarray, shape (N, 2), float64
        Sub-pixel centres (u, v).
    area_px : ndarray, shape (N,), float64
        Area of each dot's thresholded blob.
    reference : int
        Index of the reference dot (the one with a white inner dot), -1 if none.
    hole_fraction : ndarray, shape (N,), float64
        Area of each blob's hole over its filled area: ~0.25 for the reference dot
        (a 5 mm inner dot in a 10 mm dot), 0 for the others.
    """

    uv_px: NDArray[np.float64]
    area_px: NDArray[np.float64]
    reference: int
    hole_fraction: NDArray[np.float64] | None = None

    @property
    def diameter_px(self) -> NDArray[np.float64]:
        """Diameter of a disc of each dot's (filled) area."""
        return np.sqrt(4.0 * self.area_px / np.pi)

    def reference_candidates(self) -> NDArray[np.int64]:
        """Indices of the dots that could be the reference dot, best (largest hole fraction) first."""
        if self.hole_fraction is None:
            return np.array([self.reference] if self.reference >= 0 else [], dtype=np.int64)
        hf = self.hole_fraction
        cand = np.flatnonzero((hf > HOLE_FRACTION_MIN) & (hf < HOLE_FRACTION_MAX))
        return cand[np.argsort(-hf[cand], kind="stable")]

    def __len__(self) -> int:
        return int(self.uv_px.shape[0])


def find_split(channel: NDArray, lit_fraction: float = 0.08) -> tuple[int, int, int]:
    """Columns of the dark TIR band between the two halves.

    Parameters
    ----------
    channel : ndarray, shape (H, W)
        One colour channel of a frame (any dtype).
    lit_fraction : float
        A column counts as dark when its mean is below this fraction of the
        brightest column's.

    Returns
    -------
    (first_dark, last_dark, split) : tuple of int
        The dark band's first and last column and its middle (the split: the
        left half is ``u < split``).

    Raises
    ------
    ValueError
        If no dark band crosses the middle half of the frame.
    """
    if channel.ndim != 2:
        raise ValueError(f"expected one channel (H, W), found shape {channel.shape}")
    profile = cv2.blur(channel.astype(np.float32), (1, 9)).mean(axis=0)
    w = profile.size
    smooth = np.convolve(profile, np.ones(5) / 5, mode="same")
    dark = smooth < lit_fraction * smooth.max()
    lo, hi = w // 4, 3 * w // 4
    centre = lo + int(np.argmin(smooth[lo:hi]))
    if not dark[centre]:
        raise ValueError(
            "found no dark TIR band in the middle of the frame (the darkest column there is at "
            f"{smooth[centre] / max(smooth.max(), 1e-9):.0%} of the brightest); is the prism in place "
            "and the frame lit by one LED?"
        )
    first = centre
    while first > 0 and dark[first - 1]:
        first -= 1
    last = centre
    while last < w - 1 and dark[last + 1]:
        last += 1
    return first, last, (first + last + 1) // 2


def white_level(channel: NDArray[np.float32], dot_px: float) -> NDArray[np.float32]:
    """Local white level: a closing that fills dots up to ``dot_px`` across, then a blur."""
    k = int(2 * np.ceil(1.6 * dot_px) + 1)
    kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (k, k))
    closed = cv2.morphologyEx(channel, cv2.MORPH_CLOSE, kernel)
    return cv2.blur(closed, (k // 2 | 1, k // 2 | 1))


def detect_dots(channel: NDArray, columns: tuple[int, int], max_dot_px: float,
                min_white: float = 0.12) -> Dots:
    """Find the board's dots in the columns ``[c0, c1)`` of one channel.

    Parameters
    ----------
    channel : ndarray, shape (H, W)
        The lit band's channel of a frame (several frames may be averaged first).
    columns : (int, int)
        The half to search: ``u`` in ``[c0, c1)``.
    max_dot_px : float
        Upper bound on a dot's diameter in pixels (at the nearest distance).
    min_white : float
        Pixels whose local white level is below this fraction of the half's
        99th percentile are ignored: outside the board, the TIR band, deep vignetting.
    """
    c0, c1 = columns
    img = channel[:, c0:c1].astype(np.float32)
    white = white_level(img, max_dot_px)
    ref_level = float(np.percentile(white, 99))
    valid = white > min_white * ref_level
    # Stay clear of the edge of the valid region and of the half's own borders
    # (the frame edge, the split): a dot cut by them has a false centre.
    bounded = valid.copy()
    bounded[[0, -1], :] = False
    bounded[:, [0, -1]] = False
    edge = cv2.erode(bounded.astype(np.uint8), np.ones((5, 5), np.uint8)) == 0
    norm = np.where(valid, img / np.maximum(white, 1e-6), 1.0).astype(np.float32)
    binary = ((norm < 0.5) & valid).astype(np.uint8)
    n, labels, stats, _ = cv2.connectedComponentsWithStats(binary, connectivity=8)
    if n <= 1:
        return Dots(np.zeros((0, 2)), np.zeros(0), -1, np.zeros(0))
    area = stats[1:, cv2.CC_STAT_AREA].astype(np.float64)
    bw = stats[1:, cv2.CC_STAT_WIDTH]
    bh = stats[1:, cv2.CC_STAT_HEIGHT]
    x0 = stats[1:, cv2.CC_STAT_LEFT]
    y0 = stats[1:, cv2.CC_STAT_TOP]
    fill = area / np.maximum(bw * bh, 1)
    aspect = np.maximum(bw, bh) / np.maximum(np.minimum(bw, bh), 1)
    # Holes: pixels enclosed by a component but not part of it (the reference's inner dot).
    holes = _hole_areas(binary, labels, n)
    filled_area = area + holes
    plausible = (filled_area >= 9) & (np.sqrt(filled_area * 4 / np.pi) <= 1.3 * max_dot_px) & (aspect < 2.5)
    typical = float(np.median(filled_area[plausible])) if plausible.any() else 0.0
    keep = (plausible & (filled_area > 0.35 * typical) & (filled_area < 2.5 * typical)
            & (fill > 0.45) & (fill < 0.95))
    touches = np.zeros(n - 1, dtype=bool)
    lab_edge = np.unique(labels[edge & (labels > 0)])
    touches[lab_edge - 1] = True
    keep &= ~touches
    idx = np.flatnonzero(keep)
    uv = np.zeros((idx.size, 2))
    darkness = np.clip(1.0 - norm, 0.0, 1.0)
    pad = 2
    h, w = img.shape
    for j, k in enumerate(idx):
        ys, ye = max(0, y0[k] - pad), min(h, y0[k] + bh[k] + pad)
        xs, xe = max(0, x0[k] - pad), min(w, x0[k] + bw[k] + pad)
        own = labels[ys:ye, xs:xe] == k + 1
        filled = _fill_holes(own)
        # The blob, its hole and a 2-px rim that holds the blurred edge.
        mask = cv2.dilate(filled.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        wgt = darkness[ys:ye, xs:xe] * mask
        if holes[k] > 0:
            # Inside the reference dot the inner white dot carries no darkness;
            # fill it so the weights stay symmetric about the centre.
            inner = filled & ~own
            wgt = np.where(inner, 1.0, wgt)
        vv, uu = np.mgrid[ys:ye, xs:xe]
        s = wgt.sum()
        uv[j] = (wgt * uu).sum() / s + c0, (wgt * vv).sum() / s
    hole_frac = holes[idx] / np.maximum(filled_area[idx], 1)
    candidates = np.flatnonzero((hole_frac > HOLE_FRACTION_MIN) & (hole_frac < HOLE_FRACTION_MAX))
    reference = int(candidates[np.argmax(hole_frac[candidates])]) if candidates.size else -1
    return Dots(uv, filled_area[idx], reference, hole_frac)


def _fill_holes(mask: NDArray[np.bool_]) -> NDArray[np.bool_]:
    """The mask with its enclosed holes filled (flood fill from the border)."""
    m = np.pad(mask.astype(np.uint8), 1)
    flood = m.copy()
    ff_mask = np.zeros((m.shape[0] + 2, m.shape[1] + 2), np.uint8)
    cv2.floodFill(flood, ff_mask, (0, 0), 1)
    outside = flood == 0  # not reached from the border and not part of the mask
    return (m.astype(bool) | outside)[1:-1, 1:-1]


def _hole_areas(binary: NDArray[np.uint8], labels: NDArray[np.int32], n: int) -> NDArray[np.float64]:
    """Area of the holes enclosed by each component (index k-1 for label k)."""
    inv = (binary == 0).astype(np.uint8)
    m, hole_labels, hole_stats, _ = cv2.connectedComponentsWithStats(inv, connectivity=4)
    areas = np.zeros(n - 1)
    h, w = binary.shape
    for j in range(1, m):
        x, y, bw, bh, a = hole_stats[j]
        if x == 0 or y == 0 or x + bw >= w or y + bh >= h:
            continue  # touches the border: background, not a hole
        if a > 0.5 * h * w:
            continue
        # The component that surrounds this hole: the label just left of its bbox.
        row = y + bh // 2
        lab = labels[row, max(0, x - 1)]
        if lab > 0:
            areas[lab - 1] += a
    return areas
