"""Calibration: dot detection, grid linking, lattice interpolation, tables, the
leave-one-distance-out report, the table format and every bad-input case."""

from __future__ import annotations

import json
import math
import re

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from helpers import CALIB_Z, HALF
from prismdepth.baselines.paper_lookup import paper_lookup
from prismdepth.calib.build import build_band_tables, collect_samples, dense_lookup_numpy, measure_frame
from prismdepth.calib.grid import UNLINKED, centroid_bias_correction, link_grid
from prismdepth.calib.lattice import bicubic, bilinear, invert, invert_cubic
from prismdepth.depth.lookup import lookup_dense
from prismdepth.errors import CalibrationError, TablesError
from prismdepth.formats.bands import CHANNEL, band_channel
from prismdepth.formats.capture import FrameEntry, read_capture_set, write_capture_set
from prismdepth.formats.tables import load_tables
from prismdepth.optics.design import project_points
from prismdepth.sim.scene import DotBoard


def _curved_lattice(rows=15, cols=11, pitch=30.0, bend=0.002, shear=0.05):
    r, c = np.mgrid[0:rows, 0:cols].astype(float)
    u = 100 + pitch * c + shear * pitch * r + bend * (pitch * (r - rows / 2)) ** 2
    v = 80 + pitch * r + 0.5 * bend * (pitch * (c - cols / 2)) ** 2
    return np.stack([u, v], axis=-1)


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.0, 0.25), st.floats(-0.0015, 0.0015))
def test_grid_linking_survives_missing_dots_and_curved_rows(seed, drop_fraction, bend):
    # bend 0.0015 tilts the outer columns by 2/3 of a pitch per row: twice what
    # the default rig shows at the top and bottom of the frame (~0.35).
    rng = np.random.default_rng(seed)
    lat = _curved_lattice(bend=bend)
    rows, cols = lat.shape[:2]
    ref_r, ref_c = rows // 2, cols // 2
    keep = rng.random((rows, cols)) >= drop_fraction
    keep[ref_r, ref_c] = True
    rr, cc = np.nonzero(keep)
    uv = lat[rr, cc] + rng.normal(0, 0.2, (rr.size, 2))
    order = rng.permutation(rr.size)
    uv, rr, cc = uv[order], rr[order], cc[order]
    ref = int(np.flatnonzero((rr == ref_r) & (cc == ref_c))[0])
    links = link_grid(uv, ref)
    linked = links[:, 0] != UNLINKED
    # Never a wrong index: every dot that got one got the right one.
    assert np.all(links[linked, 0] == rr[linked] - ref_r)
    assert np.all(links[linked, 1] == cc[linked] - ref_c)
    if drop_fraction < 0.1:
        assert linked.mean() > 0.9


def test_a_missed_dot_is_filled_from_the_fit_of_its_measured_neighbours():
    # The calibration review of 2026-12-14: filled with the straight midpoint first and then smoothed, the
    # filled node went into its neighbours' fits as a measurement and pulled them off where the rows bend.
    from prismdepth.calib.lattice import fill_small_holes, smooth

    lat = _curved_lattice()  # quadratic: the local cubic fit is exact, a midpoint is not
    holed = lat.copy()
    holed[7, 5] = np.nan
    filled = smooth(holed, fill_holes=True)
    np.testing.assert_allclose(filled, lat, atol=1e-9)  # the hole and every neighbour on the true map
    before = smooth(fill_small_holes(holed))
    # The old order on this map (a 30 px pitch, rows bent as the default rig's): the hole 0.14 px off, its
    # four neighbours 0.11 px, the diagonal ones 0.09 px.
    assert np.abs(before[7, 5] - lat[7, 5]).max() > 0.1
    assert np.abs(before[6, 5] - lat[6, 5]).max() > 0.1 and np.abs(before[6, 4] - lat[6, 4]).max() > 0.05
    edge = lat.copy()
    edge[0, 5] = np.nan  # on the edge, between two measured nodes of its row: filled
    edge[0, 0] = np.nan  # a corner, between none: never extrapolated
    out = smooth(edge, fill_holes=True)
    assert np.isnan(out[0, 0, 0]) and np.isfinite(out[0, 5, 0])
    assert np.isnan(smooth(holed)[7, 5, 0])  # without fill_holes a hole stays a hole


def _squeezed_lattice(rows=21, cols=15, centre_px=(26.0, 24.0), edge_px=(12.0, 11.0)):
    """A grid whose pitch shrinks from ``centre_px`` (u, v) at its middle to ``edge_px`` at its edges.

    As the prism shows the board at close range: the half's median spacing is well below the spacing
    around the reference dot (the middle one here).
    """
    def axis(n, centre, edge):
        k = np.abs(np.arange(n - 1) + 0.5 - (n - 1) / 2) / ((n - 1) / 2)  # 0 in the middle, 1 at the ends
        return np.concatenate(([0.0], np.cumsum(centre + (edge - centre) * k)))

    u = axis(cols, centre_px[0], edge_px[0])
    v = axis(rows, centre_px[1], edge_px[1])
    return np.stack(np.meshgrid(u + 40.0, v + 40.0), axis=-1)


