"""The rig description: camera, prism pose, LEDs and sensor, read from TOML or JSON.

A rig file is the one place where a physical (or simulated) bi-prism rig is
written down. Parsing is pure (:meth:`Rig.from_dict`) and strict: an unknown
key, a missing one or a bad value is reported with the file, the section and
the key, and every problem in the file is reported at once.

The packaged default, ``prismdepth/data/rigs/default.toml``, is commented and
documents every key; :func:`load_rig` accepts a path or the name of a packaged
rig (``"default"``).
"""

from __future__ import annotations

import json
import math
import sys
from dataclasses import asdict, dataclass, field
from importlib import resources
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import RigError
from ..formats.bands import BANDS
from .prism import SELLMEIER, PinholeCamera, Prism, PrismPose

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["Led", "Sensor", "RenderSettings", "Rig", "load_rig", "packaged_rigs"]


@dataclass(frozen=True)
class CameraSpec:
    """Camera module: sensor size, lens and distortion (IMX219 + 3.04 mm lens by default)."""

    width: int = 1640
    height: int = 1232
    focal_length_mm: float = 3.04
    pixel_size_um: float = 2.24
    principal_point_px: tuple[float, float] | None = None
    distortion: tuple[float, float, float] = (0.0, 0.0, 0.0)

    @property
    def focal_length_px(self) -> float:
        return self.focal_length_mm * 1000.0 / self.pixel_size_um

    def pinhole(self, width: int | None = None, height: int | None = None) -> PinholeCamera:
        """The pinhole model, optionally scaled to another resolution (same field of view)."""
        w = width or self.width
        h = height or self.height
        scale = w / self.width
        if abs(h - self.height * scale) > 1.0:  # one row of rounding (1232 / 5 = 246.4)
            raise RigError(
                f"a {w}x{h} render does not keep the {self.width}x{self.height} aspect ratio; "
                f"pick a size with the same ratio, e.g. {w}x{round(self.height * scale)}"
            )
        cx, cy = self.principal_point_px or ((self.width - 1) / 2.0, (self.height - 1) / 2.0)
        # Scaling pixel-centre coordinates: the sensor edge (-0.5) stays the edge.
        f = self.focal_length_px * scale
        return PinholeCamera(
            w, h, f, f, (cx + 0.5) * scale - 0.5, (cy + 0.5) * (h / self.height) - 0.5, *self.distortion
        )


@dataclass(frozen=True)
class Led:
    """One LED band: its spectrum, where it sits and how bright the scene gets."""

    centre_nm: float
    fwhm_nm: float
    position_mm: tuple[float, float, float] = (0.0, 40.0, 0.0)
    #: electrons per pixel from a white Lambertian surface 1 m away facing the
    #: LED, on axis, before prism losses and vignetting: sets the exposure
    signal_e_at_1m: float = 4000.0
    pin: int | None = None


@dataclass(frozen=True)
class Sensor:
    """Pixel response: colour channels, noise and readout."""

    #: Gaussian spectral sensitivity of the R, G, B channels (centre, FWHM), nm
    channel_centre_nm: tuple[float, float, float] = (600.0, 530.0, 460.0)
    channel_fwhm_nm: tuple[float, float, float] = (90.0, 90.0, 80.0)
    #: electrical/optical crosstalk between neighbouring pixels: output channel
    #: i receives crosstalk[i][j] of channel j's signal (rows sum to about 1)
    crosstalk: tuple[tuple[float, float, float], ...] = (
        (0.94, 0.05, 0.01), (0.04, 0.92, 0.04), (0.01, 0.05, 0.94))
    full_well_e: float = 4500.0
    read_noise_e: float = 2.5
    bit_depth: int = 10
    #: DN per electron at unit analogue gain is (2**bit_depth - 1) / full_well_e
    analogue_gain: float = 1.0
    #: bits per channel of the stored RGB image: 8 as picamera2's BGR888 main
    #: stream gives (ordered [R, G, B]), or 16 (the ADC value shifted to the top bits)
    output_bits: int = 8
    shot_noise: bool = True
    bayer: bool = False
    psf_sigma_px: float = 0.7
    #: extra radial falloff on top of the cos^4 law: 1 + a2 r^2 + a4 r^4, r = 1 at the corner
    vignetting: tuple[float, float] = (-0.15, 0.0)
    #: light that reaches the scene from elsewhere, electrons per pixel (white surface)
    ambient_e: float = 0.0

    @property
    def max_dn(self) -> int:
        return 2**self.bit_depth - 1


