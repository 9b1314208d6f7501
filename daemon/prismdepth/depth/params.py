"""The depth path's parameters: one name and one default per setting.

:class:`DepthParams` is the one place a default is written. The daemon's
``[depth]`` config section takes its defaults and names from it
(:mod:`prismdepth.runtime.config`), the packaged ``daemon.toml`` shows them
(a test keeps them equal), and the command line and the benchmarks pass the
same names. Every figure quoted below is from ``scripts/bench_accuracy.py``
or ``scripts/bench_speed.py`` on the two benchmark rigs (bench-a, bench-b).
"""

from __future__ import annotations

from dataclasses import dataclass

__all__ = ["DepthParams", "MAX_REFINE_RADIUS_PX"]

#: Largest patch radius of the refinement (``refine_radius_px``): 31 x 31 taps.
MAX_REFINE_RADIUS_PX = 15


@dataclass(frozen=True)
class DepthParams:
    """Parameters of point selection, matching, fusion and the depth-edge guard."""

    #: One candidate point per cell_px x cell_px block of the rectified left half.
    cell_px: int = 5
    #: Texture threshold of a candidate point (px^-2 of relative gradient, see select.texture_score).
    min_score: float = 0.02
    #: Half-size of the search's patches: (2 r + 1)^2 pixels. Radius 6, 13 x 13 (on the sim rig, 9 x 9
    #: left 0.26 px of disparity spread (IQR), 15 x 15 0.20). Also the texture score's window.
    patch_radius_px: int = 6
    #: The search runs this far past both ends of a point's calibrated span, px. With 4 px, 19 band
    #: points and 2 fused ones got through on bench-a's plane at 480 mm (a texture's secondary peak
    #: inside the range with the true one beyond the search); with 6 px no fused point on either rig's
    #: planes outside the range (single bands: at most 5 of ~4,500 candidates), at the same cost
    #: (three 8-lane vectors of candidates either way).
    margin_px: float = 6.0
    #: Lowest accepted ZNCC at the peak.
    min_zncc: float = 0.8
    #: Reject a match when another local maximum of its profile scores more than this times the best.
    #: Local maxima rather than every sample more than 1.5 px away: a smooth texture's main peak is
    #: several candidates wide, and its own flanks must not count as competitors.
    uniqueness: float = 0.9
    #: The second parabola samples this far either side of the first vertex, px (0: none). Its
    #: fractional samples blend two columns of an already resampled half, whose smoothing depends on
    #: the blend; 0.5 px located matches best (green, 980 mm, with a 4 px margin: median |disparity
    #: error| 0.078 / 0.097 px (bench-a / bench-b) against 0.093 / 0.133 at 0.25 px and 0.084 / 0.109
    #: without the second parabola; scripts/bench_budget.py).
    refine_px: float = 0.5
    #: The match is placed with a larger (2 r + 1)^2 patch of this radius around the search's peak,
    #: re-centred until it settles (match.row_search); at or below patch_radius_px the search's own
    #: patch places it. Fused medians of the benchmark planes (halves flattened): 0.28-0.53 % with
    #: the search's 13 x 13 patch, 0.20-0.40 % with radius 9, 0.18-0.33 % with 12, 0.17-0.29 % with
    #: 15. Radius 12 and the flattening together: +45 % CPU for match + lookup on bench-a, +70 % on
    #: bench-b (the forward search alone 3.4 -> 7.4 ms, radius 9 6.2 ms).
    refine_radius_px: int = 12
    #: Both rectified halves are divided by their local mean, the image reduced to one pixel per this
    #: many px (a power of two) and blurred (rectify.flatten_illumination); 0: not. Each half's
    #: vignetting and the prism's transmission differ, so the ratio of the halves' brightness changes
    #: across a patch, which ZNCC (a gain and an offset per patch) does not remove. With the radius-12
    #: refinement it took the planes' fused medians from 0.34-0.49 % to 0.18-0.33 % and the
    #: low-texture plane's from 2.1 to 0.31 % (both rigs); blocks of 8 and 32 px did about as well on
    #: the planes, 32 worse on bench-b's low-texture plane (0.83 %).
    illumination_block_px: int = 16
    #: Confirm each match by matching back from it (left-right check). Off, a band frame costs about
    #: a third less CPU; textured surfaces lose nothing measurable, weak texture keeps fewer points
    #: with more outliers.
    lr_check: bool = True
    #: The reverse search of the left-right check runs this far past the ends of its span, px, instead
    #: of margin_px: the forward search has already put the peak inside the calibrated range, the
    #: reverse one only confirms that the match is mutual, and one step each side lets its parabola fit
    #: at an end. 1 px against 4: a third fewer candidates in the reverse search and the same accuracy,
    #: outliers and zero points outside the range on both benchmark rigs.
    lr_margin_px: float = 1.0
    #: The reverse search must land within this many px of the point.
    lr_tolerance_px: float = 1.0
    #: Band points whose expected disparity error (band.disparity_sigma_px: from the correlation peak's
    #: height and sharpness) is larger than this, px, are left out of fusion; they stay evidence for the
    #: depth-edge guard, which needs the far surface's points near an edge however poorly they match.
    #: 0: every point is fused (the uncertain ones weigh little). 0.2 against 0.13: 3-19 % more points
    #: on the textured planes and twice as many on the low-texture one, medians +0.00-0.07 points,
    #: outliers <= 0.46 %.
    max_disparity_sigma_px: float = 0.2
    #: Fusion's neighbourhood in the scene, mm; None: 1.5 x the anchor band's median point spacing.
    fuse_radius_mm: float | None = None
    #: A fused point needs this many bands that agree: a false match in one band (0.1 % of candidates
    #: on a plane beyond z_max) is almost never repeated in another.
    min_bands: int = 2
    #: The depth-edge guard (edges.py): drop a fused point when at least edge_min_points band points
    #: within edge_radius_px of it in the image are more than edge_tol_rel from its depth. On
    #: sphere-box-wall it took the fused RMS from 6.1 to 1.4 % (bench-a) and 8.5 to 1.5 % (bench-b),
    #: keeping 79 and 74 % of the points; the planes keep >= 99 %.
    edge_guard: bool = True
    #: None: 2 (patch_radius_px + 1) + cell_px (19 px).
    edge_radius_px: float | None = None
    edge_tol_rel: float = 0.10
    #: None: the number of bands + 1.
    edge_min_points: int | None = None

    def __post_init__(self):
        problems = []
        if not self.cell_px >= 1:
            problems.append(f"cell_px must be >= 1 px, got {self.cell_px}")
        if not self.patch_radius_px >= 1:
            problems.append(f"patch_radius_px must be >= 1 px, got {self.patch_radius_px}")
        if not self.margin_px >= 1:
            problems.append(f"margin_px must be >= 1 px, got {self.margin_px}")
        if not 1 <= self.refine_radius_px <= MAX_REFINE_RADIUS_PX:
            problems.append(f"refine_radius_px must be in [1, {MAX_REFINE_RADIUS_PX}] px, got "
                            f"{self.refine_radius_px}")
        b = self.illumination_block_px
        if not (b == 0 or (2 <= b <= 256 and b & (b - 1) == 0)):
            problems.append(f"illumination_block_px must be 0 (off) or a power of two in [2, 256] px, got {b}")
        # The row search's candidates are 1 px apart: its finer samples must stay between them.
        if not 0 <= self.refine_px <= 0.5:
            problems.append(f"refine_px must be in [0, 0.5] px, got {self.refine_px}")
        if not self.lr_margin_px >= 0:
            problems.append(f"lr_margin_px must be >= 0 px, got {self.lr_margin_px}")
        if not self.max_disparity_sigma_px >= 0:
            problems.append(f"max_disparity_sigma_px must be >= 0 px (0: fuse every point), got "
                            f"{self.max_disparity_sigma_px}")
        if problems:
            raise ValueError("DepthParams: " + "; ".join(problems))
