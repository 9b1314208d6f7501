"""One-shot live calibration: ``prismdepth calibrate --live --z 600:1200:100``.

Drives the LEDs and the camera directly (no band scheduler: calibration is
not real time). For each distance the operator places the board and presses
Enter, while a live line shows how many dots each half sees under each LED
and whether the reference dot is found; with the sim rig (``--yes``) the
camera moves its own board. A capture where either half misses the
reference dot, or the halves share too few dots, is refused and the operator
asked again. N frames per band are captured; a frame counts only if the LED
log shows its band lit every row's whole exposure (the rolling shutter would
otherwise hand us a half-lit frame right after a switch).

At the end the capture set is saved (atomically, :class:`CaptureWriter`),
the tables are built into a staging directory beside the destination,
loaded back (which validates shapes, dtypes and hashes) and checked against
a leave-one-distance-out bound, and only then swapped into place: a failed
or poor calibration never replaces a good table set.
"""

from __future__ import annotations

import select
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Callable, Sequence

import numpy as np

from ..errors import CalibrationError, PrismDepthError
from ..formats.bands import BANDS, band_channel
from ..formats.capture import DEFAULT_TARGET, CaptureWriter, Target
from .build import measure_frame
from .dots import detect_dots, find_split

__all__ = ["LiveCalibration", "DotCount", "count_dots"]

#: Refuse to install tables whose leave-one-distance-out median error exceeds this (relative).
MAX_LOO_MEDIAN_REL = 0.01


@dataclass(frozen=True)
class DotCount:
    band: str
    left: int
    right: int
    reference_left: bool
    reference_right: bool

    def __str__(self) -> str:
        mark = lambda ok: "ref" if ok else "NO ref"  # noqa: E731
        return f"{self.band}: L {self.left} ({mark(self.reference_left)}) R {self.right} ({mark(self.reference_right)})"


def count_dots(image: np.ndarray, band: str, target: Target, focal_px_hint: float, z_mm: float) -> DotCount:
    """Dots each half sees in one frame, and whether each half has the reference dot (for the live line)."""
    channel = band_channel(image, band)
    try:
        first, last, _split = find_split(channel)
    except ValueError:
        return DotCount(band, 0, 0, False, False)
    max_dot_px = 1.5 * target.dot_diameter_mm * focal_px_hint / z_mm
    left = detect_dots(channel, (0, first), max_dot_px)
    right = detect_dots(channel, (last + 1, channel.shape[1]), max_dot_px)
    return DotCount(band, len(left), len(right), left.reference >= 0, right.reference >= 0)


def _frame_lit_by(leds, frame, band: str) -> bool:
    """True if ``band`` alone certainly lit every row of ``frame`` for its whole exposure."""
    return leds.band_alone_between(frame.t_ns, frame.exposure_end_ns) == band


