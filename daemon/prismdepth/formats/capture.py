"""The capture set: the ``prismdepth.capture/1`` interchange format.

A capture set is a directory holding ``capture.json`` and one PNG image per
frame (see "Capture set: prismdepth.capture/1" in FORMATS.md). It is how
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
"""

from __future__ import annotations

import json
import math
import numbers
import os
import struct
from collections.abc import Iterable, Mapping
from contextlib import ExitStack
from dataclasses import dataclass, field
from pathlib import Path, PurePosixPath, PureWindowsPath
from types import TracebackType
from typing import Any, Union

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import CaptureError
from .atomic import atomic_dir, write_synced
from .bands import BANDS

__all__ = [
    "FORMAT",
    "CAPTURE_JSON",
    "Target",
    "DEFAULT_TARGET",
    "FrameEntry",
    "CaptureSet",
    "CaptureWriter",
    "read_capture_set",
    "write_capture_set",
]

#: The value of the ``format`` key this module reads and writes.
FORMAT = "prismdepth.capture/1"
#: The name of the description file inside a capture set directory.
CAPTURE_JSON = "capture.json"

PathLike = Union[str, "os.PathLike[str]"]

# Top-level keys the format defines, in the order they are written. Any other
# top-level key is kept verbatim in CaptureSet.extra.
_RESERVED_KEYS = ("format", "width", "height", "target", "frames")
_FRAME_KEYS = ("file", "band", "z_mm", "seq")
_TARGET_KEYS = ("rows", "cols", "pitch_mm", "dot_diameter_mm", "reference")
_REFERENCE_KEYS = ("row", "col", "inner_diameter_mm")
_IMAGE_DTYPES = (np.dtype(np.uint8), np.dtype(np.uint16))

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
# Signature, then the IHDR chunk: length (4), type (4), width (4), height (4),
# bit depth (1), colour type (1). That is all the header check needs.
_PNG_HEADER_BYTES = 26
#: Calibration distances closer than this (mm) are one: a nanometre, far below any board's placement,
#: far above float noise in hand-written or computed z_mm.
Z_SAME_MM = 1e-6
#: Every PNG ends with this empty IEND chunk (length 0, type, CRC). Checked before decoding: libpng reports
#: a truncated file on stderr itself ("libpng error: ..."), beside our own message.
_PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"
_PNG_RGB = 2
_PNG_COLOUR_TYPES = {
    0: "grayscale",
    2: "RGB",
    3: "palette (indexed colour)",
    4: "grayscale + alpha",
    6: "RGBA",
}
_OTHER_IMAGE_SIGNATURES = (
    (b"\xff\xd8\xff", "it looks like a JPEG"),
    (b"II*\x00", "it looks like a TIFF"),
    (b"MM\x00*", "it looks like a TIFF"),
    (b"BM", "it looks like a BMP"),
    (b"GIF8", "it looks like a GIF"),
    (b"\x93NUMPY", "it looks like a .npy array"),
)


class _Missing:
    """Marks a JSON key that is absent (``None`` is JSON ``null``, a value)."""

    def __repr__(self) -> str:
        return "<missing>"


_MISSING: Any = _Missing()


# --------------------------------------------------------------------------
# Small checkers. Each returns a problem string (prefixed with the JSON path
# of the value) or None, so callers can collect every problem of a file.


def _describe(value: Any) -> str:
    """Name a value the way a JSON reader would see it, for error messages."""
    if value is None:
        return "null"
    if isinstance(value, (bool, np.bool_)):
        return f"boolean {'true' if value else 'false'}"
    if isinstance(value, numbers.Integral):
        return f"integer {int(value)}"
    if isinstance(value, numbers.Real):
        return f"number {float(value)!r}"
    if isinstance(value, str):
        text = value if len(value) <= 60 else value[:57] + "..."
        return f"string {text!r}"
    if isinstance(value, np.ndarray):
        return f"a numpy array of shape {value.shape}, dtype {value.dtype}"
    if isinstance(value, (list, tuple)):
        return f"an array of {len(value)} item(s)"
    if isinstance(value, Mapping):
        return "an object"
    return f"{type(value).__name__} {value!r}"


def _unquote_hint(value: Any) -> str:
    """Suggest dropping the quotes when a number was written as a string."""
    if isinstance(value, str):
        try:
            float(value)
        except ValueError:
            return ""
        return f"; write it as a number, without quotes: {value.strip()}"
    return ""


def _is_int(value: Any) -> bool:
    # bool is an int subclass in Python, but `"width": true` is a mistake.
    return isinstance(value, numbers.Integral) and not isinstance(value, (bool, np.bool_))


def _is_real(value: Any) -> bool:
    return isinstance(value, numbers.Real) and not isinstance(value, (bool, np.bool_))


def _positive_int_problem(value: Any, key: str, what: str) -> str | None:
    if _is_int(value) and value > 0:
        return None
    return f"{key}: expected a positive integer ({what}), found {_describe(value)}{_unquote_hint(value)}"


def _non_negative_int_problem(value: Any, key: str, what: str) -> str | None:
    if _is_int(value) and value >= 0:
        return None
    return (
        f"{key}: expected a non-negative integer ({what}), found {_describe(value)}"
        f"{_unquote_hint(value)}"
    )


def _positive_number_problem(value: Any, key: str, what: str) -> str | None:
    if _is_real(value) and math.isfinite(value) and value > 0:
        return None
    return (
        f"{key}: expected a positive finite number ({what}), found {_describe(value)}"
        f"{_unquote_hint(value)}"
    )


def _band_problem(value: Any, key: str) -> str | None:
    if isinstance(value, str) and value in BANDS:
        return None
    return f"{key}: expected 'red', 'green' or 'blue' (the LED that lit the frame), found {_describe(value)}"


def _file_problem(value: Any, key: str) -> str | None:
    if not isinstance(value, str) or not value:
        return (
            f"{key}: expected the image file name relative to the capture set directory, "
            f"e.g. 'z0600_red.png', found {_describe(value)}"
        )
    if (
        PurePosixPath(value).is_absolute()
        or PureWindowsPath(value).is_absolute()
        or value.startswith("\\")
    ):
        return (
            f"{key}: expected a path relative to the capture set directory, found the "
            f"absolute path {value!r}; copy the image into the set and give its relative name"
        )
    parts = value.replace("\\", "/").split("/")
    if ".." in parts:
        return (
            f"{key}: expected a path inside the capture set directory, found {value!r}, which "
            f"climbs out of it with '..'; copy the image into the set"
        )
    if parts[-1] in ("", "."):
        return f"{key}: expected the name of an image file, found {value!r}, which names a directory"
    return None


