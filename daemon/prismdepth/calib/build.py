"""Model-free calibration: from dot-board frames to look-up tables. Pure maths.

Paper sections 3.5-3.7. For every band and calibrated distance z_k the board
gives two lattices of dot centres, one per image half, indexed from the
reference dot; a dot seen in both halves is one sample of C_P (u, v, du) with
its distance in C_Z, and its board position gives X and Y. From these:

* the **epipolar table**: for a regular grid over the left half's binocular
  region, where the match lies in the right half at each z_k -- the
  calibrated curve the matcher searches along (and the same from right to
  left, for the left-right check);
* the **depth table**: for the same grid and a regular axis of disparity
  offset, (X, Y, Z) -- so a run-time lookup is a bilinear read of the
  disparity at z_min plus one trilinear interpolation.

Between distances, 1/Z is interpolated monotonically (PCHIP) in disparity --
disparity is close to linear in 1/Z for any stereo rig -- and X, Y linearly
in Z along the pixel's ray. Nothing is extrapolated: outside the calibrated
distances or the dots' quads the tables hold NaN.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..errors import CalibrationError
from ..formats.bands import BANDS, band_channel, channel_dominance
from ..formats.capture import CaptureSet, Target
from ..formats.tables import END_TOLERANCE_PX, BandSamples, BandTables, GridSpec
from .dots import detect_dots, find_split
from .grid import UNLINKED, centroid_bias_correction, lattice_from_links, link_grid, outside_grid
from .lattice import bicubic, bilinear, invert_cubic, smooth

__all__ = ["FrameLattices", "measure_frame", "collect_samples", "check_steps", "check_table_size", "table_bytes",
           "build_band_tables", "leave_one_distance_out", "dense_lookup_numpy", "shared_only"]

#: Fewer dots seen by both halves than this at one (z, band) and calibration stops.
MIN_SHARED_DOTS = 12
#: The reference dot's hole fraction must beat every other dot's by this factor (1/REFERENCE_MARGIN).
REFERENCE_MARGIN = 0.5
#: Smallest pixel grid step of the dense tables: below one pixel the bilinear reads gain nothing.
MIN_GRID_STEP_PX = 1.0
#: Smallest disparity step of the depth table: the calibration's own disparity noise is ~0.03 px.
MIN_DISP_STEP_PX = 0.01
#: Largest depth table (one band's ``xyz.npy``) calibration builds; the default steps give ~30 MB at 1640x1232.
MAX_TABLE_BYTES = 1 << 30


def check_steps(grid_step_px: float, disp_step_px: float) -> None:
    """Refuse table steps that cannot build a table (0, negative, NaN) or make it absurdly fine.

    Raises
    ------
    CalibrationError
        Naming the parameter (and its command-line option), what was expected and what was found.
    """
    for name, flag, value, low, default in (("grid_step_px", "--grid-step", grid_step_px, MIN_GRID_STEP_PX, 4.0),
                                            ("disp_step_px", "--disp-step", disp_step_px, MIN_DISP_STEP_PX, 0.1)):
        try:
            ok = math.isfinite(float(value)) and float(value) >= low
        except (TypeError, ValueError):
            ok = False
        if not ok:
            raise CalibrationError(f"{name} ({flag}): expected a finite number of px >= {low:g}, found {value!r}; "
                                   f"the default is {default:g}")


def table_bytes(samples: "BandSamples", grid_step_px: float, disp_step_px: float) -> int:
    """Size in bytes of the depth table ``xyz`` that :func:`build_band_tables` would build from ``samples``.

    From the shared dots alone (the grid over their bounding box, the largest
    disparity change between z_min and z_max): cheap, before anything is built.
    """
    shared = samples.shared
    left = np.where(shared[..., None], samples.left, np.nan)
    if not shared.any():
        return 0
    grid = _grid_over(left, grid_step_px)
    disp = np.where(shared, samples.right[..., 0] - samples.left[..., 0], np.nan)
    with np.errstate(invalid="ignore"):
        span = np.nanmax(np.abs(disp - disp[:1])) if np.isfinite(disp[1:] - disp[:1]).any() else 0.0
    j = int(np.ceil(float(span) / disp_step_px)) + 2
    return j * grid.nv * grid.nu * 3 * 4


def check_table_size(samples: "BandSamples", grid_step_px: float, disp_step_px: float,
                     limit_bytes: int = MAX_TABLE_BYTES) -> None:
    """Refuse steps that would make one band's depth table larger than ``limit_bytes``."""
    n = table_bytes(samples, grid_step_px, disp_step_px)
    if n > limit_bytes:
        raise CalibrationError(
            f"{samples.band}: grid step {grid_step_px:g} px and disparity step {disp_step_px:g} px would make a "
            f"depth table of {n / 2**20:,.0f} MiB; expected at most {limit_bytes / 2**20:,.0f} MiB per band; "
            f"use a coarser --grid-step or --disp-step (defaults 4 and 0.1)")


