"""Virtual stereo: the two prism halves calibrated as two pinhole cameras, the conventional way.

The baseline the model-free tables are measured against (issue 5; papers 001
and 002). Each half of the frame is treated as a camera of its own:

1. the dot board at tilted and shifted poses (``simulate calibration --poses``)
   gives, per half, the board's dots (found by prismdepth's dot finder: a
   half sees only part of the board, and OpenCV's ``findCirclesGrid`` wants
   the whole grid);
2. ``cv2.calibrateCamera`` per half (Zhang's method; the lens and the prism's
   bending go into the distortion model), ``cv2.stereoCalibrate`` on the
   dots both halves see, ``cv2.stereoRectify`` and
   ``cv2.initUndistortRectifyMap``;
3. the stereo frame is registered to the camera frame of formats.md with
   ``cv2.solvePnP`` on the fronto-parallel board at its known distances (the
   same calibration set the model-free tables come from), so both methods
   report (X, Y, Z) in one frame;
4. depth: optional pre-filters (paper 002: median, non-local means,
   bilateral), ``cv2.StereoSGBM`` on the rectified pair, a speckle filter,
   optional WLS filtering (``cv2.ximgproc``, only with opencv-contrib), and
   ``cv2.reprojectImageTo3D`` with Q.

Reprojection error is reported as paper 001 does (its Fig. 8): the mean
distance in pixels between detected and reprojected dots per calibration
image, and the overall mean.

What a pinhole pair cannot represent here, and why this baseline loses: the
halves' rows curve (rays leave the prism's principal section), each half is
anamorphic (about 11 % scale difference and opposite shear between them), the
virtual viewpoints are a caustic rather than two points, and the prism
disperses each LED's spectrum. OpenCV's rational and thin-prism distortion
terms absorb part of that; the rest is left as rectification error (rows
that do not line up) and depth error.
"""

from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import cv2
import numpy as np
from numpy.typing import NDArray

from ..calib.build import measure_frame
from ..calib.dots import find_split
from ..errors import CalibrationError, TablesError
from ..formats.atomic import atomic_write
from ..formats.bands import band_channel
from ..formats.capture import CaptureSet, read_capture_set

__all__ = ["FORMAT", "PREFILTERS", "StereoCalibration", "SgbmParams", "StereoPoints", "wls_available",
           "detect_views", "calibrate_virtual_stereo", "save_calibration", "load_calibration",
           "rectify_pair", "disparity_sgbm", "depth_virtual_stereo", "run_virtual_stereo_calibration"]

FORMAT = "prismdepth.virtual-stereo/1"
PREFILTERS = ("median", "nlmeans", "bilateral")

#: OpenCV's full 14-coefficient distortion model: rational radial k1..k6,
#: tangential p1, p2, thin prism s1..s4 and the tilted sensor tau_x, tau_y.
#: Measured on the default rig at 820x616: with the 5-coefficient model the
#: reprojection RMS is 1.4 px and the fronto-parallel views put a half's
#: centre anywhere within 70 mm; with all 14 it is 0.21 px and within 5 mm.
CALIB_FLAGS = cv2.CALIB_RATIONAL_MODEL | cv2.CALIB_THIN_PRISM_MODEL | cv2.CALIB_TILTED_MODEL


def wls_available() -> bool:
    """True when opencv-contrib's ximgproc (WLS disparity filter) is importable."""
    return hasattr(cv2, "ximgproc") and hasattr(cv2.ximgproc, "createDisparityWLSFilter")


@dataclass(frozen=True)
class View:
    """One calibration image's dots: board coordinates (N, 3) and pixels (N, 2) per half."""

    name: str
    z_mm: float
    obj_left: NDArray[np.float32]
    img_left: NDArray[np.float32]
    obj_right: NDArray[np.float32]
    img_right: NDArray[np.float32]
    obj_both: NDArray[np.float32]
    img_both_left: NDArray[np.float32]
    img_both_right: NDArray[np.float32]