@pytest.mark.parametrize("missing", [(), ((0, -1), (0, 1)), ((-1, 0), (1, 0)), ((0, -1), (0, 1), (-1, 0))])
def test_grid_linking_starts_from_the_spacing_around_the_reference(missing):
    # The calibration review of 2026-12-14: the first lattice vectors took neighbours within 1.4 x the
    # median spacing of the whole half; at close range the reference's lay beyond that, nothing linked,
    # and calibration blamed the focus. Likewise when glare hid the reference's side neighbours.
    lat = _squeezed_lattice()
    rows, cols = lat.shape[:2]
    ref_r, ref_c = rows // 2, cols // 2
    keep = np.ones((rows, cols), bool)
    for dr, dc in missing:
        keep[ref_r + dr, ref_c + dc] = False
    rr, cc = np.nonzero(keep)
    uv = lat[rr, cc]
    spacing = np.sort(np.hypot(*(uv[:, None] - uv[None]).transpose(2, 0, 1)), axis=1)[:, 1]
    assert 1.4 * np.median(spacing) < 24.0  # the reference's nearest neighbours are beyond the old bound
    ref = int(np.flatnonzero((rr == ref_r) & (cc == ref_c))[0])
    links = link_grid(uv, ref)
    linked = links[:, 0] != UNLINKED
    assert linked.mean() > 0.95
    assert np.all(links[linked, 0] == rr[linked] - ref_r) and np.all(links[linked, 1] == cc[linked] - ref_c)


@settings(max_examples=60, deadline=None)
@given(st.floats(0.0, 13.0), st.floats(0.0, 9.0))
def test_lattice_bicubic_invert_round_trip(r, c):
    lat = _curved_lattice(bend=0.003)
    uv = bicubic(lat, np.array([r]), np.array([c]))
    r2, c2 = invert_cubic(lat, uv)
    assert r2[0] == pytest.approx(r, abs=1e-5) and c2[0] == pytest.approx(c, abs=1e-5)
    uvb = bilinear(lat, np.array([r]), np.array([c]))
    rb, cb = invert(lat, uvb)
    assert rb[0] == pytest.approx(r, abs=1e-5) and cb[0] == pytest.approx(c, abs=1e-5)


def test_invert_finds_points_in_a_complete_quad_beside_missing_rows():
    # Regression (review finding 1): Newton started at the nearest dot, and floor() always took the
    # quad to that dot's lower right; with rows 7-9 missing, (5.8, 3.3) starts at dot (6, 3), whose
    # lower-right quad has missing corners, and came back NaN although its own quad (5, 3) is complete.
    lat = _curved_lattice(rows=10, cols=10)
    lat[7:] = np.nan
    for r in (5.8, 5.2, 5.999):
        uv = bilinear(lat, np.array([r]), np.array([3.3]))
        rb, cb = invert(lat, uv)
        assert rb[0] == pytest.approx(r, abs=1e-9) and cb[0] == pytest.approx(3.3, abs=1e-9)
        uvc = bicubic(lat, np.array([r]), np.array([3.3]))
        rc, cc = invert_cubic(lat, uvc)
        assert rc[0] == pytest.approx(r, abs=1e-6) and cc[0] == pytest.approx(3.3, abs=1e-6)
    # The edge shared with the incomplete quad below belongs to the complete quad above.
    assert np.isfinite(bilinear(lat, np.array([6.0]), np.array([3.3]))).all()
    # Still nothing inside the quads that miss a corner.
    uv = _curved_lattice(rows=10, cols=10)[7, 3][None, :]
    assert np.isnan(invert(lat, uv + [0.0, -5.0])[0]).all()


@settings(max_examples=60, deadline=None)
@given(st.integers(0, 2**31 - 1), st.floats(0.05, 0.3))
def test_invert_finds_every_point_inside_a_complete_quad(seed, drop_fraction):
    # Missing dots anywhere: a point inside any quad whose four dots exist must invert exactly,
    # whichever dot Newton starts from.
    rng = np.random.default_rng(seed)
    lat = _curved_lattice(bend=0.002)
    lat[rng.random(lat.shape[:2]) < drop_fraction] = np.nan
    ok = np.isfinite(lat[..., 0])
    quads = np.argwhere(ok[:-1, :-1] & ok[1:, :-1] & ok[:-1, 1:] & ok[1:, 1:])
    assume(len(quads) > 0)
    pick = quads[rng.integers(0, len(quads), 200)]
    r = pick[:, 0] + rng.uniform(0.001, 0.999, 200)
    c = pick[:, 1] + rng.uniform(0.001, 0.999, 200)
    rb, cb = invert(lat, bilinear(lat, r, c))
    np.testing.assert_allclose(rb, r, atol=1e-7)
    np.testing.assert_allclose(cb, c, atol=1e-7)


def test_lattice_never_extrapolates():
    lat = _curved_lattice()
    r, c = invert(lat, np.array([[0.0, 0.0], [5000.0, 80.0]]))
    assert np.all(np.isnan(r)) and np.all(np.isnan(c))