def _z_seq_problems(z_mm: Any, seq: Any, key: str) -> list[str]:
    """Check that a frame carries exactly one of z_mm and seq (absent = _MISSING)."""
    has_z = z_mm is not _MISSING
    has_seq = seq is not _MISSING
    if has_z and has_seq:
        return [
            f"{key}: has both z_mm and seq; a calibration frame carries z_mm (target "
            f"distance), a scene frame carries seq (R/G/B cycle number), never both"
        ]
    if not has_z and not has_seq:
        return [
            f"{key}: has neither z_mm nor seq; add z_mm (target distance in mm) to a "
            f"calibration frame or seq (R/G/B cycle number) to a scene frame"
        ]
    if has_z:
        problem = _positive_number_problem(z_mm, f"{key}.z_mm", "target distance in mm")
    else:
        problem = _non_negative_int_problem(seq, f"{key}.seq", "number of the R/G/B cycle")
    return [problem] if problem else []


def _size_problems(width: Any, height: Any) -> list[str]:
    problems = [
        _positive_int_problem(width, "width", "image width in pixels, e.g. 1640"),
        _positive_int_problem(height, "height", "image height in pixels, e.g. 1232"),
    ]
    return [p for p in problems if p]


def _target_value_problems(
    rows: Any,
    cols: Any,
    pitch_mm: Any,
    dot_diameter_mm: Any,
    ref_row: Any,
    ref_col: Any,
    inner_diameter_mm: Any,
    key: str = "target",
) -> list[str]:
    """Check target values; values that are ``_MISSING`` were reported already."""
    problems: list[str] = []

    def check(value: Any, checker: Any, name: str, what: str) -> bool:
        if value is _MISSING:
            return False
        problem = checker(value, f"{key}.{name}", what)
        if problem:
            problems.append(problem)
        return problem is None

    rows_ok = check(rows, _positive_int_problem, "rows", "number of dot rows")
    cols_ok = check(cols, _positive_int_problem, "cols", "number of dot columns")
    pitch_ok = check(pitch_mm, _positive_number_problem, "pitch_mm", "dot spacing in mm")
    dot_ok = check(dot_diameter_mm, _positive_number_problem, "dot_diameter_mm", "dot diameter in mm")
    inner_ok = check(
        inner_diameter_mm,
        _positive_number_problem,
        "reference.inner_diameter_mm",
        "diameter in mm of the white dot inside the reference dot",
    )
    for index, count, count_ok, name, plural in (
        (ref_row, rows, rows_ok, "row", "rows"),
        (ref_col, cols, cols_ok, "col", "cols"),
    ):
        if index is _MISSING:
            continue
        if not _is_int(index):
            problems.append(
                f"{key}.reference.{name}: expected an integer {name} index (counted from 0), "
                f"found {_describe(index)}{_unquote_hint(index)}"
            )
        elif count_ok and not 0 <= index < count:
            problems.append(
                f"{key}.reference.{name}: expected a {name} inside the {count}-{name} grid, "
                f"0..{count - 1} (counted from 0), found {int(index)}; fix reference.{name} "
                f"or {key}.{plural}"
            )
    if pitch_ok and dot_ok and not dot_diameter_mm < pitch_mm:
        problems.append(
            f"{key}.dot_diameter_mm: expected less than pitch_mm ({float(pitch_mm)!r} mm) so "
            f"neighbouring dots do not touch, found {float(dot_diameter_mm)!r} mm; measure "
            f"the board again"
        )
    if dot_ok and inner_ok and not inner_diameter_mm < dot_diameter_mm:
        problems.append(
            f"{key}.reference.inner_diameter_mm: expected less than dot_diameter_mm "
            f"({float(dot_diameter_mm)!r} mm), the white inner dot lies inside the black "
            f"reference dot, found {float(inner_diameter_mm)!r} mm"
        )
    return problems


def _problems_error(problems: list[str], path: PathLike | None = None) -> CaptureError:
    """One CaptureError listing every problem; ``.problems`` holds them as a tuple."""
    if len(problems) == 1:
        message = problems[0]
    else:
        message = f"{len(problems)} problems; fix them all, then try again:\n" + "\n".join(
            f"  - {p}" for p in problems
        )
    error = CaptureError(message, path=os.fspath(path) if path is not None else None)
    error.problems = tuple(problems)  # type: ignore[attr-defined]
    return error


# --------------------------------------------------------------------------
# The records.


