#!/usr/bin/env python3
"""Accuracy of model-free calibration + depth on simulated rigs other than the test rig.

For each rig (packaged ``bench-a`` and ``bench-b`` by default: other lens,
prism gap, misalignment and noise than the default rig the tests use):
simulate a calibration set at 600..1200 mm, calibrate, then render scenes --
textured planes inside and outside the calibrated range, a slanted plane, a
low-texture plane and a sphere and a box before a wall -- and score every
band and the fused points against the renderer's per-pixel ground truth,
with the dense table and with the paper's lookup.

Renders and tables are cached under ``--work`` (default the checkout's ``out/bench``), so a
second run only recomputes depth. Prints a table, or with ``--json`` a list of
rows with ``rig``, ``scene``, ``band`` (or ``fused``), ``lookup``, ``points``,
``median_rel``, ``rms_rel``, ``outlier_frac`` (|dZ|/Z > 5 %).

With ``--methods`` (default all) it also runs every method of
:mod:`prismdepth.baselines.methods` -- virtual-stereo SGBM (with pre-filter, WLS when
opencv-contrib is there), angle-per-pixel linear and circular, model-free
dense and paper lookup -- raw and with paper 001's error model, on the same
renders; those rows carry ``method``, ``section`` = ``methods`` and
``cycle_ms``. Existing rows carry ``method`` too (``model-free-dense`` or
``model-free-paper``).

``--markdown`` prints daemon/docs/baselines.md's comparison tables instead; ``--from-json
A.json,B.json --markdown`` renders them from saved ``--json`` output (one run
per rig, or WLS rows from a venv with opencv-contrib) without recomputing.

``--scenes`` restricts the scenes (default all); the calibrations and error
models are the same whatever the scenes. ``--edge-guard off`` and
``--edge-radius-px R`` change the depth-edge guard (prismdepth.depth.edges) of the
model-free rows of the first table only (``DepthParams.edge_guard`` and
``edge_radius_px``), ``--min-zncc Z`` their matcher's threshold
(``DepthParams.min_zncc``), ``--refine-radius-px R`` its refinement patch
(``DepthParams.refine_radius_px``; 6 refines with the search's patch)
and ``--illumination-block-px B`` its local-mean normalisation
(``DepthParams.illumination_block_px``; 0: off);
the ``--methods`` rows always use the defaults.

    python scripts/bench_accuracy.py [--rigs bench-a,bench-b] [--scenes S,...] [--size 1640x1232]
                                     [--methods all|none|M,...] [--json|--markdown]
    python scripts/bench_accuracy.py --from-json out/a.json,out/b.json --markdown
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import os
import platform
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from prismdepth.baselines.paper_lookup import lookup_paper_band
from prismdepth.calib.run import run_calibration
from prismdepth.depth.cycle import depth_cycle
from prismdepth.depth.params import DepthParams
from prismdepth.formats.capture import read_capture_set
from prismdepth.formats.tables import load_tables
from prismdepth.optics.rig import load_rig
from prismdepth.sim.scene import Plane, Scene, Texture, load_scene
from prismdepth.sim.simulate import simulate_calibration, simulate_scene

#: The cache of renders and tables the benchmark scripts share: this checkout's out/bench, wherever a script is
#: run from (relative to the working directory, a run from elsewhere re-rendered everything, ~9 min).
DEFAULT_WORK = Path(__file__).resolve().parent.parent / "out" / "bench"

CAL_Z = [600.0, 700.0, 800.0, 900.0, 1000.0, 1100.0, 1200.0]


def _plane(z_mm: float, texture: str = "photo:astronaut", mm_per_px: float = 0.7, normal=(0.0, 0.0, -1.0)) -> Scene:
    n = np.asarray(normal, dtype=float)
    return Scene(f"plane-{z_mm:g}", (Plane(np.array([0.0, 0.0, z_mm]), n / np.linalg.norm(n), (3000.0, 3000.0),
                                           Texture.parse(texture, mm_per_px)),))


def scenes() -> dict[str, tuple[Scene, str]]:
    """name -> (scene, kind); kind 'inside' or 'outside' the calibrated range."""
    out: dict[str, tuple[Scene, str]] = {}
    for z in (650.0, 820.0, 980.0, 1130.0):  # between the calibration distances
        out[f"plane-{z:g}"] = (_plane(z), "inside")
    for z in (480.0, 1450.0):
        out[f"plane-{z:g}-outside"] = (_plane(z), "outside")
    out["slanted-30deg"] = (_plane(900.0, "photo:chelsea", 0.7, (0.5, 0.0, -0.8660254)), "inside")
    out["low-texture"] = (_plane(900.0, "photo:moon", 1.5), "inside")
    out["sphere-box-wall"] = (load_scene("default"), "inside")
    return out


def _score(rel: np.ndarray) -> dict:
    if rel.size == 0:
        return {"points": 0, "median_rel": math.nan, "rms_rel": math.nan, "outlier_frac": math.nan}
    return {"points": int(rel.size), "median_rel": float(np.median(rel)), "rms_rel": float(np.sqrt(np.mean(rel**2))),
            "outlier_frac": float(np.mean(rel > 0.05))}


def run(rig_name: str, work: Path, size: tuple[int, int] | None, log, baselines: list[str] | None = None,
        only: list[str] | None = None, guard: dict | None = None, wavelengths: int | None = None) -> list[dict]:
    """Every scene (or those named in ``only``) of one rig: model-free rows, then ``baselines``' rows.

    ``guard``: DepthParams fields of the edge guard for the model-free rows (default: the defaults).
    ``wavelengths``: render (calibration and scenes) with this many wavelengths per band instead of
    the rig's own; the renders then go to their own directory (``<rig>-w<N>``), never mixed with the
    rig's.
    """
    rig = load_rig(rig_name)
    w, h = size or (None, None)
    root = work / rig_name
    if wavelengths is not None:
        rig = dataclasses.replace(rig, render=dataclasses.replace(rig.render, wavelengths=wavelengths))
        rig_name = f"{rig_name}-w{wavelengths}"  # the rows say which renders they come from
        root = work / rig_name
    cal = root / "calibration"
    if not (cal / "capture.json").exists():
        log(f"[{rig_name}] simulating the calibration set ...")
        simulate_calibration(rig, CAL_Z, cal, width=w, height=h, seed=101, overwrite=True, progress=None)
    tables_dir = root / "tables"
    if (not (tables_dir / "tables.json").exists()
            or (tables_dir / "tables.json").stat().st_mtime < (cal / "capture.json").stat().st_mtime):
        log(f"[{rig_name}] calibrating ...")
        run_calibration(cal, tables_dir, progress=None, plots=False, overwrite=True)  # stale: the renders are newer
    tables = load_tables(tables_dir)
    rows = []
    cache: dict = {}
    for name, (scene, kind) in _selected(only).items():
        sdir = root / "scenes" / name
        if not (sdir / "capture.json").exists():
            log(f"[{rig_name}] rendering {name} ...")
            simulate_scene(rig, scene, sdir, width=w, height=h, seed=202, overwrite=True, progress=None)
        images, truth = _scene_inputs(sdir)
        for lookup in ("dense", "paper"):
            t0 = time.perf_counter()
            prm = DepthParams(**{k: v for k, v in (guard or {}).items() if v is not None or k == "edge_radius_px"})
            fused, per_band = depth_cycle(tables, images, prm, cache,
                                          lookup=lookup_paper_band if lookup == "paper" else None)
            ms = 1000 * (time.perf_counter() - t0)
            log(f"[{rig_name}] {name} model-free {lookup}: {len(fused)} points, {ms:.0f} ms")
            order = list(per_band)
            for band, r in per_band.items():
                # The nearest pixel's truth (the points are not on pixel centres)
                zt = truth[band][np.rint(r.v_px).astype(int), np.rint(r.u_px).astype(int), 2]
                rel = np.abs(r.xyz_mm[:, 2] - zt) / zt if kind == "inside" else np.full(len(r.u_px), np.inf)
                rows.append({"rig": rig_name, "scene": name, "kind": kind, "band": band, "lookup": lookup,
                             "method": f"model-free-{lookup}",
                             **_score(rel[np.isfinite(zt)] if kind == "inside" else rel)})
            zt = np.full(len(fused), np.nan)
            for i, band in enumerate(order):
                sel = fused.source == i
                zt[sel] = truth[band][np.rint(fused.v_px[sel]).astype(int), np.rint(fused.u_px[sel]).astype(int), 2]
            rel = np.abs(fused.xyz_mm[:, 2] - zt) / zt
            row = {"rig": rig_name, "scene": name, "kind": kind, "band": "fused", "lookup": lookup,
                   "method": f"model-free-{lookup}",
                   **_score(rel[np.isfinite(rel)] if kind == "inside" else np.full(len(fused), np.inf)),
                   "cycle_ms": ms, "edge_guard": prm.edge_guard, "edge_radius_px": prm.edge_radius_px,
                   "min_zncc": prm.min_zncc, "refine_radius_px": prm.refine_radius_px,
                   "illumination_block_px": prm.illumination_block_px}
            if len(fused):
                row["n_bands_mean"] = float(np.mean(fused.n_bands))
            rows.append(row)
    if baselines:
        rows += run_baselines(rig_name, rig, root, tables, size, baselines, log, only)
    return rows


def _selected(only: list[str] | None) -> dict[str, tuple[Scene, str]]:
    """scenes(), or those of them named in ``only`` (in scenes()' order)."""
    all_scenes = scenes()
    if only is None:
        return all_scenes
    unknown = [n for n in only if n not in all_scenes]
    if unknown:
        raise ValueError(f"unknown scene(s) {', '.join(unknown)}; expected any of {', '.join(all_scenes)}")
    return {n: v for n, v in all_scenes.items() if n in only}


def _scene_inputs(sdir: Path) -> tuple[dict, dict]:
    """The first cycle of a rendered scene: {band: image} and {band: ground-truth xyz_mm}."""
    cs = read_capture_set(sdir)
    truth_files = cs.extra["simulation"]["truth"]
    frames = cs.scene_cycles()[0]
    images = {b: cs.load_image(e[0]) for b, e in frames.items()}
    truth = {b: np.load(cs.root / truth_files[e[0].file])["xyz_mm"] for b, e in frames.items()}
    return images, truth


def _method_score(pts, truth: dict, kind: str) -> dict:
    if kind != "inside":
        return _score(np.full(len(pts), np.inf))
    zt = np.full(len(pts), np.nan)
    for band in np.unique(pts.band) if len(pts) else ():
        sel = pts.band == band
        zt[sel] = truth[band][np.rint(pts.v_px[sel]).astype(int), np.rint(pts.u_px[sel]).astype(int), 2]
    rel = np.abs(pts.xyz_mm[:, 2] - zt) / zt
    return _score(rel[np.isfinite(rel)])


def run_baselines(rig_name: str, rig, root: Path, tables, size, methods: list[str], log,
                  only: list[str] | None = None) -> list[dict]:
    """Every method of prismdepth.baselines.methods on the same renders, raw and with paper 001's error model.

    Rows carry ``method`` (``+corrected`` when the error model was applied),
    ``band`` (``fused`` or the one band a method uses) and ``cycle_ms``. The
    error model of each method is fitted on the fronto-parallel calibration
    set (the model-free tables' own input), its order chosen by leave one
    distance out; its evidence goes into rows with ``scene`` = ``error-model``.
    """
    from dataclasses import replace

    from prismdepth.baselines.methods import calibration_cycles, depth_method, fit_method_error_model
    from prismdepth.baselines.virtual_stereo import load_calibration, run_virtual_stereo_calibration, wls_available
    from prismdepth.errors import ErrorModelError
    from prismdepth.sim.simulate import STANDARD_POSES

    w, h = size or (None, None)
    cycles = calibration_cycles(read_capture_set(root / "calibration"))
    calibs = {}
    rows = []
    if any(m.startswith("virtual-stereo") for m in methods):
        posed = root / "posed"
        if not (posed / "capture.json").exists():
            log(f"[{rig_name}] rendering the posed calibration set (green, {len(STANDARD_POSES)} poses) ...")
            simulate_calibration(rig, [], posed, bands=("green",), width=w, height=h, seed=303, overwrite=True,
                                 progress=None, poses=STANDARD_POSES)
        vs_dir = root / "virtual-stereo"
        if not (vs_dir / "virtual_stereo.json").exists() or (vs_dir / "virtual_stereo.json").stat().st_mtime < max(
                (posed / "capture.json").stat().st_mtime, (root / "calibration" / "capture.json").stat().st_mtime):
            log(f"[{rig_name}] virtual-stereo calibration ...")
            run_virtual_stereo_calibration(root / "calibration", posed, vs_dir)
        vs = load_calibration(vs_dir)
        r = vs.report
        rows.append({"rig": rig_name, "scene": "calibration", "kind": "report", "band": vs.band,
                     "method": "virtual-stereo-sgbm", "overall_mean_error_px": r["overall_mean_error_px"],
                     "rms_left_px": r["rms_left_px"], "rms_right_px": r["rms_right_px"],
                     "rms_stereo_px": r["rms_stereo_px"], "extrinsics_from": r.get("extrinsics_from"),
                     "baseline_mm": r["baseline_mm"], "views": len(r["views"]),
                     "mean_error_per_view_left_px": r["mean_error_per_view_left_px"],
                     "mean_error_per_view_right_px": r["mean_error_per_view_right_px"]})
    for m in methods:
        if "+wls" in m and not wls_available():
            rows.append({"rig": rig_name, "scene": "*", "kind": "skipped", "band": "green", "method": m,
                         "skipped": "opencv-contrib (cv2.ximgproc) is not installed"})
            continue
        calibs[m] = vs if m.startswith("virtual-stereo") else tables
    models = {}
    for m, calib in calibs.items():
        cache: dict = {}
        t0 = time.perf_counter()
        try:
            em = fit_method_error_model(m, calib, cycles, cache)
        except ErrorModelError as exc:
            log(f"[{rig_name}] {m}: no error model ({exc})")
            continue
        log(f"[{rig_name}] {m}: error model order {em.order} ({time.perf_counter() - t0:.0f} s)")
        models[m] = (em, cache)
        rows.append({"rig": rig_name, "scene": "error-model", "kind": "report", "band": "-", "method": m,
                     "order": em.order, "cv_rms_rel": em.cv_rms_rel, "loo": em.loo})
    for name, (scene, kind) in _selected(only).items():
        images, truth = _scene_inputs(root / "scenes" / name)
        for m, calib in calibs.items():
            cache = models[m][1] if m in models else {}
            depth_method(m, calib, images, cache)  # warm: JIT, maps, fitted angle models
            t0 = time.perf_counter()
            pts = depth_method(m, calib, images, cache)
            ms = 1000 * (time.perf_counter() - t0)
            log(f"[{rig_name}] {name} {m}: {len(pts)} points, {ms:.0f} ms")
            band = "fused" if not m.startswith("virtual-stereo") else calib.band
            rows.append({"rig": rig_name, "scene": name, "kind": kind, "band": band, "method": m,
                         "section": "methods", **_method_score(pts, truth, kind), "cycle_ms": ms})
            if m in models and models[m][0].order > 0:
                fixed = replace(pts, xyz_mm=models[m][0].correct_points(pts.xyz_mm))
                rows.append({"rig": rig_name, "scene": name, "kind": kind, "band": band, "method": m + "+corrected",
                             "section": "methods", "order": models[m][0].order, **_method_score(fixed, truth, kind),
                             "cycle_ms": ms})
    return rows


def main(argv=None) -> int:
    from prismdepth.baselines.methods import METHODS

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rigs", default="bench-a,bench-b")
    parser.add_argument("--size", default=None, help="render size WxH (default: the rigs' 1640x1232)")
    parser.add_argument("--work", default=str(DEFAULT_WORK),
                        help="cache of renders and tables (default: the checkout's out/bench)")
    parser.add_argument("--methods", default="all",
                        help=f"comma-separated methods to compare (default all: {', '.join(METHODS)}); "
                             f"'none' gives the model-free rows only")
    parser.add_argument("--scenes", default=None, metavar="S[,S...]",
                        help=f"comma-separated scenes to run (default all: {', '.join(scenes())})")
    parser.add_argument("--edge-guard", choices=("on", "off"), default="on",
                        help="the depth-edge guard of the model-free rows (not of the --methods rows)")
    parser.add_argument("--edge-radius-px", type=float, default=None,
                        help="its radius, px (default 2 (match radius + 1) + cell_px = 19)")
    parser.add_argument("--wavelengths", type=int, default=None,
                        help="render with this many wavelengths per band (1: no dispersion inside a band); "
                             "renders go to <work>/<rig>-w<N>")
    parser.add_argument("--min-zncc", type=float, default=None,
                        help="the matcher's lowest accepted ZNCC for the model-free rows (default 0.8)")
    parser.add_argument("--refine-radius-px", type=int, default=None,
                        help="DepthParams.refine_radius_px of the model-free rows (default: DepthParams')")
    parser.add_argument("--illumination-block-px", type=int, default=None,
                        help="DepthParams.illumination_block_px of the model-free rows (default: "
                             "DepthParams'; 0 off)")
    parser.add_argument("--json", action="store_true")
    parser.add_argument("--markdown", action="store_true",
                        help="print daemon/docs/baselines.md's comparison tables (markdown) instead of the text table")
    parser.add_argument("--from-json", default=None, metavar="FILE[,FILE...]",
                        help="render rows saved by --json (e.g. one file per rig) instead of running")
    args = parser.parse_args(argv)
    if args.from_json:
        rows = [r for f in args.from_json.split(",") for r in json.loads(Path(f).read_text())]
        print(format_markdown(rows) if args.markdown else format_methods(rows))
        return 0
    warnings.simplefilter("ignore", RuntimeWarning)
    size = tuple(int(x) for x in args.size.split("x")) if args.size else None
    methods = [] if args.methods == "none" else list(METHODS) if args.methods == "all" else args.methods.split(",")
    bad = [m for m in methods if m not in METHODS]
    if bad:
        parser.error(f"--methods: unknown {bad}; expected any of {', '.join(METHODS)}, 'all' or 'none'")
    only = args.scenes.split(",") if args.scenes else None
    try:
        _selected(only)
    except ValueError as exc:
        parser.error(f"--scenes: {exc}")

    def log(m):
        print(m, file=sys.stderr, flush=True)

    rows = []
    for rig in args.rigs.split(","):
        rows += run(rig, Path(args.work), size, log, methods, only,
                    {"edge_guard": args.edge_guard == "on", "edge_radius_px": args.edge_radius_px,
                     "min_zncc": args.min_zncc,
                     **({"refine_radius_px": args.refine_radius_px} if args.refine_radius_px else {}),
                     **({"illumination_block_px": args.illumination_block_px}
                        if args.illumination_block_px is not None else {})},
                    wavelengths=args.wavelengths)
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    if args.markdown:
        print(format_markdown(rows))
        return 0
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    print(f"{'rig':8s} {'scene':22s} {'band':6s} {'lookup':6s} {'points':>6s} {'median':>8s} {'RMS':>8s} {'>5%':>7s}")
    for r in rows:
        if "lookup" not in r:
            continue
        if r["kind"] == "outside":
            print(f"{r['rig']:8s} {r['scene']:22s} {r['band']:6s} {r['lookup']:6s} {r['points']:6d}"
                  f"   (outside the calibrated range: every point is an error)")
            continue
        print(f"{r['rig']:8s} {r['scene']:22s} {r['band']:6s} {r['lookup']:6s} {r['points']:6d} "
              f"{100 * r['median_rel']:7.3f}% {100 * r['rms_rel']:7.3f}% {100 * r['outlier_frac']:6.2f}%")
    if methods:
        print()
        print(format_methods(rows))
    return 0


def format_methods(rows: list[dict]) -> str:
    """The comparison table: every method per rig and scene, then the reports behind it."""
    lines = [f"{'rig':8s} {'scene':20s} {'method':40s} {'band':6s} {'points':>6s} {'median':>8s} {'RMS':>8s} "
             f"{'>5%':>7s} {'ms/cycle':>9s}"]
    for r in rows:
        if r.get("section") != "methods":
            continue
        head = f"{r['rig']:8s} {r['scene']:20s} {r['method']:40s} {r['band']:6s} {r['points']:6d}"
        if r["kind"] == "outside":
            lines.append(f"{head}   (outside the calibrated range: every point is an error) {r['cycle_ms']:9.0f}")
        elif r["points"]:
            lines.append(f"{head} {100 * r['median_rel']:7.3f}% {100 * r['rms_rel']:7.3f}% "
                         f"{100 * r['outlier_frac']:6.2f}% {r['cycle_ms']:9.0f}")
        else:
            lines.append(f"{head} {'':27s} {r['cycle_ms']:9.0f}")
    for r in rows:
        if r.get("kind") == "skipped":
            lines.append(f"{r['rig']}: {r['method']} skipped: {r['skipped']}")
        elif r.get("scene") == "calibration":
            lines.append(f"{r['rig']}: virtual stereo ({r['views']} views, {r['band']}): mean reprojection error "
                         f"{r['overall_mean_error_px']:.3f} px (per view, left "
                         f"{min(r['mean_error_per_view_left_px']):.2f}..{max(r['mean_error_per_view_left_px']):.2f}, "
                         f"right {min(r['mean_error_per_view_right_px']):.2f}.."
                         f"{max(r['mean_error_per_view_right_px']):.2f}); RMS left {r['rms_left_px']:.3f}, right "
                         f"{r['rms_right_px']:.3f}, stereo {r['rms_stereo_px']:.3f} px; extrinsics from "
                         f"{r['extrinsics_from']}; baseline {r['baseline_mm']:.2f} mm")
        elif r.get("scene") == "error-model":
            cv = ", ".join(f"{k}: {100 * v:.3f}%" for k, v in r["cv_rms_rel"].items())
            loo = ", ".join(f"{x['z_mm']:.0f}: {100 * x['rms_rel_before']:.2f}->{100 * x['rms_rel_after']:.2f}%"
                            for x in r["loo"])
            lines.append(f"{r['rig']}: error model {r['method']}: order {r['order']} (held-out RMS by order {cv}); "
                         f"per held-out distance {loo}")
    return "\n".join(lines)


def _pct(x: float, digits: int = 2) -> str:
    return "-" if x is None or not math.isfinite(x) else f"{100 * x:.{digits}f} %"


CONVENTIONAL = ("virtual-stereo", "angle-per-pixel")


def format_markdown(rows: list[dict]) -> str:
    """daemon/docs/baselines.md's tables: every method per rig and in-range scene (raw and with the error model), the
    target per rig and scene, the out-of-range scenes, and what was skipped."""
    meth = [r for r in rows if r.get("section") == "methods"]
    raw = [r for r in meth if not r["method"].endswith("+corrected")]
    fixed = {(r["rig"], r["scene"], r["method"].removesuffix("+corrected")): r
             for r in meth if r["method"].endswith("+corrected")}
    green = {(r["rig"], r["scene"]): r for r in rows
             if r.get("section") is None and r.get("band") == "green" and r.get("lookup") == "dense"}
    em = {(r["rig"], r["method"]): r["order"] for r in rows if r.get("scene") == "error-model"}
    out = ["| rig | scene | method | band | points | median | RMS | > 5 % | ms/cycle | corrected: order | median | RMS "
           "| > 5 % |", "| --- | --- | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in raw:
        if r["kind"] != "inside":
            continue
        c = fixed.get((r["rig"], r["scene"], r["method"]))
        tail = (f"{c['order']} | {_pct(c['median_rel'])} | {_pct(c['rms_rel'])} | {_pct(c['outlier_frac'], 1)}"
                if c else "0 (= raw) | | | " if em.get((r["rig"], r["method"])) == 0 else "no fit | | | ")
        out.append(f"| {r['rig']} | {r['scene']} | {r['method']} | {r['band']} | {r['points']:,} | "
                   f"{_pct(r['median_rel'])} | {_pct(r['rms_rel'])} | {_pct(r['outlier_frac'], 1)} | "
                   f"{r['cycle_ms']:.0f} | {tail} |")
    out += ["", "| rig | scene | model-free-dense RMS (green only) | best conventional RMS (method) | ratio | target "
            "(>= 2x) |", "| --- | --- | ---: | ---: | ---: | --- |"]
    for rig, scene in dict.fromkeys((r["rig"], r["scene"]) for r in raw if r["kind"] == "inside"):
        mf = next(r for r in raw if (r["rig"], r["scene"], r["method"]) == (rig, scene, "model-free-dense"))
        conv = [r for r in meth if (r["rig"], r["scene"]) == (rig, scene) and r["method"].startswith(CONVENTIONAL)
                and r["points"] and math.isfinite(r["rms_rel"])]
        best = min(conv, key=lambda r: r["rms_rel"])
        ratio = best["rms_rel"] / mf["rms_rel"]
        g = green.get((rig, scene))
        out.append(f"| {rig} | {scene} | {_pct(mf['rms_rel'])} ({_pct(g['rms_rel']) if g else '-'}) | "
                   f"{_pct(best['rms_rel'])} ({best['method']}) | {ratio:.1f}x | "
                   f"{'met' if ratio >= 2 else '**not met**'} |")
    outside = [r for r in raw if r["kind"] == "outside"]
    if outside:
        names = list(dict.fromkeys(r["method"] for r in outside))
        out += ["", "Outside the calibrated range every reported point is an error (points reported):", "",
                "| rig | scene | " + " | ".join(names) + " |", "| --- | --- |" + " ---: |" * len(names)]
        for rig, scene in dict.fromkeys((r["rig"], r["scene"]) for r in outside):
            n = {r["method"]: r["points"] for r in outside if (r["rig"], r["scene"]) == (rig, scene)}
            out.append(f"| {rig} | {scene} | " + " | ".join(f"{n.get(m, '-')}" for m in names) + " |")
    notes = [f"- {r['rig']}: {r['method']} skipped: {r['skipped']}" for r in rows if r.get("kind") == "skipped"]
    return "\n".join(out + ([""] + notes if notes else []))


if __name__ == "__main__":
    sys.exit(main())
