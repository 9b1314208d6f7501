"""Every depth method behind one call, so one depth file format and one scorer serve them all.

``method`` names are the ``method`` field of ``scripts/bench_accuracy.py --json``:

* ``model-free-dense``, ``model-free-paper``: the model-free tables
  (:mod:`prismdepth.depth.band`), dense or the paper's lookup; bands fused;
* ``virtual-stereo-sgbm`` (``+prefilter``, ``+wls``): the halves as a
  conventional stereo pair (:mod:`prismdepth.baselines.virtual_stereo`), one band;
* ``angle-per-pixel``, ``angle-per-pixel-circular``: the model-free
  matcher's matches triangulated analytically (:mod:`prismdepth.baselines.angle_per_pixel`),
  each band fitted to its calibration dots, bands fused.

Any of them takes ``+corrected`` with an error model
(:mod:`prismdepth.baselines.errormodel`).
"""

from __future__ import annotations

from dataclasses import dataclass, replace
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..calib.dots import find_split
from ..depth.band import depth_band
from ..depth.cycle import depth_cycle, fuse_results
from ..depth.fuse import fusion_order
from ..depth.params import DepthParams
from ..errors import PrismDepthError
from ..formats.bands import band_channel
from ..formats.capture import read_capture_set
from ..formats.depthfile import write_cycles
from .angle_per_pixel import AngleModel, fit_angle_model, triangulate
from .errormodel import ErrorModel, board_pairs, fit_error_model, load_error_model
from .paper_lookup import lookup_paper_band

__all__ = ["METHODS", "MethodPoints", "load_method", "depth_method", "fit_method_error_model", "calibration_cycles",
           "depth_capture_set", "nearest_per_cycle", "calibrate_method", "fit_and_save_correction"]

METHODS = ("model-free-dense", "model-free-paper", "virtual-stereo-sgbm", "virtual-stereo-sgbm+prefilter",
           "virtual-stereo-sgbm+wls", "virtual-stereo-sgbm+prefilter+wls", "angle-per-pixel",
           "angle-per-pixel-circular")


@dataclass(frozen=True)
class MethodPoints:
    """One R/G/B cycle's points by one method (formats.md's columns, without seq)."""

    u_px: NDArray[np.float64]
    v_px: NDArray[np.float64]
    xyz_mm: NDArray[np.float64]
    n_bands: NDArray[np.uint8]
    sigma_mm: NDArray[np.float64]
    #: which band's frame (u, v) refers to, per point (scorers read that band's truth)
    band: NDArray[np.str_] | None = None

    def __len__(self) -> int:
        return int(self.u_px.size)


def _check(method: str) -> str:
    base = method.removesuffix("+corrected")
    if base not in METHODS:
        raise PrismDepthError(f"unknown method {method!r}; expected one of {', '.join(METHODS)} "
                              f"(optionally with +corrected)")
    return base


def load_method(method: str, tables_dir: str | Path) -> Any:
    """What a method needs at run time: the model-free tables, or a virtual-stereo calibration."""
    base = _check(method)
    if base.startswith("virtual-stereo"):
        from .virtual_stereo import load_calibration

        return load_calibration(tables_dir)
    from ..formats.tables import load_tables

    return load_tables(tables_dir)


def _angle_models(tables, images: dict[str, NDArray], variant: str, cache: dict) -> dict[str, AngleModel]:
    key = ("angle", variant)
    if key not in cache:
        models = {}
        for band, img in images.items():
            if band not in tables.bands:
                continue
            first, last, _ = find_split(band_channel(img, band))
            models[band] = fit_angle_model(tables.samples[band], tables.target, (first, last), img.shape[1], variant)
        cache[key] = models
    return cache[key]


