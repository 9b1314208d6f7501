"""Design figures of a bi-prism rig, computed by tracing rays: pure maths, no I/O.

What a designer wants to know before building (paper section 3.1): where the
dark band of total internal reflection falls on the sensor, which part of the
scene both halves see (the binocular region) and which image columns see it,
how far each LED band is deviated and how far red and blue images of one
point lie apart, how disparity changes with distance and what depth
resolution follows from a given matching precision.

Conventions: the *left* half is the half at smaller column index (as
``prismdepth.capture/1`` defines it); disparity is ``u_right - u_left`` of
the two images of one scene point, in pixels.
"""

from __future__ import annotations

import math
from dataclasses import asdict, dataclass

import numpy as np
from numpy.typing import NDArray

from ..formats.bands import BANDS
from .prism import RAY_OK, PinholeCamera, trace_fast
from .rig import Rig

__all__ = ["project_points", "DesignReport", "design_report", "format_report", "plot_report"]

LEFT, RIGHT = -1, +1


def _intersect_z(origin: NDArray[np.float64], direction: NDArray[np.float64], z_mm: NDArray[np.float64]):
    t = (z_mm - origin[:, 2]) / direction[:, 2]
    return origin[:, :2] + t[:, None] * direction[:, :2], t


def _plane_xy(tr, z_mm) -> NDArray[np.float64]:
    """(X, Y) where traced rays meet the planes ``Z = z_mm``; NaN where the ray does not see the scene."""
    xy, t = _intersect_z(tr.origin_mm, tr.direction, np.asarray(z_mm, dtype=np.float64))
    bad = (tr.status != RAY_OK) | ~(t > 0)
    xy[bad] = np.nan
    return xy


def _trace_to_plane(rig: Rig, camera: PinholeCamera, u, v, wavelength_nm: float, z_mm):
    """(X, Y) where pixel rays meet the planes ``Z = z_mm``, and the leg each ray left by."""
    tr = trace_fast(rig.prism, camera.pixel_to_ray(u, v), wavelength_nm)
    return _plane_xy(tr, z_mm), tr.face


