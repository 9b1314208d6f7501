"""The band LEDs on gpiozero MockFactory pins: exclusivity, the switch log, PWM, bad pins."""

from __future__ import annotations

import time

import pytest
from gpiozero.pins.mock import MockFactory, MockPWMPin

from prismdepth.errors import LedError
from prismdepth.runtime.leds import PIN_FACTORIES, BandLeds, make_pin_factory

PINS = {"red": 17, "green": 27, "blue": 22}


@pytest.fixture
def mock_factory():
    # Shaped like gpiozero's own tests/conftest.py mock_factory: a fresh
    # factory per test, reset afterwards so no pin reservation leaks.
    factory = MockFactory()
    yield factory
    factory.reset()


@pytest.fixture
def pwm_factory():
    factory = MockFactory(pin_class=MockPWMPin)
    yield factory
    factory.reset()


def _absolute_changes(pin):
    """(monotonic s, state) of each recorded change of a MockPin, from its delta timestamps."""
    states = pin.states
    t = pin._last_change
    out = []
    for s in reversed(states[1:]):
        out.append((t, s.state))
        t -= s.timestamp
    return list(reversed(out))


def test_light_turns_the_others_off_first_and_logs_each_switch(mock_factory):
    with BandLeds(PINS, pin_factory=mock_factory) as leds:
        t_red = leds.light("red")
        t_green = leds.light("green")
        t_blue = leds.light("blue")
        t_off = leds.off()
        assert leds.lit is None
        log = leds.switch_log
        assert [s.band for s in log] == [None, "red", "green", "blue", None]
        assert [s.t_ns for s in log[1:]] == [t_red, t_green, t_blue, t_off]
        assert all(s.begin_ns <= s.t_ns for s in log)
        assert t_red < t_green < t_blue < t_off
        pins = {b: leds.devices[b].pin for b in PINS}
        # Each pin went high once and low once, and the next band's pin rose
        # only after the previous band's fell: never two lit at once.
        for band in PINS:
            assert [s.state for s in pins[band].states] == [False, True, False]
        changes = {b: _absolute_changes(p) for b, p in pins.items()}
        assert changes["red"][1][0] <= changes["green"][0][0]  # red off before green on
        assert changes["green"][1][0] <= changes["blue"][0][0]
        # The pin changes happened inside the logged switch intervals.
        for sw, band in zip(log[1:4], PINS):
            rise_ns = changes[band][0][0] * 1e9
            assert sw.begin_ns - 1000 <= rise_ns <= sw.t_ns + 1000


def test_relighting_the_same_band_keeps_it_lit(mock_factory):
    with BandLeds(PINS, pin_factory=mock_factory) as leds:
        t1 = leds.light("green")
        leds.light("green")
        assert [s.state for s in leds.devices["green"].pin.states] == [False, True]
        assert leds.lit == "green"
        assert leds.band_alone_between(t1, time.monotonic_ns()) == "green"


def test_bands_lit_between_follows_the_log(mock_factory):
    with BandLeds(PINS, pin_factory=mock_factory) as leds:
        t_red = leds.light("red")
        time.sleep(0.005)
        t_green = leds.light("green")
        time.sleep(0.005)
        t_off = leds.off()
        time.sleep(0.001)
        green_begin = leds.switch_log[2].begin_ns
        # Wholly inside the red interval (before the green switch began).
        assert leds.bands_lit_between(t_red, green_begin - 1) == {"red": 1.0}
        # Over the switch both count; their shares add up to at least the whole.
        both = leds.bands_lit_between(t_red, t_off - 1)
        assert set(both) == {"red", "green"} and sum(both.values()) >= 1.0
        span = (t_off - 1) - t_red
        assert both["red"] == pytest.approx((t_green - t_red) / span, abs=1e-9)
        # After everything went off: dark.
        assert leds.bands_lit_between(t_off + 1, t_off + 100) == {}
        # An instant.
        assert leds.bands_lit_between(t_green + 10, t_green + 10) == {"green": 1.0}
        # Certainly lit alone: only between a switch's end and the next one's start.
        red_sw, green_sw = leds.switch_log[1], leds.switch_log[2]
        assert leds.band_alone_between(t_red, green_sw.begin_ns - 1) == "red"
        assert leds.band_alone_between(red_sw.begin_ns, t_red) is None  # red may not be on yet
        assert leds.band_alone_between(t_red, t_green) is None
        assert leds.band_alone_between(t_green, leds.switch_log[3].begin_ns - 1) == "green"
        assert leds.band_alone_between(t_off, t_off + 100) is None
        with pytest.raises(LedError, match="before the oldest logged switch"):
            leds.bands_lit_between(leds.switch_log[0].begin_ns - 10, t_red)
        with pytest.raises(LedError, match="ends before it starts"):
            leds.bands_lit_between(t_green, t_red)


