#!/usr/bin/env python3
"""Speed of prismdepth's matcher + lookup against OpenCV StereoBM and StereoSGBM on the same frames.

Uses the renders and tables of scripts/bench_accuracy.py (``--work``, default
the checkout's ``out/bench``; they are made if missing). For each band frame of a textured
plane at 980 mm, times in this one process, JIT warm, medians over
``--repeat`` runs:

* ``prismdepth``: a whole band frame -- both halves rectified, texture
  score, point selection, the row searches, the reverse (left-right) check
  and the dense lookup (``depth.band.depth_band``), and the match + lookup
  part alone (both rectified halves (one remap each), both row searches and
  the check, the way back to frame coordinates and the lookup; the texture
  score and the selection, on the rectified left half, are left out;
  ``*_forward_*``: without the reverse search); each with one thread (the default) and
  with ``threads=2``; then two worker threads running band frames at once
  (as the daemon does: wall time per band frame), and ``fuse_results`` on
  one cycle;
* ``opencv_bm`` / ``opencv_sgbm``: StereoBM and StereoSGBM (3-way) on the
  same two half-images: the rows and the left half's columns of the
  calibrated region, and the right half's columns that hold their matches,
  cropped so that the disparity range covers the calibrated 600..1200 mm
  (numDisparities 16) with the same patch size; StereoBM also with
  OpenCV's thread pool limited to one thread (``opencv_bm_1thread_ms``,
  ``ratio_bm_match_lookup_1thread``: one core each, as prismdepth's
  single-threaded figures are).

Also the fastest CPU time of each (``*_cpu_ms``: the process's, all threads,
so OpenCV's own threads count), the table set's load time (SHA-256 checked,
memory-mapped) and the peak RSS. ``--json`` prints one object with at least ``prismdepth_ms``,
``opencv_bm_ms``, ``opencv_sgbm_ms``, ``ratio_bm``, ``ratio_sgbm``,
``points_per_frame``, ``image``.

``--refine-radius-px R`` sets the matcher's refinement patch
(``DepthParams.refine_radius_px``; 6, the search's own radius, times it
without the larger patch) and ``--illumination-block-px B`` its local-mean
normalisation (``DepthParams.illumination_block_px``; 0: off).
"""

from __future__ import annotations

import argparse
import contextlib
import dataclasses
import json
import math
import os
import platform
import resource
import statistics
import sys
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
import bench_accuracy  # noqa: E402  (same renders, same tables)
from prismdepth.depth.band import _Channel, depth_band, rectified_halves  # noqa: E402
from prismdepth.depth.candidates import select_row_candidates  # noqa: E402
from prismdepth.depth.cycle import fuse_results  # noqa: E402
from prismdepth.depth.lookup import lookup_dense  # noqa: E402
from prismdepth.depth.match import match_rows  # noqa: E402
from prismdepth.depth.params import DepthParams  # noqa: E402
from prismdepth.formats.bands import BANDS, band_channel  # noqa: E402
from prismdepth.formats.capture import read_capture_set  # noqa: E402
from prismdepth.formats.tables import load_tables  # noqa: E402


def _calibrated_rows(t, shape: tuple[int, int], pad: int) -> slice:
    """The frame rows holding a pixel whose four surrounding grid nodes are calibrated, widened by ``pad``.

    Row by row (the grid cells a row's pixels fall in, then whether any is calibrated): a whole-frame mask
    would add ~40 MB of temporaries to the peak RSS this script reports.
    """
    g = t.grid
    ok = np.isfinite(t.disp0)
    quad = ok[:-1, :-1] & ok[1:, :-1] & ok[:-1, 1:] & ok[1:, 1:]
    fu = (np.arange(shape[1]) - g.u0) / g.step
    cols = np.unique(fu[(fu >= 0) & (fu < g.nu - 1)].astype(int))  # the cells the row's pixels fall in
    fv = (np.arange(shape[0]) - g.v0) / g.step
    inside = (fv >= 0) & (fv < g.nv - 1)
    hit = np.zeros(shape[0], dtype=bool)
    hit[inside] = quad[fv[inside].astype(int)][:, cols].any(axis=1)
    rows = np.flatnonzero(hit)
    return slice(max(0, rows[0] - pad), rows[-1] + pad + 1) if rows.size else slice(0, 0)


def _median_ms(fn, repeat: int) -> float:
    fn()  # warm: JIT, caches, first-touch of the memory maps
    times = []
    for _ in range(repeat):
        t0 = time.perf_counter()
        fn()
        times.append(1000 * (time.perf_counter() - t0))
    return statistics.median(times)