@dataclass(frozen=True)
class FrameLattices:
    """Dot lattices (rows, cols, 2) of both halves of one (z, band), and where the halves split."""

    left: NDArray[np.float64]
    right: NDArray[np.float64]
    split_px: int
    dots_left: int
    dots_right: int

    @property
    def shared(self) -> NDArray[np.bool_]:
        return np.isfinite(self.left[..., 0]) & np.isfinite(self.right[..., 0])


def check_band_label(image: NDArray, band: str, where: str) -> None:
    """Refuse a frame labelled ``band`` whose colours say another LED lit it.

    The dots are found in any channel (a green-lit frame's red channel, at a
    fifth of the brightness, still shows them), so a swapped label would
    calibrate without complaint into tables of the wrong band: no point of
    the real band would then get a depth. The test is the daemon's image
    check's ratio (:func:`prismdepth.formats.bands.channel_dominance`, the band's
    channel over the largest other, per stripe), taken loosely: only a frame
    where the labelled channel is outshone and another dominates is refused.
    """
    median = {b: float(np.median(channel_dominance(image, b))) for b in BANDS}
    lit = max(median, key=median.get)
    if lit != band and median[band] < 1.0 and median[lit] > 1.0:
        raise CalibrationError(
            f"{where}: labelled {band} but lit by {lit}, to judge by its colours (the {lit} channel is "
            f"{median[lit]:.1f}x the others, {band} {median[band]:.2f}x); expected the {band} LED's frame: fix "
            f"its band in capture.json or re-capture it")


def measure_frame(channel: NDArray[np.float32], target: Target, focal_px_hint: float, z_mm: float,
                  where: str = "") -> FrameLattices:
    """Detect, link and index the dots of both halves of one frame (or an average of frames).

    ``focal_px_hint`` only bounds the dot size searched for (it need not be accurate).
    """
    try:
        first, last, split = find_split(channel)
    except ValueError as exc:
        raise CalibrationError(f"{where}: {exc}") from None
    max_dot_px = 1.5 * target.dot_diameter_mm * focal_px_hint / z_mm
    out = []
    counts = []
    for name, cols in (("left", (0, first)), ("right", (last + 1, channel.shape[1]))):
        dots = detect_dots(channel, cols, max_dot_px)
        counts.append(len(dots))
        if dots.reference < 0 or len(dots) < MIN_SHARED_DOTS:
            _explain_dot_size(channel, cols, dots, target, focal_px_hint, z_mm, max_dot_px, name, where)
        if dots.reference < 0:
            raise CalibrationError(
                f"{where}: no reference dot (the dot with a white inner dot) found in the {name} half "
                f"among {len(dots)} dots; expected one dot with a hole; check that the board's centre is in "
                f"view of both halves, lit and in focus, and that its inner dot is not washed out or covered"
            )
        cand = dots.reference_candidates()
        if cand.size > 1 and dots.hole_fraction[cand[1]] > REFERENCE_MARGIN * dots.hole_fraction[cand[0]]:
            seen = ", ".join(f"({dots.uv_px[k, 0]:.0f}, {dots.uv_px[k, 1]:.0f}) px with "
                             f"{dots.hole_fraction[k]:.0%}" for k in cand[:4])
            raise CalibrationError(
                f"{where}: {cand.size} dots in the {name} half look like the reference dot (a hole of "
                f"{dots.hole_fraction[cand[0]]:.0%} and {dots.hole_fraction[cand[1]]:.0%} of their area): {seen}; "
                f"expected one clearly (the next best below {REFERENCE_MARGIN:.0%} of it); clean or cover the "
                f"other marks (glare or a print flaw inside a dot reads as an inner dot)")
        links = link_grid(dots.uv_px, dots.reference)
        outside = outside_grid(links, target.ref_row, target.ref_col, target.rows, target.cols)
        linked = int((links[:, 0] != UNLINKED).sum())
        if outside.sum() > max(3, 0.05 * linked):
            rr = links[links[:, 0] != UNLINKED, 0] + target.ref_row
            cc = links[links[:, 0] != UNLINKED, 1] + target.ref_col
            raise CalibrationError(
                f"{where}: {int(outside.sum())} of the {linked} dots linked in the {name} half fall outside the "
                f"declared {target.rows} x {target.cols} grid (they reach rows {rr.min()}..{rr.max()}, "
                f"cols {cc.min()}..{cc.max()} counted from the reference dot at row {target.ref_row}, col "
                f"{target.ref_col}); expected the target in capture.json to describe the board: check its rows, "
                f"cols and reference row/col")
        lattice = lattice_from_links(dots.uv_px, links, target.ref_row, target.ref_col, target.rows, target.cols)
        out.append(centroid_bias_correction(lattice, target.pitch_mm, 0.5 * target.dot_diameter_mm))
    lat = FrameLattices(out[0], out[1], split, counts[0], counts[1])
    n_shared = int(lat.shared.sum())
    if n_shared < MIN_SHARED_DOTS:
        raise CalibrationError(
            f"{where}: only {n_shared} dots are seen by both halves (need {MIN_SHARED_DOTS}); "
            f"is the board in the binocular region and the whole frame in focus?"
        )
    return lat


