"""Plain-numpy twins of the numba kernels, for tests: clarity first, loops are fine.

Each twin states the same definition as its kernel in the most direct form,
in float64, so that a disagreement points at the kernel (stumpy's
``tests/naive.py`` plays this part there).
"""

from __future__ import annotations

import math
import warnings

import numpy as np


# ---------------------------------------------------------------------------
# prismdepth.match


def select_points_reference(score, mask, cell_px, min_score):
    """Twin of :func:`prismdepth.match.select_points`: (N, 2) int32 ``(u, v)``, blocks in raster order."""
    score = np.asarray(score, dtype=np.float32)
    mask = np.asarray(mask, dtype=bool)
    height, width = score.shape
    out = []
    for by in range(0, height, cell_px):
        for bx in range(0, width, cell_px):
            block = score[by:by + cell_px, bx:bx + cell_px].astype(np.float64)
            inside = mask[by:by + cell_px, bx:bx + cell_px] & ~np.isnan(block)
            if not inside.any():
                continue
            candidates = np.where(inside, block, -np.inf)
            row, col = np.unravel_index(np.argmax(candidates), block.shape)  # first maximum in raster order
            if candidates[row, col] >= min_score:
                out.append((bx + col, by + row))
    return np.array(out, dtype=np.int32).reshape(-1, 2)


def _patch_inside_reference(img, u, v, r):
    height, width = img.shape
    return u - r >= 0 and v - r >= 0 and u + r <= width - 1 and v + r <= height - 1


def _bilinear_patch_reference(img, u, v, r):
    """The (2r+1, 2r+1) patch of ``img`` centred on (u, v), bilinear, float64."""
    height, width = img.shape
    x0, y0 = math.floor(u), math.floor(v)
    # On the last column/row the tap pair before it is used (weight 1 on the last pixel).
    if x0 + r >= width - 1:
        x0 -= 1
    if y0 + r >= height - 1:
        y0 -= 1
    fx, fy = u - x0, v - y0
    rows = np.arange(y0 - r, y0 + r + 1)[:, None]
    cols = np.arange(x0 - r, x0 + r + 1)[None, :]
    img = img.astype(np.float64)
    return ((1 - fy) * ((1 - fx) * img[rows, cols] + fx * img[rows, cols + 1])
            + fy * ((1 - fx) * img[rows + 1, cols] + fx * img[rows + 1, cols + 1]))


def warped_patch_reference(img, u, v, r, affine):
    """The (2r+1, 2r+1) patch of ``img`` sampled bilinearly at (u, v) + A (dx, dy), float64; None if it leaves ``img``.

    Twin of the warped branch of ``prismdepth.match._source_patch`` (before
    normalisation): ``A = [[a0, a1], [a2, a3]]`` maps the patch offsets
    (dx, dy) in [-r, r]^2 to ``img``; the parallelogram's corners must lie
    at least ``_SRC_EDGE_PX`` inside the image's last column and row.
    """
    from prismdepth.match import _SRC_EDGE_PX

    a0, a1, a2, a3 = (float(x) for x in affine)
    height, width = img.shape
    ext_u, ext_v = r * (abs(a0) + abs(a1)), r * (abs(a2) + abs(a3))
    if not (u - ext_u >= _SRC_EDGE_PX and v - ext_v >= _SRC_EDGE_PX and u + ext_u < width - 1 - _SRC_EDGE_PX
            and v + ext_v < height - 1 - _SRC_EDGE_PX):
        return None
    oy, ox = np.mgrid[-r:r + 1, -r:r + 1].astype(np.float64)
    su = u + a0 * ox + a1 * oy
    sv = v + a2 * ox + a3 * oy
    x0, y0 = np.floor(su).astype(int), np.floor(sv).astype(int)
    fx, fy = su - x0, sv - y0
    img = img.astype(np.float64)
    return ((1 - fy) * ((1 - fx) * img[y0, x0] + fx * img[y0, x0 + 1])
            + fy * ((1 - fx) * img[y0 + 1, x0] + fx * img[y0 + 1, x0 + 1]))


def _is_flat_reference(patch):
    from prismdepth.match import FLAT_ABS_STD, FLAT_REL_STD

    return patch.std() <= FLAT_REL_STD * abs(patch.mean()) + FLAT_ABS_STD


