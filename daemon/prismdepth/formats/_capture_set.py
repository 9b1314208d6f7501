"""The records and the reader of ``prismdepth.capture/1``; import them from :mod:`prismdepth.formats.capture`.

:class:`Target`, :class:`FrameEntry` and :class:`CaptureSet` check their
fields on construction; :func:`read_capture_set` parses ``capture.json`` and
reports every problem of a set at once.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import cv2
import numpy as np
from numpy.typing import ArrayLike, NDArray

from ..errors import CaptureError
from ._capture_checks import (
    _FRAME_KEYS,
    _IMAGE_DTYPES,
    _MISSING,
    _PNG_HEADER_BYTES,
    _PNG_IEND,
    _REFERENCE_KEYS,
    _RESERVED_KEYS,
    _TARGET_KEYS,
    PathLike,
    _band_problem,
    _describe,
    _extra_key_problems,
    _file_problem,
    _frames_problems,
    _image_file_problems,
    _is_int,
    _png_problems,
    _positive_int_problem,
    _problems_error,
    _size_problems,
    _target_value_problems,
    _unknown_keys,
    _z_seq_problems,
)
from .bands import BANDS

__all__ = ["FORMAT", "CAPTURE_JSON", "Z_SAME_MM", "Target", "DEFAULT_TARGET", "FrameEntry", "CaptureSet",
           "read_capture_set"]

#: The value of the ``format`` key this module reads and writes.
FORMAT = "prismdepth.capture/1"
#: The name of the description file inside a capture set directory.
CAPTURE_JSON = "capture.json"

#: Calibration distances closer than this (mm) are one: a nanometre, far below any board's placement,
#: far above float noise in hand-written or computed z_mm.
Z_SAME_MM = 1e-6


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
        """The ``target`` object of ``capture.json``, keys in formats.md order.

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


#: The board of formats.md's example: 31 x 21 dots of 10 mm at a 20 mm pitch, the reference dot (15, 10) with a
#: 5 mm inner dot. The simulator draws it and the live calibration assumes it.
DEFAULT_TARGET = Target(rows=31, cols=21, pitch_mm=20.0, dot_diameter_mm=10.0, ref_row=15, ref_col=10,
                        inner_diameter_mm=5.0)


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
        """The ``capture.json`` document, keys in formats.md order.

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
