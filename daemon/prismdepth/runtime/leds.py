"""The band LEDs: one gpiozero LED (or PWMLED) per band, never two lit at once.

gpiozero already is the hardware seam: a pin factory decides whether the pins
are the Pi's (``lgpio``, ``rpigpio``, ``pigpio``, ``native``) or
:class:`gpiozero.pins.mock.MockFactory` pins (tests, ``prismdepth run --sim``),
and everything above this module is the same either way. The simulated camera
(:class:`prismdepth.sim.camera.SimCamera`) reads the mock pins' own timestamped
state history, so it sees what the pins did, not what the scheduler meant.

Every switch is logged with :func:`time.monotonic_ns` (the clock of the frame
timestamps) *before and after* the pins change, so
:meth:`BandLeds.bands_lit_between` can say conservatively which bands may have
lit any part of an interval: while a switch is in progress both the old and
the new band count as lit.
"""

from __future__ import annotations

import threading
import time
from collections import deque
from collections.abc import Mapping, Sequence
from typing import Any, NamedTuple

from ..errors import LedError
from ..formats.bands import BANDS

__all__ = ["LedError", "PIN_FACTORIES", "make_pin_factory", "Switch", "BandLeds"]

#: Names accepted by :func:`make_pin_factory` ("default" = gpiozero's own choice).
PIN_FACTORIES: tuple[str, ...] = ("default", "mock", "lgpio", "rpigpio", "pigpio", "native")

# systemd/prismdepth.service allows only /dev/gpiochip* (DevicePolicy=closed): the factories
# that need /dev/gpiomem or a socket to pigpiod fail under it with a bare permission error.
_UNIT_NOTE = ("; under systemd/prismdepth.service only /dev/gpiochip* is allowed, so use pin_factory = "
              "\"lgpio\" (\"default\" picks it on Raspberry Pi OS bookworm) or add the device to the unit "
              "in a drop-in (systemctl edit prismdepth)")

#: Module and class of each real pin factory, and what to install when it is missing.
_FACTORY_CLASSES = {
    "lgpio": ("gpiozero.pins.lgpio", "LGPIOFactory",
              "the lgpio module (apt install python3-lgpio, or pip install lgpio)"),
    "rpigpio": ("gpiozero.pins.rpigpio", "RPiGPIOFactory", "RPi.GPIO (apt install python3-rpi.gpio) and "
                f"/dev/gpiomem{_UNIT_NOTE}"),
    "pigpio": ("gpiozero.pins.pigpio", "PiGPIOFactory", f"the pigpio module and a running pigpiod daemon{_UNIT_NOTE}"),
    "native": ("gpiozero.pins.native", "NativeFactory", f"a Raspberry Pi's /dev/gpiomem{_UNIT_NOTE}"),
}


def make_pin_factory(name: str, *, pwm: bool = False) -> Any:
    """The gpiozero pin factory called ``name``.

    Parameters
    ----------
    name : {"default", "mock", "lgpio", "rpigpio", "pigpio", "native"}
        ``"default"`` returns None, which makes every device use gpiozero's
        own choice (``GPIOZERO_PIN_FACTORY``, else the first that loads; lgpio
        on a Pi 5). ``"mock"`` is :class:`~gpiozero.pins.mock.MockFactory`.
    pwm : bool
        With ``"mock"``: make :class:`~gpiozero.pins.mock.MockPWMPin` pins,
        which PWMLED needs (plain MockPin refuses a frequency).

    Returns
    -------
    gpiozero.Factory or None

    Raises
    ------
    LedError
        For an unknown name, or a factory that cannot load here.
    """
    if name not in PIN_FACTORIES:
        raise LedError(f"unknown pin factory {name!r}; expected one of {', '.join(PIN_FACTORIES)} "
                       f"(\"mock\" needs no hardware)")
    if name == "default":
        return None
    if name == "mock":
        from gpiozero.pins.mock import MockFactory, MockPWMPin

        return MockFactory(pin_class=MockPWMPin) if pwm else MockFactory()
    module_name, class_name, needs = _FACTORY_CLASSES[name]
    import importlib

    try:
        factory_class = getattr(importlib.import_module(module_name), class_name)
        return factory_class()
    except Exception as exc:  # ImportError, or the library's own "not a Pi" errors
        raise LedError(f"pin factory {name!r} cannot load here ({type(exc).__name__}: {exc}); it needs {needs}; "
                       f"use pin_factory = \"mock\" to run without GPIO hardware") from None