def detect_views(cs: CaptureSet, band: str = "green") -> tuple[list[View], tuple[int, int]]:
    """Dots of every ``band`` frame of a calibration set, per half, in board coordinates (Z = 0).

    Returns the views and the dark band's (first, last) columns (of the last frame).
    """
    t = cs.calibration_target()
    views = []
    split = (0, 0)
    rr, cc = np.mgrid[0:t.rows, 0:t.cols]
    obj = np.stack([*t.dot_xy_mm(rr, cc), np.zeros(rr.shape)], -1)
    for e in cs.calibration_frames(band=band):
        ch = band_channel(cs.load_image(e), band)
        first, last, _ = find_split(ch)
        split = (first, last)
        lat = measure_frame(ch, t, 0.83 * cs.width, float(e.z_mm), where=f"{cs.root} {e.file}")
        okl = np.isfinite(lat.left[..., 0])
        okr = np.isfinite(lat.right[..., 0])
        both = okl & okr
        f32 = np.float32
        views.append(View(e.file, float(e.z_mm), obj[okl].astype(f32), lat.left[okl].astype(f32),
                          obj[okr].astype(f32), lat.right[okr].astype(f32), obj[both].astype(f32),
                          lat.left[both].astype(f32), lat.right[both].astype(f32)))
    if not views:
        raise CalibrationError(f"{cs.root}: no {band} calibration frames; virtual stereo calibrates from one band "
                               f"(render the posed set with that band, or pass band=...)")
    return views, split


@dataclass(frozen=True)
class StereoCalibration:
    """A conventional stereo calibration of the two halves, plus its registration to the camera frame.

    ``K1, D1`` belong to the stereo-left camera (the half whose virtual centre
    is at smaller X), ``K2, D2`` to the other; ``left_is_left_half`` says
    which half that is. ``R_world, t_world`` map camera-frame (formats.md)
    points into the stereo-left camera: x_cam1 = R_world @ x + t_world.
    """

    band: str
    width: int
    height: int
    split_cols: tuple[int, int]  #: first and last column of the dark band
    left_is_left_half: bool
    K1: NDArray[np.float64]
    D1: NDArray[np.float64]
    K2: NDArray[np.float64]
    D2: NDArray[np.float64]
    R: NDArray[np.float64]
    T: NDArray[np.float64]
    R1: NDArray[np.float64]
    R2: NDArray[np.float64]
    P1: NDArray[np.float64]
    P2: NDArray[np.float64]
    Q: NDArray[np.float64]
    rect_size: tuple[int, int]
    R_world: NDArray[np.float64]
    t_world: NDArray[np.float64]
    z_range_mm: tuple[float, float]
    #: convex hull (M, 2) of every dot each half saw: outside it the distortion
    #: model was not fitted (and folds over), so nothing there is used
    hull_left: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
    hull_right: NDArray[np.float64] = field(default_factory=lambda: np.zeros((0, 2)))
    report: dict = field(default_factory=dict, compare=False)

    @property
    def baseline_mm(self) -> float:
        return float(np.linalg.norm(self.T))

    def to_json(self) -> dict[str, Any]:
        arr = {k: np.asarray(getattr(self, k)).tolist() for k in
               ("K1", "D1", "K2", "D2", "R", "T", "R1", "R2", "P1", "P2", "Q", "R_world", "t_world",
                "hull_left", "hull_right")}
        return {"format": FORMAT, "band": self.band, "width": self.width, "height": self.height,
                "split_cols": list(self.split_cols), "left_is_left_half": self.left_is_left_half,
                "rect_size": list(self.rect_size), "z_range_mm": list(self.z_range_mm), **arr,
                "report": self.report}

    @classmethod
    def from_json(cls, d: dict[str, Any], where: str = "") -> "StereoCalibration":
        if d.get("format") != FORMAT:
            raise TablesError(f"expected format {FORMAT!r}, found {d.get('format')!r}; write it with "
                              f"prismdepth calibrate --method virtual-stereo", path=where or None)
        try:
            a = {k: np.asarray(d[k], dtype=np.float64) for k in
                 ("K1", "D1", "K2", "D2", "R", "T", "R1", "R2", "P1", "P2", "Q", "R_world", "t_world",
                  "hull_left", "hull_right")}
            return cls(d["band"], int(d["width"]), int(d["height"]), tuple(d["split_cols"]),
                       bool(d["left_is_left_half"]), rect_size=tuple(d["rect_size"]),
                       z_range_mm=tuple(d["z_range_mm"]), report=d.get("report", {}), **a)
        except (KeyError, TypeError, ValueError) as exc:
            raise TablesError(f"malformed virtual-stereo calibration ({type(exc).__name__}: {exc}); "
                              f"recalibrate with prismdepth calibrate --method virtual-stereo", path=where or None)