@dataclass(frozen=True)
class RenderSettings:
    """Sampling of the renderer: sub-pixels and wavelengths per pixel."""

    supersample: int = 2
    wavelengths: int = 3


@dataclass(frozen=True)
class Rig:
    """A complete bi-prism rig."""

    name: str
    camera: CameraSpec
    prism: Prism
    leds: dict[str, Led]
    sensor: Sensor = field(default_factory=Sensor)
    render: RenderSettings = field(default_factory=RenderSettings)
    source: str | None = None

    def pinhole(self, width: int | None = None, height: int | None = None) -> PinholeCamera:
        return self.camera.pinhole(width, height)

    def to_dict(self) -> dict[str, Any]:
        """The rig as plain data, in the rig-file layout (round-trips through :meth:`from_dict`)."""
        cam = asdict(self.camera)
        if cam["principal_point_px"] is None:
            del cam["principal_point_px"]
        prism = {
            "material": self.prism.material, "angle_deg": self.prism.angle_deg,
            "leg_mm": self.prism.leg_mm, "length_mm": self.prism.length_mm,
            **asdict(self.prism.pose),
        }
        leds = {}
        for band, led in self.leds.items():
            d = asdict(led)
            if d["pin"] is None:
                del d["pin"]
            leds[band] = d
        return {"name": self.name, "camera": cam, "prism": prism, "leds": leds,
                "sensor": asdict(self.sensor), "render": asdict(self.render)}

    @classmethod
    def from_dict(cls, data: dict[str, Any], path: str | None = None) -> "Rig":
        """Build a rig from parsed TOML/JSON, reporting every problem at once."""
        p = _Parser(path)
        if not isinstance(data, dict):
            raise RigError(f"expected a table at top level, found {type(data).__name__}", path=path)
        p.unknown(data, {"name", "camera", "prism", "leds", "sensor", "render"}, "")
        name = p.get(data, "", "name", str, "unnamed-rig")

        cam_d = p.section(data, "camera")
        cam_defaults = CameraSpec()
        camera = CameraSpec(
            width=p.get(cam_d, "camera", "width", int, cam_defaults.width, positive=True),
            height=p.get(cam_d, "camera", "height", int, cam_defaults.height, positive=True),
            focal_length_mm=p.get(cam_d, "camera", "focal_length_mm", float, cam_defaults.focal_length_mm,
                                  positive=True),
            pixel_size_um=p.get(cam_d, "camera", "pixel_size_um", float, cam_defaults.pixel_size_um, positive=True),
            principal_point_px=p.vector(cam_d, "camera", "principal_point_px", 2, None),
            distortion=p.vector(cam_d, "camera", "distortion", 3, cam_defaults.distortion),
        )
        p.unknown(cam_d, {f for f in CameraSpec.__dataclass_fields__}, "camera")

        pr_d = p.section(data, "prism")
        pose_defaults = PrismPose()
        pose = PrismPose(**{
            k: p.get(pr_d, "prism", k, float, getattr(pose_defaults, k), positive=(k == "gap_mm"))
            for k in PrismPose.__dataclass_fields__
        })
        material = p.get(pr_d, "prism", "material", str, "N-BK7")
        if material not in SELLMEIER:
            p.error("prism", "material", f"unknown glass {material!r}; expected one of {sorted(SELLMEIER)}")
            material = "N-BK7"
        angle = p.get(pr_d, "prism", "angle_deg", float, 45.0, positive=True)
        if not 10.0 <= angle <= 60.0:
            p.error("prism", "angle_deg", f"expected a wedge angle between 10 and 60 degrees, found {angle}")
        prism = Prism(
            angle_deg=angle,
            leg_mm=p.get(pr_d, "prism", "leg_mm", float, 15.0, positive=True),
            length_mm=p.get(pr_d, "prism", "length_mm", float, 15.0, positive=True),
            material=material, pose=pose,
        )
        p.unknown(pr_d, {"material", "angle_deg", "leg_mm", "length_mm", *PrismPose.__dataclass_fields__}, "prism")

        leds_d = p.section(data, "leds")
        leds: dict[str, Led] = {}
        for band in BANDS:
            sec = f"leds.{band}"
            if band not in leds_d:
                p.error(sec, None, f"missing LED band {band!r}; a rig needs red, green and blue LEDs")
                continue
            ld = leds_d[band]
            if not isinstance(ld, dict):
                p.error(sec, None, f"expected a table, found {type(ld).__name__}")
                continue
            led_defaults = Led(0.0, 0.0)
            leds[band] = Led(
                centre_nm=p.get(ld, sec, "centre_nm", float, None, positive=True),
                fwhm_nm=p.get(ld, sec, "fwhm_nm", float, None, positive=True),
                position_mm=p.vector(ld, sec, "position_mm", 3, led_defaults.position_mm),
                signal_e_at_1m=p.get(ld, sec, "signal_e_at_1m", float, led_defaults.signal_e_at_1m, positive=True),
                pin=p.get(ld, sec, "pin", int, None),
            )
            p.unknown(ld, set(Led.__dataclass_fields__), sec)
        p.unknown(leds_d, set(BANDS), "leds")

        s_d = p.section(data, "sensor")
        sd = Sensor()
        crosstalk = s_d.get("crosstalk", sd.crosstalk)
        if not (isinstance(crosstalk, (list, tuple)) and len(crosstalk) == 3
                and all(isinstance(r, (list, tuple)) and len(r) == 3
                        and all(isinstance(x, (int, float)) and not isinstance(x, bool) and x >= 0 for x in r)
                        for r in crosstalk)):
            p.error("sensor", "crosstalk", f"expected a 3x3 matrix of non-negative numbers, found {crosstalk!r}")
            crosstalk = sd.crosstalk
        bit_depth = p.get(s_d, "sensor", "bit_depth", int, sd.bit_depth, positive=True)
        if not 8 <= bit_depth <= 16:
            p.error("sensor", "bit_depth", f"expected 8..16 bits, found {bit_depth}")
            bit_depth = sd.bit_depth
        output_bits = p.get(s_d, "sensor", "output_bits", int, sd.output_bits)
        if output_bits not in (8, 16):
            p.error("sensor", "output_bits", f"expected 8 or 16, found {output_bits}")
            output_bits = sd.output_bits
        sensor = Sensor(
            channel_centre_nm=p.vector(s_d, "sensor", "channel_centre_nm", 3, sd.channel_centre_nm),
            channel_fwhm_nm=p.vector(s_d, "sensor", "channel_fwhm_nm", 3, sd.channel_fwhm_nm),
            crosstalk=tuple(tuple(float(x) for x in r) for r in crosstalk),
            full_well_e=p.get(s_d, "sensor", "full_well_e", float, sd.full_well_e, positive=True),
            read_noise_e=p.get(s_d, "sensor", "read_noise_e", float, sd.read_noise_e, nonneg=True),
            bit_depth=bit_depth,
            analogue_gain=p.get(s_d, "sensor", "analogue_gain", float, sd.analogue_gain, positive=True),
            output_bits=output_bits,
            shot_noise=p.get(s_d, "sensor", "shot_noise", bool, sd.shot_noise),
            bayer=p.get(s_d, "sensor", "bayer", bool, sd.bayer),
            psf_sigma_px=p.get(s_d, "sensor", "psf_sigma_px", float, sd.psf_sigma_px, nonneg=True),
            vignetting=p.vector(s_d, "sensor", "vignetting", 2, sd.vignetting),
            ambient_e=p.get(s_d, "sensor", "ambient_e", float, sd.ambient_e, nonneg=True),
        )
        p.unknown(s_d, set(Sensor.__dataclass_fields__), "sensor")

        r_d = p.section(data, "render")
        rd = RenderSettings()
        render = RenderSettings(
            supersample=p.get(r_d, "render", "supersample", int, rd.supersample, positive=True),
            wavelengths=p.get(r_d, "render", "wavelengths", int, rd.wavelengths, positive=True),
        )
        p.unknown(r_d, set(RenderSettings.__dataclass_fields__), "render")
        p.raise_if_any()
        return cls(name=name, camera=camera, prism=prism, leds=leds, sensor=sensor,
                   render=render, source=path)


