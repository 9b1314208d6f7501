"""Tests of prismdepth.optics.rig: rig files, the camera model's scaling, LED and sensor spectra."""

from __future__ import annotations

import dataclasses
import json
import math
import re
from importlib import resources
from pathlib import Path

import numpy as np
import pytest

from helpers import LEDS  # noqa: E402  (the three LED tables every rig file needs)
from prismdepth.errors import PrismDepthError, RigError
from prismdepth.optics.prism import Prism, PrismPose
from prismdepth.optics.rig import (
    BANDS,
    CameraSpec,
    Led,
    RenderSettings,
    Rig,
    Sensor,
    channel_response,
    led_wavelengths,
    load_rig,
    packaged_rigs,
)


@pytest.fixture(scope="module")
def default_rig() -> Rig:
    return load_rig("default")


def _write(tmp_path: Path, text: str, name: str = "rig.toml") -> Path:
    path = tmp_path / name
    path.write_text(text)
    return path


def _problem_lines(message: str) -> list[str]:
    """The per-problem lines of a RigError message (indented under the summary line)."""
    return [line.strip() for line in message.splitlines()[1:] if line.strip()]


# --------------------------------------------------------------------------
# The packaged default rig.


def test_packaged_rigs_lists_default() -> None:
    assert "default" in packaged_rigs()


def test_default_rig_matches_the_commented_file(default_rig: Rig) -> None:
    rig = default_rig
    assert rig.name == "sim-default"
    assert rig.source == "<packaged rig default>"
    assert (rig.camera.width, rig.camera.height) == (1640, 1232)
    assert rig.camera.focal_length_mm == 3.04
    assert rig.camera.pixel_size_um == 2.24
    assert rig.camera.principal_point_px is None
    assert rig.camera.distortion == (0.02, -0.03, 0.0)
    assert rig.prism.material == "N-BK7"
    assert rig.prism.angle_deg == 45.0
    assert rig.prism.pose == PrismPose(gap_mm=3.0, apex_offset_mm=0.15, roll_deg=0.4, yaw_deg=0.6, pitch_deg=0.0)
    assert tuple(rig.leds) == BANDS
    assert rig.leds["red"] == Led(625.0, 18.0, (-40.0, 30.0, 0.0), 4500.0, 17)
    assert rig.leds["green"].pin == 27
    assert rig.leds["blue"].centre_nm == 465.0
    assert rig.sensor.bit_depth == 10
    assert rig.sensor.max_dn == 1023
    assert rig.sensor.output_bits == 8
    assert rig.sensor.crosstalk[1] == (0.04, 0.92, 0.04)
    assert rig.render == RenderSettings(supersample=2, wavelengths=3)


def test_default_rig_round_trips_through_to_dict(default_rig: Rig) -> None:
    data = default_rig.to_dict()
    back = Rig.from_dict(data)
    assert back.source is None
    assert back == dataclasses.replace(default_rig, source=None)
    # The plain data is what gets written into capture.json: it must be JSON.
    assert Rig.from_dict(json.loads(json.dumps(data))) == back


def test_round_trip_keeps_principal_point_and_led_without_pin() -> None:
    rig = Rig(
        name="custom",
        camera=CameraSpec(width=800, height=600, principal_point_px=(401.0, 299.5)),
        prism=Prism(angle_deg=40.0, material="fused-silica", pose=PrismPose(gap_mm=2.0)),
        leds={b: Led(500.0 + 50 * i, 20.0) for i, b in enumerate(BANDS)},
        sensor=Sensor(output_bits=16, bayer=True),
    )
    data = rig.to_dict()
    assert "pin" not in data["leds"]["red"]
    assert data["camera"]["principal_point_px"] == (401.0, 299.5)
    assert Rig.from_dict(data) == rig


def test_packaged_default_file_loads_by_path(default_rig: Rig) -> None:
    path = resources.files("prismdepth") / "data" / "rigs" / "default.toml"
    rig = load_rig(str(path))
    assert rig.source == str(path)
    assert dataclasses.replace(rig, source=None) == dataclasses.replace(default_rig, source=None)


# --------------------------------------------------------------------------
# Files from disk.


