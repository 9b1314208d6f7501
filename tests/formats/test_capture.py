"""Tests of prismdepth.formats.capture: the prismdepth.capture/1 capture set format."""

from __future__ import annotations

import json
import math
import shutil
import struct
import zlib
from pathlib import Path
from typing import Any, Callable

import cv2
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from prismdepth.errors import CaptureError
from prismdepth.formats.bands import BANDS
from prismdepth.formats.capture import (
    FORMAT,
    CaptureSet,
    CaptureWriter,
    FrameEntry,
    Target,
    read_capture_set,
    write_capture_set,
)

W, H = 64, 48
TARGET = Target(
    rows=31, cols=21, pitch_mm=20.0, dot_diameter_mm=10.0, ref_row=15, ref_col=10, inner_diameter_mm=5.0
)

# The example of formats.md, verbatim: the contract this module implements.
FORMATS_EXAMPLE = """
{
  "format": "prismdepth.capture/1",
  "width": 1640,
  "height": 1232,
  "target": {
    "rows": 31, "cols": 21,
    "pitch_mm": 20.0,
    "dot_diameter_mm": 10.0,
    "reference": {"row": 15, "col": 10, "inner_diameter_mm": 5.0}
  },
  "frames": [
    {"file": "z0600_red.png",   "band": "red",   "z_mm": 600.0},
    {"file": "z0600_green.png", "band": "green", "z_mm": 600.0},
    {"file": "scene_0003_blue.png", "band": "blue", "seq": 3}
  ]
}
"""


@pytest.fixture
def rng() -> np.random.Generator:
    return np.random.default_rng(20240613)


def _image(rng: np.random.Generator, dtype: Any = np.uint8, width: int = W, height: int = H) -> np.ndarray:
    return rng.integers(0, np.iinfo(dtype).max, size=(height, width, 3), dtype=dtype, endpoint=True)


def _png_bytes(width: int, height: int, bit_depth: int, colour_type: int) -> bytes:
    """A PNG signature and IHDR chunk only: enough for the header check."""
    ihdr = struct.pack(">IIBBBBB", width, height, bit_depth, colour_type, 0, 0, 0)
    chunk = b"IHDR" + ihdr
    return (
        b"\x89PNG\r\n\x1a\n"
        + struct.pack(">I", len(ihdr))
        + chunk
        + struct.pack(">I", zlib.crc32(chunk))
    )


@pytest.fixture(scope="module")
def good_set_template(tmp_path_factory: pytest.TempPathFactory) -> Path:
    """A valid mixed set: 2 distances x 3 bands of calibration, one scene cycle.

    Written once per module (the writer fsyncs every file, which is slow on
    some disks); tests get their own copy from `good_set`.
    """
    rng = np.random.default_rng(7)
    path = tmp_path_factory.mktemp("template") / "set"
    with CaptureWriter(path, width=W, height=H, target=TARGET, extra={"meta": {"by": "test"}}) as w:
        for z_mm in (600.0, 700.0):
            for band in BANDS:
                w.add(_image(rng), band, z_mm=z_mm)
        for band in BANDS:
            w.add(_image(rng), band, seq=3)
    return path


@pytest.fixture
def good_set(tmp_path: Path, good_set_template: Path) -> Path:
    """A writable copy of `good_set_template` at ``tmp_path / "set"``."""
    return Path(shutil.copytree(good_set_template, tmp_path / "set"))


def _edit(path: Path, change: Callable[[dict], Any]) -> None:
    json_path = path / "capture.json"
    doc = json.loads(json_path.read_text())
    change(doc)
    json_path.write_text(json.dumps(doc, indent=2))


def _set(doc: dict, keys: tuple, value: Any) -> None:
    for key in keys[:-1]:
        doc = doc[key]
    doc[keys[-1]] = value


def _delete(doc: dict, keys: tuple) -> None:
    for key in keys[:-1]:
        doc = doc[key]
    del doc[keys[-1]]


# --------------------------------------------------------------------------
# Round trips and layout


@pytest.mark.parametrize("dtype", [np.uint8, np.uint16])
def test_round_trip_write_read_load(tmp_path: Path, rng: np.random.Generator, dtype: Any) -> None:
    images = {
        FrameEntry("z0600_red.png", "red", z_mm=600.0): _image(rng, dtype),
        FrameEntry("z0600_green.png", "green", z_mm=600.0): _image(rng, dtype),
        FrameEntry("sub/scene_0003_blue.png", "blue", seq=3): _image(rng, dtype),
    }
    written = write_capture_set(
        tmp_path / "set", width=W, height=H, frames=images.items(), target=TARGET, extra={"rig": "default"}
    )
    read = read_capture_set(tmp_path / "set")
    assert read == written
    assert read.frames == tuple(images)
    assert read.target == TARGET
    assert read.extra == {"rig": "default"}
    for entry, image in images.items():
        loaded = read.load_image(entry)
        assert loaded.dtype == dtype
        assert loaded.shape == (H, W, 3)
        np.testing.assert_array_equal(loaded, image)


def test_images_are_stored_rgb_and_opencv_sees_bgr(tmp_path: Path) -> None:
    image = np.zeros((H, W, 3), np.uint8)
    image[..., 0] = 200  # pure red
    cs = write_capture_set(tmp_path / "s", width=W, height=H, frames=[(FrameEntry("a.png", "red", seq=0), image)])
    raw = cv2.imread(str(cs.image_path(cs.frames[0])), cv2.IMREAD_UNCHANGED)
    assert raw[0, 0].tolist() == [0, 0, 200]  # OpenCV order is B, G, R
    assert cs.load_image(cs.frames[0])[0, 0].tolist() == [200, 0, 0]


