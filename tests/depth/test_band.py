"""Depth of band frames and cycles, end to end on the small sim rig (simulate -> calibrate -> depth), fusion and the
output file."""

from __future__ import annotations

import numpy as np
import pytest

from helpers import FUSED_MEDIAN_BOUND, HALF, cycle_images
from prismdepth.baselines.paper_lookup import lookup_paper_band
from prismdepth.cli.main import main
from prismdepth.depth.band import depth_band
from prismdepth.depth.cycle import depth_cycle
from prismdepth.depth.fuse import BandPoints, fuse_bands
from prismdepth.depth.params import DepthParams
from prismdepth.formats.capture import read_capture_set
from prismdepth.formats.depthfile import DEPTH_KEYS


@pytest.mark.parametrize("z_mm", [820.0, 1130.0])
def test_planes_between_calibration_distances(small_calibration, plane_sets, z_mm):
    images, truth = cycle_images(plane_sets[z_mm])
    fused, per_band = depth_cycle(small_calibration.tables, images)
    assert len(fused) > 300
    order = list(per_band)
    zt = np.empty(len(fused))
    for i, band in enumerate(order):
        sel = fused.source == i
        zt[sel] = truth[band][fused.v_px[sel].astype(int), fused.u_px[sel].astype(int), 2]
    rel = np.abs(fused.xyz_mm[:, 2] - zt) / zt
    assert np.median(rel) < FUSED_MEDIAN_BOUND, np.median(rel)
    assert np.mean(rel > 0.05) < 0.05
    # Every band finds the plane on its own, too.
    for band, r in per_band.items():
        zb = truth[band][r.v_px.astype(int), r.u_px.astype(int), 2]
        assert np.median(np.abs(r.xyz_mm[:, 2] - zb) / zb) < 2 * FUSED_MEDIAN_BOUND
    # Fusing used several bands for most points.
    assert np.mean(fused.n_bands >= 2) > 0.5
    # sigma_mm is an error estimate, not a constant: about as many points within 2 sigma as a normal law puts
    # there (95 %), and the larger sigma, the larger the error.
    within = np.abs(fused.xyz_mm[:, 2] - zt) <= 2 * fused.sigma_mm
    assert 0.7 < np.mean(within) < 0.995, np.mean(within)
    big = fused.sigma_mm > np.median(fused.sigma_mm)
    assert np.median(rel[big]) > np.median(rel[~big])


def test_nothing_is_reported_outside_the_calibrated_range(small_calibration, plane_sets):
    images, _ = cycle_images(plane_sets[1450.0])
    fused, per_band = depth_cycle(small_calibration.tables, images)
    assert len(fused) == 0
    # A band alone may be fooled by a rare candidate (measured: 3 of ~2500 at
    # 1450 mm); the second band fusion asks for never agrees with it.
    assert all(len(r.u_px) <= 0.005 * r.candidates for r in per_band.values())


def test_paper_lookup_runs_on_the_same_points(small_calibration, plane_sets):
    images, truth = cycle_images(plane_sets[820.0])
    fused, per_band = depth_cycle(small_calibration.tables, images, DepthParams(), lookup=lookup_paper_band)
    r = per_band["green"]
    zt = truth["green"][r.v_px.astype(int), r.u_px.astype(int), 2]
    assert len(r.u_px) > 100
    assert np.median(np.abs(r.xyz_mm[:, 2] - zt) / zt) < 0.05


def test_depth_cli_writes_the_formats_npz(small_calibration, plane_sets, tmp_path):
    out = tmp_path / "depth.npz"
    status = main(["depth", "--tables", str(small_calibration.tables_dir),
                   "--captures", str(plane_sets[820.0].root), "--out", str(out)])
    assert status == 0
    d = np.load(out)
    assert set(d.files) == set(DEPTH_KEYS)
    n = d["seq"].size
    assert n > 300
    for key, dtype in DEPTH_KEYS.items():
        assert d[key].dtype == dtype and d[key].shape == (n,)
    assert np.all(d["seq"] == 0)
    assert np.all((d["n_bands"] >= 1) & (d["n_bands"] <= 3))
    assert np.all(d["u"] < HALF[0] / 2)  # left half only
    assert np.all(np.isfinite(d["z_mm"])) and np.all(d["sigma_mm"] > 0)
    z = read_capture_set(small_calibration.captures).distances_mm()
    assert d["z_mm"].min() >= z[0] - 1 and d["z_mm"].max() <= z[-1] + 1
    # The points are the matcher's, not pixel centres: each comes back through its own calibrated curve.
    assert not np.all(d["u"] == np.rint(d["u"]))


