"""Tests of prismdepth.sim.scene: scene files, ray hits of every object, the dot board, textures."""

from __future__ import annotations

import json
import math
import re
from pathlib import Path

import numpy as np
import pytest

from prismdepth.errors import PrismDepthError, SceneError
from prismdepth.formats.capture import DEFAULT_TARGET
from prismdepth.sim.scene import (
    BOARD_BLACK,
    BOARD_WHITE,
    Box,
    DotBoard,
    Plane,
    Scene,
    Sphere,
    Texture,
    calibration_scene,
    load_scene,
    packaged_scenes,
    plane_scene,
)

T = DEFAULT_TARGET  # 31 x 21 dots of 10 mm at a 20 mm pitch, reference (15, 10), inner dot 5 mm
GREY = Texture.parse("uniform:0.5")
ORIGIN = np.zeros(3)


def _rays(*directions, origin=ORIGIN) -> tuple[np.ndarray, np.ndarray]:
    d = np.asarray(directions, dtype=np.float64)
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    return np.broadcast_to(np.asarray(origin, dtype=np.float64), d.shape).copy(), d


def _plane_obj(**kw) -> dict:
    return {"type": "plane", "centre_mm": [0, 0, 900], "size_mm": [100, 100], "texture": "uniform:0.5", **kw}


def _sphere_obj(**kw) -> dict:
    return {"type": "sphere", "centre_mm": [0, 0, 800], "radius_mm": 50, "texture": "uniform:0.5", **kw}


def _box_obj(**kw) -> dict:
    return {"type": "box", "centre_mm": [0, 0, 700], "size_mm": [70, 70, 70], "texture": "uniform:0.5", **kw}


# --------------------------------------------------------------------------
# Scene files.


def test_packaged_scenes_are_listed() -> None:
    assert {"default", "plane-900", "slanted"} <= set(packaged_scenes())


@pytest.mark.parametrize("name", ["default", "plane-900", "slanted"])
def test_packaged_scene_loads(name: str) -> None:
    scene = load_scene(name)
    assert scene.objects
    assert scene.source["name"] == scene.name
    # Every object answers both questions for a ray along the axis.
    o, d = _rays((0, 0, 1))
    t, i = scene.hit(o, d)
    assert np.isfinite(t[0]) and i[0] >= 0


def test_default_scene_contents() -> None:
    scene = load_scene("default")
    assert scene.name == "sphere-box-wall"
    assert [type(o) for o in scene.objects] == [Plane, Sphere, Box]
    wall, sphere, box = scene.objects
    np.testing.assert_array_equal(wall.centre_mm, [0.0, 0.0, 1100.0])
    assert wall.size_mm == (3000.0, 3000.0)
    assert wall.texture.name == "photo:astronaut" and wall.texture.mm_per_px == 0.8
    assert sphere.radius_mm == 45.0
    np.testing.assert_array_equal(sphere.centre_mm, [-25.0, 60.0, 800.0])
    assert box.yaw_deg == 30.0 and box.texture.name == "noise:7"
    np.testing.assert_array_equal(box.size_mm, [70.0, 70.0, 70.0])


def test_slanted_scene_normal_is_unit() -> None:
    (plane,) = load_scene("slanted").objects
    assert np.linalg.norm(plane.normal) == pytest.approx(1.0)
    np.testing.assert_allclose(plane.normal, [0.5, 0.0, -math.sqrt(3) / 2], atol=1e-7)


def test_scene_files_from_disk(tmp_path: Path) -> None:
    toml = tmp_path / "s.toml"
    toml.write_text('name = "one"\n[[objects]]\ntype = "sphere"\ncentre_mm = [0, 0, 800]\nradius_mm = 50\n'
                    'texture = "uniform:0.3"\n')
    scene = load_scene(toml)
    assert scene.name == "one" and isinstance(scene.objects[0], Sphere)
    js = tmp_path / "s.json"
    js.write_text(json.dumps({"objects": [_box_obj(yaw_deg=10)]}))
    scene = load_scene(str(js))
    assert scene.name == "unnamed-scene" and isinstance(scene.objects[0], Box)