class Switch(NamedTuple):
    """One LED switch: the band lit from ``t_ns`` on (None: all off).

    ``begin_ns`` is when the switch started (the first pin was touched); from
    ``begin_ns`` to ``t_ns`` the old and the new band may both be lit.
    """

    t_ns: int
    band: str | None
    begin_ns: int


class BandLeds:
    """One LED per band on GPIO pins; :meth:`light` keeps at most one lit.

    Parameters
    ----------
    pins : mapping of band -> int or str
        BCM GPIO number (or a gpiozero pin name such as ``"GPIO17"``) of each
        band in `bands`.
    brightness : mapping of band -> float, optional
        Duty cycle in (0, 1] per band; needs ``pwm=True`` unless all are 1.
    pwm : bool
        PWMLED instead of LED.
    pwm_frequency_hz : float
        PWM frequency. High by default: a rolling-shutter row integrating a
        few ms of a 100 Hz PWM (gpiozero's default) would see a fraction of a
        period and the image would band.
    active_high : bool
        False if the pin sinks the LED current (lit when low).
    pin_factory : gpiozero.Factory, optional
        From :func:`make_pin_factory`; None is gpiozero's default.
    close_pin_factory : bool
        Close ``pin_factory`` in :meth:`close` (and when this constructor
        fails): whoever made a factory owns it, and an lgpio factory holds a
        gpiochip handle from its construction on. Leave it False for a shared
        factory, such as gpiozero's global default (``pin_factory=None``).
    bands : sequence of str
        The bands that must have a pin (default: red, green, blue).
    log_size : int
        Switches kept in :attr:`switch_log` (at 30 frames/s, 4096 is over 2 minutes).

    Raises
    ------
    LedError
        A band without a pin, an unknown band, one pin for two bands, a pin
        gpiozero refuses (in use, invalid), or a bad brightness.
    """

    def __init__(self, pins: Mapping[str, int | str], *, brightness: Mapping[str, float] | None = None,
                 pwm: bool = False, pwm_frequency_hz: float = 10_000.0, active_high: bool = True,
                 pin_factory: Any = None, close_pin_factory: bool = False, bands: Sequence[str] = BANDS,
                 log_size: int = 4096) -> None:
        self._pin_factory = pin_factory if close_pin_factory else None
        try:
            self._check_args(pins, brightness, pwm, bands)
        except LedError:
            self._close_factory()
            raise
        self.bands: tuple[str, ...] = tuple(bands)
        self.pwm = bool(pwm)
        self.active_high = bool(active_high)
        self.brightness: dict[str, float] = {b: float((brightness or {}).get(b, 1.0)) for b in self.bands}
        self.pins: dict[str, int | str] = {b: pins[b] for b in self.bands}
        self._lock = threading.RLock()
        self._closed = False
        self.devices: dict[str, Any] = {}
        from gpiozero import LED, PWMLED
        from gpiozero.exc import GPIOZeroError

        try:
            for band in self.bands:
                if self.pwm:
                    dev = PWMLED(pins[band], active_high=active_high, initial_value=0.0,
                                 frequency=pwm_frequency_hz, pin_factory=pin_factory)
                else:
                    dev = LED(pins[band], active_high=active_high, initial_value=False, pin_factory=pin_factory)
                self.devices[band] = dev
        except (GPIOZeroError, ValueError, OSError, RuntimeError) as exc:
            for dev in self.devices.values():
                dev.close()
            self.devices = {}
            self._close_factory()
            raise LedError(f"cannot drive the {band} LED on pin {pins[band]!r}: {type(exc).__name__}: {exc}; "
                           f"check [leds.pins] (BCM numbers, each pin once, not used by another program)") from None
        now = time.monotonic_ns()
        self._log: deque[Switch] = deque([Switch(now, None, now)], maxlen=max(2, int(log_size)))
        self._lit: str | None = None

    @staticmethod
    def _check_args(pins: Mapping[str, int | str], brightness: Mapping[str, float] | None, pwm: bool,
                    bands: Sequence[str]) -> None:
        problems: list[str] = []
        unknown = [b for b in bands if b not in BANDS]
        if unknown or not bands:
            problems.append(f"bands: expected some of {', '.join(BANDS)}, found {list(bands)}")
        if not isinstance(pins, Mapping):
            raise LedError(f"pins: expected a mapping band -> GPIO pin, found {type(pins).__name__}")
        missing = [b for b in bands if b not in pins]
        if missing:
            problems.append(f"pins: no pin for {', '.join(missing)}; give every band of {', '.join(bands)} a pin")
        extra = [b for b in pins if b not in bands]
        if extra:
            problems.append(f"pins: unknown band(s) {', '.join(map(str, extra))}; expected {', '.join(bands)}")
        seen: dict[str, str] = {}
        for band, pin in pins.items():
            if isinstance(pin, bool) or not isinstance(pin, (int, str)) or (isinstance(pin, int) and pin < 0):
                problems.append(f"pins.{band}: expected a BCM GPIO number or a pin name like \"GPIO17\", found {pin!r}")
                continue
            # 17, "17", "GPIO17" and "BCM17" are one pin; gpiozero would also
            # refuse the second reservation, but this message names both bands.
            key = str(pin).upper().removeprefix("GPIO").removeprefix("BCM")
            if key in seen:
                problems.append(f"pins: {seen[key]} and {band} both use pin {pin!r}; each band needs its own pin")
            seen[key] = band
        for band, value in (brightness or {}).items():
            if band not in bands:
                problems.append(f"brightness.{band}: unknown band; expected {', '.join(bands)}")
            elif isinstance(value, bool) or not isinstance(value, (int, float)) or not 0.0 < value <= 1.0:
                problems.append(f"brightness.{band}: expected a duty cycle in (0, 1], found {value!r}")
            elif value != 1.0 and not pwm:
                problems.append(f"brightness.{band} = {value} needs pwm = true (a plain LED is on or off)")
        if problems:
            raise LedError("; ".join(problems))

    # -- switching -------------------------------------------------------

    @property
    def lock(self) -> threading.RLock:
        """Held while the pins switch: hold it to read the pins in a consistent state."""
        return self._lock

    def light(self, band: str | None) -> int:
        """Turn every other band off, then ``band`` on (None: all off).

        The other bands go off before this one goes on, so two are never lit
        at once (brief dark, never mixed).

        Returns
        -------
        int
            :func:`time.monotonic_ns` once the switch is complete.
        """
        if band is not None and band not in self.devices:
            raise LedError(f"no LED for band {band!r}; these LEDs are {', '.join(self.bands)}")
        with self._lock:
            if self._closed:
                raise LedError("the LEDs are closed; make a new BandLeds")
            begin = time.monotonic_ns()
            for other, dev in self.devices.items():
                if other != band:
                    dev.off()
            if band is not None:
                if self.pwm:
                    self.devices[band].value = self.brightness[band]
                else:
                    self.devices[band].on()
            t_ns = time.monotonic_ns()
            self._log.append(Switch(t_ns, band, begin))
            self._lit = band
            return t_ns

    def off(self) -> int:
        """All LEDs off; returns the switch time (ns)."""
        return self.light(None)

    @property
    def lit(self) -> str | None:
        """The band lit now, or None."""
        return self._lit

    @property
    def switch_log(self) -> list[Switch]:
        """The recent switches, oldest first (bounded; the first is construction, all off)."""
        with self._lock:
            return list(self._log)

    def bands_lit_between(self, t0_ns: int, t1_ns: int) -> dict[str, float]:
        """Fraction of ``[t0_ns, t1_ns]`` during which each band *may* have been lit.

        A switch in progress (``begin_ns`` to ``t_ns``) counts for both the old
        and the new band, so the fractions may add up to a little over 1. Bands
        never lit in the interval are left out; an empty dict means certainly
        dark. For "certainly lit by one band alone throughout" use
        :meth:`band_alone_between` (during a switch the new band may also not
        be on yet).

        Raises
        ------
        LedError
            If the interval starts before the oldest switch still logged (the
            log is bounded), so nothing certain can be said about it.
        """
        log = self._switches_since(t0_ns, t1_ns)
        # Band i may be lit from the start of its switch until the end of the
        # next one; clip those intervals to the query and merge them per band
        # (the same band lit twice in a row must not count twice).
        spans: dict[str, list[tuple[int, int]]] = {}
        for i, sw in enumerate(log):
            if sw.band is None:
                continue
            a = sw.begin_ns
            b = log[i + 1].t_ns if i + 1 < len(log) else None
            if t0_ns == t1_ns:  # an instant: lit or not
                if a <= t0_ns and (b is None or t0_ns < b):
                    spans.setdefault(sw.band, []).append((t0_ns, t0_ns + 1))
                continue
            lo, hi = max(a, t0_ns), t1_ns if b is None else min(b, t1_ns)
            if hi > lo:
                spans.setdefault(sw.band, []).append((lo, hi))
        total = max(1, t1_ns - t0_ns)
        out: dict[str, float] = {}
        for band, intervals in spans.items():
            intervals.sort()
            covered, cur_lo, cur_hi = 0, *intervals[0]
            for lo, hi in intervals[1:]:
                if lo > cur_hi:
                    covered += cur_hi - cur_lo
                    cur_lo, cur_hi = lo, hi
                else:
                    cur_hi = max(cur_hi, hi)
            covered += cur_hi - cur_lo
            out[band] = min(1.0, covered / total)
        return out

    def _switches_since(self, t0_ns: int, t1_ns: int) -> list[Switch]:
        """The switches from the last one completed by ``t0_ns`` on, oldest first.

        Earlier ones are over by then; walking back from the newest keeps a
        frame's query to a few entries, not the whole log.
        """
        if t1_ns < t0_ns:
            raise LedError(f"interval ends before it starts: [{t0_ns}, {t1_ns}] ns")
        with self._lock:
            log: list[Switch] = []
            for sw in reversed(self._log):
                log.append(sw)
                if sw.t_ns <= t0_ns:
                    break
            oldest, size = self._log[0], len(self._log)
        if t0_ns < oldest.begin_ns:
            raise LedError(f"[{t0_ns}, {t1_ns}] ns starts {(oldest.begin_ns - t0_ns) / 1e6:.1f} ms before the "
                           f"oldest logged switch; ask about recent frames only (the log keeps {size} switches)")
        log.reverse()
        return log

    def band_alone_between(self, t0_ns: int, t1_ns: int) -> str | None:
        """The band that certainly lit all of ``[t0_ns, t1_ns]`` alone, else None.

        True when the last switch completed by ``t0_ns`` lit that band and no
        switch to anything else began before ``t1_ns`` (relighting the same
        band changes no pin).

        Raises
        ------
        LedError
            As :meth:`bands_lit_between`.
        """
        log = self._switches_since(t0_ns, t1_ns)
        first = log[0]
        if first.t_ns > t0_ns or first.band is None:
            return None
        for sw in log[1:]:
            if sw.begin_ns > t1_ns:
                break
            if sw.band != first.band:
                return None
        return first.band

    # -- lifetime --------------------------------------------------------

    @property
    def closed(self) -> bool:
        return self._closed

    def close(self) -> None:
        """LEDs off and pins released (and the pin factory closed, if owned); safe to call twice."""
        with self._lock:
            if self._closed:
                return
            try:
                for dev in self.devices.values():
                    dev.off()
                now = time.monotonic_ns()
                self._log.append(Switch(now, None, now))
                self._lit = None
            finally:
                for dev in self.devices.values():
                    dev.close()
                self._closed = True
                self._close_factory()

    def _close_factory(self) -> None:
        factory, self._pin_factory = self._pin_factory, None
        if factory is not None:
            factory.close()  # releases what the factory itself opened (lgpio: the gpiochip handle)

    def __enter__(self) -> BandLeds:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def __repr__(self) -> str:
        state = "closed" if self._closed else f"lit={self._lit!r}"
        return f"<BandLeds {', '.join(f'{b}@{p}' for b, p in self.pins.items())} {state}>"