def test_centroid_bias_correction_recovers_the_centre_of_a_curved_map():
    # p(x, y) with curvature, board in mm; the centroid of the image of each
    # disc is computed numerically (area-weighted in the image), then corrected.
    pitch, radius = 20.0, 5.0

    def p(x, y):
        return np.stack([300 + 2.0 * x + 0.004 * x * x + 0.002 * y * y,
                         200 + 2.0 * y + 0.003 * x * y], axis=-1)

    def jac_det(x, y):
        ux, uy = 2.0 + 0.008 * x, 0.004 * y
        vx, vy = 0.003 * y, 2.0 + 0.003 * x
        return ux * vy - uy * vx

    rows, cols = 7, 7
    centroids = np.zeros((rows, cols, 2))
    true = np.zeros((rows, cols, 2))
    t = np.linspace(-radius, radius, 201)
    dx, dy = np.meshgrid(t, t)
    disc = dx**2 + dy**2 <= radius**2
    for i in range(rows):
        for j in range(cols):
            cx, cy = (j - 3) * pitch * 3, (i - 3) * pitch * 3
            x, y = cx + dx[disc], cy + dy[disc]
            w = jac_det(x, y)
            centroids[i, j] = (p(x, y) * w[:, None]).sum(axis=0) / w.sum()
            true[i, j] = p(np.array(cx), np.array(cy))
    corrected = centroid_bias_correction(centroids, pitch * 3, radius)
    raw_err = np.abs(centroids - true).max()
    assert raw_err > 0.05
    # Inside the lattice central differences; at its edge one-sided ones, less exact.
    assert np.abs(corrected - true)[1:-1, 1:-1].max() < 0.1 * raw_err
    assert np.abs(corrected - true).max() < 0.25 * raw_err


def test_dots_detected_on_rendered_boards_land_on_the_trace(small_calibration, rig):
    cs = read_capture_set(small_calibration.captures)
    camera = rig.pinhole(*HALF)
    for z in (600.0, 1200.0):
        entry = cs.calibration_frames(z_mm=z, band="green")[0]
        lat = measure_frame(band_channel(cs.load_image(entry), "green"), cs.target, 0.83 * HALF[0], z)
        pts = DotBoard(cs.target, z).dot_centres_mm().reshape(-1, 3)
        for half, found in ((-1, lat.left), (1, lat.right)):
            truth = project_points(rig, camera, pts, rig.leds["green"].centre_nm, half).reshape(found.shape)
            ok = np.isfinite(found[..., 0])
            assert ok.sum() > 60
            err = np.abs(found - truth)[ok]
            assert np.median(err) < 0.1 and err.max() < 0.5, (z, half, np.median(err), err.max())


@pytest.fixture(scope="module")
def green(small_calibration):
    t = small_calibration.tables
    return t.bands["green"], t.samples["green"], t.target


def test_lookup_kernel_matches_numpy_twin(green, rng):
    tab, samples, _ = green
    g = tab.grid
    n = 40000
    u = rng.uniform(g.u0 - 10, g.u0 + g.step * g.nu + 10, n)
    v = rng.uniform(g.v0 - 10, g.v0 + g.step * g.nv + 10, n)
    d0 = np.nanmedian(tab.disp0)
    d = d0 + rng.uniform(-2.0, tab.xyz.shape[0] * tab.disp_step + 2.0, n) * tab.disp_sign
    fast = lookup_dense(tab, u, v, d)
    ref = dense_lookup_numpy(tab, u, v, d)
    np.testing.assert_array_equal(np.isnan(fast), np.isnan(ref))
    ok = np.isfinite(ref[:, 2])
    assert ok.sum() > 500 and (~ok).sum() > 500  # inside and outside both exercised
    np.testing.assert_allclose(fast[ok], ref[ok], rtol=1e-6, atol=1e-4)


def _calibrated_points(samples, k):
    both = np.isfinite(samples.left[k, ..., 0]) & np.isfinite(samples.right[k, ..., 0])
    rr, cc = np.nonzero(both)
    uv = samples.left[k, rr, cc]
    return rr, cc, uv, samples.right[k, rr, cc, 0] - uv[:, 0]


@pytest.mark.parametrize("k", range(len(CALIB_Z)))
def test_tables_return_the_calibration_distance_at_its_own_dots(green, k):
    tab, samples, target = green
    rr, cc, uv, d = _calibrated_points(samples, k)
    paper = paper_lookup(samples, uv[:, 0], uv[:, 1], d, target)
    ok = np.isfinite(paper[:, 2])
    assert ok.mean() > 0.5
    # The paper's lookup interpolates between its own samples: exact at them.
    np.testing.assert_allclose(paper[ok, 2], CALIB_Z[k], atol=1e-6)
    x, y = target.dot_xy_mm(rr, cc)
    np.testing.assert_allclose(paper[ok, 0], np.asarray(x)[ok], atol=1e-6)
    dense = lookup_dense(tab, uv[:, 0], uv[:, 1], d)
    ok = np.isfinite(dense[:, 2])
    assert ok.mean() > 0.3
    assert np.median(np.abs(dense[ok, 2] - CALIB_Z[k])) < 0.002 * CALIB_Z[k]


@settings(max_examples=80, deadline=None)
@given(st.integers(0, 10**9), st.floats(0.0, 0.999), st.floats(0.0, 0.999), st.floats(0.0, 0.95),
       st.floats(0.001, 0.5))
