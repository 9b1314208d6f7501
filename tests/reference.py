"""Plain-numpy twins of the numba kernels, for tests: clarity first, loops are fine.

Each twin states the same definition as its kernel in the most direct form,
in float64, so that a disagreement points at the kernel (stumpy's
``tests/naive.py`` plays this part there).
"""

from __future__ import annotations

import math
import warnings

import numpy as np

from prismdepth.depth.corr import FLAT_ABS_STD, FLAT_REL_STD
from prismdepth.depth.match import MATCH_DST_OUTSIDE, MATCH_NAN, MATCH_OK, MATCH_OUT_OF_RANGE, REFINE_TOLERANCE_PX

# ---------------------------------------------------------------------------
# prismdepth.depth.candidates and prismdepth.depth.corr


def select_points_reference(score, mask, cell_px, min_score):
    """Twin of :func:`prismdepth.depth.candidates.select_points`: (N, 2) int32 ``(u, v)``, blocks in raster order."""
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


def row_corr_reference(dl, dl_off, ldw, a, a_off, a_ld, a_mean, a_scale, size, width):
    """Twin of ``prismdepth.depth.corr._row_corr``: ``width`` correlations of one row of ``dl`` (flat, rows
    ``ldw`` apart) with the patch of ``a`` at ``a_off`` (rows ``a_ld`` apart), less ``a_mean``, times ``a_scale``."""
    dl = np.asarray(dl, dtype=np.float64)
    a = np.asarray(a, dtype=np.float64)
    patch = np.array([[a[a_off + dy * a_ld + dx] for dx in range(size)] for dy in range(size)]) - a_mean
    out = np.empty(width)
    for x in range(width):
        win = np.array([[dl[dl_off + dy * ldw + dx + x] for dx in range(size)] for dy in range(size)])
        out[x] = a_scale * float((patch * win).sum())
    return out


# ---------------------------------------------------------------------------
# prismdepth.depth.buckets: the shared grid of cells


def bucket_reference(points, grid):
    """Twin of ``prismdepth.depth.buckets._bucket_kernel``: ``(order, start, points)`` of the finite points
    (N, 2 or 3) in the cells of ``grid`` (a :class:`~prismdepth.depth.buckets.Grid`), by a stable argsort of
    the cell keys; ``points`` are the points in that order."""
    p = np.asarray(points, dtype=np.float64)
    finite = np.flatnonzero(np.all(np.isfinite(p), axis=1))
    origin = np.array([grid.ix0, grid.iy0, grid.iz0][:p.shape[1]])
    abc = np.floor(p[finite] / grid.cell).astype(np.int64) - origin
    c = abc[:, 2] if p.shape[1] == 3 else np.zeros(finite.size, dtype=np.int64)
    key = (c * grid.ny + abc[:, 1]) * grid.nx + abc[:, 0]
    order = finite[np.argsort(key, kind="stable")]
    counts = np.bincount(key, minlength=grid.nx * grid.ny * grid.nz)
    return order, np.concatenate([[0], np.cumsum(counts)]).astype(np.int64), p[order]


# ---------------------------------------------------------------------------
# prismdepth.depth.fuse: the neighbour searches (the Python loops the kernels replaced)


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
# prismdepth.depth.edges: the depth-edge guard's neighbour count, every pair (no cells)


def edge_conflicts_reference(q_uv, q_z, ref_uv, ref_z, radius, tol_rel):
    """Twin of :func:`prismdepth.depth.edges.edge_conflicts`: per query, the references within ``radius`` (px)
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
    """Twin of ``prismdepth.depth.candidates.texture_score`` (a numba kernel): OpenCV's Sobel and box filters,
    then numpy."""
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
    """Twin of ``prismdepth.depth.fuse._combine_kernel``: (z_f, sigma, n_bands) per row, in numpy."""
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
# prismdepth.depth.nearest: what it was with scipy (cKDTree and connected_components), kept as its twin


def nearest_distances_reference(p):
    """Twin of :func:`prismdepth.depth.nearest.nearest_distances`: each point's distance to its nearest other."""
    from scipy.spatial import cKDTree

    p = np.asarray(p, dtype=np.float64)
    if p.shape[0] == 0:
        return np.zeros(0)
    # cKDTree finds the neighbours; their distances are summed here in the kernel's order, with no fused
    # multiply-add: scipy's compiled sum is fused on aarch64 (1 ulp off for 10 % of the points there),
    # not on x86-64. The two nearest others, so that a near-tie that the fused sum ordered the other
    # way still finds the least distance.
    k = min(3, p.shape[0])
    dist, idx = cKDTree(p).query(p, k=k)
    if k == 1:
        return np.full(1, np.inf)
    best = np.full(p.shape[0], np.inf)
    for j in range(1, k):
        found = np.isfinite(dist[:, j])
        d = p[np.where(found, idx[:, j], 0)] - p
        sq = np.where(found, d[:, 0] * d[:, 0] + d[:, 1] * d[:, 1] + d[:, 2] * d[:, 2], np.inf)
        best = np.minimum(best, sq)
    return np.sqrt(best)


def link_components_reference(p, link_mm):
    """Twin of :func:`prismdepth.depth.nearest.link_components`: the components of the pairs within ``link_mm``."""
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components
    from scipy.spatial import cKDTree

    p = np.asarray(p, dtype=np.float64)
    n = p.shape[0]
    pairs = cKDTree(p).query_pairs(link_mm, output_type="ndarray")
    graph = coo_matrix((np.ones(len(pairs)), (pairs[:, 0], pairs[:, 1])), shape=(n, n)) if len(pairs) else \
        coo_matrix((n, n))
    return connected_components(graph, directed=False)[1]


