"""Interpolation on the board's dot lattice: pure numpy.

A calibration distance gives, per image half, a lattice ``(rows, cols, 2)``
of dot centres indexed by the board's grid (NaN where a dot was not seen).
Between dots the map from fractional grid index ``(r, c)`` to pixels is
bilinear in each quad of four dots; these functions evaluate it and invert it
(pixel -> fractional index, by Newton's method inside the quad), which is all
that model-free calibration needs: the paper's "8 points surrounding
(u, v, d)" are the four dots of a quad at two bracketing distances.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["bilinear", "invert", "fill_small_holes", "smooth", "bicubic", "invert_cubic"]


def bilinear(lattice: NDArray[np.float64], r: NDArray[np.float64], c: NDArray[np.float64]) -> NDArray[np.float64]:
    """Values (N, D) of a lattice (R, C, D) at fractional indices; NaN outside or beside a missing node."""
    rows, cols = lattice.shape[:2]
    out = np.full((r.size, lattice.shape[2]), np.nan)
    ok = np.isfinite(r) & np.isfinite(c) & (r >= 0) & (r <= rows - 1) & (c >= 0) & (c <= cols - 1)
    i = np.minimum(np.floor(r[ok]).astype(np.int64), rows - 2)
    j = np.minimum(np.floor(c[ok]).astype(np.int64), cols - 2)
    v = _quad_value(lattice, i, j, r[ok], c[ok])
    # On a quad's edge (an integer index) the quads on both sides give the same
    # value: where the one floor() picks has a missing corner, take the other.
    for di, dj in ((1, 0), (0, 1), (1, 1)):
        redo = np.flatnonzero(~np.isfinite(v[:, 0]) & ((i == r[ok]) if di else True)
                              & ((j == c[ok]) if dj else True) & (i - di >= 0) & (j - dj >= 0))
        if redo.size:
            v[redo] = _quad_value(lattice, i[redo] - di, j[redo] - dj, r[ok][redo], c[ok][redo])
    out[ok] = v
    return out


def _quad_value(lattice, i, j, r, c):
    """Bilinear value (N, D) of quad (i, j) at (r, c), extrapolated if (r, c) lies outside it."""
    fr = (r - i)[:, None]
    fc = (c - j)[:, None]
    return ((lattice[i, j] * (1 - fc) + lattice[i, j + 1] * fc) * (1 - fr)
            + (lattice[i + 1, j] * (1 - fc) + lattice[i + 1, j + 1] * fc) * fr)


#: Quad offsets searched around an iterate whose own quad has a missing corner.
_NEIGHBOURS = np.array([(di, dj) for di in (-1, 0, 1) for dj in (-1, 0, 1) if (di, dj) != (0, 0)])


def _complete_quad_near(complete: NDArray[np.bool_], r: NDArray[np.float64], c: NDArray[np.float64]
                        ) -> tuple[NDArray[np.int64], NDArray[np.int64], NDArray[np.bool_]]:
    """The quad (i, j) to linearise at for iterates (r, c), and whether it is complete.

    The quad that contains (r, c) if it is complete; else the complete one of
    its 8 neighbours nearest to (r, c) (distance from the point to the quad's
    square in index space). Without the second step, an iterate starting on
    a node beside a missing dot picks the quad to the node's lower right by
    floor() and stays NaN, although the point lies in a complete quad above
    or to the left.
    """
    qr, qc = complete.shape
    i = np.clip(np.floor(np.nan_to_num(r)).astype(np.int64), 0, qr - 1)
    j = np.clip(np.floor(np.nan_to_num(c)).astype(np.int64), 0, qc - 1)
    ok = complete[i, j]
    miss = np.flatnonzero(~ok)
    if miss.size:
        ci = i[miss, None] + _NEIGHBOURS[None, :, 0]
        cj = j[miss, None] + _NEIGHBOURS[None, :, 1]
        inside = (ci >= 0) & (ci < qr) & (cj >= 0) & (cj < qc)
        usable = inside & complete[np.clip(ci, 0, qr - 1), np.clip(cj, 0, qc - 1)]
        rr, cc = r[miss, None], c[miss, None]
        dr = np.maximum(np.maximum(ci - rr, rr - (ci + 1)), 0.0)
        dc = np.maximum(np.maximum(cj - cc, cc - (cj + 1)), 0.0)
        dist = np.where(usable, dr * dr + dc * dc, np.inf)
        best = np.argmin(dist, axis=1)
        found = np.isfinite(dist[np.arange(miss.size), best])
        i[miss[found]] = ci[found, best[found]]
        j[miss[found]] = cj[found, best[found]]
        ok[miss[found]] = True
    return i, j, ok


def invert(lattice: NDArray[np.float64], uv: NDArray[np.float64], iterations: int = 12,
           tol: float = 1e-7, exact_only: bool = True) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Fractional lattice indices ``(r, c)`` whose bilinear image is ``uv`` (N, 2).

    NaN where the point lies outside the lattice's quads (or in a quad with a
    missing corner): no extrapolation, so nothing outside the calibrated
    region gets an index. Newton starts at the nearest dot and linearises at
    the complete quad holding (or nearest to) each iterate, so a point in a
    complete quad is found even when the start's own quad misses a corner.
    """
    rows, cols = lattice.shape[:2]
    n = uv.shape[0]
    r = np.full(n, np.nan)
    c = np.full(n, np.nan)
    valid = np.isfinite(lattice[..., 0])
    nodes = np.argwhere(valid)
    if nodes.shape[0] < 4 or n == 0:
        return r, c
    pts = lattice[valid]
    # Start from the nearest node (chunked to bound memory).
    for s in range(0, n, 4096):
        d2 = ((uv[s:s + 4096, None, :] - pts[None, :, :]) ** 2).sum(axis=2)
        k = np.argmin(d2, axis=1)
        r[s:s + 4096] = nodes[k, 0]
        c[s:s + 4096] = nodes[k, 1]
    complete = valid[:-1, :-1] & valid[1:, :-1] & valid[:-1, 1:] & valid[1:, 1:]
    active = np.ones(n, dtype=bool)
    for _ in range(iterations):
        idx = np.flatnonzero(active)
        if idx.size == 0:
            break
        ri, ci = r[idx], c[idx]
        # Linearise at a complete quad: the one holding the iterate, else the
        # nearest complete neighbour (its bilinear map extrapolated a little),
        # so that a start beside a missing dot still walks into the right quad.
        i, j, usable = _complete_quad_near(complete, ri, ci)
        active[idx[~usable]] = False  # no complete quad anywhere near: stays unsolved
        fr = (ri - i)[:, None]
        fc = (ci - j)[:, None]
        p00, p01 = lattice[i, j], lattice[i, j + 1]
        p10, p11 = lattice[i + 1, j], lattice[i + 1, j + 1]
        f = (p00 * (1 - fc) + p01 * fc) * (1 - fr) + (p10 * (1 - fc) + p11 * fc) * fr
        dfc = (p01 - p00) * (1 - fr) + (p11 - p10) * fr
        dfr = (p10 - p00) * (1 - fc) + (p11 - p01) * fc
        res = uv[idx] - f
        det = dfc[:, 0] * dfr[:, 1] - dfc[:, 1] * dfr[:, 0]
        with np.errstate(invalid="ignore", divide="ignore"):
            dc = (res[:, 0] * dfr[:, 1] - res[:, 1] * dfr[:, 0]) / det
            dr = (dfc[:, 0] * res[:, 1] - dfc[:, 1] * res[:, 0]) / det
        # One quad at a time: a step may cross into the next quad, not beyond.
        dc = np.clip(dc, -1.0, 1.0)
        dr = np.clip(dr, -1.0, 1.0)
        r[idx] = np.clip(ri + dr, 0.0, rows - 1.0)
        c[idx] = np.clip(ci + dc, 0.0, cols - 1.0)
        done = np.nan_to_num(np.abs(dr) + np.abs(dc), nan=np.inf) < tol
        active[idx[done]] = False
    if not exact_only:
        return r, c  # the closest index found, for callers that refine it further
    # Accept only exact solutions inside a complete quad.
    back = bilinear(lattice, r, c)
    err = np.hypot(back[:, 0] - uv[:, 0], back[:, 1] - uv[:, 1])
    bad = ~(err < 1e-4)
    r[bad] = np.nan
    c[bad] = np.nan
    return r, c