@dataclass(frozen=True)
class Target:
    """The calibration target: black dots on a white board, in a rows x cols grid.

    The reference dot at (`ref_row`, `ref_col`) carries a concentric white
    inner dot and is the origin of the target's coordinates.

    Parameters
    ----------
    rows, cols : int
        Number of dot rows and columns (positive).
    pitch_mm : float
        Centre-to-centre spacing of neighbouring dots, in mm.
    dot_diameter_mm : float
        Diameter of a black dot, in mm; less than `pitch_mm`.
    ref_row, ref_col : int
        Grid position of the reference dot, counted from 0, inside the grid.
    inner_diameter_mm : float
        Diameter of the white inner dot of the reference dot, in mm; less than
        `dot_diameter_mm`.

    Raises
    ------
    CaptureError
        If any value is out of range; the message lists every problem.
    """

    rows: int
    cols: int
    pitch_mm: float
    dot_diameter_mm: float
    ref_row: int
    ref_col: int
    inner_diameter_mm: float

    def __post_init__(self) -> None:
        problems = _target_value_problems(
            self.rows,
            self.cols,
            self.pitch_mm,
            self.dot_diameter_mm,
            self.ref_row,
            self.ref_col,
            self.inner_diameter_mm,
        )
        if problems:
            raise _problems_error(problems)
        # Normalise numpy scalars and ints-for-floats, so equality and JSON
        # output do not depend on how the caller spelled the numbers.
        for name in ("rows", "cols", "ref_row", "ref_col"):
            object.__setattr__(self, name, int(getattr(self, name)))
        for name in ("pitch_mm", "dot_diameter_mm", "inner_diameter_mm"):
            object.__setattr__(self, name, float(getattr(self, name)))

    def dot_xy_mm(
        self, row: ArrayLike, col: ArrayLike
    ) -> tuple[float, float] | tuple[NDArray[np.float64], NDArray[np.float64]]:
        """Centre of dot (`row`, `col`) on the board, in mm from the reference dot.

        .. math:: X = (col - ref\\_col) \\cdot pitch, \\quad Y = (row - ref\\_row) \\cdot pitch

        X grows to the right and Y downward as the camera sees the board
        (without the prism); Z is the frame's ``z_mm``. Positions outside the
        grid are extrapolated, not refused.

        Parameters
        ----------
        row, col : int or array_like of int
            Dot grid indices, counted from 0; arrays broadcast together.

        Returns
        -------
        x_mm, y_mm : float or ndarray of float64
            Python floats for scalar input, arrays of the broadcast shape
            otherwise.
        """
        if np.ndim(row) == 0 and np.ndim(col) == 0:
            return (
                float((col - self.ref_col) * self.pitch_mm),  # type: ignore[operator]
                float((row - self.ref_row) * self.pitch_mm),  # type: ignore[operator]
            )
        x_mm = (np.asarray(col, dtype=np.float64) - self.ref_col) * self.pitch_mm
        y_mm = (np.asarray(row, dtype=np.float64) - self.ref_row) * self.pitch_mm
        x_b, y_b = np.broadcast_arrays(x_mm, y_mm)
        return x_b.copy(), y_b.copy()

    def to_json(self) -> dict[str, Any]:
        """The ``target`` object of ``capture.json``, keys in FORMATS.md order.

        Returns
        -------
        dict
            ``{"rows", "cols", "pitch_mm", "dot_diameter_mm", "reference":
            {"row", "col", "inner_diameter_mm"}}``.
        """
        return {
            "rows": self.rows,
            "cols": self.cols,
            "pitch_mm": self.pitch_mm,
            "dot_diameter_mm": self.dot_diameter_mm,
            "reference": {
                "row": self.ref_row,
                "col": self.ref_col,
                "inner_diameter_mm": self.inner_diameter_mm,
            },
        }

    @classmethod
    def from_json(cls, obj: Any, path: PathLike | None = None) -> Target:
        """Build a Target from the ``target`` object of ``capture.json``.

        Parameters
        ----------
        obj : dict
            The parsed ``target`` object.
        path : str or os.PathLike, optional
            The file it came from, named in error messages.

        Returns
        -------
        Target

        Raises
        ------
        CaptureError
            Listing every missing, unknown or invalid key.
        """
        problems, target = _target_from_json(obj)
        if target is None:
            raise _problems_error(problems, path)
        return target


#: The board of FORMATS.md's example: 31 x 21 dots of 10 mm at a 20 mm pitch, the reference dot (15, 10) with a
#: 5 mm inner dot. The simulator draws it and the live calibration assumes it.
DEFAULT_TARGET = Target(rows=31, cols=21, pitch_mm=20.0, dot_diameter_mm=10.0, ref_row=15, ref_col=10,
                        inner_diameter_mm=5.0)


def _unknown_keys(obj: dict, allowed: Iterable[str], key: str, has: str) -> list[str]:
    """``[problem]`` naming the keys of ``obj`` not in ``allowed`` (``has`` says what is allowed), or ``[]``."""
    unknown = [k for k in obj if k not in allowed]
    return [f"{key}: unknown key(s) {', '.join(map(repr, unknown))}; {has}"] if unknown else []


def _target_from_json(obj: Any, key: str = "target") -> tuple[list[str], Target | None]:
    """Parse a ``target`` object; (problems, None) or ([], Target)."""
    example = (
        '{"rows": 31, "cols": 21, "pitch_mm": 20.0, "dot_diameter_mm": 10.0, '
        '"reference": {"row": 15, "col": 10, "inner_diameter_mm": 5.0}}'
    )
    if not isinstance(obj, dict):
        return [f"{key}: expected an object like {example}, found {_describe(obj)}"], None
    problems = _unknown_keys(obj, _TARGET_KEYS, key, f"a target has exactly {', '.join(_TARGET_KEYS)}")
    for name in _TARGET_KEYS:
        if name not in obj:
            problems.append(f"{key}.{name}: missing; a target looks like {example}")
    reference = obj.get("reference", _MISSING)
    ref = {name: _MISSING for name in _REFERENCE_KEYS}
    if reference is not _MISSING:
        if not isinstance(reference, dict):
            problems.append(
                f"{key}.reference: expected an object like "
                f'{{"row": 15, "col": 10, "inner_diameter_mm": 5.0}}, found {_describe(reference)}'
            )
        else:
            problems += _unknown_keys(reference, _REFERENCE_KEYS, f"{key}.reference",
                                      f"the reference has exactly {', '.join(_REFERENCE_KEYS)}")
            for name in _REFERENCE_KEYS:
                if name in reference:
                    ref[name] = reference[name]
                else:
                    problems.append(
                        f"{key}.reference.{name}: missing; the reference looks like "
                        f'{{"row": 15, "col": 10, "inner_diameter_mm": 5.0}}'
                    )
    values = dict(
        rows=obj.get("rows", _MISSING),
        cols=obj.get("cols", _MISSING),
        pitch_mm=obj.get("pitch_mm", _MISSING),
        dot_diameter_mm=obj.get("dot_diameter_mm", _MISSING),
        ref_row=ref["row"],
        ref_col=ref["col"],
        inner_diameter_mm=ref["inner_diameter_mm"],
    )
    problems += _target_value_problems(**values, key=key)
    if problems:
        return problems, None
    return [], Target(**values)


@dataclass(frozen=True)
class FrameEntry:
    """One frame of a capture set: an image file and how it was lit.

    Parameters
    ----------
    file : str
        Image file name, relative to the capture set directory (no ``..``).
    band : str
        The LED that lit the frame: one of :data:`BANDS`.
    z_mm : float, optional
        Target distance in mm; set for calibration frames only.
    seq : int, optional
        Number of the R/G/B cycle; set for scene frames only. Frames sharing
        a ``seq`` show one static scene under each LED.

    Raises
    ------
    CaptureError
        Unless exactly one of `z_mm` and `seq` is given, or if a value is bad.
    """

    file: str
    band: str
    z_mm: float | None = None
    seq: int | None = None

    def __post_init__(self) -> None:
        problems = [
            p for p in (_file_problem(self.file, "frame.file"), _band_problem(self.band, "frame.band")) if p
        ]
        problems += _z_seq_problems(
            _MISSING if self.z_mm is None else self.z_mm,
            _MISSING if self.seq is None else self.seq,
            "frame",
        )
        if problems:
            raise _problems_error(problems)
        if self.z_mm is not None:
            object.__setattr__(self, "z_mm", float(self.z_mm))
        if self.seq is not None:
            object.__setattr__(self, "seq", int(self.seq))

    @property
    def is_calibration(self) -> bool:
        """True for a calibration frame (it carries `z_mm`)."""
        return self.z_mm is not None

    def to_json(self) -> dict[str, Any]:
        """The frame's object in ``capture.json``: file, band, then z_mm or seq."""
        obj: dict[str, Any] = {"file": self.file, "band": self.band}
        if self.z_mm is not None:
            obj["z_mm"] = self.z_mm
        else:
            obj["seq"] = self.seq
        return obj