def _zncc_reference(a, b):
    a = a - a.mean()
    b = b - b.mean()
    return float((a * b).sum() / math.sqrt((a * a).sum() * (b * b).sum()))


def _curve_point_reference(curve, s):
    """(u, v, t) at arc length ``s`` along the polyline ``curve`` (K, 2), extended along its end segments."""
    seg = np.hypot(*np.diff(curve, axis=0).T)  # (K-1,)
    cum = np.concatenate([[0.0], np.cumsum(seg)])
    n_seg = len(seg)
    if s < 0:
        k = int(np.flatnonzero(seg > 0)[0])
        return (*(curve[0] + s * (curve[k + 1] - curve[k]) / seg[k]), s / seg[k])
    if s > cum[-1]:
        k = int(np.flatnonzero(seg > 0)[-1])
        f = (s - cum[-1]) / seg[k]
        return (*(curve[-1] + f * (curve[k + 1] - curve[k])), n_seg + f)
    k = min(int(np.searchsorted(cum[1:], s, side="left")), n_seg - 1)  # first k with s <= cum[k+1]
    f = min((s - cum[k]) / seg[k], 1.0) if seg[k] > 0 else 0.0
    return (*(curve[k] + f * (curve[k + 1] - curve[k])), k + f)


def zncc_along_curve_reference(src, dst, pt_uv, curve_uv, params, affine=None):
    """Twin of :func:`prismdepth.match.match_along_curves` for ONE point.

    ``affine`` (4,) is the point's row of ``src_affine`` (None: a square
    patch). Returns ``(u, v, t, score, ok)`` as the kernel fills them (NaN
    where the kernel leaves NaN), and the profile's curvature at its best sample (per px^2 of arc length;
    NaN for a point rejected before the sub-pixel stage).
    """
    r = params.radius_px
    nan = (math.nan, math.nan, math.nan, math.nan, False, math.nan)
    pt_uv = np.asarray(pt_uv, dtype=np.float64)
    curve = np.asarray(curve_uv, dtype=np.float64)
    if np.isnan(pt_uv).any() or np.isnan(curve).any():
        return nan
    total = float(np.hypot(*np.diff(curve, axis=0).T).sum())
    if not total > 0:
        return nan
    if affine is not None and tuple(affine) != (1.0, 0.0, 0.0, 1.0):
        a = warped_patch_reference(src, *pt_uv, r, affine)
        if a is None:
            return nan
    else:
        if not _patch_inside_reference(src, *pt_uv, r):
            return nan
        a = _bilinear_patch_reference(src, *pt_uv, r)
    if _is_flat_reference(a):
        return nan

    def zncc_at(u, v):
        b = _bilinear_patch_reference(dst, u, v, r)
        return 0.0 if _is_flat_reference(b) else _zncc_reference(a, b)

    # Candidates every step of arc length, centred on the curve, reaching margin beyond both ends.
    n_cand = math.floor((total + 2 * params.margin_px) / params.step_px + 1e-9) + 1
    s_cand = 0.5 * (total - (n_cand - 1) * params.step_px) + params.step_px * np.arange(n_cand)
    scores = np.full(n_cand, np.nan)
    for j, s in enumerate(s_cand):
        u, v, _ = _curve_point_reference(curve, s)
        if _patch_inside_reference(dst, u, v, r):
            scores[j] = zncc_at(u, v)
    valid = ~np.isnan(scores)
    if not valid.any():
        return nan
    j = int(np.argmax(np.where(valid, scores, -np.inf)))
    best = scores[j]
    rejected = (math.nan, math.nan, math.nan, best, False, math.nan)
    if j == 0 or j == n_cand - 1:
        return rejected  # still rising at the end of the search
    if not (valid[j - 1] and valid[j + 1]):
        return rejected
    if best < params.min_zncc:
        return rejected
    # Uniqueness: any other local maximum of the valid profile.
    for i in range(n_cand):
        if i == j or not valid[i]:
            continue
        left_ok = i == 0 or not valid[i - 1] or scores[i] > scores[i - 1]
        right_ok = i == n_cand - 1 or not valid[i + 1] or scores[i] >= scores[i + 1]
        if left_ok and right_ok and scores[i] > params.uniqueness * best:
            return rejected

    def vertex(f_m, f_0, f_p):
        curv = f_m - 2 * f_0 + f_p
        return 0.5 * (f_m - f_p) / curv if curv < 0 else 0.0

    s_peak = s_cand[j] + float(np.clip(vertex(scores[j - 1], best, scores[j + 1]), -0.5, 0.5)) * params.step_px
    curvature = (scores[j - 1] - 2 * best + scores[j + 1]) / params.step_px**2
    rejected = (math.nan, math.nan, math.nan, best, False, curvature)
    score = best
    h = params.refine_px
    if h > 0:
        fine = [_curve_point_reference(curve, s_peak + d)[:2] for d in (-h, 0.0, h)]
        if not all(_patch_inside_reference(dst, u, v, r) for u, v in fine):
            return rejected
        g = [zncc_at(u, v) for u, v in fine]
        s_peak += float(np.clip(vertex(*g), -1.0, 1.0)) * h
        score = max(best, *g)
    if not 0 <= s_peak <= total:
        return (math.nan, math.nan, math.nan, score, False, curvature)  # the peak is in the margin
    u, v, t = _curve_point_reference(curve, s_peak)
    return u, v, float(np.clip(t, 0, len(curve) - 1)), score, True, curvature


