#!/usr/bin/env python3
"""prismdepth's matcher alone on the Middlebury "motorcycle" pair, against OpenCV StereoBM and StereoSGBM.

The pair ships with scikit-image (``skimage.data.stereo_motorcycle()``: left,
right, ground-truth disparity; no download). It is rectified, so
prismdepth's matcher searches straight rows there: each selected point's
"curve" is the row segment from d_max to 0 px. Reported per method: the
points with a disparity, the density (those points over the pixels with
ground truth) and bad-1 / bad-2 (fraction of reported points more than 1 / 2
px from the ground truth), and the time.

    python scripts/bench_middlebury.py [--json]
"""

from __future__ import annotations

import argparse
import json
import sys
import time

import cv2
import numpy as np


def _score(name, d, gt, ms, candidates=None):
    valid = np.isfinite(gt)
    have = np.isfinite(d) & valid
    err = np.abs(d[have] - gt[have])
    row = {"method": name, "points": int(have.sum()), "density": float(have.sum() / valid.sum()),
           "bad1": float(np.mean(err > 1)) if err.size else float("nan"),
           "bad2": float(np.mean(err > 2)) if err.size else float("nan"), "ms": ms}
    if candidates is not None:
        row["candidates"] = candidates
    return row


def main(argv=None) -> int:
    from skimage.data import stereo_motorcycle

    from prismdepth.match import MatchParams, match_along_curves, select_points, texture_score

    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    left, right, gt = stereo_motorcycle()
    gt = np.where(np.isfinite(gt), gt, np.nan).astype(np.float64)
    gl = cv2.cvtColor(left, cv2.COLOR_RGB2GRAY)
    gr = cv2.cvtColor(right, cv2.COLOR_RGB2GRAY)
    h, w = gl.shape
    d_max = int(np.ceil(np.nanmax(gt) / 16.0)) * 16
    rows = []
    for name, matcher in (("opencv-stereobm", cv2.StereoBM_create(numDisparities=d_max, blockSize=15)),
                          ("opencv-stereosgbm", cv2.StereoSGBM_create(0, d_max, 5, P1=8 * 25, P2=32 * 25,
                                                                      uniquenessRatio=10, speckleWindowSize=100,
                                                                      speckleRange=1,
                                                                      mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY))):
        matcher.compute(gl, gr)
        t0 = time.perf_counter()
        raw = matcher.compute(gl, gr)
        ms = 1000 * (time.perf_counter() - t0)
        d = np.where(raw >= 0, raw / 16.0, np.nan)
        rows.append(_score(name, d, gt, ms))
    # prismdepth: texture score, one point per 5x5 cell, ZNCC along the row (x - d_max .. x), reverse check skipped.
    fl = gl.astype(np.float32) / 255.0
    fr = gr.astype(np.float32) / 255.0
    params = MatchParams(radius_px=6, margin_px=4.0)
    for label, cell in (("prismdepth-matcher", 5), ("prismdepth-matcher-cell1", 1)):
        t0 = time.perf_counter()
        score = texture_score(fl, params.radius_px)
        mask = np.ones_like(fl, dtype=bool)
        pts = select_points(score, mask, cell, 0.02).astype(np.float64)
        n = pts.shape[0]
        k = d_max + 1
        curves = np.empty((n, k, 2))
        curves[:, :, 0] = pts[:, :1] - np.arange(k)[None, :]
        curves[:, :, 1] = pts[:, 1:2]
        m = match_along_curves(fl, fr, pts, curves, params)
        ms = 1000 * (time.perf_counter() - t0)
        d = np.full((h, w), np.nan)
        ok = m.ok & np.isfinite(m.u_px)
        d[pts[ok, 1].astype(int), pts[ok, 0].astype(int)] = pts[ok, 0] - m.u_px[ok]
        rows.append(_score(label, d, gt, ms, candidates=int(n)))
    if args.json:
        print(json.dumps(rows, indent=1))
        return 0
    print(f"Middlebury motorcycle {w}x{h}, disparities 0..{d_max}")
    print(f"{'method':26s} {'points':>7s} {'density':>8s} {'bad-1':>7s} {'bad-2':>7s} {'ms':>7s}")
    for r in rows:
        print(f"{r['method']:26s} {r['points']:7d} {100 * r['density']:7.2f}% {100 * r['bad1']:6.2f}% "
              f"{100 * r['bad2']:6.2f}% {r['ms']:7.0f}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
