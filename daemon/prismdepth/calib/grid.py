"""Link detected dots into the board's grid, indexed from the reference dot.

Paper section 3.5, steps 8-9 ("targets were linked into a rectangular grid
... grid points were assigned indices to label corresponding targets in left
and right halves"). Through the prism the grid's rows curve and its pitch in
pixels changes across the image, so no global lattice fits; instead the grid
grows outward from the reference dot, each dot predicting its four
neighbours from the *local* lattice vectors of the dot it was reached from.
A missing dot is bridged by a two-step prediction. Pure numpy, no I/O.
"""

from __future__ import annotations

import heapq

import numpy as np
from numpy.typing import NDArray

__all__ = ["UNLINKED", "link_grid", "lattice_from_links", "outside_grid", "centroid_bias_correction"]

#: Index value of a dot that could not be linked to the grid.
UNLINKED = np.iinfo(np.int32).min


def _nearest(uv: NDArray[np.float64], p: NDArray[np.float64]) -> tuple[int, float]:
    d2 = np.sum((uv - p) ** 2, axis=1)
    j = int(np.argmin(d2))
    return j, float(np.sqrt(d2[j]))


def link_grid(uv_px: NDArray[np.float64], reference: int, tolerance: float = 0.3) -> NDArray[np.int32]:
    """Grid index (row, col) of each dot relative to the reference dot.

    Parameters
    ----------
    uv_px : ndarray, shape (N, 2)
        Dot centres in one half of the image.
    reference : int
        Index of the reference dot in ``uv_px``.
    tolerance : float
        A predicted neighbour is accepted within ``tolerance`` times the local
        pitch of where it was predicted.

    Returns
    -------
    ndarray, shape (N, 2), int32
        ``(d_row, d_col)`` of each dot from the reference (rows grow with v,
        columns with u); :data:`UNLINKED` for dots not reached.
    """
    n = uv_px.shape[0]
    idx = np.full((n, 2), UNLINKED, dtype=np.int32)
    if n == 0 or not 0 <= reference < n:
        return idx
    if n == 1:
        idx[reference] = 0
        return idx
    # Initial lattice vectors from the reference's nearest neighbours.
    d = uv_px - uv_px[reference]
    dist = np.hypot(d[:, 0], d[:, 1])
    dist[reference] = np.inf
    others = np.sqrt(np.sort(np.sum((uv_px[:, None, :] - uv_px[None, :, :]) ** 2, axis=2), axis=1)[:, 1])
    # From the dots around the reference, not the half's median spacing nor the reference's own neighbours
    # alone: the prism squeezes the grid towards the half's outer edge (at close range the reference's
    # neighbours lay beyond 1.4 x the half's median spacing: default rig at 820x616, 23-26 px against 18 px
    # at 600 mm, 28-31 against 19-20 at 500),
    # and glare from the LEDs can hide the reference's own neighbours.
    around = np.concatenate(([reference], np.argsort(dist)[:min(_AROUND, n - 1)]))
    pitch = float(np.median(others[around]))
    a = _axis_vector(uv_px[around], pitch, axis=0)
    b = _axis_vector(uv_px[around], pitch, axis=1)
    if a is None and b is not None:
        a = np.array([b[1], -b[0]])
    if b is None and a is not None:
        b = np.array([-a[1], a[0]])
    if a is None or b is None:
        a, b = np.array([pitch, 0.0]), np.array([0.0, pitch])

    idx[reference] = 0
    owner = {(0, 0): reference}
    vec_a = {reference: a}
    vec_b = {reference: b}
    heap: list[tuple[float, int]] = [(0.0, reference)]
    while heap:
        _, i = heapq.heappop(heap)
        r, c = int(idx[i, 0]), int(idx[i, 1])
        ai, bi = vec_a[i], vec_b[i]
        for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0)):
            for steps in (1, 2):
                key = (r + steps * dr, c + steps * dc)
                if key in owner:
                    break
                step_vec = dc * ai + dr * bi
                pred = uv_px[i] + steps * step_vec
                j, err = _nearest(uv_px, pred)
                local = float(np.hypot(*step_vec))
                if err > tolerance * local:
                    continue  # try bridging a missing dot with two steps
                if idx[j, 0] != UNLINKED:
                    break  # already part of the grid under another index: leave it
                if not _consistent(uv_px, owner, key, j, local):
                    break
                idx[j] = key
                owner[key] = j
                seen = (uv_px[j] - uv_px[i]) / steps
                vec_a[j] = seen * dc if dc else ai
                vec_b[j] = seen * dr if dr else bi
                heapq.heappush(heap, (float(np.hypot(*(uv_px[j] - uv_px[reference]))), j))
                break
    return idx