def test_lookup_is_monotonic_in_disparity(green_tables_for_hypothesis, pick, fu, fv, frac, step):
    tab = green_tables_for_hypothesis
    g = tab.grid
    ok = np.isfinite(np.asarray(tab.disp0))
    quads = np.argwhere(ok[:-1, :-1] & ok[1:, :-1] & ok[:-1, 1:] & ok[1:, 1:])
    j, i = quads[pick % len(quads)]
    u = np.array([g.u0 + (i + fu) * g.step])
    v = np.array([g.v0 + (j + fv) * g.step])
    fv_, fu_ = (v - g.v0) / g.step, (u - g.u0) / g.step
    base = float(bilinear(np.asarray(tab.disp0, float)[..., None], fv_, fu_)[0, 0])
    top = float(bilinear(np.asarray(tab.off_max, float)[..., None], fv_, fu_)[0, 0])
    d1 = base + tab.disp_sign * frac * top
    d2 = base + tab.disp_sign * min(frac * top + step, top)
    a = lookup_dense(tab, u, v, np.array([d1]))[0, 2]
    b = lookup_dense(tab, u, v, np.array([d2]))[0, 2]
    assume(math.isfinite(a) and math.isfinite(b) and d2 != d1)
    assert b > a  # further along the calibrated disparity axis is further away


@pytest.fixture(scope="module")
def green_tables_for_hypothesis(green):
    return green[0]


def test_leave_one_distance_out_states_the_accuracy(small_calibration):
    rows = small_calibration.report["leave_one_distance_out"]
    assert {(r["band"], r["z_mm"]) for r in rows} == {(b, z) for b in ("red", "green", "blue") for z in CALIB_Z}
    for r in rows:
        if r["z_mm"] in (CALIB_Z[0], CALIB_Z[-1]):
            assert r["points"] == 0 and math.isnan(r["median_rel"])
        else:
            assert r["points"] > 30
            # Measured on this half-size rig: ~0.2-0.4 % median (docs: README).
            assert r["median_rel"] < 0.01


def test_tables_load_memory_mapped_and_validated(small_calibration):
    t = load_tables(small_calibration.tables_dir)
    assert isinstance(t.bands["green"].xyz, np.memmap)
    assert (t.width, t.height) == HALF
    meta = json.loads((small_calibration.tables_dir / "tables.json").read_text())
    assert meta["format"] == "prismdepth.tables/1"
    for name, spec in meta["files"].items():
        arr = np.load(small_calibration.tables_dir / name, mmap_mode="r")
        assert list(arr.shape) == spec["shape"] and str(arr.dtype) == spec["dtype"] and len(spec["sha256"]) == 64
    assert meta["z_mm"]["values"] == list(CALIB_Z)
    assert meta["source"]["capture_json_sha256"]
    with pytest.raises(TablesError, match="built for 820x616 frames but capture set x is 1640x1232"):
        t.check_frame_size(1640, 1232, "capture set x")


def test_corrupt_tables_are_refused_naming_the_file(tables_copy):
    # One flipped byte in a table file: its SHA-256 no longer matches.
    p = tables_copy / "green_xyz.npy"
    data = bytearray(p.read_bytes())
    data[-3] ^= 0xFF
    p.write_bytes(bytes(data))
    with pytest.raises(TablesError, match=r"green_xyz\.npy: SHA-256 differs"):
        load_tables(tables_copy)


def test_missing_and_reshaped_table_files(tables_copy):
    (tables_copy / "red_epi.npy").unlink()
    np.save(tables_copy / "blue_disp0.npy", np.zeros((3, 3), np.float32))
    with pytest.raises(TablesError) as info:
        load_tables(tables_copy)
    msg = str(info.value)
    assert "red_epi.npy: missing" in msg
    assert "blue_disp0.npy: tables.json says float32" in msg and "the file holds float32 [3, 3]" in msg
    assert "2 problem(s)" in msg


def test_no_or_foreign_tables_json(tmp_path, tables_copy):
    with pytest.raises(TablesError, match="no tables.json .* calibrate first"):
        load_tables(tmp_path / "nowhere")
    meta = json.loads((tables_copy / "tables.json").read_text())
    meta["format"] = "something/9"
    (tables_copy / "tables.json").write_text(json.dumps(meta))
    with pytest.raises(TablesError,
                       match="expected an object of format 'prismdepth.tables/1', found format 'something/9'"):
        load_tables(tables_copy)
    (tables_copy / "tables.json").write_text("[1, 2, 3]")
    with pytest.raises(TablesError, match="found a JSON list, not an object; this is not a prismdepth table set's "
                                          "tables.json: recalibrate"):
        load_tables(tables_copy)
    (tables_copy / "tables.json").write_text("{not json")
    with pytest.raises(TablesError, match="not JSON"):
        load_tables(tables_copy)
    (tmp_path / "afile").write_text("x")
    with pytest.raises(TablesError, match="afile: is a file; expected a table set's directory"):
        load_tables(tmp_path / "afile")


def test_a_malformed_key_is_named_with_what_was_expected(tables_copy):
    # The audit of 2026-12-14: "missing or malformed key (invalid literal for int() ...)" named neither.
    good = json.loads((tables_copy / "tables.json").read_text())
    for change, needle in ((lambda m: m["image"].update(width="wide"), r"image\.width: expected a whole number of px, "
                            r"found a malformed value \('wide'\); recalibrate"),
                           (lambda m: m.pop("band_tables"), r"band_tables: missing; expected an object of band"),
                           (lambda m: m.update(bands="red"), r"bands: expected a list of band names")):
        meta = json.loads(json.dumps(good))
        change(meta)
        (tables_copy / "tables.json").write_text(json.dumps(meta))
        with pytest.raises(TablesError, match=needle):
            load_tables(tables_copy)