def _explain_dot_size(channel, cols, dots, target: Target, focal_px_hint: float, z_mm: float, max_dot_px: float,
                      name: str, where: str) -> None:
    """Raise with the blob sizes actually found when the dots are larger than ``focal_px_hint`` allows.

    The hint bounds the dot size searched for (the white-level closing and the
    size filter): a lens narrower than the hint assumes makes every dot "too
    big", and the frame looks like one without dots.
    """
    wide = detect_dots(channel, cols, 4.0 * max_dot_px)
    if len(wide) < max(MIN_SHARED_DOTS, 2 * len(dots)):
        return
    diam = wide.diameter_px
    if not np.median(diam) > 0.8 * max_dot_px:
        return
    suggest = float(np.median(diam)) * z_mm / target.dot_diameter_mm
    raise CalibrationError(
        f"{where}: the {name} half has {len(dots)} dots of the expected size (at most {max_dot_px:.1f} px across: "
        f"{target.dot_diameter_mm:g} mm dots at {z_mm:g} mm with a focal length of {focal_px_hint:.0f} px), but "
        f"{len(wide)} dot-like blobs of {np.median(diam):.1f} px (from {diam.min():.1f} to {diam.max():.1f} px); "
        f"the lens is narrower than assumed: pass its focal length in pixels at this frame size, "
        f"focal_px_hint (command line: prismdepth calibrate --focal-px; about {suggest:.0f} px for these dots)")


def collect_samples(cs: CaptureSet, focal_px_hint: float | None = None,
                    progress=None) -> tuple[dict[str, BandSamples], dict]:
    """Measure every (z, band) of a calibration capture set.

    Several frames of one (z, band) are averaged before detection. Raises
    :class:`CalibrationError` when the set lacks a band or a distance, or any
    (z, band) has no reference dot or too few shared dots.
    """
    cs.calibration_target()
    zs = cs.distances_mm()
    if len(zs) < 3:
        raise CalibrationError(f"{cs.root}: {len(zs)} calibration distance(s) {list(zs)}; need at least 3 "
                               f"(e.g. 600:1200:100) so depths between them can be interpolated")
    no_band = [b for b in BANDS if not cs.calibration_frames(band=b)]
    if no_band:
        raise CalibrationError(f"{cs.root}: band {', '.join(no_band)}: no frames; expected a frame lit by each of "
                               f"{', '.join(BANDS)} at every distance; capture the {' and '.join(no_band)} frames")
    missing = [(z, b) for z in zs for b in BANDS if not cs.calibration_frames(z_mm=z, band=b)]
    if missing:
        listed = ", ".join(f"z={z:g} {b}" for z, b in missing[:8])
        raise CalibrationError(f"{cs.root}: every distance needs a frame per band; missing: {listed}"
                               f"{' ...' if len(missing) > 8 else ''}; re-capture those or drop the distance")
    f_hint = focal_px_hint or 0.83 * cs.width  # ~62 degree field of view, as a Pi camera
    t = cs.target
    samples: dict[str, BandSamples] = {}
    info: dict = {"dots": {}}
    for band in BANDS:
        lefts, rights = [], []
        for z in zs:
            entries = cs.calibration_frames(z_mm=z, band=band)
            acc = None
            for e in entries:
                rgb = cs.load_image(e)
                check_band_label(rgb, band, f"{cs.root}: {e.file} (z = {z:g} mm)")
                img = band_channel(rgb, band)
                acc = img if acc is None else acc + img
            channel = acc / len(entries)
            lat = measure_frame(channel, t, f_hint, z, where=f"{cs.root} z={z:g} mm {band}")
            lefts.append(smooth(lat.left, fill_holes=True))
            rights.append(smooth(lat.right, fill_holes=True))
            info["dots"][f"{band}@{z:g}"] = {"left": lat.dots_left, "right": lat.dots_right,
                                             "shared": int(lat.shared.sum()), "frames": len(entries)}
            if progress:
                progress(f"  {band:5s} z={z:6.0f} mm: {lat.dots_left} + {lat.dots_right} dots, "
                         f"{int(lat.shared.sum())} in both halves ({len(entries)} frame(s))")
        samples[band] = BandSamples(band, np.asarray(zs, dtype=np.float64), np.stack(lefts), np.stack(rights))
    return samples, info