#: Dots nearest the reference whose pairs give the first lattice vectors (a 3 x 4 neighbourhood and more).
_AROUND = 12


def _axis_vector(uv_px: NDArray[np.float64], pitch: float, axis: int):
    """The lattice vector along image ``axis`` (0: u, 1: v) among the dots ``uv_px``, or None.

    The shortest difference between two of them within 27 degrees of the
    axis (so never a diagonal), and longer than half the ``pitch`` (not one
    dot found twice); pointing along +u (+v). Any pair of neighbours serves,
    so a missing neighbour of the reference does not matter.
    """
    other = 1 - axis
    diff = (uv_px[:, None, :] - uv_px[None, :, :]).reshape(-1, 2)
    length = np.hypot(diff[:, 0], diff[:, 1])
    ok = (np.abs(diff[:, other]) < 0.5 * np.abs(diff[:, axis])) & (length > 0.5 * pitch)
    if not ok.any():
        return None
    v = diff[np.flatnonzero(ok)[np.argmin(length[ok])]]
    return v * np.sign(v[axis])


def _consistent(uv_px: NDArray[np.float64], owner: dict, key: tuple[int, int], j: int, pitch: float) -> bool:
    """A candidate for grid position ``key`` must sit about one pitch from every linked neighbour of ``key``.

    Catches the one way growth goes wrong: a prediction that lands on a dot of
    the next row where the rows bend strongly.
    """
    r, c = key
    for dr, dc in ((0, 1), (0, -1), (1, 0), (-1, 0)):
        n = owner.get((r + dr, c + dc))
        if n is not None:
            dist = float(np.hypot(*(uv_px[j] - uv_px[n])))
            if not 0.6 * pitch <= dist <= 1.5 * pitch:
                return False
    return True


def lattice_from_links(uv_px: NDArray[np.float64], links: NDArray[np.int32], ref_row: int, ref_col: int,
                       rows: int, cols: int) -> NDArray[np.float64]:
    """Scatter linked dots into a (rows, cols, 2) lattice of centres (NaN where no dot).

    Dots linked outside ``rows x cols`` are left out; :func:`outside_grid` says
    which, so that calibration can refuse a target that does not describe the board.
    """
    lattice = np.full((rows, cols, 2), np.nan)
    ok = links[:, 0] != UNLINKED
    r = links[ok, 0] + ref_row
    c = links[ok, 1] + ref_col
    inside = (r >= 0) & (r < rows) & (c >= 0) & (c < cols)
    lattice[r[inside], c[inside]] = uv_px[ok][inside]
    return lattice


def outside_grid(links: NDArray[np.int32], ref_row: int, ref_col: int, rows: int, cols: int) -> NDArray[np.bool_]:
    """(N,) True for dots linked to the grid at an index outside ``rows x cols`` (which the lattice drops)."""
    ok = links[:, 0] != UNLINKED
    r = links[:, 0].astype(np.int64) + ref_row
    c = links[:, 1].astype(np.int64) + ref_col
    return ok & ~((r >= 0) & (r < rows) & (c >= 0) & (c < cols))