def test_json_layout_matches_formats_md(good_set: Path) -> None:
    text = (good_set / "capture.json").read_text()
    assert text.startswith('{\n  "format": "prismdepth.capture/1",\n  "width": 64,')  # indent=2
    doc = json.loads(text)
    assert list(doc) == ["format", "width", "height", "target", "frames", "meta"]
    assert doc["format"] == FORMAT
    assert (doc["width"], doc["height"]) == (W, H)
    assert doc["target"] == {
        "rows": 31,
        "cols": 21,
        "pitch_mm": 20.0,
        "dot_diameter_mm": 10.0,
        "reference": {"row": 15, "col": 10, "inner_diameter_mm": 5.0},
    }
    assert list(doc["target"]) == ["rows", "cols", "pitch_mm", "dot_diameter_mm", "reference"]
    assert list(doc["target"]["reference"]) == ["row", "col", "inner_diameter_mm"]
    assert doc["frames"][0] == {"file": "z0600_red.png", "band": "red", "z_mm": 600.0}
    assert doc["frames"][1] == {"file": "z0600_green.png", "band": "green", "z_mm": 600.0}
    assert doc["frames"][-1] == {"file": "scene_0003_blue.png", "band": "blue", "seq": 3}
    assert isinstance(doc["frames"][0]["z_mm"], float)
    assert doc["meta"] == {"by": "test"}


def test_formats_md_example_is_accepted_and_round_trips(tmp_path: Path) -> None:
    (tmp_path / "capture.json").write_text(FORMATS_EXAMPLE)
    cs = read_capture_set(tmp_path, check_images=False)
    assert (cs.width, cs.height) == (1640, 1232)
    assert cs.target == TARGET
    assert cs.frames == (
        FrameEntry("z0600_red.png", "red", z_mm=600.0),
        FrameEntry("z0600_green.png", "green", z_mm=600.0),
        FrameEntry("scene_0003_blue.png", "blue", seq=3),
    )
    assert cs.to_json() == json.loads(FORMATS_EXAMPLE)


def test_read_accepts_the_capture_json_path(good_set: Path) -> None:
    assert read_capture_set(good_set / "capture.json").root == good_set


def test_extra_keys_are_kept_in_order(tmp_path: Path, rng: np.random.Generator) -> None:
    extra = {"rig": {"name": "default"}, "scene": "planes", "meta": {"t_ns": 5}}
    write_capture_set(
        tmp_path / "s", width=W, height=H, frames=[(FrameEntry("a.png", "red", seq=0), _image(rng))], extra=extra
    )
    doc = json.loads((tmp_path / "s" / "capture.json").read_text())
    assert list(doc) == ["format", "width", "height", "frames", "rig", "scene", "meta"]  # no target
    assert read_capture_set(tmp_path / "s").extra == extra


# --------------------------------------------------------------------------
# Queries


def test_float_noise_in_z_is_one_distance(good_set: Path) -> None:
    # The calibration review of 2026-12-14: 700 and 700.0000000000001 (0.7 * 1000 style arithmetic) were two
    # distances, each given every frame of both: "z = 600, 700, 700" and tables calibrated from nothing.
    _edit(good_set, lambda d: d["frames"][3].update(z_mm=700.0000000000001))
    cs = read_capture_set(good_set)
    assert cs.distances_mm() == (600.0, 700.0)
    assert len(cs.calibration_frames(z_mm=700.0)) == 3 and len(cs.calibration_frames(z_mm=600.0)) == 3
    _edit(good_set, lambda d: d["frames"][3].update(z_mm=700.001))  # a micrometre: another distance
    assert read_capture_set(good_set).distances_mm() == (600.0, 700.0, 700.001)


def test_queries(good_set: Path) -> None:
    cs = read_capture_set(good_set)
    assert cs.distances_mm() == (600.0, 700.0)
    assert cs.bands() == ("red", "green", "blue")
    assert [e.file for e in cs.calibration_frames(z_mm=700.0)] == [
        "z0700_red.png",
        "z0700_green.png",
        "z0700_blue.png",
    ]
    assert [e.file for e in cs.calibration_frames(band="green")] == ["z0600_green.png", "z0700_green.png"]
    assert cs.calibration_frames(z_mm=600, band="blue") == [FrameEntry("z0600_blue.png", "blue", z_mm=600.0)]
    assert len(cs.calibration_frames()) == 6
    cycles = cs.scene_cycles()
    assert list(cycles) == [3]
    assert list(cycles[3]) == ["red", "green", "blue"]
    assert cycles[3]["blue"] == [FrameEntry("scene_0003_blue.png", "blue", seq=3)]
    with pytest.raises(CaptureError, match=r"band: expected 'red', 'green' or 'blue', found string 'purple'"):
        cs.calibration_frames(band="purple")


def test_bands_sorted_in_band_order_and_cycles_sorted_by_seq(tmp_path: Path, rng: np.random.Generator) -> None:
    frames = [
        (FrameEntry("b5.png", "blue", seq=5), _image(rng)),
        (FrameEntry("r5.png", "red", seq=5), _image(rng)),
        (FrameEntry("b1.png", "blue", seq=1), _image(rng)),
    ]
    cs = write_capture_set(tmp_path / "s", width=W, height=H, frames=frames)
    assert cs.bands() == ("red", "blue")
    assert cs.distances_mm() == ()
    cycles = cs.scene_cycles()
    assert list(cycles) == [1, 5]
    assert list(cycles[5]) == ["red", "blue"]


