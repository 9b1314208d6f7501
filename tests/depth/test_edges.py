"""The depth-edge guard (prismdepth.depth.edges): its count kernel against the numpy twin, what it drops
on synthetic steps and planes, and what it does to fused points of a rendered scene."""

from __future__ import annotations

import numpy as np
import pytest

from helpers import z_errors
from prismdepth.depth.band import depth_band
from prismdepth.depth.cycle import fuse_results
from prismdepth.depth.edges import default_guard_radius_px, edge_conflicts, guard_depth_edges
from prismdepth.depth.fuse import BandPoints, FusedPoints
from prismdepth.depth.params import DepthParams
from reference import edge_conflicts_reference

BANDS = ("green", "red", "blue")


def _two_level_cloud(rng, n, width=300.0, height=200.0):
    """Points over a (width x height) px image: a near surface (700 mm) left of u = 120, a wall
    (1100 mm) right of it, 1 % noise, and the awkward cases: NaN depths, NaN positions, duplicates."""
    uv = np.column_stack([rng.uniform(0, width, n), rng.uniform(0, height, n)])
    z = np.where(uv[:, 0] < 120, 700.0, 1100.0) * (1 + rng.normal(0, 0.01, n))
    z[:7] = np.nan
    uv[7:10] = np.nan
    uv[10:15] = uv[15]
    z[10:15] = z[15]
    return uv, z


@pytest.mark.parametrize("radius_px", [1.5, 7.0, 19.0, 60.0, 0.01])
def test_conflict_counts_match_reference(rng, radius_px):
    ref_uv, ref_z = _two_level_cloud(rng, 4000)
    q_uv, q_z = _two_level_cloud(rng, 900)
    q_uv[20:25] = (-500.0, 1e4)  # far outside the references' grid: no neighbours
    q_uv[25:30] = ref_uv[100:105]  # on top of a reference point (distance 0)
    got = edge_conflicts(q_uv, q_z, ref_uv, ref_z, radius_px, 0.10)
    want = edge_conflicts_reference(q_uv, q_z, ref_uv, ref_z, radius_px, 0.10)
    np.testing.assert_array_equal(got, want)
    assert got.dtype == np.int64
    assert np.all(got[:10] == 0) and np.all(got[20:25] == 0)  # NaN depth or position; far away
    if radius_px >= 7.0:
        assert np.count_nonzero(got) > 10  # the step at u = 120 is seen (28 of 900 queries at 7 px)
    # Shared by threads (contiguous chunks of the queries, sharing the references' buckets): the same.
    q_many = np.concatenate([q_uv] * 3)
    z_many = np.concatenate([q_z] * 3)
    np.testing.assert_array_equal(edge_conflicts(q_many, z_many, ref_uv, ref_z, radius_px, 0.10, threads=2),
                                  np.concatenate([got] * 3))


def test_conflict_counts_do_not_depend_on_where_the_image_is(rng):
    # The cells' boundaries are multiples of their side (depth/buckets.py), not at the references' corner:
    # points straddling the origin, or far from it, are counted as the twin counts them.
    ref_uv, ref_z = _two_level_cloud(rng, 3000)
    q_uv, q_z = _two_level_cloud(rng, 600)
    for offset in ((-150.0, -100.0), (1e4 + 0.123, 7e3 - 0.456), (-3e4, 2e4)):
        got = edge_conflicts(q_uv + offset, q_z, ref_uv + offset, ref_z, 9.5, 0.1)
        want = edge_conflicts_reference(q_uv + offset, q_z, ref_uv + offset, ref_z, 9.5, 0.1)
        np.testing.assert_array_equal(got, want)
        assert np.count_nonzero(got) > 10


