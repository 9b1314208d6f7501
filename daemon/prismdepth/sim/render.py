"""Physically based renderer of the bi-prism rig: full sensor frames under one LED.

For every pixel, ``supersample**2`` sub-pixel rays at each of ``wavelengths``
samples across the LED's spectrum leave the optical centre, are refracted
through the dispersive prism (Fresnel losses at both faces, total internal
reflection in the central band, the prism's aperture and its ground end
faces all as the trace in :mod:`prismdepth.optics.prism` gives them) and hit the
scene. The surface is lit by the LED itself (a Lambertian emitter at its
position, inverse-square falloff, shadows), reflects Lambertian, and the
camera's R, G and B channels respond by their spectral sensitivity and
crosstalk. Then the lens blur (PSF), vignetting (cos^4 and an extra radial
term), shot noise, read noise, optional Bayer mosaic + demosaic, and the ADC.

Ground truth (X, Y, Z of the surface seen at each pixel centre at the LED's
centre wavelength; NaN where nothing is seen) comes from the same trace.
"""

from __future__ import annotations

import os
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass

import cv2
import numpy as np
from numpy.typing import NDArray

from ..formats.bands import BANDS
from ..optics.prism import RAY_OK, PinholeCamera, trace_fast
from ..optics.rig import Rig, channel_response, led_wavelengths
from .scene import Scene

__all__ = ["Frame", "render_band", "trace_pixels", "ROW_CHUNK"]

#: Rows traced at once: small enough that a chunk's temporaries stay in cache (measured fastest at 4-12).
ROW_CHUNK = 8


@dataclass(frozen=True)
class Frame:
    """One rendered band frame.

    Attributes
    ----------
    image : ndarray, shape (H, W, 3), uint8 or uint16
        RGB as the camera gives it.
    truth_xyz_mm : ndarray, shape (H, W, 3), float32
        Scene point seen at each pixel centre (NaN where none).
    electrons : ndarray, shape (H, W, 3), float32
        Noise-free mean signal per channel, before the ADC (for tests and design).
    band : str
    """

    image: NDArray
    truth_xyz_mm: NDArray[np.float32]
    electrons: NDArray[np.float32]
    band: str


def trace_pixels(rig: Rig, camera: PinholeCamera, u_px: NDArray[np.float64], v_px: NDArray[np.float64],
                 wavelength_nm: float | NDArray[np.float64]):
    """Trace rays through pixels ``(u, v)`` (any shape, flattened) and the prism."""
    d = camera.pixel_to_ray(u_px, v_px)
    return trace_fast(rig.prism, d, wavelength_nm)


def _shade(rig: Rig, scene: Scene, band: str, origin: NDArray[np.float64], direction: NDArray[np.float64],
           ) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
    """Irradiance-weighted albedo seen along scene-side rays.

    Returns the RGB albedo (N, 3), the LED illumination factor (N,) in units of
    "a white surface 1 m from the LED, facing it" and the hit points (N, 3).
    """
    led = rig.leds[band]
    t, which = scene.hit(origin, direction)
    n = direction.shape[0]
    found = which >= 0
    t = np.where(found, t, 0.0)
    points = origin + t[:, None] * direction
    albedo = np.zeros((n, 3))
    normals = np.zeros((n, 3))
    for i, obj in enumerate(scene.objects):
        sel = np.flatnonzero(which == i)
        if sel.size:
            nrm, alb = obj.surface(points[sel])
            normals[sel] = nrm
            albedo[sel] = alb
    # Face the normal towards the viewer (planes may be given either way).
    flip = np.einsum("ij,ij->i", normals, direction) > 0
    normals[flip] *= -1.0
    led_pos = np.asarray(led.position_mm)
    to_led = led_pos - points
    r = np.sqrt(np.einsum("ij,ij->i", to_led, to_led))
    l_dir = to_led / r[:, None]
    cos_surface = np.clip(np.einsum("ij,ij->i", normals, l_dir), 0.0, None)
    # The LED faces +Z and emits as a Lambertian source: I(theta) = I0 cos(theta).
    cos_emit = np.clip(-l_dir[:, 2], 0.0, None)
    light = cos_surface * cos_emit * (1.0e6 / (r * r))
    if len(scene.objects) > 1:
        light[scene.occluded(points, led_pos)] = 0.0
    light[~found] = 0.0
    points[~found] = np.nan
    return albedo, light, points