def test_default_file_names(tmp_path: Path, rng: np.random.Generator) -> None:
    with CaptureWriter(tmp_path / "s", width=W, height=H, target=TARGET) as w:
        names = [
            w.add(_image(rng), "red", z_mm=600).file,
            w.add(_image(rng), "red", z_mm=600.0).file,
            w.add(_image(rng), "red", z_mm=600.0).file,
            w.add(_image(rng), "green", z_mm=600.0).file,
            w.add(_image(rng), "red", z_mm=612.5).file,
            w.add(_image(rng), "blue", seq=3).file,
            w.add(_image(rng), "blue", seq=3).file,
        ]
    assert names == [
        "z0600_red.png",
        "z0600_red_01.png",
        "z0600_red_02.png",
        "z0600_green.png",
        "z0612.5_red.png",
        "scene_0003_blue.png",
        "scene_0003_blue_01.png",
    ]
    cs = w.capture_set
    assert cs is not None and cs.frames[0].z_mm == 600.0
    assert sorted(p.name for p in (tmp_path / "s").iterdir()) == sorted(names + ["capture.json"])
    assert read_capture_set(tmp_path / "s") == cs


# --------------------------------------------------------------------------
# Malformed capture.json: every case refused, with a message that says what is wrong


MALFORMED = [
    # (id, change to the good document, expected message)
    (
        "format missing",
        lambda d: _delete(d, ("format",)),
        r"format: missing; expected \"format\": \"prismdepth\.capture/1\"",
    ),
    (
        "format other version",
        lambda d: _set(d, ("format",), "prismdepth.capture/2"),
        r"format: expected 'prismdepth\.capture/1', found string 'prismdepth\.capture/2'; "
        r"this prismdepth reads version 1 only",
    ),
    (
        "format wrong type",
        lambda d: _set(d, ("format",), 1),
        r"format: expected 'prismdepth\.capture/1', found integer 1",
    ),
    (
        "width missing",
        lambda d: _delete(d, ("width",)),
        r"width: missing; expected a positive integer \(image width in pixels",
    ),
    ("height missing", lambda d: _delete(d, ("height",)), r"height: missing"),
    (
        "width string",
        lambda d: _set(d, ("width",), "64"),
        r"width: expected a positive integer \(image width in pixels, e\.g\. 1640\), found string '64'; "
        r"write it as a number, without quotes: 64",
    ),
    ("width bool", lambda d: _set(d, ("width",), True), r"width: expected a positive integer .*found boolean true"),
    ("width float", lambda d: _set(d, ("width",), 64.0), r"width: expected a positive integer .*found number 64\.0"),
    ("height zero", lambda d: _set(d, ("height",), 0), r"height: expected a positive integer .*found integer 0"),
    ("frames missing", lambda d: _delete(d, ("frames",)), r"frames: missing; expected a non-empty array"),
    (
        "frames empty",
        lambda d: _set(d, ("frames",), []),
        r"frames: expected a non-empty array of frame objects, found an array of 0",
    ),
    ("frames object", lambda d: _set(d, ("frames",), {}), r"frames: expected a non-empty array .*found an object"),
    (
        "frame not object",
        lambda d: _set(d, ("frames", 2), "z0600_blue.png"),
        r"frames\[2\]: expected an object like .*found string 'z0600_blue\.png'",
    ),
    ("file missing", lambda d: _delete(d, ("frames", 1, "file")), r"frames\[1\]\.file: missing"),
    (
        "file not string",
        lambda d: _set(d, ("frames", 1, "file"), 7),
        r"frames\[1\]\.file: expected the image file name .*found integer 7",
    ),
    (
        "file absolute",
        lambda d: _set(d, ("frames", 1, "file"), "/tmp/x.png"),
        r"frames\[1\]\.file: expected a path relative .*absolute path '/tmp/x\.png'",
    ),
    (
        "file windows absolute",
        lambda d: _set(d, ("frames", 1, "file"), "C:\\x.png"),
        r"frames\[1\]\.file: expected a path relative",
    ),
    (
        "file dotdot",
        lambda d: _set(d, ("frames", 1, "file"), "../other/x.png"),
        r"frames\[1\]\.file: expected a path inside the capture set .*'\.\.'",
    ),
    (
        "file duplicate",
        lambda d: _set(d, ("frames", 1, "file"), "z0600_red.png"),
        r"frames\[1\]\.file: 'z0600_red\.png' is also the file of frames\[0\]",
    ),
    ("band missing", lambda d: _delete(d, ("frames", 0, "band")), r"frames\[0\]\.band: missing"),
    (
        "band purple",
        lambda d: _set(d, ("frames", 0, "band"), "purple"),
        r"frames\[0\]\.band: expected 'red', 'green' or 'blue' .*found string 'purple'",
    ),
    ("band capitalised", lambda d: _set(d, ("frames", 0, "band"), "Red"), r"frames\[0\]\.band: .*found string 'Red'"),
    (
        "z_mm string",
        lambda d: _set(d, ("frames", 0, "z_mm"), "600"),
        r"frames\[0\]\.z_mm: expected a positive finite number \(target distance in mm\), found string '600'; "
        r"write it as a number",
    ),
    (
        "z_mm negative",
        lambda d: _set(d, ("frames", 0, "z_mm"), -600.0),
        r"frames\[0\]\.z_mm: expected a positive finite number .*found number -600\.0",
    ),
    (
        "z_mm nan",
        lambda d: _set(d, ("frames", 0, "z_mm"), math.nan),
        r"frames\[0\]\.z_mm: expected a positive finite number .*found number nan",
    ),
    (
        "z_mm null",
        lambda d: _set(d, ("frames", 0, "z_mm"), None),
        r"frames\[0\]\.z_mm: expected a positive finite number .*found null",
    ),
    (
        "seq negative",
        lambda d: _set(d, ("frames", 6, "seq"), -1),
        r"frames\[6\]\.seq: expected a non-negative integer \(number of the R/G/B cycle\), found integer -1",
    ),
    (
        "seq float",
        lambda d: _set(d, ("frames", 6, "seq"), 1.5),
        r"frames\[6\]\.seq: expected a non-negative integer .*found number 1\.5",
    ),
    ("seq bool", lambda d: _set(d, ("frames", 6, "seq"), False), r"frames\[6\]\.seq: .*found boolean false"),
    ("both z_mm and seq", lambda d: _set(d, ("frames", 0, "seq"), 1), r"frames\[0\]: has both z_mm and seq"),
    ("neither z_mm nor seq", lambda d: _delete(d, ("frames", 6, "seq")), r"frames\[6\]: has neither z_mm nor seq"),
    (
        "frame unknown key",
        lambda d: _set(d, ("frames", 0, "exposure_us"), 5),
        r"frames\[0\]: unknown key\(s\) 'exposure_us'",
    ),
    (
        "target missing",
        lambda d: _delete(d, ("target",)),
        r"target: missing, but 6 frame\(s\) carry z_mm \(calibration frames, the first is frames\[0\]\); "
        r"add the target",
    ),
    ("target null", lambda d: _set(d, ("target",), None), r"target: expected an object like .*found null"),
    ("target rows missing", lambda d: _delete(d, ("target", "rows")), r"target\.rows: missing"),
    (
        "target rows zero",
        lambda d: _set(d, ("target", "rows"), 0),
        r"target\.rows: expected a positive integer \(number of dot rows\), found integer 0",
    ),
    (
        "target pitch string",
        lambda d: _set(d, ("target", "pitch_mm"), "20"),
        r"target\.pitch_mm: expected a positive finite number .*found string '20'",
    ),
    (
        "reference row outside grid",
        lambda d: _set(d, ("target", "reference", "row"), 31),
        r"target\.reference\.row: expected a row inside the 31-row grid, 0\.\.30 \(counted from 0\), found 31",
    ),
    (
        "reference col negative",
        lambda d: _set(d, ("target", "reference", "col"), -1),
        r"target\.reference\.col: expected a col inside the 21-col grid, 0\.\.20",
    ),
    ("reference missing", lambda d: _delete(d, ("target", "reference")), r"target\.reference: missing"),
    (
        "reference not object",
        lambda d: _set(d, ("target", "reference"), [15, 10]),
        r"target\.reference: expected an object .*found an array of 2",
    ),
    (
        "reference inner missing",
        lambda d: _delete(d, ("target", "reference", "inner_diameter_mm")),
        r"target\.reference\.inner_diameter_mm: missing",
    ),
    (
        "dot not smaller than pitch",
        lambda d: _set(d, ("target", "dot_diameter_mm"), 20.0),
        r"target\.dot_diameter_mm: expected less than pitch_mm \(20\.0 mm\) .*found 20\.0 mm",
    ),
    (
        "inner not smaller than dot",
        lambda d: _set(d, ("target", "reference", "inner_diameter_mm"), 12.0),
        r"target\.reference\.inner_diameter_mm: expected less than dot_diameter_mm \(10\.0 mm\)",
    ),
    ("target unknown key", lambda d: _set(d, ("target", "colour"), "black"), r"target: unknown key\(s\) 'colour'"),
]


