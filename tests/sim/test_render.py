"""The renderer against the trace: dots land where the optics predicts, the
halves swap sides, the binocular region and dispersion match `design`, ground
truth agrees with the trace, same seed gives the same bytes."""

from __future__ import annotations

import numpy as np
import pytest

from helpers import HALF, SMALL
from prismdepth.formats.bands import CHANNEL
from prismdepth.formats.capture import DEFAULT_TARGET
from prismdepth.optics.design import design_report, project_points
from prismdepth.sim.render import render_band
from prismdepth.sim.scene import DotBoard, Plane, Scene, Texture, calibration_scene, plane_scene


def _dark_centroid(img: np.ndarray, u0: float, v0: float, r: int) -> tuple[float, float]:
    """Centroid of a dark blob near (u0, v0): weights = local white level - intensity."""
    ui, vi = int(round(u0)), int(round(v0))
    win = img[vi - r:vi + r + 1, ui - r:ui + r + 1]
    vv, uu = np.mgrid[vi - r:vi + r + 1, ui - r:ui + r + 1]
    w = np.clip(np.percentile(win, 90) - win, 0, None)
    return float((w * uu).sum() / w.sum()), float((w * vv).sum() / w.sum())


@pytest.fixture(scope="module")
def boards(rig):
    """Noise-free dot-board renders at 900 mm, half size, every band."""
    scene = calibration_scene(DEFAULT_TARGET, 900.0)
    return {band: render_band(rig, scene, band, width=HALF[0], height=HALF[1], noise=False)
            for band in ("red", "green", "blue")}


def _dots_near_reference(z_mm: float) -> np.ndarray:
    return DotBoard(DEFAULT_TARGET, z_mm).dot_centres_mm()[13:18, 8:13].reshape(-1, 3)


@pytest.mark.parametrize("band", ["red", "green", "blue"])
@pytest.mark.parametrize("half", [-1, 1])
def test_dots_land_where_the_trace_predicts(rig, boards, band, half):
    camera = rig.pinhole(*HALF)
    img = boards[band].electrons[..., CHANNEL[band]]
    pts = _dots_near_reference(900.0)
    uv = project_points(rig, camera, pts, rig.leds[band].centre_nm, half)
    measured = 0
    for u, v in uv:
        if not np.isfinite(u) or not 8 <= u <= camera.width - 9:
            continue
        cu, cv = _dark_centroid(img, u, v, 6)
        # Sub-pixel: the dot's image is slightly asymmetric (the prism stretches
        # it towards the TIR band), which moves its centroid by ~0.1 px.
        assert abs(cu - u) < 0.25 and abs(cv - v) < 0.25, (band, half, u, v, cu, cv)
        measured += 1
    assert measured >= 15


