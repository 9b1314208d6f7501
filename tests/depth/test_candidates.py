"""Candidate points: the texture score and the selection, against OpenCV and their numpy twins."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from prismdepth.depth.candidates import select_points, texture_score
from reference import select_points_reference

SHAPE = (150, 220)  #: (H, W) of the test images



def smooth_texture(rng, shape=SHAPE, sigma_px=2.0):
    """Blurred uniform noise, mean 100, std 25: good texture for a 9x9 patch."""
    tex = cv2.GaussianBlur(rng.random(shape, dtype=np.float32), (0, 0), sigma_px)
    tex = (tex - tex.mean()) / tex.std()
    return (100.0 + 25.0 * tex).astype(np.float32)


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