@pytest.mark.parametrize("change, pattern", [m[1:] for m in MALFORMED], ids=[m[0] for m in MALFORMED])
def test_malformed_capture_json_is_refused(good_set: Path, change: Callable, pattern: str) -> None:
    _edit(good_set, change)
    with pytest.raises(CaptureError, match=pattern) as info:
        read_capture_set(good_set)
    assert str(good_set / "capture.json") in str(info.value)  # names the file
    with pytest.raises(CaptureError, match=pattern):
        read_capture_set(good_set, check_images=False)  # a JSON problem, not an image one


def test_missing_capture_json(tmp_path: Path) -> None:
    with pytest.raises(CaptureError, match=r"expected capture\.json in the capture set directory, found none"):
        read_capture_set(tmp_path)
    with pytest.raises(CaptureError, match=r"expected a capture set directory .*found nothing"):
        read_capture_set(tmp_path / "nowhere")


def test_capture_json_not_json(tmp_path: Path) -> None:
    (tmp_path / "capture.json").write_text('{"format": "prismdepth.capture/1",\n "width": 64 "height": 48}')
    with pytest.raises(CaptureError, match=r"capture\.json: expected JSON, found a syntax error at line 2 column"):
        read_capture_set(tmp_path)


@pytest.mark.parametrize("doc, found", [("[1, 2]", "an array of 2"), ('"hello"', "string 'hello'")])
def test_capture_json_not_an_object(tmp_path: Path, doc: str, found: str) -> None:
    (tmp_path / "capture.json").write_text(doc)
    with pytest.raises(CaptureError, match=rf"expected a JSON object .*found {found}"):
        read_capture_set(tmp_path)


