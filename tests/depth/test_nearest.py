"""Nearest object on sparse points (paper 001 section IV's segmentation and centre of gravity)."""

import json

import numpy as np
import pytest

from prismdepth.depth.nearest import nearest_object


def _scene(rng):
    # A wall at 1000 mm, a sphere of radius 60 mm centred at (30, -20, 700), and a few isolated false points nearer.
    wx, wy = np.meshgrid(np.arange(-200, 200, 4.0), np.arange(-150, 150, 4.0))
    wall = np.column_stack([wx.ravel(), wy.ravel(), np.full(wx.size, 1000.0)])
    d = rng.normal(size=(800, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    d = d[d[:, 2] < 0]  # the half facing the camera
    sphere = np.array([30.0, -20.0, 700.0]) + 60.0 * d
    noise = np.array([[-150.0, 100.0, 450.0], [120.0, -90.0, 520.0], [0.0, 0.0, 480.0]])
    return np.concatenate([wall, sphere, noise]), sphere


def test_finds_the_sphere_not_the_noise_nor_the_wall(rng):
    pts, sphere = _scene(rng)
    # Random points on the sphere leave gaps wider than the default link (3x the wall's 4 mm spacing).
    ob = nearest_object(pts[:, 0], pts[:, 1], pts[:, 2], link_mm=25.0)
    assert ob.found and ob.points == len(sphere)
    np.testing.assert_allclose(ob.centroid_mm, sphere.mean(axis=0), atol=1e-9)
    assert ob.extent_min_mm[2] >= 640 - 1e-9 and ob.extent_max_mm[2] <= 700 + 1e-9
    assert 640 <= ob.near_mm <= 660
    assert set(ob.indices) == set(range(len(pts) - len(sphere) - 3, len(pts) - 3))


def test_roi_and_band(rng):
    pts, _ = _scene(rng)
    # With the ROI beyond the sphere, the wall is the nearest object.
    ob = nearest_object(*pts.T, z_min_mm=800, z_max_mm=1200)
    assert ob.found and ob.centroid_mm[2] == pytest.approx(1000.0)
    # The band cuts the sphere to its front 20 mm.
    ob = nearest_object(*pts.T, band_mm=20.0, link_mm=25.0)
    assert ob.found and ob.extent_max_mm[2] <= ob.near_mm + 20.0


def test_nothing_found_is_reported_not_raised(rng):
    ob = nearest_object(np.zeros(3), np.zeros(3), np.array([500.0, np.nan, 900.0]))
    assert not ob.found and ob.points == 0
    d = ob.to_dict()
    assert d["centroid_mm"] == [None, None, None]
    json.dumps(d)  # a topic payload must serialise


def test_to_dict_is_small_json(rng):
    pts, _ = _scene(rng)
    d = nearest_object(*pts.T).to_dict()
    assert set(d) == {"found", "centroid_mm", "extent_min_mm", "extent_max_mm", "near_mm", "points"}
    assert json.loads(json.dumps(d))["found"] is True


def test_bad_input_says_what_was_expected():
    with pytest.raises(ValueError, match="one length"):
        nearest_object(np.zeros(3), np.zeros(2), np.zeros(3))
    with pytest.raises(ValueError, match="band_mm must be > 0"):
        nearest_object(np.zeros(3), np.zeros(3), np.zeros(3), band_mm=0)


# ---------------------------------------------------------------------------
# Without scipy, the same results: the numba searches against the scipy version (tests/reference.py)


def _clouds(rng):
    """Seeded clouds as the depth path sees them and worse: a noisy wall with blobs before it, stray points,
    NaNs, duplicates, a regular grid (pairs exactly at the link distance), a flat and a collinear cloud,
    and two clusters far apart (a lone point's search falls back to reading every point)."""
    wall = np.column_stack([rng.uniform(-300, 300, 2500), rng.uniform(-200, 200, 2500), rng.normal(1000, 2, 2500)])
    blobs = [rng.normal(c, s, (m, 3)) for c, s, m in (((0, 0, 600), 20, 300), ((100, 50, 650), 15, 200),
                                                        ((-120, -40, 800), 30, 400))]
    stray = rng.uniform((-300, -200, 400), (300, 200, 1100), (60, 3))
    mixed = np.concatenate([wall, *blobs, stray])
    mixed[rng.random(len(mixed)) < 0.01] = np.nan
    mixed[100:110] = mixed[110]
    gx, gy = np.meshgrid(np.arange(-100, 100, 4.0), np.arange(-60, 60, 4.0))
    grid = np.column_stack([gx.ravel(), gy.ravel(), np.full(gx.size, 900.0)])
    line = np.column_stack([np.linspace(0, 50, 80), np.zeros(80), np.full(80, 700.0)])
    far = np.concatenate([rng.normal((0, 0, 800), 5, (200, 3)), [[5e4, 5e4, 3e4]],
                          rng.normal((9e3, 0, 900), 5, (50, 3))])
    return {"mixed": mixed[rng.permutation(len(mixed))], "grid": grid, "line": line, "far": far}


def test_nearest_distances_are_ckdtrees_neighbours_bit_for_bit(rng):
    from prismdepth.depth.nearest import nearest_distances
    from reference import nearest_distances_reference

    for name, p in _clouds(rng).items():
        p = p[np.all(np.isfinite(p), axis=1)]
        got = nearest_distances(p)
        np.testing.assert_array_equal(got, nearest_distances_reference(p), err_msg=name)
    assert nearest_distances(np.array([[1.0, 2.0, 3.0]])).tolist() == [np.inf]  # alone
    assert nearest_distances(np.ones((3, 3))).tolist() == [0.0, 0.0, 0.0]  # duplicates
    assert nearest_distances(np.zeros((0, 3))).shape == (0,)


def test_link_components_are_scipys(rng):
    from prismdepth.depth.nearest import link_components
    from reference import link_components_reference

    for name, p in _clouds(rng).items():
        p = p[np.all(np.isfinite(p), axis=1)]
        # 4.0 on the regular grid: pairs exactly at the link distance are linked (<=), as query_pairs does.
        for link in (0.0, 1.0, 4.0, 12.0, 40.0, 1e5):
            got = link_components(p, link)
            want = link_components_reference(p, link)
            np.testing.assert_array_equal(got, want, err_msg=f"{name}, link {link}")  # the same numbering too
    assert link_components(np.zeros((4, 3)) + [[0, 0, 0], [1, 0, 0], [5, 0, 0], [9, 9, 9]], np.inf).tolist() == [0] * 4
    assert link_components(np.ones((1, 3)), 5.0).tolist() == [0]


@pytest.mark.parametrize("kwargs", [{}, {"link_mm": 25.0}, {"link_mm": 8.0, "min_points": 5},
                                    {"z_min_mm": 620.0, "z_max_mm": 1200.0, "link_mm": 12.0},
                                    {"band_mm": 20.0, "link_mm": 25.0, "min_points": 50}])
def test_nearest_object_is_the_scipy_versions(rng, kwargs):
    from reference import nearest_object_reference

    clouds = _clouds(rng)
    pts, _ = _scene(rng)
    for name, p in (("scene", pts), ("mixed", clouds["mixed"]), ("far", clouds["far"])):
        ob = nearest_object(*p.T, **kwargs)
        want = nearest_object_reference(*p.T, **kwargs)
        got = (ob.found, ob.centroid_mm, ob.extent_min_mm, ob.extent_max_mm, ob.near_mm, ob.points, ob.indices)
        # Bit for bit: the same points in the same order, so the same sums and percentiles (NaN: nothing found).
        assert repr(got) == repr(want), name


def test_neighbour_searches_refuse_what_they_cannot_search():
    from prismdepth.depth.nearest import link_components, nearest_distances

    p = np.array([[0.0, 0.0, 500.0], [np.nan, 1.0, 500.0]])
    with pytest.raises(ValueError, match="expected finite points, found 1 of 2 .* drop them first"):
        nearest_distances(p)
    with pytest.raises(ValueError, match="expected finite points"):
        link_components(p, 3.0)
    with pytest.raises(ValueError, match="link_mm must be a distance >= 0 mm, or None .*; found -1.0"):
        nearest_object(np.zeros(3), np.zeros(3), np.zeros(3), link_mm=-1.0)