def _shifted(a: NDArray[np.float64], axis: int, k: int) -> NDArray[np.float64]:
    """``a`` moved by ``k`` nodes along ``axis`` (value of node i + k at i), NaN past the edge."""
    out = np.full_like(a, np.nan)
    n = a.shape[axis]
    src = [slice(None)] * a.ndim
    dst = [slice(None)] * a.ndim
    if k >= 0:
        src[axis], dst[axis] = slice(k, n), slice(0, n - k)
    else:
        src[axis], dst[axis] = slice(0, n + k), slice(-k, n)
    out[tuple(dst)] = a[tuple(src)]
    return out


def _first_diff(a: NDArray[np.float64], axis: int, h: float) -> NDArray[np.float64]:
    """Central difference, one-sided (second order) where a neighbour is missing."""
    p1, m1 = _shifted(a, axis, 1), _shifted(a, axis, -1)
    p2, m2 = _shifted(a, axis, 2), _shifted(a, axis, -2)
    d = (p1 - m1) / (2 * h)
    fwd = (-3 * a + 4 * p1 - p2) / (2 * h)
    bwd = (3 * a - 4 * m1 + m2) / (2 * h)
    d = np.where(np.isfinite(d), d, fwd)
    return np.where(np.isfinite(d), d, bwd)


def _second_diff(a: NDArray[np.float64], axis: int, h: float) -> NDArray[np.float64]:
    """Central second difference, or the one next to it where a neighbour is missing."""
    p1, m1 = _shifted(a, axis, 1), _shifted(a, axis, -1)
    p2, m2 = _shifted(a, axis, 2), _shifted(a, axis, -2)
    d = (p1 - 2 * a + m1) / h**2
    d = np.where(np.isfinite(d), d, (a - 2 * p1 + p2) / h**2)
    return np.where(np.isfinite(d), d, (a - 2 * m1 + m2) / h**2)


def centroid_bias_correction(lattice: NDArray[np.float64], pitch_mm: float, radius_mm: float) -> NDArray[np.float64]:
    """Move each dot's centroid to the image of the dot's centre.

    The image of a round dot is not symmetric where the mapping from board to
    image bends (the prism compresses the image towards the TIR band), so its
    centroid is not the image of its centre. For a mapping ``p(x)`` from board
    coordinates (mm) to pixels, the centroid of the image of a disc of radius
    R centred at c is, to second order,

    .. math::

        \\bar p = p(c) + \\frac{R^2}{8} (p_{xx} + p_{yy})
                  + \\frac{R^2}{4} J \\nabla \\log \\det J

    with the derivatives estimated from the grid itself by finite differences
    over the pitch (one-sided at the lattice's edge): no optical model, only
    the board's known geometry. A dot with no neighbour along an axis keeps
    its centroid along it.

    Parameters
    ----------
    lattice : ndarray, shape (rows, cols, 2)
        Dot centroids (NaN where missing).
    pitch_mm, radius_mm : float
        The board's pitch and dot radius.

    Returns
    -------
    ndarray, shape (rows, cols, 2)
        Corrected centres.
    """
    p = lattice
    h = pitch_mm
    pxx = _second_diff(p, 1, h)
    pyy = _second_diff(p, 0, h)
    jx = _first_diff(p, 1, h)
    jy = _first_diff(p, 0, h)
    det = jx[..., 0] * jy[..., 1] - jx[..., 1] * jy[..., 0]
    with np.errstate(invalid="ignore", divide="ignore"):
        logdet = np.log(np.abs(det))[..., None]
    gx = _first_diff(logdet, 1, h)[..., 0]
    gy = _first_diff(logdet, 0, h)[..., 0]
    r2 = radius_mm**2
    second = np.nan_to_num(pxx) + np.nan_to_num(pyy)
    first = jx * np.nan_to_num(gx)[..., None] + jy * np.nan_to_num(gy)[..., None]
    first = np.nan_to_num(first)
    offset = r2 / 8.0 * second + r2 / 4.0 * first
    return p - offset