def project_points(rig: Rig, camera: PinholeCamera, points_mm: NDArray[np.float64], wavelength_nm: float,
                   half: int, tol_px: float = 1e-6) -> NDArray[np.float64]:
    """Pixel positions (N, 2) where scene points appear in one half of the image.

    Inverts the forward trace by Newton's method on ``(u, v) -> (X, Y)`` at
    each point's depth, starting from the nearest ray of a coarse grid over
    that half. NaN where the half does not see the point (outside its field,
    in the TIR band, or off the sensor).

    Parameters
    ----------
    points_mm : ndarray, shape (N, 3)
        Scene points in the camera frame.
    wavelength_nm : float
    half : {-1, +1}
        -1 for the left half (smaller columns), +1 for the right half.
    """
    pts = np.atleast_2d(np.asarray(points_mm, dtype=np.float64))
    n = pts.shape[0]
    step = max(4.0, camera.width / 160.0)
    gu, gv = np.meshgrid(np.arange(0.0, camera.width, step), np.arange(0.0, camera.height, step))
    gu, gv = gu.ravel(), gv.ravel()
    tr = trace_fast(rig.prism, camera.pixel_to_ray(gu, gv), wavelength_nm)
    keep = (tr.status == RAY_OK) & (tr.face == half)  # the left half's rays leave by the left leg
    go, gd, gu, gv = tr.origin_mm[keep], tr.direction[keep], gu[keep], gv[keep]
    uv = np.full((n, 2), np.nan)
    if go.shape[0] == 0:
        return uv
    for i in range(n):
        t = (pts[i, 2] - go[:, 2]) / gd[:, 2]
        xy = go[:, :2] + t[:, None] * gd[:, :2]
        err = np.where(t > 0, np.sum((xy - pts[i, :2]) ** 2, axis=1), np.inf)
        j = int(np.argmin(err))
        uv[i] = gu[j], gv[j]
    z = pts[:, 2]
    h = 1e-3
    active = np.ones(n, dtype=bool)
    for _ in range(30):
        idx = np.flatnonzero(active & np.isfinite(uv[:, 0]))
        if idx.size == 0:
            break
        u0, v0 = uv[idx, 0], uv[idx, 1]
        uu = np.concatenate([u0, u0 + h, u0])
        vv = np.concatenate([v0, v0, v0 + h])
        xy, face = _trace_to_plane(rig, camera, uu, vv, wavelength_nm, np.concatenate([z[idx]] * 3))
        m = idx.size
        f0, fu, fv = xy[:m], xy[m:2 * m], xy[2 * m:]
        res = f0 - pts[idx, :2]
        ju = (fu - f0) / h
        jv = (fv - f0) / h
        det = ju[:, 0] * jv[:, 1] - jv[:, 0] * ju[:, 1]
        du = -(jv[:, 1] * res[:, 0] - jv[:, 0] * res[:, 1]) / det
        dv = -(-ju[:, 1] * res[:, 0] + ju[:, 0] * res[:, 1]) / det
        # Damp long steps: far from the solution the map is strongly curved near the TIR edge.
        scale = np.minimum(1.0, 50.0 / np.maximum(np.hypot(du, dv), 1e-12))
        bad = ~np.isfinite(du) | ~np.isfinite(dv) | (face[:m] != half)
        uv[idx[bad]] = np.nan
        good = ~bad
        uv[idx[good], 0] += du[good] * scale[good]
        uv[idx[good], 1] += dv[good] * scale[good]
        converged = good & (np.hypot(du, dv) < tol_px)
        active[idx[converged]] = False
    out = ~((uv[:, 0] >= -0.5) & (uv[:, 0] <= camera.width - 0.5)
            & (uv[:, 1] >= -0.5) & (uv[:, 1] <= camera.height - 0.5))
    uv[out | active] = np.nan
    return uv


@dataclass(frozen=True)
class BandFigures:
    """Design figures of one LED band (angles in degrees, positions in px, lengths in mm)."""

    band: str
    wavelength_nm: float
    refractive_index: float
    tir_columns: tuple[float, float]  #: first and last column of the dark band on the centre row
    deviation_deg: tuple[float, float]  #: (left, right) half: deviation of the ray that sees the axis point
    z_mm: tuple[float, ...]
    binocular_x_mm: tuple[tuple[float, float], ...]  #: X extent seen by both halves at each z (Y = 0)
    left_columns: tuple[tuple[float, float], ...]  #: columns of the left half that see it
    right_columns: tuple[tuple[float, float], ...]
    disparity_px: tuple[float, ...]  #: u_right - u_left of the point (0, 0, z)
    baseline_eff_mm: tuple[float, ...]  #: b_eff = |d disparity / d(1/z)| / f
    depth_resolution_mm: tuple[float, ...]  #: z^2 * delta_d / (f * b_eff)


@dataclass(frozen=True)
class DesignReport:
    rig: str
    width: int
    height: int
    focal_length_px: float
    matching_precision_px: float
    bands: tuple[BandFigures, ...]
    #: (left, right) half: column shift of the image of (0, 0, z_mid) from blue to red
    dispersion_red_blue_px: tuple[float, float]
    dispersion_z_mm: float

    def to_dict(self) -> dict:
        return asdict(self)