def fill_small_holes(lattice: NDArray[np.float64]) -> NDArray[np.float64]:
    """Fill isolated missing nodes from their neighbours on both sides (a missed dot).

    A node is filled only when both neighbours along a row or a column exist
    (their midpoint, averaged over the axes that qualify): interpolation, never
    extrapolation, so the lattice never grows at its edges.
    """
    out = lattice.copy()
    miss = ~np.isfinite(lattice[..., 0])
    acc = np.zeros_like(lattice)
    cnt = np.zeros(lattice.shape[:2])
    h = np.full_like(lattice, np.nan)
    h[:, 1:-1] = 0.5 * (lattice[:, :-2] + lattice[:, 2:])
    v = np.full_like(lattice, np.nan)
    v[1:-1, :] = 0.5 * (lattice[:-2, :] + lattice[2:, :])
    for est in (h, v):
        ok = np.isfinite(est[..., 0])
        acc[ok] += est[ok]
        cnt[ok] += 1
    fill = miss & (cnt > 0)
    out[fill] = acc[fill] / cnt[fill][:, None]
    return out


def smooth(lattice: NDArray[np.float64], radius: int = 2, min_nodes: int = 14,
           fill_holes: bool = False) -> NDArray[np.float64]:
    """Local cubic regression of a lattice over (2 radius + 1)^2 windows of nodes.

    The map from board to image is smooth, while each dot's centre carries
    its own error (sensor noise, pixelation, the board's print); fitting a
    cubic in (d_row, d_col) to each node's neighbourhood and keeping the fit
    at the node averages that error down without assuming any optical model.
    Nodes with fewer than ``min_nodes`` valid neighbours keep their value.

    With ``fill_holes``, the nodes :func:`fill_small_holes` would fill (a
    missed dot with both neighbours along a row or a column) get the fit of
    the measured nodes around them instead (their midpoint where too few are
    measured). Filling first and smoothing after fed the straight midpoint to
    the fits as if it were a measurement: where the rows bend, 0.66 px off
    for one missed dot (blue, 600 mm), which pulled its neighbours' fits from
    0.05 to 0.20 px off and the worst lookup from 10 to 25 mm (the
    calibration review of 2026-12-14).
    """
    rows, cols = lattice.shape[:2]
    dr, dc = np.mgrid[-radius:radius + 1, -radius:radius + 1]
    dr, dc = dr.ravel().astype(np.float64), dc.ravel().astype(np.float64)
    design = np.column_stack([np.ones_like(dr), dr, dc, dr * dr, dr * dc, dc * dc,
                              dr**3, dr * dr * dc, dr * dc * dc, dc**3])
    full_pinv = np.linalg.pinv(design)[0]  # the constant term's row
    padded = np.full((rows + 2 * radius, cols + 2 * radius, lattice.shape[2]), np.nan)
    padded[radius:radius + rows, radius:radius + cols] = lattice
    out = lattice.copy()
    midpoints = fill_small_holes(lattice) if fill_holes else lattice
    for i in range(rows):
        for j in range(cols):
            if not np.isfinite(lattice[i, j, 0]):
                if not np.isfinite(midpoints[i, j, 0]):
                    continue  # not a hole to fill (or filling is off)
                out[i, j] = midpoints[i, j]
            win = padded[i:i + 2 * radius + 1, j:j + 2 * radius + 1].reshape(-1, lattice.shape[2])
            ok = np.isfinite(win[:, 0])
            n_ok = int(ok.sum())
            if n_ok == win.shape[0]:
                out[i, j] = full_pinv @ win
            elif n_ok >= min_nodes:
                coef, *_ = np.linalg.lstsq(design[ok], win[ok], rcond=None)
                out[i, j] = coef[0]
    return out