def _per_view_error(obj, img, rvec, tvec, K, D) -> float:
    proj, _ = cv2.projectPoints(obj, rvec, tvec, K, D)
    return float(np.mean(np.linalg.norm(proj.reshape(-1, 2) - img.reshape(-1, 2), axis=1)))


def _calibrate_half(views: list[View], side: str, size: tuple[int, int], flags: int):
    obj = [getattr(v, f"obj_{side}") for v in views]
    img = [getattr(v, f"img_{side}") for v in views]
    f0 = 0.83 * size[0]
    K0 = np.array([[f0, 0, size[0] / 2 - 0.5], [0, f0, size[1] / 2 - 0.5], [0, 0, 1]])
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 300, 1e-12)
    rms, K, D, rvecs, tvecs = cv2.calibrateCamera(obj, img, size, K0, None, flags=flags | cv2.CALIB_USE_INTRINSIC_GUESS,
                                                  criteria=crit)
    per_view = [_per_view_error(o, i, r, t, K, D) for o, i, r, t in zip(obj, img, rvecs, tvecs)]
    return float(rms), K, D, per_view, rvecs, tvecs


def _world_pose(fronto: list[View], side: str, K, D, rvecs, tvecs):
    """World -> camera pose of one half from the fronto-parallel views at known z: x_cam = R x + t.

    Each view's board pose gives one estimate (board frame = world shifted by
    z_mm); they are averaged, then refined on all of their dots at once.
    """
    rs, ts = [], []
    for v, r, t in zip(fronto, rvecs, tvecs):
        R = cv2.Rodrigues(r)[0]
        rs.append(r.ravel())
        ts.append(t.ravel() - R @ np.array([0.0, 0.0, v.z_mm]))
    rvec = np.mean(rs, axis=0).reshape(3, 1)
    tvec = np.mean(ts, axis=0).reshape(3, 1)
    world = np.concatenate([getattr(v, f"obj_{side}") + np.array([0, 0, v.z_mm], np.float32) for v in fronto])
    pix = np.concatenate([getattr(v, f"img_{side}") for v in fronto]).astype(np.float64)
    world = world.astype(np.float64)
    rvec, tvec = cv2.solvePnPRefineLM(world, pix, K, D, rvec, tvec)
    return cv2.Rodrigues(rvec)[0], tvec.ravel(), _per_view_error(world, pix, rvec, tvec, K, D)


