#!/usr/bin/env python3
"""prismdepth's matcher alone on the Middlebury "motorcycle" pair, against OpenCV StereoBM and StereoSGBM.

The pair ships with scikit-image (``skimage.data.stereo_motorcycle()``: left,
right, ground-truth disparity; no download). It is rectified, so
prismdepth's row search (:func:`prismdepth.depth.match.row_search`) runs on it
as it is: each selected point's span is the row segment from d_max to 0 px,
with DepthParams' patch, margin, thresholds and refinement (no illumination
flattening: both images have the same gain). Reported per method: the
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

    from prismdepth.depth.candidates import select_points, texture_score
    from prismdepth.depth.corr import MAX_CANDIDATES, integrals
    from prismdepth.depth.match import MATCH_OK, row_search, search_params
    from prismdepth.depth.params import DepthParams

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
    params = DepthParams()
    search = search_params(params)
    # The row search takes spans of at most MAX_CANDIDATES columns; the pair's disparities reach ~200 px, so
    # the span is cut into windows of that length that overlap by twice the margin, and each point keeps
    # its best accepted match.
    for label, cell in (("prismdepth-matcher", 5), ("prismdepth-matcher-cell1", 1)):
        t0 = time.perf_counter()
        score = texture_score(fl, params.patch_radius_px)
        mask = np.ones_like(fl, dtype=bool)
        pts = select_points(score, mask, cell, params.min_score).astype(np.int64)
        n = pts.shape[0]
        ii_l, ii_r = integrals(fl), integrals(fr)
        best_x = np.full(n, np.nan)
        best_z = np.full(n, -np.inf)
        span = MAX_CANDIDATES - 2 * int(np.ceil(search.margin_px)) - 2
        for lo in range(0, d_max + 1, span - 2 * int(np.ceil(search.margin_px))):
            hi = min(d_max, lo + span)
            ranges = np.column_stack([pts[:, 0] - hi, pts[:, 0] - lo]).astype(np.float64)
            x, z, reason, _c = row_search(fl, ii_l, fr, ii_r, pts, ranges, search)
            better = (reason == MATCH_OK) & (z > best_z)
            best_x[better], best_z[better] = x[better], z[better]
        ms = 1000 * (time.perf_counter() - t0)
        d = np.full((h, w), np.nan)
        ok = np.isfinite(best_x)
        d[pts[ok, 1], pts[ok, 0]] = pts[ok, 0] - best_x[ok]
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