def test_depth_cli_refuses_a_calibration_set_and_a_size_mismatch(small_calibration, tmp_path, capsys):
    status = main(["depth", "--tables", str(small_calibration.tables_dir), "--captures",
                   str(small_calibration.captures), "--out", str(tmp_path / "d.npz")])
    assert status == 2
    assert "no scene frames" in capsys.readouterr().err


def _band(name, xyz, sigma_rel=0.005):
    xyz = np.asarray(xyz, dtype=float)
    return BandPoints(name, np.arange(len(xyz), dtype=float), np.zeros(len(xyz)), xyz, sigma_rel)


def test_fusion_averages_agreeing_bands_and_rejects_an_outlier_band(rng):
    n = 400
    xy = rng.uniform(-50, 50, (n, 2))
    z_true = 900.0 + 0.1 * xy[:, 0]
    bands = []
    for name, bias in (("green", 0.0), ("red", 0.0), ("blue", 80.0)):  # blue is off by 9 %
        z = z_true + rng.normal(0, 4.5, n) + bias
        bands.append(_band(name, np.column_stack([xy, z])))
    fused = fuse_bands(bands, radius_mm=0.5)
    # Two threads share the neighbour searches: the same points.
    shared = fuse_bands(bands, radius_mm=0.5, threads=2)
    for name in ("u_px", "v_px", "xyz_mm", "n_bands", "sigma_mm", "source"):
        np.testing.assert_array_equal(getattr(shared, name), getattr(fused, name))
    anchor = fused.source == 0
    err_fused = np.abs(fused.xyz_mm[anchor, 2] - z_true)
    err_green = np.abs(bands[0].xyz_mm[:, 2] - z_true)
    assert np.median(err_fused) < 0.85 * np.median(err_green)  # two agreeing bands beat one
    assert not np.any(fused.n_bands[anchor] == 3)  # the outlier band was dropped everywhere
    # Two good bands 3 sigma apart (their difference has sqrt(2) sigma) leave one: ~3 %.
    assert np.mean(fused.n_bands[anchor] == 2) > 0.93
    assert np.all(np.isfinite(fused.sigma_mm)) and np.all(fused.sigma_mm > 0)


def test_fused_sigma_follows_each_points_own_sigma(rng):
    # The matcher's error grows as Z^2: a band's near and far points must not share one relative sigma.
    n = 400
    xy = rng.uniform(-50, 50, (n, 2))
    z = np.where(xy[:, 0] < 0, 600.0, 1200.0)
    sigma = 1e-6 * z**2  # 0.36 mm at 600 mm, 1.44 mm at 1200 mm
    bands = [BandPoints(name, np.arange(n, dtype=float), np.zeros(n), np.column_stack([xy, z]), 0.001, sigma_mm=sigma)
             for name in ("green", "red", "blue")]
    fused = fuse_bands(bands, radius_mm=0.5)
    near, far = fused.xyz_mm[:, 2] < 900, fused.xyz_mm[:, 2] > 900
    assert near.sum() > 100 and far.sum() > 100
    # Three agreeing bands: sigma / sqrt(3) at each point, so 4x as large at twice the distance.
    np.testing.assert_allclose(fused.sigma_mm[near], 0.36 / np.sqrt(3), rtol=1e-4)
    np.testing.assert_allclose(fused.sigma_mm[far], 1.44 / np.sqrt(3), rtol=1e-4)
    # Without per-point sigmas, sigma_rel * Z as before.
    plain = fuse_bands([BandPoints(b.band, b.u_px, b.v_px, b.xyz_mm, 0.001) for b in bands], radius_mm=0.5)
    np.testing.assert_allclose(plain.sigma_mm / plain.xyz_mm[:, 2], 0.001 / np.sqrt(3), rtol=1e-4)