def test_minimal_toml_file_gets_defaults(tmp_path: Path) -> None:
    path = _write(tmp_path, 'name = "tiny"\n' + LEDS)
    rig = load_rig(path)
    assert rig.name == "tiny"
    assert rig.source == str(path)
    assert rig.camera == CameraSpec()
    assert rig.prism == Prism()
    assert rig.sensor == Sensor()
    assert rig.render == RenderSettings()
    assert rig.leds["green"] == Led(525.0, 32.0)


def test_toml_file_with_every_section(tmp_path: Path) -> None:
    text = resources.files("prismdepth").joinpath("data/rigs/default.toml").read_text()
    text = text.replace('name = "sim-default"', 'name = "copy"').replace("width = 1640", "width = 820")
    text = text.replace("height = 1232", "height = 616").replace("bit_depth = 10", "bit_depth = 12")
    rig = load_rig(str(_write(tmp_path, text)))
    assert rig.name == "copy"
    assert (rig.camera.width, rig.camera.height) == (820, 616)
    assert rig.sensor.bit_depth == 12
    assert rig.sensor.max_dn == 4095


def test_json_file_loads(tmp_path: Path, default_rig: Rig) -> None:
    path = tmp_path / "rig.json"
    path.write_text(json.dumps(default_rig.to_dict(), indent=2))
    rig = load_rig(path)
    assert rig.source == str(path)
    assert dataclasses.replace(rig, source=None) == dataclasses.replace(default_rig, source=None)


def test_integers_are_accepted_for_floats(tmp_path: Path) -> None:
    rig = load_rig(_write(tmp_path, "[prism]\ngap_mm = 4\n[camera]\ndistortion = [0, 0, 1]\n" + LEDS))
    assert rig.prism.pose.gap_mm == 4.0 and isinstance(rig.prism.pose.gap_mm, float)
    assert rig.camera.distortion == (0.0, 0.0, 1.0)


# --------------------------------------------------------------------------
# Every error names the file, the section and the key, and says what was expected.

# (id, text before the [leds.*] tables, text after them, where, what was expected)
ERROR_CASES = [
    ("top-level-unknown", "colour = 1\n", "", "top level colour",
     "unknown key; valid keys are camera, leds, name, prism, render, sensor"),
    ("camera-unknown", "[camera]\nlens = 3\n", "", "[camera] lens",
     "unknown key; valid keys are distortion, focal_length_mm, height, pixel_size_um, principal_point_px, width"),
    ("prism-unknown", "[prism]\nglass = 1\n", "", "[prism] glass", "unknown key; valid keys are angle_deg"),
    ("led-unknown", "", "colour = 'red'\n", "[leds.blue] colour",
     "unknown key; valid keys are centre_nm, fwhm_nm, pin, position_mm, signal_e_at_1m"),
    ("sensor-unknown", "[sensor]\niso = 100\n", "", "[sensor] iso", "unknown key; valid keys are ambient_e"),
    ("render-unknown", "[render]\nspp = 4\n", "", "[render] spp",
     "unknown key; valid keys are supersample, wavelengths"),
    ("leds-unknown-band", "", "[leds.white]\ncentre_nm = 550.0\nfwhm_nm = 100.0\n", "[leds] white",
     "unknown key; valid keys are blue, green, red"),
    ("width-string", '[camera]\nwidth = "1640"\n', "", "[camera] width", "expected an integer, found '1640'"),
    ("width-bool", "[camera]\nwidth = true\n", "", "[camera] width", "expected an integer, found True"),
    ("width-float", "[camera]\nwidth = 1640.0\n", "", "[camera] width", "expected an integer, found 1640.0"),
    ("focal-zero", "[camera]\nfocal_length_mm = 0\n", "", "[camera] focal_length_mm",
     "expected a positive number, found 0"),
    ("gap-negative", "[prism]\ngap_mm = -1\n", "", "[prism] gap_mm", "expected a positive number, found -1"),
    ("gap-inf", "[prism]\ngap_mm = inf\n", "", "[prism] gap_mm", "expected a finite number, found inf"),
    ("distortion-2", "[camera]\ndistortion = [0.1, 0.2]\n", "", "[camera] distortion",
     "expected a list of 3 numbers, found [0.1, 0.2]"),
    ("principal-point-3", "[camera]\nprincipal_point_px = [1, 2, 3]\n", "", "[camera] principal_point_px",
     "expected a list of 2 numbers"),
    ("crosstalk-2x2", "[sensor]\ncrosstalk = [[1.0, 0.0], [0.0, 1.0]]\n", "", "[sensor] crosstalk",
     "expected a 3x3 matrix of non-negative numbers, found [[1.0, 0.0], [0.0, 1.0]]"),
    ("crosstalk-negative", "[sensor]\ncrosstalk = [[1.0, 0, 0], [0, 1.0, 0], [0, -0.1, 1.0]]\n", "",
     "[sensor] crosstalk", "expected a 3x3 matrix of non-negative numbers"),
    ("bit-depth-20", "[sensor]\nbit_depth = 20\n", "", "[sensor] bit_depth", "expected 8..16 bits, found 20"),
    ("output-bits-12", "[sensor]\noutput_bits = 12\n", "", "[sensor] output_bits", "expected 8 or 16, found 12"),
    ("shot-noise-int", "[sensor]\nshot_noise = 1\n", "", "[sensor] shot_noise", "expected true or false, found 1"),
    ("read-noise-negative", "[sensor]\nread_noise_e = -1.0\n", "", "[sensor] read_noise_e",
     "expected zero or more, found -1.0"),
    ("material-glass", '[prism]\nmaterial = "glass"\n', "", "[prism] material",
     "unknown glass 'glass'; expected one of ['N-BK7', 'fused-silica']"),
    ("angle-out-of-range", "[prism]\nangle_deg = 70.0\n", "", "[prism] angle_deg",
     "expected a wedge angle between 10 and 60 degrees, found 70.0"),
    ("supersample-zero", "[render]\nsupersample = 0\n", "", "[render] supersample",
     "expected a positive number, found 0"),
]