def _spectral_albedo(rig: Rig, albedo_rgb: NDArray[np.float64], wavelength_nm: float) -> NDArray[np.float64]:
    """Reflectance at ``wavelength_nm`` from an RGB albedo, interpolated over the channel centres."""
    centres = np.asarray(rig.sensor.channel_centre_nm)
    order = np.argsort(centres)
    # Weight of each of the R, G, B albedos: a hat function over the sorted centres.
    weights = np.array([np.interp(wavelength_nm, centres[order], (order == c).astype(float)) for c in range(3)])
    return albedo_rgb @ weights


def render_band(rig: Rig, scene: Scene, band: str, *, width: int | None = None, height: int | None = None,
                seed: int = 0, noise: bool = True) -> Frame:
    """Render one full sensor frame of ``scene`` lit by the ``band`` LED alone.

    Parameters
    ----------
    rig : Rig
    scene : Scene
    band : {"red", "green", "blue"}
    width, height : int, optional
        Render size; defaults to the rig's sensor size. Smaller sizes keep the
        field of view (the focal length in pixels scales with the width).
    seed : int
        Seed of the sensor noise; the same seed gives the same bytes.
    noise : bool
        False renders the mean signal (no shot or read noise).
    """
    if band not in BANDS:
        raise ValueError(f"band must be one of {BANDS}, not {band!r}")
    camera = rig.pinhole(width, height)
    w, h = camera.width, camera.height
    led = rig.leds[band]
    s = rig.render.supersample
    offsets = (np.arange(s) + 0.5) / s - 0.5
    wavelengths, lam_weights = led_wavelengths(led, rig.render.wavelengths)
    response = channel_response(rig.sensor, wavelengths)  # (K, 3)

    us = np.arange(w, dtype=np.float64)

    def render_rows(r0: int) -> tuple[int, NDArray[np.float64], NDArray[np.float32]]:
        rows = np.arange(r0, min(h, r0 + ROW_CHUNK), dtype=np.float64)
        nr = rows.size
        # (nr, s_v, W, s_u) sub-pixel grid, flattened.
        vv = np.broadcast_to((rows[:, None] + offsets[None, :])[:, :, None, None], (nr, s, w, s))
        uu = np.broadcast_to((us[:, None] + offsets[None, :])[None, None, :, :], (nr, s, w, s))
        dirs = camera.pixel_to_ray(uu.ravel(), vv.ravel())
        acc = np.zeros((dirs.shape[0], 3))
        for k, lam in enumerate(wavelengths):
            tr = trace_fast(rig.prism, dirs, lam)
            ok = np.flatnonzero(tr.status == RAY_OK)
            if ok.size == 0:
                continue
            albedo, light, _ = _shade(rig, scene, band, tr.origin_mm[ok], tr.direction[ok])
            refl = _spectral_albedo(rig, albedo, lam)
            signal = refl * (light * led.signal_e_at_1m + rig.sensor.ambient_e) * tr.throughput[ok]
            acc[ok] += (lam_weights[k] * signal)[:, None] * response[k][None, :]
        chunk_e = acc.reshape(nr, s, w, s, 3).mean(axis=(1, 3))
        # Ground truth at the pixel centres, centre wavelength.
        uc, vc = np.meshgrid(us, rows)
        tr = trace_pixels(rig, camera, uc.ravel(), vc.ravel(), led.centre_nm)
        ok = np.flatnonzero(tr.status == RAY_OK)
        pts = np.full((uc.size, 3), np.nan)
        if ok.size:
            t, _ = scene.hit(tr.origin_mm[ok], tr.direction[ok])
            with np.errstate(invalid="ignore"):
                p = tr.origin_mm[ok] + t[:, None] * tr.direction[ok]
            p[~np.isfinite(t)] = np.nan
            pts[ok] = p
        return r0, chunk_e, pts.reshape(nr, w, 3).astype(np.float32)

    electrons = np.zeros((h, w, 3), dtype=np.float64)
    truth = np.full((h, w, 3), np.nan, dtype=np.float32)
    # Row chunks on a small thread pool: numpy and the nogil trace kernel
    # release the GIL for the heavy parts.
    with ThreadPoolExecutor(max_workers=min(4, os.cpu_count() or 1)) as pool:
        for r0, chunk_e, chunk_truth in pool.map(render_rows, range(0, h, ROW_CHUNK)):
            electrons[r0:r0 + chunk_e.shape[0]] = chunk_e
            truth[r0:r0 + chunk_e.shape[0]] = chunk_truth

    electrons *= _vignetting(rig, camera)[:, :, None]
    if rig.sensor.psf_sigma_px > 0:
        sigma = rig.sensor.psf_sigma_px * w / rig.camera.width
        electrons = cv2.GaussianBlur(electrons, (0, 0), sigmaX=sigma, sigmaY=sigma,
                                     borderType=cv2.BORDER_REFLECT)
    mean_e = electrons.astype(np.float32)
    image = _sensor_readout(rig, electrons, np.random.default_rng([seed, BANDS.index(band)]), noise)
    return Frame(image, truth, mean_e, band)


