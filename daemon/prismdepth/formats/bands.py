"""The three bands: their names and order, and which channel of an RGB frame each LED lights.

The rig lights the scene with a red, a green and a blue LED in turn, one per
frame; a frame's ``band`` (capture sets, the wire format, the tables) is the
LED that lit it. In an RGB frame the LED of ``BANDS[i]`` lights channel ``i``
(:data:`CHANNEL`); the other channels see a fifth or less of it through the
sensor's overlapping colour filters, which is what :func:`channel_dominance`
measures to tell which LED lit a frame.
"""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray

__all__ = ["BANDS", "CHANNEL", "band_channel", "channel_dominance"]

#: The LED bands, in the order the rig lights them: the one definition of the band order.
BANDS: tuple[str, ...] = ("red", "green", "blue")
#: Band -> colour channel of an RGB frame: the LED of BANDS[i] lights channel i.
CHANNEL = {band: i for i, band in enumerate(BANDS)}


def band_channel(image: NDArray, band: str) -> NDArray[np.float32]:
    """The colour channel the band's LED lights, as float32 in [0, 1]."""
    scale = 1.0 / (65535.0 if image.dtype == np.uint16 else 255.0)
    return image[..., CHANNEL[band]].astype(np.float32) * scale


def channel_dominance(image: NDArray, band: str, *, stripes: int = 4, step: int = 6,
                      min_level_dn: float = 6.0, min_lit_fraction: float = 0.02) -> list[float]:
    """Per horizontal stripe: the band's channel sum over the largest other channel's sum.

    Only pixels (every ``step``-th in both directions) whose brightest channel
    reaches ``min_level_dn`` count, so the dark TIR band and unlit background
    do not dilute the ratio. A stripe with fewer than ``min_lit_fraction`` of
    its samples lit gives 0.0 (no evidence of the band).

    Parameters
    ----------
    image : ndarray (H, W, 3), uint8 or uint16, RGB
    band : {"red", "green", "blue"}

    Returns
    -------
    list of float, one per stripe, top to bottom.
    """
    c = BANDS.index(band)
    # One contiguous copy of the samples, then per-channel planes: reductions over a
    # strided 3-wide last axis cost ~25 ms at 1640x1232, this ~1 ms.
    sub = np.ascontiguousarray(np.asarray(image)[::step, ::step])
    if sub.dtype == np.uint16:
        sub = (sub >> 8).astype(np.uint8)
    planes = [sub[..., j] for j in range(3)]
    lit = np.maximum(np.maximum(planes[0], planes[1]), planes[2]) >= min_level_dn
    out = []
    for rows in np.array_split(np.arange(sub.shape[0]), stripes):
        if rows.size == 0:
            out.append(0.0)
            continue
        mask = lit[rows[0]:rows[-1] + 1]
        n = int(mask.sum())
        if n < min_lit_fraction * mask.size or n == 0:
            out.append(0.0)
            continue
        sums = [int(p[rows[0]:rows[-1] + 1][mask].sum(dtype=np.int64)) for p in planes]
        others = max(sums[j] for j in range(3) if j != c)
        out.append(sums[c] / max(others, 1))
    return out