def test_a_text_file_under_a_npy_name_is_not_offered_to_unpickling(tables_copy):
    # np.load reads a file without the .npy header as a pickle and its error suggests allow_pickle=True.
    (tables_copy / "cz.npy").write_text("600 700 800\n")
    with pytest.raises(TablesError, match=r"cz\.npy: not a \.npy file \(it does not start with NumPy's \.npy "
                                          r"header\)") as info:
        load_tables(tables_copy)
    assert "pickle" not in str(info.value)


def test_an_interrupted_calibration_keeps_the_good_tables(small_calibration, tables_copy, monkeypatch):
    from prismdepth.calib.run import run_calibration
    from prismdepth.formats import tables as tables_mod

    before = (tables_copy / "tables.json").read_bytes()
    calls = {"n": 0}
    real_save = np.save

    def failing_save(path, arr, *a, **k):
        calls["n"] += 1
        if calls["n"] == 5:
            raise OSError(28, "No space left on device")
        return real_save(path, arr, *a, **k)

    monkeypatch.setattr(tables_mod.np, "save", failing_save)
    with pytest.raises(OSError, match="No space left"):
        run_calibration(small_calibration.captures, tables_copy, progress=None, plots=False, overwrite=True)
    assert (tables_copy / "tables.json").read_bytes() == before
    load_tables(tables_copy)
    assert not [p for p in tables_copy.parent.iterdir() if p.name.startswith(".")]  # no temp, no staging


def _subset(small_calibration, tmp_path, keep, edit=None, name="subset"):
    cs = read_capture_set(small_calibration.captures)
    frames = []
    for e in cs.frames:
        if keep(e):
            img = cs.load_image(e)
            if edit:
                img = edit(e, img)
            frames.append((FrameEntry(e.file, e.band, z_mm=e.z_mm), img))
    out = tmp_path / name
    write_capture_set(out, width=cs.width, height=cs.height, frames=frames, target=cs.target)
    return read_capture_set(out)


def test_a_missing_band_is_named(small_calibration, tmp_path):
    cs = _subset(small_calibration, tmp_path, lambda e: not (e.band == "blue" and e.z_mm == 900.0))
    with pytest.raises(CalibrationError, match="missing: z=900 blue"):
        collect_samples(cs)


def test_too_few_distances(small_calibration, tmp_path):
    cs = _subset(small_calibration, tmp_path, lambda e: e.z_mm in (600.0, 1200.0))
    with pytest.raises(CalibrationError, match=r"2 calibration distance\(s\) \[600.0, 1200.0\]; need at least 3"):
        collect_samples(cs)


def test_no_reference_dot(small_calibration, tmp_path, rig):
    # Paint the reference dot's white inner dot black in every frame at 900 mm.
    camera = rig.pinhole(*HALF)

    def blacken(e, img):
        if e.z_mm != 900.0:
            return img
        img = img.copy()
        for half in (-1, 1):
            uv = project_points(rig, camera, np.array([[0.0, 0.0, 900.0]]), rig.leds[e.band].centre_nm, half)[0]
            u, v = int(round(uv[0])), int(round(uv[1]))
            img[v - 3:v + 4, u - 3:u + 4] = 0
        return img

    cs = _subset(small_calibration, tmp_path, lambda e: True, edit=blacken)
    with pytest.raises(CalibrationError, match="z=900 mm red: no reference dot .* in the left half") as info:
        collect_samples(cs)
    # Review finding 12: detection never reads target.reference; the message no longer points there.
    assert "target.reference" not in str(info.value) and "inner dot is not washed out" in str(info.value)


def test_a_blank_frame_is_refused(small_calibration, tmp_path):
    def blank(e, img):
        return np.zeros_like(img) if (e.z_mm == 750.0 and e.band == "green") else img

    cs = _subset(small_calibration, tmp_path, lambda e: True, edit=blank)
    with pytest.raises(CalibrationError, match="z=750 mm green: found no dark TIR band"):
        collect_samples(cs)


def test_channel_of_each_band():
    img = np.zeros((2, 2, 3), np.uint16)
    img[..., 2] = 65535
    assert band_channel(img, "blue").max() == pytest.approx(1.0)
    assert band_channel(img, "red").max() == 0.0
    assert CHANNEL == {"red": 0, "green": 1, "blue": 2}


def test_build_refuses_a_single_distance(green):
    _, samples, target = green
    one = samples.without(0).without(0).without(0).without(0)
    with pytest.raises(CalibrationError, match="need samples at 2 or more distances, found 1"):
        build_band_tables(one, target)


# -- run_calibration: destination, quality gate, steps, strict JSON, plots -----------------------------------


@pytest.fixture
def detected(small_calibration, monkeypatch):
    """run_calibration with the small calibration's detection stage replayed (its lattices, its dot counts).

    Detection is the slow part and is tested above; what follows it (steps, building, checks, staging,
    swap, report) runs for real on real files.
    """
    from prismdepth.calib import run as calibrate_mod

    samples = small_calibration.tables.samples
    dots = small_calibration.report["dots"]
    calls = []

    def replay(cs, focal_px_hint=None, progress=None):
        calls.append(focal_px_hint)
        return dict(samples), {"dots": dots}

    monkeypatch.setattr(calibrate_mod, "collect_samples", replay)
    return calls


def _hidden(dest):
    return [p.name for p in dest.parent.iterdir() if p.name.startswith(".")]


