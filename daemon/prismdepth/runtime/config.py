"""The daemon's configuration: one TOML file, strict, with every key documented.

``prismdepth run --config FILE`` reads it. The packaged default,
``prismdepth/data/daemon.toml`` (``prismdepth config default`` prints it), is
commented and lists every key with its default; a test keeps file and schema
in step. Parsing is pure (:func:`parse_config`) and strict like the rig file:
an unknown key, a wrong type or a bad value is reported with file, section and
key, and every problem in the file at once. Command-line flags override the
file (:func:`apply_overrides`).

The schema is the dataclasses below: each field's ``metadata`` carries its
check (``choices``, ``min``, ``max``) so that the parser, the defaults and
the documentation cannot drift apart.
"""

from __future__ import annotations

import dataclasses
import math
import re
import sys
import types
import typing
from dataclasses import dataclass, field, fields
from importlib import resources
from pathlib import Path
from typing import Any

from ..depth.params import MAX_REFINE_RADIUS_PX, DepthParams
from ..errors import ConfigError
from ..formats.bands import BANDS

if sys.version_info >= (3, 11):
    import tomllib
else:  # pragma: no cover
    import tomli as tomllib

__all__ = ["DaemonConfig", "load_config", "parse_config", "apply_overrides", "default_config_text",
           "config_to_dict", "sim_overrides"]



def _key(default, *, choices=None, min=None, max=None):
    return field(default=default, metadata={"choices": choices, "min": min, "max": max})


def _list_key(default):
    # A list's items are checked by _check_list (by key), not by metadata.
    return field(default_factory=lambda: list(default))


@dataclass(frozen=True)
class DeviceSection:
    name: str = _key("prismdepth")  # the Zenoh key segment: keys are <prefix>/<name>/...


@dataclass(frozen=True)
class CameraSection:
    backend: str = _key("picamera2", choices=("picamera2", "sim", "replay"))
    width: int = _key(1640, min=64, max=4656)
    height: int = _key(1232, min=48, max=3496)
    exposure_us: int = _key(8000, min=10, max=1_000_000)
    analogue_gain: float = _key(2.0, min=1.0, max=16.0)
    colour_gains: list = _list_key([1.0, 1.0])
    frame_duration_us: int = _key(33333, min=1000, max=10_000_000)
    readout_us: int = _key(23300, min=0, max=1_000_000)  # camera.IMX219_1232P_READOUT_US
    camera_num: int = _key(0, min=0, max=7)
    buffer_count: int = _key(4, min=2, max=16)


@dataclass(frozen=True)
class SimSection:
    rig: str = _key("default")
    scene: str = _key("default")
    seed: int = _key(0, min=0)
    noise: bool = _key(True)
    cache_dir: str = _key("")


@dataclass(frozen=True)
class ReplaySection:
    captures: str = _key("")
    fps: float = _key(30.0, min=0.0, max=1000.0)
    loop: bool = _key(True)


@dataclass(frozen=True)
class LedsSection:
    pin_factory: str = _key("default", choices=("default", "mock", "lgpio", "rpigpio", "pigpio", "native"))
    pwm: bool = _key(False)
    active_high: bool = _key(True)
    pins: dict = field(default_factory=lambda: {"red": 17, "green": 27, "blue": 22}, metadata={"bands": True})
    brightness: dict = field(default_factory=lambda: {b: 1.0 for b in BANDS}, metadata={"bands": True})


@dataclass(frozen=True)
class SyncSection:
    order: list = _list_key(list(BANDS))
    guard_us: int = _key(500, min=0, max=100_000)
    image_check: bool = _key(True)


@dataclass(frozen=True)
class TablesSection:
    dir: str = _key("/var/lib/prismdepth/tables")


@dataclass(frozen=True)
class PipelineSection:
    workers: int = _key(0, min=0, max=16)  # 0: daemon.pipeline_workers picks one per usable CPU, at most 4
    frame_threads: int = _key(0, min=0, max=16)  # 0: 2 while the other workers are idle, else 1
    fuse_threads: int = _key(0, min=0, max=16)  # 0: 2 while the other workers are idle, else 1
    cpu_wakeup_latency_us: int = _key(0, min=-1, max=1_000_000)  # PM QoS request held while running; -1: none
    queue_frames: int = _key(3, min=1, max=256)
    queue_take: str = _key("newest", choices=("oldest", "newest"))
    max_cycle_ms: float = _key(200.0, min=1.0, max=10_000.0)
    publish_bands: bool = _key(False)
    publish_nearest: bool = _key(False)
    nearest_band_mm: float = _key(150.0, min=1.0, max=10_000.0)
    skip_without_subscribers: bool = _key(True)
    image_interval_s: float = _key(0.0, min=0.0, max=3600.0)  # 0: no band images on image/<band>


