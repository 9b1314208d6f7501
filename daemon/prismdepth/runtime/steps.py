"""Long start-up steps on a worker thread, so that a stop signal is answered while they run.

The daemon's main thread must look at its stop flag between steps, but some
steps block for long and cannot look: hashing the tables, a numba compile,
the sim camera's first render, opening Zenoh. A :class:`Step` runs one on a
daemon thread that the main thread waits on together with its wake-up
socket; on a stop the main thread raises :class:`StopRequested` and leaves
the step to finish on its own, its result unused (and closed, if it opened
something).
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable
from typing import Any

__all__ = ["Step", "StopRequested"]

log = logging.getLogger("prismdepth")


class StopRequested(BaseException):
    """A stop (SIGTERM, SIGINT, :meth:`Daemon.request_stop`) ends the start or the reload in progress.

    Raised by the main thread itself, only where it looks at the stop flag
    (between the steps of a start or a reload, while it waits for one), never by
    a signal handler, so never inside a closer. A ``BaseException``, like
    ``SystemExit``: the ``except Exception`` that keeps the running config when
    a reload fails must not catch it. ``during`` says what it interrupted.
    """

    def __init__(self, during: str):
        super().__init__(during)
        self.during = during


class Step:
    """One step of a start or a reload that blocks for long, on a daemon thread of its own.

    A numba compile, hashing 90 MB of tables on a Pi or the sim camera's first
    render cannot look at a flag, and a Python signal handler runs only once
    the main thread is back in Python code: on the main thread, such a step
    would hold a stop for as long as it takes (a minute with a cold cache).
    Here the main thread waits for the step and the wake-up socket at once
    (:meth:`Daemon._step`).

    The step works only on what it is given and what it makes (the config, the
    tables, the object it returns), never on the parts the main thread may be
    closing meanwhile. On a stop the main thread abandons it: it runs on to its
    end, its result unused, which ``dispose`` (closing the camera or the Zenoh
    session it opened) releases, called by whichever thread comes last; its
    exception is dropped. As a daemon thread it never keeps the process alive.
    """

    def __init__(self, what: str, fn: Callable[..., Any], args: tuple, *,
                 dispose: Callable[[Any], None] | None, wake: Callable[[], None]):
        self.what = what
        self._fn, self._args, self._dispose, self._wake = fn, args, dispose, wake
        self._lock = threading.Lock()
        self._finished = False
        self._abandoned = False
        self._result: Any = None
        self._error: BaseException | None = None
        self._thread = threading.Thread(target=self._run, name=f"prismdepth-{what.replace(' ', '-')}",
                                        daemon=True)
        self._thread.start()

    @property
    def finished(self) -> bool:
        return self._finished

    def result(self) -> Any:
        """The step's return value, or its exception raised here (in the main thread)."""
        if self._error is not None:
            raise self._error
        return self._result

    def abandon(self) -> None:
        """Nobody will take the result: dispose of it now if it is there, else when the step ends."""
        with self._lock:
            self._abandoned = True
            finished = self._finished
        if finished:
            self._discard()

    def _run(self) -> None:
        try:
            result, error = self._fn(*self._args), None
        except BaseException as exc:  # noqa: BLE001  (handed to the main thread, which raises it)
            result, error = None, exc
        with self._lock:
            self._result, self._error, self._finished = result, error, True
            abandoned = self._abandoned
        if abandoned:
            self._discard()
        else:
            self._wake()

    def _discard(self) -> None:
        result, self._result, self._error = self._result, None, None
        if result is not None and self._dispose is not None:
            try:
                self._dispose(result)
            except Exception:  # noqa: BLE001,S110  (a result nobody uses; the process may be exiting)
                pass
