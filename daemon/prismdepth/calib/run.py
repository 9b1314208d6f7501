"""``prismdepth calibrate``: a capture set in, a validated table set and a report out.

The I/O edge around :mod:`prismdepth.calib.build`: read the capture set, measure
every (z, band), build the tables, run leave-one-distance-out validation,
check them (coverage, leave-one-out error), write the set into a staging
directory (:func:`prismdepth.formats.tables.write_table_files`) with its report
(``report.json`` plus PNG plots when matplotlib is installed), load it back
to prove it validates, and only then swap it into place.
"""

from __future__ import annotations

import hashlib
import math
import os
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

from ..errors import CalibrationError
from ..formats.atomic import atomic_dir, write_synced
from ..formats.capture import CaptureSet, read_capture_set
from ..formats.tables import BandSamples, Tables, check_destination, json_text, load_tables, write_table_files
from .build import build_band_tables, check_steps, check_table_size, collect_samples, leave_one_distance_out

__all__ = ["run_calibration", "format_loo", "MAX_LOO_MEDIAN_REL", "MIN_COVERAGE"]


def _stderr(msg: str) -> None:
    print(msg, file=sys.stderr, flush=True)


#: Refuse to install a set whose worst leave-one-distance-out median |dZ|/Z exceeds this. Offline the
#: bound only catches absurd results (a good rig gives 0.1-0.4 %); live calibration passes its own 1 %.
MAX_LOO_MEDIAN_REL = 0.05
#: Refuse a band whose dense tables calibrate less than this fraction of their grid (a good set: 25-35 %).
MIN_COVERAGE = 0.01


def run_calibration(captures: str | Path, out: str | Path, *, grid_step_px: float = 4.0,
                    disp_step_px: float = 0.1, plots: bool = True,
                    progress: Callable[[str], None] | None = _stderr, overwrite: bool = False,
                    focal_px_hint: float | None = None, max_loo_median_rel: float = MAX_LOO_MEDIAN_REL,
                    min_coverage: float = MIN_COVERAGE) -> tuple[Tables, dict]:
    """Calibrate from a capture set; returns the loaded tables and the report.

    The set is built in a staging directory beside ``out``, loaded back (the
    daemon's own validation), checked (every band calibrates at least
    ``min_coverage`` of its grid; no interior distance is predicted worse
    than ``max_loo_median_rel``), given its ``report.json`` and plots, and
    only then swapped into place: a failed or poor calibration never replaces
    a good set.

    Parameters
    ----------
    overwrite : bool
        Replace a table set already at ``out`` (default: refuse, before any work).
    focal_px_hint : float, optional
        The lens's focal length in pixels at this frame size, only to bound the dot size searched for;
        default 0.83 x width (a ~62 degree field of view). Give it for narrower or wider lenses.

    Raises
    ------
    CalibrationError
        Bad steps, frames that cannot be calibrated, or tables that fail the checks above.
    TablesError
        ``out`` holds a table set and ``overwrite`` is false, or holds something that is not a table set.
    """
    t0 = time.monotonic()
    # Everything that can be refused without the frames is refused before the minutes of detection.
    check_steps(grid_step_px, disp_step_px)
    dest = Path(os.path.abspath(out))
    check_destination(dest, overwrite)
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
    cs.calibration_target()  # a scene set is refused before the progress line, which would show no z
    if progress:
        progress(f"calibrating from {captures}: {len(cs.frames)} frames, {cs.width}x{cs.height}, "
                 f"z = {', '.join(f'{z:g}' for z in cs.distances_mm())} mm")
    samples, info = collect_samples(cs, focal_px_hint=focal_px_hint, progress=progress)
    for s in samples.values():
        check_table_size(s, grid_step_px, disp_step_px)
    tables = {}
    loo_rows: list[dict] = []
    coverage = {}
    for band, s in samples.items():
        tables[band] = build_band_tables(s, cs.target, grid_step_px=grid_step_px, disp_step_px=disp_step_px)
        coverage[band] = float(np.isfinite(tables[band].disp0).mean())
        if progress:
            progress(f"  {band}: tables built ({tables[band].grid.nu}x{tables[band].grid.nv} grid, "
                     f"{tables[band].xyz.shape[0]} disparity steps, {coverage[band]:.0%} of the grid calibrated); "
                     f"leave-one-distance-out ...")
        loo_rows += leave_one_distance_out(s, cs.target, grid_step_px=grid_step_px, disp_step_px=disp_step_px)
    _check_quality(dest, coverage, loo_rows, min_coverage, max_loo_median_rel)
    capture_sha = hashlib.sha256(cs.json_path.read_bytes()).hexdigest()
    quality = {"leave_one_distance_out": loo_rows, "dots": info["dots"], "summary": _summary(loo_rows),
               "coverage": coverage}
    source = {"captures": str(Path(captures).resolve()), "capture_json_sha256": capture_sha,
              "simulation": bool(cs.extra.get("simulation"))}
    # Checked again before the swap: something may have appeared there meanwhile.
    with atomic_dir(dest, replace=lambda p: check_destination(p, overwrite)) as staging:
        write_table_files(staging, width=cs.width, height=cs.height, target=cs.target, tables=tables,
                          samples=samples, source=source, quality=quality)
        staged = load_tables(staging)  # hashes, shapes, dtypes: what the daemon checks at start
        report = {"tables": str(dest), "table_id": staged.table_id, "elapsed_s": time.monotonic() - t0,
                  **quality, "plots": []}
        # The report before the plots, so that a failing plot cannot cost it.
        write_synced(staging / "report.json", json_text(report))
        if plots:
            try:
                report["plots"] = _plots(staging, cs, samples, loo_rows)
            except Exception as exc:  # noqa: BLE001 - the plots are an extra; the tables and report stand
                report["plots_error"] = f"{type(exc).__name__}: {exc}"
                if progress:
                    progress(f"  plots not written ({report['plots_error']}); the tables and report.json are")
            report["elapsed_s"] = time.monotonic() - t0
            write_synced(staging / "report.json", json_text(report))
    return load_tables(dest), report