@dataclass(frozen=True)
class DepthSection:
    # The names and defaults are DepthParams' (prismdepth.depth.params): one definition of each.
    cell_px: int = _key(DepthParams.cell_px, min=2, max=64)
    min_score: float = _key(DepthParams.min_score, min=0.0)
    min_bands: int = _key(DepthParams.min_bands, min=1, max=3)
    lr_check: bool = _key(DepthParams.lr_check)
    patch_radius_px: int = _key(DepthParams.patch_radius_px, min=2, max=15)
    refine_radius_px: int = _key(DepthParams.refine_radius_px, min=1, max=MAX_REFINE_RADIUS_PX)
    illumination_block_px: int = _key(DepthParams.illumination_block_px, choices=(0, 2, 4, 8, 16, 32, 64, 128, 256))
    min_zncc: float = _key(DepthParams.min_zncc, min=0.0, max=1.0)
    max_disparity_sigma_px: float = _key(DepthParams.max_disparity_sigma_px, min=0.0, max=100.0)  # 0: fuse every point
    edge_guard: bool = _key(DepthParams.edge_guard)
    edge_tol_rel: float = _key(DepthParams.edge_tol_rel, min=0.01, max=1.0)

    def params(self) -> DepthParams:
        """The :class:`~prismdepth.depth.params.DepthParams` of this section (the rest at their defaults)."""
        return DepthParams(**{f.name: getattr(self, f.name) for f in fields(self)})


@dataclass(frozen=True)
class ZenohSection:
    config_file: str = _key("")
    # "" and None (an absent key) leave mode and scouting to config_file, else to Zenoh's defaults
    # (peer, multicast scouting on): only keys that were given override a standard Zenoh file.
    mode: str = _key("", choices=("", "peer", "client", "router"))
    connect: list = _list_key([])
    listen: list = _list_key([])
    prefix: str = _key("prismdepth")
    multicast_scouting: bool | None = _key(None)


@dataclass(frozen=True)
class Ros2Section:
    enabled: bool = _key(False)
    domain_id: int = _key(-1, min=-1, max=232)  # -1: $ROS_DOMAIN_ID when set, else 0 (runtime.ros2.domain_id)
    frame_id: str = _key("prismdepth_optical_frame")


@dataclass(frozen=True)
class StatusSection:
    interval_s: float = _key(1.0, min=0.05, max=3600.0)


@dataclass(frozen=True)
class DaemonConfig:
    device: DeviceSection = field(default_factory=DeviceSection)
    camera: CameraSection = field(default_factory=CameraSection)
    sim: SimSection = field(default_factory=SimSection)
    replay: ReplaySection = field(default_factory=ReplaySection)
    leds: LedsSection = field(default_factory=LedsSection)
    sync: SyncSection = field(default_factory=SyncSection)
    tables: TablesSection = field(default_factory=TablesSection)
    pipeline: PipelineSection = field(default_factory=PipelineSection)
    depth: DepthSection = field(default_factory=DepthSection)
    zenoh: ZenohSection = field(default_factory=ZenohSection)
    ros2: Ros2Section = field(default_factory=Ros2Section)
    status: StatusSection = field(default_factory=StatusSection)
    source: str | None = field(default=None, compare=False)


_TYPE_NAMES = {bool: "true or false", int: "an integer", float: "a number", str: "a string",
               list: "a list", dict: "a table"}


def _field_type(cls, name: str) -> type:
    hint = typing.get_type_hints(cls)[name]
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if typing.get_origin(hint) in (typing.Union, types.UnionType) and len(args) == 1:
        hint = args[0]  # `bool | None`: None means "not set" (an absent key; TOML has no null)
    return typing.get_origin(hint) or hint


def _check_value(kind: type, value: Any, meta: dict) -> tuple[Any, str | None]:
    """(converted value, problem or None) for one scalar key."""
    if kind is float and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    is_bool = isinstance(value, bool)  # bool is an int to isinstance: keep true/false out of numbers
    if (kind is bool) != is_bool or not isinstance(value, kind):
        return value, f"expected {_TYPE_NAMES.get(kind, kind.__name__)}, found {value!r}"
    if kind is float and not math.isfinite(value):
        # TOML has nan and inf, and every range check is false for NaN: it would pass them all.
        return value, f"expected a finite number, found {value!r}"
    choices = meta.get("choices")
    if choices and value not in choices:
        return value, f"expected one of {', '.join(map(repr, choices))}, found {value!r}"
    lo, hi = meta.get("min"), meta.get("max")
    if lo is not None and value < lo or hi is not None and value > hi:
        rng = f"{lo}..{hi}" if lo is not None and hi is not None else (f">= {lo}" if lo is not None else f"<= {hi}")
        return value, f"expected a value in {rng}, found {value!r}"
    return value, None


