"""The offline depth file (``prismdepth depth ... --out FILE.npz`` or ``FILE.ply``), and the loop that writes it.

daemon/docs/formats.md, "Offline depth output": one entry per reported point,
equal-length 1-D arrays ``seq`` int32, ``u``, ``v`` float32 (full-frame
pixel of the point in the LEFT half), ``x_mm``, ``y_mm``, ``z_mm`` float32,
``n_bands`` uint8 and ``sigma_mm`` float32. Points outside the calibrated
volume are never reported.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Callable

import numpy as np

from ..errors import CaptureError, PrismDepthError
from .atomic import atomic_write

__all__ = ["write_cycles", "save_depth", "check_depth_out", "DEPTH_KEYS"]

DEPTH_KEYS = {"seq": np.int32, "u": np.float32, "v": np.float32, "x_mm": np.float32, "y_mm": np.float32,
              "z_mm": np.float32, "n_bands": np.uint8, "sigma_mm": np.float32}


def check_depth_out(path: str | Path) -> Path:
    """Refuse an output path that cannot take the depth file, before the minutes of matching.

    Returns the path. An existing file there is fine: it is replaced, atomically, once the new one is written.
    """
    text = os.fspath(path)
    p = Path(text)
    if not text or p.name in ("", ".", ".."):
        raise PrismDepthError(f"--out {text!r}: expected a file name for the depth file, such as depth.npz")
    if p.is_dir():
        raise PrismDepthError(f"--out {text}: is a directory; expected a file name for the depth file, "
                              f"such as {p / 'depth.npz'}")
    for parent in p.parents:
        if parent.exists() and not parent.is_dir():
            raise PrismDepthError(f"--out {text}: {parent} is a file, not a directory; choose another --out")
    return p


def save_depth(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    """Write the depth file atomically (:func:`~prismdepth.formats.atomic.atomic_write`), with formats.md's dtypes.

    A path ending in ``.ply`` gets the same points as a binary PLY cloud (:mod:`prismdepth.formats.ply`).
    """
    out = {k: np.ascontiguousarray(arrays[k], dtype=dt) for k, dt in DEPTH_KEYS.items()}
    n = {a.shape for a in out.values()}
    if len(n) != 1 or len(next(iter(n))) != 1:
        raise ValueError(f"depth arrays must be 1-D of one length, found shapes {[a.shape for a in out.values()]}")
    if Path(path).suffix.lower() == ".ply":
        from .ply import write_ply

        write_ply(path, out)
        return
    atomic_write(path, lambda f: np.savez(f, **out))  # to the file object: numpy appends no .npz to `path`


def write_cycles(cs, out: str | Path, depth_of_cycle: Callable[[dict[str, np.ndarray]], Any]) -> dict:
    """Run ``depth_of_cycle({band: image})`` on every R/G/B cycle of scene set ``cs``; write formats.md's npz.

    ``depth_of_cycle`` returns the cycle's points (``u_px``, ``v_px``,
    ``xyz_mm``, ``n_bands``, ``sigma_mm``, as :class:`~prismdepth.depth.fuse.FusedPoints`);
    every depth method (``prismdepth depth`` and its ``--method`` baselines) shares this loop.

    A cycle is one R/G/B triple: where a ``seq`` holds several frames of one band,
    the first listed in ``capture.json`` is used and the others are counted in the
    returned ``ignored_frames``, and a cycle without some band of the set is
    fused from the bands it has and named in ``incomplete`` (seq -> the bands
    missing). ``seq`` is stored as int32 (formats.md), so a ``seq`` outside its
    range is refused rather than wrapped.
    """
    check_depth_out(out)
    cycles = cs.scene_cycles()
    if not cycles:
        raise CaptureError(f"{cs.root}: no scene frames (frames with seq); depth needs a scene capture set, "
                           f"not a calibration set")
    i32 = np.iinfo(np.int32)
    too_big = [s for s in cycles if not i32.min <= s <= i32.max]
    if too_big:
        raise CaptureError(f"{cs.root}: seq {too_big[0]} does not fit the depth file's int32 seq "
                           f"({i32.min}..{i32.max}); renumber the scene frames")
    ignored = sum(len(entries) - 1 for frames in cycles.values() for entries in frames.values())
    bands = {b for frames in cycles.values() for b in frames}
    incomplete = {seq: sorted(bands - set(frames)) for seq, frames in sorted(cycles.items()) if bands - set(frames)}
    cols: dict[str, list[np.ndarray]] = {k: [] for k in DEPTH_KEYS}
    for seq, frames in sorted(cycles.items()):
        p = depth_of_cycle({band: cs.load_image(entries[0]) for band, entries in frames.items()})
        n = len(p.u_px)
        for k, v in (("seq", np.full(n, seq)), ("u", p.u_px), ("v", p.v_px), ("x_mm", p.xyz_mm[:, 0]),
                     ("y_mm", p.xyz_mm[:, 1]), ("z_mm", p.xyz_mm[:, 2]), ("n_bands", p.n_bands),
                     ("sigma_mm", p.sigma_mm)):
            cols[k].append(v)
    arrays = {k: np.concatenate(v) if v else np.zeros(0) for k, v in cols.items()}
    save_depth(out, arrays)
    return {"points": int(arrays["seq"].size), "cycles": len(cycles), "ignored_frames": ignored,
            "incomplete": incomplete}
