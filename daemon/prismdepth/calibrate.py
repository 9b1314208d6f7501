"""``prismdepth calibrate``: a capture set in, a validated table set and a report out.

The I/O edge around :mod:`prismdepth.calib`: read the capture set, measure
every (z, band), build the tables, run leave-one-distance-out validation,
write the table set atomically (:func:`prismdepth.tables.write_tables`) and
the report (``report.json`` plus PNG plots when matplotlib is installed),
then load the written set back to prove it validates.
"""

from __future__ import annotations

import hashlib
import json
import math
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

from .calib import BandSamples, build_band_tables, collect_samples, leave_one_distance_out
from .capture import CaptureSet, read_capture_set
from .errors import CalibrationError
from .tables import Tables, load_tables, write_tables

__all__ = ["run_calibration", "format_loo"]


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


def run_calibration(captures: str | Path, out: str | Path, *, grid_step_px: float = 4.0,
                    disp_step_px: float = 0.1, plots: bool = True,
                    progress: Callable[[str], None] | None = _stderr) -> tuple[Tables, dict]:
    """Calibrate from a capture set; returns the loaded tables and the report."""
    t0 = time.monotonic()
    cs = read_capture_set(captures)
    poses = (cs.extra.get("simulation") or {}).get("request", {}).get("poses")
    if poses:
        # The tables take each frame's board as fronto-parallel at its z_mm: a
        # tilted or shifted board would calibrate without complaint and put every
        # point at the wrong depth.
        raise CalibrationError(
            f"{captures}: the board was rendered at {len(poses)} tilted/shifted poses (simulate calibration "
            f"--poses), which is a set for `--method virtual-stereo`; the model-free tables need the board "
            f"fronto-parallel at known distances: render one with `prismdepth simulate calibration --z ...` "
            f"(without --poses) and calibrate from that")
    if progress:
        progress(f"calibrating from {captures}: {len(cs.frames)} frames, {cs.width}x{cs.height}, "
                 f"z = {', '.join(f'{z:g}' for z in cs.distances_mm())} mm")
    samples, info = collect_samples(cs, progress=progress)
    tables = {}
    loo_rows: list[dict] = []
    for band, s in samples.items():
        tables[band] = build_band_tables(s, cs.target, grid_step_px=grid_step_px, disp_step_px=disp_step_px)
        if progress:
            cover = float(np.isfinite(tables[band].disp0).mean())
            progress(f"  {band}: tables built ({tables[band].grid.nu}x{tables[band].grid.nv} grid, "
                     f"{tables[band].xyz.shape[0]} disparity steps, {cover:.0%} of the grid calibrated); "
                     f"leave-one-distance-out ...")
        loo_rows += leave_one_distance_out(s, cs.target, grid_step_px=grid_step_px, disp_step_px=disp_step_px)
    capture_sha = hashlib.sha256(cs.json_path.read_bytes()).hexdigest()
    quality = {"leave_one_distance_out": loo_rows, "dots": info["dots"], "summary": _summary(loo_rows)}
    source = {"captures": str(Path(captures).resolve()), "capture_json_sha256": capture_sha,
              "simulation": bool(cs.extra.get("simulation"))}
    write_tables(out, width=cs.width, height=cs.height, target=cs.target, tables=tables, samples=samples,
                 source=source, quality=quality)
    loaded = load_tables(out)
    report = {"tables": str(Path(out).resolve()), "table_id": loaded.table_id, "elapsed_s": time.monotonic() - t0,
              **quality, "plots": []}
    if plots:
        report["plots"] = _plots(Path(out), cs, samples, loo_rows)
    (Path(out) / "report.json").write_text(json.dumps(report, indent=2, allow_nan=True) + "\n")
    return loaded, report


def _summary(rows: list[dict]) -> dict:
    out = {}
    for band in sorted({r["band"] for r in rows}):
        rel = [r["median_rel"] for r in rows if r["band"] == band and r["points"]]
        rms = [r["rms_rel"] for r in rows if r["band"] == band and r["points"]]
        out[band] = {"median_rel": float(np.median(rel)) if rel else math.nan,
                     "rms_rel_worst": float(max(rms)) if rms else math.nan}
    return out