@pytest.mark.parametrize(("before", "after", "where", "expected"),
                         [c[1:] for c in ERROR_CASES], ids=[c[0] for c in ERROR_CASES])
def test_one_problem_names_file_section_key_and_expectation(
        tmp_path: Path, before: str, after: str, where: str, expected: str) -> None:
    path = _write(tmp_path, before + LEDS + after)
    with pytest.raises(RigError, match=re.escape(f"{where}: {expected}")) as info:
        load_rig(path)
    message = str(info.value)
    assert message.startswith(f"{path}: 1 problem(s) in the rig file")
    assert info.value.path == str(path)
    assert len(_problem_lines(message)) == 1
    assert isinstance(info.value, ValueError)
    assert isinstance(info.value, PrismDepthError)


def test_missing_led_band(tmp_path: Path) -> None:
    text = LEDS.replace("[leds.green]\ncentre_nm = 525.0\nfwhm_nm = 32.0\n", "")
    path = _write(tmp_path, text)
    with pytest.raises(RigError, match=re.escape("[leds.green] missing LED band 'green'; a rig needs red, "
                                                 "green and blue LEDs")) as info:
        load_rig(path)
    assert str(path) in str(info.value)
    assert len(_problem_lines(str(info.value))) == 1


def test_no_leds_at_all_reports_each_band(tmp_path: Path) -> None:
    with pytest.raises(RigError, match=r"3 problem\(s\)") as info:
        load_rig(_write(tmp_path, 'name = "dark"\n'))
    lines = _problem_lines(str(info.value))
    assert [line.split("]")[0] + "]" for line in lines] == ["[leds.red]", "[leds.green]", "[leds.blue]"]


def test_missing_centre_nm(tmp_path: Path) -> None:
    path = _write(tmp_path, LEDS.replace("centre_nm = 625.0\n", ""))
    with pytest.raises(RigError, match=re.escape("[leds.red] centre_nm: missing; expected a number")) as info:
        load_rig(path)
    assert str(info.value).startswith(f"{path}: 1 problem(s)")


def test_led_that_is_not_a_table(tmp_path: Path) -> None:
    text = LEDS.replace("[leds.blue]\ncentre_nm = 465.0\nfwhm_nm = 22.0\n", "").replace(
        "[leds.red]", "[leds]\nblue = 465\n\n[leds.red]")
    with pytest.raises(RigError, match=re.escape("[leds.blue] expected a table, found int")):
        load_rig(_write(tmp_path, text))


