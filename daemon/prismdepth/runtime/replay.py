"""Replay: a ``prismdepth.capture/1`` scene set played as a camera (``[camera] backend = "replay"``)."""

from __future__ import annotations

import math
import os
import time

import numpy as np
from numpy.typing import NDArray

from ..errors import CameraError, CaptureError, EndOfFrames
from ..formats.bands import BANDS
from ..formats.capture import read_capture_set
from .camera import CameraFrame, _read_only

__all__ = ["ReplayCamera"]


class ReplayCamera:
    """Plays the scene frames of a ``prismdepth.capture/1`` set.

    Frames go out in ``seq`` order, R, G, B within a cycle (the file order
    within a band), each image decoded once up front so replay is not limited
    by PNG decoding. Each frame's ``t_ns`` is the monotonic time it was due
    (``fps`` set: a regular clock, like a sensor's; it is emitted at or just
    after that time) or emitted (``fps`` None), ``band_hint`` the band
    recorded in the set; exposure and readout are unknown (0).

    Parameters
    ----------
    capture_dir : path
        The capture set (must hold scene frames, i.e. frames with ``seq``).
    fps : float or None
        Emission rate; None or 0 emits as fast as ``read()`` is called. A
        reader that falls behind gets the next frame at once (no burst to catch up).
    loop : bool
        Start again after the last frame; otherwise ``read()`` then raises
        :class:`EndOfFrames`.
    """

    name = "replay"

    def __init__(self, capture_dir: str | os.PathLike, *, fps: float | None = 30.0, loop: bool = True) -> None:
        if fps is not None and (not math.isfinite(fps) or fps < 0):
            raise CameraError(f"fps: expected a frame rate > 0 (or 0/None for as fast as possible), found {fps}")
        try:
            cs = read_capture_set(capture_dir)
        except CaptureError as exc:
            raise CameraError(f"cannot replay {os.fspath(capture_dir)}: {exc}") from None
        entries = cs.scene_frames()
        if not entries:
            raise CameraError(f"{os.fspath(capture_dir)} holds no scene frames (frames with \"seq\"), only "
                              f"calibration frames; replay a set made by `prismdepth simulate scene` or a capture")
        order = {e: i for i, e in enumerate(cs.frames)}
        entries.sort(key=lambda e: (e.seq, BANDS.index(e.band), order[e]))
        self.width, self.height = cs.width, cs.height
        self.capture_set = cs
        self._frames: list[tuple[NDArray[np.uint8], str]] = []
        for e in entries:
            try:
                img = cs.load_image(e)
            except CaptureError as exc:
                raise CameraError(f"cannot replay {os.fspath(capture_dir)}: {exc}") from None
            if img.dtype == np.uint16:
                img = (img >> 8).astype(np.uint8)  # frames are 8-bit like picamera2's; keep the top bits
            self._frames.append((_read_only(np.ascontiguousarray(img)), e.band))
        self.period_ns = int(round(1e9 / fps)) if fps else 0
        self.loop = bool(loop)
        self._i = 0
        self._seq = 0
        self._due_ns: int | None = None
        self._started = False
        self._closed = False
        self.stats = {"frames": 0, "late": 0}

    def __len__(self) -> int:
        return len(self._frames)

    def start(self) -> None:
        if self._closed:
            raise CameraError("the camera is closed; make a new one")
        self._started = True
        self._due_ns = time.monotonic_ns()

    def read(self, timeout_s: float) -> CameraFrame:
        if not self._started:
            raise CameraError("read() before start(); call start() first")
        if self._i >= len(self._frames):
            if not self.loop:
                raise EndOfFrames(f"replay of {self.capture_set.root} finished after {self._seq} frames")
            self._i = 0
        now = time.monotonic_ns()
        if self.period_ns:
            assert self._due_ns is not None
            if now > self._due_ns + self.period_ns:
                self.stats["late"] += 1
                self._due_ns = now
            wait_s = (self._due_ns - now) / 1e9
            if wait_s > timeout_s:
                time.sleep(max(0.0, timeout_s))
                raise CameraError(f"no frame within {timeout_s:.3f} s: the next is due in {wait_s:.3f} s "
                                  f"at {1e9 / self.period_ns:g} fps")
            if wait_s > 0:
                time.sleep(wait_s)
            # Stamped with its due time, as a sensor stamps frames on its own regular clock.
            t_ns = self._due_ns
            self._due_ns += self.period_ns
        else:
            t_ns = time.monotonic_ns()
        image, band = self._frames[self._i]
        frame = CameraFrame(image, self._seq, t_ns, 0.0, self.period_ns / 1000.0, 0, band_hint=band)
        self._i += 1
        self._seq += 1
        self.stats["frames"] += 1
        return frame

    def stop(self) -> None:
        self._started = False

    def close(self) -> None:
        """Safe to call twice; frees the decoded images."""
        self._closed = True
        self._started = False
        self._frames = []

    def __enter__(self) -> ReplayCamera:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