def calibrate_virtual_stereo(posed: list[View], fronto: list[View], size: tuple[int, int],
                             split_cols: tuple[int, int], band: str = "green",
                             flags: int = CALIB_FLAGS) -> StereoCalibration:
    """Calibrate the two halves as a stereo pair (pure: views in, calibration out).

    Parameters
    ----------
    posed : list of View
        The board at tilted and shifted poses (unknown poses: Zhang's method).
    fronto : list of View
        The fronto-parallel board at known distances (its frames' ``z_mm``):
        extra views for the intrinsics, and the known positions (X, Y, z_mm)
        of its dots register each half to the camera frame.
    size : (width, height)
        Full frame size, px: both virtual cameras use full-frame pixel coordinates.
    """
    if len(posed) + len(fronto) < 4 or len(fronto) < 2:
        raise CalibrationError(f"virtual stereo: {len(posed)} posed and {len(fronto)} fronto-parallel view(s); "
                               f"need at least 4 in all and 2 fronto-parallel ones at known distances (render a "
                               f"posed set with simulate calibration --poses standard, and give the model-free set)")
    views = list(posed) + list(fronto)
    cams = {}
    for side in ("left", "right"):
        rms, K, D, per_view, rvecs, tvecs = _calibrate_half(views, side, size, flags)
        Rw, tw, reg = _world_pose(fronto, side, K, D, rvecs[len(posed):], tvecs[len(posed):])
        cams[side] = {"rms": rms, "K": K, "D": D, "per_view": per_view, "R_world": Rw, "t_world": tw, "reg": reg}
    # Which half is the stereo-left camera (smaller X in the camera frame):
    # through the prism each half sees the other side, so take it from the fit.
    centre = {s: -c["R_world"].T @ c["t_world"] for s, c in cams.items()}
    left_is_left_half = bool(centre["left"][0] < centre["right"][0])
    c1, c2 = (cams["left"], cams["right"]) if left_is_left_half else (cams["right"], cams["left"])
    s1, s2 = ("left", "right") if left_is_left_half else ("right", "left")
    R0 = c2["R_world"] @ c1["R_world"].T
    T0 = c2["t_world"] - R0 @ c1["t_world"]
    obj = [v.obj_both for v in views if len(v.obj_both) >= 6]
    i1 = [getattr(v, f"img_both_{s1}") for v in views if len(v.obj_both) >= 6]
    i2 = [getattr(v, f"img_both_{s2}") for v in views if len(v.obj_both) >= 6]
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 300, 1e-12)
    # R, T on the dots both halves see (OpenCV 5 starts from the per-view poses;
    # it has no extrinsic guess). R0, T0 from the two registrations are kept
    # in the report as a cross-check.
    rms_s, _, _, _, _, R, T, _E, _F = cv2.stereoCalibrate(
        obj, i1, i2, c1["K"], c1["D"], c2["K"], c2["D"], size, flags=cv2.CALIB_FIX_INTRINSIC | flags, criteria=crit)
    # On bench-a it diverged (RMS 678 px, a 951 mm baseline) where the two
    # registrations agree on ~8 mm: then the registrations' R0, T0 are used.
    extrinsics = "stereoCalibrate"
    if not np.linalg.norm(T.ravel() - T0) < 0.25 * np.linalg.norm(T0):
        R, T, extrinsics = R0, T0.reshape(3, 1), "registration"
    R1, R2, P1, P2, Q, _roi1, _roi2 = cv2.stereoRectify(c1["K"], c1["D"], c2["K"], c2["D"], size, R, T,
                                                         flags=cv2.CALIB_ZERO_DISPARITY, alpha=0)
    # stereoRectify's choice of the new principal point looks at the whole
    # image outline, where the prism's distortion model (fitted on one half)
    # is meaningless; centre the dots both halves see instead, at the focal
    # length the rows have (fy: the prism compresses columns, not rows).
    f = float(c1["K"][1, 1])
    shared = np.concatenate(i1).reshape(-1, 1, 2).astype(np.float64)
    xn = cv2.undistortPoints(shared, c1["K"], c1["D"], R=R1).reshape(-1, 2)
    cx = size[0] / 2 - f * float(np.median(xn[:, 0]))
    cy = size[1] / 2 - f * float(np.median(xn[:, 1]))
    tx = float((R2 @ T.ravel())[0])  # the rectified baseline (negative: camera 2 to the right)
    P1 = np.array([[f, 0, cx, 0], [0, f, cy, 0], [0, 0, 1, 0]])
    P2 = np.array([[f, 0, cx, f * tx], [0, f, cy, 0], [0, 0, 1, 0]])
    Q = np.array([[1, 0, 0, -cx], [0, 1, 0, -cy], [0, 0, 0, f], [0, 0, -1 / tx, 0]])
    zs = [v.z_mm for v in fronto]
    hulls = {side: cv2.convexHull(np.concatenate([getattr(v, f"img_{side}") for v in views])).reshape(-1, 2)
             .astype(np.float64) for side in ("left", "right")}
    report = {"views": [v.name for v in views], "posed_views": len(posed), "fronto_views": len(fronto),
              "rms_left_px": cams["left"]["rms"], "rms_right_px": cams["right"]["rms"], "rms_stereo_px": float(rms_s),
              "mean_error_per_view_left_px": cams["left"]["per_view"],
              "mean_error_per_view_right_px": cams["right"]["per_view"],
              "overall_mean_error_px": float(np.mean(cams["left"]["per_view"] + cams["right"]["per_view"])),
              "registration_mean_error_px": [cams["left"]["reg"], cams["right"]["reg"]],
              "centre_left_mm": centre["left"].tolist(), "centre_right_mm": centre["right"].tolist(),
              "baseline_mm": float(np.linalg.norm(T)), "rectified_baseline_mm": abs(tx),
              "extrinsics_from": extrinsics, "T_mm": T.ravel().tolist(), "T_from_registration_mm": T0.tolist(),
              "R_deg": (cv2.Rodrigues(R)[0].ravel() * 180 / np.pi).tolist(),
              "R_from_registration_deg": (cv2.Rodrigues(R0)[0].ravel() * 180 / np.pi).tolist(),
              "left_is_left_half": left_is_left_half,
              "focal_left_px": [float(cams["left"]["K"][0, 0]), float(cams["left"]["K"][1, 1])],
              "focal_right_px": [float(cams["right"]["K"][0, 0]), float(cams["right"]["K"][1, 1])],
              "rectified_focal_px": f, "flags": int(flags)}
    return StereoCalibration(band, size[0], size[1], tuple(int(c) for c in split_cols), left_is_left_half,
                             c1["K"], c1["D"], c2["K"], c2["D"], R, T.ravel(), R1, R2, P1, P2, Q, tuple(size),
                             c1["R_world"], c1["t_world"], (float(min(zs)), float(max(zs))), hulls["left"],
                             hulls["right"], report)