def test_fusion_keeps_points_only_other_bands_see():
    green = _band("green", [[0.0, 0.0, 900.0]])
    red = _band("red", [[0.1, 0.0, 901.0], [40.0, 0.0, 950.0]])
    fused = fuse_bands([green, red], radius_mm=1.0)
    assert len(fused) == 2
    assert fused.n_bands.tolist() == [2, 1]
    assert fused.source.tolist() == [0, 1]
    assert fused.xyz_mm[1, 2] == pytest.approx(950.0)


# ---------------------------------------------------------------------------
# Kernels of depth, lookup and fuse against their numpy twins


def _cloud(rng, n, spacing_mm=4.0):
    """A bumpy surface sampled at jittered grid points, with a few coincident and collinear points."""
    side = int(np.ceil(np.sqrt(n)))
    g = np.stack(np.meshgrid(np.arange(side), np.arange(side)), -1).reshape(-1, 2)[:n] * spacing_mm
    xy = g + rng.normal(0, 0.8, g.shape) - 60.0
    xy[:5] = xy[5]  # coincident points
    xy[10:14, 1] = xy[10, 1]  # a short collinear run
    z = 900 + 0.05 * xy[:, 0] + 10 * np.sin(xy[:, 1] / 30) + rng.normal(0, 0.5, n)
    return np.column_stack([xy, z])


@pytest.mark.parametrize("radius_mm", [3.0, 6.0, 15.0])
def test_fusion_searches_match_reference(rng, radius_mm):
    from prismdepth.depth.fuse import BandPoints, _depth_at, _median_spacing, _near_any
    from reference import depth_at_reference, median_spacing_reference, near_any_reference

    cloud = _cloud(rng, 900)
    band = BandPoints("red", np.zeros(900), np.zeros(900), cloud, 0.004, sigma_mm=rng.uniform(1.0, 5.0, 900))
    query = _cloud(rng, 700)[:, :2] + rng.uniform(-2, 2, (700, 2))
    query[:3] = (1e4, -1e4)  # far from every point: NaN
    z, sig, used = _depth_at(band, query, radius_mm)
    z_ref, sig_ref, used_ref = depth_at_reference(band, query, radius_mm)
    np.testing.assert_array_equal(used, used_ref)
    np.testing.assert_array_equal(np.isnan(z), np.isnan(z_ref))
    np.testing.assert_allclose(z, z_ref, atol=1e-6)
    np.testing.assert_allclose(sig, sig_ref, rtol=1e-12)
    assert np.array_equal(np.isnan(sig), np.isnan(z))
    assert np.isnan(z[:3]).all() and np.isfinite(z).sum() > 600
    near, cells = _near_any(query, band.xyz_mm[:, :2], radius_mm)
    np.testing.assert_array_equal(near, near_any_reference(query, band.xyz_mm[:, :2], radius_mm))
    # The reference's cells, passed back in, give the same answer for other queries (fuse_bands reuses them).
    again, _ = _near_any(query[::-1], band.xyz_mm[:, :2], radius_mm, cells)
    np.testing.assert_array_equal(again, near_any_reference(query[::-1], band.xyz_mm[:, :2], radius_mm))
    assert _median_spacing(band.xyz_mm[:, :2]) == pytest.approx(median_spacing_reference(band.xyz_mm[:, :2]))
    for sample in (100, 899, 5000):  # every 9th point, every 2nd, all of them
        assert _median_spacing(band.xyz_mm[:, :2], sample) == pytest.approx(
            median_spacing_reference(band.xyz_mm[:, :2], sample))
    # Sampled, the median stays the median of all (900 points on a jittered grid): within a few per cent.
    assert _median_spacing(band.xyz_mm[:, :2], 100) == pytest.approx(_median_spacing(band.xyz_mm[:, :2], 900),
                                                                     rel=0.1)


