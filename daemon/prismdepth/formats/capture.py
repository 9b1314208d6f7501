"""The capture set: the ``prismdepth.capture/1`` interchange format.

A capture set is a directory holding ``capture.json`` and one PNG image per
frame (see "Capture set: prismdepth.capture/1" in daemon/docs/formats.md). It is how
frames travel between the rig (or the simulator) and calibration or offline
depth: calibration frames show the dot target at a known distance ``z_mm``,
scene frames carry the ``seq`` of the R/G/B cycle they belong to.

Reading (:func:`read_capture_set`) is strict and reports every problem of a
set in one :class:`~prismdepth.errors.CaptureError`, so a user fixes them all
in one go. Image sizes are checked from the PNG header, without decoding.
Writing (:func:`write_capture_set`, or :class:`CaptureWriter` to stream frames
as they are captured) builds the set in a temporary directory beside the
destination and renames it into place, so an interrupted write never leaves a
half-written set where a good one was.

Images are RGB in memory and on disk; OpenCV's BGR order is converted at this
boundary and nowhere else.

This module is the format's public face; the code is in three private modules:
``_capture_set`` (the records and the reader), ``_capture_writer`` (the
writer) and ``_capture_checks`` (the checks both use, each collecting problems
rather than raising).
"""

from __future__ import annotations

from ._capture_checks import PathLike
from ._capture_set import (
    CAPTURE_JSON,
    DEFAULT_TARGET,
    FORMAT,
    Z_SAME_MM,
    CaptureSet,
    FrameEntry,
    Target,
    read_capture_set,
)
from ._capture_writer import CaptureWriter, write_capture_set

__all__ = [
    "FORMAT",
    "CAPTURE_JSON",
    "Z_SAME_MM",
    "PathLike",
    "Target",
    "DEFAULT_TARGET",
    "FrameEntry",
    "CaptureSet",
    "CaptureWriter",
    "read_capture_set",
    "write_capture_set",
]
