"""Calibration: dot detection, grid linking, lattice interpolation, tables, the
leave-one-distance-out report, the table format and every bad-input case."""

from __future__ import annotations

import json
import math

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from conftest import CALIB_Z, HALF
from prismdepth.calib import (
    CHANNEL,
    band_channel,
    build_band_tables,
    collect_samples,
    dense_lookup_numpy,
    measure_frame,
    paper_lookup,
)
from prismdepth.capture import FrameEntry, read_capture_set, write_capture_set
from prismdepth.design import project_points
from prismdepth.errors import CalibrationError, TablesError
from prismdepth.grid import UNLINKED, centroid_bias_correction, link_grid
from prismdepth.lattice import bicubic, bilinear, invert, invert_cubic
from prismdepth.lookup import lookup_dense
from prismdepth.scene import DotBoard
from prismdepth.tables import load_tables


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
    with pytest.raises(TablesError, match="expected format 'prismdepth.tables/1', found 'something/9'"):
        load_tables(tables_copy)
    (tables_copy / "tables.json").write_text("{not json")
    with pytest.raises(TablesError, match="not JSON"):
        load_tables(tables_copy)


def test_an_interrupted_calibration_keeps_the_good_tables(small_calibration, tables_copy, monkeypatch):
    from prismdepth import tables as tables_mod
    from prismdepth.calibrate import run_calibration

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
        run_calibration(small_calibration.captures, tables_copy, progress=None, plots=False)
    assert (tables_copy / "tables.json").read_bytes() == before
    load_tables(tables_copy)
    assert not [p for p in tables_copy.parent.iterdir() if p.name.startswith(".tables.tmp")]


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
    with pytest.raises(CalibrationError, match="z=900 mm red: no reference dot .* in the left half"):
        collect_samples(cs)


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