def _check_quality(dest: Path, coverage: dict[str, float], rows: list[dict], min_coverage: float,
                   max_loo_median_rel: float) -> None:
    """Refuse tables that would be worse than none: ~0 coverage or an absurd leave-one-distance-out error."""
    problems = []
    for band, cover in coverage.items():
        if not cover >= min_coverage:
            problems.append(f"{band}: {cover:.1%} of the table grid calibrated, expected at least {min_coverage:.0%} "
                            f"(the dots' quads seen by both halves at every distance)")
    for band in coverage:
        predicted = [r for r in rows if r["band"] == band and r["points"]]
        interior = _interior(rows, band)
        if interior and not predicted:
            problems.append(f"{band}: no dot of any interior distance could be predicted from the others")
        else:
            problems += [f"{band} at {r['z_mm']:g} mm: no dot could be predicted from the other distances "
                         f"(expected the board where the neighbouring distances saw it)"
                         for r in interior if not r["points"]]
        for r in predicted:
            if not r["median_rel"] <= max_loo_median_rel:
                problems.append(f"{band} at {r['z_mm']:g} mm: leave-one-distance-out median |dZ|/Z "
                                f"{100 * r['median_rel']:.2f} %, expected at most {100 * max_loo_median_rel:.2f} %")
    if problems:
        was = "the table set there is untouched" if (dest / "tables.json").is_file() else "nothing was written"
        raise CalibrationError(
            f"{dest}: the new tables fail their checks, so they were not installed ({was}):\n  "
            + "\n  ".join(problems) + "\ncheck focus, lighting, that the board was flat, fronto-parallel and at "
            "the stated distances, and that target rows/cols/pitch in capture.json describe the board")


def _interior(rows: list[dict], band: str) -> list[dict]:
    """``band``'s leave-one-distance-out rows but those of its nearest and farthest distance (not predictable)."""
    own = sorted((r for r in rows if r["band"] == band), key=lambda r: r["z_mm"])
    return own[1:-1]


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
    interior = {id(r) for band in {r["band"] for r in rows} for r in _interior(rows, band)}
    for r in rows:
        if r["points"]:
            lines.append(f"{r['band']:<6} {r['z_mm']:7.0f} {r['points']:5d}   {100 * r['median_rel']:8.3f} %"
                         f"    {100 * r['rms_rel']:7.3f} %   {r['max_abs_mm']:10.2f}   {r['rms_xy_mm']:9.2f}")
        elif id(r) in interior:
            lines.append(f"{r['band']:<6} {r['z_mm']:7.0f}     0   (no dot could be predicted from the other "
                         f"distances)")
        else:
            lines.append(f"{r['band']:<6} {r['z_mm']:7.0f}     -   "
                         f"(an end of the range: not predictable without extrapolating)")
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
        r, c = t.ref_row + dr, t.ref_col
        if not (0 <= r < t.rows and 0 <= c < t.cols):
            # A reference dot near the board's edge: no such row (a negative index would wrap to another dot).
            ax.set_title(f"{label}: row {r} is not on the board")
            ax.set_axis_off()
            continue
        for band, s in samples.items():
            d = s.right[:, r, c, 0] - s.left[:, r, c, 0]
            ax.plot(s.z_mm, d, "o-", color=colours[band], label=band)
        ax.set_title(f"{label} (row {r}, col {c})")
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
