"""The matcher: rectification from the tables, the row search against its numpy twin, end to end."""

from __future__ import annotations

from dataclasses import replace

import cv2
import numpy as np
import pytest

from prismdepth.depth._threads import release_scratch, scratch
from prismdepth.depth.corr import integrals, inv_norms
from prismdepth.depth.match import (
    MATCH_AMBIGUOUS,
    MATCH_FLAT,
    MATCH_LOW_SCORE,
    MATCH_OK,
    MATCH_OUT_OF_RANGE,
    REFINE_TOLERANCE_PX,
    frame_matches,
    row_search,
    row_spans,
    search_params,
)
from prismdepth.depth.params import DepthParams
from prismdepth.depth.rectify import build_rectification, flatten_illumination
from reference import frame_matches_reference, row_search_numpy, row_spans_reference

#: A small search: 9 x 9 patches, 3 px of margin, the second parabola, no larger refinement patch.
PARAMS = search_params(DepthParams(patch_radius_px=4, margin_px=3.0, refine_px=0.5, refine_radius_px=4))
#: The same with a 19 x 19 refinement patch.
REFINED = PARAMS._replace(refine_radius_px=9)


def _texture(rng, shape, sigma=1.2):
    return cv2.GaussianBlur(rng.random(shape), (0, 0), sigma).astype(np.float32)


def _shifted(img, shift_px):
    """``img`` moved right by ``shift_px`` px along its rows: a Fourier phase shift, exact for smooth texture.

    The rows wrap around; the tests keep their patches away from the ends.
    """
    f = np.fft.rfft(img.astype(np.float64), axis=1)
    k = np.fft.rfftfreq(img.shape[1])
    return np.fft.irfft(f * np.exp(-2j * np.pi * k * shift_px), n=img.shape[1], axis=1).astype(np.float32)


@pytest.mark.parametrize("shift_px", [3.0, 3.3, 4.5, 5.8])
def test_row_search_finds_a_sub_pixel_shift_and_matches_its_numpy_twin(rng, shift_px):
    src = _texture(rng, (60, 90))
    dst = _shifted(src, shift_px)
    pts = np.array([[x, y] for y in range(12, 48, 7) for x in range(20, 60, 9)], dtype=np.int64)
    ranges = np.column_stack([pts[:, 0] + 1.0, pts[:, 0] + 8.0])
    x, score, reason, curv = row_search(src, integrals(src), dst, integrals(dst), pts, ranges, PARAMS)
    assert np.all(reason == MATCH_OK)
    # Linear blends between columns err most half-way between them (up to ~0.06 px at +0.5 on this texture)
    err = np.abs(x - pts[:, 0] - shift_px)
    assert np.max(err) < 0.1 and np.median(err) < 0.03, err
    assert np.all(score > 0.95) and np.all(curv < 0)
    x2, score2, reason2, curv2 = row_search_numpy(src, dst, pts, ranges, PARAMS)
    np.testing.assert_array_equal(reason, reason2)
    np.testing.assert_allclose(x, x2, atol=2e-4)
    np.testing.assert_allclose(score, score2, atol=2e-5)
    np.testing.assert_allclose(curv, curv2, atol=1e-4)


def test_row_search_takes_spans_longer_than_one_simd_block(rng):
    # 60 candidates: two blocks of correlations
    src = _texture(rng, (40, 160))
    dst = _shifted(src, 37.4)
    pts = np.array([[x, 20] for x in range(30, 80, 7)], dtype=np.int64)
    ranges = np.column_stack([pts[:, 0] + 5.0, pts[:, 0] + 58.0])
    x, score, reason, _ = row_search(src, integrals(src), dst, integrals(dst), pts, ranges, PARAMS)
    x2, score2, reason2, _ = row_search_numpy(src, dst, pts, ranges, PARAMS)
    np.testing.assert_array_equal(reason, reason2)
    assert np.all(reason == MATCH_OK)
    np.testing.assert_allclose(x, x2, atol=2e-4)
    np.testing.assert_allclose(x - pts[:, 0], 37.4, atol=0.1)


