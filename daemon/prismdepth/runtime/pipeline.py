"""The real-time pipeline: capture -> band sync -> per-band depth -> fuse -> publish.

One capture thread reads the camera, lets the band scheduler learn the frame
timing, assigns each frame its band (or rejects it as mixed or dark) and
checks its colour, then hands it to a bounded queue. A small pool of workers
runs :func:`prismdepth.depth.band.depth_band` on each band frame (numba kernels
without the GIL, so two workers use two cores). Each result goes to the
fuser, which fuses the newest frame of every band as soon as it holds one per
band within ``max_cycle_ns`` of each other, and publishes.

Back-pressure never reaches the camera: when the workers fall behind, a
band frame waiting in the queue is replaced by the next frame of the same
band, and a full queue drops its oldest frame (the freshest depth is the one
worth having, and every band stays represented for the fuser); drops are
counted and memory stays bounded by ``queue_frames``. A free worker takes the
newest waiting frame unless another has waited half of ``max_cycle_ns``
(``queue_take="newest"``; "oldest" is first in, first out): the frame that
completes a fused message then waits for at most one worker.

Nothing kills a thread silently: an exception in a worker's frame is
counted (``worker_errors``, ``last_error``) and the worker goes on; what
cannot recover (the LED switching thread failed, capture failing frame after
frame, a thread that died) sets :attr:`Pipeline.fatal`, which the daemon polls
to exit non-zero. A replay without loop sets :attr:`Pipeline.ended`.

The pipeline knows nothing of Zenoh or systemd: it talks to an *outlet*
(``wants_points(band)``, ``put_points(message, band)``) and a heartbeat
callable, so tests can hand it a recording fake and the daemon the real ones.
"""

from __future__ import annotations

import collections
import logging
import threading
import time
from dataclasses import dataclass, field
from typing import Any, Callable, Protocol

import numpy as np
from numpy.typing import NDArray

from ..depth._threads import release_scratch
from ..depth.band import BandResult, depth_band
from ..depth.cycle import fuse_results
from ..depth.fuse import FusedPoints
from ..depth.nearest import nearest_object
from ..depth.params import DepthParams
from ..formats.bands import BANDS, CHANNEL
from ..formats.tables import Tables
from ..formats.wire import PointsMessage

__all__ = ["Pipeline", "PipelineStats", "Outlet", "band_message", "fused_message", "band_image_jpeg", "warm_up"]

log = logging.getLogger(__name__)


class Outlet(Protocol):
    def wants_points(self, band: str | None = None) -> bool: ...

    def put_points(self, message: PointsMessage, band: str | None = None) -> None: ...

    def put_nearest(self, nearest: dict) -> None: ...  # only called with nearest_band_mm set

    def wants_nearest(self) -> bool: ...  # only called with nearest_band_mm set

    def wants_image(self, band: str) -> bool: ...  # only called with image_interval_ns set

    def put_image(self, band: str, seq: int, t_ns: int, jpeg: bytes) -> bool: ...  # likewise