@pytest.mark.parametrize("section", ["camera", "prism", "sensor", "render", "leds"])
def test_section_that_is_not_a_table(tmp_path: Path, section: str) -> None:
    text = f"{section} = 3\n" + ("" if section == "leds" else LEDS)
    with pytest.raises(RigError, match=re.escape(f"[{section}] expected a table, found int")):
        load_rig(_write(tmp_path, text))


def test_several_problems_are_reported_in_one_error(tmp_path: Path) -> None:
    text = (
        "colour = 1\n"
        '[camera]\nwidth = "1640"\ndistortion = [0.1, 0.2]\n'
        '[prism]\ngap_mm = -1\nmaterial = "glass"\n'
        "[sensor]\nbit_depth = 20\noutput_bits = 12\ncrosstalk = [[1, 0], [0, 1]]\n"
        + LEDS.replace("centre_nm = 625.0\n", "").replace("[leds.blue]\ncentre_nm = 465.0\nfwhm_nm = 22.0\n", "")
    )
    path = _write(tmp_path, text)
    with pytest.raises(RigError, match=r"10 problem\(s\) in the rig file") as info:
        load_rig(path)
    message = str(info.value)
    assert message.startswith(f"{path}: ")
    lines = _problem_lines(message)
    assert len(lines) == 10
    for where in ("top level colour:", "[camera] width:", "[camera] distortion:", "[prism] gap_mm:",
                  "[prism] material:", "[sensor] bit_depth:", "[sensor] output_bits:", "[sensor] crosstalk:",
                  "[leds.red] centre_nm:", "[leds.blue] missing LED band"):
        assert sum(line.startswith(where) for line in lines) == 1, (where, lines)


def test_from_dict_without_a_path_and_not_a_table() -> None:
    with pytest.raises(RigError, match="^expected a table at top level, found list$"):
        Rig.from_dict([1, 2])  # type: ignore[arg-type]


def test_json_top_level_array(tmp_path: Path) -> None:
    path = _write(tmp_path, "[1, 2]", "rig.json")
    with pytest.raises(RigError, match=re.escape(f"{path}: expected a table at top level, found list")):
        load_rig(path)


def test_invalid_toml_syntax(tmp_path: Path) -> None:
    path = _write(tmp_path, "name = [\n" + LEDS)
    with pytest.raises(RigError, match=re.escape(f"{path}: not valid TOML: ")):
        load_rig(path)


def test_invalid_json_syntax(tmp_path: Path) -> None:
    path = _write(tmp_path, "{name: 1}", "rig.json")
    with pytest.raises(RigError, match=re.escape(f"{path}: not valid JSON: ")):
        load_rig(path)


def test_missing_file(tmp_path: Path) -> None:
    path = tmp_path / "nope.toml"
    with pytest.raises(RigError, match=re.escape(f"{path}: cannot read rig file: No such file or directory")) as info:
        load_rig(path)
    assert "packaged rig name (bench-a, bench-b, default)" in str(info.value)
    assert isinstance(info.value, ValueError)


def test_unknown_packaged_name_lists_packaged_rigs() -> None:
    listed = ", ".join(packaged_rigs())
    with pytest.raises(RigError, match=re.escape(
            f"no rig file 'no-such-rig' and no packaged rig of that name; packaged rigs: {listed}")):
        load_rig("no-such-rig")


def test_binary_file_gives_rig_error(tmp_path: Path) -> None:
    path = tmp_path / "rig.toml"
    path.write_bytes(b"\xff\xfe\x00 name = 1\n")
    with pytest.raises(RigError, match=re.escape(str(path))):
        load_rig(path)


# --------------------------------------------------------------------------
# CameraSpec.pinhole: scaling the camera to a render size.


def test_pinhole_at_full_size(default_rig: Rig) -> None:
    cam = default_rig.pinhole()
    spec = default_rig.camera
    assert (cam.width, cam.height) == (1640, 1232)
    assert cam.fx_px == pytest.approx(3.04 * 1000.0 / 2.24)
    assert cam.fx_px == cam.fy_px == pytest.approx(spec.focal_length_px)
    assert (cam.cx_px, cam.cy_px) == (819.5, 615.5)
    assert (cam.k1, cam.k2, cam.k3) == spec.distortion