def test_missing_scene_file_and_unknown_name(tmp_path: Path) -> None:
    with pytest.raises(SceneError, match=re.escape(f"{tmp_path / 'no.toml'}: cannot read scene file")):
        load_scene(tmp_path / "no.toml")
    with pytest.raises(SceneError, match=re.escape(
            f"no packaged scene of that name; packaged scenes: {', '.join(packaged_scenes())}")):
        load_scene("no-such-scene")


def test_invalid_scene_toml(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text("[[objects]\n")
    with pytest.raises(SceneError, match=re.escape(f"{path}: not valid TOML/JSON")):
        load_scene(path)


# (id, objects, what the one problem line says)
SCENE_ERRORS = [
    ("unknown-type", [{"type": "cone", "centre_mm": [0, 0, 1]}],
     "objects[0].type: expected plane, sphere or box, found 'cone'"),
    ("missing-type", [{"centre_mm": [0, 0, 1]}], "objects[0].type: expected plane, sphere or box, found None"),
    ("sphere-unknown-key", [_sphere_obj(size_mm=[1, 2, 3])],
     "objects[0]: unknown key(s) size_mm for a sphere; valid keys are centre_mm, radius_mm, texture, "
     "texture_mm_per_px, type"),
    ("radius-zero", [_sphere_obj(radius_mm=0)], "objects[0].radius_mm: expected a positive number, found 0"),
    ("radius-missing", [{"type": "sphere", "centre_mm": [0, 0, 1]}],
     "objects[0].radius_mm: expected a positive number, found None"),
    ("radius-bool", [_sphere_obj(radius_mm=True)], "objects[0].radius_mm: expected a positive number, found True"),
    ("plane-size-3", [_plane_obj(size_mm=[1, 2, 3])], "objects[0].size_mm: expected a list of 2 numbers, "
                                                      "found [1, 2, 3]"),
    ("box-size-2", [_box_obj(size_mm=[1, 2])], "objects[0].size_mm: expected a list of 3 numbers, found [1, 2]"),
    ("box-size-negative", [_box_obj(size_mm=[1, -2, 3])],
     "objects[0].size_mm: expected positive sizes, found [1.0, -2.0, 3.0]"),
    ("centre-missing", [{"type": "sphere", "radius_mm": 5}],
     "objects[0].centre_mm: missing; expected a list of 3 numbers"),
    ("normal-zero", [_plane_obj(normal=[0, 0, 0])], "objects[0].normal: expected a non-zero 3-vector"),
    ("yaw-string", [_box_obj(yaw_deg="30")], "objects[0].yaw_deg: expected a number, found '30'"),
    ("scale-zero", [_plane_obj(texture_mm_per_px=0)],
     "objects[0].texture_mm_per_px: expected a positive number, found 0"),
    ("texture-not-string", [_plane_obj(texture=3)],
     "objects[0].texture: expected a string such as photo:astronaut, found 3"),
    ("photo-nope", [_plane_obj(texture="photo:nope")], "unknown photo texture 'nope'; expected one of astronaut"),
    ("bogus-texture", [_plane_obj(texture="bogus:1")],
     "unknown texture 'bogus:1'; expected photo:NAME (one of astronaut"),
    ("noise-seed", [_plane_obj(texture="noise:x")], "texture 'noise:x': expected noise:SEED with an integer seed"),
    ("uniform-2", [_plane_obj(texture="uniform:2")], "texture 'uniform:2': albedo must lie in [0, 1]"),
    ("uniform-text", [_plane_obj(texture="uniform:grey")], "texture 'uniform:grey': expected uniform:ALBEDO"),
    ("object-not-table", [3], "objects[0]: expected a table, found int"),
]


@pytest.mark.parametrize(("objects", "expected"), [c[1:] for c in SCENE_ERRORS], ids=[c[0] for c in SCENE_ERRORS])
def test_scene_error(objects: list, expected: str) -> None:
    with pytest.raises(SceneError, match=re.escape(expected)) as info:
        Scene.from_dict({"name": "bad", "objects": objects}, path="bad.toml")
    message = str(info.value)
    assert message.startswith("bad.toml: 1 problem(s) in the scene file:\n")
    assert isinstance(info.value, ValueError) and isinstance(info.value, PrismDepthError)


@pytest.mark.parametrize("data", [{"name": "x"}, {"objects": []}, {"objects": {"type": "plane"}}])
def test_scene_needs_objects(data: dict) -> None:
    with pytest.raises(SceneError, match=re.escape("objects: expected a non-empty list of [[objects]] tables")):
        Scene.from_dict(data)


def test_scene_top_level_not_a_table() -> None:
    with pytest.raises(SceneError, match="^s.json: expected a table at top level, found list$"):
        Scene.from_dict([], path="s.json")  # type: ignore[arg-type]


def test_several_scene_problems_are_reported_at_once(tmp_path: Path) -> None:
    path = tmp_path / "bad.toml"
    path.write_text(
        'colour = "red"\n'
        '[[objects]]\ntype = "cone"\n'
        '[[objects]]\ntype = "sphere"\ncentre_mm = [0, 0, 800]\nradius_mm = 0\n'
        '[[objects]]\ntype = "plane"\ncentre_mm = [0, 0, 900]\nsize_mm = [1, 2, 3]\n'
        '[[objects]]\ntype = "box"\ncentre_mm = [0, 0, 700]\nsize_mm = [1, 1, 1]\ntexture = "bogus:1"\n'
        '[[objects]]\ntype = "sphere"\ncentre_mm = [0, 0, 800]\nradius_mm = 5\n'  # fine
    )
    with pytest.raises(SceneError, match=r"5 problem\(s\) in the scene file") as info:
        load_scene(path)
    message = str(info.value)
    assert message.startswith(f"{path}: ")
    lines = [line.strip() for line in message.splitlines()[1:]]
    assert len(lines) == 5
    assert lines[0].startswith("top level colour: unknown key")
    assert lines[1].startswith("objects[0].type:")
    assert lines[2].startswith("objects[1].radius_mm:")
    assert lines[3].startswith("objects[2].size_mm:")
    assert "unknown texture 'bogus:1'" in lines[4]


def test_texture_error_names_the_object() -> None:
    with pytest.raises(SceneError, match=re.escape("objects[1].texture")):
        Scene.from_dict({"objects": [_plane_obj(), _plane_obj(texture="photo:nope")]})


# --------------------------------------------------------------------------
# Ray hits, against hand-computed values.


def test_plane_hit_along_the_axis() -> None:
    plane = Plane(np.array([0.0, 0.0, 900.0]), np.array([0.0, 0.0, -1.0]), (3000.0, 3000.0), GREY)
    o, d = _rays((0, 0, 1), (0.1, -0.2, 1), (0, 0, -1), (1, 0, 0.1))
    t = plane.intersect(o, d)
    assert t[0] == pytest.approx(900.0)
    assert t[1] == pytest.approx(900.0 * math.sqrt(1 + 0.01 + 0.04))
    assert t[2] == np.inf  # behind the camera
    assert t[3] == np.inf  # would hit at X = 9000 mm, outside the 3 m plane


def test_plane_hit_from_an_origin_off_the_axis() -> None:
    plane = Plane(np.array([0.0, 0.0, 900.0]), np.array([0.0, 0.0, -1.0]), (100.0, 60.0), GREY)
    o, d = _rays((0, 0, 1), (0, 0, 1), (0, 0, 1), origin=[0.0, 0.0, 100.0])
    o[1, 0], o[2, 1] = 49.0, 31.0  # inside along a; outside along b (half height 30)
    t = plane.intersect(o, d)
    np.testing.assert_allclose(t, [800.0, 800.0, np.inf])


def test_slanted_plane_hit_and_surface() -> None:
    n = np.array([0.5, 0.0, -math.sqrt(3) / 2])
    plane = Plane(np.array([0.0, 0.0, 900.0]), n, (3000.0, 3000.0), GREY)
    # The ray along X = Z * k meets the plane where 0.5 X - 0.866 (Z - 900) = 0.
    k = 0.1
    z = 0.866025403784 * 900 / (0.866025403784 - 0.5 * k)
    o, d = _rays((k, 0, 1))
    t = plane.intersect(o, d)
    assert t[0] == pytest.approx(z * math.sqrt(1 + k * k), rel=1e-9)
    p = o + t[:, None] * d
    normal, albedo = plane.surface(p)
    np.testing.assert_allclose(normal[0], n)
    np.testing.assert_allclose(albedo, [[0.5, 0.5, 0.5]])


def test_plane_axes() -> None:
    plane = Plane(np.array([0.0, 0.0, 900.0]), np.array([0.0, 0.0, -1.0]), (100.0, 100.0), GREY)
    a, b = plane.axis_a, plane.axis_b
    np.testing.assert_allclose(b, [0.0, 1.0, 0.0])  # b: down
    np.testing.assert_allclose(a, [1.0, 0.0, 0.0])  # a = normal x Y: right, so textures are not mirrored
    np.testing.assert_allclose(np.cross(plane.normal, [0.0, 1.0, 0.0]), a)
    assert abs(a @ plane.normal) < 1e-12 and abs(a @ b) < 1e-12 and np.linalg.norm(a) == pytest.approx(1.0)
    la, lb = plane.local(np.array([[10.0, -20.0, 900.0]]))
    assert (la[0], lb[0]) == (pytest.approx(10.0 * a[0]), pytest.approx(-20.0))


def test_plane_axes_of_a_floor() -> None:
    # A normal along Y (a floor or ceiling) falls back to Z as the up hint.
    plane = Plane(np.array([0.0, 200.0, 900.0]), np.array([0.0, -1.0, 0.0]), (100.0, 100.0), GREY)
    a, b = plane.axis_a, plane.axis_b
    assert np.all(np.isfinite(a)) and np.all(np.isfinite(b))
    assert abs(a @ plane.normal) < 1e-12 and abs(b @ plane.normal) < 1e-12 and abs(a @ b) < 1e-12
    t = plane.intersect(*_rays((0, 200.0 / 900.0, 1), (0, 0.2, 1)))
    assert t[0] == pytest.approx(math.hypot(200.0, 900.0))
    assert t[1] == np.inf  # meets Y = 200 at Z = 1000, beyond the 100 mm plate


def test_plane_axis_a_points_right_seen_from_the_camera() -> None:
    plane = Plane(np.array([0.0, 0.0, 900.0]), np.array([0.0, 0.0, -1.0]), (100.0, 100.0), GREY)
    np.testing.assert_allclose(plane.axis_a, [1.0, 0.0, 0.0])


def test_sphere_hits() -> None:
    sphere = Sphere(np.array([0.0, 0.0, 800.0]), 50.0, GREY)
    o, d = _rays((0, 0, 1), (0, 0, -1), (1, 0, 0), (60, 0, 800), (30, 40, 800))
    t = sphere.intersect(o, d)
    assert t[0] == pytest.approx(750.0)
    assert t[1] == np.inf and t[2] == np.inf
    # Towards (60, 0, 800): passes the centre at 800 * 60 / |(60, 0, 800)| = 59.8 mm > 50 mm.
    assert t[3] == np.inf
    # Towards (30, 40, 800): passes at 49.9 mm, a hit; the nearer root of |t d - c|^2 = r^2.
    dd = np.array([30.0, 40.0, 800.0]) / np.linalg.norm([30.0, 40.0, 800.0])
    b = dd @ np.array([0.0, 0.0, 800.0])
    expected = b - math.sqrt(b * b - (800.0**2 - 50.0**2))
    assert t[4] == pytest.approx(expected)


def test_sphere_tangent_and_grazing_miss() -> None:
    sphere = Sphere(np.array([0.0, 0.0, 800.0]), 50.0, GREY)
    # From (50 + 1e-3, 0, 0) along +Z: just misses; from (49, 0, 0): hits at 800 - sqrt(50^2 - 49^2).
    o = np.array([[50.001, 0.0, 0.0], [49.0, 0.0, 0.0]])
    d = np.array([[0.0, 0.0, 1.0], [0.0, 0.0, 1.0]])
    t = sphere.intersect(o, d)
    assert t[0] == np.inf
    assert t[1] == pytest.approx(800.0 - math.sqrt(50.0**2 - 49.0**2))


def test_sphere_from_inside_hits_the_far_side() -> None:
    sphere = Sphere(np.array([0.0, 0.0, 800.0]), 50.0, GREY)
    o = np.array([[0.0, 0.0, 800.0]])
    assert sphere.intersect(o, np.array([[0.0, 0.0, 1.0]]))[0] == pytest.approx(50.0)


def test_sphere_surface_normal() -> None:
    sphere = Sphere(np.array([0.0, 0.0, 800.0]), 50.0, GREY)
    normal, albedo = sphere.surface(np.array([[0.0, 0.0, 750.0], [50.0, 0.0, 800.0]]))
    np.testing.assert_allclose(normal, [[0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    np.testing.assert_allclose(albedo, 0.5)


def test_box_hits() -> None:
    box = Box(np.array([0.0, 0.0, 700.0]), np.array([70.0, 70.0, 70.0]), 0.0, GREY)
    o, d = _rays((0, 0, 1), (30, 0, 700), (0, 0, -1), (40, 0, 700), (0, 0, 1))
    o[4] = [0.0, 0.0, 700.0]  # from the centre: the far face
    t = box.intersect(o, d)
    assert t[0] == pytest.approx(665.0)
    assert t[1] == pytest.approx(665.0 * math.hypot(30, 700) / 700)
    assert t[2] == np.inf
    # (40, 0, 700) direction: at Z = 665 it is at X = 38 > 35, at Z = 735 X = 42: misses.
    assert t[3] == np.inf
    assert t[4] == pytest.approx(35.0)


def test_box_side_hit_and_normal() -> None:
    box = Box(np.array([100.0, 0.0, 700.0]), np.array([40.0, 40.0, 40.0]), 0.0, GREY)
    o = np.array([[0.0, 0.0, 700.0]])
    d = np.array([[1.0, 0.0, 0.0]])
    t = box.intersect(o, d)
    assert t[0] == pytest.approx(80.0)
    normal, _ = box.surface(o + t[:, None] * d)
    np.testing.assert_allclose(normal, [[-1.0, 0.0, 0.0]], atol=1e-12)


def test_yawed_box_hits_its_edge_first() -> None:
    # Turned 45 degrees about Y, the box's front is a vertical edge at 700 - 35 sqrt(2).
    box = Box(np.array([0.0, 0.0, 700.0]), np.array([70.0, 70.0, 70.0]), 45.0, GREY)
    o, d = _rays((0, 0, 1), (49, 0, 700), (51, 0, 700))
    t = box.intersect(o, d)
    assert t[0] == pytest.approx(700.0 - 35.0 * math.sqrt(2.0))
    assert np.isfinite(t[1])  # the corner reaches X = 35 sqrt(2) = 49.5 at Z = 700
    assert t[2] == np.inf


def test_box_front_face_normal_faces_the_camera() -> None:
    box = Box(np.array([0.0, 0.0, 700.0]), np.array([70.0, 70.0, 70.0]), 0.0, GREY)
    normal, albedo = box.surface(np.array([[5.0, -3.0, 665.0]]))
    np.testing.assert_allclose(normal, [[0.0, 0.0, -1.0]], atol=1e-12)
    np.testing.assert_allclose(albedo, [[0.5, 0.5, 0.5]])


def test_scene_hit_picks_the_nearest_object() -> None:
    scene = Scene("s", (
        Plane(np.array([0.0, 0.0, 900.0]), np.array([0.0, 0.0, -1.0]), (3000.0, 3000.0), GREY),
        Sphere(np.array([0.0, 0.0, 800.0]), 50.0, GREY),
        Box(np.array([200.0, 0.0, 700.0]), np.array([70.0, 70.0, 70.0]), 0.0, GREY),
    ))
    o, d = _rays((0, 0, 1), (200, 0, 700), (0.5, 0, 1), (0, 0, -1))
    t, i = scene.hit(o, d)
    np.testing.assert_allclose(t[:2], [750.0, 665.0 * math.hypot(200, 700) / 700])
    assert i.tolist() == [1, 2, 0, -1]
    assert t[3] == np.inf
    # The segment from the plane's hit back to the camera crosses the sphere; a point beside it does not.
    occluded = scene.occluded(np.array([[0.0, 0.0, 900.0], [-300.0, 0.0, 900.0]]), np.zeros(3))
    assert occluded.tolist() == [True, False]


def test_plane_scene_and_calibration_scene() -> None:
    scene = plane_scene(900.0, texture="uniform:0.4")
    o, d = _rays((0, 0, 1))
    assert scene.hit(o, d)[0][0] == pytest.approx(900.0)
    cal = calibration_scene(T, 700.0)
    t, i = cal.hit(*_rays((0, 0, 1), (0.5, 0, 1)))
    assert t[0] == pytest.approx(700.0) and i[0] == 0  # the board in front of the wall
    assert i[1] == 1  # beside the board (X = 350 mm > 240 mm at 700 mm): the wall
    assert t[1] == pytest.approx(2500.0 * math.sqrt(1.25))
    _, albedo = cal.objects[1].surface(np.array([[1250.0, 0.0, 2500.0]]))
    np.testing.assert_allclose(albedo, 0.35, rtol=1e-6)


@pytest.mark.filterwarnings("error::RuntimeWarning")
def test_ray_parallel_to_a_plane_misses_quietly() -> None:
    plane = Plane(np.array([0.0, 0.0, 900.0]), np.array([0.0, 0.0, -1.0]), (3000.0, 3000.0), GREY)
    assert plane.intersect(*_rays((1, 0, 0)))[0] == np.inf


def test_ray_parallel_to_a_plane_misses() -> None:
    plane = Plane(np.array([0.0, 0.0, 900.0]), np.array([0.0, 0.0, -1.0]), (3000.0, 3000.0), GREY)
    board = DotBoard(T, 900.0)
    with np.errstate(invalid="ignore"):  # see test_ray_parallel_to_a_plane_misses_quietly
        assert plane.intersect(*_rays((1, 0, 0)))[0] == np.inf
        assert board.intersect(*_rays((0, 1, 0)))[0] == np.inf


# --------------------------------------------------------------------------
# The dot board.


def _albedo(board: DotBoard, a_mm: float, b_mm: float) -> float:
    """Board albedo at board coordinates (a, b) mm from the reference dot (untilted board)."""
    p = np.array([[board.offset_mm[0] + a_mm, board.offset_mm[1] + b_mm, board.z_mm]])
    normal, albedo = board.surface(p)
    np.testing.assert_allclose(normal, [[0.0, 0.0, -1.0]])
    assert albedo.shape == (1, 3) and np.all(albedo == albedo[0, 0])
    return float(albedo[0, 0])


@pytest.mark.parametrize("offset", [(0.0, 0.0), (13.0, -7.0)])
def test_dot_board_surface(offset: tuple[float, float]) -> None:
    board = DotBoard(T, 800.0, offset_mm=offset)
    p = T.pitch_mm
    # A dot centre (not the reference) is black, and so is its edge just inside 5 mm.
    assert _albedo(board, p, 0.0) == BOARD_BLACK
    assert _albedo(board, -3 * p, 2 * p) == BOARD_BLACK
    assert _albedo(board, p + 4.9, 0.0) == BOARD_BLACK
    assert _albedo(board, p + 5.1, 0.0) == BOARD_WHITE
    # Midway between dots: white.
    assert _albedo(board, 0.5 * p, 0.0) == BOARD_WHITE
    assert _albedo(board, 0.5 * p, 0.5 * p) == BOARD_WHITE
    # The reference dot: white inner dot (5 mm) in a black ring (10 mm).
    assert _albedo(board, 0.0, 0.0) == BOARD_WHITE
    assert _albedo(board, 2.4, 0.0) == BOARD_WHITE
    assert _albedo(board, 0.0, 3.5) == BOARD_BLACK
    assert _albedo(board, -4.5, 0.0) == BOARD_BLACK
    # Corner dots are black; one pitch beyond the grid (in the margin) is white.
    a0, b0 = -T.ref_col * p, -T.ref_row * p
    a1, b1 = (T.cols - 1 - T.ref_col) * p, (T.rows - 1 - T.ref_row) * p
    assert _albedo(board, a0, b0) == BOARD_BLACK
    assert _albedo(board, a1, b1) == BOARD_BLACK
    assert _albedo(board, a1 + p, 0.0) == BOARD_WHITE
    assert _albedo(board, a0 - p, b0) == BOARD_WHITE
    assert _albedo(board, 0.0, b1 + p) == BOARD_WHITE


def test_dot_board_extent_and_intersect() -> None:
    board = DotBoard(T, 1000.0, margin_mm=40.0)
    assert board.extent_mm() == (-240.0, 240.0, -340.0, 340.0)
    o, d = _rays((0, 0, 1), (0.239, 0.339, 1), (0.241, 0, 1), (0, -0.341, 1))
    t = board.intersect(o, d)
    assert t[0] == pytest.approx(1000.0)
    assert t[1] == pytest.approx(1000.0 * math.sqrt(1 + 0.239**2 + 0.339**2))
    assert t[2] == np.inf and t[3] == np.inf


def test_dot_centres_match_target_dot_xy() -> None:
    board = DotBoard(T, 750.0)
    centres = board.dot_centres_mm()
    assert centres.shape == (T.rows, T.cols, 3)
    rr, cc = np.mgrid[0:T.rows, 0:T.cols]
    x, y = T.dot_xy_mm(rr, cc)
    np.testing.assert_allclose(centres[..., 0], x)
    np.testing.assert_allclose(centres[..., 1], y)
    np.testing.assert_allclose(centres[..., 2], 750.0)
    np.testing.assert_allclose(centres[T.ref_row, T.ref_col], [0.0, 0.0, 750.0])
    assert T.dot_xy_mm(T.ref_row, T.ref_col + 1) == (20.0, 0.0)
    np.testing.assert_allclose(centres[T.ref_row, T.ref_col + 1], [20.0, 0.0, 750.0])


def test_dot_centres_with_offset() -> None:
    board = DotBoard(T, 750.0, offset_mm=(15.0, -25.0))
    centres = board.dot_centres_mm()
    x, y = T.dot_xy_mm(3, 17)
    np.testing.assert_allclose(centres[3, 17], [x + 15.0, y - 25.0, 750.0])
    np.testing.assert_allclose(board.origin_mm, [15.0, -25.0, 750.0])


@pytest.mark.parametrize("tilt", [(20.0, 0.0), (0.0, -15.0), (10.0, 25.0)])
def test_tilted_board_dots_are_where_the_board_says(tilt: tuple[float, float]) -> None:
    board = DotBoard(T, 900.0, tilt_deg=tilt)
    centres = board.dot_centres_mm()
    x, y = T.dot_xy_mm(*np.mgrid[0:T.rows, 0:T.cols])
    # A rigid tilt about the reference dot keeps distances from it.
    np.testing.assert_allclose(np.linalg.norm(centres - board.origin_mm, axis=-1), np.hypot(x, y), atol=1e-9)
    pts = centres.reshape(-1, 3)
    a, b = board.board_coords(pts)
    np.testing.assert_allclose(a, x.ravel(), atol=1e-9)
    np.testing.assert_allclose(b, y.ravel(), atol=1e-9)
    # Rays from the camera to the dot centres hit the board there, and see black
    # (except the reference dot's white centre).
    dirs = pts / np.linalg.norm(pts, axis=1, keepdims=True)
    t = board.intersect(np.zeros_like(pts), dirs)
    np.testing.assert_allclose(t, np.linalg.norm(pts, axis=1), rtol=1e-9)
    normal, albedo = board.surface(pts)
    expected = np.full(T.rows * T.cols, BOARD_BLACK)
    expected[T.ref_row * T.cols + T.ref_col] = BOARD_WHITE
    np.testing.assert_array_equal(albedo[:, 0], expected)
    _, _, n = board._plane_axes
    assert n[2] < 0  # still facing the camera
    np.testing.assert_allclose(normal[0], n)


# --------------------------------------------------------------------------
# Textures.


def _image(h: int = 6, w: int = 8, seed: int = 3) -> np.ndarray:
    return np.random.default_rng(seed).random((h, w, 3)).astype(np.float32)


def test_texture_sample_at_pixel_centres() -> None:
    img = _image()
    tex = Texture("test", img, mm_per_px=2.0)
    h, w, _ = img.shape
    # Texture pixel (i, j) sits at a = (j - w/2) * mm_per_px, b = (i - h/2) * mm_per_px.
    jj, ii = np.meshgrid(np.arange(w), np.arange(h))
    a = (jj.ravel() - 0.5 * w) * 2.0
    b = (ii.ravel() - 0.5 * h) * 2.0
    np.testing.assert_allclose(tex.sample(a, b), img.reshape(-1, 3), atol=1e-6)
    # Half-way between two pixels: their mean.
    np.testing.assert_allclose(tex.sample(np.array([(2.5 - 4) * 2.0]), np.array([(1 - 3) * 2.0]))[0],
                               0.5 * (img[1, 2] + img[1, 3]), atol=1e-6)


def test_texture_mirror_tiles() -> None:
    img = _image()
    tex = Texture("test", img, mm_per_px=1.0)
    h, w, _ = img.shape
    # Pixel w + k of the repeated texture is pixel w - 1 - k of the image, pixel -1 - k is pixel k.
    for k in range(w):
        a_next = np.array([(w + k) - 0.5 * w])
        a_prev = np.array([(-1 - k) - 0.5 * w])
        b = np.array([0.0 - 0.5 * h])
        np.testing.assert_allclose(tex.sample(a_next, b)[0], img[0, w - 1 - k], atol=1e-6)
        np.testing.assert_allclose(tex.sample(a_prev, b)[0], img[0, k], atol=1e-6)
    # The period is two tiles.
    a = np.linspace(-20.0, 20.0, 101)
    b = np.linspace(-9.0, 13.0, 101)
    np.testing.assert_allclose(tex.sample(a + 2 * w, b - 2 * h), tex.sample(a, b), atol=1e-5)


@pytest.mark.parametrize("mm_per_px", [1.0, 0.7, 3.0])
def test_texture_mirror_tiling_is_continuous(mm_per_px: float) -> None:
    img = _image()
    assert not np.allclose(img[:, 0], img[:, -1])  # a plain repeat would jump at the boundary
    tex = Texture("test", img, mm_per_px=mm_per_px)
    h, w, _ = img.shape
    eps = 1e-7
    b_in = np.full(9, 0.3 * mm_per_px)
    # Texture pixel coordinate x = a / mm_per_px + w / 2; tile k + 1 starts at x = k * w - 0.5,
    # between the centres k * w - 1 and k * w (both hold the same edge pixel). Probe the seams
    # and around them from both sides.
    for k in (-2, -1, 0, 1, 2):
        for x in (k * w - 1.0, k * w - 0.5, float(k * w), k * w + 0.25):
            a = np.full(9, (x - 0.5 * w) * mm_per_px)
            lo = tex.sample(a - eps, b_in)
            hi = tex.sample(a + eps, b_in)
            np.testing.assert_allclose(lo, hi, atol=1e-5, err_msg=f"seam k={k} x={x}")
    for k in (-1, 0, 1, 2):
        for y in (k * h - 1.0, float(k * h)):
            b = np.array([(y - 0.5 * h) * mm_per_px])
            a = np.array([0.4 * mm_per_px])
            np.testing.assert_allclose(tex.sample(a, b - eps), tex.sample(a, b + eps), atol=1e-5)
    # Densely: no jump anywhere along a line crossing many tiles.
    a = np.linspace(-3 * w, 3 * w, 20001) * mm_per_px
    s = tex.sample(a, np.full(a.size, 1.1 * mm_per_px))
    step = np.abs(np.diff(s, axis=0)).max()
    assert step < 1.0 * (a[1] - a[0]) / mm_per_px * 1.01 + 1e-6


def test_uniform_texture() -> None:
    tex = Texture.parse("uniform:0.35", 2.0)
    assert tex.name == "uniform:0.35" and tex.mm_per_px == 2.0
    out = tex.sample(np.array([-1e4, 0.0, 3.3]), np.array([5.0, 0.0, 1e5]))
    np.testing.assert_allclose(out, 0.35, rtol=1e-6)
    assert out.shape == (3, 3)


def test_noise_texture_is_deterministic() -> None:
    pytest.importorskip("cv2")
    a = Texture.parse("noise:5")
    b = Texture.parse("noise:5")
    c = Texture.parse("noise:6")
    assert a.image.shape == (512, 512, 3)
    np.testing.assert_array_equal(a.image, b.image)
    assert not np.array_equal(a.image, c.image)
    assert 0.0 < a.image.min() and a.image.max() <= 1.0


def test_photo_texture() -> None:
    pytest.importorskip("skimage")
    tex = Texture.parse("photo:camera")  # a grey photograph becomes three equal channels
    assert tex.image.ndim == 3 and tex.image.shape[2] == 3
    np.testing.assert_array_equal(tex.image[..., 0], tex.image[..., 2])
    assert 0.03 - 1e-6 <= tex.image.min() and tex.image.max() <= 0.93 + 1e-6
