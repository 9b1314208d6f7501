"""Score a depth file against the simulator's per-pixel ground truth (``prismdepth score``).

Only simulated capture sets carry ground truth (``simulation.truth`` in
capture.json). A point's (u, v) is a pixel of the anchor band's frame (green
when the cycle has it, else the first band present), so its true depth is
that frame's ground truth at (u, v).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .capture import read_capture_set
from .errors import CaptureError

__all__ = ["score_depth", "format_scores"]


def score_depth(depth_npz: str | Path, captures: str | Path) -> list[dict]:
    """One row per cycle: points, median and RMS of |dZ|/Z, outliers > 5 %, bands used."""
    cs = read_capture_set(captures)
    truth_files = cs.extra.get("simulation", {}).get("truth") or {}
    if not truth_files:
        raise CaptureError(f"{captures}: no ground truth (not a simulated scene set, or rendered with --no-truth)")
    # Read every array once: an NpzFile re-reads (and inflates) an array from the zip on each d[key].
    with np.load(depth_npz) as f:
        d = {k: f[k] for k in f.files}
    rows = []
    for seq, frames in sorted(cs.scene_cycles().items()):
        band = "green" if "green" in frames else next(iter(frames))
        entry = frames[band][0]
        truth = np.load(cs.root / truth_files[entry.file])["xyz_mm"]
        sel = d["seq"] == seq
        u = np.rint(d["u"][sel]).astype(int)
        v = np.rint(d["v"][sel]).astype(int)
        zt = truth[v, u, 2]
        ok = np.isfinite(zt)
        rel = np.abs(d["z_mm"][sel][ok] - zt[ok]) / zt[ok]
        row = {"seq": int(seq), "points": int(sel.sum()), "scored": int(ok.sum()),
               "median_rel": float(np.median(rel)) if rel.size else float("nan"),
               "rms_rel": float(np.sqrt(np.mean(rel**2))) if rel.size else float("nan"),
               "outlier_frac": float(np.mean(rel > 0.05)) if rel.size else float("nan"),
               "n_bands": {int(k): int(c) for k, c in zip(*np.unique(d["n_bands"][sel], return_counts=True))}}
        rows.append(row)
    return rows


def format_scores(rows: list[dict]) -> str:
    lines = ["cycle  points  median |dZ|/Z   RMS |dZ|/Z   outliers >5%   points by n_bands"]
    for r in rows:
        lines.append(f"{r['seq']:5d}  {r['points']:6d}     {100 * r['median_rel']:7.3f} %    "
                     f"{100 * r['rms_rel']:7.3f} %"
                     f"      {100 * r['outlier_frac']:6.2f} %     {r['n_bands']}")
    return "\n".join(lines)