def _frame_from_json(obj: Any, key: str) -> tuple[list[str], FrameEntry | None]:
    """Parse one element of ``frames``; (problems, None) or ([], FrameEntry)."""
    if not isinstance(obj, dict):
        return [
            f'{key}: expected an object like {{"file": "z0600_red.png", "band": "red", '
            f'"z_mm": 600.0}}, found {_describe(obj)}'
        ], None
    problems = _unknown_keys(obj, _FRAME_KEYS, key, "a frame has file, band and either z_mm (calibration) or seq "
                             "(scene)")
    if "file" not in obj:
        problems.append(f"{key}.file: missing; give the image file name, e.g. 'z0600_red.png'")
    else:
        problems.append(_file_problem(obj["file"], f"{key}.file"))  # type: ignore[arg-type]
    if "band" not in obj:
        problems.append(f"{key}.band: missing; give the LED that lit the frame: 'red', 'green' or 'blue'")
    else:
        problems.append(_band_problem(obj["band"], f"{key}.band"))  # type: ignore[arg-type]
    problems += _z_seq_problems(obj.get("z_mm", _MISSING), obj.get("seq", _MISSING), key)
    problems = [p for p in problems if p]
    if problems:
        return problems, None
    return [], FrameEntry(obj["file"], obj["band"], z_mm=obj.get("z_mm"), seq=obj.get("seq"))


def _frames_problems(
    frames: Iterable[tuple[int, FrameEntry]], has_target: bool
) -> list[str]:
    """Problems between frames: duplicate files, calibration frames without a target."""
    problems: list[str] = []
    seen: dict[str, int] = {}
    calibration: list[int] = []
    for index, entry in frames:
        name = PurePosixPath(entry.file.replace("\\", "/")).as_posix()
        if name in seen:
            problems.append(
                f"frames[{index}].file: {entry.file!r} is also the file of frames[{seen[name]}]; "
                f"each frame needs its own image"
            )
        else:
            seen[name] = index
        if entry.z_mm is not None:
            calibration.append(index)
    if calibration and not has_target:
        problems.append(
            f"target: missing, but {len(calibration)} frame(s) carry z_mm (calibration frames, "
            f"the first is frames[{calibration[0]}]); add the target object describing the dot "
            f"board (rows, cols, pitch_mm, dot_diameter_mm, reference)"
        )
    return problems


def _extra_key_problems(extra: Any) -> list[str]:
    if not isinstance(extra, Mapping):
        return [f"extra: expected a mapping of extra top-level keys, found {_describe(extra)}"]
    problems = []
    for key in extra:
        if not isinstance(key, str):
            problems.append(f"extra: expected string keys, found {_describe(key)}")
        elif key in _RESERVED_KEYS:
            problems.append(
                f"extra: key {key!r} is defined by the format and cannot be an extra key; "
                f"pass it as its own argument or rename it"
            )
    return problems


# --------------------------------------------------------------------------
# PNG header and image checks.


def _png_problems(head: bytes, file: str, width: int | None, height: int | None) -> list[str]:
    """Check the first bytes of an image file: PNG, RGB, 8/16-bit, width x height.

    Parameters
    ----------
    head : bytes
        At least the first 26 bytes of the file (fewer if the file is shorter).
    file : str
        The file's name in the capture set, for the messages.
    width, height : int or None
        The size ``capture.json`` declares; None skips the size check.
    """
    if not head.startswith(_PNG_SIGNATURE):
        guess = next((what for magic, what in _OTHER_IMAGE_SIGNATURES if head.startswith(magic)), "")
        found = f"{guess}" if guess else "it does not start with the PNG signature"
        return [
            f"{file!r} is not a PNG file ({found}); capture images must be PNG, RGB, 8- or "
            f"16-bit; convert it to PNG"
        ]
    if len(head) < _PNG_HEADER_BYTES or head[12:16] != b"IHDR":
        return [f"{file!r} is a damaged PNG (its IHDR header is missing or cut short); re-capture it"]
    width_px, height_px = struct.unpack(">II", head[16:24])
    bit_depth, colour_type = head[24], head[25]
    problems = []
    if colour_type != _PNG_RGB:
        kind = _PNG_COLOUR_TYPES.get(colour_type, "unknown")
        problems.append(
            f"{file!r} is a {kind} PNG (colour type {colour_type}); expected RGB (colour type 2): "
            f"save all three colour channels, without alpha"
        )
    if bit_depth not in (8, 16):
        problems.append(f"{file!r} has {bit_depth}-bit samples; expected 8- or 16-bit")
    if width is not None and height is not None and (width_px, height_px) != (width, height):
        problems.append(
            f"{file!r} is {width_px}x{height_px} px but capture.json says {width}x{height} "
            f"(width x height); re-capture at {width}x{height} or fix width/height in capture.json"
        )
    return problems


def _image_file_problems(root: Path, file: str, width: int | None, height: int | None) -> list[str]:
    """Check that an image exists, is readable and has a matching PNG header."""
    path = root / file
    if path.is_dir():
        return [f"{file!r} is a directory; expected a PNG image file"]
    try:
        with open(path, "rb") as stream:
            head = stream.read(_PNG_HEADER_BYTES)
    except FileNotFoundError:
        return [
            f"image {file!r} not found (looked for {path}); copy it into the capture set or "
            f"remove its frame from capture.json"
        ]
    except OSError as exc:
        return [f"image {file!r} could not be read ({exc.strerror or exc}); check its permissions"]
    return _png_problems(head, file, width, height)