def test_row_search_rejects_as_its_twin_does(rng):
    src = _texture(rng, (60, 120))
    dst = _shifted(src, 4.2)
    src[10:30, 10:30] = 0.25  # flat source patches
    # periodic texture with a 5 px period: two equal peaks inside the span
    period = np.sin(2 * np.pi * np.arange(120) / 5.0)[None, :] * np.ones((60, 1))
    src[35:55, 60:110] = period[35:55, 60:110].astype(np.float32)
    dst[35:55, 60:110] = period[35:55, 64:114].astype(np.float32)
    pts = np.array([[20, 20],  # flat
                    [80, 45],  # ambiguous
                    [50, 20],  # the true shift (4.2) beyond a span that ends at +2: out of range
                    [50, 40]], dtype=np.int64)
    ranges = np.array([[21.0, 28.0], [81.0, 92.0], [49.0, 52.0], [51.0, 58.0]])
    noisy = dst.copy()
    noisy[30:50, 40:70] = _texture(rng, (20, 30))  # unrelated texture: a low score
    got = row_search(src, integrals(src), noisy, integrals(noisy), pts, ranges, PARAMS)[2]
    want = row_search_numpy(src, noisy, pts, ranges, PARAMS)[2]
    np.testing.assert_array_equal(got, want)
    assert got[0] == MATCH_FLAT
    assert got[1] == MATCH_AMBIGUOUS
    assert got[2] == MATCH_OUT_OF_RANGE
    assert got[3] == MATCH_LOW_SCORE


@pytest.mark.parametrize("shift_px", [3.3, 4.5, 5.8])
def test_a_larger_refinement_patch_matches_its_twin_and_averages_the_noise(rng, shift_px):
    src = _texture(rng, (70, 110))
    clean = _shifted(src, shift_px)
    dst = clean + rng.normal(0.0, 0.02, clean.shape).astype(np.float32)  # ~ 1/4 of the texture's spread
    pts = np.array([[x, y] for y in range(14, 56, 5) for x in range(16, 80, 6)], dtype=np.int64)
    ranges = np.column_stack([pts[:, 0] + 1.0, pts[:, 0] + 8.0])
    small = row_search(src, integrals(src), dst, integrals(dst), pts, ranges, PARAMS)
    big = row_search(src, integrals(src), dst, integrals(dst), pts, ranges, REFINED)
    twin = row_search_numpy(src, dst, pts, ranges, REFINED)
    np.testing.assert_array_equal(big[2], twin[2])
    ok = big[2] == MATCH_OK
    assert ok.mean() > 0.9
    # float32 sums of 361 products against float64 ones: the two may stop their re-centring one step apart
    # where a step is within rounding of REFINE_TOLERANCE_PX, hence that tolerance
    np.testing.assert_allclose(big[0][ok], twin[0][ok], atol=REFINE_TOLERANCE_PX)
    assert np.median(np.abs(big[0][ok] - twin[0][ok])) < 1e-3
    np.testing.assert_allclose(big[1], twin[1], atol=2e-5)
    # The search and its scores are the same; only the refinement's patch differs
    np.testing.assert_array_equal(big[2], small[2])
    np.testing.assert_array_equal(big[3], small[3])
    np.testing.assert_array_equal(big[1], small[1])
    both = ok & (small[2] == MATCH_OK)
    err_small = np.abs(small[0][both] - pts[both, 0] - shift_px)
    err_big = np.abs(big[0][both] - pts[both, 0] - shift_px)
    # 19 x 19 instead of 9 x 9 pixels: about half the noise's error
    assert np.median(err_big) < 0.7 * np.median(err_small), (np.median(err_big), np.median(err_small))


def test_where_the_larger_patch_does_not_fit_the_search_patch_refines(rng):
    src = _texture(rng, (40, 90))
    dst = _shifted(src, 3.6)
    # y = 6: a radius-9 patch leaves the image; the radius-4 one fits
    pts = np.array([[30, 6], [45, 6], [30, 20], [45, 20]], dtype=np.int64)
    ranges = np.column_stack([pts[:, 0] + 1.0, pts[:, 0] + 8.0])
    small = row_search(src, integrals(src), dst, integrals(dst), pts, ranges, PARAMS)
    big = row_search(src, integrals(src), dst, integrals(dst), pts, ranges, REFINED)
    twin = row_search_numpy(src, dst, pts, ranges, REFINED)
    assert np.all(big[2] == MATCH_OK)
    np.testing.assert_array_equal(big[0][:2], small[0][:2])  # the edge: as without the larger patch
    np.testing.assert_array_equal(big[1][:2], small[1][:2])
    assert not np.array_equal(big[0][2:], small[0][2:])  # inside: the larger patch placed them
    np.testing.assert_allclose(big[0], twin[0], atol=REFINE_TOLERANCE_PX)
    with pytest.raises(ValueError, match=r"refine_radius_px in \[1, 15\], got 16"):
        row_search(src, integrals(src), dst, integrals(dst), pts, ranges, PARAMS._replace(refine_radius_px=16))
    with pytest.raises(ValueError, match=r"refine_radius_px must be in \[1, 15\] px, got 0"):
        DepthParams(refine_radius_px=0)


