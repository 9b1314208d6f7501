"""The checks behind ``prismdepth.capture/1`` (:mod:`prismdepth.formats.capture`): each finds problems, none raises.

Every checker returns problem strings (prefixed with the JSON path of the
value, e.g. ``frames[3].band``) or None, so that a reader can collect every
problem of a set and report them in one :class:`~prismdepth.errors.CaptureError`
(:func:`_problems_error`). Private to the capture modules.
"""

from __future__ import annotations

import math
import numbers
import os
import struct
from collections.abc import Iterable, Mapping
from pathlib import Path, PurePosixPath, PureWindowsPath
from typing import TYPE_CHECKING, Any, Union

import numpy as np

from ..errors import CaptureError
from .bands import BANDS

if TYPE_CHECKING:
    from ._capture_set import FrameEntry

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


def _unknown_keys(obj: dict, allowed: Iterable[str], key: str, has: str) -> list[str]:
    """``[problem]`` naming the keys of ``obj`` not in ``allowed`` (``has`` says what is allowed), or ``[]``."""
    unknown = [k for k in obj if k not in allowed]
    return [f"{key}: unknown key(s) {', '.join(map(repr, unknown))}; {has}"] if unknown else []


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
