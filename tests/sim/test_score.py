"""prismdepth score: a depth file against the simulator's ground truth, and the files it refuses."""

from __future__ import annotations

import numpy as np
import pytest

from helpers import SMALL
from prismdepth.cli.main import main
from prismdepth.errors import PrismDepthError
from prismdepth.formats.depthfile import DEPTH_KEYS, save_depth
from prismdepth.sim.score import DEPTH_KEYS as SCORE_KEYS
from prismdepth.sim.score import score_depth


@pytest.fixture(scope="module")
def scene(tmp_path_factory, rig):
    """A plane at 900 mm at a fifth of the sensor size, one cycle, with ground truth; and its green truth."""
    from prismdepth.sim.scene import load_scene
    from prismdepth.sim.simulate import simulate_scene

    out = tmp_path_factory.mktemp("score") / "scene"
    cs = simulate_scene(rig, load_scene("plane-900"), out, width=SMALL[0], height=SMALL[1], seed=1, progress=None)
    green = next(iter(cs.scene_cycles().values()))["green"][0]
    return out, np.load(out / cs.extra["simulation"]["truth"][green.file])["xyz_mm"]


def depth_arrays(u, v, z, seq=0) -> dict:
    n = len(u)
    return {"seq": np.full(n, seq), "u": np.asarray(u, float), "v": np.asarray(v, float), "x_mm": np.zeros(n),
            "y_mm": np.zeros(n), "z_mm": np.asarray(z, float), "n_bands": np.full(n, 3), "sigma_mm": np.ones(n)}


def test_the_keys_score_reads_are_the_depth_files():
    assert SCORE_KEYS == tuple(DEPTH_KEYS)


def test_scores_against_the_truth_at_each_point(scene, tmp_path):
    captures, truth = scene
    vv, uu = np.nonzero(np.isfinite(truth[..., 2]))
    pick = np.linspace(0, vv.size - 1, 20).astype(int)
    u, v = uu[pick].astype(float), vv[pick].astype(float)
    z = truth[vv[pick], uu[pick], 2].astype(float)
    z[:5] *= 1.10  # 5 of 20 points 10 % off
    save_depth(tmp_path / "d.npz", depth_arrays(u + 0.3, v - 0.3, z))  # rounded to the nearest pixel
    (row,) = score_depth(tmp_path / "d.npz", captures)
    assert (row["points"], row["scored"], row["outlier_frac"]) == (20, 20, 0.25)
    assert row["median_rel"] == pytest.approx(0.0, abs=1e-6) and row["n_bands"] == {3: 20}


@pytest.mark.parametrize("u,v", [(-3.0, 10.0), (10.0, -1.0), (float(SMALL[0]), 10.0), (10.0, float(SMALL[1])),
                                 (np.nan, 10.0)])
def test_a_point_outside_the_frame_is_refused_not_scored_against_another_pixel(scene, tmp_path, u, v):
    # Regression: u = -3 indexed the truth from the right edge (numpy's negative index) and was scored
    # against a pixel it is not; u = width raised a bare IndexError.
    captures, _ = scene
    save_depth(tmp_path / "d.npz", depth_arrays([100.0, u], [100.0, v], [900.0, 900.0]))
    with pytest.raises(PrismDepthError, match=rf"1 point\(s\) of seq 0 outside the {SMALL[0]}x{SMALL[1]} frame "
                                              r".*is the depth file from this capture set\?"):
        score_depth(tmp_path / "d.npz", captures)


def test_files_that_are_not_depth_files_are_refused_clearly(scene, tmp_path, capsys):
    captures, _ = scene
    with pytest.raises(PrismDepthError, match=r"missing.npz: no such depth file; expected the .npz that "
                                              r"`prismdepth depth --out FILE.npz` writes"):
        score_depth(tmp_path / "missing.npz", captures)
    np.savez(tmp_path / "other.npz", xyz=np.zeros(3))
    with pytest.raises(PrismDepthError, match=r"other.npz: no seq, u, v, .*sigma_mm array\(s\); .*found xyz"):
        score_depth(tmp_path / "other.npz", captures)
    np.save(tmp_path / "one.npy", np.zeros(3))
    with pytest.raises(PrismDepthError, match=r"one.npy: not a depth file \(a single .npy array\)"):
        score_depth(tmp_path / "one.npy", captures)
    (tmp_path / "text.npz").write_text("seq,u,v\n")
    with pytest.raises(PrismDepthError, match=r"text.npz: not a depth file \(not a zip archive\)") as info:
        score_depth(tmp_path / "text.npz", captures)
    assert "pickle" not in str(info.value)  # numpy's own error would suggest allow_pickle=True
    save_depth(tmp_path / "good.npz", depth_arrays([100.0], [100.0], [900.0]))
    (tmp_path / "cut.npz").write_bytes((tmp_path / "good.npz").read_bytes()[:300])
    with pytest.raises(PrismDepthError, match=r"cut.npz: a truncated or corrupt depth file \(BadZipFile"):
        score_depth(tmp_path / "cut.npz", captures)
    words = depth_arrays([1.0], [1.0], [900.0])
    np.savez(tmp_path / "words.npz", **{**words, "z_mm": np.array(["900"])})
    with pytest.raises(PrismDepthError, match=r"expected numeric arrays .*found \{'z_mm': '<U3'\}"):
        score_depth(tmp_path / "words.npz", captures)
    ragged = depth_arrays([1.0, 2.0], [1.0, 2.0], [900.0, 900.0])
    np.savez(tmp_path / "ragged.npz", **{**ragged, "z_mm": np.ones(3)})
    with pytest.raises(PrismDepthError, match=r"expected equal-length 1-D arrays"):
        score_depth(tmp_path / "ragged.npz", captures)
    save_depth(tmp_path / "seq7.npz", depth_arrays([100.0], [100.0], [900.0], seq=7))
    with pytest.raises(PrismDepthError, match=r"points of seq 7, but .* has cycles 0 only"):
        score_depth(tmp_path / "seq7.npz", captures)
    # and the command says so in one line, exit 2, no traceback (the audit of 2026-12-14 found four that did not)
    assert main(["score", "--depth", str(tmp_path / "missing.npz"), "--captures", str(captures)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("prismdepth score: error: ") and "no such depth file" in err and "Traceback" not in err


@pytest.mark.parametrize("damage", ["missing", "junk", "no xyz_mm"])
def test_a_missing_or_corrupt_ground_truth_file_is_named(scene, tmp_path, damage):
    # The audit of 2026-12-14: a deleted truth file was a FileNotFoundError traceback, a junk one numpy's
    # "pickled data" ValueError.
    import shutil

    from prismdepth.errors import CaptureError
    from prismdepth.formats.capture import read_capture_set

    captures = tmp_path / "scene"
    shutil.copytree(scene[0], captures)
    cs = read_capture_set(captures)
    green = next(iter(cs.scene_cycles().values()))["green"][0]
    truth = captures / cs.extra["simulation"]["truth"][green.file]
    if damage == "missing":
        truth.unlink()
    elif damage == "junk":
        truth.write_text("junk")
    else:
        np.savez(truth, xyz=np.zeros((2, 2, 3)))
    save_depth(tmp_path / "d.npz", depth_arrays([100.0], [100.0], [900.0]))
    with pytest.raises((CaptureError, PrismDepthError), match=rf"{truth.name}: .*expected the ground truth of "
                                                              rf"{green.file} .*simulate the scene again"):
        score_depth(tmp_path / "d.npz", captures)