def parse_config(data: dict[str, Any], path: str | None = None) -> DaemonConfig:
    """A :class:`DaemonConfig` from parsed TOML; raises :class:`ConfigError` listing every problem."""
    problems: list[str] = []
    where_file = path or "<config>"
    sections = {}
    known_sections = {f.name: f for f in fields(DaemonConfig) if f.name != "source"}
    for name in data:
        if name not in known_sections:
            problems.append(f"{where_file}: [{name}]: unknown section; expected one of {', '.join(known_sections)}")
    for name, sec_field in known_sections.items():
        cls = sec_field.default_factory
        raw = data.get(name, {})
        if not isinstance(raw, dict):
            problems.append(f"{where_file}: [{name}]: expected a table, found {raw!r}")
            raw = {}
        defaults = cls()
        values = {}
        known_keys = {f.name: f for f in fields(cls)}
        for key in raw:
            if key not in known_keys:
                problems.append(f"{where_file}: [{name}] {key}: unknown key; expected one of {', '.join(known_keys)}")
        for key, f in known_keys.items():
            if key not in raw:
                continue
            value = raw[key]
            kind = _field_type(cls, key)
            meta = dict(f.metadata)
            if value is None and f.default is None:
                continue  # an unset optional key (apply_overrides passes the effective config through)
            if meta.get("bands"):
                merged, band_problems = _check_band_map(key, value, getattr(defaults, key))
                problems += [f"{where_file}: [{name}.{key}] {p}" for p in band_problems]
                values[key] = merged
                continue
            value, problem = _check_value(kind, value, meta)
            if problem is None and kind is list:
                problem = _check_list(name, key, value, getattr(defaults, key), meta)
            if problem:
                problems.append(f"{where_file}: [{name}] {key}: {problem}")
            else:
                values[key] = value
        sections[name] = dataclasses.replace(defaults, **values)
    cfg = DaemonConfig(**sections, source=path)
    problems += _cross_checks(cfg, where_file)
    if problems:
        raise ConfigError(f"{len(problems)} problem(s) in the daemon config:\n  " + "\n  ".join(problems)
                          + "\n(`prismdepth config default` prints a commented config with every key)")
    return cfg


def _check_band_map(key: str, value: Any, default: dict) -> tuple[dict, list[str]]:
    """A per-band table: ``pins`` (GPIO numbers or gpiozero pin names) or ``brightness`` (0..1)."""
    if not isinstance(value, dict):
        return default, [f"expected a table with keys red, green, blue; found {value!r}"]
    merged, problems = dict(default), []
    for band, v in value.items():
        if band not in BANDS:
            problems.append(f"{band}: unknown band; expected red, green or blue")
        elif key == "pins" and not (isinstance(v, str) and v
                                    or isinstance(v, int) and not isinstance(v, bool) and v >= 0):
            problems.append(f"{band}: expected a GPIO number (BCM) or a pin name like \"GPIO17\", found {v!r}")
        elif key == "brightness" and not (isinstance(v, (int, float)) and not isinstance(v, bool) and 0 < v <= 1):
            problems.append(f"{band}: expected a brightness in (0, 1], found {v!r}")
        else:
            merged[band] = float(v) if key == "brightness" else v
    return merged, problems


def _check_list(section: str, key: str, value: list, default: list, meta: dict) -> str | None:
    if key == "colour_gains":
        if len(value) != 2 or not all(isinstance(x, (int, float)) and not isinstance(x, bool) and 0 < x < math.inf
                                      for x in value):
            return f"expected two positive numbers [red_gain, blue_gain], both finite, found {value!r}"
    elif key == "order":
        # Types first: sorted() of mixed or unhashable items would raise instead of reporting.
        if (not value or not all(isinstance(v, str) for v in value) or len(set(value)) != len(value)
                or any(v not in BANDS for v in value)):
            return f"expected each of red, green, blue at most once, such as [\"red\", \"green\", \"blue\"], " \
                   f"found {value!r}"
    elif key in ("connect", "listen") and value:
        # The check the session makes before opening (imported only when there are endpoints: zenoh is heavy),
        # so that `config check` refuses what start-up would, with the file, section and key.
        from .outlet import ENDPOINT

        bad = [v for v in value if not isinstance(v, str) or not ENDPOINT.fullmatch(v)]
        if bad:
            return f"expected Zenoh endpoints <protocol>/<address> like \"tcp/127.0.0.1:7447\", found {bad!r}"
    return None


#: A tf2 frame id the daemon accepts: ROS name tokens joined by '/', no leading or trailing '/'.
_FRAME_ID = re.compile(r"[A-Za-z_][A-Za-z0-9_]*(/[A-Za-z_][A-Za-z0-9_]*)*")


