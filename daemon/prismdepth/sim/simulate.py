"""Write simulated capture sets: the dot board at known distances, or a scene.

The thin I/O edge around :mod:`prismdepth.sim.render`: render each (distance or
cycle, band) frame and stream it into a ``prismdepth.capture/1`` set with
:class:`~prismdepth.formats.capture.CaptureWriter` (atomic: an interrupted run leaves
nothing half-written). What the simulator knew is recorded in the set's
``simulation`` key: the rig, the scene, the seed and, per image, the file of
its per-pixel ground truth (``<image stem>.truth.npz`` holding ``xyz_mm``,
float32 (H, W, 3), NaN where the pixel sees nothing).
"""

from __future__ import annotations

import json
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from .. import __version__
from ..errors import CaptureError
from ..formats.bands import BANDS
from ..formats.capture import DEFAULT_TARGET, CaptureSet, CaptureWriter, Target, read_capture_set
from ..optics.rig import Rig
from .render import render_band
from .scene import Scene, calibration_scene

__all__ = ["BoardPose", "STANDARD_POSES", "parse_poses", "parse_z_list", "simulate_calibration",
           "simulate_scene"]

Progress = Callable[[str], None]


@dataclass(frozen=True)
class BoardPose:
    """Where the dot board is for one posed calibration frame (conventional, Zhang-style calibration).

    ``z_mm`` is the reference dot's distance (the frame's ``z_mm``; give each
    pose its own), ``offset_mm`` its (X, Y), ``tilt_deg`` the board's rotation
    about its vertical and then its horizontal axis (see :class:`~prismdepth.sim.scene.DotBoard`).
    """

    z_mm: float
    offset_mm: tuple[float, float] = (0.0, 0.0)
    tilt_deg: tuple[float, float] = (0.0, 0.0)

    def to_json(self) -> dict:
        return {"z_mm": float(self.z_mm), "offset_mm": [float(v) for v in self.offset_mm],
                "tilt_deg": [float(v) for v in self.tilt_deg]}


#: Twelve tilted and shifted poses over 640..1180 mm: tilts up to 30 degrees about
#: either axis (OpenCV's calibrateCamera needs the board at several orientations),
#: shifts small enough that the reference dot stays in both halves' view.
STANDARD_POSES = tuple(BoardPose(z, (ox, oy), (ty, tx)) for z, ox, oy, ty, tx in (
    (640, -20, 30, 20, 0), (700, 25, -40, -20, 10), (720, 10, 10, 30, 0), (760, 0, 60, 0, -20),
    (820, -30, -60, 15, 15), (880, 20, 0, -25, -10), (940, 0, -30, 10, 25), (1000, -25, 40, 25, -15),
    (1040, -10, -10, -30, 0), (1060, 30, 20, -15, 20), (1120, 0, -70, 20, 10), (1180, -20, 0, -10, -25)))


def parse_poses(text: str) -> list[BoardPose]:
    """Board poses from ``standard`` or a JSON file listing ``{"z_mm", "offset_mm", "tilt_deg"}`` objects."""
    if text == "standard":
        return list(STANDARD_POSES)
    try:
        items = json.loads(Path(text).read_text())
        poses = [BoardPose(float(o["z_mm"]), tuple(float(v) for v in o.get("offset_mm", (0, 0))),
                           tuple(float(v) for v in o.get("tilt_deg", (0, 0)))) for o in items]
        if not poses or any(p.z_mm <= 0 or len(p.offset_mm) != 2 or len(p.tilt_deg) != 2 for p in poses):
            raise ValueError
    except (OSError, ValueError, TypeError, KeyError, AttributeError) as exc:
        raise ValueError(f"expected 'standard' or a JSON file holding a list of poses like "
                         f'{{"z_mm": 800, "offset_mm": [0, 20], "tilt_deg": [15, 0]}}; '
                         f"found {text!r} ({type(exc).__name__}: {exc})") from None
    zs = [p.z_mm for p in poses]
    if len(set(zs)) != len(zs):
        raise ValueError(f"{text}: two poses share a z_mm ({sorted(zs)}); give each pose its own distance, "
                         f"since a capture set groups calibration frames by z_mm")
    return poses


