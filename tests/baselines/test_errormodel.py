"""Paper 001's error model: order by leave-one-distance-out, slope 1 outside, JSON round trip."""

import numpy as np
import pytest

from prismdepth.baselines.errormodel import board_pairs, fit_error_model, load_error_model, save_error_model
from prismdepth.errors import ErrorModelError

Z = np.arange(600.0, 1201.0, 100.0)


def _measured(rng, bias):
    return [bias(z) + rng.normal(0, 0.003 * z, 400) for z in Z]


def test_a_biased_method_gets_a_correction_that_helps_held_out_distances(rng):
    # A stereo pair whose baseline is 3 % off, plus a curvature: Z_meas = 1.03 Z + 2e-5 (Z - 900)^2.
    pts = _measured(rng, lambda z: 1.03 * z + 2e-5 * (z - 900) ** 2)
    m = fit_error_model(Z, pts, "test")
    assert m.order >= 1
    assert m.cv_rms_rel[m.order] < 0.5 * m.cv_rms_rel[0]
    for row in m.loo:
        assert row["rms_rel_after"] < row["rms_rel_before"]
    corrected = np.concatenate([m.apply(p) for p in pts])
    assert np.sqrt(np.mean(((corrected - np.repeat(Z, 400)) / np.repeat(Z, 400)) ** 2)) < 0.005


def test_an_unbiased_method_keeps_order_0(rng):
    m = fit_error_model(Z, _measured(rng, lambda z: z), "test")
    assert m.order == 0
    z = np.array([500.0, 900.0])
    np.testing.assert_array_equal(m.apply(z), z)


def test_outside_the_fitted_range_the_correction_continues_with_slope_1(rng):
    m = fit_error_model(Z, _measured(rng, lambda z: 1.05 * z), "test")
    hi = m.apply(np.array([m.z_hi_mm]))[0]
    assert m.apply(np.array([m.z_hi_mm + 100.0]))[0] == pytest.approx(hi + 100.0)


def test_points_move_along_their_rays(rng):
    m = fit_error_model(Z, _measured(rng, lambda z: 1.05 * z), "test")
    xyz = np.array([[10.0, -20.0, 945.0]])
    out = m.correct_points(xyz)
    assert out[0, 2] == pytest.approx(m.apply(np.array([945.0]))[0])
    np.testing.assert_allclose(out[0] / out[0, 2], xyz[0] / xyz[0, 2])


def test_round_trip_and_bad_files(rng, tmp_path):
    m = fit_error_model(Z, _measured(rng, lambda z: 1.02 * z), "virtual-stereo-sgbm")
    save_error_model(tmp_path / "em.json", m)
    back = load_error_model(tmp_path / "em.json")
    np.testing.assert_allclose(back.apply(Z), m.apply(Z))
    assert back.method == "virtual-stereo-sgbm" and back.order == m.order
    (tmp_path / "bad.json").write_text('{"format": "something/else"}')
    with pytest.raises(ErrorModelError, match="expected format"):
        load_error_model(tmp_path / "bad.json")
    with pytest.raises(ErrorModelError, match="cannot read"):
        load_error_model(tmp_path / "missing.json")


def test_too_few_distances_is_a_clear_error(rng):
    with pytest.raises(ErrorModelError, match="need 3 or more"):
        fit_error_model([600.0, 900.0], [np.full(10, 600.0), np.full(10, 900.0)])


def test_board_pairs_drops_gross_mismatches():
    z = board_pairs(900.0, np.array([890.0, 905.0, 2500.0, np.nan, 400.0]))
    np.testing.assert_array_equal(z, [890.0, 905.0])