def box_sums_reference(img, x_org, y_org, size, shape):
    """Twin of ``prismdepth.match._box_kernel``: (Hb, Wb, 6) float64 window sums, top-left at (x_org + x, y_org + y).

    The six sums, over the window's pixels q: D, D^2, D(q) D(q+ex), D(q) D(q+ey),
    D(q) D(q+ex+ey), D(q+ex) D(q+ey); pixels outside the image are 0.
    """
    height, width = img.shape
    hb, wb = shape
    pad = np.zeros((height + 2 * size + 2, width + 2 * size + 2))
    o = size  # image pixel (y, x) sits at pad[y + o, x + o]
    pad[o:o + height, o:o + width] = img
    out = np.zeros((hb, wb, 6))
    for y in range(hb):
        for x in range(wb):
            ys, xs = y_org + y + o, x_org + x + o
            d = pad[ys:ys + size, xs:xs + size]
            dr = pad[ys:ys + size, xs + 1:xs + size + 1]
            dd = pad[ys + 1:ys + size + 1, xs:xs + size]
            ddr = pad[ys + 1:ys + size + 1, xs + 1:xs + size + 1]
            out[y, x] = [d.sum(), (d * d).sum(), (d * dr).sum(), (d * dd).sum(), (d * ddr).sum(), (dr * dd).sum()]
    return out


def corr_rows_reference(dl, dl_off, ldw, a, size, n_rows, width):
    """Twin of ``prismdepth.match._corr_rows``: (n_rows, width) correlations of the size x size taps ``a``."""
    out = np.zeros((n_rows, width))
    taps = np.asarray(a, dtype=np.float64).reshape(size, size)
    for rr in range(n_rows):
        for x in range(width):
            rows = [dl[dl_off + (rr + dy) * ldw + x:dl_off + (rr + dy) * ldw + x + size] for dy in range(size)]
            out[rr, x] = (taps * np.asarray(rows, dtype=np.float64)).sum()
    return out


# ---------------------------------------------------------------------------
# prismdepth.fuse: the neighbour searches (the Python loops the kernels replaced)


def _grid_index_reference(xy, cell):
    buckets: dict[tuple[int, int], list[int]] = {}
    for i, (a, b) in enumerate(np.floor(xy / cell).astype(np.int64)):
        buckets.setdefault((int(a), int(b)), []).append(i)
    return buckets


def _neighbours_reference(buckets, xy_all, p, radius):
    a, b = (int(x) for x in np.floor(p / radius))
    cand = [j for da in (-1, 0, 1) for db in (-1, 0, 1) for j in buckets.get((a + da, b + db), ())]
    if not cand:
        return np.zeros(0, dtype=np.int64)
    cand = np.asarray(cand)
    d = np.hypot(*(xy_all[cand] - p).T)
    return cand[d <= radius]