def depth_method(method: str, calib: Any, images: dict[str, NDArray], cache: dict | None = None,
                 params: Any = None, per_band_points: dict[str, int] | None = None) -> MethodPoints:
    """Points of one R/G/B cycle (``{band: RGB image}``) by ``method``.

    ``calib`` comes from :func:`load_method`; ``cache`` (a dict the caller
    keeps across cycles) holds what depends on the calibration only;
    ``params`` are the method's (:class:`~prismdepth.depth.params.DepthParams`
    or :class:`~prismdepth.baselines.virtual_stereo.SgbmParams`; default its
    defaults). The model-free methods add each band's points to
    ``per_band_points`` (band -> count), if given.
    """
    base = _check(method)
    cache = {} if cache is None else cache
    if base.startswith("model-free"):
        lookup = lookup_paper_band if base == "model-free-paper" else None
        fused, per_band = depth_cycle(calib, images, params or DepthParams(), cache, lookup=lookup)
        if per_band_points is not None:
            for b, r in per_band.items():
                per_band_points[b] = per_band_points.get(b, 0) + len(r.u_px)
        return MethodPoints(fused.u_px, fused.v_px, fused.xyz_mm, fused.n_bands, fused.sigma_mm,
                            _anchor_bands(fused, images))
    if base.startswith("virtual-stereo"):
        from .virtual_stereo import SgbmParams, depth_virtual_stereo

        prm = params or SgbmParams(prefilter=("median",) if "+prefilter" in base else (), wls="+wls" in base)
        if calib.band not in images:
            raise PrismDepthError(f"virtual stereo was calibrated on {calib.band} but this cycle has "
                                  f"{', '.join(images)} only")
        p = depth_virtual_stereo(calib, images[calib.band], prm, cache)
        n = len(p.u_px)
        return MethodPoints(p.u_px, p.v_px, p.xyz_mm, np.ones(n, np.uint8), np.full(n, np.nan),
                            np.full(n, calib.band))
    # angle-per-pixel: the model-free matcher's matches, triangulated analytically
    variant = "circular" if base.endswith("circular") else "linear"
    models = _angle_models(calib, images, variant, cache)
    # No depth-edge guard: it tests each fused point against the model-free depths of its
    # neighbours within 10 %, and the analytic triangulation scatters by more than that, so
    # it left 0-17 points of a textured scene (and bench-b's error model nothing to fit).
    prm = replace(params or DepthParams(), edge_guard=False)
    per_band = {}
    for band in fusion_order(models):
        r = depth_band(calib, band, images[band], prm, cache)
        xyz = triangulate(models[band], r.u_px, r.v_px, r.u_px + r.disparity_px)
        ok = np.all(np.isfinite(xyz), axis=1) & (xyz[:, 2] > 0)
        sig = models[band].fit_rms_rel * np.abs(xyz[:, 2])
        per_band[band] = replace(r.select(ok), xyz_mm=xyz[ok], sigma_mm=sig[ok])
    fused = fuse_results(per_band, prm)
    return MethodPoints(fused.u_px, fused.v_px, fused.xyz_mm, fused.n_bands, fused.sigma_mm,
                        _anchor_bands(fused, images))


def _anchor_bands(fused, images) -> NDArray[np.str_]:
    order = fusion_order(images)
    return np.array([order[i] if 0 <= i < len(order) else order[0] for i in np.asarray(fused.source)])


def fit_method_error_model(method: str, calib: Any, calibration_cycles: dict[float, dict[str, NDArray]],
                           cache: dict | None = None) -> ErrorModel:
    """Fit paper 001's correction for ``method`` on the fronto-parallel calibration frames.

    ``calibration_cycles`` maps each board distance (mm) to its ``{band: image}``.
    """
    cache = {} if cache is None else cache
    zs = sorted(calibration_cycles)
    measured = [board_pairs(z, depth_method(method, calib, calibration_cycles[z], cache).xyz_mm[:, 2]) for z in zs]
    return fit_error_model(zs, measured, method.removesuffix("+corrected"))


def calibration_cycles(cs) -> dict[float, dict[str, NDArray]]:
    """{z: {band: image}} of a fronto-parallel calibration set (first frame of each (z, band))."""
    out: dict[float, dict[str, NDArray]] = {}
    for z in cs.distances_mm():
        for e in cs.calibration_frames(z_mm=z):
            out.setdefault(z, {}).setdefault(e.band, cs.load_image(e))
    return out