def format_loo(rows: list[dict]) -> str:
    """The leave-one-distance-out table as text."""
    lines = ["leave-one-distance-out (each interior distance predicted from the others):",
             "band    z (mm)  dots  median |dZ|/Z   RMS |dZ|/Z   max |dZ| (mm)  RMS XY (mm)"]
    for r in rows:
        if r["points"]:
            lines.append(f"{r['band']:<6} {r['z_mm']:7.0f} {r['points']:5d}   {100 * r['median_rel']:8.3f} %"
                         f"    {100 * r['rms_rel']:7.3f} %   {r['max_abs_mm']:10.2f}   {r['rms_xy_mm']:9.2f}")
        else:
            lines.append(f"{r['band']:<6} {r['z_mm']:7.0f}     -   (an end of the range: not predictable without extrapolating)")
    return "\n".join(lines)


def _plots(out: Path, cs: CaptureSet, samples: dict[str, BandSamples], rows: list[dict]) -> list[str]:
    try:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt
    except ImportError:
        return []
    colours = {"red": "tab:red", "green": "tab:green", "blue": "tab:blue"}
    t = cs.target
    written = []
    # Figure 20 of the paper: disparity vs distance for the reference dot and the dots above and below it.
    fig, axes = plt.subplots(1, 3, figsize=(13, 4), sharey=False)
    for ax, (label, dr) in zip(axes, (("reference dot", 0), ("2 rows above", -2), ("2 rows below", 2))):
        for band, s in samples.items():
            r, c = t.ref_row + dr, t.ref_col
            d = s.right[:, r, c, 0] - s.left[:, r, c, 0]
            ax.plot(s.z_mm, d, "o-", color=colours[band], label=band)
        ax.set_title(f"{label} (row {t.ref_row + dr}, col {t.ref_col})")
        ax.set_xlabel("z (mm)")
        ax.set_ylabel("disparity u_R - u_L (px)")
        ax.legend()
    fig.tight_layout()
    p = out / "disparity_vs_distance.png"
    fig.savefig(p, dpi=90)
    plt.close(fig)
    written.append(p.name)
    # Coverage: calibrated dots over the image, per band, coloured by z.
    fig, axes = plt.subplots(1, len(samples), figsize=(4 * len(samples), 6))
    for ax, (band, s) in zip(np.atleast_1d(axes), samples.items()):
        for k, (z, both) in enumerate(zip(s.z_mm, s.shared)):
            sc = ax.scatter(s.left[k][both][:, 0], s.left[k][both][:, 1], s=4, c=np.full(both.sum(), z),
                            vmin=s.z_mm.min(), vmax=s.z_mm.max(), cmap="viridis")
            ax.scatter(s.right[k][both][:, 0], s.right[k][both][:, 1], s=4, c=np.full(both.sum(), z),
                       vmin=s.z_mm.min(), vmax=s.z_mm.max(), cmap="viridis")
        ax.set_xlim(0, cs.width)
        ax.set_ylim(cs.height, 0)
        ax.set_title(f"{band}: dots seen by both halves")
        fig.colorbar(sc, ax=ax, label="z (mm)")
    fig.tight_layout()
    p = out / "coverage.png"
    fig.savefig(p, dpi=80)
    plt.close(fig)
    written.append(p.name)
    # Leave-one-distance-out error per z and band.
    fig, ax = plt.subplots(figsize=(6, 4))
    for band in samples:
        rr = [r for r in rows if r["band"] == band and r["points"]]
        ax.plot([r["z_mm"] for r in rr], [100 * r["median_rel"] for r in rr], "o-", color=colours[band],
                label=f"{band} median")
        ax.plot([r["z_mm"] for r in rr], [100 * r["rms_rel"] for r in rr], "x--", color=colours[band],
                label=f"{band} RMS")
    ax.set_xlabel("z (mm)")
    ax.set_ylabel("|dZ|/Z (%)")
    ax.set_title("leave-one-distance-out error")
    ax.legend(fontsize=8)
    fig.tight_layout()
    p = out / "leave_one_out.png"
    fig.savefig(p, dpi=90)
    plt.close(fig)
    written.append(p.name)
    return written