def _encode_png(image: Any, width: int, height: int, file: str) -> bytes:
    """Check an RGB image against the set's size and encode it as PNG.

    Parameters
    ----------
    image : ndarray, shape (height, width, 3), dtype uint8 or uint16
        RGB image.

    Returns
    -------
    bytes
        The PNG file.
    """
    where = f"image for {file!r}"
    if not isinstance(image, np.ndarray):
        raise CaptureError(
            f"{where}: expected a numpy array of shape (height, width, 3) = ({height}, {width}, 3), "
            f"found {type(image).__name__}"
        )
    expected = (height, width, 3)
    if image.shape != expected:
        if image.ndim == 2 or (image.ndim == 3 and image.shape[2] == 1):
            kind = "a grayscale image"
        elif image.ndim == 3 and image.shape[2] == 4:
            kind = "an RGBA image"
        else:
            kind = "an image"
        raise CaptureError(
            f"{where}: expected RGB of shape (height, width, 3) = {expected}, found {kind} of "
            f"shape {image.shape}; capture at {width}x{height} with all three colour channels"
        )
    if image.dtype not in _IMAGE_DTYPES:
        raise CaptureError(
            f"{where}: expected dtype uint8 or uint16, found {image.dtype}; scale and convert "
            f"it first, e.g. np.clip(image * 255, 0, 255).astype(np.uint8)"
        )
    bgr = cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_RGB2BGR)  # OpenCV writes BGR
    # imencode + our own write rather than cv2.imwrite: imwrite only returns
    # False on failure, whereas open() raises an OSError that says why, and we
    # need the file handle to fsync it.
    ok, buffer = cv2.imencode(".png", bgr)
    if not ok:
        raise CaptureError(f"{where}: OpenCV could not encode it as PNG")
    return buffer.tobytes()


# --------------------------------------------------------------------------
# The capture set.


@dataclass(frozen=True)
class CaptureSet:
    """A capture set: its directory, image size, frames and (for calibration) target.

    Parameters
    ----------
    root : Path
        The capture set directory (the one holding ``capture.json``).
    width, height : int
        Size of every image in pixels (the full sensor frame, both prism halves).
    frames : tuple of FrameEntry
        The frames, in ``capture.json`` order; at least one.
    target : Target, optional
        The dot target; required if any frame carries ``z_mm``.
    extra : dict, optional
        Further top-level keys of ``capture.json`` (e.g. ``"rig"``, ``"scene"``,
        ``"meta"``), kept verbatim and in order, and written back after
        ``frames``.

    Raises
    ------
    CaptureError
        If the fields are inconsistent; the message lists every problem.
    """

    root: Path
    width: int
    height: int
    frames: tuple[FrameEntry, ...]
    target: Target | None = None
    extra: dict[str, Any] = field(default_factory=dict, hash=False)

    def __post_init__(self) -> None:
        object.__setattr__(self, "root", Path(self.root))
        object.__setattr__(self, "frames", tuple(self.frames))
        problems = _size_problems(self.width, self.height)
        if not self.frames:
            problems.append("frames: expected at least one frame, found none")
        bad = [i for i, entry in enumerate(self.frames) if not isinstance(entry, FrameEntry)]
        problems += [f"frames[{i}]: expected a FrameEntry, found {_describe(self.frames[i])}" for i in bad]
        if self.target is not None and not isinstance(self.target, Target):
            problems.append(f"target: expected a Target or None, found {_describe(self.target)}")
        problems += _extra_key_problems(self.extra)
        if not bad:
            problems += _frames_problems(enumerate(self.frames), self.target is not None)
        if problems:
            raise _problems_error(problems, self.root)
        object.__setattr__(self, "extra", dict(self.extra))

    @property
    def json_path(self) -> Path:
        """Path of the set's ``capture.json``."""
        return self.root / CAPTURE_JSON

    def image_path(self, entry: FrameEntry) -> Path:
        """Path of a frame's image file.

        Parameters
        ----------
        entry : FrameEntry
            A frame of this set.

        Returns
        -------
        Path
            ``root / entry.file``.
        """
        return self.root / entry.file

    def load_image(self, entry: FrameEntry) -> NDArray[np.uint8] | NDArray[np.uint16]:
        """Read a frame's image, in RGB order.

        Parameters
        ----------
        entry : FrameEntry
            A frame of this set.

        Returns
        -------
        ndarray, shape (height, width, 3), dtype uint8 or uint16
            The image as stored (8- or 16-bit), channels in R, G, B order.

        Raises
        ------
        CaptureError
            If the file is missing, unreadable, not an RGB PNG of 8 or 16 bits,
            or not ``width`` x ``height``.
        """
        path = self.image_path(entry)
        try:
            data = path.read_bytes()
        except FileNotFoundError:
            raise CaptureError(
                f"image {entry.file!r} not found (looked for {path}); copy it into the capture "
                f"set or remove its frame from capture.json",
                path=os.fspath(self.root),
            ) from None
        except OSError as exc:
            raise CaptureError(
                f"image {entry.file!r} could not be read ({exc.strerror or exc}); check its permissions",
                path=os.fspath(self.root),
            ) from None
        problems = _png_problems(data[:_PNG_HEADER_BYTES], entry.file, self.width, self.height)
        if problems:
            raise _problems_error(problems, self.root)
        # Trailing bytes after IEND are allowed (some writers pad); a file cut short has no IEND at all.
        complete = _PNG_IEND in data[-64:]
        bgr = cv2.imdecode(np.frombuffer(data, dtype=np.uint8), cv2.IMREAD_UNCHANGED) if complete else None
        # The header said RGB at the right size; the decoder disagreeing means
        # the file is damaged past its header.
        if (
            bgr is None
            or bgr.shape != (self.height, self.width, 3)
            or bgr.dtype not in _IMAGE_DTYPES
        ):
            raise CaptureError(
                f"image {entry.file!r} could not be decoded as a {self.width}x{self.height} RGB "
                f"PNG although its header says so (truncated or corrupt file); re-capture it",
                path=os.fspath(self.root),
            )
        return cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)

    def calibration_target(self) -> Target:
        """The board of a calibration set; :class:`~prismdepth.errors.CalibrationError` for any other set."""
        if self.target is None:
            from ..errors import CalibrationError

            kind = "its frames carry seq, a scene's" if any(e.seq is not None for e in self.frames) else "no board"
            raise CalibrationError(f"{self.root}: not a calibration set (no target in capture.json: {kind}); "
                                   f"expected the board's frames at known distances (z_mm), as prismdepth "
                                   f"simulate calibration or calibrate --live writes them")
        return self.target

    def distances_mm(self) -> tuple[float, ...]:
        """The target distances of the calibration frames, sorted, each once.

        Returns
        -------
        tuple of float
            Distinct ``z_mm`` values in ascending order, in mm; empty for a
            scene-only set. Values within :data:`Z_SAME_MM` of each other are
            one distance (the smallest of them): 800 and 800.0000000000001, as
            float arithmetic writes them, are the same board position.
        """
        out: list[float] = []
        for z in sorted({e.z_mm for e in self.frames if e.z_mm is not None}):
            if not out or z - out[-1] > Z_SAME_MM:
                out.append(z)
        return tuple(out)

    def bands(self) -> tuple[str, ...]:
        """The bands present in the set, in :data:`BANDS` order."""
        present = {e.band for e in self.frames}
        return tuple(b for b in BANDS if b in present)

    def calibration_frames(
        self, z_mm: float | None = None, band: str | None = None
    ) -> list[FrameEntry]:
        """The calibration frames, optionally only those at one distance or band.

        Parameters
        ----------
        z_mm : float, optional
            Keep only frames at this target distance (in mm; compared to
            within :data:`Z_SAME_MM`, as :meth:`distances_mm` groups them).
        band : str, optional
            Keep only frames lit by this LED.

        Returns
        -------
        list of FrameEntry
            In ``capture.json`` order.
        """
        if band is not None and band not in BANDS:
            raise CaptureError(f"band: expected 'red', 'green' or 'blue', found {_describe(band)}")
        return [
            e
            for e in self.frames
            if e.z_mm is not None
            and (z_mm is None or abs(e.z_mm - z_mm) <= Z_SAME_MM)
            and (band is None or e.band == band)
        ]

    def scene_frames(self) -> list[FrameEntry]:
        """The scene frames (those carrying ``seq``), in ``capture.json`` order."""
        return [e for e in self.frames if e.seq is not None]

    def scene_cycles(self) -> dict[int, dict[str, list[FrameEntry]]]:
        """The scene frames grouped by R/G/B cycle, then by band.

        Returns
        -------
        dict
            ``{seq: {band: [FrameEntry, ...]}}``, seqs ascending, bands in
            :data:`BANDS` order (only those present), frames in file order. A
            cycle may lack a band; callers decide whether that is acceptable.
        """
        cycles: dict[int, dict[str, list[FrameEntry]]] = {}
        for seq in sorted({e.seq for e in self.frames if e.seq is not None}):
            entries = [e for e in self.frames if e.seq == seq]
            cycles[seq] = {
                band: [e for e in entries if e.band == band]
                for band in BANDS
                if any(e.band == band for e in entries)
            }
        return cycles

    def to_json(self) -> dict[str, Any]:
        """The ``capture.json`` document, keys in FORMATS.md order.

        Returns
        -------
        dict
            ``format``, ``width``, ``height``, ``target`` (if any), ``frames``,
            then the extra keys.
        """
        doc: dict[str, Any] = {"format": FORMAT, "width": self.width, "height": self.height}
        if self.target is not None:
            doc["target"] = self.target.to_json()
        doc["frames"] = [e.to_json() for e in self.frames]
        doc.update(self.extra)
        return doc