def test_all_problems_reported_at_once(good_set: Path) -> None:
    def change(d: dict) -> None:
        d["width"] = "64"
        d["frames"][0]["band"] = "purple"
        d["frames"][6]["seq"] = -1
        d["frames"][7]["file"] = "missing.png"
        d["target"]["reference"]["row"] = 99

    _edit(good_set, change)
    with pytest.raises(CaptureError, match=r"5 problems; fix them all") as info:
        read_capture_set(good_set)
    message = str(info.value)
    for expected in (
        "width: expected a positive integer",
        "frames[0].band: expected 'red', 'green' or 'blue'",
        "frames[6].seq: expected a non-negative integer",
        "frames[7].file: image 'missing.png' not found",
        "target.reference.row: expected a row inside the 31-row grid",
    ):
        assert expected in message
    assert len(info.value.problems) == 5  # type: ignore[attr-defined]


# --------------------------------------------------------------------------
# Image checks (from the PNG header) and load_image


def test_missing_image(good_set: Path) -> None:
    (good_set / "z0700_green.png").unlink()
    with pytest.raises(
        CaptureError,
        match=r"frames\[4\]\.file: image 'z0700_green\.png' not found "
              r".*copy it into the capture set or remove its frame",
    ):
        read_capture_set(good_set)
    cs = read_capture_set(good_set, check_images=False)  # structure alone is fine
    with pytest.raises(CaptureError, match=r"image 'z0700_green\.png' not found"):
        cs.load_image(cs.frames[4])


def test_image_size_mismatch(good_set: Path, rng: np.random.Generator) -> None:
    cv2.imwrite(str(good_set / "z0600_blue.png"), _image(rng, width=40, height=30))
    pattern = (
        r"frames\[2\]\.file: 'z0600_blue\.png' is 40x30 px but capture\.json says 64x48 \(width x height\); "
        r"re-capture at 64x48 or fix width/height in capture\.json"
    )
    with pytest.raises(CaptureError, match=pattern):
        read_capture_set(good_set)
    cs = read_capture_set(good_set, check_images=False)
    with pytest.raises(CaptureError, match=r"'z0600_blue\.png' is 40x30 px but capture\.json says 64x48"):
        cs.load_image(cs.frames[2])


def test_size_in_capture_json_wrong_for_every_image(good_set: Path) -> None:
    _edit(good_set, lambda d: d.update(width=1640, height=1232))
    with pytest.raises(CaptureError, match=r"9 problems") as info:
        read_capture_set(good_set)
    assert "'z0600_red.png' is 64x48 px but capture.json says 1640x1232" in str(info.value)


@pytest.mark.parametrize(
    "content, found",
    [
        (b"\xff\xd8\xff\xe0\x00\x10JFIF", "it looks like a JPEG"),
        (b"not an image at all", "it does not start with the PNG signature"),
        (b"", "it does not start with the PNG signature"),
    ],
)
def test_not_a_png(good_set: Path, content: bytes, found: str) -> None:
    (good_set / "z0600_red.png").write_bytes(content)
    with pytest.raises(CaptureError, match=rf"frames\[0\]\.file: 'z0600_red\.png' is not a PNG file \({found}\)"):
        read_capture_set(good_set)
    cs = read_capture_set(good_set, check_images=False)
    with pytest.raises(CaptureError, match=r"is not a PNG file"):
        cs.load_image(cs.frames[0])


def test_truncated_png_header(good_set: Path) -> None:
    (good_set / "z0600_red.png").write_bytes(_png_bytes(W, H, 8, 2)[:20])
    with pytest.raises(CaptureError, match=r"'z0600_red\.png' is a damaged PNG"):
        read_capture_set(good_set)


def test_grayscale_png(good_set: Path, rng: np.random.Generator) -> None:
    cv2.imwrite(str(good_set / "z0600_red.png"), _image(rng)[..., 0])
    pattern = r"frames\[0\]\.file: 'z0600_red\.png' is a grayscale PNG \(colour type 0\); expected RGB"
    with pytest.raises(CaptureError, match=pattern):
        read_capture_set(good_set)
    cs = read_capture_set(good_set, check_images=False)
    with pytest.raises(CaptureError, match=r"is a grayscale PNG \(colour type 0\); expected RGB"):
        cs.load_image(cs.frames[0])


def test_rgba_png(good_set: Path, rng: np.random.Generator) -> None:
    cv2.imwrite(str(good_set / "z0600_red.png"), rng.integers(0, 255, (H, W, 4), dtype=np.uint8))
    with pytest.raises(CaptureError,
                       match=r"'z0600_red\.png' is a RGBA PNG \(colour type 6\); expected RGB .*without alpha"):
        read_capture_set(good_set)
    cs = read_capture_set(good_set, check_images=False)
    with pytest.raises(CaptureError, match=r"RGBA PNG"):
        cs.load_image(cs.frames[0])


def test_bad_bit_depth(good_set: Path) -> None:
    (good_set / "z0600_red.png").write_bytes(_png_bytes(W, H, 4, 2))
    with pytest.raises(CaptureError, match=r"'z0600_red\.png' has 4-bit samples; expected 8- or 16-bit"):
        read_capture_set(good_set)


def test_image_is_a_directory(good_set: Path) -> None:
    (good_set / "z0600_red.png").unlink()
    (good_set / "z0600_red.png").mkdir()
    with pytest.raises(CaptureError, match=r"frames\[0\]\.file: 'z0600_red\.png' is a directory"):
        read_capture_set(good_set)


def test_corrupt_png_body_is_caught_by_load_image(good_set: Path, capfd: pytest.CaptureFixture[str]) -> None:
    path = good_set / "z0600_red.png"
    whole = path.read_bytes()
    path.write_bytes(whole[:60])  # header intact, pixel data cut off
    cs = read_capture_set(good_set)  # the header check cannot see this
    with pytest.raises(CaptureError, match=r"could not be decoded .*truncated or corrupt"):
        cs.load_image(cs.frames[0])
    assert "libpng" not in capfd.readouterr().err  # only our message: libpng is not asked to decode it
    path.write_bytes(whole + b"\0" * 16)  # bytes after the IEND chunk do not make it corrupt
    assert cs.load_image(cs.frames[0]).shape == (H, W, 3)