def _catmull_rom(t: NDArray[np.float64]) -> NDArray[np.float64]:
    """Weights (N, 4) of the Catmull-Rom cubic for nodes -1, 0, 1, 2 at fraction t (N,)."""
    t2, t3 = t * t, t * t * t
    return 0.5 * np.stack([-t3 + 2 * t2 - t, 3 * t3 - 5 * t2 + 2, -3 * t3 + 4 * t2 + t, t3 - t2], axis=1)


def bicubic(lattice: NDArray[np.float64], r: NDArray[np.float64], c: NDArray[np.float64]) -> NDArray[np.float64]:
    """Catmull-Rom bicubic values (N, D) of a lattice (R, C, D) at fractional indices.

    The map from board to image bends within one quad of dots by more than
    bilinear interpolation can follow (tenths of a pixel in disparity over a
    45 px quad); the cubic is exact for quadratics. At the lattice's edge the
    stencil uses ghost nodes extrapolated quadratically from the row or column
    (the value is still only evaluated inside real quads); where even those
    are missing it falls back to :func:`bilinear`.
    """
    rows, cols = lattice.shape[:2]
    out = bilinear(lattice, r, c)
    ok = np.isfinite(out[:, 0])
    i = np.floor(np.where(ok, r, 0)).astype(np.int64)
    j = np.floor(np.where(ok, c, 0)).astype(np.int64)
    i = np.minimum(i, rows - 2)
    j = np.minimum(j, cols - 2)
    idx = np.flatnonzero(ok)
    if idx.size == 0:
        return out
    ii, jj = i[idx], j[idx]
    # One ring of padding, ghost-filled, so that edge quads get a full stencil:
    # node (i, j) of the lattice is node (i + 1, j + 1) of the stencil.
    stencil = _ghosted(np.pad(lattice, ((1, 1), (1, 1), (0, 0)), constant_values=np.nan))
    wr = _catmull_rom(r[idx] - ii)
    wc = _catmull_rom(c[idx] - jj)
    acc = np.zeros((idx.size, lattice.shape[2]))
    for a in range(4):
        for b in range(4):
            acc += (wr[:, a] * wc[:, b])[:, None] * stencil[ii + a, jj + b]
    good = np.isfinite(acc[:, 0])
    out[idx[good]] = acc[good]
    return out