def test_flatten_illumination_cancels_a_smooth_gain(rng):
    img = 0.5 + _texture(rng, (200, 150))
    yy, xx = np.mgrid[0:200, 0:150].astype(np.float32)
    gain = 1.0 - 0.4 * ((xx - 20) ** 2 + (yy - 150) ** 2) / 250.0**2  # vignetting-like: 1 .. 0.6 at the far corner
    flat = flatten_illumination(img, 16)
    dimmed = flatten_illumination((img * gain).astype(np.float32), 16)
    inner = (slice(30, 170), slice(30, 120))  # away from the borders, where the reduced image is extrapolated
    np.testing.assert_allclose(dimmed[inner], flat[inner], rtol=0.02)
    assert abs(float(np.median(flat[inner])) - 1.0) < 0.05  # the local mean divided out
    # in place, as rectified_halves uses it; a dark region is not divided by ~0
    img[:, :20] = 0.0
    out = flatten_illumination(img, 16, out=img)
    assert out is img and np.all(np.isfinite(img)) and np.all(img[:, :20] == 0.0)
    for bad in (0, 12):
        with pytest.raises(ValueError, match="power of two"):
            flatten_illumination(img, bad)
    with pytest.raises(ValueError, match="illumination_block_px must be 0 .off. or a power of two"):
        DepthParams(illumination_block_px=12)


def test_a_brightness_ratio_drifting_across_the_patch_biases_the_search_unless_flattened(rng):
    # Weak texture on a bright background, and the right half 30 % brighter on one side than the
    # other: ZNCC cancels a gain per patch, not one that changes across it.
    src = (1.0 + 0.2 * _texture(rng, (90, 400), sigma=2.0)).astype(np.float32)
    shift_px = 4.3
    ramp = np.linspace(0.85, 1.15, 400, dtype=np.float32)[None, :]
    dst = _shifted(src, shift_px) * ramp
    pts = np.array([[x, y] for y in range(25, 66, 8) for x in range(60, 330, 15)], dtype=np.int64)
    ranges = np.column_stack([pts[:, 0] + 1.0, pts[:, 0] + 8.0])

    def err(a, b):
        search = PARAMS._replace(refine_radius_px=12)
        x, _s, reason, _c = row_search(a, integrals(a), b, integrals(b), pts, ranges, search)
        ok = reason == MATCH_OK
        return ok.mean(), float(np.median(np.abs(x[ok] - pts[ok, 0] - shift_px)))

    ok_raw, raw = err(src, dst.astype(np.float32))
    ok_flat, flat = err(flatten_illumination(src, 16), flatten_illumination(dst.astype(np.float32), 16))
    assert ok_raw > 0.9 and ok_flat >= ok_raw
    assert raw > 0.05 and flat < 0.2 * raw, (flat, raw)  # 0.11 against 0.007 px when written