def test_conflict_count_includes_points_exactly_at_the_radius():
    # (3, 4) is exactly 5 px from the origin; rounding in the cell gaps must not skip it.
    ref_uv = np.array([[3.0, 4.0], [-3.0, -4.0], [5.0, 0.0], [0.0, -5.0], [5.0, 0.01], [40.0, 40.0]])
    ref_z = np.full(6, 2000.0)
    got = edge_conflicts(np.zeros((1, 2)), np.array([1000.0]), ref_uv, ref_z, 5.0, 0.1)
    assert got.tolist() == [4]
    assert got.tolist() == edge_conflicts_reference(np.zeros((1, 2)), [1000.0], ref_uv, ref_z, 5.0, 0.1).tolist()
    assert edge_conflicts(np.zeros((0, 2)), np.zeros(0), ref_uv, ref_z, 5.0, 0.1).shape == (0,)
    assert edge_conflicts(np.zeros((2, 2)), np.ones(2), np.zeros((0, 2)), np.zeros(0), 5.0, 0.1).tolist() == [0, 0]


def test_depths_at_the_tolerance_are_counted_as_the_twin_counts_them(rng):
    # Cells are skipped by their depth range; one with depths at (or a hair past) the query's
    # tolerance must still be read point by point.
    q_z = 1000.0
    ref_uv = rng.uniform(-10, 10, (400, 2))
    ref_z = rng.choice([q_z, q_z * 1.1, q_z * 0.9, np.nextafter(q_z * 1.1, np.inf), np.nan,
                        np.nextafter(q_z * 0.9, 0.0), q_z * 1.0999999], 400)
    q_uv = rng.uniform(-8, 8, (50, 2))
    got = edge_conflicts(q_uv, np.full(50, q_z), ref_uv, ref_z, 6.0, 0.1)
    want = edge_conflicts_reference(q_uv, np.full(50, q_z), ref_uv, ref_z, 6.0, 0.1)
    np.testing.assert_array_equal(got, want)
    assert got.max() > 0


@pytest.mark.parametrize("kwargs, pattern", [
    ({"radius_px": 0.0}, "radius must be a finite number of px > 0"),
    ({"radius_px": float("nan")}, "radius must be a finite number of px > 0"),
    ({"tol_rel": -0.1}, "tolerance must be a finite fraction of the depth > 0"),
])
def test_bad_guard_parameters_are_refused(kwargs, pattern):
    args = {"radius_px": 5.0, "tol_rel": 0.1, **kwargs}
    with pytest.raises(ValueError, match=pattern):
        edge_conflicts(np.zeros((1, 2)), np.ones(1), np.zeros((1, 2)), np.ones(1), **args)
    with pytest.raises(ValueError, match="one depth per point: 1 query points with 2 depths"):
        edge_conflicts(np.zeros((1, 2)), np.ones(2), np.zeros((1, 2)), np.ones(1), 5.0, 0.1)


def _bands_and_fused(rng, z_of_uv, outliers=()):
    """Three bands sampled once per 5 x 5 px block over 400 x 300 px, 1 % noise, and the green points as
    the fused ones. ``outliers``: (u, v, z) false matches put into every band at the same pixel."""
    g = np.stack(np.meshgrid(np.arange(2.5, 400, 5.0), np.arange(2.5, 300, 5.0)), -1).reshape(-1, 2)
    bands = []
    for name in BANDS:
        uv = g + rng.uniform(-2, 2, g.shape)
        z = z_of_uv(uv) * (1 + rng.normal(0, 0.01, len(uv)))
        for u, v, zo in outliers:
            k = int(np.argmin(np.hypot(*(uv - (u, v)).T)))
            uv[k], z[k] = (u, v), zo
        xyz = np.column_stack([uv * z[:, None] / 1250.0, z])
        bands.append(BandPoints(name, uv[:, 0], uv[:, 1], xyz, 0.005))
    green = bands[0]
    n = len(green)
    fused = FusedPoints(green.u_px.astype(np.float32), green.v_px.astype(np.float32),
                        green.xyz_mm.astype(np.float32), np.full(n, 3, np.uint8), np.ones(n, np.float32),
                        np.zeros(n, np.uint8))
    return bands, fused