class _Parser:
    """Collects every problem in a rig file so that one error lists them all."""

    _TYPES = {int: "an integer", float: "a number", str: "a string", bool: "true or false"}

    def __init__(self, path: str | None):
        self.path = path
        self.problems: list[str] = []

    def error(self, section: str, key: str | None, message: str) -> None:
        where = f"[{section}]" if section else "top level"
        self.problems.append(f"{where} {key + ': ' if key else ''}{message}")

    def section(self, data: dict, name: str) -> dict:
        value = data.get(name, {})
        if not isinstance(value, dict):
            self.error(name, None, f"expected a table, found {type(value).__name__}")
            return {}
        return value

    def unknown(self, data: dict, known: set[str], section: str) -> None:
        for key in data:
            if key not in known:
                self.error(section, key, f"unknown key; valid keys are {', '.join(sorted(known))}")

    def get(self, data: dict, section: str, key: str, kind: type, default: Any,
            positive: bool = False, nonneg: bool = False) -> Any:
        if key not in data:
            if default is None and kind is not int:
                self.error(section, key, f"missing; expected {self._TYPES[kind]}")
                return 1.0
            return default
        value = data[key]
        ok = isinstance(value, kind) and not (kind is not bool and isinstance(value, bool))
        if kind is float and isinstance(value, int) and not isinstance(value, bool):
            value, ok = float(value), True
        if not ok:
            self.error(section, key, f"expected {self._TYPES[kind]}, found {value!r}")
            return default if default is not None else 1.0
        if kind in (int, float) and not math.isfinite(value):
            self.error(section, key, f"expected a finite number, found {value!r}")
            return default if default is not None else 1.0
        if positive and value <= 0:
            self.error(section, key, f"expected a positive number, found {value!r}")
        if nonneg and value < 0:
            self.error(section, key, f"expected zero or more, found {value!r}")
        return value

    def vector(self, data: dict, section: str, key: str, n: int, default: Any) -> Any:
        if key not in data:
            return default
        value = data[key]
        if not (isinstance(value, (list, tuple)) and len(value) == n and all(
                isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x) for x in value)):
            self.error(section, key, f"expected a list of {n} numbers, found {value!r}")
            return default
        return tuple(float(x) for x in value)

    def raise_if_any(self) -> None:
        if self.problems:
            lines = "\n  ".join(self.problems)
            raise RigError(
                f"{len(self.problems)} problem(s) in the rig file "
                f"(see prismdepth/data/rigs/default.toml for every valid key):\n  {lines}",
                path=self.path,
            )


