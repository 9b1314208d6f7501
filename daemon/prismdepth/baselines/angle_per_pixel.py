"""Angle-per-pixel triangulation (paper 003), linear and "circular", on the two virtual views.

An analytic baseline: each half of the frame is taken as a camera whose
horizontal view angle ``VA`` is spread over its columns, and a point seen at
column ``u_L`` in one half and ``u_R`` in the other is triangulated on the
baseline ``C`` between the two views (paper 003, Algorithms 1 and 3).

Within one half spanning columns ``c0 .. c1`` (width ``W``), a pixel at
``a = u - c0`` from the edge (``b = c1 - u`` from the other edge) sees at an
angle ``phi`` from the view's edge ray:

* **linear** (Algorithm 1): :math:`\\phi = VA \\cdot a / W`;
* **circular** (Algorithm 3): :math:`a / b = \\sin\\phi / \\sin(VA - \\phi)`, i.e.
  :math:`\\phi = \\operatorname{atan2}(a \\sin VA,\\; b + a \\cos VA)` (the paper's
  :math:`\\cot^{-1}((B + 1)/A)` with :math:`A = (a/b)\\sin VA`, :math:`B = (a/b)\\cos VA`).
  This is exactly a pinhole camera whose principal point is the middle of the
  span: by the law of sines in the triangle of the optical centre and the
  sensor's two edges. "Linear" is the equidistant (f-theta) approximation.

The ray's angle to the baseline is the external angle plus ``phi``,
:math:`\\theta = e + \\phi`, and with both rays
:math:`Z = C / (\\cot\\theta_L - \\cot\\theta_R)`, :math:`X = x_L + Z \\cot\\theta_L`.
The paper measures ``e`` with a protractor, takes ``VA`` from the lens and
measures ``C``; here each view's ``(e, VA)`` and centre are fitted in angle to
the calibration dots (the C_P samples of the model-free tables), the fairest
stand-in for the protractor, and ``C`` is the distance between the two
centres. Nothing is fitted to Z (a joint fit in Z collapses; see
:func:`fit_angle_model`). ``Y`` uses a pinhole row
model, ``Y = Z (v - v_0) / f_v``, fitted likewise.

Assumptions, and where they break for a prism:

1. *Every pixel's ray lies in one horizontal plane with a common centre per
   view.* Through the prism the rays leave the principal section: rows curve,
   so the angle of a column depends on the row; the virtual centre is a
   caustic, not a point.
2. *The angle is a fixed function of the column (linear, or a centred
   pinhole).* Refraction at the leg face is nonlinear in the incidence angle
   (Snell), the lens adds radial distortion, and the two halves are imaged
   with about 11 % different scale: neither form fits the whole half.
3. *One wavelength.* Dispersion moves each LED's image by up to ~13 px; the
   model is fitted per band, but each band's spectrum still smears.
4. *A long baseline.* The virtual baseline is ~8 mm, so the rays meet at
   ~0.5 degree at 900 mm: an angle error of 0.005 degree is already 1 % of Z.
   Both views' angles come from the same fit, so their errors partly cancel,
   but what the model cannot represent (1-3) shows up amplified ~100x in Z.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numpy.typing import NDArray

from ..errors import CalibrationError, PrismDepthError
from ..formats.capture import Target
from ..formats.tables import BandSamples

__all__ = ["VARIANTS", "AngleModel", "view_angle", "triangulate", "fit_angle_model"]

VARIANTS = ("linear", "circular")


def view_angle(u_px: NDArray[np.float64], span: tuple[float, float], va_rad: float,
               variant: str) -> NDArray[np.float64]:
    """Angle (rad) of column ``u_px`` from the edge ray at ``span[0]``, for a view angle ``va_rad`` over ``span``.

    ``va_rad`` may be negative (the angle then grows the other way).
    """
    c0, c1 = span
    a = np.asarray(u_px, dtype=np.float64) - c0
    if variant == "linear":
        return va_rad * a / (c1 - c0)
    if variant == "circular":
        b = c1 - np.asarray(u_px, dtype=np.float64)
        return np.arctan2(a * np.sin(va_rad), b + a * np.cos(va_rad))
    raise ValueError(f"angle-per-pixel variant must be one of {VARIANTS}, not {variant!r}")


@dataclass(frozen=True)
class AngleModel:
    """Fitted angle-per-pixel parameters of one band.

    ``params`` = (e_L, VA_L, e_R, VA_R, C_mm, x_L_mm) with angles in rad;
    ``row`` = (v_0, f_v) of the row model; ``span_left``/``span_right`` the
    columns each half spans.
    """

    band: str
    variant: str
    span_left: tuple[float, float]
    span_right: tuple[float, float]
    params: tuple[float, ...]
    row: tuple[float, float]
    fit_rms_rel: float  #: RMS |dZ|/Z over the calibration dots it was fitted to
    #: RMS of each view's own angle fit (left, right), degrees: against the ~0.5 degree parallax
    view_misfit_deg: tuple[float, float] = (float("nan"), float("nan"))

    @property
    def method(self) -> str:
        return "angle-per-pixel" + ("-circular" if self.variant == "circular" else "")

    def to_json(self) -> dict:
        return {"band": self.band, "variant": self.variant, "span_left": list(self.span_left),
                "span_right": list(self.span_right), "params": list(self.params), "row": list(self.row),
                "fit_rms_rel": self.fit_rms_rel, "view_misfit_deg": list(self.view_misfit_deg)}


def _z_and_x(params, u_l, u_r, span_l, span_r, variant):
    e_l, va_l, e_r, va_r, c, x_l = params
    th_l = e_l + view_angle(u_l, span_l, va_l, variant)
    th_r = e_r + view_angle(u_r, span_r, va_r, variant)
    with np.errstate(divide="ignore", invalid="ignore"):
        cot_l = np.cos(th_l) / np.sin(th_l)
        z = c / (cot_l - np.cos(th_r) / np.sin(th_r))
    return z, x_l + z * cot_l


def triangulate(model: AngleModel, u_l: NDArray[np.float64], v_l: NDArray[np.float64],
                u_r: NDArray[np.float64]) -> NDArray[np.float64]:
    """(N, 3) points, mm, from matched columns ``u_l`` (left half) and ``u_r`` (right half) and the row ``v_l``."""
    z, x = _z_and_x(model.params, u_l, u_r, model.span_left, model.span_right, model.variant)
    v0, fv = model.row
    y = z * (np.asarray(v_l, dtype=np.float64) - v0) / fv
    return np.column_stack([x, y, z])


def fit_angle_model(samples: BandSamples, target: Target, split_cols: tuple[int, int], width: int,
                    variant: str = "linear") -> AngleModel:
    """Fit (e_L, VA_L, e_R, VA_R, C, x_L) and the row model to a band's calibration dots.

    ``split_cols`` are the first and last columns of the dark TIR band: the
    left half spans columns 0 .. first-1, the right half last+1 .. width-1.
    """
    try:
        from scipy.optimize import least_squares
    except ImportError:
        raise PrismDepthError("the angle-per-pixel baseline fits its model with scipy, which is not installed; "
                              "pip install 'prismdepth[baselines]' (or scipy)") from None
    if variant not in VARIANTS:
        raise ValueError(f"angle-per-pixel variant must be one of {VARIANTS}, not {variant!r}")
    s = samples.sparse(target)
    if s.shape[0] < 20:
        raise CalibrationError(f"angle-per-pixel: {s.shape[0]} calibration dots seen by both halves in "
                               f"{samples.band}; need at least 20")
    _r, _c, z, x, y, u_l, v_l, u_r, _v_r = s.T
    span_l = (0.0, float(split_cols[0] - 1))
    span_r = (float(split_cols[1] + 1), float(width - 1))
    # Start: fit each view on its own, in angle -- (e, VA, x_c) so that the
    # view's ray at column u points at the dot from a centre at (x_c, 0, 0) --
    # which is well conditioned; then C = x_cR - x_cL. (Fitting Z directly
    # from a rough start diverges: the rays meet at ~0.5 degree, so Z is
    # ~100x as sensitive to the angles as the angles are to the parameters.)
    def view_fit(u, span):
        def r(q):
            return q[0] + view_angle(u, span, q[1], variant) - np.arctan2(z, x - q[2])
        f = (u - span[0]) / (span[1] - span[0])
        va, e = np.polyfit(f, np.arctan2(z, x), 1)
        return least_squares(r, np.array([e, va, 0.0]), method="lm", x_scale="jac").x

    ql = view_fit(u_l, span_l)
    qr = view_fit(u_r, span_r)
    # The paper's procedure: each view's angles measured on its own (the
    # protractor and the lens's view angle; here each view's fit above), and
    # the baseline between the two views' centres (the tape measure; here the
    # fits' centres x_c). Nothing is fitted to Z. A joint least-squares refit
    # of all five in |dZ|/Z collapsed: when the model cannot predict the
    # parallax, C -> 0 (every Z ~ 2 mm, error ~100 % per point) is the cheapest
    # solution (measured on bench-a: C = -0.009 mm); refitted in parallax it
    # collapsed the other way, to VA ~ 0 and one Z for every pixel (the mean
    # calibration distance). Neither is a triangulation any more.
    p = np.array([ql[0], ql[1], qr[0], qr[1], qr[2] - ql[2], ql[2]])
    misfit_deg = [float(np.degrees(np.sqrt(np.mean((q[0] + view_angle(u, sp, q[1], variant)
                                                     - np.arctan2(z, x - q[2])) ** 2))))
                  for q, u, sp in ((ql, u_l, span_l), (qr, u_r, span_r))]
    zp, _ = _z_and_x(p, u_l, u_r, span_l, span_r, variant)
    rel = (zp - z) / z
    rms = float(np.sqrt(np.mean(np.where(np.isfinite(rel), rel, 10.0) ** 2)))
    # Rows: Y / Z = (v - v0) / f_v, a straight-line fit.
    a, b = np.polyfit(v_l, y / z, 1)
    return AngleModel(samples.band, variant, span_l, span_r, tuple(float(q) for q in p), (float(-b / a), float(1 / a)),
                      rms, tuple(misfit_deg))
