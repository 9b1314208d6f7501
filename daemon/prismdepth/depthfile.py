"""``prismdepth depth``: a scene capture set in, the offline depth file out.

Output (FORMATS.md, "Offline depth output"): one entry per reported point,
equal-length 1-D arrays ``seq`` int32, ``u``, ``v`` float32 (full-frame
pixel of the point in the LEFT half), ``x_mm``, ``y_mm``, ``z_mm`` float32,
``n_bands`` uint8 and ``sigma_mm`` float32. Points outside the calibrated
volume are never reported.
"""

from __future__ import annotations

import os
from pathlib import Path

import numpy as np

from .capture import read_capture_set
from .depth import DepthParams, depth_cycle
from .errors import CaptureError
from .tables import load_tables

__all__ = ["depth_capture_set", "save_depth", "DEPTH_KEYS"]

DEPTH_KEYS = {"seq": np.int32, "u": np.float32, "v": np.float32, "x_mm": np.float32, "y_mm": np.float32,
              "z_mm": np.float32, "n_bands": np.uint8, "sigma_mm": np.float32}


def save_depth(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    """Write the depth file atomically (temporary file + rename), with FORMATS.md's dtypes."""
    out = {k: np.ascontiguousarray(arrays[k], dtype=dt) for k, dt in DEPTH_KEYS.items()}
    n = {a.shape for a in out.values()}
    if len(n) != 1 or len(next(iter(n))) != 1:
        raise ValueError(f"depth arrays must be 1-D of one length, found shapes {[a.shape for a in out.values()]}")
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".{path.name}.tmp-{os.getpid()}.npz")
    try:
        np.savez(tmp, **out)
        os.replace(tmp, path)
    finally:
        tmp.unlink(missing_ok=True)


def depth_capture_set(tables_dir: str | Path, captures: str | Path, out: str | Path,
                      lookup: str = "dense", params: DepthParams | None = None) -> dict:
    """Depth of every R/G/B cycle of a scene capture set, fused, written to ``out``."""
    tables = load_tables(tables_dir)
    cs = read_capture_set(captures)
    tables.check_frame_size(cs.width, cs.height, f"capture set {captures}")
    cycles = cs.scene_cycles()
    if not cycles:
        raise CaptureError(f"{captures}: no scene frames (frames with seq); depth needs a scene capture set, "
                           f"not a calibration set")
    params = params or DepthParams(lookup=lookup)
    cols: dict[str, list[np.ndarray]] = {k: [] for k in DEPTH_KEYS}
    per_band_count: dict[str, int] = {}
    cache: dict = {}
    for seq, frames in sorted(cycles.items()):
        images = {band: cs.load_image(entries[0]) for band, entries in frames.items()}
        fused, per_band = depth_cycle(tables, images, params, cache)
        for b, r in per_band.items():
            per_band_count[b] = per_band_count.get(b, 0) + len(r.u_px)
        n = len(fused)
        cols["seq"].append(np.full(n, seq))
        cols["u"].append(fused.u_px)
        cols["v"].append(fused.v_px)
        cols["x_mm"].append(fused.xyz_mm[:, 0])
        cols["y_mm"].append(fused.xyz_mm[:, 1])
        cols["z_mm"].append(fused.xyz_mm[:, 2])
        cols["n_bands"].append(fused.n_bands)
        cols["sigma_mm"].append(fused.sigma_mm)
    arrays = {k: np.concatenate(v) if v else np.zeros(0) for k, v in cols.items()}
    save_depth(out, arrays)
    return {"points": int(arrays["seq"].size), "cycles": len(cycles), "per_band": per_band_count}
