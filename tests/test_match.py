"""Matching along calibrated curves: kernels against their numpy twins, accuracy, rejections."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from prismdepth.match import (
    MATCH_AMBIGUOUS,
    MATCH_DST_OUTSIDE,
    MATCH_FLAT,
    MATCH_NAN,
    MATCH_OK,
    MATCH_OUT_OF_RANGE,
    MATCH_SRC_OUTSIDE,
    Matches,
    MatchParams,
    left_right_check,
    match_along_curves,
    select_points,
    texture_score,
)
from reference import select_points_reference, warped_patch_reference, zncc_along_curve_reference

#: Where a point's match sits at the K calibrated distances, relative to the
#: nearest one: shifts along u (px) as a real curve has them, closer together
#: far away.
SHIFTS_PX = np.array([0.0, 3.0, 5.0, 6.5, 7.5])
DRIFT_PX = 0.15  #: v drift per calibrated distance, px
SHAPE = (150, 220)  #: (H, W) of the test images


def smooth_texture(rng, shape=SHAPE, sigma_px=2.0):
    """Blurred uniform noise, mean 100, std 25: good texture for a 9x9 patch."""
    tex = cv2.GaussianBlur(rng.random(shape, dtype=np.float32), (0, 0), sigma_px)
    tex = (tex - tex.mean()) / tex.std()
    return (100.0 + 25.0 * tex).astype(np.float32)


def displacement(u, v):
    """The known smooth mapping: dst pixel q shows src at q - displacement(q), px."""
    # Gentle: a ZNCC match measures the displacement averaged over the patch
    # (weighted by where its texture is), so a field that changes by 0.1 px
    # across the patch would make the *test* miss by that much.
    du = 2.0 + 0.4 * np.sin(2 * np.pi * u / 300.0) * np.cos(2 * np.pi * v / 260.0)
    dv = 0.2 * np.sin(2 * np.pi * (u + v) / 300.0)
    return du, dv


def warp(src):
    height, width = src.shape
    v, u = np.mgrid[0:height, 0:width].astype(np.float32)
    du, dv = displacement(u, v)
    # Lanczos: the warp's own interpolation error stays well below the matcher's.
    return cv2.remap(src, u - du, v - dv, cv2.INTER_LANCZOS4, borderMode=cv2.BORDER_REFLECT_101)


def true_match(pts_uv):
    """Solve ``q - displacement(q) = p`` by fixed-point iteration (the gradient is < 0.01)."""
    q = pts_uv.astype(np.float64).copy()
    for _ in range(30):
        q = pts_uv + np.stack(displacement(q[:, 0], q[:, 1]), axis=1)
    return q


def curves_through(q_uv, t_true):
    """Curves (N, K, 2) whose point at parameter ``t_true`` (N,) is ``q_uv`` (N, 2)."""
    k = np.arange(len(SHIFTS_PX), dtype=np.float64)
    s_true = np.interp(t_true, k, SHIFTS_PX)
    cu = q_uv[:, :1] + SHIFTS_PX[None, :] - s_true[:, None]
    cv = q_uv[:, 1:] + DRIFT_PX * (k[None, :] - t_true[:, None])
    return np.stack([cu, cv], axis=-1)


@pytest.fixture
def scene(rng):
    src = smooth_texture(rng)
    return src, warp(src)


def random_points(rng, n, integer=False):
    height, width = SHAPE
    pts = np.column_stack([rng.uniform(12, width - 24, n), rng.uniform(12, height - 12, n)])
    return np.round(pts) if integer else pts


def assert_agrees_with_reference(src, dst, pts, curves, params, m, affine=None):
    for i in range(len(pts)):
        u, v, t, score, ok, curv = zncc_along_curve_reference(src, dst, pts[i], curves[i], params,
                                                              None if affine is None else affine[i])
        assert m.ok[i] == ok, f"point {i}: kernel ok={m.ok[i]} (reason {m.reason[i]}), twin ok={ok}"
        np.testing.assert_allclose(m.score[i], score, atol=1e-4, err_msg=f"point {i}")
        np.testing.assert_allclose([m.u_px[i], m.v_px[i], m.t[i]], [u, v, t], atol=2e-3, err_msg=f"point {i}")
        np.testing.assert_allclose(m.curvature[i], curv, atol=5e-4 / params.step_px**2, err_msg=f"point {i}")
        if ok:
            assert m.curvature[i] < 0, f"point {i}: an accepted match sits on a peak"


# ---------------------------------------------------------------------------
# match_along_curves


@pytest.mark.parametrize("params", [
    MatchParams(),
    MatchParams(radius_px=2, step_px=0.8, margin_px=1.5, min_zncc=0.6, uniqueness=0.95, refine_px=0.3),
    MatchParams(radius_px=5, step_px=1.3, margin_px=3.0, refine_px=0.0),
])
def test_kernel_matches_reference_on_random_scenes(rng, scene, params):
    src, dst = scene
    n = 80
    pts = random_points(rng, n, integer=False)
    pts[: n // 4] = np.round(pts[: n // 4])
    curves = curves_through(true_match(pts), rng.uniform(0.2, 3.8, n))
    # Decoys: curves that pass 1.5-4 px above or below the match (low scores, ambiguous profiles).
    decoy = rng.random(n) < 0.3
    curves[decoy, :, 1] += rng.choice([-1, 1], (decoy.sum(), 1)) * rng.uniform(1.5, 4, (decoy.sum(), 1))
    curves[decoy, :, 0] += rng.uniform(-4, 4, (decoy.sum(), 1))
    m = match_along_curves(src, dst, pts, curves, params)
    assert m.ok.sum() > n // 3 and (~m.ok).sum() > 5  # both branches exercised
    assert_agrees_with_reference(src, dst, pts, curves, params, m)


def test_warped_source_patches_agree_with_reference(rng, scene):
    # The prism's halves image a surface with ~11 % different scale and
    # opposite shear, so depth_band samples the source patch on a
    # parallelogram (src_affine); bench-a's maps are about [[1.34, 0.47], [0.26, 1.10]].
    src, dst = scene
    n = 80
    pts = random_points(rng, n)
    pts[:10, 0] = rng.uniform(0, 12, 10)  # near the left and right edges: some leave src
    pts[10:20, 0] = rng.uniform(src.shape[1] - 14, src.shape[1] - 1, 10)
    affine = np.column_stack([rng.uniform(0.8, 1.4, n), rng.uniform(-0.5, 0.5, n), rng.uniform(-0.3, 0.3, n),
                              rng.uniform(0.9, 1.2, n)])
    affine[20:25] = (1.0, 0.0, 0.0, 1.0)  # the plain branch among them
    curves = curves_through(true_match(pts), rng.uniform(0.2, 3.8, n))
    params = MatchParams()
    m = match_along_curves(src, dst, pts, curves, params, src_affine=affine)
    assert (m.reason == MATCH_SRC_OUTSIDE).sum() >= 3 and m.ok.sum() > n // 4  # both branches exercised
    assert_agrees_with_reference(src, dst, pts, curves, params, m, affine)


def test_warped_patch_sampling_matches_reference(rng):
    from prismdepth.match import _source_patch

    src = smooth_texture(rng)
    src.flags.writeable = False
    r, size = 6, 13
    tap_y, tap_x = (a.ravel().astype(np.float32) for a in np.mgrid[-r:r + 1, -r:r + 1])
    scratch = (np.empty(size * size, np.float32), np.empty(size * size, np.float32), np.empty(size * size, np.uint32))
    for _ in range(200):
        aff = np.array([rng.uniform(0.7, 1.5), rng.uniform(-0.6, 0.6), rng.uniform(-0.4, 0.4), rng.uniform(0.8, 1.3)])
        u, v = rng.uniform(-2, src.shape[1] + 2), rng.uniform(-2, src.shape[0] + 2)
        a_hat = np.empty(size * size, np.float32)
        status, mean, _sum = _source_patch(src, u, v, aff, r, tap_x, tap_y, a_hat, *scratch)
        want = warped_patch_reference(src, u, v, r, aff)
        if want is None:
            assert status == MATCH_SRC_OUTSIDE
            continue
        assert status == MATCH_OK
        want = (want - want.mean()) / np.sqrt(((want - want.mean()) ** 2).sum())
        np.testing.assert_allclose(mean, warped_patch_reference(src, u, v, r, aff).mean(), rtol=1e-6)
        np.testing.assert_allclose(a_hat, want.ravel(), atol=2e-5)


def test_edge_cases_agree_with_reference_and_report_why(rng):
    height, width = SHAPE
    r = 4
    src = smooth_texture(rng)
    src[40:70, 100:130] = 77.0  # a flat region
    dst = np.zeros_like(src)
    dst[:, 3:] = src[:, :-3]  # dst(u, v) = src(u - 3, v): the match is 3 px to the right
    dst[:, :3] = src[:, :3]
    params = MatchParams(radius_px=r)
    flat_curve = np.stack([3.0 + SHIFTS_PX - 5.0, np.zeros(5)], axis=1)  # t = 2 at offset (3, 0)

    cases = []  # (name, point, curve, expected reason)

    def add(name, pt, curve, reason):
        cases.append((name, np.asarray(pt, float), np.asarray(curve, float), reason))

    add("good", (60.0, 75.0), (60.0, 75.0) + flat_curve, MATCH_OK)
    add("src patch exactly at the left edge", (r, 75.0), (r, 75.0) + flat_curve, MATCH_OK)
    add("src patch exactly at the bottom edge", (60.0, height - 1 - r), (60.0, height - 1 - r) + flat_curve,
        MATCH_OK)
    add("src patch over the left edge", (r - 0.5, 75.0), (r - 0.5, 75.0) + flat_curve, MATCH_SRC_OUTSIDE)
    add("src patch over the right edge", (width - 1 - r + 0.01, 75.0), (150.0, 75.0) + flat_curve,
        MATCH_SRC_OUTSIDE)
    add("margin leaves dst on the left, peak inside", (r, 30.0), (r, 30.0) + flat_curve, MATCH_OK)
    add("curve entirely outside dst", (60.0, 75.0), (60.0, -40.0) + flat_curve, MATCH_DST_OUTSIDE)
    add("peak next to the dst edge", (width - 4 - r, 75.0), (width - 4 - r, 75.0) + flat_curve,
        MATCH_DST_OUTSIDE)
    nan_curve = (60.0, 75.0) + flat_curve
    nan_curve[3, 1] = np.nan
    add("NaN curve vertex", (60.0, 75.0), nan_curve, MATCH_NAN)
    add("NaN point", (np.nan, 75.0), (60.0, 75.0) + flat_curve, MATCH_NAN)
    add("degenerate curve", (60.0, 75.0), np.tile((63.0, 75.0), (5, 1)), MATCH_NAN)
    add("flat src patch", (115.0, 55.0), (115.0, 55.0) + flat_curve, MATCH_FLAT)
    # The match 1.2 px before the first vertex / after the last: inside the 2 px margin.
    add("peak before the curve", (60.0, 90.0), (60.0 + 3 + 1.2, 90.0) + np.stack([SHIFTS_PX, np.zeros(5)], 1),
        MATCH_OUT_OF_RANGE)
    add("peak after the curve", (60.0, 90.0), (60.0 + 3 - 1.2 - 7.5, 90.0) + np.stack([SHIFTS_PX, np.zeros(5)], 1),
        MATCH_OUT_OF_RANGE)
    # A repeated vertex (zero-length segment) in the middle and at the start.
    add("repeated middle vertex", (80.0, 100.0), (80.0 + 3 - 4.0, 100.0) + np.array(
        [[0, 0], [3, 0], [3, 0], [5, 0], [6, 0]], float), MATCH_OK)
    add("repeated first vertex", (80.0, 100.0), (80.0 + 3 - 2.0, 100.0) + np.array(
        [[0, 0], [0, 0], [3, 0], [5, 0], [6, 0]], float), MATCH_OK)

    pts = np.array([c[1] for c in cases])
    curves = np.array([c[2] for c in cases])
    m = match_along_curves(src, dst, pts, curves, params)
    for i, (name, _, _, reason) in enumerate(cases):
        assert m.reason[i] == reason, f"{name}: reason {m.reason[i]}, expected {reason}"
    assert_agrees_with_reference(src, dst, pts, curves, params, m)
    # t is the vertex index at a vertex, linear in arc length between them.
    by_name = {c[0]: i for i, c in enumerate(cases)}
    assert m.t[by_name["good"]] == pytest.approx(2.0, abs=0.02)
    assert m.t[by_name["repeated middle vertex"]] == pytest.approx(2.5, abs=0.02)  # halfway from vertex 2 to 3
    assert m.t[by_name["repeated first vertex"]] == pytest.approx(1 + 2 / 3, abs=0.02)
    assert np.isnan(m.u_px[~m.ok]).all() and np.isnan(m.t[~m.ok]).all()


def test_two_vertex_curves(rng, scene):
    src, dst = scene
    pts = random_points(rng, 30)
    q = true_match(pts)
    curves = np.stack([q - (2.0, 0.1), q + (3.0, 0.1)], axis=1)  # the match at t = 0.4
    params = MatchParams()
    m = match_along_curves(src, dst, pts, curves, params)
    assert m.ok.mean() > 0.9
    np.testing.assert_allclose(m.t[m.ok], 0.4, atol=0.02)
    assert_agrees_with_reference(src, dst, pts, curves, params, m)


@pytest.mark.parametrize("integer", [True, False])
def test_subpixel_position_on_good_texture(rng, integer):
    # The error that remains is mostly bilinear sampling's: a dst patch taken
    # half-way between pixels is blurred more than one on the grid, which
    # pulls the peak towards the grid ("pixel locking"). It grows with
    # smoother texture: over 40 seeds the worst of 300 points is 0.06 px at
    # sigma 1.5 and 0.10 px at sigma 2 (p99 0.05 px).
    src = smooth_texture(rng, sigma_px=1.5)
    dst = warp(src)
    n = 300
    pts = random_points(rng, n, integer=integer)
    q = true_match(pts)
    t_true = rng.uniform(0.1, 3.9, n)
    m = match_along_curves(src, dst, pts, curves_through(q, t_true), MatchParams())
    assert m.ok.mean() > 0.95
    err_px = np.hypot(m.u_px - q[:, 0], m.v_px - q[:, 1])[m.ok]
    assert err_px.max() < 0.1, f"worst sub-pixel error {err_px.max():.3f} px"
    assert np.median(err_px) < 0.03
    # Between vertices 1 and 2 one unit of t is 2 px of arc length: errors of t are about half those in px.
    assert np.abs(m.t - t_true)[m.ok].max() < 0.1


def test_invariant_to_gain_and_offset_of_either_image(rng, scene):
    src, dst = scene
    pts = random_points(rng, 60)
    curves = curves_through(true_match(pts), rng.uniform(0.2, 3.8, 60))
    a = match_along_curves(src, dst, pts, curves)
    b = match_along_curves(0.5 * src + 7, 2.5 * dst + 30, pts, curves)
    assert (a.ok == b.ok).all()
    np.testing.assert_allclose(b.u_px[a.ok], a.u_px[a.ok], atol=1e-3)
    np.testing.assert_allclose(b.score[a.ok], a.score[a.ok], atol=1e-4)


def test_uniqueness_rejects_periodic_texture(rng):
    height, width = SHAPE
    u = np.arange(width, dtype=np.float32)
    # Period 6 px: two or more periods in the 11.5 px search, and a sample
    # within 0.5 px of every peak still scores cos(pi / 6) = 0.87 > min_zncc.
    stripes = 100 + 30 * np.sin(2 * np.pi * u / 6.0)
    src = np.tile(stripes, (height, 1)) + rng.normal(0, 0.5, SHAPE).astype(np.float32)
    dst = np.roll(src, 2, axis=1)
    n = 60
    pts = random_points(rng, n)
    curves = curves_through(pts + (2.0, 0.0), rng.uniform(0.5, 3.5, n))
    curves[:, :, 1] = pts[:, 1:]  # no v drift: every period is an equally good match
    m = match_along_curves(src, dst, pts, curves, MatchParams(uniqueness=0.9))
    assert not m.ok.any()
    # Most fall to the uniqueness test; the rest peak on another period
    # at the end of the search (out of range).
    assert (m.reason == MATCH_AMBIGUOUS).mean() > 0.6
    assert np.isin(m.reason, [MATCH_AMBIGUOUS, MATCH_OUT_OF_RANGE]).all()
    # It is the uniqueness test that rejects them: without it most would pass.
    loose = match_along_curves(src, dst, pts, curves, MatchParams(uniqueness=2.0))
    assert loose.ok.mean() > 0.5


def test_chunks_and_order_do_not_matter_and_read_only_inputs_work(rng, scene):
    src, dst = scene
    n = 1500  # several chunks on the thread pool
    pts = random_points(rng, n)
    curves = curves_through(true_match(pts), rng.uniform(0.2, 3.8, n))
    m = match_along_curves(src, dst, pts, curves)
    perm = rng.permutation(n)
    for a in (src, dst, pts, curves):
        a.setflags(write=False)
    p = match_along_curves(src, dst, pts[perm], curves[perm])
    for name in ("u_px", "v_px", "t", "score", "ok", "reason"):
        np.testing.assert_array_equal(getattr(p, name), getattr(m, name)[perm], err_msg=name)


def test_empty_input():
    img = np.ones((20, 20), np.float32)
    m = match_along_curves(img, img, np.zeros((0, 2)), np.zeros((0, 5, 2)))
    assert m.ok.shape == (0,) and m.u_px.dtype == np.float64 and m.score.dtype == np.float32


def test_bad_shapes_and_params_are_refused():
    img = np.ones((20, 20), np.float32)
    with pytest.raises(ValueError, match=r"curves_uv must be \(N, K, 2\) with N = 3"):
        match_along_curves(img, img, np.zeros((3, 2)), np.zeros((2, 5, 2)))
    with pytest.raises(ValueError, match=r"K >= 2"):
        match_along_curves(img, img, np.zeros((3, 2)), np.zeros((3, 1, 2)))
    with pytest.raises(ValueError, match=r"pts_uv must be \(N, 2\)"):
        match_along_curves(img, img, np.zeros((3, 3)), np.zeros((3, 5, 2)))
    with pytest.raises(ValueError, match=r"refine_px must be in \[0, step_px / 2\]"):
        MatchParams(step_px=0.4, refine_px=0.25)
    with pytest.raises(ValueError, match="radius_px must be >= 1"):
        MatchParams(radius_px=0)


# ---------------------------------------------------------------------------
# left_right_check


def test_left_right_check_rejects_a_wrong_match(rng):
    src = smooth_texture(rng)
    dst = np.roll(src, 4, axis=1)  # dst(u) = src(u - 4)
    n = 40
    pts = np.round(random_points(rng, n))
    s_true = rng.uniform(0.5, 7.0, n)
    offsets = np.stack([4.0 + SHIFTS_PX[None, :] - s_true[:, None], np.zeros((n, 5))], axis=-1)  # (N, K, 2)
    fwd = match_along_curves(src, dst, pts, pts[:, None, :] + offsets)
    assert fwd.ok.mean() > 0.8
    # Pretend the forward search erred on one point: 3 px off along the curve.
    wrong = np.flatnonzero(fwd.ok)[0]
    fwd = Matches(fwd.u_px + np.where(np.arange(n) == wrong, 3.0, 0.0), fwd.v_px, fwd.t, fwd.score, fwd.ok)
    q = np.column_stack([fwd.u_px, fwd.v_px])
    back = match_along_curves(dst, src, q, q[:, None, :] - offsets)  # reverse curves: src positions of q
    keep = left_right_check(fwd, back, pts, tol_px=MatchParams().lr_tolerance_px)
    assert not keep[wrong]
    assert np.hypot(back.u_px[wrong] - pts[wrong, 0], back.v_px[wrong] - pts[wrong, 1]) == pytest.approx(3.0, abs=0.1)
    right = fwd.ok & (np.arange(n) != wrong)
    assert keep[right].mean() > 0.9  # the reverse search may itself reject a few
    assert not keep[~fwd.ok].any()


def test_left_right_check_needs_both_directions_ok():
    nan = np.nan
    pts = np.array([[10.0, 10.0], [20.0, 20.0], [30.0, 30.0], [40.0, 40.0]])
    f4 = np.zeros(4, np.float32)
    fwd = Matches(np.zeros(4), np.zeros(4), np.zeros(4), f4, np.array([True, False, True, True]))
    back = Matches(np.array([10.4, 20.0, nan, 41.5]), np.array([10.5, 20.0, nan, 40.0]), np.zeros(4), f4,
                   np.array([True, True, False, True]))
    assert left_right_check(fwd, back, pts, 1.0).tolist() == [True, False, False, False]
    with pytest.raises(ValueError, match="same N everywhere"):
        left_right_check(fwd, back, pts[:3], 1.0)


# ---------------------------------------------------------------------------
# texture_score and select_points


def test_texture_score_is_opencv_min_eigenvalue_over_mean_squared(rng):
    img = smooth_texture(rng, sigma_px=1.5)
    for radius in (1, 4):
        size = 2 * radius + 1
        score = texture_score(img, radius)
        mean = cv2.boxFilter(img, cv2.CV_32F, (size, size))
        # cornerMinEigenVal scales Sobel by 1 / (4 * size) and sums over the block: 4 / size^2 of ours.
        expected = cv2.cornerMinEigenVal(img, size, ksize=3) * size**2 / 4 / mean**2
        np.testing.assert_allclose(score, expected, rtol=2e-3, atol=1e-3 * expected.max())


@pytest.mark.parametrize("shape", [(61, 83), (7, 5), (1, 9), (9, 1), (2, 2), (3, 40)])
@pytest.mark.parametrize("radius", [1, 4, 6])
def test_texture_score_kernel_matches_opencv_twin(rng, shape, radius):
    # Shapes smaller than the window: the borders reflect several times (cv2.BORDER_REFLECT_101).
    from reference import texture_score_reference

    img = cv2.GaussianBlur(rng.random(shape).astype(np.float32), (0, 0), 1.2) + 0.2
    score = texture_score(img, radius)
    want = texture_score_reference(img, radius)
    assert score.dtype == np.float32 and score.shape == shape
    np.testing.assert_allclose(score, want, rtol=1e-4, atol=1e-5 * max(float(want.max()), 1e-12))


def test_texture_score_ignores_global_brightness(rng):
    img = smooth_texture(rng, sigma_px=1.5)
    base = texture_score(img, 4)
    for gain in (0.25, 4.0):  # powers of two: bit-exact
        np.testing.assert_array_equal(texture_score(gain * img, 4), base)
    np.testing.assert_allclose(texture_score(3.7 * img, 4), base, rtol=1e-4, atol=1e-6 * base.max())
    mask = np.ones(SHAPE, bool)
    np.testing.assert_array_equal(select_points(texture_score(4.0 * img, 4), mask, 10, 0.01),
                                  select_points(base, mask, 10, 0.01))


@pytest.mark.parametrize("cell_px", [1, 7, 16])
def test_select_points_matches_reference(rng, cell_px):
    score = rng.random((61, 83), dtype=np.float32)  # cells do not divide the shape
    score[rng.random(score.shape) < 0.05] = np.nan
    mask = rng.random(score.shape) < 0.7
    mask[:, :20] = False  # whole cells masked out
    min_score = float(np.nanquantile(score, 0.6))
    got = select_points(score, mask, cell_px, min_score)
    np.testing.assert_array_equal(got, select_points_reference(score, mask, cell_px, min_score))
    assert got.dtype == np.int32 and got.shape[1] == 2
    u, v = got[:, 0], got[:, 1]
    cells = (v // cell_px) * 1000 + u // cell_px
    assert len(np.unique(cells)) == len(got)  # at most one per cell
    assert mask[v, u].all()
    assert (score[v, u] >= min_score).all()


def test_select_points_edge_cases():
    score = np.zeros((10, 10), np.float32)
    mask = np.zeros((10, 10), bool)
    assert select_points(score, mask, 4, 0.0).shape == (0, 2)
    mask[9, 9] = True  # the lone pixel of the last, 2x2 cell
    np.testing.assert_array_equal(select_points(score, mask, 4, 0.0), [[9, 9]])
    assert select_points(score, mask, 4, 1e-9).shape == (0, 2)
    with pytest.raises(ValueError, match="same shape"):
        select_points(score, mask[:5], 4, 0.0)


# ---------------------------------------------------------------------------
# The fast path's building blocks against their twins


@pytest.mark.parametrize("origin", [(0, 0), (5, 3), (-2, -3), (200, 140)])
def test_box_sums_match_reference(rng, origin):
    from prismdepth.match import _box_kernel
    from reference import box_sums_reference

    img = rng.random((40, 60), dtype=np.float32)
    img.flags.writeable = False
    size = 5
    out = np.empty((17, 23, 6))
    _box_kernel(img, origin[0], origin[1], size, out)  # windows partly or wholly outside the image count zeros
    np.testing.assert_allclose(out, box_sums_reference(img, origin[0], origin[1], size, (17, 23)), atol=1e-9)


@pytest.mark.parametrize("n_rows, n_vec", [(1, 1), (1, 3), (2, 2), (2, 4)])
def test_correlation_block_matches_reference(rng, n_rows, n_vec):
    from prismdepth.match import _corr_rows
    from reference import corr_rows_reference

    size = 7
    ldw = 8 * n_vec + size - 1 + 3
    dl = rng.standard_normal((n_rows + size + 1) * ldw).astype(np.float32)
    a = rng.standard_normal(size * size).astype(np.float32)
    out_ld = 8 * n_vec + 5
    out = np.full(n_rows * out_ld + 16, 99.0, dtype=np.float32)
    _corr_rows(dl, 2, ldw, a, size, out, 3, out_ld, n_rows, n_vec)
    got = np.stack([out[3 + rr * out_ld:3 + rr * out_ld + 8 * n_vec] for rr in range(n_rows)])
    np.testing.assert_allclose(got, corr_rows_reference(dl, 2, ldw, a, size, n_rows, 8 * n_vec), atol=1e-4)
    assert out[0] == 99.0 and out[3 + (n_rows - 1) * out_ld + 8 * n_vec] == 99.0  # nothing written outside


def test_threads_give_the_same_matches(rng, scene, monkeypatch):
    import prismdepth.match

    monkeypatch.setattr(prismdepth.match, "_CHUNK_PTS", 70)  # 9 -> 10 chunks (even), each with its own box sums
    src, dst = scene
    pts = random_points(rng, 600)
    curves = curves_through(true_match(pts), rng.uniform(0.2, 3.8, len(pts)))
    one = match_along_curves(src, dst, pts, curves, MatchParams(), threads=1)
    for threads in (2, 3):
        more = match_along_curves(src, dst, pts, curves, MatchParams(), threads=threads)
        np.testing.assert_array_equal(one.reason, more.reason)
        np.testing.assert_array_equal(one.u_px, more.u_px)
    assert one.ok.sum() > 100
    # Chunks agree with one pass to rounding (the box sums start elsewhere).
    monkeypatch.setattr(prismdepth.match, "_CHUNK_PTS", 10_000)
    whole = match_along_curves(src, dst, pts, curves, MatchParams())
    np.testing.assert_array_equal(one.reason, whole.reason)
    np.testing.assert_allclose(one.u_px, whole.u_px, atol=1e-9)
    with pytest.raises(ValueError, match="threads must be >= 1"):
        match_along_curves(src, dst, pts, curves, MatchParams(), threads=0)


def test_finite_bbox_matches_numpy(rng):
    from prismdepth.match import finite_bbox

    uv = rng.uniform(-50, 900, (300, 7, 2))
    uv[rng.random((300, 7)) < 0.2, 0] = np.nan
    uv[rng.random((300, 7)) < 0.1, 1] = np.inf
    flat = uv.reshape(-1, 2)
    fin = flat[np.isfinite(flat).all(axis=1)]
    want = (fin[:, 0].min(), fin[:, 0].max(), fin[:, 1].min(), fin[:, 1].max())
    assert finite_bbox(uv) == want
    assert finite_bbox(np.full((3, 2), np.nan)) is None
    assert finite_bbox(np.zeros((0, 2))) is None