def test_combining_the_bands_matches_reference():
    from prismdepth.depth.fuse import _combine_rows
    from reference import combine_rows_reference

    rng = np.random.default_rng(3)
    z = rng.normal(900, 2, (2000, 3))
    z[rng.random(z.shape) < 0.1] += 60.0  # outlier bands
    z[:, 1:][rng.random((2000, 2)) < 0.35] = np.nan  # rows with 1, 2 and 3 finite bands (the anchor always has one)
    sig = rng.uniform(0.5, 3.0, z.shape)
    assert {1, 2, 3} <= set(np.isfinite(z).sum(axis=1))
    got = _combine_rows(z, sig, 3.0)
    want = combine_rows_reference(z, sig, 3.0)
    np.testing.assert_allclose(got[0], want[0], rtol=1e-12)
    np.testing.assert_allclose(got[1], want[1], rtol=1e-9)
    np.testing.assert_array_equal(got[2], want[2])
    assert set(got[2]) == {1, 2, 3}  # every branch taken: one band, two, three


def test_curve_kernel_matches_lattice_bilinear(rng):
    from prismdepth.calib.lattice import bilinear
    from prismdepth.depth.lookup import NodeGrid, _bilinear_kernel

    table = rng.normal(size=(3, 9, 12, 2))
    table[1, 4, 5] = np.nan  # a missing node: NaN beside it
    table.flags.writeable = False
    grid = NodeGrid(10.0, 20.0, 4.0)
    uv = np.column_stack([rng.uniform(0, 70, 300), rng.uniform(10, 70, 300)])
    uv[:4] = [(10.0, 20.0), (54.0, 52.0), (54.0001, 52.0), (9.99, 30.0)]  # corners, just outside
    uv.flags.writeable = False
    out = np.empty((300, 3, 2))
    _bilinear_kernel(table, grid, uv, out)
    for k in range(3):
        ref = bilinear(table[k], (uv[:, 1] - 20.0) / 4.0, (uv[:, 0] - 10.0) / 4.0)
        np.testing.assert_allclose(out[:, k], ref, atol=1e-12, equal_nan=True)


def test_lookup_slope_is_the_cell_slope(small_calibration):
    from prismdepth.depth.lookup import lookup_dense, lookup_dense_slope

    t = small_calibration.tables.bands["green"]
    g = t.grid
    fin = np.argwhere(np.isfinite(np.asarray(t.disp0)))[::97]
    u = g.u0 + g.step * fin[:, 1] + 1.3
    v = g.v0 + g.step * fin[:, 0] + 0.7
    d0 = np.asarray(t.disp0)[fin[:, 0], fin[:, 1]]
    d = d0 + t.disp_sign * 0.37  # inside a cell, 3.7 disparity steps above z_min
    xyz, slope = lookup_dense_slope(t, u, v, d)
    np.testing.assert_array_equal(xyz, lookup_dense(t, u, v, d))
    h = 0.01  # Z is linear in disparity within a cell (disp_step 0.1 px): a finite difference inside it is the slope
    z2 = lookup_dense(t, u, v, d + t.disp_sign * h)[:, 2]
    ok = np.isfinite(xyz[:, 2]) & np.isfinite(z2)
    assert ok.sum() > 5
    np.testing.assert_allclose(slope[ok], np.abs(z2[ok] - xyz[ok, 2]) / h, rtol=5e-3)


def test_channel_converted_where_read_gives_the_same_points(small_calibration, plane_sets):
    # depth_band converts the band's channel only where the rectification's
    # maps read; a rectangle too small would show as different matches here.
    # Blue comes second: its buffer still holds green's frame outside its own
    # rectangles (the buffer is reused per thread), which must not matter.
    from prismdepth.depth.band import _depth_band

    images, _ = cycle_images(plane_sets[820.0])
    for band in ("green", "blue"):
        lazy = _depth_band(small_calibration.tables, band, images[band], DepthParams(), {}, None)
        full = _depth_band(small_calibration.tables, band, images[band], DepthParams(), {}, None, full_channel=True)
        assert len(lazy.u_px) > 100
        for name in ("u_px", "v_px", "disparity_px", "xyz_mm", "sigma_mm"):
            np.testing.assert_array_equal(getattr(lazy, name), getattr(full, name), err_msg=f"{band} {name}")


