#!/usr/bin/env python3
"""Accuracy of model-free calibration + depth on simulated rigs other than the test rig.

For each rig (packaged ``bench-a`` and ``bench-b`` by default: other lens,
prism gap, misalignment and noise than the default rig the tests use):
simulate a calibration set at 600..1200 mm, calibrate, then render scenes --
textured planes inside and outside the calibrated range, a slanted plane, a
low-texture plane and a sphere and a box before a wall -- and score every
band and the fused points against the renderer's per-pixel ground truth,
with the dense table and with the paper's lookup.

Renders and tables are cached under ``--work`` (default ``out/bench``), so a
second run only recomputes depth. Prints a table, or with ``--json`` a list of
rows with ``rig``, ``scene``, ``band`` (or ``fused``), ``lookup``, ``points``,
``median_rel``, ``rms_rel``, ``outlier_frac`` (|dZ|/Z > 5 %).

    python scripts/bench_accuracy.py [--rigs bench-a,bench-b] [--size 1640x1232] [--json]
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import sys
import time
import warnings
from pathlib import Path

import numpy as np

from prismdepth.calibrate import run_calibration
from prismdepth.capture import read_capture_set
from prismdepth.depth import DepthParams, depth_cycle
from prismdepth.rig import load_rig
from prismdepth.scene import Plane, Scene, Texture, load_scene
from prismdepth.simulate import simulate_calibration, simulate_scene
from prismdepth.tables import load_tables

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


def run(rig_name: str, work: Path, size: tuple[int, int] | None, log) -> list[dict]:
    rig = load_rig(rig_name)
    w, h = size or (None, None)
    root = work / rig_name
    cal = root / "calibration"
    if not (cal / "capture.json").exists():
        log(f"[{rig_name}] simulating the calibration set ...")
        simulate_calibration(rig, CAL_Z, cal, width=w, height=h, seed=101, overwrite=True, progress=None)
    tables_dir = root / "tables"
    if not (tables_dir / "tables.json").exists() or (tables_dir / "tables.json").stat().st_mtime < (cal / "capture.json").stat().st_mtime:
        log(f"[{rig_name}] calibrating ...")
        run_calibration(cal, tables_dir, progress=None, plots=False)
    tables = load_tables(tables_dir)
    rows = []
    cache: dict = {}
    for name, (scene, kind) in scenes().items():
        sdir = root / "scenes" / name
        if not (sdir / "capture.json").exists():
            log(f"[{rig_name}] rendering {name} ...")
            simulate_scene(rig, scene, sdir, width=w, height=h, seed=202, overwrite=True, progress=None)
        cs = read_capture_set(sdir)
        truth_files = cs.extra["simulation"]["truth"]
        frames = cs.scene_cycles()[0]
        images = {b: cs.load_image(e[0]) for b, e in frames.items()}
        truth = {b: np.load(cs.root / truth_files[e[0].file])["xyz_mm"] for b, e in frames.items()}
        for lookup in ("dense", "paper"):
            t0 = time.perf_counter()
            fused, per_band = depth_cycle(tables, images, DepthParams(lookup=lookup), cache)
            ms = 1000 * (time.perf_counter() - t0)
            order = list(per_band)
            for band, r in per_band.items():
                zt = truth[band][r.v_px.astype(int), r.u_px.astype(int), 2]
                rel = np.abs(r.xyz_mm[:, 2] - zt) / zt if kind == "inside" else np.full(len(r.u_px), np.inf)
                rows.append({"rig": rig_name, "scene": name, "kind": kind, "band": band, "lookup": lookup,
                             **_score(rel[np.isfinite(zt)] if kind == "inside" else rel)})
            zt = np.full(len(fused), np.nan)
            for i, band in enumerate(order):
                sel = fused.source == i
                zt[sel] = truth[band][fused.v_px[sel].astype(int), fused.u_px[sel].astype(int), 2]
            rel = np.abs(fused.xyz_mm[:, 2] - zt) / zt
            row = {"rig": rig_name, "scene": name, "kind": kind, "band": "fused", "lookup": lookup,
                   **_score(rel[np.isfinite(rel)] if kind == "inside" else np.full(len(fused), np.inf)),
                   "cycle_ms": ms}
            if len(fused):
                row["n_bands_mean"] = float(np.mean(fused.n_bands))
            rows.append(row)
    return rows


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rigs", default="bench-a,bench-b")
    parser.add_argument("--size", default=None, help="render size WxH (default: the rigs' 1640x1232)")
    parser.add_argument("--work", default="out/bench", help="cache of renders and tables (default out/bench)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    warnings.simplefilter("ignore", RuntimeWarning)
    size = tuple(int(x) for x in args.size.split("x")) if args.size else None
    log = (lambda m: print(m, file=sys.stderr, flush=True))
    rows = []
    for rig in args.rigs.split(","):
        rows += run(rig, Path(args.work), size, log)
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(f"machine: {platform.machine()}, {os.cpu_count()} cores, Python {platform.python_version()}")
    print(f"{'rig':8s} {'scene':22s} {'band':6s} {'lookup':6s} {'points':>6s} {'median':>8s} {'RMS':>8s} {'>5%':>7s}")
    for r in rows:
        if r["kind"] == "outside":
            print(f"{r['rig']:8s} {r['scene']:22s} {r['band']:6s} {r['lookup']:6s} {r['points']:6d}"
                  f"   (outside the calibrated range: every point is an error)")
            continue
        print(f"{r['rig']:8s} {r['scene']:22s} {r['band']:6s} {r['lookup']:6s} {r['points']:6d} "
              f"{100 * r['median_rel']:7.3f}% {100 * r['rms_rel']:7.3f}% {100 * r['outlier_frac']:6.2f}%")
    return 0


if __name__ == "__main__":
    sys.exit(main())
