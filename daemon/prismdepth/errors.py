"""Exceptions raised by prismdepth.

Every class also inherits the builtin it refines, so callers that only know
``ValueError`` or ``OSError`` still catch it (gpiozero's ``exc.py`` does the
same). Messages say what was expected, what was found and what to do; the
values are carried as attributes as well, so code need not parse messages.
"""

from __future__ import annotations


class PrismDepthError(Exception):
    """Base class of every error prismdepth raises on purpose."""


class RigError(PrismDepthError, ValueError):
    """A rig file is malformed or describes an impossible rig."""

    def __init__(self, message: str, *, path: str | None = None, key: str | None = None):
        prefix = f"{path}: " if path else ""
        where = f"[{key}] " if key else ""
        super().__init__(f"{prefix}{where}{message}")
        self.path = path
        self.key = key


class SceneError(PrismDepthError, ValueError):
    """A scene file is malformed."""

    def __init__(self, message: str, *, path: str | None = None, key: str | None = None):
        prefix = f"{path}: " if path else ""
        where = f"[{key}] " if key else ""
        super().__init__(f"{prefix}{where}{message}")
        self.path = path
        self.key = key


class CaptureError(PrismDepthError, ValueError):
    """A capture set (``prismdepth.capture/1``) is malformed or inconsistent."""

    def __init__(self, message: str, *, path: str | None = None):
        prefix = f"{path}: " if path else ""
        super().__init__(f"{prefix}{message}")
        self.path = path


class CalibrationError(PrismDepthError, ValueError):
    """Calibration cannot go on with these frames (no reference dot, too few dots, a band missing, ...)."""


class TablesError(PrismDepthError, ValueError):
    """A calibration table set is missing, corrupt or does not fit the frames it is used with."""

    def __init__(self, message: str, *, path: str | None = None):
        super().__init__(f"{path}: {message}" if path else message)
        self.path = path


class ConfigError(PrismDepthError, ValueError):
    """The daemon's config file or a command-line override is malformed."""

    def __init__(self, message: str, *, path: str | None = None):
        super().__init__(f"{path}: {message}" if path else message)
        self.path = path


class WireError(PrismDepthError, ValueError):
    """A payload is not a valid ``prismdepth.points/1`` message (truncated, oversized, foreign, other version)."""

    def __init__(self, message: str, *, expected: object = None, found: object = None):
        super().__init__(message)
        self.expected = expected
        self.found = found


class ZenohError(PrismDepthError, RuntimeError):
    """A Zenoh session cannot be configured or opened (bad config file, bad endpoint, port in use)."""

    def __init__(self, message: str, *, path: str | None = None):
        super().__init__(f"{path}: {message}" if path else message)
        self.path = path


class CameraError(PrismDepthError, RuntimeError):
    """The camera cannot be opened, gave no frame in time, or gave frames that do not match its settings."""


class EndOfFrames(CameraError, EOFError):
    """A replay without ``loop`` has played its last frame."""


class LedError(PrismDepthError, ValueError):
    """The LEDs cannot be set up or driven as asked (bad pin, pin in use, band missing, closed)."""


class SyncError(PrismDepthError, RuntimeError):
    """The frames leave no time to switch the LEDs, or the scheduler is misused."""


class SwitchingFailed(SyncError):
    """The LED switching thread died (a pin error): no frame can be labelled any more.

    Not recoverable in-process: the daemon stops with a non-zero exit and
    systemd restarts it (``Restart=on-failure``).
    """


class NotifyError(PrismDepthError, OSError):
    """``NOTIFY_SOCKET`` or ``WATCHDOG_USEC`` is malformed, or the first message could not be sent.

    Carries the offending ``address`` (the ``NOTIFY_SOCKET`` text as given, or
    ``None``) as an attribute.
    """

    def __init__(self, message: str, *, address: str | None = None):
        super().__init__(message)
        self.address = address


class ErrorModelError(PrismDepthError, ValueError):
    """An error model cannot be fitted or read."""