def test_row_search_checks_its_inputs(rng):
    img = _texture(rng, (30, 40))
    ii = integrals(img)
    with pytest.raises(ValueError, match="shape"):
        row_search(img, ii, img, ii[:, :-1], np.zeros((1, 2), np.int64), np.zeros((1, 2)), PARAMS)
    with pytest.raises(ValueError, match=r"\(N, 2\)"):
        row_search(img, ii, img, ii, np.zeros((2, 2), np.int64), np.zeros((1, 2)), PARAMS)
    # Regression: the row search's candidates are 1 px apart; past 0.5 px the refinement's samples leave the
    # correlations it has computed (cw[-1], cw[n_cand]: nothing checks those reads). A SearchParams made by
    # hand skips DepthParams' check, so the search makes its own.
    with pytest.raises(ValueError, match=r"refine_px.*\[0, 0.5\].*got 1.0"):
        row_search(img, ii, img, ii, np.zeros((1, 2), np.int64), np.zeros((1, 2)), PARAMS._replace(refine_px=1.0))
    with pytest.raises(TypeError, match="needs a SearchParams"):
        row_search(img, ii, img, ii, np.zeros((1, 2), np.int64), np.zeros((1, 2)), tuple(PARAMS))
    # Norms computed by the caller must be those of dst's windows, in the kernel's layout.
    with pytest.raises(ValueError, match=r"dst_inv must be inv_norms\(\).*float32 of shape \(30, 40\).*float64"):
        row_search(img, ii, img, ii, np.zeros((1, 2), np.int64), np.zeros((1, 2)), PARAMS,
                   dst_inv=np.zeros((30, 40)))


def test_row_search_with_the_callers_norms_matches_its_own(rng):
    src = _texture(rng, (60, 120))
    dst = np.roll(src, 3, axis=1)
    pts = np.column_stack([rng.integers(20, 90, 40), rng.integers(8, 52, 40)]).astype(np.int64)
    ranges = np.column_stack([pts[:, 0] + 1.0, pts[:, 0] + 5.0])
    own = row_search(src, integrals(src), dst, integrals(dst), pts, ranges, PARAMS)
    given = row_search(src, integrals(src), dst, integrals(dst), pts, ranges, PARAMS,
                       dst_inv=inv_norms(integrals(dst), PARAMS.radius_px))
    assert (own[2] == MATCH_OK).sum() > 20
    for a, b in zip(own, given):
        np.testing.assert_array_equal(a, b)
    # ... and they are the norms it uses: zero norms (every window flat) leave no match.
    none = row_search(src, integrals(src), dst, integrals(dst), pts, ranges, PARAMS,
                      dst_inv=np.zeros(dst.shape, np.float32))
    assert not (none[2] == MATCH_OK).any()


def test_rectification_puts_the_calibrated_curves_on_rows(small_calibration):
    t = small_calibration.tables.bands["green"]
    rect = build_rectification(t, (616, 820), radius_px=6, margin_px=6.0)
    # The calibrated matches lie on their rectified rows to a small fraction of a pixel ...
    assert rect.row_error_px["p50"] < 0.05 and rect.row_error_px["p99"] < 0.3, rect.row_error_px
    # ... the search spans are monotonic in distance and the size of the curves (a few px) ...
    s = rect.s_px[:, rect.mask]
    assert rect.mask.sum() > 1000
    steps = np.diff(s, axis=0)
    assert np.all(steps > 0) or np.all(steps < 0)
    assert 1.0 < np.median(np.abs(s[-1] - s[0])) < 30.0
    # ... and the rectified left half keeps the frame's scale at its centre.
    h, w = rect.shape
    uv = rect.to_frame(np.array([w / 2, w / 2 + 10.0]), np.array([h / 2, h / 2 + 10.0]))
    step = np.hypot(*(uv[1] - uv[0]))
    assert step == pytest.approx(np.hypot(10, 10), rel=0.1)


@pytest.mark.parametrize("cell_px", [5, 7, 16])
def test_points_are_selected_as_if_the_whole_half_were_scored(small_calibration, cell_px):
    # select_row_candidates scores the mask's bounding box only (with a halo), cut on the half's own cell
    # grid: the same points, in the same order, as scoring and tiling the whole rectified half.
    from prismdepth.depth.candidates import _banded_texture_score, select_points, select_row_candidates

    t = small_calibration.tables.bands["green"]
    rect = build_rectification(t, (616, 820), radius_px=6, margin_px=6.0)
    y0, y1, x0, x1 = rect.mask_box
    assert rect.mask[y0:y1, x0:x1].sum() == rect.mask.sum() and (y1 - y0) * (x1 - x0) < rect.mask.size
    assert x0 % cell_px or y0 % cell_px or cell_px == 16  # the box starts inside a cell: the alignment matters
    left = _texture(np.random.default_rng(cell_px), rect.shape, 1.0) + 0.2
    params = DepthParams(cell_px=cell_px)
    whole = select_points(_banded_texture_score(left, 6, None), rect.mask, cell_px, params.min_score)
    got = select_row_candidates(rect, left, params)
    assert len(got) > 50
    np.testing.assert_array_equal(got, whole)
    assert got.dtype == np.int64