def depth_at_reference(band, xy, radius):
    """Depth of ``band``'s surface at each (X, Y): a local plane fit, NaN where it has no point near; and its sigma."""
    out = np.full(xy.shape[0], np.nan)
    out_sig = np.full(xy.shape[0], np.nan)
    used = np.zeros(len(band), dtype=bool)
    if len(band) == 0:
        return out, out_sig, used
    pxy = band.xyz_mm[:, :2]
    pz = band.xyz_mm[:, 2]
    psig = band.sigmas_mm()
    buckets = _grid_index_reference(pxy, radius)
    for i, p in enumerate(xy):
        nb = _neighbours_reference(buckets, pxy, p, radius)
        if nb.size == 0:
            continue
        used[nb] = True
        if nb.size >= 3:
            a = np.column_stack([np.ones(nb.size), pxy[nb] - p])
            coef, _, rank, _ = np.linalg.lstsq(a, pz[nb], rcond=None)
            if rank == 3:
                # A robust guard: the plane must not leave the neighbours' range (edges, outliers).
                if pz[nb].min() - 1e-6 <= coef[0] <= pz[nb].max() + 1e-6:
                    out[i] = coef[0]
                    out_sig[i] = psig[nb].mean()
                    continue
        nearest = nb[np.argmin(np.hypot(*(pxy[nb] - p).T))]
        out[i] = pz[nearest]
        out_sig[i] = psig[nearest]
    return out, out_sig, used


def near_any_reference(xy, ref, radius):
    near = np.zeros(xy.shape[0], dtype=bool)
    if ref.shape[0] == 0:
        return near
    buckets = _grid_index_reference(ref, radius)
    for i, p in enumerate(xy):
        near[i] = _neighbours_reference(buckets, ref, p, radius).size > 0
    return near