# --------------------------------------------------------------------------
# Writing: validation, overwrite, atomicity


def test_writer_refuses_bad_images(tmp_path: Path, rng: np.random.Generator) -> None:
    cases = [
        (_image(rng).astype(np.float32), r"expected dtype uint8 or uint16, found float32"),
        (_image(rng)[..., 0],
         r"expected RGB of shape \(height, width, 3\) = \(48, 64, 3\), found a grayscale image of shape \(48, 64\)"),
        (np.zeros((H, W, 4), np.uint8), r"found an RGBA image of shape \(48, 64, 4\)"),
        (_image(rng, width=W + 1), r"found an image of shape \(48, 65, 3\); capture at 64x48"),
        ([[0, 0, 0]], r"expected a numpy array .*found list"),
    ]
    for image, pattern in cases:
        with pytest.raises(CaptureError, match=pattern):
            with CaptureWriter(tmp_path / "s", width=W, height=H) as w:
                w.add(image, "red", seq=0)
        assert list(tmp_path.iterdir()) == []  # nothing left behind


def test_writer_refuses_bad_frames(tmp_path: Path, rng: np.random.Generator) -> None:
    image = _image(rng)
    cases: list[tuple[dict, str]] = [
        (dict(band="purple", seq=0), r"frame\.band: expected 'red', 'green' or 'blue'.*found string 'purple'"),
        (dict(band="red"), r"frame: has neither z_mm nor seq"),
        (dict(band="red", seq=1, z_mm=600.0), r"frame: has both z_mm and seq"),
        (dict(band="red", seq=-1), r"frame\.seq: expected a non-negative integer"),
        (dict(band="red", z_mm=600.0), r"a calibration frame \(z_mm=600\.0\) needs the dot target; pass target="),
        (dict(band="red", seq=0, file="a.jpg"), r"file: expected a name ending in \.png"),
        (dict(band="red", seq=0, file="../a.png"), r"frame\.file: expected a path inside the capture set"),
    ]
    for kwargs, pattern in cases:
        band = kwargs.pop("band")
        with pytest.raises(CaptureError, match=pattern):
            with CaptureWriter(tmp_path / "s", width=W, height=H) as w:
                w.add(image, band, **kwargs)
        assert list(tmp_path.iterdir()) == []


def test_writer_refuses_duplicate_file_names(tmp_path: Path, rng: np.random.Generator) -> None:
    with pytest.raises(CaptureError, match=r"'A\.png' is already used by another frame"):
        with CaptureWriter(tmp_path / "s", width=W, height=H) as w:
            w.add(_image(rng), "red", seq=0, file="a.png")
            w.add(_image(rng), "green", seq=0, file="A.png")  # one file on macOS/Windows


def test_writer_refuses_bad_arguments(tmp_path: Path) -> None:
    with pytest.raises(CaptureError, match=r"width: expected a positive integer .*found boolean true"):
        CaptureWriter(tmp_path / "s", width=True, height=H)  # type: ignore[arg-type]
    with pytest.raises(CaptureError, match=r"2 problems"):
        CaptureWriter(tmp_path / "s", width="64", height=0)  # type: ignore[arg-type]
    with pytest.raises(CaptureError, match=r"extra: key 'width' is defined by the format"):
        CaptureWriter(tmp_path / "s", width=W, height=H, extra={"width": 3})
    with pytest.raises(CaptureError, match=r"extra: cannot be written as JSON"):
        CaptureWriter(tmp_path / "s", width=W, height=H, extra={"meta": {"t": math.inf}})
    with pytest.raises(CaptureError, match=r"expected a \(FrameEntry, image\) pair"):
        write_capture_set(tmp_path / "s", width=W, height=H, frames=[FrameEntry("a.png", "red", seq=0)])  # type: ignore[list-item]
    assert list(tmp_path.iterdir()) == []


def test_writer_without_frames_writes_nothing(tmp_path: Path) -> None:
    with pytest.raises(CaptureError, match=r"no frames were added"):
        with CaptureWriter(tmp_path / "s", width=W, height=H):
            pass
    assert list(tmp_path.iterdir()) == []


def test_add_outside_with_block(tmp_path: Path, rng: np.random.Generator) -> None:
    with pytest.raises(CaptureError, match=r"add\(\) called outside its with block"):
        CaptureWriter(tmp_path / "s", width=W, height=H).add(_image(rng), "red", seq=0)


def test_sidecar_travels_with_the_set_and_readers_ignore_it(tmp_path: Path, rng: np.random.Generator) -> None:
    with CaptureWriter(tmp_path / "s", width=W, height=H, extra={"truth": "truth/a.npz"}) as writer:
        entry = writer.add(_image(rng), "red", seq=0)
        side = writer.sidecar_path("truth/a.npz")
        assert not side.is_relative_to(tmp_path / "s")  # written in the temporary directory
        side.write_bytes(b"ground truth")
        for bad in ("/abs.npz", "../up.npz", entry.file, entry.file.upper(), "capture.json", "truth/A.NPZ"):
            with pytest.raises(CaptureError, match=r"must be a new relative path inside the set; give another name"):
                writer.sidecar_path(bad)
    assert (tmp_path / "s" / "truth" / "a.npz").read_bytes() == b"ground truth"
    cs = read_capture_set(tmp_path / "s")
    assert [e.file for e in cs.frames] == [entry.file] and cs.extra == {"truth": "truth/a.npz"}
    with pytest.raises(CaptureError, match=r"sidecar_path\(\) called outside its with block"):
        writer.sidecar_path("late.npz")


