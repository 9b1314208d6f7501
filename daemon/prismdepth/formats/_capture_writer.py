"""The writer of ``prismdepth.capture/1``; import it from :mod:`prismdepth.formats.capture`.

:class:`CaptureWriter` streams frames into a staging directory
(:func:`~prismdepth.formats.atomic.atomic_dir`) and swaps the finished set
into place; :func:`write_capture_set` writes a whole set at once.
"""

from __future__ import annotations

import json
import os
from collections.abc import Iterable, Mapping
from contextlib import ExitStack
from pathlib import Path, PurePosixPath
from types import TracebackType
from typing import Any

import cv2
import numpy as np
from numpy.typing import NDArray

from ..errors import CaptureError
from ._capture_checks import _IMAGE_DTYPES, PathLike, _describe, _extra_key_problems, _problems_error, _size_problems
from ._capture_set import CAPTURE_JSON, CaptureSet, FrameEntry, Target
from .atomic import atomic_dir, write_synced

__all__ = ["CaptureWriter", "write_capture_set"]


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