#: Characters a Zenoh key-expression chunk may not hold (wildcards, separators, ...).
_KEY_FORBIDDEN = set("/*$?#") | {" "}


def _cross_checks(cfg: DaemonConfig, where: str) -> list[str]:
    problems = []
    cam = cfg.camera
    if cam.exposure_us + cam.readout_us + cfg.sync.guard_us * 2 > cam.frame_duration_us:
        problems.append(
            f"{where}: [camera] exposure_us + readout_us + 2 * [sync] guard_us = "
            f"{cam.exposure_us + cam.readout_us + 2 * cfg.sync.guard_us} us leaves no gap between frames "
            f"of {cam.frame_duration_us} us to switch the LEDs in; shorten the exposure or lengthen frame_duration_us")
    if cam.backend == "replay" and not cfg.replay.captures:
        problems.append(f"{where}: [replay] captures: the replay backend needs a capture set directory")
    for sec, key, val in (("device", "name", cfg.device.name), ("zenoh", "prefix", cfg.zenoh.prefix)):
        bad = sorted(set(val) & _KEY_FORBIDDEN)
        if not val or (bad and not (key == "prefix" and bad == ["/"] and "//" not in val and val.strip("/") == val)):
            problems.append(f"{where}: [{sec}] {key}: expected a non-empty Zenoh key segment without "
                            f"{' '.join(sorted(_KEY_FORBIDDEN - {' '}))} or spaces, found {val!r}")
    pins = list(cfg.leds.pins.values())
    if len(set(map(str, pins))) != len(pins):
        problems.append(f"{where}: [leds.pins]: each band needs its own pin, found {cfg.leds.pins}")
    if cfg.ros2.enabled:
        from .ros2 import ros_name_problem

        problem = ros_name_problem("[device] name", cfg.device.name)
        if problem:
            problems.append(f"{where}: {problem}; rename the device or set [ros2] enabled = false")
    # tf2 refuses frame ids with a leading slash (and RViz shows nothing for them).
    if not _FRAME_ID.fullmatch(cfg.ros2.frame_id):
        problems.append(f"{where}: [ros2] frame_id: expected a tf frame name of letters, digits, '_' and inner "
                        f"'/', not starting with '/', such as \"prismdepth_optical_frame\", "
                        f"found {cfg.ros2.frame_id!r}")
    if cfg.depth.min_bands > len(cfg.sync.order):
        problems.append(f"{where}: [depth] min_bands = {cfg.depth.min_bands} but [sync] order cycles only "
                        f"{len(cfg.sync.order)} band(s)")
    return problems


def default_config_text() -> str:
    """The packaged, commented default config (what ``prismdepth config default`` prints)."""
    return resources.files("prismdepth").joinpath("data/daemon.toml").read_text(encoding="utf-8")


def load_config(path: str | Path | None) -> DaemonConfig:
    """Read and validate a config file; ``None`` gives the packaged defaults."""
    if path is None:
        return parse_config(tomllib.loads(default_config_text()), "<packaged default>")
    p = Path(path)
    try:
        text = p.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise ConfigError("no such config file; `prismdepth config default > FILE` writes a commented one",
                          path=str(p)) from None
    except UnicodeDecodeError as e:
        raise ConfigError(f"not UTF-8 text (byte {e.start}: {e.reason}); TOML files are UTF-8: save it as such",
                          path=str(p)) from None
    except OSError as e:
        what = "it is a directory" if p.is_dir() else e.strerror
        raise ConfigError(f"cannot read the config file ({what}); expected a TOML file such as "
                          f"`prismdepth config default > FILE` writes", path=str(p)) from None
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise ConfigError(f"not valid TOML: {e}", path=str(p)) from None
    return parse_config(data, str(p))


def apply_overrides(cfg: DaemonConfig, **overrides: Any) -> DaemonConfig:
    """Command-line flags over the file: ``section__key=value``; None leaves a key as it is.

    Values go through the same checks as the file's, so ``--device ''`` fails
    as clearly as ``name = ""`` would.
    """
    data = config_to_dict(cfg)
    for k, v in overrides.items():
        if v is None:
            continue
        section, key = k.split("__")
        data.setdefault(section, {})[key] = v
    return parse_config(data, (cfg.source or "<config>") + " + command line")


def config_to_dict(cfg: DaemonConfig) -> dict[str, Any]:
    """The effective config as plain data (for the ``info`` queryable)."""
    d = dataclasses.asdict(cfg)
    d.pop("source", None)
    return d


def sim_overrides(sim_tables: str) -> dict[str, Any]:
    """What ``prismdepth run --sim`` changes: sim camera, mock pins, the shipped sim tables."""
    return {"camera__backend": "sim", "leds__pin_factory": "mock", "tables__dir": sim_tables}