def test_overwrite_false_refuses(good_set: Path, rng: np.random.Generator) -> None:
    before = (good_set / "capture.json").read_bytes()
    with pytest.raises(CaptureError,
                       match=r"already exists and holds a capture set; pass overwrite=True "
                             r"\(--overwrite on the command line\) to replace it"):
        write_capture_set(good_set, width=W, height=H, frames=[(FrameEntry("a.png", "red", seq=0), _image(rng))])
    assert (good_set / "capture.json").read_bytes() == before
    assert sorted(p.name for p in good_set.parent.iterdir()) == ["set"]


def test_overwrite_true_replaces_and_cleans_up(good_set: Path, rng: np.random.Generator) -> None:
    image = _image(rng)
    write_capture_set(
        good_set, width=W, height=H, frames=[(FrameEntry("a.png", "red", seq=0), image)], overwrite=True
    )
    cs = read_capture_set(good_set)
    assert cs.frames == (FrameEntry("a.png", "red", seq=0),)
    np.testing.assert_array_equal(cs.load_image(cs.frames[0]), image)
    assert sorted(p.name for p in good_set.iterdir()) == ["a.png", "capture.json"]  # old images gone
    assert sorted(p.name for p in good_set.parent.iterdir()) == ["set"]  # no .set.old-*, .set.tmp-*


def test_overwrite_never_replaces_something_that_is_not_a_capture_set(tmp_path: Path, rng: np.random.Generator) -> None:
    precious = tmp_path / "home"
    precious.mkdir()
    (precious / "thesis.tex").write_text("years of work")
    with pytest.raises(CaptureError, match=r"exists \(a directory\) and is not a capture set directory "
                                           r".*will not replace it"):
        write_capture_set(
            precious, width=W, height=H, frames=[(FrameEntry("a.png", "red", seq=0), _image(rng))], overwrite=True
        )
    assert (precious / "thesis.tex").read_text() == "years of work"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["home"]


@pytest.mark.parametrize("overwrite", [False, True])
def test_a_file_in_the_way_is_refused_without_advice_that_cannot_work(tmp_path: Path, rng: np.random.Generator,
                                                                      overwrite: bool) -> None:
    # The audit of 2026-12-14: without overwrite the error said "pass overwrite=True", which was then refused.
    notes = tmp_path / "notes.txt"
    notes.write_text("keep me")
    with pytest.raises(CaptureError, match=r"exists \(a file\) and is not a capture set directory") as info:
        write_capture_set(notes, width=W, height=H, frames=[(FrameEntry("a.png", "red", seq=0), _image(rng))],
                          overwrite=overwrite)
    assert "pass overwrite" not in str(info.value)
    assert notes.read_text() == "keep me"


@pytest.mark.parametrize("overwrite", [False, True])
def test_exception_inside_writer_leaves_previous_set_intact(
    good_set: Path, rng: np.random.Generator, overwrite: bool
) -> None:
    before = {p.name: p.read_bytes() for p in good_set.iterdir()}
    target = good_set if overwrite else good_set.parent / "other"

    class CameraUnplugged(RuntimeError):
        pass

    with pytest.raises(CameraUnplugged):
        with CaptureWriter(target, width=W, height=H, target=TARGET, overwrite=overwrite) as w:
            w.add(_image(rng), "red", z_mm=800.0)
            assert any(p.name.startswith(f".{target.name}.tmp-") for p in good_set.parent.iterdir())
            raise CameraUnplugged("camera unplugged mid-capture")
    assert {p.name: p.read_bytes() for p in good_set.iterdir()} == before
    assert sorted(p.name for p in good_set.parent.iterdir()) == ["set"]  # no temp dir, no "other"
    assert w.capture_set is None


def test_existing_set_checked_before_capturing(good_set: Path) -> None:
    # Refused at construction, so no frames are captured in vain.
    with pytest.raises(CaptureError, match=r"already exists"):
        CaptureWriter(good_set, width=W, height=H)


def test_set_appearing_during_capture_is_not_clobbered(tmp_path: Path, rng: np.random.Generator) -> None:
    path = tmp_path / "s"
    with pytest.raises(CaptureError, match=r"already exists"):
        with CaptureWriter(path, width=W, height=H) as w:
            w.add(_image(rng), "red", seq=0)
            path.mkdir()
            (path / "capture.json").write_text("{}")
    assert (path / "capture.json").read_text() == "{}"
    assert sorted(p.name for p in tmp_path.iterdir()) == ["s"]


def test_writer_creates_missing_parent(tmp_path: Path, rng: np.random.Generator) -> None:
    path = tmp_path / "a" / "b" / "set"
    write_capture_set(path, width=W, height=H, frames=[(FrameEntry("x.png", "red", seq=0), _image(rng))])
    assert read_capture_set(path).frames[0].file == "x.png"


# --------------------------------------------------------------------------
# Records


def test_target_constructor_validates() -> None:
    with pytest.raises(CaptureError, match=r"target\.reference\.col: expected a col inside the 21-col grid"):
        Target(31, 21, 20.0, 10.0, 15, 21, 5.0)
    with pytest.raises(CaptureError, match=r"target\.rows: expected a positive integer .*found boolean true"):
        Target(True, 21, 20.0, 10.0, 0, 10, 5.0)  # type: ignore[arg-type]


def test_target_from_json_names_the_file() -> None:
    with pytest.raises(CaptureError, match=r"^rig/cal\.json: target\.pitch_mm: missing"):
        Target.from_json({k: v for k, v in TARGET.to_json().items() if k != "pitch_mm"}, "rig/cal.json")


