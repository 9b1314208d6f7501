#!/usr/bin/env python3
"""Where the depth error comes from: the tables alone against the matcher alone, on one rendered band frame.

Renders one band frame of a benchmark scene (scripts/bench_accuracy.py's
scenes, its rigs' tables under ``--work``), runs ``depth_band`` on it and,
for every point it reports, finds the *true* match on the point's calibrated
curve from the renderer's per-pixel truth of the right half (the curve
position whose scene point is nearest the left pixel's, sampled every
~0.01 of a segment). Then:

* total: the reported Z against the truth;
* the tables alone: the dense lookup at the true disparity, against the truth;
* the matcher alone: reported minus true disparity, px.

The matcher's error is also given by where the match falls between pixel
columns (five bins of the right position's fractional u: the bias of
sub-pixel peaks on bilinear samples), and ``--pre-blur-px`` blurs the frame
(Gaussian, both halves) before matching, to see what that does to it.
``--no-noise`` renders without sensor noise (what is left is deterministic:
the same texture gives it in every band), ``--wavelengths 1`` without the
glass's dispersion inside the band (the tables were calibrated with the rig's
own setting, so expect an offset then). daemon/docs/benchmarks.md's accuracy
budget comes from ``--no-noise`` runs of this script. Prints one JSON object with
``--json``.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from pathlib import Path

import cv2
import numpy as np
from scipy import ndimage

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_accuracy  # noqa: E402  (the same scenes and tables)
from prismdepth.depth.band import depth_band  # noqa: E402
from prismdepth.depth.lookup import _sample, lookup_dense  # noqa: E402
from prismdepth.depth.params import DepthParams  # noqa: E402
from prismdepth.formats.bands import BANDS  # noqa: E402
from prismdepth.formats.tables import load_tables  # noqa: E402
from prismdepth.optics.rig import load_rig  # noqa: E402
from prismdepth.sim.render import render_band  # noqa: E402

#: A point whose nearest curve position is farther than this from its scene point (mm) has no true match
#: on the curve (occluded in the right half, or off the calibrated curve's ends): it is left out.
MAX_MISS_MM = 2.0


def true_disparity(truth_xyz_mm: np.ndarray, pts_uv: np.ndarray, curves_uv: np.ndarray,
                   steps: int = 600) -> tuple[np.ndarray, np.ndarray]:
    """Per point, the disparity of the curve position whose scene point is nearest the left pixel's; and a mask."""
    truth = truth_xyz_mm.astype(np.float64)
    # The left point's scene point, bilinear: the rows matcher's points are not on pixel centres.
    left = np.column_stack([ndimage.map_coordinates(truth[..., axis], [pts_uv[:, 1], pts_uv[:, 0]], order=1,
                                                    mode="nearest") for axis in range(3)])
    n_vert = curves_uv.shape[1]
    t = np.linspace(0, n_vert - 1, steps)
    k = np.minimum(np.floor(t).astype(int), n_vert - 2)
    f = t - k
    cu = curves_uv[:, k, 0] + f * (curves_uv[:, k + 1, 0] - curves_uv[:, k, 0])
    cv = curves_uv[:, k, 1] + f * (curves_uv[:, k + 1, 1] - curves_uv[:, k, 1])
    dist2 = np.zeros(cu.shape)
    for axis in range(3):
        vals = ndimage.map_coordinates(truth[..., axis], [cv.ravel(), cu.ravel()], order=1, mode="nearest")
        dist2 += (vals.reshape(cu.shape) - left[:, axis:axis + 1]) ** 2
    dist2 = np.where(np.isfinite(dist2), dist2, np.inf)
    j = np.argmin(dist2, axis=1)
    rows = np.arange(len(j))
    ok = np.sqrt(dist2[rows, j]) < MAX_MISS_MM
    return cu[rows, j] - pts_uv[:, 0], ok


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rig", default="bench-a")
    parser.add_argument("--work", default=str(bench_accuracy.DEFAULT_WORK),
                        help="bench_accuracy's cache (tables per rig)")
    parser.add_argument("--scene", default="plane-980", choices=sorted(bench_accuracy.scenes()))
    parser.add_argument("--band", default="green", choices=BANDS)
    parser.add_argument("--no-noise", action="store_true", help="render without sensor noise")
    parser.add_argument("--wavelengths", type=int, default=None, help="wavelengths per band in the render")
    parser.add_argument("--pre-blur-px", type=float, default=0.0, help="Gaussian sigma applied before matching")
    parser.add_argument("--seed", type=int, default=1)
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    tables_dir = Path(args.work) / args.rig / "tables"
    if not (tables_dir / "tables.json").exists():
        print(f"making {args.rig}'s renders and tables first (scripts/bench_accuracy.py) ...", file=sys.stderr)
        bench_accuracy.run(args.rig, Path(args.work), None, lambda m: print(m, file=sys.stderr))
    rig = load_rig(args.rig)
    if args.wavelengths is not None:
        rig = dataclasses.replace(rig, render=dataclasses.replace(rig.render, wavelengths=args.wavelengths))
    tables = load_tables(tables_dir)
    t = tables.bands[args.band]
    scene = bench_accuracy.scenes()[args.scene][0]
    frame = render_band(rig, scene, args.band, seed=args.seed, noise=not args.no_noise)
    image = frame.image
    if args.pre_blur_px > 0:
        # uint16, so the blurred values keep their fractions (depth_band takes uint8 or uint16)
        scale = 65535.0 / (255.0 if image.dtype == np.uint8 else 65535.0)
        blurred = cv2.GaussianBlur(image.astype(np.float32) * np.float32(scale), (0, 0), args.pre_blur_px)
        image = np.clip(np.rint(blurred), 0, 65535).astype(np.uint16)
    params, cache = DepthParams(), {}
    r = depth_band(tables, args.band, image, params, cache)
    pts = np.column_stack([r.u_px, r.v_px])
    z_true = frame.truth_xyz_mm[np.rint(r.v_px).astype(int), np.rint(r.u_px).astype(int), 2].astype(np.float64)
    curves = _sample(np.asarray(t.epi, dtype=np.float64), t.grid, pts)
    d_true, ok = true_disparity(frame.truth_xyz_mm, pts, curves)
    z_table = lookup_dense(t, r.u_px, r.v_px, d_true)[:, 2]
    rel_total = (r.xyz_mm[:, 2] - z_true) / z_true
    rel_table = (z_table - z_true) / z_true
    d_err = r.disparity_px - d_true
    ok &= np.isfinite(rel_table) & np.isfinite(rel_total)
    out = {
        "rig": args.rig, "scene": args.scene, "band": args.band, "noise": not args.no_noise,
        "wavelengths": rig.render.wavelengths, "points": int(ok.sum()), "points_reported": int(len(ok)),
        "total_median_rel": float(np.median(np.abs(rel_total[ok]))),
        "total_signed_median_rel": float(np.median(rel_total[ok])),
        "table_median_rel": float(np.median(np.abs(rel_table[ok]))),
        "table_signed_median_rel": float(np.median(rel_table[ok])),
        "matcher_median_abs_px": float(np.median(np.abs(d_err[ok]))),
        "matcher_p90_abs_px": float(np.percentile(np.abs(d_err[ok]), 90)),
        "matcher_signed_median_px": float(np.median(d_err[ok])),
        "pre_blur_px": args.pre_blur_px,
    }
    frac = (r.u_px + r.disparity_px) % 1.0  # where the right match falls between pixel columns
    bins = np.minimum((frac * 5).astype(int), 4)
    out["matcher_mean_px_by_fraction"] = [float(np.mean(d_err[ok & (bins == b)])) for b in range(5)]
    if args.json:
        print(json.dumps(out, indent=1))
    else:
        print(f"{args.rig} {args.scene} {args.band} (noise {'on' if out['noise'] else 'off'}, "
              f"{out['wavelengths']} wavelength(s) per band): {out['points']} of {out['points_reported']} points")
        print(f"  total         median |dZ|/Z {100 * out['total_median_rel']:.3f} % "
              f"(signed {100 * out['total_signed_median_rel']:+.3f} %)")
        print(f"  tables alone  median |dZ|/Z {100 * out['table_median_rel']:.3f} % "
              f"(signed {100 * out['table_signed_median_rel']:+.3f} %)")
        print(f"  matcher alone |disparity error| median {out['matcher_median_abs_px']:.4f} px, "
              f"p90 {out['matcher_p90_abs_px']:.3f} px (signed median {out['matcher_signed_median_px']:+.4f} px)")
        print("  matcher mean error by the match's fractional column (0-0.2 ... 0.8-1): "
              + " ".join(f"{x:+.3f}" for x in out["matcher_mean_px_by_fraction"]) + " px")
    return 0


if __name__ == "__main__":
    sys.exit(main())