def test_an_existing_set_is_replaced_only_with_overwrite(small_calibration, tables_copy, detected):
    # Regression (review finding 4): write_tables defaulted to overwrite=True, so any run replaced a good set;
    # now the refusal comes before any work, names the parameter and the flag, and changes nothing.
    from prismdepth.calib.run import run_calibration

    before = (tables_copy / "tables.json").read_bytes()
    with pytest.raises(TablesError, match=r"already holds a table set; expected a new directory, or overwrite=True "
                                          r"to replace it \(command line: prismdepth calibrate --overwrite\); "
                                          r"nothing was changed"):
        run_calibration(small_calibration.captures, tables_copy, progress=None, plots=False)
    assert detected == [] and (tables_copy / "tables.json").read_bytes() == before
    tables, report = run_calibration(small_calibration.captures, tables_copy, progress=None, plots=False,
                                     overwrite=True)
    assert (tables_copy / "tables.json").read_bytes() != before  # a new creation time at least
    assert tables.root == tables_copy and report["tables"] == str(tables_copy)
    assert (tables_copy / "report.json").is_file() and not _hidden(tables_copy)
    (tables_copy.parent / "other").mkdir()
    (tables_copy.parent / "other" / "notes.txt").write_text("mine")
    with pytest.raises(TablesError, match="exists and is not a table set"):
        run_calibration(small_calibration.captures, tables_copy.parent / "other", progress=None, overwrite=True)


def test_tables_that_fail_the_checks_never_replace_a_good_set(small_calibration, tables_copy, detected,
                                                              monkeypatch):
    # Regression (review finding 4): there was no quality gate, so a run that calibrated nothing wrote
    # all-NaN tables over a good set. Here the build of every band is made to calibrate no grid node.
    import dataclasses

    from prismdepth.calib import run as calibrate_mod
    from prismdepth.calib.run import run_calibration

    before = (tables_copy / "tables.json").read_bytes()
    with pytest.raises(CalibrationError,
                       match=r"(?s)not installed \(the table set there is untouched\).*green at 900 mm: "
                             r"leave-one-distance-out median \|dZ\|/Z 0\.\d\d %, expected at most"):
        run_calibration(small_calibration.captures, tables_copy, progress=None, plots=False, overwrite=True,
                        max_loo_median_rel=1e-9)
    real_build = calibrate_mod.build_band_tables

    def nothing_calibrated(*a, **k):
        t = real_build(*a, **k)
        return dataclasses.replace(t, disp0=np.full_like(t.disp0, np.nan))

    monkeypatch.setattr(calibrate_mod, "build_band_tables", nothing_calibrated)
    with pytest.raises(CalibrationError, match=r"green: 0\.0% of the table grid calibrated, expected at least 1%"):
        run_calibration(small_calibration.captures, tables_copy, progress=None, plots=False, overwrite=True)
    assert (tables_copy / "tables.json").read_bytes() == before and not _hidden(tables_copy)
    load_tables(tables_copy)


def test_tables_and_report_are_strict_json_with_null_for_nan(small_calibration, tables_copy):
    # Regression (review finding 7): both files were written with allow_nan=True; the end distances'
    # leave-one-out rows always hold NaN, so the files held bare NaN tokens (invalid JSON elsewhere).
    def refuse(token):
        raise ValueError(f"bare {token} in JSON")

    for name, rows_of in (("tables.json", lambda d: d["quality"]["leave_one_distance_out"]),
                          ("report.json", lambda d: d["leave_one_distance_out"])):
        doc = json.loads((small_calibration.tables_dir / name).read_text(), parse_constant=refuse)
        assert [r["median_rel"] for r in rows_of(doc) if r["z_mm"] == CALIB_Z[0]] == [None, None, None]
    # Read back, null is NaN again; and a set written before (bare NaN) still loads the same way.
    rows = load_tables(small_calibration.tables_dir).meta["quality"]["leave_one_distance_out"]
    assert all(math.isnan(r["median_rel"]) for r in rows if r["z_mm"] == CALIB_Z[0])
    p = tables_copy / "tables.json"
    p.write_text(json.dumps(_with_nan(json.loads(p.read_text())), allow_nan=True))
    assert "NaN" in p.read_text()
    rows = load_tables(tables_copy).meta["quality"]["leave_one_distance_out"]
    assert all(math.isnan(r["median_rel"]) for r in rows if r["z_mm"] == CALIB_Z[0])


def _with_nan(meta):
    for r in meta["quality"]["leave_one_distance_out"]:
        for k, v in r.items():
            if v is None:
                r[k] = float("nan")
    return meta


@pytest.mark.parametrize(("flag", "value", "match"), [
    ("--disp-step", "0", r"disp_step_px \(--disp-step\): expected a finite number of px >= 0\.01, found 0\.0"),
    ("--disp-step", "-0.5", r"disp_step_px \(--disp-step\): expected .* found -0\.5"),
    ("--disp-step", "0.0001", r"disp_step_px \(--disp-step\): expected .* >= 0\.01, found 0\.0001"),
    ("--grid-step", "0", r"grid_step_px \(--grid-step\): expected a finite number of px >= 1, found 0\.0"),
    ("--grid-step", "nan", r"grid_step_px \(--grid-step\): expected .* found nan"),
])
def test_bad_table_steps_are_refused_before_detection(small_calibration, tmp_path, flag, value, match):
    # Regression (review finding 8): the steps reached the table builder unchecked, after minutes of
    # detection: disp step 0 -> ZeroDivisionError, grid step 0 -> ValueError (NaN to int), -0.5 -> negative
    # dimensions. Now the CLI reports them at once, as its own error, and writes nothing.
    import os
    import subprocess
    import sys

    env = {**os.environ, "PYTHONPATH": os.pathsep.join(p for p in sys.path if p)}
    run = subprocess.run([sys.executable, "-m", "prismdepth", "calibrate", "--captures",
                          str(small_calibration.captures), "--out", str(tmp_path / "t"), flag, value, "--no-plots"],
                         capture_output=True, text=True, timeout=300, env=env)
    assert run.returncode == 2, run.stderr
    assert re.search("prismdepth calibrate: error: " + match, run.stderr), run.stderr
    assert "Traceback" not in run.stderr and "calibrating from" not in run.stderr  # no detection started
    assert not (tmp_path / "t").exists()