def median_spacing_reference(xy, sample=1024):
    """Median distance from every k-th point (k = ceil(N / sample)) to its nearest neighbour (0 for fewer
    than 2 points)."""
    if xy.shape[0] < 2:
        return 0.0
    span = np.ptp(xy, axis=0)
    cell = max(float(np.sqrt(span[0] * span[1] / xy.shape[0])), 1e-3) if np.all(span > 0) else 1.0
    buckets = _grid_index_reference(xy, cell)
    step = max(1, -(-xy.shape[0] // sample))
    nearest = np.full(xy.shape[0], np.inf)
    for i, p in enumerate(xy):
        if i % step:
            nearest[i] = np.nan  # not sampled
            continue
        a, b = (int(x) for x in np.floor(p / cell))
        for ring in (1, 2, 3):
            cand = [j for da in range(-ring, ring + 1) for db in range(-ring, ring + 1)
                    for j in buckets.get((a + da, b + db), ()) if j != i]
            if cand:
                nearest[i] = float(np.min(np.hypot(*(xy[cand] - p).T)))
                break
    finite = nearest[np.isfinite(nearest)]
    return float(np.median(finite)) if finite.size else 0.0


# ---------------------------------------------------------------------------
# prismdepth.edges: the depth-edge guard's neighbour count, every pair (no cells)


def edge_conflicts_reference(q_uv, q_z, ref_uv, ref_z, radius, tol_rel):
    """Twin of :func:`prismdepth.edges.edge_conflicts`: per query, the references within ``radius`` (px)
    whose depth differs from the query's by more than ``tol_rel * |z|``; non-finite positions have no
    neighbours, NaN depths never count."""
    q_uv = np.asarray(q_uv, dtype=np.float64).reshape(-1, 2)
    q_z = np.asarray(q_z, dtype=np.float64).ravel()
    ref_uv = np.asarray(ref_uv, dtype=np.float64).reshape(-1, 2)
    ref_z = np.asarray(ref_z, dtype=np.float64).ravel()
    placed = np.all(np.isfinite(ref_uv), axis=1)
    ref_uv, ref_z = ref_uv[placed], ref_z[placed]
    out = np.zeros(q_uv.shape[0], dtype=np.int64)
    for i in range(q_uv.shape[0]):
        if not np.all(np.isfinite(q_uv[i])):
            continue
        du = ref_uv[:, 0] - q_uv[i, 0]
        dv = ref_uv[:, 1] - q_uv[i, 1]
        within = du * du + dv * dv <= radius * radius
        with np.errstate(invalid="ignore"):
            other = np.abs(ref_z - q_z[i]) > tol_rel * abs(q_z[i])
        out[i] = int(np.sum(within & other))
    return out


def texture_score_reference(img, radius_px):
    """Twin of ``prismdepth.match.texture_score`` (a numba kernel): OpenCV's Sobel and box filters, then numpy."""
    import cv2

    img = np.asarray(img, dtype=np.float32)
    size = (2 * radius_px + 1, 2 * radius_px + 1)
    # Sobel 3x3 is [1 2 1]^T x [-1 0 1]: 8 x the derivative.
    gu = cv2.Sobel(img, cv2.CV_32F, 1, 0, ksize=3, scale=0.125)
    gv = cv2.Sobel(img, cv2.CV_32F, 0, 1, ksize=3, scale=0.125)
    juu = cv2.boxFilter(gu * gu, cv2.CV_32F, size, normalize=False)
    jvv = cv2.boxFilter(gv * gv, cv2.CV_32F, size, normalize=False)
    juv = cv2.boxFilter(gu * gv, cv2.CV_32F, size, normalize=False)
    mean = cv2.boxFilter(img, cv2.CV_32F, size, normalize=True)
    lam_min = 0.5 * (juu + jvv) - np.sqrt(0.25 * (juu - jvv) ** 2 + juv * juv)
    mean2 = mean * mean
    out = np.zeros_like(lam_min)
    np.divide(np.maximum(lam_min, 0.0), mean2, out=out, where=mean2 > 0)
    return out


def combine_rows_reference(z, sig, reject_sigma):
    """Twin of ``prismdepth.fuse._combine_kernel``: (z_f, sigma, n_bands) per row, in numpy."""
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # all-NaN rows
        med = np.nanmedian(z, axis=1)
    keep = np.isfinite(z) & (np.abs(z - med[:, None]) <= reject_sigma * sig)
    two = np.isfinite(z).sum(axis=1) == 2  # two bands that disagree: trust the anchor alone
    clash = two & (keep.sum(axis=1) < 2)
    keep[clash] = False
    keep[clash, 0] = True
    keep[:, 0] |= keep.sum(axis=1) == 0
    w = np.where(keep, 1.0 / sig**2, 0.0)
    z_f = np.nansum(np.where(keep, z, 0.0) * w, axis=1) / w.sum(axis=1)
    sigma = np.sqrt(1.0 / w.sum(axis=1))
    n_b = keep.sum(axis=1)
    spread = np.zeros(z.shape[0])
    for i in np.flatnonzero(n_b >= 2):
        spread[i] = np.std(z[i, keep[i]], ddof=1) / np.sqrt(n_b[i])
    return z_f, np.maximum(sigma, spread), n_b


# ---------------------------------------------------------------------------
# prismdepth.rowmatch: around the searches (the numpy the kernels replaced)


def row_spans_reference(rect, pts_xy):
    """Each point's offsets at the calibrated distances (N, K) and its span x + (min, max) (N, 2)."""
    x, y = pts_xy[:, 0], pts_xy[:, 1]
    s_k = np.ascontiguousarray(rect.s_px[:, y, x].T, dtype=np.float64)
    return s_k, np.column_stack([x + s_k.min(axis=1), x + s_k.max(axis=1)])


def curve_param_reference(s_k, s):
    """Fractional index (N,) where each row of monotonic offsets ``s_k`` (N, K) reaches ``s`` (N,); NaN outside."""
    sign = np.where(s_k[:, -1] >= s_k[:, 0], 1.0, -1.0)
    a = s_k * sign[:, None]
    v = s * sign
    out = np.full(s.shape, np.nan)
    for k in range(s_k.shape[1] - 1):
        lo, hi = a[:, k], a[:, k + 1]
        with np.errstate(invalid="ignore", divide="ignore"):
            inside = (v >= lo) & (v <= hi) & (hi > lo) & np.isnan(out)
            out = np.where(inside, k + (v - lo) / (hi - lo), out)
    return out


def frame_matches_reference(rect, pts_xy, x_match, s_k, epi, grid):
    """rowmatch.frame_matches: the points' frame (u, v), the match's curve parameter and frame position."""
    from prismdepth.lookup import _sample  # the tables' bilinear read (its own twin is lattice.bilinear)

    x = pts_xy[:, 0].astype(np.float64)
    pts = rect.to_frame(x, pts_xy[:, 1].astype(np.float64))
    t = curve_param_reference(s_k, x_match - x)
    curves = _sample(epi, grid, pts)  # (N, K, 2): each point's own curve
    k0 = np.clip(np.floor(np.nan_to_num(t)).astype(np.int64), 0, s_k.shape[1] - 2)
    w = (t - k0)[:, None]
    rows = np.arange(pts.shape[0])
    return pts, t, curves[rows, k0] * (1 - w) + curves[rows, k0 + 1] * w