def _binocular(u: NDArray[np.float64], tr, z_mm: float):
    """X extent seen by both halves at depth z, and the columns that see it, from the rays ``tr`` of columns ``u``."""
    x = _plane_xy(tr, np.full_like(u, z_mm))[:, 0]
    face = tr.face
    left = (face == -1) & np.isfinite(x)
    right = (face == 1) & np.isfinite(x)
    if not left.any() or not right.any():
        return (math.nan, math.nan), (math.nan, math.nan), (math.nan, math.nan)
    lo = max(np.nanmin(x[left]), np.nanmin(x[right]))
    hi = min(np.nanmax(x[left]), np.nanmax(x[right]))
    if lo >= hi:
        return (math.nan, math.nan), (math.nan, math.nan), (math.nan, math.nan)

    def cols(mask):
        sel = mask & (x >= lo) & (x <= hi)
        return (float(u[sel].min()), float(u[sel].max())) if sel.any() else (math.nan, math.nan)

    return (float(lo), float(hi)), cols(left), cols(right)


def _deviation_deg(rig: Rig, camera: PinholeCamera, uv: NDArray[np.float64], lam: float) -> float:
    if not np.all(np.isfinite(uv)):
        return math.nan
    d_in = camera.pixel_to_ray(uv[:1, 0], uv[:1, 1])
    tr = trace_fast(rig.prism, d_in, lam)
    c = float(np.clip(np.dot(d_in[0], tr.direction[0]), -1.0, 1.0))
    return math.degrees(math.acos(c))


def design_report(rig: Rig, z_mm=(600, 700, 800, 900, 1000, 1100, 1200), matching_precision_px: float = 0.1,
                  width: int | None = None, height: int | None = None) -> DesignReport:
    """Trace the rig and compute its design figures (see module docstring).

    Parameters
    ----------
    z_mm : sequence of float
        Distances at which to report the binocular region, disparity and resolution.
    matching_precision_px : float
        The matcher's disparity precision, Delta d in ``Delta Z = Z^2 Delta d / (f b_eff)``.
    """
    camera = rig.pinhole(width, height)
    z = np.asarray(sorted(float(v) for v in z_mm))
    f = camera.fx_px
    bands = []
    proj: dict[str, tuple[NDArray, NDArray]] = {}
    for band in BANDS:
        lam = rig.leds[band].centre_nm
        n = float(rig.prism.index(lam))
        u = np.arange(0.0, camera.width, 0.25)
        tr = trace_fast(rig.prism, camera.pixel_to_ray(u, np.full_like(u, camera.cy_px)), lam)
        dark = u[tr.status != RAY_OK]
        mid = dark[(dark > 0.25 * camera.width) & (dark < 0.75 * camera.width)]
        tir = (float(mid.min()), float(mid.max())) if mid.size else (math.nan, math.nan)
        # Disparity of the axis point at each z (and at 1/z +- 1 % for the derivative).
        pts = np.zeros((3 * z.size, 3))
        inv = np.concatenate([1.0 / z, 1.0 / z * 1.01, 1.0 / z * 0.99])
        pts[:, 2] = 1.0 / inv
        uv_l = project_points(rig, camera, pts, lam, LEFT)
        uv_r = project_points(rig, camera, pts, lam, RIGHT)
        disp = uv_r[:, 0] - uv_l[:, 0]
        m = z.size
        dd_dinv = (disp[m:2 * m] - disp[2 * m:]) / (inv[m:2 * m] - inv[2 * m:])
        b_eff = np.abs(dd_dinv) / f
        res = z**2 * matching_precision_px / (f * b_eff)
        proj[band] = (uv_l[:m], uv_r[:m])
        bino = [_binocular(u, tr, zz) for zz in z]  # the centre row's rays, traced once above
        imid = m // 2
        bands.append(BandFigures(
            band=band, wavelength_nm=lam, refractive_index=n, tir_columns=tir,
            deviation_deg=(_deviation_deg(rig, camera, uv_l[imid:imid + 1], lam),
                           _deviation_deg(rig, camera, uv_r[imid:imid + 1], lam)),
            z_mm=tuple(z.tolist()),
            binocular_x_mm=tuple(b[0] for b in bino),
            left_columns=tuple(b[1] for b in bino), right_columns=tuple(b[2] for b in bino),
            disparity_px=tuple(disp[:m].tolist()), baseline_eff_mm=tuple(b_eff.tolist()),
            depth_resolution_mm=tuple(res.tolist()),
        ))
    imid = z.size // 2
    shift = (float(proj["red"][0][imid, 0] - proj["blue"][0][imid, 0]),
             float(proj["red"][1][imid, 0] - proj["blue"][1][imid, 0]))
    return DesignReport(rig.name, camera.width, camera.height, f, matching_precision_px, tuple(bands),
                        shift, float(z[imid]))