def read_capture_set(path: PathLike, *, check_images: bool = True) -> CaptureSet:
    """Read and check a capture set.

    Parameters
    ----------
    path : str or os.PathLike
        The capture set directory (or its ``capture.json``).
    check_images : bool, default True
        Also check that every image exists and is an RGB PNG of 8 or 16 bits
        and ``width`` x ``height`` pixels. Only the PNG header is read, so this
        is cheap; images are decoded by :meth:`CaptureSet.load_image`.

    Returns
    -------
    CaptureSet

    Raises
    ------
    CaptureError
        If ``capture.json`` is missing or not JSON, or listing every problem
        found in it (each prefixed with its JSON path, e.g. ``frames[3].band``)
        and, with `check_images`, in its images. The error's ``problems``
        attribute holds them as a tuple of strings.
    """
    root = Path(path)
    if root.name == CAPTURE_JSON and root.is_file():
        root = root.parent
    json_path = root / CAPTURE_JSON
    if not root.is_dir():
        raise CaptureError(
            f"expected a capture set directory holding {CAPTURE_JSON}, found "
            f"{'a file' if root.exists() else 'nothing'} at {root}; check the path",
            path=os.fspath(root),
        )
    try:
        text = json_path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise CaptureError(
            f"expected {CAPTURE_JSON} in the capture set directory, found none; is {root} a "
            f"capture set?",
            path=os.fspath(root),
        ) from None
    except UnicodeDecodeError as exc:
        raise CaptureError(
            f"expected UTF-8 JSON, found undecodable bytes ({exc.reason} at byte {exc.start}); "
            f"re-save the file as UTF-8",
            path=os.fspath(json_path),
        ) from None
    except OSError as exc:
        raise CaptureError(
            f"could not be read ({exc.strerror or exc}); check its permissions",
            path=os.fspath(json_path),
        ) from None
    try:
        doc = json.loads(text)
    except json.JSONDecodeError as exc:
        raise CaptureError(
            f"expected JSON, found a syntax error at line {exc.lineno} column {exc.colno} "
            f"({exc.msg}); fix the file",
            path=os.fspath(json_path),
        ) from None
    if not isinstance(doc, dict):
        raise CaptureError(
            f'expected a JSON object {{"format": "{FORMAT}", ...}}, found {_describe(doc)}',
            path=os.fspath(json_path),
        )

    problems: list[str] = []
    if "format" not in doc:
        problems.append(f"format: missing; expected \"format\": \"{FORMAT}\" as the first key")
    elif doc["format"] != FORMAT:
        hint = (
            "; this prismdepth reads version 1 only: convert the set or upgrade prismdepth"
            if isinstance(doc["format"], str) and doc["format"].startswith("prismdepth.capture/")
            else ""
        )
        problems.append(f"format: expected {FORMAT!r}, found {_describe(doc['format'])}{hint}")

    for name, what in (
        ("width", "image width in pixels, e.g. 1640"),
        ("height", "image height in pixels, e.g. 1232"),
    ):
        if name not in doc:
            problems.append(f"{name}: missing; expected a positive integer ({what})")
        else:
            problem = _positive_int_problem(doc[name], name, what)
            if problem:
                problems.append(problem)
    size_ok = all(name in doc and _is_int(doc[name]) and doc[name] > 0 for name in ("width", "height"))
    width = doc["width"] if size_ok else None
    height = doc["height"] if size_ok else None

    target = None
    if "target" in doc:
        target_problems, target = _target_from_json(doc["target"])
        problems += target_problems

    entries: list[tuple[int, FrameEntry]] = []
    frames = doc.get("frames", _MISSING)
    if frames is _MISSING:
        problems.append("frames: missing; expected a non-empty array of frame objects")
    elif not isinstance(frames, list) or not frames:
        problems.append(f"frames: expected a non-empty array of frame objects, found {_describe(frames)}")
    else:
        for index, obj in enumerate(frames):
            frame_problems, entry = _frame_from_json(obj, f"frames[{index}]")
            problems += frame_problems
            if entry is not None:
                entries.append((index, entry))
        problems += _frames_problems(entries, "target" in doc)

    if check_images:
        for index, entry in entries:
            problems += [
                f"frames[{index}].file: {p}"
                for p in _image_file_problems(root, entry.file, width, height)
            ]

    if problems:
        raise _problems_error(problems, json_path)
    extra = {k: v for k, v in doc.items() if k not in _RESERVED_KEYS}
    return CaptureSet(
        root=root,
        width=width,  # type: ignore[arg-type]
        height=height,  # type: ignore[arg-type]
        frames=tuple(entry for _, entry in entries),
        target=target,
        extra=extra,
    )