def test_the_switch_log_is_bounded(mock_factory):
    with BandLeds(PINS, pin_factory=mock_factory, log_size=4) as leds:
        first = leds.light("red")
        for band in ("green", "blue", "red", "green", "blue"):
            leds.light(band)
        assert len(leds.switch_log) == 4
        with pytest.raises(LedError, match="oldest logged switch"):
            leds.bands_lit_between(first, first + 10)


def test_pwm_brightness_per_band(pwm_factory):
    brightness = {"red": 0.25, "green": 0.5, "blue": 1.0}
    with BandLeds(PINS, brightness=brightness, pwm=True, pin_factory=pwm_factory) as leds:
        for band in PINS:
            leds.light(band)
            assert leds.devices[band].pin.state == pytest.approx(brightness[band])
            assert all(leds.devices[o].pin.state == 0 for o in PINS if o != band)
        assert leds.devices["red"].pin.frequency == 10_000


def test_active_low_pins_sink_the_current(mock_factory):
    with BandLeds(PINS, active_high=False, pin_factory=mock_factory) as leds:
        assert all(d.pin.state for d in leds.devices.values())  # high = off
        leds.light("blue")
        assert not leds.devices["blue"].pin.state
        assert leds.devices["red"].pin.state and leds.devices["green"].pin.state


def test_bad_pins_give_clear_errors(mock_factory):
    with pytest.raises(LedError, match="red and green both use pin"):
        BandLeds({"red": 17, "green": "GPIO17", "blue": 22}, pin_factory=mock_factory)
    with pytest.raises(LedError, match="no pin for blue"):
        BandLeds({"red": 17, "green": 27}, pin_factory=mock_factory)
    with pytest.raises(LedError, match="unknown band.*infrared"):
        BandLeds({**PINS, "infrared": 5}, pin_factory=mock_factory)
    with pytest.raises(LedError, match=r"pins.red: expected a BCM GPIO number"):
        BandLeds({**PINS, "red": -3}, pin_factory=mock_factory)
    with pytest.raises(LedError, match="needs pwm = true"):
        BandLeds(PINS, brightness={"red": 0.5}, pin_factory=mock_factory)
    with pytest.raises(LedError, match=r"brightness.green: expected a duty cycle in \(0, 1\]"):
        BandLeds(PINS, brightness={"green": 1.5}, pwm=True, pin_factory=mock_factory)
    with pytest.raises(LedError, match="cannot drive the blue LED on pin 'GPIO99'"):
        BandLeds({**PINS, "blue": "GPIO99"}, pin_factory=mock_factory)


def test_a_busy_pin_is_reported_and_nothing_is_left_reserved(mock_factory):
    from gpiozero import LED

    other_program = LED(27, pin_factory=mock_factory)
    with pytest.raises(LedError, match="cannot drive the green LED on pin 27.*not used by another program"):
        BandLeds(PINS, pin_factory=mock_factory)
    other_program.close()
    # The red LED made before the failure was closed again: all pins are free.
    with BandLeds(PINS, pin_factory=mock_factory) as leds:
        assert leds.lit is None


def test_close_is_idempotent_and_turns_everything_off(mock_factory):
    leds = BandLeds(PINS, pin_factory=mock_factory)
    leds.light("red")
    pin = leds.devices["red"].pin
    leds.close()
    leds.close()
    assert leds.closed and leds.lit is None
    assert pin.states[-1].state is False
    with pytest.raises(LedError, match="closed"):
        leds.light("green")
    with pytest.raises(LedError, match="no LED for band 'violet'"):
        leds.light("violet")


def test_make_pin_factory():
    assert make_pin_factory("default") is None
    assert isinstance(make_pin_factory("mock"), MockFactory)
    assert make_pin_factory("mock", pwm=True).pin_class is MockPWMPin
    with pytest.raises(LedError, match="unknown pin factory 'gpio'; expected one of default, mock, lgpio"):
        make_pin_factory("gpio")
    assert set(PIN_FACTORIES) == {"default", "mock", "lgpio", "rpigpio", "pigpio", "native"}