def test_a_table_too_large_is_refused_before_it_is_built(small_calibration, tmp_path, detected, monkeypatch):
    from prismdepth.calib import run as calibrate_mod
    from prismdepth.calib.run import run_calibration

    monkeypatch.setattr(calibrate_mod, "build_band_tables", lambda *a, **k: pytest.fail("built anyway"))
    with pytest.raises(CalibrationError, match=r"red: grid step 1 px and disparity step 0\.01 px would make a depth "
                                               r"table of [\d,]+ MiB; expected at most 1,024 MiB per band"):
        run_calibration(small_calibration.captures, tmp_path / "t", grid_step_px=1.0, disp_step_px=0.01,
                        progress=None, plots=False)
    assert not (tmp_path / "t").exists()


@pytest.mark.parametrize("ref_row", [0, 1, 29, 30])
def test_plots_with_the_reference_dot_near_the_board_edge(small_calibration, tmp_path, ref_row):
    # Regression (review finding 9): the Figure-20 plot read rows ref_row +- 2 unchecked: ref_row >= rows - 2
    # raised IndexError after the tables were installed (report.json never written), ref_row <= 1 wrapped
    # round to a dot on the other side of the board.
    import dataclasses

    pytest.importorskip("matplotlib")
    from prismdepth.calib.run import _plots

    cs = read_capture_set(small_calibration.captures)
    cs = dataclasses.replace(cs, target=dataclasses.replace(cs.target, ref_row=ref_row))
    rows = small_calibration.report["leave_one_distance_out"]
    assert _plots(tmp_path, cs, small_calibration.tables.samples, rows) == [
        "disparity_vs_distance.png", "coverage.png", "leave_one_out.png"]


def test_a_failing_plot_costs_neither_the_tables_nor_the_report(small_calibration, tmp_path, detected,
                                                                monkeypatch):
    from prismdepth.calib import run as calibrate_mod
    from prismdepth.calib.run import run_calibration

    def broken(*a, **k):
        raise IndexError("index 31 is out of bounds for axis 1 with size 31")

    monkeypatch.setattr(calibrate_mod, "_plots", broken)
    tables, report = run_calibration(small_calibration.captures, tmp_path / "t", progress=None, plots=True)
    on_disk = json.loads((tmp_path / "t" / "report.json").read_text())
    assert on_disk["plots"] == [] and on_disk["plots_error"].startswith("IndexError: index 31")
    assert on_disk["table_id"] == tables.table_id


# -- detection: dot size from the focal-length hint, the reference dot, the declared grid, messages ----------


def test_dots_larger_than_the_focal_hint_allows_are_reported_with_their_size(small_calibration, detected, tmp_path):
    # Regression (review finding 5): the hint 0.83 x width bounds the dot size; through a lens narrower
    # than ~34 degrees every dot was rejected and the message blamed target.reference. A hint a third of
    # the truth is the same situation on these frames.
    from prismdepth.calib.run import run_calibration

    cs = read_capture_set(small_calibration.captures)
    channel = band_channel(cs.load_image(cs.calibration_frames(z_mm=600.0, band="green")[0]), "green")
    f = 0.83 * HALF[0]
    with pytest.raises(CalibrationError, match=r"z=600: the left half has \d+ dots of the expected size \(at most "
                                               r"5\.7 px across: 10 mm dots at 600 mm with a focal length of 227 px\), "
                                               r"but \d+ dot-like blobs of \d+\.\d px .*pass its focal length in "
                                               r"pixels at this frame size, focal_px_hint .*--focal-px; about \d+ px"):
        measure_frame(channel, cs.target, f / 3, 600.0, where="z=600")
    assert measure_frame(channel, cs.target, f, 600.0).dots_left > 60
    # run_calibration hands the hint to detection (livecalib passes its rig's focal length through it).
    run_calibration(small_calibration.captures, tmp_path / "t", focal_px_hint=1234.0, progress=None, plots=False)
    assert detected == [1234.0]


def _paint_inner_dot(rig, e, img, y_mm):
    camera = rig.pinhole(*HALF)
    img = img.copy()
    for half in (-1, 1):
        u, v = np.rint(project_points(rig, camera, np.array([[0.0, y_mm, e.z_mm]]), rig.leds[e.band].centre_nm,
                                      half)[0]).astype(int)
        white = img[v - 8:v + 9, u - 8:u + 9].reshape(-1, 3).max(axis=0)
        img[v - 2:v + 3, u - 2:u + 3] = white  # a 5-px inner dot, as the reference has at 600 mm
    return img


