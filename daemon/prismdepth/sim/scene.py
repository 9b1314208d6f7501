"""Scenes for the simulated rig: textured planes, spheres, boxes and the dot board.

All geometry is in the camera frame (mm; X right, Y down, Z forward). Every
object answers two vectorised questions: where a batch of rays first hits it
(:meth:`intersect`) and what the surface is like there (:meth:`surface`:
normal and RGB albedo). Albedo is reflectance in [0, 1] per colour; the
renderer turns it into a spectral reflectance by interpolating between the
channel wavelengths.

Scene files are TOML, e.g.::

    name = "sphere-and-box"
    [[objects]]
    type = "plane"                 # plane | sphere | box
    centre_mm = [0, 0, 1100]
    normal = [0, 0, -1]            # towards the camera
    size_mm = [1500, 1200]         # width along up_hint x normal, height
    texture = "photo:astronaut"    # photo:NAME | noise:SEED | uniform:ALBEDO
    texture_mm_per_px = 0.7
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import dataclass, field
from functools import lru_cache
from importlib import resources
from pathlib import Path
from typing import Any, Protocol, Sequence

import numpy as np
from numpy.typing import NDArray

from ..errors import SceneError

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["Texture", "Plane", "Sphere", "Box", "DotBoard", "Scene", "load_scene", "packaged_scenes"]

# Albedo of the printed dot board: white plastic and black ink.
BOARD_WHITE = 0.85
BOARD_BLACK = 0.04

# scikit-image's bundled photographs that make good matching texture.
PHOTOS = ("astronaut", "coffee", "chelsea", "rocket", "immunohistochemistry", "hubble_deep_field",
          "brick", "grass", "gravel", "camera", "text", "moon", "page")


@dataclass(frozen=True)
class Texture:
    """An RGB albedo image tiled (mirrored) over a surface.

    Attributes
    ----------
    name : str
        Where it came from, e.g. ``photo:astronaut``.
    image : ndarray, shape (H, W, 3), float32
        Albedo in [0, 1].
    mm_per_px : float
        Size of one texture pixel on the surface.
    """

    name: str
    image: NDArray[np.float32] = field(repr=False, compare=False)
    mm_per_px: float = 1.0

    @classmethod
    def parse(cls, spec: str, mm_per_px: float = 1.0) -> "Texture":
        """Build a texture from ``photo:NAME``, ``noise:SEED`` or ``uniform:ALBEDO``."""
        kind, _, arg = spec.partition(":")
        if kind == "photo":
            return cls(spec, _photo(arg), mm_per_px)
        if kind == "noise":
            try:
                seed = int(arg or 0)
            except ValueError:
                raise SceneError(f"texture {spec!r}: expected noise:SEED with an integer seed") from None
            return cls(spec, _value_noise(seed), mm_per_px)
        if kind == "uniform":
            try:
                value = float(arg)
            except ValueError:
                raise SceneError(f"texture {spec!r}: expected uniform:ALBEDO, e.g. uniform:0.6") from None
            if not 0.0 <= value <= 1.0:
                raise SceneError(f"texture {spec!r}: albedo must lie in [0, 1]")
            return cls(spec, np.full((1, 1, 3), value, dtype=np.float32), mm_per_px)
        raise SceneError(f"unknown texture {spec!r}; expected photo:NAME (one of {', '.join(PHOTOS)}), "
                         "noise:SEED or uniform:ALBEDO")

    def sample(self, a_mm: NDArray[np.float64], b_mm: NDArray[np.float64]) -> NDArray[np.float64]:
        """Bilinear RGB albedo (N, 3) at surface coordinates ``(a, b)`` in mm, mirror-tiled."""
        h, w, _ = self.image.shape
        if h == 1 and w == 1:
            return np.broadcast_to(self.image[0, 0].astype(np.float64), (a_mm.size, 3)).copy()
        x = a_mm / self.mm_per_px + 0.5 * w
        y = b_mm / self.mm_per_px + 0.5 * h
        x0 = np.floor(x)
        y0 = np.floor(y)
        fx = (x - x0)[:, None]
        fy = (y - y0)[:, None]
        x0 = x0.astype(np.int64)
        y0 = y0.astype(np.int64)
        img = self.image
        c00 = img[_mirror(y0, h), _mirror(x0, w)]
        c01 = img[_mirror(y0, h), _mirror(x0 + 1, w)]
        c10 = img[_mirror(y0 + 1, h), _mirror(x0, w)]
        c11 = img[_mirror(y0 + 1, h), _mirror(x0 + 1, w)]
        return (c00 * (1 - fx) + c01 * fx) * (1 - fy) + (c10 * (1 - fx) + c11 * fx) * fy


def _mirror(i: NDArray[np.int64], n: int) -> NDArray[np.int64]:
    """Mirror-tile integer indices into [0, n): 0..n-1, n-1..0, 0..n-1, ..."""
    period = 2 * n
    i = np.mod(i, period)
    return np.where(i < n, i, period - 1 - i)


@lru_cache(maxsize=16)
def _photo(name: str) -> NDArray[np.float32]:
    if name not in PHOTOS:
        raise SceneError(f"unknown photo texture {name!r}; expected one of {', '.join(PHOTOS)}")
    try:
        from skimage import data
    except ImportError:
        raise SceneError(
            f"photo:{name} needs scikit-image's bundled photographs: pip install 'prismdepth[sim]' "
            "(or use a noise:SEED texture)"
        ) from None
    img = np.asarray(getattr(data, name)(), dtype=np.float32)
    if img.ndim == 2:
        img = np.repeat(img[:, :, None], 3, axis=2)
    img = img[:, :, :3] / (255.0 if img.max() > 1.5 else 1.0)
    # Printed photographs reflect neither 0 % nor 100 %.
    return (0.03 + 0.9 * img).astype(np.float32)


@lru_cache(maxsize=16)
def _value_noise(seed: int, size: int = 512) -> NDArray[np.float32]:
    """Multi-octave coloured value noise: texture at every scale, with no photo needed."""
    import cv2

    rng = np.random.default_rng(seed)
    img = np.zeros((size, size, 3), dtype=np.float32)
    amplitude, total = 1.0, 0.0
    for cells in (4, 8, 16, 32, 64, 128, 256):
        coarse = rng.random((cells, cells, 3), dtype=np.float32)
        img += amplitude * cv2.resize(coarse, (size, size), interpolation=cv2.INTER_CUBIC)
        total += amplitude
        amplitude *= 0.7
    img /= total
    img = (img - img.min()) / max(float(img.max() - img.min()), 1e-6)
    return (0.05 + 0.85 * img).astype(np.float32)


class SceneObject(Protocol):
    def intersect(self, o: NDArray[np.float64], d: NDArray[np.float64]) -> NDArray[np.float64]: ...
    def surface(self, p: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]: ...


def _unit(v: Sequence[float], what: str) -> NDArray[np.float64]:
    a = np.asarray(v, dtype=np.float64)
    n = float(np.linalg.norm(a))
    if a.shape != (3,) or not math.isfinite(n) or n == 0.0:
        raise SceneError(f"{what}: expected a non-zero 3-vector, found {v!r}")
    return a / n


def _frame(normal: NDArray[np.float64], up_hint=(0.0, 1.0, 0.0)) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """In-plane axes (a, b) for a plane of ``normal``: b follows +Y (down) when it can.

    For a plane facing the camera (normal (0, 0, -1)), a = normal x Y = +X
    (right) and b = a x normal = +Y (down), so textures are not mirrored.
    """
    up = np.asarray(up_hint, dtype=np.float64)
    if abs(float(np.dot(up, normal))) > 0.99:
        up = np.array([0.0, 0.0, 1.0])
    a = np.cross(normal, up)
    a /= np.linalg.norm(a)
    b = np.cross(a, normal)
    return a, b


@dataclass(frozen=True, eq=False)
class Plane:
    """A rectangle of ``size_mm`` centred on ``centre_mm``, facing along ``normal``.

    Its surface axes: ``a`` = normal x Y (to the right, seen from the camera
    when the normal faces it) and ``b`` = a x normal (downward).
    """

    centre_mm: NDArray[np.float64]
    normal: NDArray[np.float64]
    size_mm: tuple[float, float]
    texture: Texture
    axis_a: NDArray[np.float64] = field(init=False)
    axis_b: NDArray[np.float64] = field(init=False)

    def __post_init__(self) -> None:
        a, b = _frame(self.normal)
        object.__setattr__(self, "axis_a", a)
        object.__setattr__(self, "axis_b", b)

    def local(self, p: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        rel = p - self.centre_mm
        return rel @ self.axis_a, rel @ self.axis_b

    def intersect(self, o: NDArray[np.float64], d: NDArray[np.float64]) -> NDArray[np.float64]:
        """Ray parameter (N,) of the first hit, ``inf`` where the ray misses."""
        denom = d @ self.normal
        with np.errstate(divide="ignore", invalid="ignore"):  # rays parallel to the plane: t = inf
            t = ((self.centre_mm - o) @ self.normal) / denom
            p = o + t[:, None] * d
            a, b = self.local(p)
        hit = (t > 1e-6) & (np.abs(a) <= 0.5 * self.size_mm[0]) & (np.abs(b) <= 0.5 * self.size_mm[1])
        return np.where(hit, t, np.inf)

    def surface(self, p: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        a, b = self.local(p)
        return np.broadcast_to(self.normal, p.shape), self.texture.sample(a, b)


@dataclass(frozen=True, eq=False)
class DotBoard:
    """The calibration board: black dots on white, one reference dot with a white inner dot.

    The board lies in the plane ``Z = z_mm`` (or tilted by ``tilt_deg`` about
    its vertical and horizontal axes through the reference dot), with dot
    ``(row, col)`` centred at ``X = (col - ref_col) * pitch``, ``Y = (row -
    ref_row) * pitch`` as ``prismdepth.capture/1`` specifies. ``target`` is a
    :class:`prismdepth.formats.capture.Target`.
    """

    target: Any
    z_mm: float
    margin_mm: float = 40.0
    offset_mm: tuple[float, float] = (0.0, 0.0)
    tilt_deg: tuple[float, float] = (0.0, 0.0)

    @property
    def _plane_axes(self) -> tuple[NDArray[np.float64], NDArray[np.float64], NDArray[np.float64]]:
        ty, tx = (math.radians(a) for a in self.tilt_deg)
        # Board axes before tilt: a = +X, b = +Y, normal towards the camera.
        ry = np.array([[math.cos(ty), 0, math.sin(ty)], [0, 1, 0], [-math.sin(ty), 0, math.cos(ty)]])
        rx = np.array([[1, 0, 0], [0, math.cos(tx), -math.sin(tx)], [0, math.sin(tx), math.cos(tx)]])
        r = ry @ rx
        return r @ np.array([1.0, 0, 0]), r @ np.array([0, 1.0, 0]), r @ np.array([0, 0, -1.0])

    @property
    def origin_mm(self) -> NDArray[np.float64]:
        """Where the reference dot's centre is, in the camera frame."""
        return np.array([self.offset_mm[0], self.offset_mm[1], self.z_mm])

    def extent_mm(self) -> tuple[float, float, float, float]:
        """Board edges (a_min, a_max, b_min, b_max) in board coordinates."""
        t = self.target
        return (-t.ref_col * t.pitch_mm - self.margin_mm, (t.cols - 1 - t.ref_col) * t.pitch_mm + self.margin_mm,
                -t.ref_row * t.pitch_mm - self.margin_mm, (t.rows - 1 - t.ref_row) * t.pitch_mm + self.margin_mm)

    def board_coords(self, p: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        ax, bx, _ = self._plane_axes
        rel = p - self.origin_mm
        return rel @ ax, rel @ bx

    def dot_centres_mm(self) -> NDArray[np.float64]:
        """Camera-frame centres (rows, cols, 3) of every dot."""
        t = self.target
        ax, bx, _ = self._plane_axes
        rr, cc = np.mgrid[0:t.rows, 0:t.cols]
        a = (cc - t.ref_col) * t.pitch_mm
        b = (rr - t.ref_row) * t.pitch_mm
        return self.origin_mm + a[..., None] * ax + b[..., None] * bx

    def intersect(self, o: NDArray[np.float64], d: NDArray[np.float64]) -> NDArray[np.float64]:
        _, _, n = self._plane_axes
        with np.errstate(divide="ignore", invalid="ignore"):  # rays parallel to the board: t = inf
            t = ((self.origin_mm - o) @ n) / (d @ n)
            a, b = self.board_coords(o + t[:, None] * d)
        a0, a1, b0, b1 = self.extent_mm()
        hit = (t > 1e-6) & (a >= a0) & (a <= a1) & (b >= b0) & (b <= b1)
        return np.where(hit, t, np.inf)

    def surface(self, p: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        _, _, n = self._plane_axes
        a, b = self.board_coords(p)
        t = self.target
        col = np.rint(a / t.pitch_mm) + t.ref_col
        row = np.rint(b / t.pitch_mm) + t.ref_row
        da = a - (col - t.ref_col) * t.pitch_mm
        db = b - (row - t.ref_row) * t.pitch_mm
        r2 = da * da + db * db
        in_grid = (col >= 0) & (col < t.cols) & (row >= 0) & (row < t.rows)
        dot = in_grid & (r2 <= (0.5 * t.dot_diameter_mm) ** 2)
        inner = dot & (row == t.ref_row) & (col == t.ref_col) & (r2 <= (0.5 * t.inner_diameter_mm) ** 2)
        albedo = np.where(dot & ~inner, BOARD_BLACK, BOARD_WHITE)
        return np.broadcast_to(n, p.shape), np.repeat(albedo[:, None], 3, axis=1)


@dataclass(frozen=True, eq=False)
class Sphere:
    centre_mm: NDArray[np.float64]
    radius_mm: float
    texture: Texture

    def intersect(self, o: NDArray[np.float64], d: NDArray[np.float64]) -> NDArray[np.float64]:
        oc = o - self.centre_mm
        b = np.einsum("ij,ij->i", oc, d)
        c = np.einsum("ij,ij->i", oc, oc) - self.radius_mm**2
        disc = b * b - c
        root = np.sqrt(np.clip(disc, 0.0, None))
        t0 = -b - root
        t1 = -b + root
        t = np.where(t0 > 1e-6, t0, t1)
        return np.where((disc >= 0) & (t > 1e-6), t, np.inf)

    def surface(self, p: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        n = (p - self.centre_mm) / self.radius_mm
        lon = np.arctan2(n[:, 0], -n[:, 2])
        lat = np.arcsin(np.clip(n[:, 1], -1.0, 1.0))
        return n, self.texture.sample(lon * self.radius_mm, lat * self.radius_mm)


@dataclass(frozen=True, eq=False)
class Box:
    """An axis-aligned box in its own frame, turned by ``yaw_deg`` about Y."""

    centre_mm: NDArray[np.float64]
    size_mm: NDArray[np.float64]
    yaw_deg: float
    texture: Texture

    @property
    def _rot(self) -> NDArray[np.float64]:
        y = math.radians(self.yaw_deg)
        return np.array([[math.cos(y), 0, math.sin(y)], [0, 1, 0], [-math.sin(y), 0, math.cos(y)]])

    def intersect(self, o: NDArray[np.float64], d: NDArray[np.float64]) -> NDArray[np.float64]:
        r = self._rot
        ol = (o - self.centre_mm) @ r
        dl = d @ r
        half = 0.5 * self.size_mm
        with np.errstate(divide="ignore", invalid="ignore"):
            inv = 1.0 / dl
            ta = (-half - ol) * inv
            tb = (half - ol) * inv
        tmin = np.nanmax(np.minimum(ta, tb), axis=1)
        tmax = np.nanmin(np.maximum(ta, tb), axis=1)
        t = np.where(tmin > 1e-6, tmin, tmax)
        return np.where((tmax >= tmin) & (t > 1e-6), t, np.inf)

    def surface(self, p: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
        r = self._rot
        pl = (p - self.centre_mm) @ r
        rel = np.abs(pl) / (0.5 * self.size_mm)
        axis = np.argmax(rel, axis=1)
        n_local = np.zeros_like(pl)
        n_local[np.arange(len(pl)), axis] = np.sign(pl[np.arange(len(pl)), axis])
        # Texture coordinates: the two axes of the face's plane.
        a = np.where(axis == 0, pl[:, 2], pl[:, 0])
        b = np.where(axis == 1, pl[:, 2], pl[:, 1])
        return n_local @ r.T, self.texture.sample(a, b)


@dataclass(frozen=True, eq=False)
class Scene:
    """A list of objects; rays that hit nothing see black (the rig works in the dark)."""

    name: str
    objects: tuple[SceneObject, ...]
    source: dict[str, Any] = field(default_factory=dict, compare=False)

    def hit(self, o: NDArray[np.float64], d: NDArray[np.float64]) -> tuple[NDArray[np.float64], NDArray[np.int64]]:
        """Nearest hit parameter (N,) and object index (N,), -1 where nothing is hit."""
        n = d.shape[0]
        best_t = np.full(n, np.inf)
        best_i = np.full(n, -1, dtype=np.int64)
        for i, obj in enumerate(self.objects):
            t = obj.intersect(o, d)
            closer = t < best_t
            best_t[closer] = t[closer]
            best_i[closer] = i
        return best_t, best_i

    def occluded(self, p: NDArray[np.float64], to: NDArray[np.float64]) -> NDArray[np.bool_]:
        """True where the segment from points ``p`` (N, 3) to ``to`` (3,) crosses an object."""
        d = to - p
        dist = np.linalg.norm(d, axis=1)
        d = d / dist[:, None]
        start = p + 1e-3 * d
        t, _ = self.hit(start, d)
        return t < dist - 1e-2

    @classmethod
    def from_dict(cls, data: dict[str, Any], path: str | None = None) -> "Scene":
        """Parse a scene file's data; every problem is reported at once."""
        problems: list[str] = []
        if not isinstance(data, dict):
            raise SceneError(f"expected a table at top level, found {type(data).__name__}", path=path)
        for key in data:
            if key not in ("name", "objects"):
                problems.append(f"top level {key}: unknown key; valid keys are name, objects")
        objs = data.get("objects")
        if not isinstance(objs, list) or not objs:
            problems.append("objects: expected a non-empty list of [[objects]] tables")
            objs = []
        built: list[SceneObject] = []
        for i, od in enumerate(objs):
            try:
                built.append(_object_from_dict(od, f"objects[{i}]"))
            except SceneError as exc:
                problems.append(str(exc))
        if problems:
            raise SceneError(f"{len(problems)} problem(s) in the scene file:\n  " + "\n  ".join(problems), path=path)
        return cls(str(data.get("name", "unnamed-scene")), tuple(built), source=data)


_OBJECT_KEYS = {
    "plane": {"type", "centre_mm", "normal", "size_mm", "texture", "texture_mm_per_px"},
    "sphere": {"type", "centre_mm", "radius_mm", "texture", "texture_mm_per_px"},
    "box": {"type", "centre_mm", "size_mm", "yaw_deg", "texture", "texture_mm_per_px"},
}


def _vec(od: dict, key: str, n: int, where: str, default=None) -> NDArray[np.float64]:
    v = od.get(key, default)
    if v is None:
        raise SceneError(f"{where}.{key}: missing; expected a list of {n} numbers")
    if not (isinstance(v, (list, tuple)) and len(v) == n
            and all(isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in v)):
        raise SceneError(f"{where}.{key}: expected a list of {n} numbers, found {v!r}")
    return np.asarray(v, dtype=np.float64)


def _object_from_dict(od: Any, where: str) -> SceneObject:
    if not isinstance(od, dict):
        raise SceneError(f"{where}: expected a table, found {type(od).__name__}")
    kind = od.get("type")
    if kind not in _OBJECT_KEYS:
        raise SceneError(f"{where}.type: expected plane, sphere or box, found {kind!r}")
    unknown = sorted(set(od) - _OBJECT_KEYS[kind])
    if unknown:
        raise SceneError(f"{where}: unknown key(s) {', '.join(unknown)} for a {kind}; "
                         f"valid keys are {', '.join(sorted(_OBJECT_KEYS[kind]))}")
    scale = od.get("texture_mm_per_px", 1.0)
    if not isinstance(scale, (int, float)) or isinstance(scale, bool) or scale <= 0:
        raise SceneError(f"{where}.texture_mm_per_px: expected a positive number, found {scale!r}")
    spec = od.get("texture", "noise:0")
    if not isinstance(spec, str):
        raise SceneError(f"{where}.texture: expected a string such as photo:astronaut, found {spec!r}")
    try:
        texture = Texture.parse(spec, float(scale))
    except SceneError as exc:
        raise SceneError(f"{where}.texture: {exc}") from None
    centre = _vec(od, "centre_mm", 3, where)
    if kind == "plane":
        size = _vec(od, "size_mm", 2, where)
        if np.any(size <= 0):
            raise SceneError(f"{where}.size_mm: expected positive sizes, found {size.tolist()}")
        return Plane(centre, _unit(od.get("normal", (0, 0, -1)), f"{where}.normal"), (float(size[0]), float(size[1])),
                     texture)
    if kind == "sphere":
        r = od.get("radius_mm")
        if not isinstance(r, (int, float)) or isinstance(r, bool) or r <= 0:
            raise SceneError(f"{where}.radius_mm: expected a positive number, found {r!r}")
        return Sphere(centre, float(r), texture)
    size = _vec(od, "size_mm", 3, where)
    if np.any(size <= 0):
        raise SceneError(f"{where}.size_mm: expected positive sizes, found {size.tolist()}")
    yaw = od.get("yaw_deg", 0.0)
    if not isinstance(yaw, (int, float)) or isinstance(yaw, bool):
        raise SceneError(f"{where}.yaw_deg: expected a number, found {yaw!r}")
    return Box(centre, size, float(yaw), texture)


def packaged_scenes() -> list[str]:
    folder = resources.files("prismdepth") / "data" / "scenes"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_scene(path_or_name: str | Path) -> Scene:
    """Load a scene from a ``.toml``/``.json`` file or a packaged scene by name."""
    text_path = str(path_or_name)
    candidate = Path(text_path)
    if not candidate.exists() and "/" not in text_path and not candidate.suffix:
        res = resources.files("prismdepth") / "data" / "scenes" / f"{text_path}.toml"
        if not res.is_file():
            raise SceneError(f"no scene file {text_path!r} and no packaged scene of that name; "
                             f"packaged scenes: {', '.join(packaged_scenes())}")
        text, source = res.read_text(), f"<packaged scene {text_path}>"
    else:
        try:
            text = candidate.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            raise SceneError("not a text file (not UTF-8); give a .toml or .json scene file", path=text_path) from None
        except OSError as exc:
            raise SceneError(f"cannot read scene file: {exc.strerror}", path=text_path) from None
        source = text_path
    try:
        data = json.loads(text) if candidate.suffix == ".json" else tomllib.loads(text)
    except (ValueError, tomllib.TOMLDecodeError) as exc:
        raise SceneError(f"not valid TOML/JSON: {exc}", path=source) from None
    return Scene.from_dict(data, path=source)


def plane_scene(z_mm: float, texture: str = "photo:astronaut", mm_per_px: float = 0.7,
                size_mm: tuple[float, float] = (2000.0, 2000.0)) -> Scene:
    """A fronto-parallel textured plane at ``z_mm``: the simplest depth scene."""
    tex = Texture.parse(texture, mm_per_px)
    return Scene(f"plane-z{z_mm:g}", (Plane(np.array([0.0, 0.0, z_mm]), np.array([0.0, 0.0, -1.0]), size_mm, tex),))


def calibration_scene(target: Any, z_mm: float, wall_z_mm: float = 2500.0, **board: Any) -> Scene:
    """The dot board at ``z_mm`` in front of a dim grey wall (a lab is not a void)."""
    wall = Plane(np.array([0.0, 0.0, wall_z_mm]), np.array([0.0, 0.0, -1.0]), (8000.0, 8000.0),
                 Texture.parse("uniform:0.35"))
    return Scene(f"board-z{z_mm:g}", (DotBoard(target, z_mm, **board), wall))