class LiveCalibration:
    """The calibration session; :meth:`run` does it all and returns the loaded tables and report.

    ``place_board(z_mm)``: None for a person (prompted on the terminal), or a
    callable that puts the board at ``z_mm`` and returns the (started) camera
    to use from then on: the sim rig opens a camera on the board's new scene.
    ``out`` is
    where the tables are installed; ``captures`` where the capture set goes.
    """

    def __init__(self, *, camera, leds, target: Target, z_mm: Sequence[float], out: str | Path,
                 captures: str | Path, frames: int = 3, bands: Sequence[str] = BANDS,
                 focal_px_hint: float = 1357.0, place_board: Callable[[float], object] | None = None,
                 grid_step_px: float = 4.0, disp_step_px: float = 0.1, plots: bool = True,
                 overwrite_captures: bool = False, max_loo_median_rel: float = MAX_LOO_MEDIAN_REL,
                 say: Callable[[str], None] = lambda m: print(m, file=sys.stderr, flush=True),
                 stdin=None, read_timeout_s: float = 2.0, max_attempts: int = 5):
        if frames < 1:
            raise PrismDepthError(f"--frames: expected 1 or more, found {frames}")
        if len(z_mm) < 3:
            raise PrismDepthError(f"--z: calibration needs 3 or more distances (2 to build, 1 to check), "
                                  f"found {list(z_mm)}")
        self.camera, self.leds, self.target = camera, leds, target
        self.z_mm, self.frames, self.bands = list(z_mm), frames, list(bands)
        self.out, self.captures = Path(out), Path(captures)
        self.focal_px_hint, self.place_board = focal_px_hint, place_board
        self.grid_step_px, self.disp_step_px, self.max_loo = grid_step_px, disp_step_px, max_loo_median_rel
        self.plots, self.overwrite_captures = plots, overwrite_captures
        self.say, self.stdin = say, stdin if stdin is not None else sys.stdin
        self.read_timeout_s, self.max_attempts = read_timeout_s, max_attempts

    # -- frames --------------------------------------------------------------------

    def _grab(self, band: str, n: int) -> list[np.ndarray]:
        """n frames lit by ``band`` alone, whole exposure of every row (earlier frames are skipped)."""
        self.leds.light(band)
        images: list[np.ndarray] = []
        deadline = time.monotonic() + self.read_timeout_s * (n + 3)
        while len(images) < n:
            if time.monotonic() > deadline:
                raise PrismDepthError(f"no fully {band}-lit frame within {self.read_timeout_s * (n + 3):.0f} s; "
                                      "is the camera streaming and the LED wired to its pin?")
            frame = self.camera.read(timeout_s=self.read_timeout_s)
            if _frame_lit_by(self.leds, frame, band):
                images.append(frame.image.copy())
        return images

    def _wait_for_operator(self, z: float) -> None:
        """Live dot counts until the operator presses Enter (a person at a terminal)."""
        self.say(f"place the board at z = {z:g} mm, facing the camera, reference dot near the middle; "
                 "press Enter to capture")
        while True:
            counts = [count_dots(self._grab(b, 1)[0], b, self.target, self.focal_px_hint, z) for b in self.bands]
            sys.stderr.write("\r  " + " | ".join(map(str, counts)) + "   ")
            sys.stderr.flush()
            ready, _, _ = select.select([self.stdin], [], [], 0.0)
            if ready:
                self.stdin.readline()
                sys.stderr.write("\n")
                return

    def capture_distance(self, z: float) -> dict[str, list[np.ndarray]]:
        """The frames of one distance, per band, after the checks above; raises after max_attempts refusals."""
        for attempt in range(1, self.max_attempts + 1):
            if self.place_board is not None:
                self.camera = self.place_board(z)
            else:
                self._wait_for_operator(z)
            shots = {b: self._grab(b, self.frames) for b in self.bands}
            problems = []
            for b, imgs in shots.items():
                mean = np.mean([band_channel(i, b) for i in imgs], axis=0).astype(np.float32)
                try:
                    lat = measure_frame(mean, self.target, self.focal_px_hint, z, where=f"z = {z:g} mm, {b}")
                    self.say(f"  z = {z:g} mm {b}: {lat.dots_left} dots left, {lat.dots_right} right, "
                             f"{int(lat.shared.sum())} seen by both")
                except CalibrationError as exc:
                    problems.append(str(exc))
            if not problems:
                return shots
            self.say("  capture refused:\n    " + "\n    ".join(problems))
            if self.place_board is not None and attempt == self.max_attempts:
                break
            self.say(f"  attempt {attempt} of {self.max_attempts}: fix the board and try again")
        raise CalibrationError(f"z = {z:g} mm: {self.max_attempts} captures refused; see the messages above")

    # -- the whole session ----------------------------------------------------------

    def run(self):
        from .run import format_loo, run_calibration

        self.leds.off()
        self.camera.start()
        try:
            # A capture set already at --captures is another session's frames: kept unless --overwrite
            # (refused here, before the board is placed even once).
            with CaptureWriter(self.captures, width=self.camera.width, height=self.camera.height,
                               target=self.target, overwrite=self.overwrite_captures,
                               extra={"live_calibration": {"frames_per_band": self.frames,
                                                           "camera": getattr(self.camera, "name", "?")}}) as writer:
                for z in self.z_mm:
                    for band, imgs in self.capture_distance(z).items():
                        for img in imgs:
                            writer.add(img, band, z_mm=z)
                    self.say(f"z = {z:g} mm captured ({self.frames} frame(s) per band)")
        finally:
            self.leds.off()
            self.camera.stop()
        self.say(f"capture set saved: {self.captures}")
        # run_calibration stages, loads back, checks (here against the live bound) and only then swaps in.
        try:
            tables, report = run_calibration(self.captures, self.out, grid_step_px=self.grid_step_px,
                                             disp_step_px=self.disp_step_px, plots=self.plots, progress=self.say,
                                             overwrite=True, focal_px_hint=self.focal_px_hint,
                                             max_loo_median_rel=self.max_loo)
        except CalibrationError as exc:
            raise CalibrationError(f"{exc}\n(the capture set is kept at {self.captures}: recalibrate from it with "
                                   f"prismdepth calibrate --captures {self.captures} --out {self.out})") from None
        self.say(format_loo(report["leave_one_distance_out"]))
        self.say(f"tables installed: {self.out} ({tables.table_id})")
        return tables, report