def test_frame_entry_validates_and_normalises() -> None:
    assert FrameEntry("a.png", "red", z_mm=600).z_mm == 600.0
    assert isinstance(FrameEntry("a.png", "red", seq=np.int64(3)).seq, int)
    with pytest.raises(CaptureError, match=r"frame: has neither z_mm nor seq"):
        FrameEntry("a.png", "red")


def test_capture_set_constructor_validates(tmp_path: Path) -> None:
    with pytest.raises(CaptureError, match=r"target: missing, but 1 frame\(s\) carry z_mm"):
        CaptureSet(tmp_path, W, H, (FrameEntry("a.png", "red", z_mm=600.0),))
    with pytest.raises(CaptureError, match=r"frames: expected at least one frame"):
        CaptureSet(tmp_path, W, H, ())


@st.composite
def targets(draw: st.DrawFn) -> Target:
    rows = draw(st.integers(1, 60))
    cols = draw(st.integers(1, 60))
    pitch_mm = draw(st.floats(1e-3, 1e4, allow_nan=False, allow_infinity=False))
    dot_mm = draw(st.floats(pitch_mm * 1e-3, pitch_mm, exclude_max=True))
    inner_mm = draw(st.floats(dot_mm * 1e-3, dot_mm, exclude_max=True))
    return Target(
        rows=rows,
        cols=cols,
        pitch_mm=pitch_mm,
        dot_diameter_mm=dot_mm,
        ref_row=draw(st.integers(0, rows - 1)),
        ref_col=draw(st.integers(0, cols - 1)),
        inner_diameter_mm=inner_mm,
    )


@settings(max_examples=60, deadline=None)
@given(targets())
def test_target_json_round_trip(target: Target) -> None:
    text = json.dumps(target.to_json())
    assert Target.from_json(json.loads(text)) == target


@settings(max_examples=60, deadline=None)
@given(targets(), st.data())
def test_target_dot_xy_mm(target: Target, data: st.DataObject) -> None:
    assert target.dot_xy_mm(target.ref_row, target.ref_col) == (0.0, 0.0)
    rows, cols = np.mgrid[0 : target.rows, 0 : target.cols]
    x_mm, y_mm = target.dot_xy_mm(rows, cols)
    assert x_mm.shape == y_mm.shape == (target.rows, target.cols)
    # X grows with the column, Y with the row, one pitch per dot.
    np.testing.assert_allclose(np.diff(x_mm, axis=1), target.pitch_mm, rtol=1e-9)
    np.testing.assert_allclose(np.diff(y_mm, axis=0), target.pitch_mm, rtol=1e-9)
    assert np.all(x_mm[:, target.ref_col] == 0.0) and np.all(y_mm[target.ref_row, :] == 0.0)
    row = data.draw(st.integers(0, target.rows - 1))
    col = data.draw(st.integers(0, target.cols - 1))
    x, y = target.dot_xy_mm(row, col)
    assert isinstance(x, float) and isinstance(y, float)
    assert (x, y) == (x_mm[row, col], y_mm[row, col])  # scalar and array agree exactly
    assert (x, y) == ((col - target.ref_col) * target.pitch_mm, (row - target.ref_row) * target.pitch_mm)


def _fake_depth(images: dict) -> Any:
    from types import SimpleNamespace

    n = 2
    return SimpleNamespace(u_px=np.zeros(n), v_px=np.zeros(n), xyz_mm=np.full((n, 3), 700.0),
                           n_bands=np.full(n, len(images)), sigma_mm=np.ones(n))


def test_depth_file_refuses_a_seq_beyond_int32_and_counts_extra_frames(tmp_path: Path, rng: np.random.Generator
                                                                       ) -> None:
    # Review finding 12: write_cycles cast seq to int32 unchecked (2**31 would wrap to -2**31) and silently
    # used only the first frame of a band in a cycle.
    from prismdepth.formats.depthfile import write_cycles

    frames = [(FrameEntry(f"{b}{k}.png", b, seq=3), _image(rng)) for b in BANDS for k in range(2)]
    cs = write_capture_set(tmp_path / "s", width=W, height=H, frames=frames)
    seen: list[dict] = []
    summary = write_cycles(cs, tmp_path / "d.npz", lambda imgs: seen.append(imgs) or _fake_depth(imgs))
    assert summary == {"points": 2, "cycles": 1, "ignored_frames": 3, "incomplete": {}}
    assert np.array_equal(seen[0]["red"], cs.load_image(cs.scene_cycles()[3]["red"][0]))  # the first listed
    short = [(FrameEntry(f"{b}{s}.png", b, seq=s), _image(rng)) for s in (0, 1) for b in BANDS if (s, b) != (1, "blue")]
    cs = write_capture_set(tmp_path / "short", width=W, height=H, frames=short)
    summary = write_cycles(cs, tmp_path / "short.npz", _fake_depth)
    assert summary["incomplete"] == {1: ["blue"]} and summary["cycles"] == 2  # fused from what it has, and said
    big = [(FrameEntry(f"{b}.png", b, seq=2**31), _image(rng)) for b in BANDS]
    cs = write_capture_set(tmp_path / "big", width=W, height=H, frames=big)
    with pytest.raises(CaptureError, match=r"seq 2147483648 does not fit the depth file's int32 seq "
                                           r"\(-2147483648\.\.2147483647\); renumber the scene frames"):
        write_cycles(cs, tmp_path / "big.npz", _fake_depth)
    assert not (tmp_path / "big.npz").exists()