def _grid_over(lattices: NDArray[np.float64], step: float) -> GridSpec:
    pts = lattices.reshape(-1, 2)
    pts = pts[np.isfinite(pts[:, 0])]
    u0, v0 = np.floor(pts.min(axis=0) / step) * step
    u1, v1 = np.ceil(pts.max(axis=0) / step) * step
    return GridSpec(float(u0), float(v0), float(step), int(round((u1 - u0) / step)) + 1,
                    int(round((v1 - v0) / step)) + 1)


def shared_only(src: NDArray[np.float64], other: NDArray[np.float64]) -> NDArray[np.float64]:
    """``src`` (rows, cols, 2) with NaN where ``other`` has no dot: the dots both halves saw."""
    out = src.copy()
    out[~np.isfinite(other[..., 0])] = np.nan
    return out


def _map_through(src: NDArray[np.float64], dst: NDArray[np.float64], grid: GridSpec,
                 target: Target) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """For each z: grid points located in the src lattices -> the same fractional index in dst.

    Returns the dst positions (K, nv, nu, 2) and the board coordinates X, Y
    (K, nv, nu, 2) of that index: one lattice inversion serves both.
    """
    pts = grid.points()
    matches = np.full((src.shape[0], grid.nv, grid.nu, 2), np.nan)
    board = np.full_like(matches, np.nan)
    for k in range(src.shape[0]):
        r, c = invert_cubic(shared_only(src[k], dst[k]), pts)
        matches[k] = bicubic(shared_only(dst[k], src[k]), r, c).reshape(grid.nv, grid.nu, 2)
        x, y = target.dot_xy_mm(r, c)
        board[k, ..., 0] = np.asarray(x).reshape(grid.nv, grid.nu)
        board[k, ..., 1] = np.asarray(y).reshape(grid.nv, grid.nu)
    return matches, board


def _pchip_slopes(x: NDArray[np.float64], y: NDArray[np.float64]) -> NDArray[np.float64]:
    """Fritsch-Carlson monotone slopes along the last axis (x strictly increasing per row)."""
    h = np.diff(x, axis=-1)
    delta = np.diff(y, axis=-1) / h
    m = np.zeros_like(y)
    if y.shape[-1] == 2:
        m[..., 0] = m[..., 1] = delta[..., 0]
        return m
    w1 = 2 * h[..., 1:] + h[..., :-1]
    w2 = h[..., 1:] + 2 * h[..., :-1]
    same = delta[..., :-1] * delta[..., 1:] > 0
    with np.errstate(divide="ignore", invalid="ignore"):
        hm = (w1 + w2) / (w1 / delta[..., :-1] + w2 / delta[..., 1:])
    m[..., 1:-1] = np.where(same, hm, 0.0)
    # One-sided three-point ends, limited to keep monotonicity.
    for end, (d0, d1, h0, h1) in ((0, (delta[..., 0], delta[..., 1], h[..., 0], h[..., 1])),
                                  (-1, (delta[..., -1], delta[..., -2], h[..., -1], h[..., -2]))):
        e = ((2 * h0 + h1) * d0 - h0 * d1) / (h0 + h1)
        e = np.where(np.sign(e) != np.sign(d0), 0.0, e)
        e = np.where((np.sign(d0) != np.sign(d1)) & (np.abs(e) > np.abs(3 * d0)), 3 * d0, e)
        m[..., end] = e
    return m