def depth_capture_set(method: str, tables_dir: str | Path, captures: str | Path, out: str | Path,
                      correct: str | Path | None = None, params: Any = None) -> dict:
    """``prismdepth depth``: every R/G/B cycle of a scene set by ``method``, written as formats.md's npz.

    ``method`` is one of :data:`METHODS` (``model-free-dense`` is ``prismdepth depth``'s own); ``correct``
    an error model fitted by ``prismdepth calibrate --correct``; ``params`` as :func:`depth_method`'s.
    Returns :func:`~prismdepth.formats.depthfile.write_cycles`' summary plus ``method``, ``corrected``
    and, for the model-free methods, ``per_band`` (band -> points before fusion).
    """
    model = load_error_model(correct) if correct else None
    if model is not None and model.method and model.method != method.removesuffix("+corrected"):
        raise PrismDepthError(f"{correct} corrects {model.method} but --method is {method}; fit one for this "
                              f"method with prismdepth calibrate --method {method} --correct FILE")
    calib = load_method(method, tables_dir)
    cs = read_capture_set(captures)
    if hasattr(calib, "check_frame_size"):
        calib.check_frame_size(cs.width, cs.height, f"capture set {captures}")
    cache: dict = {}
    per_band: dict[str, int] | None = {} if _check(method).startswith("model-free") else None

    def one_cycle(images):
        p = depth_method(method, calib, images, cache, params, per_band_points=per_band)
        if model is not None:
            p = replace(p, xyz_mm=model.correct_points(p.xyz_mm))
        return p

    summary = {**write_cycles(cs, out, one_cycle), "method": method, "corrected": model is not None and model.order > 0}
    if per_band is not None:
        summary["per_band"] = per_band
    return summary


def nearest_per_cycle(depth_npz: str | Path, **kw) -> list[dict]:
    """The nearest object of every cycle of a depth file, as dicts (``seq`` added)."""
    from ..depth.nearest import nearest_object

    d = np.load(depth_npz)
    out = []
    for seq in np.unique(d["seq"]):
        sel = d["seq"] == seq
        out.append({"seq": int(seq), **nearest_object(d["x_mm"][sel], d["y_mm"][sel], d["z_mm"][sel], **kw).to_dict()})
    return out


def fit_and_save_correction(method: str, calib: Any, captures: str | Path, out: str | Path) -> str:
    """Fit ``method``'s error model on a fronto-parallel calibration set, write it; returns a summary line."""
    from .errormodel import save_error_model

    model = fit_method_error_model(method, calib, calibration_cycles(read_capture_set(captures)))
    save_error_model(out, model)
    cv = ", ".join(f"order {k}: {100 * v:.3f} %" for k, v in model.cv_rms_rel.items())
    return f"wrote error model {out} for {method}: order {model.order} chosen (held-out RMS |dZ|/Z: {cv})"


def calibrate_method(method: str, captures: str | Path, out: str | Path, *, posed: str | Path | None = None,
                     correct: str | Path | None = None, **model_free) -> str:
    """``prismdepth calibrate --method M``: virtual-stereo (needs ``posed``) or the model-free tables, and an
    optional error model for ``method``; returns what was written."""
    if method == "virtual-stereo" or method.startswith("virtual-stereo-"):
        from .virtual_stereo import run_virtual_stereo_calibration

        if not posed:
            raise PrismDepthError("calibrate --method virtual-stereo needs --posed DIR: the board at tilted poses "
                                  "(prismdepth simulate calibration --poses standard --bands green ...)")
        calib = run_virtual_stereo_calibration(captures, posed, out)
        r = calib.report
        lines = [f"wrote {out}/virtual_stereo.json: {len(r['views'])} views, mean reprojection error "
                 f"{r['overall_mean_error_px']:.3f} px (RMS left {r['rms_left_px']:.3f}, right "
                 f"{r['rms_right_px']:.3f}, stereo {r['rms_stereo_px']:.3f}), baseline {r['baseline_mm']:.2f} mm"]
        name = "virtual-stereo-sgbm" if method == "virtual-stereo" else method
    else:
        from ..calib.run import run_calibration

        _check(method if method != "model-free" else "model-free-dense")
        calib, _ = run_calibration(captures, out, plots=False, **model_free)
        lines = [f"wrote tables {out} (id {calib.table_id})"]
        name = "model-free-dense" if method == "model-free" else method
    if correct:
        lines.append(fit_and_save_correction(name, calib, captures, correct))
    return "\n".join(lines)