def _stderr(message: str) -> None:
    print(message, file=sys.stderr, flush=True)


def parse_z_list(text: str) -> list[float]:
    """Distances from ``START:STOP:STEP`` (STOP included) or ``Z1,Z2,...``, in mm."""
    try:
        if ":" in text:
            parts = [float(p) for p in text.split(":")]
            if len(parts) != 3 or parts[2] <= 0 or parts[1] < parts[0]:
                raise ValueError
            start, stop, step = parts
            count = int(np.floor((stop - start) / step + 1e-9)) + 1
            values = [start + i * step for i in range(count)]
        else:
            values = [float(p) for p in text.split(",") if p.strip()]
        if not values or any(v <= 0 for v in values):
            raise ValueError
    except ValueError:
        raise ValueError(f"expected distances as START:STOP:STEP (e.g. 600:1200:100) or a list "
                         f"(e.g. 600,900,1200), all positive mm; found {text!r}") from None
    return sorted(set(values))


def _size(rig: Rig, width: int | None, height: int | None) -> tuple[int, int]:
    camera = rig.pinhole(width, height)
    return camera.width, camera.height


def _save_truth(writer: CaptureWriter, image_file: str, xyz_mm: np.ndarray, index: dict[str, str]) -> None:
    name = image_file[:-4] + ".truth.npz"
    np.savez_compressed(writer.sidecar_path(name), xyz_mm=xyz_mm)
    index[image_file] = name


def simulate_calibration(rig: Rig, z_mm: Sequence[float], out: str | Path, *, frames: int = 1,
                         target: Target = DEFAULT_TARGET, bands: Iterable[str] = BANDS,
                         width: int | None = None, height: int | None = None, seed: int = 0,
                         truth: bool = False, overwrite: bool = False, reuse: bool = False,
                         progress: Progress | None = _stderr,
                         poses: Sequence[BoardPose] | None = None) -> CaptureSet:
    """Render the dot board at each distance under each LED, ``frames`` times, into a capture set.

    Each frame gets its own noise (seeded from ``seed``, the frame's z, band and
    index), so averaging frames behaves as on the real rig. With ``reuse``, a
    set already at ``out`` that was simulated with the same rig, request and
    seed is kept instead of rendered again. With ``poses``, the board is
    rendered at each pose (tilted, shifted) instead of fronto-parallel at
    ``z_mm`` (which is then ignored); the poses are recorded in
    ``simulation.request.poses``. Such a set is for conventional calibration
    (:mod:`prismdepth.baselines.virtual_stereo`), not for the model-free tables, which
    assume a fronto-parallel board.
    """
    if poses:
        z_mm = [p.z_mm for p in poses]
        if len(set(z_mm)) != len(z_mm):
            raise ValueError(f"poses: two share a z_mm ({sorted(z_mm)}); give each pose its own distance")
    w, h = _size(rig, width, height)
    bands = tuple(bands)
    truth_files: dict[str, str] = {}
    extra = {"simulation": {"generator": f"prismdepth {__version__}", "kind": "calibration",
                            "rig": rig.to_dict(), "seed": seed, "truth": truth_files,
                            "request": {"z_mm": [float(z) for z in z_mm], "frames": frames, "bands": list(bands),
                                        "target": target.to_json(), "truth": truth}}}
    if poses:
        extra["simulation"]["request"]["poses"] = [p.to_json() for p in poses]
    pose_of = {p.z_mm: p for p in poses or ()}
    existing = _reusable(out, extra, w, h) if reuse else None
    if existing is not None:
        if progress:
            progress(f"  {out}: already holds this calibration set (same rig, distances, seed); kept")
        return existing
    def board(z: float):
        p = pose_of.get(z)
        return calibration_scene(target, float(z)) if p is None else calibration_scene(
            target, float(z), offset_mm=tuple(p.offset_mm), tilt_deg=tuple(p.tilt_deg))

    jobs = [(board(z), band, _frame_seed(seed, int(round(z * 10)), k), {"z_mm": float(z)})
            for z in z_mm for band in bands for k in range(frames)]
    with CaptureWriter(out, width=w, height=h, target=target, extra=extra, overwrite=overwrite) as writer:
        _render_into(writer, rig, jobs, w, h, truth_files if truth else None, progress)
    assert writer.capture_set is not None
    return writer.capture_set