def _vignetting(rig: Rig, camera: PinholeCamera) -> NDArray[np.float64]:
    """Relative illumination (H, W): cos^4 of the field angle times the rig's extra falloff."""
    u, v = np.meshgrid(np.arange(camera.width, dtype=np.float64), np.arange(camera.height, dtype=np.float64))
    d = camera.pixel_to_ray(u.ravel(), v.ravel())
    cos4 = d[:, 2] ** 4
    r2 = ((u.ravel() - camera.cx_px) ** 2 + (v.ravel() - camera.cy_px) ** 2) / (
        (0.5 * camera.width) ** 2 + (0.5 * camera.height) ** 2)
    a2, a4 = rig.sensor.vignetting
    extra = np.clip(1.0 + a2 * r2 + a4 * r2 * r2, 0.0, None)
    return (cos4 * extra).reshape(camera.height, camera.width)


def _sensor_readout(rig: Rig, electrons: NDArray[np.float64], rng: np.random.Generator, noise: bool) -> NDArray:
    """Shot and read noise, optional Bayer mosaic, ADC and the stored bit depth."""
    sensor = rig.sensor
    h, w, _ = electrons.shape
    if sensor.bayer:
        # RGGB: each photosite collects one channel's charge.
        mosaic = np.empty((h, w))
        mosaic[0::2, 0::2] = electrons[0::2, 0::2, 0]
        mosaic[0::2, 1::2] = electrons[0::2, 1::2, 1]
        mosaic[1::2, 0::2] = electrons[1::2, 0::2, 1]
        mosaic[1::2, 1::2] = electrons[1::2, 1::2, 2]
        signal = mosaic
    else:
        signal = electrons
    signal = np.clip(signal, 0.0, None)
    if noise:
        if sensor.shot_noise:
            signal = rng.poisson(signal).astype(np.float64)
        signal = signal + rng.normal(0.0, sensor.read_noise_e, signal.shape)
    dn = np.clip(np.rint(signal * sensor.analogue_gain * sensor.max_dn / sensor.full_well_e), 0, sensor.max_dn)
    if sensor.bayer:
        # OpenCV names Bayer patterns by the second row's first two pixels:
        # RGGB is its "BG" pattern.
        raw16 = dn.astype(np.uint16)
        rgb = cv2.cvtColor(raw16, cv2.COLOR_BayerBG2RGB).astype(np.float64)
        dn = rgb
    if sensor.output_bits == 8:
        return np.rint(dn * (255.0 / sensor.max_dn)).astype(np.uint8)
    return (dn.astype(np.uint32) << (16 - sensor.bit_depth)).astype(np.uint16)
