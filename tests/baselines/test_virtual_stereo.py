"""Virtual stereo: the halves calibrated as an OpenCV stereo pair, on posed boards at half size."""

import numpy as np
import pytest

from helpers import HALF
from prismdepth.baselines.virtual_stereo import (
    SgbmParams,
    depth_virtual_stereo,
    load_calibration,
    run_virtual_stereo_calibration,
    save_calibration,
    wls_available,
)
from prismdepth.errors import TablesError

#: Five of the standard poses keep the render short (5 frames at 820x616).
POSES_IDX = (0, 2, 5, 7, 10)


@pytest.fixture(scope="module")
def vs(small_calibration, rig, tmp_path_factory):
    from prismdepth.sim.simulate import STANDARD_POSES, simulate_calibration

    root = tmp_path_factory.mktemp("virtual-stereo")
    simulate_calibration(rig, [], root / "posed", bands=("green",), width=HALF[0], height=HALF[1], seed=5,
                         progress=None, poses=[STANDARD_POSES[i] for i in POSES_IDX])
    return run_virtual_stereo_calibration(small_calibration.captures, root / "posed", root / "vs"), root


def test_calibration_is_a_plausible_stereo_pair(vs):
    calib, _ = vs
    r = calib.report
    # Paper 001 accepts a mean reprojection error below one pixel.
    assert r["overall_mean_error_px"] < 1.0
    assert len(r["mean_error_per_view_left_px"]) == len(POSES_IDX) + 5
    # The default rig's design figure is b_eff = 7.95 mm.
    assert 4.0 < calib.baseline_mm < 14.0
    assert calib.z_range_mm == (600.0, 1200.0)


def test_depth_of_a_plane(vs, rig):
    from prismdepth.sim.render import render_band
    from prismdepth.sim.scene import plane_scene

    calib, _ = vs
    frame = render_band(rig, plane_scene(900.0), "green", width=HALF[0], height=HALF[1], seed=3)
    pts = depth_virtual_stereo(calib, frame.image)
    assert len(pts.u_px) > 200
    assert np.all(pts.u_px < calib.split_cols[0])  # formats.md: the pixel in the left half
    zt = frame.truth_xyz_mm[np.rint(pts.v_px).astype(int), np.rint(pts.u_px).astype(int), 2]
    rel = np.abs(pts.xyz_mm[:, 2] - zt) / zt
    # Measured 1.9 % median at this size (half the disparity of the full frame).
    assert np.nanmedian(rel) < 0.06


def test_round_trip_and_bad_files(vs, tmp_path):
    calib, _ = vs
    save_calibration(tmp_path, calib)
    back = load_calibration(tmp_path)
    np.testing.assert_allclose(back.Q, calib.Q)
    assert back.left_is_left_half == calib.left_is_left_half
    (tmp_path / "x.json").write_text('{"format": "prismdepth.tables/1"}')
    with pytest.raises(TablesError, match="virtual-stereo"):
        load_calibration(tmp_path / "x.json")


def test_params_are_checked():
    with pytest.raises(ValueError, match="prefilter"):
        SgbmParams(prefilter=("gaussian",))
    with pytest.raises(ValueError, match="odd"):
        SgbmParams(block_px=4)
    assert SgbmParams(prefilter=("median",), wls=True).method == "virtual-stereo-sgbm+prefilter+wls"


@pytest.mark.skipif(wls_available(), reason="opencv-contrib is installed: WLS runs")
def test_wls_without_contrib_says_how_to_get_it(vs, rig):
    calib, _ = vs
    img = np.zeros((calib.height, calib.width, 3), np.uint8)
    with pytest.raises(RuntimeError, match="opencv-contrib"):
        depth_virtual_stereo(calib, img, SgbmParams(wls=True))


def test_model_free_calibration_refuses_a_posed_set(vs, tmp_path):
    # A posed set calibrates "fine" as model-free tables (the dots are found and
    # indexed) but every depth would be wrong: it must be refused, naming the fix.
    from prismdepth.calib.run import run_calibration
    from prismdepth.errors import CalibrationError

    _, root = vs
    with pytest.raises(CalibrationError, match=r"tilted/shifted poses .*--method virtual-stereo.*without --poses"):
        run_calibration(root / "posed", tmp_path / "tables", plots=False, progress=None)
    assert not (tmp_path / "tables").exists()  # nothing written