def format_report(rep: DesignReport) -> str:
    """The report as the text ``prismdepth design`` prints."""
    lines = [
        f"rig {rep.rig}: {rep.width}x{rep.height}, f = {rep.focal_length_px:.1f} px, "
        f"matching precision {rep.matching_precision_px:g} px",
        "",
        "band    lambda  n       dark TIR band (cols)   deviation L / R (deg)",
    ]
    for b in rep.bands:
        lines.append(f"{b.band:<7} {b.wavelength_nm:5.0f}   {b.refractive_index:.4f}  "
                     f"{b.tir_columns[0]:7.1f} .. {b.tir_columns[1]:7.1f}     "
                     f"{b.deviation_deg[0]:6.2f} / {b.deviation_deg[1]:6.2f}")
    lines += ["", f"red-blue dispersion shift of the point (0, 0, {rep.dispersion_z_mm:g}): "
              f"left half {rep.dispersion_red_blue_px[0]:+.2f} px, right half {rep.dispersion_red_blue_px[1]:+.2f} px"]
    for b in rep.bands:
        lines += ["", f"{b.band}: z (mm)  binocular X (mm)      left cols          right cols         "
                  "disparity (px)  b_eff (mm)  dZ (mm)"]
        for i, z in enumerate(b.z_mm):
            bx, lc, rc = b.binocular_x_mm[i], b.left_columns[i], b.right_columns[i]
            lines.append(f"  {z:7.0f}   {bx[0]:7.1f} .. {bx[1]:6.1f}   {lc[0]:6.1f} .. {lc[1]:6.1f}   "
                         f"{rc[0]:6.1f} .. {rc[1]:6.1f}   {b.disparity_px[i]:12.2f}   {b.baseline_eff_mm[i]:8.2f}"
                         f"   {b.depth_resolution_mm[i]:6.3f}")
    return "\n".join(lines)


def plot_report(rep: DesignReport, path: str) -> None:
    """Draw the binocular region (X extent vs Z) and disparity vs Z per band into a PNG."""
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        raise RuntimeError("--plot needs matplotlib: pip install 'prismdepth[dev]' "
                           "(or pip install matplotlib)") from None
    colours = {"red": "tab:red", "green": "tab:green", "blue": "tab:blue"}
    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 4.5))
    for b in rep.bands:
        z = np.asarray(b.z_mm)
        bx = np.asarray(b.binocular_x_mm)
        ax1.fill_betweenx(z, bx[:, 0], bx[:, 1], color=colours[b.band], alpha=0.15)
        ax1.plot(bx[:, 0], z, color=colours[b.band], label=f"{b.band} ({b.wavelength_nm:.0f} nm)")
        ax1.plot(bx[:, 1], z, color=colours[b.band])
        ax2.plot(z, b.disparity_px, "o-", color=colours[b.band], label=b.band)
    ax1.set_xlabel("X (mm)")
    ax1.set_ylabel("Z (mm)")
    ax1.set_title("binocular region (Y = 0)")
    ax1.legend()
    ax2.set_xlabel("Z (mm)")
    ax2.set_ylabel("disparity u_R - u_L (px)")
    ax2.set_title("disparity of the axis point")
    ax2.legend()
    fig.suptitle(f"rig {rep.rig}, {rep.width}x{rep.height}")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
    plt.close(fig)