def nearest_object_reference(x_mm, y_mm, z_mm, *, z_min_mm=None, z_max_mm=None, band_mm=150.0, link_mm=None,
                             min_points=20):
    """Twin of :func:`prismdepth.depth.nearest.nearest_object`: its code as it was with scipy, returning a tuple
    ``(found, centroid, extent_min, extent_max, near, points, indices)``."""
    x, y, z = (np.asarray(a, dtype=np.float64).ravel() for a in (x_mm, y_mm, z_mm))
    keep = np.isfinite(x) & np.isfinite(y) & np.isfinite(z)
    if z_min_mm is not None:
        keep &= z >= z_min_mm
    if z_max_mm is not None:
        keep &= z <= z_max_mm
    idx = np.flatnonzero(keep)
    nothing = (False, (math.nan,) * 3, (math.nan,) * 3, (math.nan,) * 3, math.nan, 0, ())
    if idx.size < min_points:
        return nothing
    p = np.column_stack([x[idx], y[idx], z[idx]])
    if link_mm is None:
        link_mm = 3.0 * float(np.median(nearest_distances_reference(p)))
    labels = link_components_reference(p, link_mm)
    counts = np.bincount(labels)
    best, best_near = -1, np.inf
    for lab in np.flatnonzero(counts >= min_points):
        near = float(np.percentile(p[labels == lab, 2], 10))
        if near < best_near:
            best, best_near = lab, near
    if best < 0:
        return nothing
    sel = (labels == best) & (p[:, 2] <= best_near + band_mm)
    q = p[sel]
    if q.shape[0] < min_points:
        return nothing
    lo = np.percentile(q, 5, axis=0)
    hi = np.percentile(q, 95, axis=0)
    return (True, tuple(float(v) for v in q.mean(axis=0)), tuple(float(v) for v in lo),
            tuple(float(v) for v in hi), best_near, int(q.shape[0]), tuple(int(i) for i in idx[sel]))


# ---------------------------------------------------------------------------
# prismdepth.depth.match: around the searches (the numpy the kernels replaced)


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
    from prismdepth.depth.lookup import _sample  # the tables' bilinear read (its own twin is lattice.bilinear)

    x = pts_xy[:, 0].astype(np.float64)
    pts = rect.to_frame(x, pts_xy[:, 1].astype(np.float64))
    t = curve_param_reference(s_k, x_match - x)
    curves = _sample(epi, grid, pts)  # (N, K, 2): each point's own curve
    k0 = np.clip(np.floor(np.nan_to_num(t)).astype(np.int64), 0, s_k.shape[1] - 2)
    w = (t - k0)[:, None]
    rows = np.arange(pts.shape[0])
    return pts, t, curves[rows, k0] * (1 - w) + curves[rows, k0 + 1] * w


def integrals_numpy(img):
    """Plain-numpy twin of :func:`prismdepth.depth.corr.integrals`."""
    a = np.asarray(img, dtype=np.float64)
    prod = np.empty_like(a)
    prod[:, :-1] = a[:, :-1] * a[:, 1:]
    prod[:, -1] = prod[:, -2] if a.shape[1] > 1 else 0.0
    out = np.zeros((3, a.shape[0] + 1, a.shape[1] + 1))
    for q, v in enumerate((a, a * a, prod)):
        out[q, 1:, 1:] = v.cumsum(axis=0).cumsum(axis=1)
    return out


def row_search_numpy(src, dst, pts_xy, ranges, search):
    """Plain-numpy twin of :func:`prismdepth.depth.match.row_search`: every patch sampled and correlated directly
    (slow); ``search`` a :class:`~prismdepth.depth.match.SearchParams`.

    It does not model the kernel's SIMD overrun: within 8 px of ``dst``'s right
    edge the kernel reports ``MATCH_DST_OUTSIDE`` where this one matches (the
    rectification's mask keeps points away from there).
    """
    r = search.radius_px
    rb = search.refine_radius_px
    margin = search.margin_px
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
        if best < search.min_zncc:
            reason[i] = 6
            continue
        peaks = [prof[j] for j in range(len(prof)) if j != jb and (j == 0 or prof[j] > prof[j - 1])
                 and (j == len(prof) - 1 or prof[j] >= prof[j + 1])]
        if peaks and max(peaks) > search.uniqueness * best:
            reason[i] = 7
            continue
        c = prof[jb - 1] - 2 * best + prof[jb + 1]
        curv[i] = c
        delta = float(np.clip(0.5 * (prof[jb - 1] - prof[jb + 1]) / c, -0.5, 0.5)) if c < 0 else 0.0
        xp = j0 + jb + delta
        fine = search.refine_px
        if fine > 0:
            step, g_best = refine_step(a, xp, y, r, fine)
            xp += step
            score[i] = max(best, g_best)
        k0 = int(math.floor(xp)) - 3  # the kernel's eight columns of the larger patch
        a_big = src[y - rb:y + rb + 1, x - rb:x + rb + 1]
        if (fine > 0 and rb > r and x - rb >= 0 and y - rb >= 0 and x + rb < src.shape[1] and y + rb < src.shape[0]
                and k0 - rb >= 0 and k0 + 8 + rb < dst.shape[1] and y + rb < dst.shape[0] and not flat(a_big)):
            x_big = xp
            for _ in range(search.refine_iterations):
                if x_big - fine < k0 or x_big + fine >= k0 + 7:
                    break
                step, _g_best = refine_step(a_big, x_big, y, rb, fine)
                x_big += step
                if abs(step) < REFINE_TOLERANCE_PX:
                    break
            if abs(x_big - xp) <= search.refine_max_shift_px:
                xp = x_big
        if xp < c_lo or xp > c_hi:
            reason[i] = 5
            continue
        out_x[i] = xp
        reason[i] = MATCH_OK
    return out_x, score, reason, curv