def test_the_spans_and_the_matches_in_the_frame_agree_with_their_twins(small_calibration):
    t = small_calibration.tables.bands["green"]
    shape = (616, 820)
    rect = build_rectification(t, shape, radius_px=6, margin_px=6.0)
    rng = np.random.default_rng(7)
    ys, xs = np.nonzero(rect.mask)
    pick = rng.choice(ys.size, 400, replace=False)
    xy = np.column_stack([xs[pick], ys[pick]]).astype(np.int64)
    xy[:5] = [[0, 0], [1, 2], [rect.shape[1] - 1, 0], [3, rect.shape[0] - 1], [2, 2]]  # unmasked: NaN offsets
    s_k, spans = row_spans(rect, xy)
    s_ref, spans_ref = row_spans_reference(rect, xy)
    np.testing.assert_array_equal(s_k, s_ref)
    np.testing.assert_array_equal(spans, spans_ref)
    assert np.isnan(spans[:5]).any() and np.isfinite(spans[5:]).all()
    # Matches anywhere along the span and beyond it either way, and none (NaN)
    frac = rng.uniform(-0.3, 1.3, xy.shape[0])
    x_match = spans[:, 0] + frac * (spans[:, 1] - spans[:, 0])
    x_match[5:25] = np.nan
    epi = np.asarray(t.epi, dtype=np.float64)
    got = frame_matches(rect, xy, x_match, s_k, epi, t.grid)
    want = frame_matches_reference(rect, xy, x_match, s_k, epi, t.grid)
    for a, b in zip(got, want):
        np.testing.assert_allclose(a, b, rtol=0, atol=1e-9)
    pts_uv, t_par, match_uv = got
    inside = (frac >= 0) & (frac <= 1) & np.isfinite(x_match)
    inside[:5] = False
    assert np.isfinite(t_par[inside]).all() and np.isnan(t_par[~inside & np.isfinite(x_match)]).all()
    assert np.isfinite(match_uv[inside]).all()
    with pytest.raises(ValueError, match="outside the"):
        row_spans(rect, np.array([[rect.shape[1], 0]]))


def test_rectification_refuses_tables_without_curves(small_calibration):
    t = small_calibration.tables.bands["green"]
    empty = replace(t, epi=np.full_like(np.asarray(t.epi), np.nan))
    with pytest.raises(ValueError, match="grid nodes calibrated at every distance.*recalibrate"):
        build_rectification(empty, (616, 820), radius_px=6, margin_px=6.0)


def test_rectification_refuses_a_search_longer_than_the_kernel_takes(small_calibration):
    t = small_calibration.tables.bands["green"]
    with pytest.raises(ValueError, match=r"searches at most 128 columns.*smaller \[depth\] margin_px"):
        build_rectification(t, (616, 820), radius_px=6, margin_px=70.0)


def test_scratch_buffers_are_reused_per_thread_and_grow_to_the_largest_shape():
    import threading

    release_scratch()
    a = scratch("t", (4, 5), np.float32)
    b = scratch("t", (3, 5), np.float32)  # smaller: the same block
    assert np.shares_memory(a, b)
    c = scratch("t", (6, 5), np.float32)  # larger: a new block, kept from now on
    assert not np.shares_memory(a, c) and np.shares_memory(c, scratch("t", (4, 5), np.float32))
    assert not np.shares_memory(c, scratch("t", (4, 5), np.float64))  # per dtype
    other = []
    th = threading.Thread(target=lambda: other.append(scratch("t", (4, 5), np.float32)))
    th.start()
    th.join()
    assert not np.shares_memory(other[0], c)  # per thread
    release_scratch()
    assert not np.shares_memory(scratch("t", (4, 5), np.float32), c)