def invert_cubic(lattice: NDArray[np.float64], uv: NDArray[np.float64], iterations: int = 4
                 ) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Like :func:`invert`, for the :func:`bicubic` interpolant (Newton from the bilinear estimate).

    The bilinear estimate is taken even where it is not exact: on the
    lattice's edge the cubic bulges slightly beyond the bilinear quads.
    """
    r, c = invert(lattice, uv, exact_only=False)
    ok = np.flatnonzero(np.isfinite(r))
    h = 1e-4
    for _ in range(iterations):
        if ok.size == 0:
            break
        rr, cc = r[ok], c[ok]
        f = bicubic(lattice, rr, cc)
        fr = (bicubic(lattice, rr + h, cc) - f) / h
        fc = (bicubic(lattice, rr, cc + h) - f) / h
        res = uv[ok] - f
        det = fc[:, 0] * fr[:, 1] - fc[:, 1] * fr[:, 0]
        with np.errstate(invalid="ignore", divide="ignore"):
            dc = (res[:, 0] * fr[:, 1] - res[:, 1] * fr[:, 0]) / det
            dr = (fc[:, 0] * res[:, 1] - fc[:, 1] * res[:, 0]) / det
        step_ok = np.isfinite(dc) & np.isfinite(dr)
        rows, cols = lattice.shape[:2]
        r[ok[step_ok]] = np.clip(rr[step_ok] + np.clip(dr[step_ok], -0.5, 0.5), 0.0, rows - 1.0)
        c[ok[step_ok]] = np.clip(cc[step_ok] + np.clip(dc[step_ok], -0.5, 0.5), 0.0, cols - 1.0)
    back = bicubic(lattice, r, c)
    bad = ~(np.hypot(back[:, 0] - uv[:, 0], back[:, 1] - uv[:, 1]) < 1e-4)
    r[bad] = np.nan
    c[bad] = np.nan
    return r, c


def _ghosted(lattice: NDArray[np.float64]) -> NDArray[np.float64]:
    """The lattice plus one ring of ghost nodes, each 3 p1 - 3 p2 + p3 from its row or column.

    Ghosts only feed the cubic stencil next to the lattice's edge: they are
    never evaluated as quads of their own.
    """
    out = lattice.copy()
    miss = ~np.isfinite(lattice[..., 0])
    rows, cols = lattice.shape[:2]
    # Two passes: the second fills the corners along the rows from the ghosts of the first.
    for directions in (((0, 1), (0, -1), (1, 0), (-1, 0)), ((0, 1), (0, -1))):
        p = np.pad(out, ((3, 3), (3, 3), (0, 0)), constant_values=np.nan)
        for dr, dc in directions:
            p1 = p[3 + dr:3 + dr + rows, 3 + dc:3 + dc + cols]
            p2 = p[3 + 2 * dr:3 + 2 * dr + rows, 3 + 2 * dc:3 + 2 * dc + cols]
            p3 = p[3 + 3 * dr:3 + 3 * dr + rows, 3 + 3 * dc:3 + 3 * dc + cols]
            est = 3 * p1 - 3 * p2 + p3
            take = miss & np.isfinite(est[..., 0]) & ~np.isfinite(out[..., 0])
            out[take] = est[take]
    return out
