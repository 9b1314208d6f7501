"""Angle-per-pixel triangulation (paper 003): the circular form is a centred pinhole, the linear one is not."""

import numpy as np
import pytest

from prismdepth.baselines.angle_per_pixel import AngleModel, fit_angle_model, triangulate, view_angle
from prismdepth.errors import CalibrationError

F_PX = 600.0
SPAN = (0.0, 799.0)  # a camera 800 px wide, principal point in the middle
VA = 2 * np.arctan(399.5 / F_PX)


def _pinhole_angle(u):
    # Angle of column u from the left edge ray of a centred pinhole.
    return np.arctan((u - 399.5) / F_PX) + 0.5 * VA


def test_circular_is_exactly_a_centred_pinhole():
    u = np.linspace(0, 799, 57)
    np.testing.assert_allclose(view_angle(u, SPAN, VA, "circular"), _pinhole_angle(u), atol=1e-12)


def test_linear_is_right_at_the_ends_and_the_middle_only():
    u = np.array([0.0, 399.5, 799.0])
    np.testing.assert_allclose(view_angle(u, SPAN, VA, "linear"), _pinhole_angle(u), atol=1e-12)
    off = view_angle(np.array([200.0]), SPAN, VA, "linear") - _pinhole_angle(np.array([200.0]))
    assert abs(off[0]) > 1e-3  # ~0.1 degree: what paper 003's circular form corrects


def test_triangulation_recovers_points_of_two_pinholes():
    # Two centred pinholes on the X axis, 100 mm apart, both looking along +Z:
    # the edge ray of each is at angle (90 deg + VA/2) to the +X axis, and the
    # angle decreases with u, so VA enters negative.
    e = np.pi / 2 + VA / 2
    model = AngleModel("green", "circular", SPAN, SPAN, (e, -VA, e, -VA, 100.0, 0.0), (299.5, F_PX), 0.0)
    pts = np.array([[10.0, -30.0, 700.0], [-80.0, 40.0, 1100.0], [140.0, 0.0, 900.0]])
    u_l = 399.5 + F_PX * pts[:, 0] / pts[:, 2]
    u_r = 399.5 + F_PX * (pts[:, 0] - 100.0) / pts[:, 2]
    v = 299.5 + F_PX * pts[:, 1] / pts[:, 2]
    np.testing.assert_allclose(triangulate(model, u_l, v, u_r), pts, rtol=1e-9, atol=1e-9)
    linear = AngleModel("green", "linear", SPAN, SPAN, model.params, model.row, 0.0)
    z_lin = triangulate(linear, u_l, v, u_r)[:, 2]
    assert np.max(np.abs(z_lin - pts[:, 2]) / pts[:, 2]) > 0.01


def test_unknown_variant_is_a_clear_error():
    with pytest.raises(ValueError, match="linear"):
        view_angle(np.zeros(1), SPAN, VA, "fisheye")


def test_fit_on_the_rig_calibration(small_calibration):
    t = small_calibration.tables
    samples = t.samples["green"]
    from prismdepth.calib.dots import find_split
    from prismdepth.formats.bands import band_channel
    from prismdepth.formats.capture import read_capture_set

    cs = read_capture_set(small_calibration.captures)
    img = cs.load_image(cs.calibration_frames(band="green")[0])
    first, last, _ = find_split(band_channel(img, "green"))
    fits = {v: fit_angle_model(samples, t.target, (first, last), img.shape[1], v) for v in ("linear", "circular")}
    for v, m in fits.items():
        s = samples.sparse(t.target)
        z = triangulate(m, s[:, 5], s[:, 6], s[:, 7])[:, 2]
        rms = np.sqrt(np.mean(((z - s[:, 2]) / s[:, 2]) ** 2))
        assert rms == pytest.approx(m.fit_rms_rel, rel=1e-6)
        # Measured: each view's own angle fit misses the dots by ~0.66 degree
        # RMS (rows curve, the prism's refraction is not a pinhole's), more
        # than the ~0.5 degree at which the two virtual views' rays meet: the
        # analytic triangulation cannot resolve depth on this rig (README).
        assert min(m.view_misfit_deg) > 0.1, (v, m.view_misfit_deg)
        assert rms > 0.05, (v, rms)
        # The baseline is the distance between the two views' centres, not a
        # fit to Z: a least-squares fit in |dZ|/Z collapsed to C ~ 0 (every Z
        # ~ 2 mm). The virtual views are millimetres apart, not microns.
        assert abs(m.params[4]) > 1.0, (v, m.params)
        assert np.median(z[np.isfinite(z)]) > 100.0, (v, np.median(z))


def test_too_few_dots(small_calibration):
    from dataclasses import replace

    s = small_calibration.tables.samples["green"]
    few = replace(s, left=np.full_like(s.left, np.nan))
    with pytest.raises(CalibrationError, match="need at least 20"):
        fit_angle_model(few, small_calibration.tables.target, (400, 420), 820)
