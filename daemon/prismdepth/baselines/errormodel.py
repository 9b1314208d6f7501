"""The error model of paper 001 (section V): a polynomial from measured to true distance.

Paper 001 fits a 4th-order polynomial of the true distance against the
distance its stereo system measured, and corrects every later measurement
with it. Here the same is done for any method's output, with two
safeguards the paper lacks:

* the **order is chosen by cross-validation** -- leave one calibration
  distance out, fit the rest, predict the held-out distance's points -- over
  orders 0 (no correction) to 4 (the paper's); the order with the lowest
  held-out RMS |dZ|/Z wins, so a method that the polynomial does not help
  gets order 0;
* outside the distances it was fitted on, the correction is continued with
  slope 1 (a 4th-order polynomial extrapolated is anything).

The fit uses, per calibration distance, the median of the measured Z of the
points on the board (the paper's "distance using stereo camera", one value
per true distance): robust to the mismatches no distance polynomial can fix.
A corrected point moves along its ray from the camera's optical centre
(X, Y, Z scaled by Z'/Z).
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
from numpy.typing import NDArray

from ..errors import ErrorModelError
from ..formats.atomic import atomic_write

__all__ = ["FORMAT", "MAX_ORDER", "ErrorModel", "board_pairs", "fit_error_model", "save_error_model",
           "load_error_model"]

FORMAT = "prismdepth.errormodel/1"
MAX_ORDER = 4  #: paper 001's order
#: A point counts as "on the board" when within this fraction of the board's distance.
ON_BOARD_REL = 0.2


@dataclass(frozen=True)
class ErrorModel:
    """z_true = p(z_measured) on ``[z_lo, z_hi]``, slope 1 outside; order 0 is the identity."""

    method: str
    order: int
    coeffs: tuple[float, ...]  #: numpy.polyfit order, highest power first, in the scaled variable s
    z_lo_mm: float
    z_hi_mm: float
    #: per order: held-out RMS |dZ|/Z (leave one distance out), the evidence for the choice
    cv_rms_rel: dict[int, float] = field(default_factory=dict)
    #: per held-out distance: RMS |dZ|/Z before and after the chosen order's correction
    loo: list[dict] = field(default_factory=list)

    def _s(self, z):
        # Scaled to [-1, 1]: polyfit of order 4 on raw mm is badly conditioned.
        mid, half = 0.5 * (self.z_lo_mm + self.z_hi_mm), 0.5 * (self.z_hi_mm - self.z_lo_mm)
        return (z - mid) / half

    def apply(self, z_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        """Corrected Z (mm) for measured ``z_mm`` (any shape)."""
        z = np.asarray(z_mm, dtype=np.float64)
        if self.order == 0:
            return z.copy()
        zc = np.clip(z, self.z_lo_mm, self.z_hi_mm)
        return np.polyval(self.coeffs, self._s(zc)) + (z - zc)

    def correct_points(self, xyz_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        """(N, 3) points moved along their rays so that Z becomes :meth:`apply` (Z)."""
        xyz = np.asarray(xyz_mm, dtype=np.float64)
        z = xyz[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            scale = np.where(z > 0, self.apply(z) / z, np.nan)
        return xyz * scale[:, None]

    def to_json(self) -> dict:
        return {"format": FORMAT, "method": self.method, "order": self.order, "coeffs": list(self.coeffs),
                "z_lo_mm": self.z_lo_mm, "z_hi_mm": self.z_hi_mm,
                "cv_rms_rel": {str(k): v for k, v in self.cv_rms_rel.items()}, "loo": self.loo}


def board_pairs(z_board_mm: float, z_measured_mm: NDArray[np.float64]) -> NDArray[np.float64]:
    """The measured Z of the points on a fronto-parallel board at ``z_board_mm`` (gross mismatches dropped)."""
    z = np.asarray(z_measured_mm, dtype=np.float64)
    return z[np.isfinite(z) & (np.abs(z - z_board_mm) < ON_BOARD_REL * z_board_mm)]


def _fit(z_true: NDArray[np.float64], z_med: NDArray[np.float64], order: int, lo: float, hi: float):
    m = ErrorModel("", order, (), lo, hi)
    if order == 0:
        return m
    coeffs = np.polyfit(m._s(z_med), z_true, order)
    return ErrorModel("", order, tuple(float(c) for c in coeffs), lo, hi)


def _rms_rel(model: ErrorModel, z_true: float, z_points: NDArray[np.float64]) -> float:
    return float(np.sqrt(np.mean(((model.apply(z_points) - z_true) / z_true) ** 2)))


def fit_error_model(z_true_mm: Sequence[float], z_measured_mm: Sequence[NDArray[np.float64]], method: str = "",
                    max_order: int = MAX_ORDER) -> ErrorModel:
    """Fit the correction from calibration distances and the points measured at each.

    Parameters
    ----------
    z_true_mm : sequence of float, length K
        The board's distances.
    z_measured_mm : sequence of ndarray, length K
        Measured Z (mm) of the points on the board at each distance (see :func:`board_pairs`).
    method : str
        The method it corrects (recorded; ``--correct`` checks it).
    max_order : int
        Highest order tried (the paper's 4 by default). An order needs at
        least order + 2 distances to be cross-validated.
    """
    zt = np.asarray(z_true_mm, dtype=np.float64)
    pts = [np.asarray(p, dtype=np.float64) for p in z_measured_mm]
    keep = [i for i, p in enumerate(pts) if p.size >= 5]
    if len(keep) < 3:
        raise ErrorModelError(f"error model for {method or 'this method'}: only {len(keep)} calibration "
                              f"distance(s) with at least 5 points on the board (of {len(pts)}); need 3 or more")
    zt = zt[keep]
    pts = [pts[i] for i in keep]
    med = np.array([np.median(p) for p in pts])
    lo, hi = float(med.min()), float(med.max())
    cv: dict[int, float] = {}
    per_order_loo: dict[int, list[dict]] = {}
    for order in range(0, max_order + 1):
        if len(zt) - 1 < order + 1:
            break
        sq, n, rows = 0.0, 0, []
        for k in range(len(zt)):
            others = np.arange(len(zt)) != k
            m = _fit(zt[others], med[others], order, float(med[others].min()), float(med[others].max()))
            after = _rms_rel(m, zt[k], pts[k])
            before = _rms_rel(ErrorModel("", 0, (), lo, hi), zt[k], pts[k])
            rows.append({"z_mm": float(zt[k]), "points": int(pts[k].size), "rms_rel_before": before,
                         "rms_rel_after": after})
            sq += after**2 * pts[k].size
            n += pts[k].size
        cv[order] = float(np.sqrt(sq / n))
        per_order_loo[order] = rows
    best = min(cv, key=lambda o: (cv[o], o))
    m = _fit(zt, med, best, lo, hi)
    return ErrorModel(method, best, m.coeffs, lo, hi, cv, per_order_loo[best])


def save_error_model(path: str | Path, model: ErrorModel) -> None:
    """Write the model as JSON, atomically."""
    atomic_write(path, json.dumps(model.to_json(), indent=1) + "\n")


def load_error_model(path: str | Path) -> ErrorModel:
    """Read a model written by :func:`save_error_model`."""
    try:
        d = json.loads(Path(path).read_text())
    except (OSError, ValueError) as exc:
        raise ErrorModelError(f"{path}: cannot read an error model ({exc}); expected the JSON written by "
                              f"prismdepth calibrate ... (error_model.json)") from None
    if not isinstance(d, dict) or d.get("format") != FORMAT:
        raise ErrorModelError(f"{path}: expected format {FORMAT!r}, found "
                              f"{d.get('format') if isinstance(d, dict) else type(d).__name__!r}")
    try:
        return ErrorModel(str(d["method"]), int(d["order"]), tuple(float(c) for c in d["coeffs"]),
                          float(d["z_lo_mm"]), float(d["z_hi_mm"]),
                          {int(k): float(v) for k, v in d.get("cv_rms_rel", {}).items()}, list(d.get("loo", [])))
    except (KeyError, TypeError, ValueError) as exc:
        raise ErrorModelError(f"{path}: malformed error model ({type(exc).__name__}: {exc})") from None