# --------------------------------------------------------------------------
# Writing.


def _is_capture_set_dir(path: Path) -> bool:
    return path.is_dir() and not path.is_symlink() and (path / CAPTURE_JSON).is_file()


def _check_destination(path: Path, overwrite: bool) -> None:
    """Refuse a destination that exists, unless it is a capture set and overwrite is set."""
    if not (path.exists() or path.is_symlink()):
        return
    if not _is_capture_set_dir(path):
        # overwrite=True must never rmtree an arbitrary directory (or file) a typo pointed at: said before
        # the advice to pass it, which would only lead to this refusal.
        what = "a directory" if path.is_dir() and not path.is_symlink() else "a file" if path.is_file() else "there"
        raise CaptureError(
            f"exists ({what}) and is not a capture set directory (no {CAPTURE_JSON} inside), so "
            f"overwrite=True (--overwrite) will not replace it; remove it yourself or choose another path",
            path=os.fspath(path),
        )
    if not overwrite:
        raise CaptureError(
            "already exists and holds a capture set; pass overwrite=True (--overwrite on the command line) to "
            "replace it or choose another path",
            path=os.fspath(path),
        )


def _default_stem(band: str, z_mm: float | None, seq: int | None) -> str:
    """``z0600_red`` for a calibration frame, ``scene_0003_blue`` for a scene frame."""
    if z_mm is not None:
        text = f"{z_mm:.6f}".rstrip("0").rstrip(".")
        whole, dot, fraction = text.partition(".")
        return f"z{whole.zfill(4)}{dot}{fraction}_{band}"
    return f"scene_{seq:04d}_{band}"