def simulate_scene(rig: Rig, scene: Scene, out: str | Path, *, cycles: int = 1, width: int | None = None,
                   height: int | None = None, seed: int = 0, truth: bool = True, overwrite: bool = False,
                   reuse: bool = False, progress: Progress | None = _stderr) -> CaptureSet:
    """Render ``cycles`` R/G/B cycles of a static scene into a capture set (``seq`` = cycle)."""
    w, h = _size(rig, width, height)
    truth_files: dict[str, str] = {}
    extra = {"simulation": {"generator": f"prismdepth {__version__}", "kind": "scene", "rig": rig.to_dict(),
                            "scene": {"name": scene.name, **scene.source}, "seed": seed, "truth": truth_files,
                            "request": {"cycles": cycles, "truth": truth}}}
    existing = _reusable(out, extra, w, h) if reuse else None
    if existing is not None:
        if progress:
            progress(f"  {out}: already holds this scene set (same rig, scene, seed); kept")
        return existing
    jobs = [(scene, band, _frame_seed(seed, seq, 0), {"seq": seq}) for seq in range(cycles) for band in BANDS]
    with CaptureWriter(out, width=w, height=h, extra=extra, overwrite=overwrite) as writer:
        _render_into(writer, rig, jobs, w, h, truth_files if truth else None, progress)
    assert writer.capture_set is not None
    return writer.capture_set


def _render_into(writer: CaptureWriter, rig: Rig, jobs: list, width: int, height: int,
                 truth_files: dict[str, str] | None, progress: Progress | None) -> None:
    """Render each (scene, band, seed, frame keys) job and add it to the set, with its truth if asked."""
    t0 = time.monotonic()
    for done, (scene, band, frame_seed, keys) in enumerate(jobs, start=1):
        frame = render_band(rig, scene, band, width=width, height=height, seed=frame_seed)
        entry = writer.add(frame.image, band, **keys)
        if truth_files is not None:
            _save_truth(writer, entry.file, frame.truth_xyz_mm, truth_files)
        if progress:
            progress(_progress_line(done, len(jobs), t0, entry.file))


def _reusable(out: str | Path, extra: dict, width: int, height: int) -> CaptureSet | None:
    """The set at ``out`` if it was simulated from exactly this request, else None."""
    try:
        cs = read_capture_set(out)
    except CaptureError:
        return None
    old = cs.extra.get("simulation", {})
    new = json.loads(json.dumps(extra["simulation"]))  # tuples -> lists, as stored
    same = (cs.width, cs.height) == (width, height) and all(
        old.get(k) == new.get(k) for k in ("generator", "kind", "rig", "seed", "request", "scene"))
    return cs if same else None


def _frame_seed(seed: int, a: int, b: int) -> int:
    return int(np.random.SeedSequence([seed, a, b]).generate_state(1)[0])


def _progress_line(done: int, total: int, t0: float, name: str) -> str:
    elapsed = time.monotonic() - t0
    eta = elapsed / done * (total - done)
    return f"  [{done:3d}/{total}] {name}  {elapsed:6.1f} s elapsed, ~{eta:5.0f} s left"