def _pchip_eval(x, y, m, xq, extend=0.0):
    """Evaluate per-row PCHIP (rows along axis 0 of x/y/m: (P, K)) at xq (P, Q); NaN outside [x0, xK + extend]."""
    k = np.empty(xq.shape, dtype=np.int64)
    for p in range(x.shape[0]):
        k[p] = np.clip(np.searchsorted(x[p], xq[p], side="right") - 1, 0, x.shape[1] - 2)
    rows = np.arange(x.shape[0])[:, None]
    x0, x1 = x[rows, k], x[rows, k + 1]
    y0, y1 = y[rows, k], y[rows, k + 1]
    m0, m1 = m[rows, k], m[rows, k + 1]
    h = x1 - x0
    t = (xq - x0) / h
    h00 = (1 + 2 * t) * (1 - t) ** 2
    h10 = t * (1 - t) ** 2
    h01 = t * t * (3 - 2 * t)
    h11 = t * t * (t - 1)
    val = h00 * y0 + h10 * h * m0 + h01 * y1 + h11 * h * m1
    # Up to one table step past the last sample the end segment is extended,
    # so a trilinear read at exactly the last calibrated distance has both of
    # its neighbours; the off_max table stops lookups from going past it.
    outside = (xq < x[:, :1]) | (xq > x[:, -1:] + extend)
    return np.where(outside, np.nan, val), k, t


def build_band_tables(samples: BandSamples, target: Target, grid_step_px: float = 4.0,
                      disp_step_px: float = 0.1) -> BandTables:
    """Build the epipolar and depth tables of one band from its samples."""
    K = samples.z_mm.size
    if K < 2:
        raise CalibrationError(f"{samples.band}: need samples at 2 or more distances, found {K}")
    check_steps(grid_step_px, disp_step_px)
    left = np.stack([shared_only(samples.left[k], samples.right[k]) for k in range(K)])
    right = np.stack([shared_only(samples.right[k], samples.left[k]) for k in range(K)])
    grid = _grid_over(left, grid_step_px)
    back_grid = _grid_over(right, grid_step_px)
    epi, xy = _map_through(samples.left, samples.right, grid, target)  # (K, nv, nu, 2) each
    epi_back, _ = _map_through(samples.right, samples.left, back_grid, target)
    pts = grid.points().reshape(grid.nv, grid.nu, 2)
    disp = epi[..., 0] - pts[None, ..., 0]  # (K, nv, nu)
    valid = np.all(np.isfinite(disp), axis=0)
    dd = np.diff(disp, axis=0)
    sign = 1.0 if np.nanmedian(dd) > 0 else -1.0
    valid &= np.all(sign * dd > 1e-3, axis=0)  # strictly monotonic in z, or the cell is unusable
    disp0 = np.where(valid, disp[0], np.nan)
    offsets = sign * (disp - disp[0])  # (K, nv, nu), 0 at z_min, increasing
    off_max = np.where(valid, offsets[-1], np.nan)
    max_off = float(np.nanmax(off_max)) if valid.any() else 0.0
    J = int(np.ceil(max_off / disp_step_px)) + 2
    xq_all = np.arange(J) * disp_step_px
    xyz = np.full((J, grid.nv, grid.nu, 3), np.nan, dtype=np.float32)
    cells = np.argwhere(valid)
    if cells.size:
        x = offsets[:, cells[:, 0], cells[:, 1]].T  # (P, K)
        inv_z = np.broadcast_to(1.0 / samples.z_mm, x.shape).copy()
        m = _pchip_slopes(x, inv_z)
        xq = np.broadcast_to(xq_all, (x.shape[0], J))
        inv, k, _ = _pchip_eval(x, inv_z, m, xq, extend=1.01 * disp_step_px)
        z = 1.0 / inv
        # X, Y are linear in Z along a pixel's ray: interpolate them in Z.
        rows = np.arange(x.shape[0])[:, None]
        zk, zk1 = samples.z_mm[k], samples.z_mm[k + 1]
        w = (z - zk) / (zk1 - zk)
        for comp in (0, 1):
            val = xy[:, cells[:, 0], cells[:, 1], comp].T  # (P, K)
            xyz[:, cells[:, 0], cells[:, 1], comp] = (val[rows, k] * (1 - w) + val[rows, k + 1] * w).T
        xyz[:, cells[:, 0], cells[:, 1], 2] = z.T
    return BandTables(samples.band, samples.z_mm.copy(), grid, epi.astype(np.float32), back_grid,
                      epi_back.astype(np.float32), disp0.astype(np.float32), off_max.astype(np.float32),
                      float(disp_step_px), sign, xyz, samples.sparse(target))