class CaptureWriter:
    """Write a capture set frame by frame, then move it into place atomically.

    Use it as a context manager. Frames are written into a temporary
    directory beside `path` (``.NAME.tmp-XXXXXXXX``, same parent, so the final
    rename stays on one file system). On normal exit ``capture.json`` is
    written last and the directory is renamed to `path`; on an exception the
    temporary directory is removed and whatever was at `path` is untouched.
    A killed process can leave a ``.NAME.tmp-*`` directory behind; it is never
    mistaken for the set and may be deleted.

    Parameters
    ----------
    path : str or os.PathLike
        The capture set directory to create. Its parent is created if needed.
    width, height : int
        Size of every image in pixels.
    target : Target, optional
        The dot target; required before adding a calibration frame.
    extra : mapping, optional
        Extra top-level keys for ``capture.json`` (e.g. ``"rig"``, ``"meta"``);
        must be JSON-serialisable.
    overwrite : bool, default False
        Replace an existing capture set at `path`. The old set is moved aside,
        the new one moved in, and only then the old one deleted. A directory
        that is not a capture set is never replaced.

    Raises
    ------
    CaptureError
        If an argument is invalid or `path` exists and may not be replaced
        (checked here, so nothing is captured in vain, and again at the end).

    Examples
    --------
    >>> with CaptureWriter("out/cal", width=1640, height=1232, target=target) as writer:
    ...     for z_mm in (600.0, 700.0):
    ...         for band in BANDS:
    ...             writer.add(grab(z_mm, band), band, z_mm=z_mm)  # doctest: +SKIP
    >>> writer.capture_set.distances_mm()  # doctest: +SKIP
    (600.0, 700.0)
    """

    def __init__(
        self,
        path: PathLike,
        *,
        width: int,
        height: int,
        target: Target | None = None,
        extra: Mapping[str, Any] | None = None,
        overwrite: bool = False,
    ) -> None:
        problems = _size_problems(width, height)
        if target is not None and not isinstance(target, Target):
            problems.append(f"target: expected a Target or None, found {_describe(target)}")
        extra = {} if extra is None else extra
        problems += _extra_key_problems(extra)
        if not problems:
            try:
                json.dumps(dict(extra), allow_nan=False)
            except (TypeError, ValueError) as exc:
                problems.append(
                    f"extra: cannot be written as JSON ({exc}); use dicts, lists, strings, "
                    f"finite numbers, booleans and None only"
                )
        if problems:
            raise _problems_error(problems, path)
        self.path = Path(path)
        self.width = int(width)
        self.height = int(height)
        self.target = target
        self.extra: dict[str, Any] = dict(extra)
        self.overwrite = overwrite
        #: The written set, once the ``with`` block has ended without error.
        self.capture_set: CaptureSet | None = None
        self._dest = Path(os.path.abspath(self.path))
        self._staging: ExitStack | None = None  # holds the atomic_dir block between __enter__ and __exit__
        self._tmp: Path | None = None
        self._entries: list[FrameEntry] = []
        self._names: set[str] = set()
        self._used = False
        _check_destination(self._dest, overwrite)

    def __enter__(self) -> CaptureWriter:
        if self._used:
            raise CaptureError(
                "a CaptureWriter writes one set only; make a new one", path=os.fspath(self.path)
            )
        self._used = True
        staging = ExitStack()
        self._tmp = staging.enter_context(atomic_dir(self._dest, replace=self._may_replace))
        self._staging = staging
        return self

    def _may_replace(self, dest: Path) -> None:
        _check_destination(dest, self.overwrite)

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        staging, self._staging = self._staging, None
        assert staging is not None
        try:
            if exc_type is not None:
                staging.__exit__(exc_type, exc, tb)  # removes the staging directory; the exception goes on
                return
            with staging:  # on leaving: swapped into place, or removed if _finish raised
                capture_set = self._finish()
        finally:
            self._tmp = None
        self.capture_set = capture_set

    @property
    def frames(self) -> tuple[FrameEntry, ...]:
        """The frames added so far."""
        return tuple(self._entries)

    def add(
        self,
        image: NDArray[np.uint8] | NDArray[np.uint16],
        band: str,
        *,
        z_mm: float | None = None,
        seq: int | None = None,
        file: str | None = None,
    ) -> FrameEntry:
        """Write one frame's image and record it.

        Parameters
        ----------
        image : ndarray, shape (height, width, 3), dtype uint8 or uint16
            The frame, channels in R, G, B order.
        band : str
            The LED that lit it: one of :data:`BANDS`.
        z_mm : float, optional
            Target distance in mm, for a calibration frame.
        seq : int, optional
            R/G/B cycle number, for a scene frame. Give exactly one of `z_mm`
            and `seq`.
        file : str, optional
            Image file name in the set (must end in ``.png``). By default
            ``z0600_red.png`` or ``scene_0003_blue.png``, then ``_01``,
            ``_02``, ... for further frames of the same (z_mm or seq, band).

        Returns
        -------
        FrameEntry
            The recorded frame.

        Raises
        ------
        CaptureError
            If the frame or image is invalid, the file name is taken, or a
            calibration frame is added without a target.
        """
        if self._tmp is None:
            raise CaptureError(
                "CaptureWriter.add() called outside its with block; write "
                "`with CaptureWriter(...) as writer: writer.add(...)`",
                path=os.fspath(self.path),
            )
        if file is None:
            # Validate band/z/seq before building a name from them.
            FrameEntry("placeholder.png", band, z_mm=z_mm, seq=seq)
            stem = _default_stem(band, z_mm, seq)
            file = f"{stem}.png"
            number = 0
            while file.casefold() in self._names:
                number += 1
                file = f"{stem}_{number:02d}.png"
        entry = FrameEntry(file, band, z_mm=z_mm, seq=seq)
        if not entry.file.lower().endswith(".png"):
            raise CaptureError(
                f"file: expected a name ending in .png (images are stored as PNG), found {entry.file!r}",
                path=os.fspath(self.path),
            )
        # casefold: two names differing only in case are one file on macOS and Windows.
        key = PurePosixPath(entry.file.replace("\\", "/")).as_posix().casefold()
        if key in self._names:
            raise CaptureError(
                f"file: {entry.file!r} is already used by another frame of this set; give "
                f"another name or leave file=None for an automatic one",
                path=os.fspath(self.path),
            )
        if entry.z_mm is not None and self.target is None:
            raise CaptureError(
                f"a calibration frame (z_mm={entry.z_mm!r}) needs the dot target; pass "
                f"target=Target(...) to CaptureWriter, or give seq= for a scene frame",
                path=os.fspath(self.path),
            )
        data = _encode_png(image, self.width, self.height, entry.file)
        out = self._tmp / entry.file
        out.parent.mkdir(parents=True, exist_ok=True)
        write_synced(out, data)
        self._names.add(key)
        self._entries.append(entry)
        return entry

    def sidecar_path(self, name: str) -> Path:
        """Where to write an extra file (ground truth, metadata) that travels with the set.

        The file goes into the temporary directory and moves into place with
        the images; readers of ``prismdepth.capture/1`` ignore it. Record its
        name in ``extra`` so tools can find it.
        """
        if self._tmp is None:
            raise CaptureError("CaptureWriter.sidecar_path() called outside its with block",
                               path=os.fspath(self.path))
        rel = PurePosixPath(name)
        if rel.is_absolute() or ".." in rel.parts or name.casefold() in self._names or name == CAPTURE_JSON:
            raise CaptureError(f"sidecar file name {name!r} must be a new relative path inside the set; "
                               f"give another name (not absolute, no '..', not {CAPTURE_JSON} nor a name "
                               f"already used by a frame or sidecar)", path=os.fspath(self.path))
        self._names.add(name.casefold())
        out = self._tmp / rel
        out.parent.mkdir(parents=True, exist_ok=True)
        return out

    def _finish(self) -> CaptureSet:
        """Write ``capture.json`` last, into the staging directory; the swap follows (``atomic_dir``)."""
        assert self._tmp is not None
        if not self._entries:
            raise CaptureError(
                "no frames were added; a capture set needs at least one frame",
                path=os.fspath(self.path),
            )
        capture_set = CaptureSet(
            root=self.path,
            width=self.width,
            height=self.height,
            frames=tuple(self._entries),
            target=self.target,
            extra=self.extra,
        )
        text = json.dumps(capture_set.to_json(), indent=2, allow_nan=False, ensure_ascii=False)
        write_synced(self._tmp / CAPTURE_JSON, text + "\n")
        return capture_set


def write_capture_set(
    path: PathLike,
    *,
    width: int,
    height: int,
    frames: Iterable[tuple[FrameEntry, NDArray[np.uint8] | NDArray[np.uint16]]],
    target: Target | None = None,
    extra: Mapping[str, Any] | None = None,
    overwrite: bool = False,
) -> CaptureSet:
    """Write a whole capture set at once (see :class:`CaptureWriter` to stream).

    Parameters
    ----------
    path : str or os.PathLike
        The capture set directory to create.
    width, height : int
        Size of every image in pixels.
    frames : iterable of (FrameEntry, ndarray)
        Each frame with its RGB image, shape (height, width, 3), dtype uint8
        or uint16. The entry's ``file`` is used as the image name.
    target : Target, optional
        The dot target; required if any frame carries ``z_mm``.
    extra : mapping, optional
        Extra top-level keys for ``capture.json``.
    overwrite : bool, default False
        Replace an existing capture set at `path` (never anything else).

    Returns
    -------
    CaptureSet
        The set as written.

    Raises
    ------
    CaptureError
        If anything is invalid or `path` may not be replaced; nothing is left
        behind and an existing set is untouched.
    """
    with CaptureWriter(
        path, width=width, height=height, target=target, extra=extra, overwrite=overwrite
    ) as writer:
        for index, item in enumerate(frames):
            try:
                entry, image = item
            except (TypeError, ValueError):
                raise CaptureError(
                    f"frames[{index}]: expected a (FrameEntry, image) pair, found {_describe(item)}",
                    path=os.fspath(path),
                ) from None
            if not isinstance(entry, FrameEntry):
                raise CaptureError(
                    f"frames[{index}]: expected a FrameEntry first in the pair, found {_describe(entry)}",
                    path=os.fspath(path),
                )
            writer.add(image, entry.band, z_mm=entry.z_mm, seq=entry.seq, file=entry.file)
    assert writer.capture_set is not None
    return writer.capture_set