def test_guard_drops_a_band_on_both_sides_of_a_depth_step(rng):
    bands, fused = _bands_and_fused(rng, lambda uv: np.where(uv[:, 0] < 200, 700.0, 1100.0))
    radius = default_guard_radius_px(6, 5)
    assert radius == 19.0
    keep = guard_depth_edges(fused, bands, radius)
    gap = np.abs(fused.u_px - 200.0)
    assert np.all(keep[gap > radius])  # beyond the radius there is nothing of the other surface
    assert not np.any(keep[gap < 5.0])  # points whose patch (radius 6) straddles the step
    # Where it stops between: four band points of the other surface in the disc (min_points = bands + 1).
    assert 5.0 < gap[~keep].max() <= radius


def test_guard_keeps_a_plane_and_drops_only_false_matches_repeated_in_every_band(rng):
    outliers = [(100.0, 100.0, 1000.0), (250.0, 150.0, 600.0), (252.0, 154.0, 600.0)]  # one single, one pair
    bands, fused = _bands_and_fused(rng, lambda uv: 800.0 + 0.2 * uv[:, 0], outliers)  # a slanted plane
    keep = guard_depth_edges(fused, bands, 19.0)
    near = np.zeros(len(fused), bool)
    for u, v, _ in outliers:
        near |= np.hypot(fused.u_px - u, fused.v_px - v) < 0.5
    assert near.sum() == 3
    assert not np.any(keep[near])  # the false matches: their neighbourhood disagrees
    # Their neighbours see three (a single) or six (a pair) band points of another depth: the pair's
    # neighbours reach min_points = 4 and go; the single's do not.
    single = np.hypot(fused.u_px - 100.0, fused.v_px - 100.0) < 19.0
    assert np.all(keep[single & ~near])
    assert np.mean(keep[~near]) > 0.98


def test_select_keeps_order_and_refuses_a_wrong_mask():
    f = FusedPoints(np.arange(4, dtype=np.float32), np.zeros(4, np.float32), np.zeros((4, 3), np.float32),
                    np.full(4, 2, np.uint8), np.ones(4, np.float32), None)
    sub = f.select(np.array([True, False, True, True]))
    assert sub.u_px.tolist() == [0.0, 2.0, 3.0] and sub.source is None and len(sub) == 3
    with pytest.raises(ValueError, match=r"bool mask of shape \(4,\), got \(3,\)"):
        f.select(np.ones(3, bool))


def test_guard_on_the_default_scene_removes_the_edge_errors(small_calibration, small_scene):
    """The default scene (a sphere and a box before a wall) at half size, fused with and without the guard."""
    from prismdepth.formats.capture import read_capture_set

    cs = read_capture_set(small_scene.captures)
    frames = next(iter(cs.scene_cycles().values()))
    per_band = {b: depth_band(small_calibration.tables, b, cs.load_image(frames[b][0])) for b in BANDS}
    off = fuse_results(per_band, DepthParams(edge_guard=False))
    on = fuse_results(per_band)
    assert np.all(off.source == 0) and np.all(on.source == 0)  # green anchors: green's truth scores them all
    rel_off = z_errors(off.u_px, off.v_px, off.xyz_mm[:, 2], small_scene.truth_xyz_mm)
    rel_on = z_errors(on.u_px, on.v_px, on.xyz_mm[:, 2], small_scene.truth_xyz_mm)
    rms_off, rms_on = np.sqrt(np.mean(rel_off**2)), np.sqrt(np.mean(rel_on**2))
    # Measured (820x616, seed 5): RMS 7.6 -> 2.8 %, > 5 %: 10.7 -> 0.8 %, median 1.19 -> 0.97 %,
    # points 524 -> 240. At half size a 19 px guard band is twice as wide in the scene as at full
    # size, so it costs more points than on bench-a/b (~75-80 % kept there).
    assert rms_on < 0.5 * rms_off
    assert np.mean(rel_on > 0.05) < 0.25 * np.mean(rel_off > 0.05)
    assert np.median(rel_on) <= np.median(rel_off)
    assert len(on) > 0.35 * len(off)
    # Only points are dropped, none moved: the guarded set is a subset of the unguarded one.
    key_off = set(zip(off.u_px.tolist(), off.v_px.tolist(), off.xyz_mm[:, 2].tolist()))
    assert all(k in key_off for k in zip(on.u_px.tolist(), on.v_px.tolist(), on.xyz_mm[:, 2].tolist()))