def test_a_saturated_region_far_from_the_integrals_origin_is_flat(rng):
    # Regression: the dst norms' flat test was absolute (variance <= 1e-12 per pixel) while the float64
    # integral images of a bright window this size lose ~1e-10 of a box's variance to cancellation. A
    # saturated (flat) dst patch near the far corner then got 1 / norm ~ 6e4 instead of 0, and the search
    # over it reported ZNCCs up to 7.6 and accepted one as a match; the numpy twin found nothing.
    h, w = 1100, 1200
    src = (0.9 + 0.05 * _texture(rng, (h, w))).astype(np.float32)
    dst = np.roll(src, 4, axis=1)
    dst[1040:1095, 1080:1190] = 0.95  # saturated: every candidate below is flat
    params = search_params(DepthParams(margin_px=3.0, refine_radius_px=6))
    assert not inv_norms(integrals(dst), params.radius_px)[1050:1085, 1090:1180].any()
    pts = np.array([[x, 1070] for x in range(1100, 1150, 5)], dtype=np.int64)
    ranges = np.column_stack([pts[:, 0] + 1.0, pts[:, 0] + 8.0])
    _, score, reason, _ = row_search(src, integrals(src), dst, integrals(dst), pts, ranges, params)
    _, score2, reason2, _ = row_search_numpy(src, dst, pts, ranges, params)
    np.testing.assert_array_equal(reason, reason2)
    assert np.all(reason == MATCH_OUT_OF_RANGE)  # an all-zero profile: its best is its first sample
    np.testing.assert_allclose(score, score2, atol=1e-6)


@pytest.mark.parametrize("margin_px", [0.0, 1.0])
def test_a_search_too_short_for_a_peak_is_out_of_range_in_both_twins(rng, margin_px):
    # Regression: a range within one pixel leaves 0 (margin 0) or 2 (margin 1: the reverse search's default)
    # candidates. The kernel called that MATCH_NAN ("NaN or a zero-length curve"); its twin said
    # MATCH_OUT_OF_RANGE for 2 and crashed (argmax of nothing) for 0. With fewer than 3 candidates any
    # best sample is at an end of the search: out of range.
    src = _texture(rng, (40, 60))
    dst = _shifted(src, 3.0)
    pts = np.array([[30, 20]], dtype=np.int64)
    ranges = np.array([[33.2, 33.7]])
    params = PARAMS._replace(margin_px=margin_px)
    got = row_search(src, integrals(src), dst, integrals(dst), pts, ranges, params)[2]
    want = row_search_numpy(src, dst, pts, ranges, params)[2]
    assert got[0] == want[0] == MATCH_OUT_OF_RANGE


def test_integrals_and_inv_norms_check_the_buffers_they_are_given(rng):
    # Regression: neither checked ``out`` (nor inv_norms its integrals) against the image, and their kernels
    # index unchecked: a buffer for a smaller band's window was written (or read) past its end. Here the
    # too-small arrays are views of larger blocks, so the old code scribbled inside memory the test owns.
    img = _texture(rng, (30, 40))
    block = np.zeros(20000)
    with pytest.raises(ValueError, match=r"integrals.*\(3, 31, 41\).*got \(3, 5, 5\)"):
        integrals(img, out=block[:75].reshape(3, 5, 5))
    assert not block[75:].any()
    ii = integrals(img)
    small = block[:3 * 11 * 11].reshape(3, 11, 11)
    small[:] = ii[:, :11, :11]
    with pytest.raises(ValueError, match=r"inv_norms.*\(10, 10\).*got \(40, 50\)"):
        inv_norms(small, 3, out=np.empty((40, 50), np.float32))
    with pytest.raises(ValueError, match=r"inv_norms.*integrals\(\).*\(3, H \+ 1, W \+ 1\).*got \(2, 31, 41\)"):
        inv_norms(ii[:2].copy(), 3)


def test_depth_params_name_every_problem():
    with pytest.raises(ValueError, match=r"margin_px must be >= 1 px, got 0.5; refine_px must be in \[0, 0.5\]"):
        DepthParams(margin_px=0.5, refine_px=0.7)


def test_the_reverse_searchs_margin_is_within_the_rectification_too(small_calibration):
    # The window and the span check take the larger of the two searches' margins: a reverse search
    # longer than the kernel takes is refused at start, not a band of silently failed checks.
    from prismdepth.depth.band import _rectification

    t = small_calibration.tables.bands["green"]
    with pytest.raises(ValueError, match="searches at most 128 columns"):
        _rectification(t, (616, 820), DepthParams(lr_margin_px=70.0), {})