class _DropOldestQueue:
    """A bounded queue whose ``put`` never blocks; it drops the *stale* item instead.

    An item of the same key (band) already waiting is dropped first: a newer
    frame of a band supersedes an older one, so when the workers fall behind,
    every band stays represented and each fused message still gets all three.
    Beyond that, a full queue drops its oldest item.

    ``get`` takes the oldest item (``take="oldest"``, FIFO), or the newest
    (``take="newest"``) unless an item has waited ``max_wait_ns`` or longer:
    then the oldest of those, so that no key starves however the workers'
    timing falls against the frames'.
    """

    def __init__(self, maxlen: int, take: str = "oldest", max_wait_ns: int | None = None,
                 clock: Callable[[], int] = time.monotonic_ns):
        if take not in ("oldest", "newest"):
            raise ValueError(f"take must be 'oldest' or 'newest', not {take!r}")
        if take == "newest" and max_wait_ns is None:
            raise ValueError("take='newest' needs max_wait_ns (the bound that keeps every key served)")
        self._items: collections.OrderedDict = collections.OrderedDict()  # (key, n) -> (t_put_ns, item)
        self._maxlen = maxlen
        self._take = take
        self._max_wait_ns = max_wait_ns
        self._clock = clock
        self._cond = threading.Condition()
        self._n = 0
        self._in_flight = 0  # taken by get() and not yet task_done()
        self.dropped = 0
        #: clock time since which the queue has held items without a break (None while empty)
        self.nonempty_since_ns: int | None = None

    def put(self, item, key=None) -> None:
        with self._cond:
            if not self._items:
                self.nonempty_since_ns = self._clock()
            for k in [k for k in self._items if k[0] == key and key is not None]:
                del self._items[k]
                self.dropped += 1
            if len(self._items) >= self._maxlen:
                self._items.popitem(last=False)
                self.dropped += 1
            self._n += 1
            self._items[(key, self._n)] = (self._clock(), item)
            self._cond.notify()

    def get(self, timeout_s: float):
        with self._cond:
            if not self._items:
                self._cond.wait(timeout_s)
            if not self._items:
                self._cond.notify_all()
                return None
            oldest = next(iter(self._items))
            if self._take == "oldest" or self._clock() - self._items[oldest][0] >= self._max_wait_ns:
                k = oldest  # FIFO, or the oldest has waited long enough: it goes first
            else:
                k = next(reversed(self._items))
            item = self._items.pop(k)[1]
            self._in_flight += 1
            if not self._items:
                self.nonempty_since_ns = None
            self._cond.notify_all()
            return item

    def task_done(self) -> None:
        """The item of a ``get`` is finished (``idle`` counts it until then)."""
        with self._cond:
            self._in_flight -= 1

    @property
    def in_flight(self) -> int:
        """Items taken by ``get`` and not yet ``task_done``: the workers on a band frame."""
        with self._cond:
            return self._in_flight

    @property
    def idle(self) -> bool:
        """Nothing waiting and nothing taken but unfinished: read under one lock, so no item is between the two."""
        with self._cond:
            return not self._items and self._in_flight == 0

    def wait_for_room(self, timeout_s: float) -> bool:
        """Block until the queue has room (replay as fast as possible: paced by the workers)."""
        with self._cond:
            return self._cond.wait_for(lambda: len(self._items) < self._maxlen, timeout_s)

    def __len__(self) -> int:
        return len(self._items)


class _Percentiles:
    """p50/p99 over the last ``n`` samples (a ring, so memory stays flat)."""

    def __init__(self, n: int = 1000):
        self._ring = np.full(n, np.nan)
        self._i = 0
        self._lock = threading.Lock()

    def add(self, value: float) -> None:
        with self._lock:
            self._ring[self._i % self._ring.size] = value
            self._i += 1

    def summary(self) -> dict[str, float | None]:
        with self._lock:
            vals = self._ring[np.isfinite(self._ring)]
        if vals.size == 0:
            return {"p50": None, "p99": None, "n": 0}
        p50, p99 = np.percentile(vals, [50, 99])
        return {"p50": round(float(p50), 2), "p99": round(float(p99), 2), "n": int(vals.size)}


@dataclass
class PipelineStats:
    """Counters of one pipeline run (the daemon's status message carries them)."""

    frames_in: int = 0
    camera_timeouts: int = 0
    skipped_no_subscriber: int = 0
    band_frames_in: dict[str, int] = field(default_factory=dict)
    band_frames_done: dict[str, int] = field(default_factory=dict)
    band_points: dict[str, int] = field(default_factory=dict)
    stale_band_results: int = 0
    capture_errors: int = 0
    worker_errors: int = 0
    fused_out: int = 0
    points_out: int = 0
    images_out: int = 0
    last_error: str | None = None