def dense_lookup_numpy(t: BandTables, u: NDArray[np.float64], v: NDArray[np.float64],
                       disparity_px: NDArray[np.float64]) -> NDArray[np.float64]:
    """(X, Y, Z) (N, 3) at (u, v, disparity) from the depth table: bilinear disp0, then trilinear.

    The plain-numpy form of :func:`prismdepth.depth.lookup.lookup_dense`; NaN
    outside the calibrated volume.
    """
    g = t.grid
    fu = (u - g.u0) / g.step
    fv = (v - g.v0) / g.step
    d0 = bilinear(t.disp0[..., None].astype(np.float64), fv, fu)[:, 0]
    off_max = bilinear(t.off_max[..., None].astype(np.float64), fv, fu)[:, 0] / t.disp_step
    off = t.disp_sign * (disparity_px - d0) / t.disp_step
    # Within END_TOLERANCE_PX of the calibrated ends counts as at them.
    tol = END_TOLERANCE_PX / t.disp_step
    off = np.where((off < 0) & (off > -tol), 0.0, off)
    off = np.where((off > off_max) & (off < off_max + tol), off_max, off)
    J = t.xyz.shape[0]
    out = np.full((u.size, 3), np.nan)
    ok = np.isfinite(off) & (off >= 0) & (off <= J - 1) & (off <= off_max)
    j = np.minimum(np.floor(off[ok]).astype(np.int64), J - 2)
    w = (off[ok] - j)[:, None]
    vol = t.xyz.astype(np.float64)
    a = np.full((ok.sum(), 3), np.nan)
    b = np.full((ok.sum(), 3), np.nan)
    for s in np.unique(j):
        sel = j == s
        a[sel] = bilinear(vol[s], fv[ok][sel], fu[ok][sel])
        b[sel] = bilinear(vol[s + 1], fv[ok][sel], fu[ok][sel])
    out[ok] = a * (1 - w) + b * w
    return out


def leave_one_distance_out(samples: BandSamples, target: Target, **build) -> list[dict]:
    """Rebuild without each interior z_k and predict z_k's dots: the rig's accuracy from the board alone.

    Returns one row per calibrated distance: the number of dots predicted,
    median and RMS of |dZ|/Z, the largest |dZ| and the RMS of the X, Y error.
    The two end distances cannot be predicted without extrapolating; their
    rows say so (``points`` 0, NaN errors).
    """
    rows = []
    for k, z in enumerate(samples.z_mm):
        row = {"band": samples.band, "z_mm": float(z), "points": 0, "median_rel": float("nan"),
               "rms_rel": float("nan"), "max_abs_mm": float("nan"), "rms_xy_mm": float("nan")}
        if 0 < k < samples.z_mm.size - 1:
            tables = build_band_tables(samples.without(k), target, **build)
            rr, cc = np.nonzero(samples.shared[k])
            uv_l = samples.left[k, rr, cc]
            d = samples.right[k, rr, cc, 0] - uv_l[:, 0]
            xyz = dense_lookup_numpy(tables, uv_l[:, 0], uv_l[:, 1], d)
            ok = np.isfinite(xyz[:, 2])
            if ok.any():
                x, y = target.dot_xy_mm(rr[ok], cc[ok])
                rel = np.abs(xyz[ok, 2] - z) / z
                row.update(points=int(ok.sum()), median_rel=float(np.median(rel)),
                           rms_rel=float(np.sqrt(np.mean(rel**2))),
                           max_abs_mm=float(np.max(np.abs(xyz[ok, 2] - z))),
                           rms_xy_mm=float(np.sqrt(np.mean((xyz[ok, 0] - x) ** 2 + (xyz[ok, 1] - y) ** 2))))
        rows.append(row)
    return rows