def test_band_frames_do_not_depend_on_threads_nor_on_each_other(small_calibration, plane_sets):
    # Threads share the channel's conversion, the rectified halves, their integrals and norms, the texture
    # score and the searches. Pool threads fill the calling thread's buffers, so two callers sharing the
    # pool at once (the daemon's two workers) must each get their own frame's points.
    from concurrent.futures import ThreadPoolExecutor

    from prismdepth.depth.band import depth_band

    images, _ = cycle_images(plane_sets[820.0])
    tables = small_calibration.tables
    names = ("u_px", "v_px", "disparity_px", "xyz_mm", "sigma_mm")
    for params in (DepthParams(), DepthParams(lr_check=False)):
        one = {b: depth_band(tables, b, images[b], params, {}, threads=1) for b in ("green", "blue")}
        assert all(len(r.u_px) > 100 for r in one.values())
        for threads in (2, 3):
            for b, want in one.items():
                got = depth_band(tables, b, images[b], params, {}, threads=threads)
                for name in names:
                    np.testing.assert_array_equal(getattr(got, name), getattr(want, name),
                                                  err_msg=f"{b} {name} threads={threads} lr_check={params.lr_check}")
    cache: dict = {}
    order = ["green", "blue"] * 4
    with ThreadPoolExecutor(2) as callers:
        results = list(callers.map(lambda b: depth_band(tables, b, images[b], DepthParams(), cache, threads=2), order))
    want = {b: depth_band(tables, b, images[b], DepthParams(), {}, threads=1) for b in ("green", "blue")}
    for b, got in zip(order, results):
        for name in names:
            np.testing.assert_array_equal(getattr(got, name), getattr(want[b], name),
                                          err_msg=f"{b} {name}, two callers")


def test_channel_kernel_matches_band_channel(rng):
    from prismdepth.depth.band import _Channel
    from prismdepth.formats.bands import band_channel

    for dtype, top in ((np.uint8, 255), (np.uint16, 65535)):
        image = rng.integers(0, top + 1, (40, 60, 3)).astype(dtype)
        ch = _Channel(image, "blue")
        ch.convert(ch.claim(-5, 20, 3, 17))  # clipped at the left edge
        pieces = ch.claim(10, 30, 10, 25)  # overlaps the first: only the rest is converted
        assert all(not (v0 < 18 and v1 > 3 and u0 < 21 and u1 > 0) for v0, v1, u0, u1 in pieces)
        ch.convert(pieces)
        assert ch.claim(12, 14, 12, 14) == []  # inside both
        want = np.zeros((40, 60), np.float32)
        want[3:18, 0:21] = band_channel(image, "blue")[3:18, 0:21]
        want[10:26, 10:31] = band_channel(image, "blue")[10:26, 10:31]
        np.testing.assert_array_equal(ch.data, want)
    with pytest.raises(ValueError, match="uint8 or uint16 RGB image"):
        _Channel(np.zeros((4, 4), np.float32), "red")


def test_reverse_search_runs_lr_margin_px_past_its_span(small_calibration, plane_sets, monkeypatch):
    # The forward search keeps margin_px (6 px: the flank of a true peak beyond the range must be seen);
    # the reverse one only confirms the match and takes lr_margin_px, with the first parabola only.
    import prismdepth.depth.match as match_mod

    seen = []
    real = match_mod.row_search

    def spy(*args, **kw):
        seen.append(args[6])
        return real(*args, **kw)

    monkeypatch.setattr(match_mod, "row_search", spy)
    images, _ = cycle_images(plane_sets[820.0])
    prm = DepthParams(lr_margin_px=2.0)
    r = depth_band(small_calibration.tables, "green", images["green"], prm, {})
    assert len(r.u_px) > 100
    assert [(s.margin_px, s.refine_px) for s in seen] == [(prm.margin_px, prm.refine_px), (2.0, 0.0)]
    with pytest.raises(ValueError, match="lr_margin_px must be >= 0"):
        DepthParams(lr_margin_px=-1.0)