def test_two_reference_candidates_are_refused(small_calibration, tmp_path, rig):
    # Regression (review finding 11): the reference was the blob with the largest hole, however close the
    # runner-up; a second dot with a white mark (glare, a print flaw) could index the whole grid from it.
    cs = _subset(small_calibration, tmp_path, lambda e: e.z_mm == 900.0 or e.z_mm in (600.0, 1200.0),
                 edit=lambda e, img: _paint_inner_dot(rig, e, img, 40.0) if e.z_mm == 600.0 else img)
    with pytest.raises(CalibrationError, match=r"z=600 mm red: 2 dots in the left half look like the reference dot "
                                               r"\(a hole of \d+% and \d+% of their area\): .*expected one clearly"):
        collect_samples(cs)


def test_a_target_smaller_than_the_board_is_refused(small_calibration, tmp_path):
    # Regression (review finding 11): dots linked outside the declared rows x cols were dropped silently.
    import dataclasses

    cs = read_capture_set(small_calibration.captures)
    small = dataclasses.replace(cs.target, rows=15, ref_row=7)
    frames = [(FrameEntry(e.file, e.band, z_mm=e.z_mm), cs.load_image(e)) for e in cs.frames if e.z_mm <= 900.0]
    write_capture_set(tmp_path / "s", width=cs.width, height=cs.height, frames=frames, target=small)
    with pytest.raises(CalibrationError, match=r"z=600 mm red: \d+ of the \d+ dots linked in the left half fall "
                                               r"outside the declared 15 x 21 grid \(they reach rows -\d+\.\.\d+, .*"
                                               r"check its rows, cols and reference row/col"):
        collect_samples(read_capture_set(tmp_path / "s"))


def test_a_whole_band_missing_is_named_as_such(small_calibration, tmp_path):
    # Review finding 12: with no blue frame at all, the message listed every distance and suggested
    # dropping a distance.
    cs = _subset(small_calibration, tmp_path, lambda e: e.band != "blue")
    with pytest.raises(CalibrationError, match=r"band blue: no frames; expected a frame lit by each of red, green, "
                                               r"blue at every distance"):
        collect_samples(cs)


def test_calibrate_cli_replaces_a_set_only_with_overwrite(small_calibration, tables_copy, capsys):
    from prismdepth.cli.main import main

    before = (tables_copy / "tables.json").read_bytes()
    args = ["calibrate", "--captures", str(small_calibration.captures), "--out", str(tables_copy), "--no-plots"]
    assert main(args) == 2
    assert "--overwrite" in capsys.readouterr().err
    assert (tables_copy / "tables.json").read_bytes() == before  # refused before any work: the set is untouched
    assert main(args + ["--overwrite", "--focal-px", "680"]) == 0
    assert "wrote tables" in capsys.readouterr().out
    assert load_tables(tables_copy).table_id
    with pytest.raises(SystemExit):
        main(args + ["--overwrite", "--focal-px", "-3"])
    assert "expected a positive, finite number" in capsys.readouterr().err


def _loo_row(band, z, points, rel=0.002):
    nan = math.nan
    return {"band": band, "z_mm": z, "points": points, "median_rel": rel if points else nan,
            "rms_rel": rel if points else nan, "max_abs_mm": 1.0 if points else nan,
            "rms_xy_mm": 0.5 if points else nan}


def test_an_interior_distance_nothing_could_be_predicted_at_is_named_not_called_an_end(tmp_path):
    # The calibration review of 2026-12-14: every row without points was printed as "an end of the range",
    # and the check let an interior distance without a single predicted dot pass while another had some.
    from prismdepth.calib.run import _check_quality, format_loo

    rows = [_loo_row("red", 600, 0), _loo_row("red", 800, 0), _loo_row("red", 1000, 40), _loo_row("red", 1200, 0)]
    text = format_loo(rows).splitlines()
    assert "an end of the range" in text[2] and "an end of the range" in text[5]
    assert "800" in text[3] and "(no dot could be predicted from the other distances)" in text[3]
    with pytest.raises(CalibrationError, match=r"red at 800 mm: no dot could be predicted from the other "
                                               r"distances") as info:
        _check_quality(tmp_path / "t", {"red": 0.3}, rows, 0.01, 0.05)
    assert "1000" not in str(info.value) and "nothing was written" in str(info.value)
    _check_quality(tmp_path / "t", {"red": 0.3}, [rows[0], rows[2], rows[3]], 0.01, 0.05)  # ends alone: fine


def test_a_frame_labelled_with_the_wrong_band_is_refused(small_calibration, tmp_path):
    # The calibration review of 2026-12-14: red and green swapped in capture.json calibrated "fine"
    # (leave-one-out 0.35 %) into tables under which no real red or green point got a depth.
    import shutil

    from prismdepth.calib.run import run_calibration

    captures = tmp_path / "captures"
    shutil.copytree(small_calibration.captures, captures)
    for p in [captures, *captures.iterdir()]:
        p.chmod(0o755 if p.is_dir() else 0o644)
    doc = json.loads((captures / "capture.json").read_text())
    swap = {"red": "green", "green": "red"}
    for f in doc["frames"]:
        f["band"] = swap.get(f["band"], f["band"])
    (captures / "capture.json").write_text(json.dumps(doc))
    with pytest.raises(CalibrationError, match=r"z0600_green\.png \(z = 600 mm\): labelled red but lit by green, "
                                               r"to judge by its colours .*fix its band in capture\.json"):
        run_calibration(captures, tmp_path / "t", progress=None, plots=False)
    assert not (tmp_path / "t").exists()
