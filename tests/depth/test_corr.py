"""The correlation kernels: the SIMD correlation block, integral images and window norms, against numpy."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from prismdepth.depth.corr import integrals, inv_norms
from reference import integrals_numpy, row_corr_reference


def _texture(rng, shape, sigma=1.2):
    return cv2.GaussianBlur(rng.random(shape), (0, 0), sigma).astype(np.float32)


def test_integrals_match_numpy(rng):
    img = rng.random((37, 53)).astype(np.float32)
    np.testing.assert_allclose(integrals(img), integrals_numpy(img), rtol=1e-12, atol=1e-9)


def test_inv_norms_are_one_over_the_patch_norm(rng):
    img = _texture(rng, (40, 50))
    img[5:20, 5:20] = 0.5  # a flat block: 0 there
    r = 3
    got = inv_norms(integrals(img), r)
    for y, x in [(10, 10), (r, r), (25, 30), (40 - r - 1, 50 - r - 1)]:
        patch = img[y - r:y + r + 1, x - r:x + r + 1].astype(np.float64)
        norm = np.sqrt(((patch - patch.mean()) ** 2).sum())
        want = 1.0 / norm if norm > 1e-6 else 0.0
        assert got[y, x] == pytest.approx(want, rel=1e-4, abs=1e-3), (y, x)
    assert got[0, 10] == 0 and got[10, 50 - r] == 0  # windows that do not fit


@pytest.mark.parametrize("n_vec", [1, 2, 3, 4])
@pytest.mark.parametrize("size", [3, 13, 25])
def test_correlation_block_matches_its_twin(rng, n_vec, size):
    # The row search's block: 8 n_vec candidates of one row, the patch read in place from an image with
    # rows a_ld apart, less its mean, times its scale; nothing written past the 8 n_vec outputs.
    from prismdepth.depth.corr import _row_corr

    ldw = 8 * n_vec + size - 1 + 3
    dl = rng.standard_normal((size + 1) * ldw).astype(np.float32)
    a_ld = size + 5
    a = rng.standard_normal((size + 2) * a_ld).astype(np.float32)
    a.flags.writeable = False
    out = np.full(8 * n_vec + 4, 99.0, dtype=np.float32)
    _row_corr(dl, 2, ldw, a, a_ld + 1, a_ld, np.float32(0.25), np.float32(0.5), size, out, n_vec)
    want = row_corr_reference(dl, 2, ldw, a, a_ld + 1, a_ld, 0.25, 0.5, size, 8 * n_vec)
    np.testing.assert_allclose(out[:8 * n_vec], want, rtol=1e-4, atol=1e-3)
    assert np.all(out[8 * n_vec:] == 99.0)


def test_the_refinements_four_set_block_matches_its_twin(rng):
    from prismdepth.depth.corr import _row_corr_1_sets4

    size = 25  # the refinement's 25 x 25 patch: 6 groups of four rows and one row left over
    ldw = 8 + size - 1
    dl = rng.standard_normal(size * ldw).astype(np.float32)
    a = rng.standard_normal(size * size).astype(np.float32)
    a.flags.writeable = False
    out = np.zeros(8, dtype=np.float32)

    import numba

    @numba.njit
    def call(dl, a, out):
        _row_corr_1_sets4(dl, 0, ldw, a, 0, size, np.float32(-0.1), np.float32(2.0), size, out, 0, 0)

    call(dl, a, out)
    np.testing.assert_allclose(out, row_corr_reference(dl, 0, ldw, a, 0, size, -0.1, 2.0, size, 8), rtol=1e-4,
                               atol=1e-3)


def test_finite_bbox_matches_numpy(rng):
    from prismdepth.depth._arrays import finite_bbox

    uv = rng.uniform(-50, 900, (300, 7, 2))
    uv[rng.random((300, 7)) < 0.2, 0] = np.nan
    uv[rng.random((300, 7)) < 0.1, 1] = np.inf
    flat = uv.reshape(-1, 2)
    fin = flat[np.isfinite(flat).all(axis=1)]
    want = (fin[:, 0].min(), fin[:, 0].max(), fin[:, 1].min(), fin[:, 1].max())
    assert finite_bbox(uv) == want
    assert finite_bbox(np.full((3, 2), np.nan)) is None
    assert finite_bbox(np.zeros((0, 2))) is None