def test_pinhole_half_size(default_rig: Rig) -> None:
    full = default_rig.camera.pinhole()
    half = default_rig.camera.pinhole(820, 616)
    assert (half.width, half.height) == (820, 616)
    assert half.fx_px == pytest.approx(full.fx_px / 2)
    assert half.fy_px == pytest.approx(full.fy_px / 2)
    # The centre of a 1640-wide sensor (819.5) maps to the centre of an 820-wide one (409.5).
    assert half.cx_px == pytest.approx((819.5 + 0.5) * 0.5 - 0.5) == pytest.approx(409.5)
    assert half.cy_px == pytest.approx((615.5 + 0.5) * 0.5 - 0.5) == pytest.approx(307.5)
    assert (half.k1, half.k2, half.k3) == (full.k1, full.k2, full.k3)


def test_pinhole_scaling_keeps_the_sensor_edges_and_field_of_view() -> None:
    spec = CameraSpec(principal_point_px=(800.0, 600.0), distortion=(0.02, -0.03, 0.0))
    full = spec.pinhole()
    for w, h in ((820, 616), (410, 308), (205, 154)):
        s = w / 1640
        cam = spec.pinhole(w, h)
        assert cam.cx_px == pytest.approx((800.0 + 0.5) * s - 0.5)
        assert cam.cy_px == pytest.approx((600.0 + 0.5) * s - 0.5)
        # The sensor's corners (pixel edges at -0.5 and W - 0.5) look along the same rays.
        for (u, v), (uf, vf) in (((-0.5, -0.5), (-0.5, -0.5)), ((w - 0.5, h - 0.5), (1639.5, 1231.5)),
                                 ((-0.5, h - 0.5), (-0.5, 1231.5))):
            np.testing.assert_allclose(cam.pixel_to_ray([u], [v]), full.pixel_to_ray([uf], [vf]), atol=1e-12)


@pytest.mark.parametrize("size", [(820, 820), (820, 600), (1000, 1232), (164, 126), (2, 3)])
def test_pinhole_wrong_aspect_ratio(size: tuple[int, int]) -> None:
    w, h = size
    with pytest.raises(RigError, match=re.escape(f"a {w}x{h} render does not keep the 1640x1232 aspect ratio")):
        CameraSpec().pinhole(w, h)


def test_pinhole_wrong_aspect_suggests_the_right_height() -> None:
    with pytest.raises(RigError, match=re.escape("e.g. 820x616")):
        CameraSpec().pinhole(820, 820)


@pytest.mark.parametrize("size", [(82, 62), (164, 124), (164, 123), (328, 246), (328, 247)])
def test_pinhole_accepts_heights_rounded_to_whole_pixels(size: tuple[int, int]) -> None:
    # 1232 * 82 / 1640 = 61.6 and 1232 * 164 / 1640 = 123.2: one row of rounding is allowed.
    w, h = size
    spec = CameraSpec(principal_point_px=(800.0, 600.0))
    cam = spec.pinhole(w, h)
    assert (cam.width, cam.height) == (w, h)
    # Square pixels: one focal length, scaled with the width.
    assert cam.fx_px == cam.fy_px == pytest.approx(spec.focal_length_px * w / 1640)
    # Each axis keeps its edges: the principal point scales with its own axis.
    assert cam.cx_px == pytest.approx((800.0 + 0.5) * w / 1640 - 0.5)
    assert cam.cy_px == pytest.approx((600.0 + 0.5) * h / 1232 - 0.5)


def test_pinhole_rounded_height_keeps_the_default_principal_point_centred() -> None:
    cam = CameraSpec().pinhole(82, 62)
    assert (cam.cx_px, cam.cy_px) == (pytest.approx(40.5), pytest.approx(30.5))


@pytest.mark.parametrize("size", [(164, 130), (820, 700), (205, 100)])
def test_pinhole_suggested_size_is_accepted(size: tuple[int, int]) -> None:
    with pytest.raises(RigError) as info:
        CameraSpec().pinhole(*size)
    w, h = (int(x) for x in re.search(r"e\.g\. (\d+)x(\d+)", str(info.value)).groups())
    assert w == size[0]
    cam = CameraSpec().pinhole(w, h)
    assert (cam.width, cam.height) == (w, h)


def test_rig_pinhole_is_the_camera_pinhole(default_rig: Rig) -> None:
    assert default_rig.pinhole(82, 62) == default_rig.camera.pinhole(82, 62)


# --------------------------------------------------------------------------
# LED spectra and channel responses.


