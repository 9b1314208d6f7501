"""Tests of the ``prismdepth`` command (prismdepth.cli.main), in-process and once as a real process.

Every render here is 82x62 (a twentieth of the sensor width, same field of
view): the command's plumbing is under test, not the renderer.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from helpers import HALF, LEDS
from prismdepth import __version__
from prismdepth.cli.main import main
from prismdepth.formats.bands import BANDS
from prismdepth.formats.capture import DEFAULT_TARGET, read_capture_set
from prismdepth.optics.rig import load_rig

DAEMON = Path(__file__).resolve().parents[2] / "daemon"
SIZE = "82x62"
W, H = 82, 62

BAD_RIG = """
[camera]
width = "1640"
""" + LEDS


def _run(capsys: pytest.CaptureFixture[str], *argv: str) -> tuple[int, str, str]:
    status = main(list(argv))
    out, err = capsys.readouterr()
    return status, out, err


def _tree(path: Path) -> dict[str, bytes]:
    return {str(p.relative_to(path)): p.read_bytes() for p in sorted(path.rglob("*")) if p.is_file()}


# --------------------------------------------------------------------------
# design


def test_version(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["--version"])
    assert info.value.code == 0
    assert capsys.readouterr().out.strip() == f"prismdepth {__version__}"


def test_no_command_is_a_usage_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main([])
    assert info.value.code == 2
    assert "usage: prismdepth" in capsys.readouterr().err


def test_design_json(capsys: pytest.CaptureFixture[str]) -> None:
    status, out, err = _run(capsys, "design", "--json")
    assert status == 0
    report = json.loads(out)
    assert report["rig"] == "sim-default"
    assert (report["width"], report["height"]) == (1640, 1232)
    assert report["matching_precision_px"] == 0.1
    assert [b["band"] for b in report["bands"]] == list(BANDS)
    rig = load_rig("default")
    for band in report["bands"]:
        assert band["wavelength_nm"] == rig.leds[band["band"]].centre_nm
        assert band["z_mm"] == [600.0, 700.0, 800.0, 900.0, 1000.0, 1100.0, 1200.0]
        disparity = np.asarray(band["disparity_px"])
        assert disparity.shape == (7,) and np.all(np.isfinite(disparity))
        assert np.all(np.diff(disparity) > 0), band["band"]  # disparity grows with distance
        assert np.all(np.diff(band["depth_resolution_mm"]) > 0)  # resolution worsens with distance
        assert 1.4 < band["refractive_index"] < 1.6


def test_design_json_at_a_small_size_and_custom_z(capsys: pytest.CaptureFixture[str]) -> None:
    status, out, _ = _run(capsys, "design", "--json", "--size", SIZE, "--z", "900,600", "--precision", "0.5")
    assert status == 0
    report = json.loads(out)
    assert (report["width"], report["height"]) == (W, H)
    assert report["matching_precision_px"] == 0.5
    assert len(report["bands"]) == 3
    for band in report["bands"]:
        assert band["z_mm"] == [600.0, 900.0]
        assert band["disparity_px"][1] > band["disparity_px"][0]


def test_design_text(capsys: pytest.CaptureFixture[str]) -> None:
    status, out, _ = _run(capsys, "design", "--z", "600:800:100")
    assert status == 0
    assert out.startswith("rig sim-default: 1640x1232, f = ")
    for band in BANDS:
        assert f"\n{band}: z (mm)" in out


def test_design_plot(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    pytest.importorskip("matplotlib")
    png = tmp_path / "design.png"
    status, out, err = _run(capsys, "design", "--z", "600,900", "--plot", str(png))
    assert status == 0
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    assert png.stat().st_size > 1000
    assert f"wrote {png}" in err
    assert out.startswith("rig sim-default")


def test_design_as_a_real_process(tmp_path: Path) -> None:
    env = dict(os.environ)
    env["PYTHONPATH"] = os.pathsep.join([str(DAEMON), *filter(None, [env.get("PYTHONPATH")])])
    env.pop("DEBUG", None)
    proc = subprocess.run([sys.executable, "-m", "prismdepth", "design", "--json", "--z", "600,900"],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    report = json.loads(proc.stdout)
    assert len(report["bands"]) == 3
    for band in report["bands"]:
        assert band["disparity_px"][0] < band["disparity_px"][1]
    # An error in a real process: status 2, one line on stderr, no traceback.
    bad = tmp_path / "bad.toml"
    bad.write_text(BAD_RIG)
    proc = subprocess.run([sys.executable, "-m", "prismdepth", "design", "--rig", str(bad)],
                          cwd=tmp_path, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2
    assert proc.stdout == ""
    assert proc.stderr.startswith(f"prismdepth design: error: {bad}: 1 problem(s) in the rig file")
    assert "Traceback" not in proc.stderr


# --------------------------------------------------------------------------
# simulate calibration / scene


def test_simulate_calibration(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out_dir = tmp_path / "cal"
    status, out, err = _run(capsys, "simulate", "calibration", "--z", "600,900", "--size", SIZE,
                            "--out", str(out_dir))
    assert status == 0, err
    assert out.strip() == f"wrote 6 frames ({W}x{H}) to {out_dir}"
    assert "[  6/6]" in err  # progress goes to stderr
    cs = read_capture_set(out_dir)
    assert (cs.width, cs.height) == (W, H)
    assert len(cs.frames) == 6
    assert cs.distances_mm() == (600.0, 900.0)
    assert cs.bands() == BANDS
    assert cs.target == DEFAULT_TARGET
    for z in (600.0, 900.0):
        assert [e.band for e in cs.calibration_frames(z_mm=z)] == list(BANDS)
    image = cs.load_image(cs.frames[0])
    assert image.shape == (H, W, 3) and image.dtype == np.uint8
    assert image.max() > 0  # the board is lit
    sim = cs.extra["simulation"]
    assert sim["kind"] == "calibration"
    assert sim["seed"] == 0
    assert sim["truth"] == {}  # no --truth
    assert sim["rig"] == json.loads(json.dumps(load_rig("default").to_dict()))
    assert not list(out_dir.glob("*.npz"))


def test_simulate_calibration_with_truth(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out_dir = tmp_path / "cal"
    status, _, err = _run(capsys, "simulate", "calibration", "--z", "700", "--size", SIZE, "--truth",
                          "--out", str(out_dir))
    assert status == 0, err
    cs = read_capture_set(out_dir)
    truth = cs.extra["simulation"]["truth"]
    assert sorted(truth) == sorted(e.file for e in cs.frames)
    xyz = np.load(out_dir / truth[cs.frames[0].file])["xyz_mm"]
    z = xyz[..., 2][np.isfinite(xyz[..., 2])]
    # The board at 700 mm fills the middle of the view; the wall is at 2500 mm.
    assert np.any(np.abs(z - 700.0) < 1e-3)


def test_simulate_scene(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out_dir = tmp_path / "scene"
    status, out, err = _run(capsys, "simulate", "scene", "--scene", "default", "--size", SIZE, "--cycles", "2",
                            "--out", str(out_dir))
    assert status == 0, err
    assert out.strip() == f"wrote 6 frames ({W}x{H}) to {out_dir}"
    cs = read_capture_set(out_dir)
    assert len(cs.frames) == 6
    assert cs.target is None and cs.distances_mm() == ()
    assert sorted({e.seq for e in cs.frames}) == [0, 1]
    cycles = cs.scene_cycles()
    assert sorted(cycles) == [0, 1]
    for seq in (0, 1):
        assert tuple(cycles[seq]) == BANDS
    sim = cs.extra["simulation"]
    assert sim["kind"] == "scene"
    assert sim["scene"]["name"] == "sphere-box-wall"
    truth = sim["truth"]
    assert sorted(truth) == sorted(e.file for e in cs.frames)
    for image_file, truth_file in truth.items():
        assert truth_file == image_file[:-4] + ".truth.npz"
        assert (out_dir / truth_file).is_file()
    xyz = np.load(out_dir / truth[cs.frames[0].file])["xyz_mm"]
    assert xyz.shape == (H, W, 3) and xyz.dtype == np.float32
    z = xyz[..., 2][np.isfinite(xyz[..., 2])]
    assert z.size > 0.3 * W * H
    # Box (front ~650 mm), sphere (755 mm) and wall (1100 mm): nothing nearer or farther.
    assert z.min() > 600.0 and z.max() < 1100.5


def test_simulate_scene_without_truth(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out_dir = tmp_path / "scene"
    status, _, err = _run(capsys, "simulate", "scene", "--scene", "plane-900", "--size", SIZE, "--no-truth",
                          "--seed", "3", "--out", str(out_dir))
    assert status == 0, err
    cs = read_capture_set(out_dir)
    assert [e.seq for e in cs.frames] == [0, 0, 0]
    assert cs.extra["simulation"]["truth"] == {}
    assert cs.extra["simulation"]["seed"] == 3
    assert not list(out_dir.glob("*.npz"))


def test_simulate_twice_needs_overwrite(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out_dir = tmp_path / "cal"
    args = ["simulate", "calibration", "--z", "600", "--size", SIZE, "--out", str(out_dir)]
    status, _, err = _run(capsys, *args)
    assert status == 0, err
    first = _tree(out_dir)
    assert "capture.json" in first and len(first) == 4

    status, out, err = _run(capsys, *args, "--seed", "1")
    assert status == 2
    assert out == ""
    assert err.startswith(f"prismdepth simulate: error: {out_dir}: already exists")
    assert _tree(out_dir) == first  # the first set is intact
    assert sorted(p.name for p in tmp_path.iterdir()) == ["cal"]  # no temporary directory left behind
    assert len(read_capture_set(out_dir).frames) == 3

    status, _, err = _run(capsys, *args, "--seed", "1", "--overwrite")
    assert status == 0, err
    second = _tree(out_dir)
    assert sorted(second) == sorted(first)
    assert second != first  # another seed, other noise
    assert read_capture_set(out_dir).extra["simulation"]["seed"] == 1


def test_simulate_scene_twice_without_overwrite(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out_dir = tmp_path / "scene"
    args = ["simulate", "scene", "--scene", "plane-900", "--size", SIZE, "--no-truth", "--out", str(out_dir)]
    assert _run(capsys, *args)[0] == 0
    first = _tree(out_dir)
    status, _, err = _run(capsys, *args)
    assert status == 2 and "already exists" in err
    assert _tree(out_dir) == first


# --------------------------------------------------------------------------
# Errors


@pytest.mark.parametrize("z", ["1200:600:100", "600:1200", "600:1200:0", "0,600", "-600", "abc", ""])
def test_bad_z_is_an_argparse_error(tmp_path: Path, capsys: pytest.CaptureFixture[str], z: str) -> None:
    with pytest.raises(SystemExit) as info:
        main(["simulate", "calibration", "--z", z, "--size", SIZE, "--out", str(tmp_path / "x")])
    assert info.value.code == 2
    err = capsys.readouterr().err
    assert "argument --z: expected distances as START:STOP:STEP (e.g. 600:1200:100)" in err
    assert repr(z) in err
    assert not (tmp_path / "x").exists()


def test_bad_z_for_design(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["design", "--z", "1200:600:100"])
    assert info.value.code == 2
    assert "argument --z" in capsys.readouterr().err


@pytest.mark.parametrize("size", ["82", "82x", "0x62", "82x-62", "axb", "82x62x3"])
def test_bad_size_is_an_argparse_error(capsys: pytest.CaptureFixture[str], size: str) -> None:
    with pytest.raises(SystemExit) as info:
        main(["design", "--size", size])
    assert info.value.code == 2
    assert f"argument --size: expected WIDTHxHEIGHT such as 820x616, found {size!r}" in capsys.readouterr().err


def test_missing_out_is_an_argparse_error(capsys: pytest.CaptureFixture[str]) -> None:
    with pytest.raises(SystemExit) as info:
        main(["simulate", "scene"])
    assert info.value.code == 2
    assert "--out" in capsys.readouterr().err


@pytest.mark.parametrize("command", [["design"], ["simulate", "calibration", "--z", "600", "--size", SIZE],
                                     ["simulate", "scene", "--size", SIZE],
                                     ["render", "--size", SIZE]])
def test_bad_rig_file(tmp_path: Path, capsys: pytest.CaptureFixture[str], command: list[str]) -> None:
    bad = tmp_path / "bad.toml"
    bad.write_text(BAD_RIG)
    argv = [*command, "--rig", str(bad)]
    if command[0] != "design":
        argv += ["--out", str(tmp_path / ("out.png" if command[0] == "render" else "out"))]
    status, out, err = _run(capsys, *argv)
    assert status == 2
    assert out == ""
    name = " ".join(command[:1])
    assert err.startswith(f"prismdepth {name}: error: {bad}: 1 problem(s) in the rig file")
    assert "[camera] width: expected an integer, found '1640'" in err
    assert "Traceback" not in err
    assert not (tmp_path / "out").exists()


def test_unknown_rig_name(capsys: pytest.CaptureFixture[str]) -> None:
    status, _, err = _run(capsys, "design", "--rig", "no-such-rig")
    assert status == 2
    assert "no packaged rig of that name; packaged rigs: bench-a, bench-b, default" in err


def test_missing_rig_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    status, _, err = _run(capsys, "design", "--rig", str(tmp_path / "gone.toml"))
    assert status == 2
    assert f"{tmp_path / 'gone.toml'}: cannot read rig file" in err


def test_debug_shows_the_traceback(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                   monkeypatch: pytest.MonkeyPatch) -> None:
    monkeypatch.setenv("DEBUG", "1")
    status, _, err = _run(capsys, "design", "--rig", "no-such-rig")
    assert status == 2
    assert "Traceback" in err and "RigError" in err
    assert "prismdepth design: error: no rig file 'no-such-rig'" in err


def test_bad_scene_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "scene.toml"
    bad.write_text('[[objects]]\ntype = "cone"\n')
    status, _, err = _run(capsys, "simulate", "scene", "--scene", str(bad), "--size", SIZE,
                          "--out", str(tmp_path / "out"))
    assert status == 2
    assert err.startswith(f"prismdepth simulate: error: {bad}: 1 problem(s) in the scene file")
    assert "objects[0].type: expected plane, sphere or box, found 'cone'" in err
    assert not (tmp_path / "out").exists()


def test_wrong_aspect_size(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    status, _, err = _run(capsys, "simulate", "scene", "--size", "100x100", "--out", str(tmp_path / "out"))
    assert status == 2
    assert "a 100x100 render does not keep the 1640x1232 aspect ratio" in err and "e.g. 100x75" in err
    assert not (tmp_path / "out").exists()


@pytest.mark.parametrize(("what", "flag"), [("calibration", "--frames"), ("scene", "--cycles")])
def test_zero_frames_or_cycles(tmp_path: Path, capsys: pytest.CaptureFixture[str], what: str, flag: str) -> None:
    argv = ["simulate", what, "--size", SIZE, flag, "0", "--out", str(tmp_path / "out")]
    if what == "calibration":
        argv += ["--z", "600"]
    status, _, err = _run(capsys, *argv)
    assert status == 2
    assert f"{flag}: expected 1 or more, found 0" in err
    assert not (tmp_path / "out").exists()


def test_binary_rig_file(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    bad = tmp_path / "rig.toml"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n\xff\xfe")
    status, _, err = _run(capsys, "design", "--rig", str(bad))
    assert status == 2 and str(bad) in err


# --------------------------------------------------------------------------
# render


def test_render_one_frame(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    import cv2

    png = tmp_path / "frame.png"
    status, out, err = _run(capsys, "render", "--scene", "board:900", "--band", "red", "--size", SIZE,
                            "--out", str(png))
    assert status == 0, err
    assert out.strip() == f"wrote {png}"
    image = cv2.imread(str(png), cv2.IMREAD_UNCHANGED)
    assert image.shape == (H, W, 3) and image.dtype == np.uint8
    assert image.max() > 0


def test_render_into_a_missing_folder(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    png = tmp_path / "no" / "frame.png"
    status, _, err = _run(capsys, "render", "--scene", "board:900", "--size", SIZE, "--out", str(png))
    assert status == 2
    assert f"{png}: could not write the PNG" in err


def test_render_to_a_file_that_is_not_png(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    status, _, err = _run(capsys, "render", "--scene", "board:900", "--size", SIZE,
                          "--out", str(tmp_path / "frame.txt"))
    assert status == 2
    assert "expected a file name ending in .png" in err


# --------------------------------------------------------------------------
# run, echo and snapshot: one definition of the Zenoh options


def test_run_echo_and_snapshot_share_the_zenoh_options(capsys: pytest.CaptureFixture[str]) -> None:
    from prismdepth.cli.main import _parser, _zenoh_settings

    parser = _parser()
    # run: an option not given is None, so the config's [zenoh] value stands (an empty list would
    # replace the file's endpoints with none).
    args = parser.parse_args(["run"])
    assert (args.zenoh_config, args.connect, args.listen) == (None, None, None)
    args = parser.parse_args(["run", "--zenoh-config", "z.json5", "--connect", "tcp/10.0.0.2:7447",
                              "--connect", "tcp/10.0.0.3:7447", "--listen", "tcp/0.0.0.0:7447"])
    assert args.zenoh_config == "z.json5" and args.listen == ["tcp/0.0.0.0:7447"]
    assert args.connect == ["tcp/10.0.0.2:7447", "tcp/10.0.0.3:7447"]
    # The subscribers' own options are not the daemon's: its config file has [zenoh] mode, prefix, scouting.
    for option in ("--mode=peer", "--prefix=x", "--no-multicast-scouting"):
        with pytest.raises(SystemExit):
            parser.parse_args(["run", option])
        assert f"unrecognized arguments: {option}" in capsys.readouterr().err
    for command in (["echo"], ["snapshot", "--out", "x.png"]):
        s = _zenoh_settings(parser.parse_args(command))
        assert (s.config_file, s.mode, s.connect, s.listen, s.prefix, s.multicast_scouting) == \
            (None, None, [], [], "prismdepth", None), command
        s = _zenoh_settings(parser.parse_args([*command, "--zenoh-config", "z.json5", "--mode", "client",
                                               "--connect", "tcp/10.0.0.2:7447", "--listen", "tcp/0.0.0.0:1",
                                               "--listen", "tcp/0.0.0.0:2", "--prefix", "robot1",
                                               "--no-multicast-scouting"]))
        assert (str(s.config_file), s.mode, s.connect, s.listen, s.prefix, s.multicast_scouting) == \
            ("z.json5", "client", ["tcp/10.0.0.2:7447"], ["tcp/0.0.0.0:1", "tcp/0.0.0.0:2"], "robot1", False)


@pytest.mark.parametrize("argv", [["snapshot", "--out", "x.png", "--timeout", "-1"],
                                  ["snapshot", "--out", "x.png", "--timeout", "nan"],
                                  ["echo", "--duration", "nan"], ["echo", "--duration", "0"],
                                  ["run", "--duration", "nan"], ["run", "--duration", "-5"]])
def test_durations_and_timeouts_must_be_positive_and_finite(capsys: pytest.CaptureFixture[str],
                                                            argv: list[str]) -> None:
    # Regression: these were plain floats. snapshot --timeout -1 opened a session and then died with a
    # traceback (queue.get: "'timeout' must be a non-negative number"); echo --duration nan and run
    # --duration nan never reached their deadline and ran until killed.
    code = ("import sys\nfrom prismdepth.cli.main import main\n"
            f"sys.exit(main({[*argv, *(['--no-multicast-scouting'] if argv[0] != 'run' else [])]!r}))\n")
    env = {**os.environ, "PYTHONPATH": str(Path(__file__).resolve().parents[2] / "daemon")}
    proc = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, timeout=60)
    assert proc.returncode == 2, proc.stderr
    assert "expected a positive, finite number" in proc.stderr and "Traceback" not in proc.stderr


# --------------------------------------------------------------------------
# The bad-input audit of 2026-12-14: each of these was a traceback (or exit 0) before.


@pytest.mark.parametrize("argv, needle", [
    (["design", "--precision", "-1"], "argument --precision: expected a positive, finite number, got '-1'"),
    (["simulate", "calibration", "--z", "600:1200:300", "--seed", "-1"],
     "argument --seed: expected a whole number 0 or more, found '-1'"),
    (["simulate", "calibration", "--z", "600:1200:300", "--bands", "red,yellow"],
     "argument --bands: expected a comma-separated list of distinct bands from red,green,blue, found 'red,yellow'"),
    (["simulate", "calibration", "--z", "600:1200:300", "--bands", ","], "argument --bands"),
    (["simulate", "calibration", "--z", "600:1200:300", "--size", "164000x123200"],
     "argument --size: expected WIDTHxHEIGHT with sides of at most 10000 px"),
])
def test_bad_values_are_refused_by_the_parser_before_any_work(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                               argv: list[str], needle: str) -> None:
    if argv[0] == "simulate":
        argv = [*argv, "--out", str(tmp_path / "x")]
    with pytest.raises(SystemExit) as info:
        main(argv)
    assert info.value.code == 2
    assert needle in capsys.readouterr().err
    assert not (tmp_path / "x").exists()


@pytest.mark.parametrize("scene", ["board:abc", "board:-600", "board:600,700"])
def test_a_bad_board_distance_for_render_is_one_line(tmp_path: Path, capsys: pytest.CaptureFixture[str],
                                                     scene: str) -> None:
    status, _, err = _run(capsys, "render", "--scene", scene, "--size", SIZE, "--out", str(tmp_path / "r.png"))
    assert status == 2 and "Traceback" not in err
    assert err.startswith(f"prismdepth render: error: --scene {scene}: ") and "such as board:900" in err
    assert not (tmp_path / "r.png").exists()


@pytest.mark.parametrize("out", ["", "a_dir", "a_file/depth.npz"])
def test_depth_refuses_an_out_that_cannot_be_a_file_before_matching(small_calibration, small_scene, tmp_path: Path,
                                                                    capsys: pytest.CaptureFixture[str],
                                                                    monkeypatch, out: str) -> None:
    import prismdepth.baselines.methods as methods

    (tmp_path / "a_dir").mkdir()
    (tmp_path / "a_file").write_text("keep me")
    monkeypatch.chdir(tmp_path)
    matched = []
    monkeypatch.setattr(methods, "depth_cycle", lambda *a, **k: matched.append(1))
    status, _, err = _run(capsys, "depth", "--tables", str(small_calibration.tables_dir),
                          "--captures", str(small_scene.captures), "--out", out)
    assert status == 2 and "Traceback" not in err, err
    assert {"": "expected a file name for the depth file", "a_dir": "a_dir: is a directory; expected a file name",
            "a_file/depth.npz": "a_file is a file, not a directory"}[out] in err
    assert matched == []  # refused before the first cycle
    assert (tmp_path / "a_file").read_text() == "keep me" and not any((tmp_path / "a_dir").iterdir())


def test_depth_says_which_frames_it_did_not_use(small_calibration, small_scene, tmp_path: Path,
                                                capsys: pytest.CaptureFixture[str]) -> None:
    # A blue frame labelled green: the cycle has two greens and no blue. Before, exit 0 and not a word.
    import json
    import shutil

    captures = tmp_path / "scene"
    shutil.copytree(small_scene.captures, captures)
    for p in [captures, *captures.iterdir()]:
        p.chmod(0o755 if p.is_dir() else 0o644)
    doc = json.loads((captures / "capture.json").read_text())
    for f in doc["frames"]:
        if f["band"] == "blue":
            f["band"] = "green"
    (captures / "capture.json").write_text(json.dumps(doc))
    status, out, err = _run(capsys, "depth", "--tables", str(small_calibration.tables_dir),
                            "--captures", str(captures), "--out", str(tmp_path / "d.npz"))
    assert status == 0, err
    assert "note: 1 frame(s) not used: a cycle (seq) held more than one frame of a band, and only the first " \
           "listed in capture.json was" in err
    assert "wrote" in out


def test_calibrate_refuses_a_scene_set_saying_what_it_needs(small_scene, tmp_path: Path,
                                                           capsys: pytest.CaptureFixture[str]) -> None:
    status, _, err = _run(capsys, "calibrate", "--captures", str(small_scene.captures), "--out", str(tmp_path / "t"))
    assert status == 2 and "Traceback" not in err
    assert "z =  mm" not in err  # the progress line came first, with no distances
    assert "not a calibration set (no target in capture.json: its frames carry seq, a scene's); expected the " \
           "board's frames at known distances (z_mm)" in err
    assert not (tmp_path / "t").exists()


def test_a_config_path_that_is_a_directory_says_what_is_expected(tmp_path: Path,
                                                                 capsys: pytest.CaptureFixture[str]) -> None:
    status, _, err = _run(capsys, "config", "check", str(tmp_path))
    assert status == 2
    assert "cannot read the config file (it is a directory); expected a TOML file such as " \
           "`prismdepth config default > FILE` writes" in err


def test_warm_compiles_into_the_keyed_cache_and_says_where(small_calibration, capsys: pytest.CaptureFixture[str],
                                                           monkeypatch: pytest.MonkeyPatch) -> None:
    # install-pi.sh's step: the kernels the daemon's warm-up runs, for the config's [depth] settings.
    from prismdepth.runtime import pipeline

    warmed = []
    real = pipeline.warm_up

    def warm_up(tables, params, cache, **kwargs):
        warmed.append(tuple(tables.bands))
        return real(tables, params, cache, **kwargs)

    monkeypatch.setattr(pipeline, "warm_up", warm_up)
    status, out, err = _run(capsys, "warm", "--tables", str(small_calibration.tables_dir))
    assert status == 0, err
    assert warmed == [BANDS]
    assert out.startswith(f"warmed the kernels for {', '.join(BANDS)} at {HALF[0]}x{HALF[1]} in "), out
    cache_dir = os.environ["NUMBA_CACHE_DIR"]  # keyed by the sources: <root>/<16 hex digits>
    assert f"numba cache: {cache_dir}" in out and len(Path(cache_dir).name) == 16


def test_warm_without_tables_says_what_to_do(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    status, out, err = _run(capsys, "warm", "--tables", str(tmp_path / "none"))
    assert status == 2 and out == ""
    assert f"prismdepth warm: error: {tmp_path / 'none'}: no tables.json" in err and "calibrate first" in err