def save_calibration(path: str | Path, calib: StereoCalibration) -> Path:
    """Write ``DIR/virtual_stereo.json`` atomically; returns the file."""
    return atomic_write(Path(path) / "virtual_stereo.json", json.dumps(calib.to_json(), indent=1) + "\n")


def load_calibration(path: str | Path) -> StereoCalibration:
    """Read a calibration written by :func:`save_calibration` (a directory or the JSON file)."""
    p = Path(path)
    f = p / "virtual_stereo.json" if p.is_dir() else p
    try:
        d = json.loads(f.read_text())
    except (OSError, ValueError) as exc:
        raise TablesError(f"cannot read a virtual-stereo calibration ({exc}); expected virtual_stereo.json "
                          f"written by prismdepth calibrate --method virtual-stereo", path=str(f)) from None
    return StereoCalibration.from_json(d, str(f))


def run_virtual_stereo_calibration(captures: str | Path, posed: str | Path, out: str | Path,
                                   band: str = "green", flags: int = CALIB_FLAGS) -> StereoCalibration:
    """The I/O edge: a fronto-parallel set (known z) and a posed set in, ``out/virtual_stereo.json`` out."""
    cs_f = read_capture_set(captures)
    cs_p = read_capture_set(posed)
    if (cs_f.width, cs_f.height) != (cs_p.width, cs_p.height):
        raise CalibrationError(f"{posed} is {cs_p.width}x{cs_p.height} but {captures} is {cs_f.width}x{cs_f.height}; "
                               f"render both at one size")
    fronto, split = detect_views(cs_f, band)
    views, _ = detect_views(cs_p, band)
    calib = calibrate_virtual_stereo(views, fronto, (cs_f.width, cs_f.height), split, band, flags)
    save_calibration(out, calib)
    return calib


# ----------------------------------------------------------------------------- depth


@dataclass(frozen=True)
class SgbmParams:
    """StereoSGBM and its filters (paper 002's pipeline)."""

    #: Measured on bench-a and bench-b (planes at 820 and 1130 mm, the slanted
    #: plane, sphere-box-wall; 1640x1232): RMS |dZ|/Z falls from block 7 to 21-23
    #: (bench-a plane-820: 10.7 % at 7, 9.8 % at 11, 8.0 % at 21) and breaks down
    #: from 25-27 (points halve, RMS 11-17 %). The rectified columns are ~2.3x
    #: the native ones (rows' focal length), so 21 spans ~9 native columns.
    block_px: int = 21
    prefilter: tuple[str, ...] = ()  #: any of PREFILTERS, applied in order to both images
    wls: bool = False  #: WLS disparity filtering (needs opencv-contrib's ximgproc)
    wls_lambda: float = 8000.0
    wls_sigma: float = 1.5
    uniqueness: int = 10
    speckle_window_px: int = 100  #: connected regions smaller than this are removed (0: no speckle filter)
    speckle_range_px: int = 1  #: max disparity step within a region (OpenCV multiplies it by 16)
    z_margin: float = 0.1  #: disparity search covers the calibrated z range +-10 %
    step_px: int = 5  #: report one point per step x step block of the rectified left image
    mode: int = cv2.STEREO_SGBM_MODE_SGBM_3WAY

    def __post_init__(self):
        bad = [p for p in self.prefilter if p not in PREFILTERS]
        if bad:
            raise ValueError(f"prefilter: unknown {bad}; expected any of {', '.join(PREFILTERS)}")
        if self.block_px < 1 or self.block_px % 2 == 0:
            raise ValueError(f"block_px: expected an odd number >= 1, found {self.block_px}")

    @property
    def method(self) -> str:
        """The ``method`` field of bench rows: virtual-stereo-sgbm with its variant suffixes."""
        return "virtual-stereo-sgbm" + ("+prefilter" if self.prefilter else "") + ("+wls" if self.wls else "")