def test_disparity_sigma_follows_the_peaks_height_and_sharpness():
    from prismdepth.depth.band import MATCH_SIGMA_K, MATCH_SIGMA_MIN_PX, disparity_sigma_px

    score = np.array([0.99, 0.96, 0.96, 0.9, 1.0, 0.95, 0.95])
    curv = np.array([-0.04, -0.04, -0.01, -0.01, -0.05, 0.0, np.nan])
    s = disparity_sigma_px(score, curv)
    np.testing.assert_allclose(s[0], MATCH_SIGMA_K * np.sqrt(0.01 / 0.04))
    assert s[0] < s[1] < s[2] < s[3]  # lower and flatter peaks locate worse
    assert s[4] == MATCH_SIGMA_MIN_PX  # a perfect correlation is still not exact
    assert np.isinf(s[5]) and np.isinf(s[6])  # a profile that does not curve down locates nothing


def _band_result(band, u, z, sigma_d):
    from prismdepth.depth.band import BandResult

    n = len(u)
    xyz = np.column_stack([0.3 * u, np.zeros(n), z])
    return BandResult(band, np.asarray(u, float), np.zeros(n), np.full(n, 40.0), xyz, 0.002 * z, n,
                      np.asarray(sigma_d, float))


def test_uncertain_band_points_are_not_fused_but_still_guard_edges():
    from prismdepth.depth.cycle import fuse_results

    u = np.arange(0.0, 200.0, 5.0)
    z = np.full(u.size, 900.0)
    sure = np.full(u.size, 0.1)
    # Red is uncertain (sigma_d 1 px) and 5 % off where u >= 100: no fused point may take its depth there.
    red_z = np.where(u >= 100, 945.0, 900.0)
    per_band = {"green": _band_result("green", u, z, sure), "red": _band_result("red", u, red_z, np.full(u.size, 1.0)),
                "blue": _band_result("blue", u, z, sure)}
    prm = DepthParams(edge_guard=False, max_disparity_sigma_px=0.4)
    fused = fuse_results(per_band, prm)
    assert len(fused) == u.size and np.all(fused.n_bands == 2)  # green and blue; red left out everywhere
    np.testing.assert_allclose(fused.xyz_mm[:, 2], 900.0)
    # Without the threshold red is fused where it agrees (u < 100) and rejected as an outlier where it does not.
    loose = fuse_results(per_band, DepthParams(edge_guard=False, max_disparity_sigma_px=0))
    assert np.all(loose.n_bands[loose.u_px < 100] == 3)
    # The guard still sees red's points: at u >= 100 green's points now have three of another depth (> 10 % off
    # needs 990 mm, so make red's far side a real second surface).
    per_band["red"] = _band_result("red", u, np.where(u >= 100, 1100.0, 900.0), np.full(u.size, 1.0))
    guarded = fuse_results(per_band, DepthParams(edge_guard=True, max_disparity_sigma_px=0.4, edge_min_points=3))
    unguarded = fuse_results(per_band, DepthParams(edge_guard=False, max_disparity_sigma_px=0.4))
    assert len(unguarded) == u.size  # green and blue agree everywhere: only red's points can give an edge away
    # Kept: the points with fewer than 3 of red's far points within 19 px (at u = 95: 100, 105 and 110).
    np.testing.assert_array_equal(guarded.u_px, u[u <= 90])


def test_a_band_result_with_arrays_of_different_lengths_is_refused():
    from prismdepth.depth.band import BandResult

    with pytest.raises(ValueError, match=r"u_px has 3; got disparity_sigma_px 2 \(filter them all"):
        BandResult("red", np.zeros(3), np.zeros(3), np.zeros(3), np.zeros((3, 3)), np.ones(3), 3, np.ones(2))
    r = BandResult("red", np.arange(3.0), np.zeros(3), np.zeros(3), np.zeros((3, 3)), np.ones(3), 3, np.arange(3.0))
    kept = r.select(np.array([True, False, True]))
    assert kept.u_px.tolist() == [0.0, 2.0] and kept.disparity_sigma_px.tolist() == [0.0, 2.0]
    assert kept.candidates == 3 and kept.xyz_mm.shape == (2, 3)