def _message(seq: int, t_ns: int, band: str | None, u, v, xyz, n_bands, sigma) -> PointsMessage:
    return PointsMessage(seq=seq, t_ns=t_ns, band=band, u=u, v=v, x_mm=xyz[:, 0], y_mm=xyz[:, 1], z_mm=xyz[:, 2],
                         n_bands=n_bands, sigma_mm=sigma)  # PointsMessage converts to the wire dtypes


#: How much a published band image is reduced, per side: 1640x1232 becomes 410x308, enough to aim the rig.
IMAGE_DOWNSAMPLE = 4
#: Its JPEG quality (OpenCV's 0..100).
IMAGE_JPEG_QUALITY = 80


def band_image_jpeg(image: NDArray[np.uint8], band: str) -> bytes:
    """One band frame for a person to look at: its band's colour channel, downsampled, as greyscale JPEG.

    The scene is lit by that band's LED alone, so the other channels hold little;
    one channel is a third of the data.
    """
    import cv2

    h, w = image.shape[:2]
    small = cv2.resize(np.ascontiguousarray(image[..., CHANNEL[band]]),
                       (max(1, w // IMAGE_DOWNSAMPLE), max(1, h // IMAGE_DOWNSAMPLE)), interpolation=cv2.INTER_AREA)
    ok, jpeg = cv2.imencode(".jpg", small, [cv2.IMWRITE_JPEG_QUALITY, IMAGE_JPEG_QUALITY])
    if not ok:
        raise RuntimeError(f"OpenCV could not encode the {band} frame as JPEG")
    return jpeg.tobytes()


def band_message(seq: int, t_ns: int, band: str, r: BandResult) -> PointsMessage:
    """One band frame's points as a wire message (``n_bands`` 1)."""
    return _message(seq, t_ns, band, r.u_px, r.v_px, r.xyz_mm, np.ones(r.u_px.size, np.uint8), r.sigma_mm)


def fused_message(seq: int, t_ns: int, f: FusedPoints) -> PointsMessage:
    """Fused points as a wire message (``band`` None: fused)."""
    return _message(seq, t_ns, None, f.u_px, f.v_px, f.xyz_mm, f.n_bands, f.sigma_mm)


def warm_up(tables: Tables, params: DepthParams, cache: dict, seed: int = 0) -> float:
    """Compile (or load from numba's cache) every kernel and fill the per-band cache; seconds taken.

    Runs each band once on a textured synthetic frame, so candidates exist and
    every kernel of matching, checking and lookup is exercised before the
    first real frame (and before READY). The per-band cache is filled here,
    while one thread runs, so the workers only ever read it.
    """
    t0 = time.perf_counter()
    rng = np.random.default_rng(seed)
    image = rng.integers(0, 256, size=(tables.height, tables.width, 3), dtype=np.uint8)
    for band in tables.bands:
        r = depth_band(tables, band, image, params, cache)
        fuse_results({band: r}, DepthParams(min_bands=1))
    # The calling thread only waits from here on: its per-frame buffers (~15 MB) would stay for good.
    release_scratch()
    return time.perf_counter() - t0


class Pipeline:
    """Threads from camera to outlet; see the module docstring.

    ``camera`` and ``scheduler`` follow :mod:`prismdepth.runtime.camera` and
    :mod:`prismdepth.runtime.bandsync`; ``heartbeat`` is called from the frame loop
    once per frame read (the systemd watchdog), ``clock`` gives ns on the
    sensor timestamps' clock (``time.monotonic_ns``).
    """

    def __init__(self, *, camera, scheduler, tables: Tables, outlet: Outlet, params: DepthParams = DepthParams(),
                 bands: tuple[str, ...] = BANDS, workers: int = 2, queue_frames: int = 3,
                 queue_take: str = "newest",
                 max_cycle_ns: int = 200_000_000, publish_bands: bool = False, paced: bool = False,
                 frame_threads: int = 0, fuse_threads: int = 0, nearest_band_mm: float | None = None,
                 heartbeat: Callable[[], None] | None = None, clock: Callable[[], int] = time.monotonic_ns,
                 cache: dict | None = None, first_seq: int = 0, image_interval_ns: int | None = None):
        missing = [b for b in bands if b not in tables.bands]
        if missing:
            raise ValueError(f"the tables hold no {', '.join(missing)} band; the band order needs {list(bands)}")
        self.camera, self.scheduler, self.tables, self.outlet = camera, scheduler, tables, outlet
        self.params, self.bands = params, tuple(bands)
        self.max_cycle_ns, self.publish_bands = max_cycle_ns, publish_bands
        #: read the next frame only when the queue has room: for a replay "as fast as possible",
        #: whose frames would otherwise be read (and dropped) hundreds of times a second
        self.paced = paced
        #: threads matching one band frame; 0: two while no other worker is on a band frame, else one
        self.frame_threads = frame_threads
        #: threads fusing a cycle; 0: two while no other worker is on a band frame, else one
        self.fuse_threads = fuse_threads
        #: publish the nearest object of every fused message (None: off), within the calibrated z range
        self.nearest_band_mm = nearest_band_mm
        #: publish each band's image, downsampled, at most this often (None: never)
        self.image_interval_ns = image_interval_ns
        self._image_due_ns = {b: 0 for b in bands}
        self._image_lock = threading.Lock()
        z = tables.meta.get("z_mm", {})
        self._nearest_z_mm = (z.get("min"), z.get("max"))
        self.heartbeat = heartbeat or (lambda: None)
        self.clock = clock
        self.cache = {} if cache is None else cache
        self.stats = PipelineStats(band_frames_in={b: 0 for b in bands}, band_frames_done={b: 0 for b in bands},
                                   band_points={b: 0 for b in bands})
        self.latency_put_ms = _Percentiles()
        # Where that latency goes, per band frame: the camera's delivery (sensor timestamp to
        # the capture thread holding the frame: exposure, readout, the driver), the wait in
        # the queue for a worker, the band frame's depth, and per fused message the fusion.
        self.delivery_ms = _Percentiles()
        self.queue_wait_ms = _Percentiles()
        self.band_ms = _Percentiles()
        self.fuse_ms = _Percentiles()
        # Newest first: a frame waits for at most one worker to finish, unless another band's frame
        # has waited half a cycle; then that one goes, so the three bands of a fused message
        # stay within max_cycle_ns of each other and none starves. Not when paced: a replay as
        # fast as possible refills the slot just taken at once, with the next band, which is then
        # the newest again; the other bands waited their half cycle each, and fused messages
        # stopped (bench-a flat out: bands done 15 / 21 / 93, 2 fused messages in 9 s). Paced
        # frames are not real time, so first in, first out loses nothing.
        self.queue_take = "oldest" if paced else queue_take
        self._queue = _DropOldestQueue(queue_frames, self.queue_take,
                                       max_cycle_ns // 2 if self.queue_take == "newest" else None)
        self._n_workers = workers
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._fuse_lock = threading.Lock()
        self._publish_lock = threading.Lock()
        self._newest: dict[str, tuple[int, BandResult]] = {}  # band -> (t_ns, result) not yet fused
        self._fused_t_ns: dict[str, int] = {}  # band -> t_ns of its frame in the last fused message
        #: the last fused message's seq: a reload's new pipeline starts where the old one stopped (first_seq),
        #: so subscribers see seq count on across it (the wire format: fused messages since the daemon started)
        self._seq = int(first_seq)
        self._first_frame = threading.Event()
        self._last_done_ns = time.monotonic_ns()
        self._first_points = threading.Event()
        self._worker_errors_in_a_row = 0  # band frames that failed since the last that did not (under _fuse_lock)
        #: why the pipeline cannot go on (a dead thread, the LED thread failed), or None; the daemon
        #: polls it and exits non-zero, so systemd restarts it
        self.fatal: str | None = None
        #: set once a replay without loop has played its last frame (the run's natural end)
        self.ended: str | None = None

    # -- life cycle ----------------------------------------------------------------

    def start(self) -> None:
        self.camera.start()
        self._threads = [threading.Thread(target=self._capture_loop, name="prismdepth-capture", daemon=True)]
        self._threads += [threading.Thread(target=self._worker_loop, name=f"prismdepth-worker-{i}", daemon=True)
                          for i in range(self._n_workers)]
        for t in self._threads:
            t.start()

    def wait_first_frame(self, timeout_s: float) -> bool:
        """True once the camera delivered a frame (the daemon's READY waits for it)."""
        return self._first_frame.wait(timeout_s)

    def wait_first_points(self, timeout_s: float) -> bool:
        """True once fused points were published."""
        return self._first_points.wait(timeout_s)

    @property
    def published(self) -> bool:
        return self._first_points.is_set()

    @property
    def seq(self) -> int:
        """The seq of the last fused message (``first_seq`` before the first)."""
        with self._publish_lock:
            return self._seq

    def stop(self, timeout_s: float = 1.5) -> None:
        """Stop the threads (each finishes at most the band frame it is on) and the camera."""
        self._stop.set()
        deadline = time.monotonic() + timeout_s
        for t in self._threads:
            t.join(max(0.0, deadline - time.monotonic()))
        stuck = [t.name for t in self._threads if t.is_alive()]
        if stuck:
            log.warning("threads still running after %.1f s: %s", timeout_s, ", ".join(stuck))
        self.camera.stop()

    @property
    def dropped(self) -> int:
        return self._queue.dropped

    def stalled(self, after_s: float = 10.0) -> str | None:
        """Why the workers look hung (frames waiting, none finished for ``after_s``), or None.

        The capture thread feeds the systemd watchdog only while this is None,
        so a matcher stuck in a kernel gets the service restarted too. The
        clock starts at the later of the last finished band frame and the moment
        the queue last went from empty to holding frames: workers idle for hours
        while nobody subscribed have not stalled when the first frame then waits.
        """
        since_ns = self._queue.nonempty_since_ns
        if since_ns is None or len(self._queue) == 0:
            return None
        idle_s = (time.monotonic_ns() - max(self._last_done_ns, since_ns)) / 1e9
        if idle_s > after_s:
            return f"{len(self._queue)} band frame(s) waiting and no worker finished one for {idle_s:.0f} s"
        return None

    @property
    def idle(self) -> bool:
        """No band frame waiting and none being worked on (nor taken by a worker that has not started it)."""
        return self._queue.idle

    def _set_fatal(self, why: str) -> None:
        if self.fatal is None:
            self.fatal = why
        self.stats.last_error = why

    # -- threads -------------------------------------------------------------------

    #: Failed capture iterations in a row (not camera timeouts) after which the capture thread gives up.
    MAX_CAPTURE_ERRORS_IN_A_ROW = 30
    #: Band frames failing in a row (every worker's) after which the pipeline gives up: a matcher that fails
    #: on every frame would otherwise look healthy to the watchdog (the queue drains) and publish nothing.
    MAX_WORKER_ERRORS_IN_A_ROW = 30
    #: Once frames have come, this long without one ends the run (exit 1, LEDs off, systemd restarts it)
    #: before systemd's watchdog (WatchdogSec=20s) would kill the process with SIGABRT.
    MAX_CAMERA_SILENCE_S = 10.0
    #: A camera read that fails sooner than this is failing at once (a dead frame thread, a closed
    #: device): the loop waits CAMERA_RETRY_S before the next, instead of spinning a core on errors.
    CAMERA_FAST_FAIL_S = 0.05
    CAMERA_RETRY_S = 0.1

    def _capture_loop(self) -> None:
        try:
            self._capture_frames()
        except BaseException as exc:  # noqa: BLE001  (the daemon must learn that capture is over)
            self._set_fatal(f"the capture thread died: {type(exc).__name__}: {exc}")
            log.exception("the capture thread died")
        else:
            if self.fatal is None and self.ended is None and not self._stop.is_set():
                self._set_fatal("the capture thread ended unexpectedly")

    def _capture_frames(self) -> None:
        from ..errors import CameraError, EndOfFrames, SwitchingFailed

        st = self.stats
        errors_in_a_row = 0
        camera_errors_in_a_row = 0
        last_frame_s: float | None = None  # monotonic time of the last frame; None before the first
        waiting = False
        while not self._stop.is_set():
            try:
                if self.paced and not self._queue.wait_for_room(0.5):
                    continue
                if self.paced and last_frame_s is not None and not self._wanted(None):
                    # A replay as fast as possible waits for a subscriber instead of reading (and skipping)
                    # its frames flat out: a set without loop would be used up before anyone listened. After
                    # the first frame, which shows the daemon that the camera delivers (READY waits for it).
                    if not waiting:
                        log.info("replay as fast as possible: waiting for a subscriber (skip_without_subscribers)")
                        waiting = True
                    self._stop.wait(0.05)
                    continue
                waiting = False
                t_read_s = time.monotonic()
                try:
                    frame = self.camera.read(timeout_s=0.5)
                except EndOfFrames as exc:
                    # A replay without loop is done: the end of the run, not a timeout to retry.
                    self.ended = str(exc)
                    log.info("%s; the pipeline finishes the frames it holds", exc)
                    return
                except CameraError as exc:
                    if self._stop.is_set():
                        break
                    # No heartbeat: if the camera stays silent, the watchdog restarts us (or, once frames
                    # have come, the silence limit below ends the run in order first).
                    st.camera_timeouts += 1
                    camera_errors_in_a_row += 1
                    st.last_error = f"camera: {exc}"
                    if camera_errors_in_a_row & (camera_errors_in_a_row - 1) == 0:  # 1st, 2nd, 4th, ...
                        log.warning("camera: %s (%d in a row)", exc, camera_errors_in_a_row)
                    now_s = time.monotonic()
                    if last_frame_s is not None and now_s - last_frame_s > self.MAX_CAMERA_SILENCE_S:
                        self._set_fatal(f"no frame from the camera for {now_s - last_frame_s:.0f} s "
                                        f"({camera_errors_in_a_row} failed reads), last: {exc}")
                        log.error("%s", self.fatal)
                        return
                    if now_s - t_read_s < self.CAMERA_FAST_FAIL_S:
                        self._stop.wait(self.CAMERA_RETRY_S)
                    continue
                last_frame_s = time.monotonic()
                camera_errors_in_a_row = 0
                self._take_frame(frame)
                errors_in_a_row = 0
            except SwitchingFailed as exc:
                # The LEDs no longer follow the frames: nothing can be labelled again in this process.
                self._set_fatal(str(exc))
                log.error("%s", exc)
                return
            except Exception as exc:  # noqa: BLE001  (counted; the daemon stops if it persists)
                if self._stop.is_set():
                    break
                errors_in_a_row += 1
                with self._fuse_lock:
                    st.capture_errors += 1
                st.last_error = f"capture: {type(exc).__name__}: {exc}"
                if errors_in_a_row == 1:
                    log.exception("capture: a frame failed")
                if errors_in_a_row >= self.MAX_CAPTURE_ERRORS_IN_A_ROW:
                    self._set_fatal(f"capture failed {errors_in_a_row} times in a row, last: "
                                    f"{type(exc).__name__}: {exc}")
                    log.error("%s", self.fatal)
                    return

    def _take_frame(self, frame) -> None:
        st = self.stats
        t_read_ns = self.clock()
        self.heartbeat()
        self._first_frame.set()
        st.frames_in += 1
        self.delivery_ms.add((t_read_ns - frame.t_ns) / 1e6)
        # observe (timing), assign (LED log: lit / mixed / dark) and the image check, counted there.
        band = self.scheduler.process(frame).band
        if band is None or band not in st.band_frames_in:
            return
        st.band_frames_in[band] += 1
        if not self._wanted(band):
            st.skipped_no_subscriber += 1
            return
        self._queue.put((frame, band, t_read_ns), key=band)

    def _wanted(self, band: str | None) -> bool:
        """Whether a frame of ``band`` (None: of any band) feeds something a subscriber (or no-skip) wants."""
        return self._points_wanted(band) or (band is not None and self._image_due(band))

    def _image_due(self, band: str) -> bool:
        return (self.image_interval_ns is not None and self.clock() >= self._image_due_ns[band]
                and self.outlet.wants_image(band))

    def _put_image(self, frame, band: str) -> None:
        with self._image_lock:  # two workers on two frames of one band: one image
            now = self.clock()
            if now < self._image_due_ns[band]:
                return
            self._image_due_ns[band] = now + self.image_interval_ns
        if self.outlet.put_image(band, frame.seq, frame.t_ns, band_image_jpeg(frame.image, band)):
            with self._fuse_lock:
                self.stats.images_out += 1

    def _points_wanted(self, band: str | None) -> bool:
        o = self.outlet
        if o.wants_points(None) or (self.nearest_band_mm is not None and o.wants_nearest()):
            return True
        return self.publish_bands and any(o.wants_points(b) for b in ((band,) if band else self.bands))

    def _worker_loop(self) -> None:
        try:
            while not self._stop.is_set():
                item = self._queue.get(timeout_s=0.2)
                if item is None:
                    continue
                try:
                    self._work(*item)
                    with self._fuse_lock:
                        self._worker_errors_in_a_row = 0
                except Exception as exc:  # noqa: BLE001  (one bad frame must not stop the daemon)
                    with self._fuse_lock:
                        self.stats.worker_errors += 1
                        n = self.stats.worker_errors
                        self._worker_errors_in_a_row += 1
                        in_a_row = self._worker_errors_in_a_row
                    why = f"{type(exc).__name__}: {exc}"
                    self.stats.last_error = f"worker ({item[1]} frame): {why}"
                    if n & (n - 1) == 0:  # the 1st, 2nd, 4th, 8th ...: a persistent error does not flood the log
                        log.exception("a %s frame failed (worker error %d)", item[1], n)
                    if in_a_row >= self.MAX_WORKER_ERRORS_IN_A_ROW:
                        self._set_fatal(f"{in_a_row} band frames failed in a row, last: {why}")
                        log.error("%s", self.fatal)
                finally:
                    self._queue.task_done()
        except BaseException as exc:  # noqa: BLE001  (outside a frame: the worker itself is gone)
            self._set_fatal(f"{threading.current_thread().name} died: {type(exc).__name__}: {exc}")
            log.exception("a worker died")

    def _work(self, frame, band: str, t_read_ns: int) -> None:
        st = self.stats
        self.queue_wait_ms.add((self.clock() - t_read_ns) / 1e6)
        if self._image_due(band):
            self._put_image(frame, band)
            if not self._points_wanted(band):
                self._last_done_ns = time.monotonic_ns()  # a frame finished: not a stall
                return  # queued for its image alone
        t0 = time.perf_counter()
        # frame_threads 0: two threads while no other worker is busy (a lone frame takes the idle core),
        # else one (two frames in flight already use both; more threads would only contend).
        threads = self.frame_threads or (2 if self._queue.in_flight <= 1 else 1)
        result = depth_band(self.tables, band, frame.image, self.params, self.cache, threads=threads)
        self.band_ms.add(1000 * (time.perf_counter() - t0))
        self._last_done_ns = time.monotonic_ns()
        with self._fuse_lock:  # two workers count at once: += on a dict entry is not atomic
            st.band_frames_done[band] += 1
            st.band_points[band] += int(result.u_px.size)
        if self.publish_bands and self.outlet.wants_points(band):
            self.outlet.put_points(band_message(frame.seq, frame.t_ns, band, result), band)
        self._offer(band, frame.t_ns, result)

    def _offer(self, band: str, t_ns: int, result: BandResult) -> None:
        """Keep the newest result per band; fuse once every band has one inside ``max_cycle_ns``."""
        with self._fuse_lock:
            prev = self._newest.get(band)
            fused_t_ns = self._fused_t_ns.get(band)
            if (prev is not None and prev[0] > t_ns) or (fused_t_ns is not None and t_ns <= fused_t_ns):
                # A slower worker finished an older frame: older than the one waiting, or than the one
                # already fused (it must not be fused with the other bands' newer frames).
                self.stats.stale_band_results += 1
                return
            self._newest[band] = (t_ns, result)
            if len(self._newest) < len(self.bands):
                return
            times = [self._newest[b][0] for b in self.bands]
            if max(times) - min(times) > self.max_cycle_ns:
                # Drop the bands too old to pair with the newest: they wait for their next frame.
                newest = max(times)
                for b in self.bands:
                    if newest - self._newest[b][0] > self.max_cycle_ns:
                        del self._newest[b]
                return
            group = {}
            for b in self.bands:
                self._fused_t_ns[b], group[b] = self._newest.pop(b)
            t_latest = max(times)
            # The fusing worker is one of the busy ones: alone, it takes the idle core too (at 30 fps the
            # frame that completes a cycle usually runs alone, and its fusion is on the latency's path).
            fuse_threads = self.fuse_threads or (2 if self._queue.in_flight <= 1 else 1)
        t0 = time.perf_counter()
        fused = fuse_results(group, self.params, threads=fuse_threads)
        self.fuse_ms.add(1000 * (time.perf_counter() - t0))
        # seq is taken where the message is put, so subscribers see it increase by one per message
        # even when two workers fuse at once.
        with self._publish_lock:
            self._seq += 1
            seq = self._seq
            message = fused_message(seq, t_latest, fused)
            if self.outlet.wants_points(None):
                self.outlet.put_points(message, None)
                self.latency_put_ms.add((self.clock() - t_latest) / 1e6)
                self.stats.fused_out += 1
                self.stats.points_out += int(fused.u_px.size)
                self._first_points.set()
        if self.nearest_band_mm is not None and self.outlet.wants_nearest():
            z_min, z_max = self._nearest_z_mm
            obj = nearest_object(fused.xyz_mm[:, 0], fused.xyz_mm[:, 1], fused.xyz_mm[:, 2],
                                 z_min_mm=z_min, z_max_mm=z_max, band_mm=self.nearest_band_mm)
            self.outlet.put_nearest({"seq": seq, "t_ns": t_latest, **obj.to_dict()})

    # -- status --------------------------------------------------------------------

    def status(self) -> dict[str, Any]:
        st = self.stats
        sched = getattr(self.scheduler, "counters", None)
        return {
            "workers": self._n_workers,
            "frames_in": st.frames_in,
            "band_frames_in": dict(st.band_frames_in),
            "band_frames_done": dict(st.band_frames_done),
            "band_points": dict(st.band_points),
            "fused_out": st.fused_out,
            "points_out": st.points_out,
            "images_out": st.images_out,
            "dropped_queue": self._queue.dropped,
            "queued": len(self._queue),
            "skipped_no_subscriber": st.skipped_no_subscriber,
            "stale_band_results": st.stale_band_results,
            "camera_timeouts": st.camera_timeouts,
            "capture_errors": st.capture_errors,
            "worker_errors": st.worker_errors,
            "last_error": st.last_error,
            "sync": sched.as_dict() if sched is not None else None,
            "latency_put_ms": self.latency_put_ms.summary(),
            "delivery_ms": self.delivery_ms.summary(),
            "queue_wait_ms": self.queue_wait_ms.summary(),
            "band_frame_ms": self.band_ms.summary(),
            "fuse_ms": self.fuse_ms.summary(),
        }