def packaged_rigs() -> list[str]:
    """Names of the rig files shipped with the package."""
    folder = resources.files("prismdepth") / "data" / "rigs"
    return sorted(p.name[:-5] for p in folder.iterdir() if p.name.endswith(".toml"))


def load_rig(path_or_name: str | Path) -> Rig:
    """Load a rig from a ``.toml`` or ``.json`` file, or a packaged rig by name."""
    text_path = str(path_or_name)
    candidate = Path(text_path)
    if not candidate.exists() and "/" not in text_path and not candidate.suffix:
        res = resources.files("prismdepth") / "data" / "rigs" / f"{text_path}.toml"
        if not res.is_file():
            raise RigError(
                f"no rig file {text_path!r} and no packaged rig of that name; "
                f"packaged rigs: {', '.join(packaged_rigs())}"
            )
        text, source = res.read_text(), f"<packaged rig {text_path}>"
    else:
        try:
            text = candidate.read_text(encoding="utf-8")
        except UnicodeDecodeError:
            raise RigError("not a text file (not UTF-8); give a .toml or .json rig file", path=text_path) from None
        except OSError as exc:
            raise RigError(f"cannot read rig file: {exc.strerror}; give a .toml or .json rig file "
                           f"or a packaged rig name ({', '.join(packaged_rigs())})", path=text_path) from None
        source = text_path
    try:
        data = json.loads(text) if candidate.suffix == ".json" else tomllib.loads(text)
    except (ValueError, tomllib.TOMLDecodeError) as exc:
        raise RigError(f"not valid {'JSON' if candidate.suffix == '.json' else 'TOML'}: {exc}", path=source) from None
    return Rig.from_dict(data, path=source)


def led_wavelengths(led: Led, count: int) -> tuple[np.ndarray, np.ndarray]:
    """Wavelengths (nm) and equal weights sampling a Gaussian LED spectrum.

    The samples sit at the centres of ``count`` equal-probability slices of the
    spectrum, so the set reproduces the band's mean and spread with no random
    draws (the render stays deterministic).
    """
    from statistics import NormalDist

    sigma = led.fwhm_nm / (2.0 * math.sqrt(2.0 * math.log(2.0)))
    nd = NormalDist(led.centre_nm, sigma)
    lam = np.array([nd.inv_cdf((k + 0.5) / count) for k in range(count)]) if count > 1 else np.array([led.centre_nm])
    return lam, np.full(count, 1.0 / count)


def channel_response(sensor: Sensor, wavelength_nm: np.ndarray) -> np.ndarray:
    """Relative response (..., 3) of the R, G, B channels at ``wavelength_nm``, crosstalk included."""
    lam = np.asarray(wavelength_nm, dtype=np.float64)[..., None]
    centre = np.asarray(sensor.channel_centre_nm)
    sigma = np.asarray(sensor.channel_fwhm_nm) / (2.0 * math.sqrt(2.0 * math.log(2.0)))
    qe = np.exp(-0.5 * ((lam - centre) / sigma) ** 2)
    return qe @ np.asarray(sensor.crosstalk).T