@pytest.mark.parametrize("count", [1, 2, 3, 4, 7])
@pytest.mark.parametrize("band", BANDS)
def test_led_wavelengths(default_rig: Rig, band: str, count: int) -> None:
    led = default_rig.leds[band]
    lam, weights = led_wavelengths(led, count)
    assert lam.shape == weights.shape == (count,)
    np.testing.assert_allclose(lam + lam[::-1], 2 * led.centre_nm, atol=1e-9)  # symmetric about the centre
    assert lam.mean() == pytest.approx(led.centre_nm, abs=1e-9)
    assert np.all(np.diff(lam) > 0)
    np.testing.assert_allclose(weights, 1.0 / count)
    assert weights.sum() == pytest.approx(1.0)
    assert np.all(np.abs(lam - led.centre_nm) < 2 * led.fwhm_nm)


def test_led_wavelengths_single_sample_is_the_centre() -> None:
    lam, weights = led_wavelengths(Led(600.0, 20.0), 1)
    assert lam.tolist() == [600.0]
    assert weights.tolist() == [1.0]


def test_led_wavelengths_reproduce_the_spread() -> None:
    led = Led(500.0, 30.0)
    sigma = 30.0 / (2 * math.sqrt(2 * math.log(2)))
    lam, _ = led_wavelengths(led, 400)
    assert lam.std() == pytest.approx(sigma, rel=0.03)
    # Three samples: the median of the outer thirds of a Gaussian, +-0.967 sigma.
    lam3, _ = led_wavelengths(led, 3)
    assert lam3[2] - 500.0 == pytest.approx(0.96742 * sigma, rel=1e-4)


def test_channel_response_peaks_near_the_channel_centres(default_rig: Rig) -> None:
    sensor = default_rig.sensor
    lam = np.arange(380.0, 720.0, 0.5)
    resp = channel_response(sensor, lam)
    assert resp.shape == (lam.size, 3)
    for i, centre in enumerate(sensor.channel_centre_nm):
        assert abs(lam[np.argmax(resp[:, i])] - centre) < 10.0
    # The red LED excites mostly the red channel, the blue LED the blue one.
    red = channel_response(sensor, np.array([default_rig.leds["red"].centre_nm]))[0]
    blue = channel_response(sensor, np.array([default_rig.leds["blue"].centre_nm]))[0]
    assert red[0] > 5 * red[1] > red[2]
    assert blue[2] > 3 * blue[1] > blue[0]


def test_channel_response_without_crosstalk_is_gaussian() -> None:
    sensor = Sensor(channel_centre_nm=(600.0, 530.0, 460.0), channel_fwhm_nm=(90.0, 90.0, 80.0),
                    crosstalk=((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0)))
    resp = channel_response(sensor, np.array([600.0, 645.0]))
    assert resp[0, 0] == pytest.approx(1.0)
    assert resp[1, 0] == pytest.approx(0.5)  # half maximum at centre + FWHM/2
    sigma_g = 90.0 / (2 * math.sqrt(2 * math.log(2)))
    assert resp[0, 1] == pytest.approx(math.exp(-0.5 * (70.0 / sigma_g) ** 2))


def test_channel_response_applies_crosstalk_rows() -> None:
    eye = ((1.0, 0.0, 0.0), (0.0, 1.0, 0.0), (0.0, 0.0, 1.0))
    mix = ((0.5, 0.5, 0.0), (0.0, 1.0, 0.0), (0.2, 0.0, 0.8))
    lam = np.array([[450.0, 530.0], [600.0, 650.0]])
    pure = channel_response(Sensor(crosstalk=eye), lam)
    mixed = channel_response(Sensor(crosstalk=mix), lam)
    assert pure.shape == mixed.shape == (2, 2, 3)
    np.testing.assert_allclose(mixed[..., 0], 0.5 * pure[..., 0] + 0.5 * pure[..., 1])
    np.testing.assert_allclose(mixed[..., 1], pure[..., 1])
    np.testing.assert_allclose(mixed[..., 2], 0.2 * pure[..., 0] + 0.8 * pure[..., 2])
    # And the default's rows: output i gets crosstalk[i][j] of channel j.
    default = Sensor()
    np.testing.assert_allclose(channel_response(default, lam), pure @ np.asarray(default.crosstalk).T)
