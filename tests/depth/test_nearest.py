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
