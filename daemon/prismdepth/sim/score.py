"""Score a depth file against the simulator's per-pixel ground truth (``prismdepth score``).

Only simulated capture sets carry ground truth (``simulation.truth`` in
capture.json). A point's (u, v) is a pixel of the anchor band's frame (green
when the cycle has it, else the first band present), so its true depth is
that frame's ground truth at (u, v).
"""

from __future__ import annotations

import zipfile
from pathlib import Path

import numpy as np

from ..errors import CaptureError, PrismDepthError
from ..formats.capture import read_capture_set

__all__ = ["score_depth", "format_scores"]

#: The arrays of formats.md's depth file (``depthfile.DEPTH_KEYS``; not imported from there, which loads numba).
DEPTH_KEYS = ("seq", "u", "v", "x_mm", "y_mm", "z_mm", "n_bands", "sigma_mm")


def _read_depth(path: Path) -> dict[str, np.ndarray]:
    """The arrays of a depth file (formats.md's), checked; PrismDepthError naming what is wrong."""
    what = "expected the .npz that `prismdepth depth --out FILE.npz` writes"
    d = _read_npz(path, what, "depth file")
    missing = [k for k in DEPTH_KEYS if k not in d]
    if missing:
        raise PrismDepthError(f"{path}: no {', '.join(missing)} array(s); {what} (arrays {', '.join(DEPTH_KEYS)}), "
                              f"found {', '.join(d) or 'none'}")
    shapes = {k: d[k].shape for k in DEPTH_KEYS}
    if len(set(shapes.values())) != 1 or len(shapes["seq"]) != 1:
        raise PrismDepthError(f"{path}: expected equal-length 1-D arrays, found shapes {shapes}")
    not_numbers = {k: str(d[k].dtype) for k in DEPTH_KEYS if d[k].dtype.kind not in "iuf"}
    if not_numbers:
        raise PrismDepthError(f"{path}: expected numeric arrays (formats.md: seq int32, n_bands uint8, the rest "
                              f"float32), found {not_numbers}; {what}")
    return d


def _read_npz(path: Path, what: str, kind: str) -> dict[str, np.ndarray]:
    """Every array of the .npz at ``path``; PrismDepthError (``kind``, ``what`` was expected) if it is not one."""
    # Not np.load's guess: a file that is neither .npy nor zip it takes for a pickle, and its error suggests
    # allow_pickle=True, i.e. running whatever the file holds.
    try:
        with open(path, "rb") as fh:
            head = fh.read(4)
    except FileNotFoundError:
        raise PrismDepthError(f"{path}: no such {kind}; {what}") from None
    except OSError as exc:
        raise PrismDepthError(f"{path}: cannot read the {kind} ({exc.strerror or exc}); {what}") from None
    if head != b"PK\x03\x04":
        found = "an empty file" if not head else "a single .npy array" if head == b"\x93NUM" else "not a zip archive"
        raise PrismDepthError(f"{path}: not a {kind} ({found}); {what}")
    try:
        with np.load(path) as f:
            # Every array read once: an NpzFile re-reads (and inflates) an array from the zip on each f[key].
            return {k: f[k] for k in f.files}
    except (OSError, ValueError, EOFError, zipfile.BadZipFile, zipfile.LargeZipFile) as exc:
        raise PrismDepthError(f"{path}: a truncated or corrupt {kind} ({type(exc).__name__}: {exc}); {what}") \
            from None


def _read_truth(path: Path, frame: str, captures: str | Path) -> np.ndarray:
    what = (f"expected the ground truth of {frame} (xyz_mm, H x W x 3) that prismdepth simulate scene writes; "
            f"simulate the scene again (without --no-truth)")
    d = _read_npz(path, what, f"ground-truth file of {captures}")
    xyz = d.get("xyz_mm")
    if xyz is None or xyz.ndim != 3 or xyz.shape[2] != 3 or xyz.dtype.kind != "f":
        found = "no xyz_mm" if xyz is None else f"xyz_mm {xyz.dtype} {xyz.shape}"
        raise CaptureError(f"{path}: found {found}; {what}")
    return xyz


def score_depth(depth_npz: str | Path, captures: str | Path) -> list[dict]:
    """One row per cycle: points, median and RMS of |dZ|/Z, outliers > 5 %, bands used.

    Raises PrismDepthError if the depth file is not one, or does not fit the
    capture set (a ``seq`` it has no cycle of, a point outside its frame).
    """
    cs = read_capture_set(captures)
    truth_files = cs.extra.get("simulation", {}).get("truth") or {}
    if not truth_files:
        raise CaptureError(f"{captures}: no ground truth (not a simulated scene set, or rendered with --no-truth)")
    d = _read_depth(Path(depth_npz))
    cycles = cs.scene_cycles()
    foreign = sorted(set(np.unique(d["seq"]).tolist()) - set(cycles))
    if foreign:
        raise PrismDepthError(f"{depth_npz}: points of seq {', '.join(map(str, foreign[:5]))}, but {captures} has "
                              f"cycles {', '.join(map(str, cycles))} only; is the depth file from this capture set?")
    rows = []
    for seq, frames in sorted(cycles.items()):
        band = "green" if "green" in frames else next(iter(frames))
        entry = frames[band][0]
        if entry.file not in truth_files:
            raise CaptureError(f"{captures}: simulation.truth has no ground-truth file for {entry.file}, the "
                               f"{band} frame of cycle {seq}")
        truth = _read_truth(cs.root / truth_files[entry.file], entry.file, captures)
        sel = d["seq"] == seq
        u, v = np.rint(d["u"][sel]), np.rint(d["v"][sel])
        # Without this, a negative pixel (or NaN, cast to int) indexed the truth from the other edge: a wrong score.
        outside = ~(np.isfinite(u) & np.isfinite(v) & (u >= 0) & (u < truth.shape[1]) & (v >= 0)
                    & (v < truth.shape[0]))
        if outside.any():
            i = int(np.flatnonzero(outside)[0])
            raise PrismDepthError(f"{depth_npz}: {int(outside.sum())} point(s) of seq {seq} outside the "
                                  f"{truth.shape[1]}x{truth.shape[0]} frame of {captures} (the first at u = "
                                  f"{d['u'][sel][i]}, v = {d['v'][sel][i]}); is the depth file from this capture set?")
        u, v = u.astype(int), v.astype(int)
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