@dataclass(frozen=True)
class SimRigHooks:
    """What the live calibration needs of the simulated rig; the command line hands it in.

    Calibration never imports the simulator (the import contracts check it): for ``[camera]
    backend = "sim"`` the command line passes these, built from :mod:`prismdepth.sim`.
    """

    #: ``open_camera(cfg, leds, target, z_mm)``: a camera that sees ``target`` at ``z_mm``
    open_camera: Callable[[Any, Any, Target, float], Any]
    #: ``focal_px(cfg)``: the rig's focal length at ``[camera] width``, px
    focal_px: Callable[[Any], float]


def run_live(args, sim: SimRigHooks | None = None) -> int:
    """``prismdepth calibrate --live``: camera and LEDs from the daemon config (or the sim rig, through ``sim``)."""
    import datetime

    from ..runtime.config import apply_overrides, load_config, sim_overrides
    from ..runtime.wiring import open_daemon_camera
    from ..runtime.leds import BandLeds, make_pin_factory

    if not args.z:
        raise PrismDepthError("calibrate --live needs --z, the board distances in mm (e.g. --z 600:1200:100)")
    cfg = load_config(args.config)
    if args.sim:
        cfg = apply_overrides(cfg, **{k: v for k, v in sim_overrides("").items() if k != "tables__dir"})
    if cfg.camera.backend == "replay":
        raise PrismDepthError("calibrate --live needs a camera (picamera2 or sim), not [camera] backend = \"replay\"")
    simulated = cfg.camera.backend == "sim"
    if simulated and sim is None:
        raise PrismDepthError("[camera] backend = \"sim\" needs the simulator's camera: run it as prismdepth "
                              "calibrate --live (the command line hands it in)")
    if simulated and not args.yes:
        raise PrismDepthError("the sim rig moves its own board: add --yes")
    out = Path(args.out or cfg.tables.dir)
    stamp = datetime.datetime.now().strftime("%Y%m%d-%H%M%S")
    captures = Path(args.captures) if args.captures else out.parent / f"captures-{stamp}"
    from .build import check_steps

    check_steps(args.grid_step, args.disp_step)  # before the first board placement, not after the captures
    if args.focal_px:
        focal_px = args.focal_px
    elif simulated:
        focal_px = sim.focal_px(cfg)
    else:
        focal_px = 0.83 * cfg.camera.width  # run_calibration's guess (~62 degrees); --focal-px for other lenses
    target = DEFAULT_TARGET
    factory = make_pin_factory(cfg.leds.pin_factory, pwm=cfg.leds.pwm)
    # A factory made here (lgpio opens a gpiochip handle) is closed with the LEDs, as the daemon's;
    # "default" (None) is gpiozero's shared one, which must stay open.
    leds = BandLeds(cfg.leds.pins, brightness=cfg.leds.brightness, pwm=cfg.leds.pwm,
                    active_high=cfg.leds.active_high, pin_factory=factory, close_pin_factory=factory is not None)
    try:
        camera = sim.open_camera(cfg, leds, target, args.z[0]) if simulated else open_daemon_camera(cfg, leds)
        place = None
        if simulated:
            current = [camera, args.z[0]]

            def place(z_mm: float):
                # The sim rig "moves its board" by rendering the board at z_mm (cached on disk per z).
                if z_mm != current[1]:
                    current[0].close()
                    current[0] = sim.open_camera(cfg, leds, target, z_mm)
                    current[0].start()
                    current[1] = z_mm
                return current[0]
        session = LiveCalibration(camera=camera, leds=leds, target=target, z_mm=args.z, out=out,
                                  captures=captures, frames=args.frames, focal_px_hint=focal_px, place_board=place,
                                  grid_step_px=args.grid_step, disp_step_px=args.disp_step, plots=not args.no_plots,
                                  overwrite_captures=args.overwrite)
        try:
            session.run()
        finally:
            session.camera.close()
    finally:
        leds.close()
    return 0