def _cpu_ms(fn, repeat: int) -> float:
    """Fastest CPU time of the whole process (every thread, OpenCV's too) over ``repeat`` runs, ms.

    The machine is shared: wall-clock medians include waiting for a core,
    CPU time mostly does not (it still grows when another process shares
    the core's caches), and the fastest run is the least disturbed.
    """
    fn()
    best = math.inf
    for _ in range(repeat):
        t0 = time.process_time()
        fn()
        best = min(best, 1000 * (time.process_time() - t0))
    return best


@contextlib.contextmanager
def _opencv_threads(n: int):
    """OpenCV's thread pool limited to ``n`` threads inside the block (its previous size restored)."""
    before = cv2.getNumThreads()
    cv2.setNumThreads(n)
    try:
        yield
    finally:
        cv2.setNumThreads(before)


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rig", default="bench-a")
    parser.add_argument("--work", default=str(bench_accuracy.DEFAULT_WORK))
    parser.add_argument("--scene", default="plane-980")
    parser.add_argument("--repeat", type=int, default=15)
    parser.add_argument("--refine-radius-px", type=int, default=DepthParams.refine_radius_px,
                        help="DepthParams.refine_radius_px (default: its default)")
    parser.add_argument("--illumination-block-px", type=int, default=DepthParams.illumination_block_px,
                        help="DepthParams.illumination_block_px (default: its default; 0 off)")
    parser.add_argument("--json", action="store_true")
    args = parser.parse_args(argv)
    warnings.simplefilter("ignore", RuntimeWarning)
    work = Path(args.work)
    root = work / args.rig
    if not (root / "tables" / "tables.json").exists() or not (root / "scenes" / args.scene / "capture.json").exists():
        print("making renders and tables first (scripts/bench_accuracy.py) ...", file=sys.stderr)
        bench_accuracy.run(args.rig, work, None, lambda m: print(m, file=sys.stderr))
    t0 = time.perf_counter()
    tables = load_tables(root / "tables")
    load_ms = 1000 * (time.perf_counter() - t0)
    cs = read_capture_set(root / "scenes" / args.scene)
    frames = cs.scene_cycles()[0]
    params = DepthParams(refine_radius_px=args.refine_radius_px, illumination_block_px=args.illumination_block_px)
    result: dict = {"image": f"{cs.width}x{cs.height}", "rig": args.rig, "scene": args.scene,
                    "refine_radius_px": args.refine_radius_px,
                    "illumination_block_px": args.illumination_block_px,
                    "machine": f"{platform.machine()}, {os.cpu_count()} cores", "repeat": args.repeat,
                    "table_load_ms": load_ms, "bands": {}}
    cache: dict = {}
    for band, entries in frames.items():
        image = cs.load_image(entries[0])
        t = tables.bands[band]
        channel = band_channel(image, band)
        frame_ms = _median_ms(lambda: depth_band(tables, band, image, params, cache), args.repeat)
        frame2_ms = _median_ms(lambda: depth_band(tables, band, image, params, cache, threads=2), args.repeat)
        # match + lookup = both rectified halves, both row searches and the check, back to the frame,
        # the lookup; the texture score and the selection (on the rectified left half) are not in it.
        ch = _Channel(image, band, full=True)
        rect, left, right = rectified_halves(t, ch, params, cache)
        xy = select_row_candidates(rect, left, params)
        n_candidates = len(xy)

        def match_lookup(threads=1):
            _rect, lh, rh = rectified_halves(t, ch, params, cache)
            p_uv, m, ok = match_rows(t, rect, lh, rh, xy, params, cache, threads)
            lookup_dense(t, p_uv[ok, 0], p_uv[ok, 1], m.u_px[ok] - p_uv[ok, 0])

        def forward_lookup():
            _rect, lh, rh = rectified_halves(t, ch, params, cache)
            p_uv, m, ok = match_rows(t, rect, lh, rh, xy, dataclasses.replace(params, lr_check=False), cache)
            lookup_dense(t, p_uv[ok, 0], p_uv[ok, 1], m.u_px[ok] - p_uv[ok, 0])

        match_ms = _median_ms(match_lookup, args.repeat)
        match2_ms = _median_ms(lambda: match_lookup(2), args.repeat)
        forward_ms = _median_ms(forward_lookup, args.repeat)
        points = len(depth_band(tables, band, image, params, cache).u_px)
        # The same two half-images for OpenCV: left calibrated columns, and the
        # right columns holding their matches, offset so disparity >= 0.
        g = t.grid
        c0, c1 = int(g.u0), int(g.u0 + g.step * (g.nu - 1)) + 1
        d0 = np.asarray(t.disp0)
        d_min = float(np.nanmin(d0)) if t.disp_sign > 0 else float(np.nanmin(d0 + t.disp_sign * np.asarray(t.off_max)))
        margin = 4
        shift = int(np.floor(d_min)) - margin
        width = c1 - c0
        img8 = np.clip(channel * 255.0, 0, 255).astype(np.uint8)
        rows = _calibrated_rows(t, channel.shape, params.patch_radius_px + 2)  # no point is matched outside them
        left = np.ascontiguousarray(img8[rows, c0:c1])
        right = np.ascontiguousarray(img8[rows, c0 + shift:c0 + shift + width + 16])
        left = np.ascontiguousarray(np.pad(left, ((0, 0), (0, right.shape[1] - left.shape[1])), mode="edge"))
        # StereoBM wants the match at x - disparity in its second image: the
        # right half's crop goes first.
        block = 2 * params.patch_radius_px + 1
        bm = cv2.StereoBM_create(numDisparities=16, blockSize=block)
        sgbm = cv2.StereoSGBM_create(minDisparity=0, numDisparities=16, blockSize=block, P1=8 * block * block,
                                     P2=32 * block * block, mode=cv2.STEREO_SGBM_MODE_SGBM_3WAY)
        bm_ms = _median_ms(lambda: bm.compute(right, left), args.repeat)
        sgbm_ms = _median_ms(lambda: sgbm.compute(right, left), args.repeat)
        # Like for like with prismdepth's one thread: OpenCV's pool (one thread per core by default)
        # limited to one.
        with _opencv_threads(1):
            bm_1thread_ms = _median_ms(lambda: bm.compute(right, left), args.repeat)
        cpu = {"prismdepth_frame_cpu_ms": _cpu_ms(lambda: depth_band(tables, band, image, params, cache), args.repeat),
               "prismdepth_match_lookup_cpu_ms": _cpu_ms(match_lookup, args.repeat),
               "prismdepth_forward_lookup_cpu_ms": _cpu_ms(forward_lookup, args.repeat),
               "opencv_bm_cpu_ms": _cpu_ms(lambda: bm.compute(right, left), args.repeat),
               "opencv_sgbm_cpu_ms": _cpu_ms(lambda: sgbm.compute(right, left), args.repeat)}
        result["bands"][band] = {"prismdepth_frame_ms": frame_ms, "prismdepth_match_lookup_ms": match_ms,
                                 "prismdepth_frame_2threads_ms": frame2_ms,
                                 "prismdepth_match_lookup_2threads_ms": match2_ms,
                                 "prismdepth_forward_lookup_ms": forward_ms,
                                 "opencv_bm_ms": bm_ms, "opencv_bm_1thread_ms": bm_1thread_ms,
                                 "opencv_sgbm_ms": sgbm_ms, "points": points,
                                 "candidates": int(n_candidates), "opencv_image": f"{right.shape[1]}x{right.shape[0]}",
                                 **cpu}
    # Two daemon-style workers: two band frames at once, one thread each (depth_band releases the GIL).
    images = {band: cs.load_image(entries[0]) for band, entries in frames.items()}
    jobs = [b for b in BANDS if b in images] * 2
    with ThreadPoolExecutor(max_workers=2) as pool:
        def two_workers():
            list(pool.map(lambda b: depth_band(tables, b, images[b], params, cache), jobs))
        pair_ms = _median_ms(two_workers, max(3, args.repeat // 3))
    result["pool2_band_frame_ms"] = pair_ms / len(jobs)  # wall time per band frame with 2 workers
    per_band = {b: depth_band(tables, b, images[b], params, cache) for b in images}
    result["fuse_ms"] = _median_ms(lambda: fuse_results(per_band, params), args.repeat)
    result["fuse_points_in"] = int(sum(len(r.u_px) for r in per_band.values()))
    b = result["bands"].values()
    result["prismdepth_ms"] = statistics.median(x["prismdepth_frame_ms"] for x in b)
    result["prismdepth_match_lookup_ms"] = statistics.median(x["prismdepth_match_lookup_ms"] for x in b)
    result["opencv_bm_ms"] = statistics.median(x["opencv_bm_ms"] for x in b)
    result["opencv_sgbm_ms"] = statistics.median(x["opencv_sgbm_ms"] for x in b)
    result["opencv_bm_1thread_ms"] = statistics.median(x["opencv_bm_1thread_ms"] for x in b)
    result["ratio_bm_match_lookup_1thread"] = result["prismdepth_match_lookup_ms"] / result["opencv_bm_1thread_ms"]
    result["ratio_bm"] = result["prismdepth_ms"] / result["opencv_bm_ms"]
    result["ratio_sgbm"] = result["prismdepth_ms"] / result["opencv_sgbm_ms"]
    result["ratio_bm_match_lookup"] = result["prismdepth_match_lookup_ms"] / result["opencv_bm_ms"]
    result["prismdepth_2threads_ms"] = statistics.median(x["prismdepth_frame_2threads_ms"] for x in b)
    result["prismdepth_match_lookup_2threads_ms"] = statistics.median(x["prismdepth_match_lookup_2threads_ms"]
                                                                      for x in b)
    result["ratio_bm_match_lookup_2threads"] = result["prismdepth_match_lookup_2threads_ms"] / result["opencv_bm_ms"]
    for key in ("prismdepth_frame_cpu_ms", "prismdepth_match_lookup_cpu_ms", "prismdepth_forward_lookup_cpu_ms",
                "opencv_bm_cpu_ms", "opencv_sgbm_cpu_ms"):
        result[key] = statistics.median(x[key] for x in b)
    result["prismdepth_forward_lookup_ms"] = statistics.median(x["prismdepth_forward_lookup_ms"] for x in b)
    result["ratio_bm_match_lookup_cpu"] = result["prismdepth_match_lookup_cpu_ms"] / result["opencv_bm_cpu_ms"]
    result["ratio_bm_forward_lookup_cpu"] = result["prismdepth_forward_lookup_cpu_ms"] / result["opencv_bm_cpu_ms"]
    result["ratio_sgbm_match_lookup_cpu"] = result["prismdepth_match_lookup_cpu_ms"] / result["opencv_sgbm_cpu_ms"]
    result["points_per_frame"] = statistics.median(x["points"] for x in b)
    result["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0
    if args.json:
        print(json.dumps(result, indent=1))
    else:
        print(f"{result['image']} frames of {args.rig}/{args.scene} on {result['machine']}; medians of {args.repeat}")
        print(f"  prismdepth, whole band frame     {result['prismdepth_ms']:8.2f} ms "
              f"({result['points_per_frame']:.0f} points)")
        print(f"  prismdepth, match + lookup       {result['prismdepth_match_lookup_ms']:8.2f} ms   "
              f"ratio to BM {result['ratio_bm_match_lookup']:.2f} (both searches and the left-right check)")
        print(f"  the forward search + lookup      {result['prismdepth_forward_lookup_ms']:8.2f} ms")
        print(f"  the same, threads=2              {result['prismdepth_2threads_ms']:8.2f} ms frame, "
              f"{result['prismdepth_match_lookup_2threads_ms']:.2f} ms match + lookup")
        print(f"  two workers, per band frame      {result['pool2_band_frame_ms']:8.2f} ms (wall)")
        print(f"  fuse_results, one cycle          {result['fuse_ms']:8.2f} ms ({result['fuse_points_in']} points in)")
        print(f"  OpenCV StereoBM                  {result['opencv_bm_ms']:8.2f} ms   ratio {result['ratio_bm']:.2f}")
        print(f"  OpenCV StereoBM, one thread      {result['opencv_bm_1thread_ms']:8.2f} ms   "
              f"match + lookup / BM, one thread each {result['ratio_bm_match_lookup_1thread']:.2f}")
        print(f"  OpenCV StereoSGBM (3-way)        {result['opencv_sgbm_ms']:8.2f} ms   "
              f"ratio {result['ratio_sgbm']:.2f}")
        print(f"  CPU (fastest run, all threads)   frame {result['prismdepth_frame_cpu_ms']:.2f} ms, match + lookup "
              f"{result['prismdepth_match_lookup_cpu_ms']:.2f} ms, BM {result['opencv_bm_cpu_ms']:.2f} ms, "
              f"SGBM {result['opencv_sgbm_cpu_ms']:.2f} ms; "
              f"match + lookup / BM {result['ratio_bm_match_lookup_cpu']:.2f}, "
              f"forward only / BM {result['ratio_bm_forward_lookup_cpu']:.2f}")
        print(f"  table load (SHA-256 + mmap)      {load_ms:8.1f} ms; peak RSS {result['peak_rss_mb']:.0f} MB")
    return 0


if __name__ == "__main__":
    sys.exit(main())