def test_a_real_pin_factory_off_a_pi_says_what_it_needs():
    # This machine is not a Pi: NativeFactory cannot find a Pi revision.
    try:
        factory = make_pin_factory("native")
    except LedError as exc:
        assert "cannot load here" in str(exc) and 'pin_factory = "mock"' in str(exc)
        # ... and that the service's device policy would block it anyway, with the way out.
        assert "only /dev/gpiochip* is allowed" in str(exc) and 'pin_factory = "lgpio"' in str(exc)
    else:  # pragma: no cover - only on a real Pi
        factory.close()
        pytest.skip("running on a Raspberry Pi: the native factory loads")


from hypothesis import HealthCheck, given, settings  # noqa: E402
from hypothesis import strategies as st  # noqa: E402


@settings(max_examples=40, deadline=None, suppress_health_check=[HealthCheck.function_scoped_fixture])
@given(sequence=st.lists(st.sampled_from(["red", "green", "blue", None]), min_size=1, max_size=8),
       picks=st.lists(st.tuples(st.integers(0, 200), st.integers(0, 200), st.integers(-3000, 3000),
                                st.integers(-3000, 3000)), min_size=1, max_size=10))
def test_a_band_reported_alone_was_the_only_pin_lit_throughout(mock_factory, sequence, picks):
    """Safety of the log, checked against the pins' own history: whenever band_alone_between names a
    band, no other pin was high and that band's pin never dropped in the interval."""
    with BandLeds(PINS, pin_factory=mock_factory) as leds:
        for band in sequence:
            leds.light(band)
        log = leds.switch_log
        times = sorted({t for sw in log for t in (sw.begin_ns, sw.t_ns)} | {time.monotonic_ns()})
        changes = {b: [(round(t * 1e9), s) for t, s in _absolute_changes(leds.devices[b].pin)] for b in PINS}

        def pin_high(band, t_ns):
            state = False
            for t, s in changes[band]:
                if t <= t_ns:
                    state = s
            return state

        for i, j, di, dj in picks:
            a = times[i % len(times)] + di
            b = times[j % len(times)] + dj
            t0, t1 = min(a, b), max(a, b)
            if t0 < log[0].begin_ns:
                continue
            band = leds.band_alone_between(t0, t1)
            lit = leds.bands_lit_between(t0, t1)
            if band is not None:
                assert lit == {band: 1.0}
                # Check at the interval's ends and at every pin change inside it.
                probes = {t0, t1} | {t for ch in changes.values() for t, _ in ch if t0 <= t <= t1}
                for t in probes:
                    assert pin_high(band, t), (band, t)
                    assert not any(pin_high(o, t) for o in PINS if o != band), (band, t)
            # And "may have been lit" misses nothing: every pin high in the interval is reported.
            probes = {t0, t1} | {t for ch in changes.values() for t, _ in ch if t0 <= t <= t1}
            assert {o for o in PINS for t in probes if pin_high(o, t)} <= set(lit)
        mock_factory.reset()


class RecordingFactory(MockFactory):
    """A real MockFactory that remembers being closed."""

    def __init__(self, *args, **kwargs):
        super().__init__(*args, **kwargs)
        self.closed = 0

    def close(self):
        self.closed += 1
        super().close()


def test_a_factory_the_leds_own_is_closed_with_them_and_a_shared_one_is_not():
    # Regression: BandLeds.close() closed the LEDs but never the factory, so each daemon start or reload
    # leaked the gpiochip handle an LGPIOFactory opens in its constructor.
    owned = RecordingFactory()
    leds = BandLeds(PINS, pin_factory=owned, close_pin_factory=True)
    leds.light("red")
    leds.close()
    leds.close()
    assert owned.closed == 1
    shared = RecordingFactory()
    BandLeds(PINS, pin_factory=shared).close()
    assert shared.closed == 0
    # A constructor that fails closes a factory it was given to own, too.
    refused = RecordingFactory()
    with pytest.raises(LedError, match="each band needs its own pin"):
        BandLeds({"red": 17, "green": "GPIO17", "blue": 22}, pin_factory=refused, close_pin_factory=True)
    assert refused.closed == 1