def test_halves_swap_sides(rig):
    # A wall only on the right of the scene (X > 150 mm) is seen by the LEFT half only.
    wall = Plane(np.array([650.0, 0.0, 800.0]), np.array([0.0, 0.0, -1.0]), (1000.0, 3000.0),
                 Texture.parse("uniform:0.8"))
    frame = render_band(rig, Scene("right-wall", (wall,)), "green", width=SMALL[0], height=SMALL[1], noise=False)
    g = frame.electrons[..., 1]
    w = SMALL[0]
    left, right = g[:, : w // 2].mean(), g[:, w // 2:].mean()
    assert left > 100.0
    assert right < 1e-3 * left
    x = frame.truth_xyz_mm[..., 0]
    assert np.nanmin(x[:, : w // 2]) >= 150.0
    assert np.all(np.isnan(x[:, w // 2:]))


def test_binocular_region_matches_design(rig):
    z = 800.0
    frame = render_band(rig, plane_scene(z, "uniform:0.8"), "green", width=SMALL[0], height=SMALL[1], noise=False)
    rep = design_report(rig, (z,), width=SMALL[0], height=SMALL[1])
    green = next(b for b in rep.bands if b.band == "green")
    lo, hi = green.binocular_x_mm[0]
    row = frame.truth_xyz_mm[SMALL[1] // 2 - 1: SMALL[1] // 2 + 1, :, 0]  # the rows either side of cy
    w = SMALL[0]
    left, right = row[:, : w // 2], row[:, w // 2:]
    seen_lo = max(np.nanmin(left), np.nanmin(right))
    seen_hi = min(np.nanmax(left), np.nanmax(right))
    mm_per_px = z / rig.pinhole(*SMALL).fx_px
    assert seen_lo == pytest.approx(lo, abs=2 * mm_per_px)
    assert seen_hi == pytest.approx(hi, abs=2 * mm_per_px)
    # And the columns design names are the ones that see it.
    lc = green.left_columns[0]
    cols = np.flatnonzero((left[0] >= lo) & (left[0] <= hi))
    assert cols.min() == pytest.approx(lc[0], abs=1.5) and cols.max() == pytest.approx(lc[1], abs=1.5)


def test_bands_differ_by_the_dispersion_design_predicts(rig, boards):
    camera = rig.pinhole(*HALF)
    rep = design_report(rig, (900.0,), width=HALF[0], height=HALF[1])
    predicted_left, predicted_right = rep.dispersion_red_blue_px
    assert abs(predicted_left) > 3.0  # N-BK7 disperses red and blue by pixels, not fractions
    for half, predicted in ((-1, predicted_left), (1, predicted_right)):
        centres = {}
        for band in ("red", "blue"):
            uv = project_points(rig, camera, np.array([[20.0, 20.0, 900.0]]), rig.leds[band].centre_nm, half)[0]
            centres[band] = _dark_centroid(boards[band].electrons[..., CHANNEL[band]], uv[0], uv[1], 6)
        measured = centres["red"][0] - centres["blue"][0]
        assert measured == pytest.approx(predicted, abs=0.3)


def test_ground_truth_agrees_with_the_trace(rig, boards, rng):
    camera = rig.pinhole(*HALF)
    truth = boards["green"].truth_xyz_mm
    lam = rig.leds["green"].centre_nm
    for half, cols in ((-1, slice(0, HALF[0] // 2)), (1, slice(HALF[0] // 2, HALF[0]))):
        sub = truth[:, cols]
        seen = np.isfinite(sub[..., 2])
        # Leave out the 10 columns next to the TIR band, where project_points'
        # Newton steps can fall into the band (the map is steepest there).
        near_band = np.zeros_like(seen)
        c_edge = np.flatnonzero(seen.any(axis=0))
        if half < 0:
            near_band[:, c_edge.max() - 9:] = True
        else:
            near_band[:, : c_edge.min() + 10] = True
        vs, us = np.nonzero(seen & ~near_band)
        pick = rng.choice(vs.size, 40, replace=False)
        pts = sub[vs[pick], us[pick]].astype(np.float64)
        uv = project_points(rig, camera, pts, lam, half)
        expected_u = us[pick] + (0 if half < 0 else HALF[0] // 2)
        # float32 storage of the truth limits the agreement to ~1e-3 px.
        np.testing.assert_allclose(uv[:, 0], expected_u, atol=2e-3)
        np.testing.assert_allclose(uv[:, 1], vs[pick], atol=2e-3)


def test_tir_band_and_board_edge_are_dark(rig, boards):
    rep = design_report(rig, (900.0,), width=HALF[0], height=HALF[1])
    green = next(b for b in rep.bands if b.band == "green")
    c0, c1 = green.tir_columns
    g = boards["green"].electrons[..., 1]
    band = g[:, int(np.ceil(c0)) + 2: int(c1) - 2]
    assert band.max() < 1e-6
    assert np.all(np.isnan(boards["green"].truth_xyz_mm[:, int(np.ceil(c0)) + 2: int(c1) - 2]))


def test_the_lit_band_dominates_its_channel(rig, boards):
    for band, ch in CHANNEL.items():
        means = boards[band].electrons.reshape(-1, 3).mean(axis=0)
        others = [means[c] for c in range(3) if c != ch]
        assert means[ch] > 3 * max(others), (band, means)


def test_same_seed_same_bytes(rig):
    scene = calibration_scene(DEFAULT_TARGET, 700.0)
    a = render_band(rig, scene, "red", width=SMALL[0], height=SMALL[1], seed=5)
    b = render_band(rig, scene, "red", width=SMALL[0], height=SMALL[1], seed=5)
    c = render_band(rig, scene, "red", width=SMALL[0], height=SMALL[1], seed=6)
    assert a.image.tobytes() == b.image.tobytes()
    assert a.image.tobytes() != c.image.tobytes()
    np.testing.assert_array_equal(a.truth_xyz_mm, c.truth_xyz_mm)


def test_sensor_noise_has_the_physical_size(rig):
    # On a uniform plane, the frame-to-frame difference of two seeds has variance
    # 2 * (signal_e + read_noise^2) in electrons, shot noise being Poisson.
    scene = plane_scene(700.0, "uniform:0.7")
    from dataclasses import replace
    r16 = replace(rig, sensor=replace(rig.sensor, output_bits=16, psf_sigma_px=0.0))
    a = render_band(r16, scene, "green", width=SMALL[0], height=SMALL[1], seed=1)
    b = render_band(r16, scene, "green", width=SMALL[0], height=SMALL[1], seed=2)
    e_per_code = r16.sensor.full_well_e / r16.sensor.max_dn / 64.0  # 10-bit value in the top of 16 bits
    mean_e = a.electrons[..., 1]
    sel = mean_e > 500
    diff_e = (a.image[..., 1].astype(float) - b.image[..., 1].astype(float))[sel] * e_per_code
    expected = 2 * (mean_e[sel] + r16.sensor.read_noise_e**2)
    # Quantisation adds step^2/6 for the difference of two frames.
    step_e = r16.sensor.full_well_e / r16.sensor.max_dn
    ratio = np.mean(diff_e**2) / np.mean(expected + step_e**2 / 6)
    assert ratio == pytest.approx(1.0, abs=0.1)


def test_bayer_mosaic_path(rig):
    from dataclasses import replace
    bayer = replace(rig, sensor=replace(rig.sensor, bayer=True))
    frame = render_band(bayer, calibration_scene(DEFAULT_TARGET, 800.0), "red", width=SMALL[0], height=SMALL[1])
    assert frame.image.shape == (SMALL[1], SMALL[0], 3) and frame.image.dtype == np.uint8
    means = frame.image.reshape(-1, 3).mean(axis=0)
    # Under the red LED only the red photosites get much light; demosaicing
    # cannot invent green or blue detail.
    assert means[0] > 4 * means[1] and means[0] > 4 * means[2]
