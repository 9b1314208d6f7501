"""Threads and per-thread buffers the depth stages share.

The kernels release the GIL, so one band frame's independent pieces (the two
halves' rectification, chunks of points) run on several threads with
:func:`share`. Buffers that one frame fills and drops come from
:func:`scratch`, reused per thread from frame to frame. What depends on the
tables only is built once per table set into a dict the caller keeps and
threads share (:func:`cached`).
"""

from __future__ import annotations

import itertools
import math
import os
import threading
from concurrent.futures import ThreadPoolExecutor

import numpy as np
from numpy.typing import NDArray

__all__ = ["share", "scratch", "release_scratch", "cached"]

# One pool for the process, created on first use: starting threads costs about
# as much as matching a few hundred points. Calls from several threads share
# it; each call only waits for its own chunks.
_POOL: ThreadPoolExecutor | None = None


_POOL_LOCK = threading.Lock()


def _pool() -> ThreadPoolExecutor:
    global _POOL
    with _POOL_LOCK:
        if _POOL is None:
            _POOL = ThreadPoolExecutor(max_workers=max(2, os.cpu_count() or 1), thread_name_prefix="prismdepth-match")
        return _POOL


def share(run, n_tasks: int, threads: int) -> None:
    """``run(k)`` for k in range(n_tasks), on the calling thread and ``threads - 1`` pool threads.

    Each thread takes the next task when it is done with one, so uneven
    chunks balance themselves, and the caller works too instead of waiting:
    with the pool busy (another caller's tasks), it still finishes alone.
    """
    if threads <= 1 or n_tasks <= 1:
        for k in range(n_tasks):
            run(k)
        return
    tasks = itertools.count()  # next() is atomic under the GIL
    errors = []

    def worker():
        for k in tasks:
            if k >= n_tasks:
                return
            try:
                run(k)
            except BaseException as exc:  # re-raised in the caller
                errors.append(exc)
                return

    futures = [_pool().submit(worker) for _ in range(min(threads, n_tasks) - 1)]
    worker()
    for fut in futures:
        fut.result()
    if errors:
        raise errors[0]



# Per thread: buffers reused from frame to frame (see scratch). A fresh 6 MB array per frame is mapped,
# faulted in and unmapped each time, and two daemon workers doing that at once serialise on the
# process's memory map.
_SCRATCH = threading.local()


def scratch(name: str, shape: tuple[int, ...], dtype) -> NDArray:
    """This thread's reusable buffer ``name`` of ``shape`` and ``dtype`` (contents undefined).

    The caller owns it until its next call with the same name on the same
    thread: use it for what one frame computes and drops, never for results.
    One block per name and dtype, grown to the largest shape asked for: the
    bands' rectified windows differ by a few pixels, and frames cycle
    through the bands.
    """
    bufs = getattr(_SCRATCH, "bufs", None)
    if bufs is None:
        bufs = _SCRATCH.bufs = {}
    key = (name, np.dtype(dtype))
    n = math.prod(shape)  # not np.prod: this runs a dozen times a frame, holding the GIL
    buf = bufs.get(key)
    if buf is None or buf.size < n:
        buf = bufs[key] = np.empty(n, dtype=dtype)
    return buf[:n].reshape(shape)


def release_scratch() -> None:
    """Drop this thread's :func:`scratch` buffers (e.g. after a warm-up on a thread that then only waits)."""
    _SCRATCH.bufs = {}


# Serialises building a cache entry: two daemon workers that meet a new band at
# once build it once; afterwards the dict is only read (a dict lookup needs no
# lock).
_CACHE_LOCK = threading.Lock()


def cached(cache: dict, key, build):
    """``cache[key]``, built by ``build()`` under _CACHE_LOCK the first time (later reads take no lock)."""
    entry = cache.get(key)
    if entry is not None:
        return entry
    with _CACHE_LOCK:
        entry = cache.get(key)
        if entry is None:
            entry = cache[key] = build()
    return entry