def _prefilter(img: NDArray[np.uint8], names: Sequence[str]) -> NDArray[np.uint8]:
    for n in names:
        if n == "median":
            img = cv2.medianBlur(img, 3)
        elif n == "nlmeans":
            img = cv2.fastNlMeansDenoising(img, None, h=5, templateWindowSize=7, searchWindowSize=21)
        elif n == "bilateral":
            img = cv2.bilateralFilter(img, 5, 25, 5)
    return img


def _maps(calib: StereoCalibration):
    m1 = cv2.initUndistortRectifyMap(calib.K1, calib.D1, calib.R1, calib.P1, calib.rect_size, cv2.CV_32FC1)
    m2 = cv2.initUndistortRectifyMap(calib.K2, calib.D2, calib.R2, calib.P2, calib.rect_size, cv2.CV_32FC1)
    return m1, m2


def rectify_pair(calib: StereoCalibration, channel: NDArray[np.float32], maps=None):
    """Rectified (stereo-left, stereo-right) uint8 images of one band channel, and the maps used.

    Each virtual camera sees only its own half, and only where its dots were
    seen during calibration (the convex hull): everything else is blanked
    before remapping, so a rectified pixel never takes its value from the
    other view or from where the distortion model folds over.
    """
    maps = maps or _maps(calib)
    img = np.clip(channel * 255.0 + 0.5, 0, 255).astype(np.uint8)
    halves = []
    for hull in (calib.hull_left, calib.hull_right):
        mask = np.zeros(img.shape, np.uint8)
        cv2.fillConvexPoly(mask, np.rint(hull).astype(np.int32), 1)
        halves.append(img * mask)
    a, b = halves if calib.left_is_left_half else halves[::-1]
    (m1x, m1y), (m2x, m2y) = maps
    r1 = cv2.remap(a, m1x, m1y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    r2 = cv2.remap(b, m2x, m2y, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return r1, r2, maps


def _disparity_range(calib: StereoCalibration, margin: float) -> tuple[int, int]:
    # Rectified: Z = -f * Tx / d (Q's last rows), so the calibrated z range bounds d.
    ftx = calib.P2[0, 3]
    z0, z1 = calib.z_range_mm
    d = sorted([-ftx / (z0 * (1 - margin)), -ftx / (z1 * (1 + margin))])
    lo = int(np.floor(d[0])) - 1
    n = int(np.ceil((d[1] - lo + 1) / 16.0)) * 16
    return lo, n


def disparity_sgbm(calib: StereoCalibration, r1: NDArray[np.uint8], r2: NDArray[np.uint8],
                   params: SgbmParams = SgbmParams()) -> NDArray[np.float32]:
    """Disparity (px, float32, NaN where unknown) of the rectified stereo-left image."""
    a = _prefilter(r1, params.prefilter)
    b = _prefilter(r2, params.prefilter)
    lo, n = _disparity_range(calib, params.z_margin)
    bs = params.block_px
    sgbm = cv2.StereoSGBM_create(minDisparity=lo, numDisparities=n, blockSize=bs, P1=8 * bs * bs, P2=32 * bs * bs,
                                 disp12MaxDiff=1, uniquenessRatio=params.uniqueness,
                                 speckleWindowSize=params.speckle_window_px, speckleRange=params.speckle_range_px,
                                 mode=params.mode)
    raw = sgbm.compute(a, b)
    if params.wls:
        if not wls_available():
            raise RuntimeError("WLS filtering needs opencv-contrib (cv2.ximgproc); install prismdepth[contrib] "
                               "in a venv without opencv-python-headless, or drop +wls")
        right = cv2.ximgproc.createRightMatcher(sgbm)
        raw_r = right.compute(b, a)
        wls = cv2.ximgproc.createDisparityWLSFilter(sgbm)
        wls.setLambda(params.wls_lambda)
        wls.setSigmaColor(params.wls_sigma)
        filtered = wls.filter(raw, a, disparity_map_right=raw_r)
        # WLS fills every pixel; keep only where SGBM itself had a disparity.
        raw = np.where(raw >= lo * 16, filtered, raw)
    d = raw.astype(np.float32) / 16.0
    # Invalid: OpenCV writes minDisparity - 1; also drop pixels whose block, in
    # either image, touched the blanked area.
    kernel = np.ones((bs, bs), np.uint8)
    ok1 = cv2.erode((a > 0).astype(np.uint8), kernel) > 0
    ok2 = cv2.erode((b > 0).astype(np.uint8), kernel) > 0
    valid = (raw >= lo * 16) & ok1
    yy, xx = np.nonzero(valid)
    xr = np.rint(xx - d[yy, xx]).astype(int)
    inside = (xr >= 0) & (xr < b.shape[1])
    keep = np.zeros(yy.size, bool)
    keep[inside] = ok2[yy[inside], xr[inside]]
    valid[yy[~keep], xx[~keep]] = False
    return np.where(valid, d, np.nan).astype(np.float32)


@dataclass(frozen=True)
class StereoPoints:
    """Points of one band frame by virtual stereo, in the camera frame, with their left-half pixels."""

    u_px: NDArray[np.float64]
    v_px: NDArray[np.float64]
    xyz_mm: NDArray[np.float64]
    disparity_px: NDArray[np.float64]


def depth_virtual_stereo(calib: StereoCalibration, image: NDArray, params: SgbmParams = SgbmParams(),
                         cache: dict | None = None) -> StereoPoints:
    """3-D points of one band frame (RGB image lit by ``calib.band``) by rectification + SGBM + Q.

    One point per ``params.step_px`` block of the rectified stereo-left image;
    points outside the calibrated z range (+-``z_margin``) are dropped, as the
    model-free lookup drops them.
    """
    cache = {} if cache is None else cache
    if "maps" not in cache:
        cache["maps"] = _maps(calib)
    ch = band_channel(image, calib.band)
    if ch.shape != (calib.height, calib.width):
        raise TablesError(f"the virtual-stereo calibration is for {calib.width}x{calib.height} frames but this "
                          f"frame is {ch.shape[1]}x{ch.shape[0]}; calibrate at this size")
    r1, r2, maps = rectify_pair(calib, ch, cache["maps"])
    disp = disparity_sgbm(calib, r1, r2, params)
    s = params.step_px
    ys, xs = np.mgrid[s // 2:disp.shape[0]:s, s // 2:disp.shape[1]:s]
    d = disp[ys, xs]
    ok = np.isfinite(d)
    xs, ys, d = xs[ok].astype(np.float64), ys[ok].astype(np.float64), d[ok].astype(np.float64)
    hom = np.column_stack([xs, ys, d, np.ones_like(d)]) @ calib.Q.T
    x_rect = hom[:, :3] / hom[:, 3:4]
    x_cam1 = x_rect @ calib.R1  # R1 rotates camera 1 into the rectified frame: x_rect = R1 x_cam1
    xyz = (x_cam1 - calib.t_world) @ calib.R_world  # x_cam1 = R_world x + t_world
    # The point's pixel in the LEFT half (formats.md): through the maps of whichever camera that half is.
    (m1x, m1y), (m2x, m2y) = maps
    if calib.left_is_left_half:
        u = m1x[ys.astype(int), xs.astype(int)].astype(np.float64)
        v = m1y[ys.astype(int), xs.astype(int)].astype(np.float64)
    elif xs.size:
        # The left half is stereo-right here: its rectified pixel is (x - d, y).
        mx, my = (xs - d).astype(np.float32)[None], ys.astype(np.float32)[None]
        u = cv2.remap(m2x, mx, my, cv2.INTER_LINEAR, borderValue=-1.0)[0].astype(np.float64)
        v = cv2.remap(m2y, mx, my, cv2.INTER_LINEAR, borderValue=-1.0)[0].astype(np.float64)
    else:
        u = v = np.zeros(0)
    z0, z1 = calib.z_range_mm
    keep = (np.all(np.isfinite(xyz), axis=1) & (xyz[:, 2] >= z0 * (1 - params.z_margin))
            & (xyz[:, 2] <= z1 * (1 + params.z_margin)) & (u >= 0) & (u < calib.split_cols[0])
            & (v >= 0) & (v < calib.height))
    return StereoPoints(u[keep], v[keep], xyz[keep], d[keep])
