"""What the daemon builds from its config: the camera, the depth parameters, the Zenoh settings, the checks first.

The daemon (:mod:`prismdepth.runtime.daemon`) opens its parts through these,
and checks with :func:`check_config_fits` what would fail only once the
hardware is open, before touching anything. The camera backends it knows are
the Pi's and replay (:data:`CAMERA_BACKENDS`); the simulated camera belongs to
the simulator and is handed in by the command line.
"""

from __future__ import annotations

import os
from collections.abc import Callable, Mapping
from pathlib import Path
from typing import Any

from ..depth.params import DepthParams
from ..errors import CameraError, ConfigError
from ..formats.tables import Tables
from .camera import Camera, Picamera2Camera
from .config import DaemonConfig
from .replay import ReplayCamera

__all__ = ["CAMERA_BACKENDS", "CameraOpener", "open_daemon_camera", "open_picamera2", "open_replay", "depth_params",
           "tables_info", "zenoh_settings", "check_config_fits", "sim_tables_dir"]


def sim_tables_dir() -> Path:
    """The shipped sim tables (``calib_tables/sim-default`` of the checkout, or $PRISMDEPTH_SIM_TABLES)."""
    env = os.environ.get("PRISMDEPTH_SIM_TABLES")
    if env:
        return Path(env)
    return Path(__file__).resolve().parents[3] / "calib_tables" / "sim-default"


def depth_params(cfg: DaemonConfig) -> DepthParams:
    """The depth parameters of ``[depth]`` (same names, same defaults: :meth:`DepthSection.params`)."""
    return cfg.depth.params()


def tables_info(tables: Tables) -> dict[str, Any]:
    """What the ``info`` queryable and the status say about the table set."""
    meta = tables.meta
    return {
        "id": tables.table_id,
        "dir": str(tables.root),
        "tables_json_sha256": meta.get("_sha256"),  # hashed by load_tables while validating
        "format": meta.get("format"),
        "created": meta.get("created"),
        "image": meta.get("image"),
        "bands": meta.get("bands"),
        "z_mm": meta.get("z_mm"),
        "source": meta.get("source"),
    }


def open_picamera2(cfg: DaemonConfig, leds) -> Camera:
    """``[camera] backend = "picamera2"``: the Pi's camera, set up from ``[camera]``."""
    cam = cfg.camera
    return Picamera2Camera(width=cam.width, height=cam.height, exposure_us=cam.exposure_us,
                           analogue_gain=cam.analogue_gain, colour_gains=tuple(cam.colour_gains),
                           frame_duration_us=cam.frame_duration_us, readout_us=cam.readout_us,
                           camera_num=cam.camera_num, buffer_count=cam.buffer_count)


def open_replay(cfg: DaemonConfig, leds) -> Camera:
    """``[camera] backend = "replay"``: the capture set of ``[replay]`` played as a camera."""
    r = cfg.replay
    return ReplayCamera(Path(r.captures), fps=r.fps or None, loop=r.loop)


#: ``open(cfg, leds) -> Camera`` for a ``[camera] backend``.
CameraOpener = Callable[[DaemonConfig, Any], Camera]


#: The backends the daemon opens by itself. The simulated camera belongs to the simulator
#: (:func:`prismdepth.sim.camera.open_sim_camera`): the command line adds it
#: (``camera_backends``), so that the daemon's modules never import the simulator.
CAMERA_BACKENDS: dict[str, CameraOpener] = {"picamera2": open_picamera2, "replay": open_replay}


def open_daemon_camera(cfg: DaemonConfig, leds, backends: Mapping[str, CameraOpener] | None = None) -> Camera:
    """The camera ``[camera] backend`` names, opened by its entry in ``backends`` (default :data:`CAMERA_BACKENDS`)."""
    backends = CAMERA_BACKENDS if backends is None else backends
    opener = backends.get(cfg.camera.backend)
    if opener is None:
        hint = (" the simulated camera comes with the simulator: run the daemon with `prismdepth run` (the command "
                "line adds it), or pass camera_backends={..., \"sim\": prismdepth.sim.camera.open_sim_camera}"
                if cfg.camera.backend == "sim" else "")
        raise CameraError(f"[camera] backend = {cfg.camera.backend!r}: expected one of {', '.join(sorted(backends))};"
                          f"{hint}")
    return opener(cfg, leds)


def zenoh_settings(cfg: DaemonConfig):
    """The :class:`~prismdepth.runtime.outlet.ZenohSettings` of ``[zenoh]``, ``[pipeline]`` and ``[ros2]``.

    ``mode = ""`` and an absent ``multicast_scouting`` are left to the Zenoh
    config file (or Zenoh's defaults): only keys that were given override it.
    """
    from .outlet import ZenohSettings
    from .ros2 import Ros2Settings, domain_id

    z = cfg.zenoh
    r = cfg.ros2
    # The domain is read from the environment here, so that a bad $ROS_DOMAIN_ID stops a start or a reload
    # (check_config_fits) with the variable's name, before anything is opened.
    ros2 = Ros2Settings(domain_id=domain_id(r.domain_id), device=cfg.device.name,
                        frame_id=r.frame_id) if r.enabled else None
    return ZenohSettings(config_file=Path(z.config_file) if z.config_file else None, mode=z.mode or None,
                         connect=list(z.connect), listen=list(z.listen), prefix=z.prefix, device=cfg.device.name,
                         publish_bands=cfg.pipeline.publish_bands,
                         skip_without_subscribers=cfg.pipeline.skip_without_subscribers,
                         multicast_scouting=z.multicast_scouting, publish_nearest=cfg.pipeline.publish_nearest,
                         ros2=ros2, publish_images=cfg.pipeline.image_interval_s > 0)


def check_config_fits(cfg: DaemonConfig, tables: Tables) -> None:
    """What would fail only once the hardware is opened, checked without opening anything.

    The configured frame size against the tables (a replay's own size, from its
    ``capture.json``), the ``[sync] order`` bands against the tables' bands, and
    the Zenoh config (the JSON5 file parsed, no session opened). A reload runs
    this before it tears the running pipeline down.

    Raises
    ------
    TablesError, ConfigError, ZenohError, CameraError
    """
    from .outlet import zenoh_config

    if cfg.camera.backend == "replay":
        from ..errors import CameraError, CaptureError
        from ..formats.capture import read_capture_set

        try:
            cs = read_capture_set(cfg.replay.captures)
        except CaptureError as exc:
            raise CameraError(f"cannot replay {cfg.replay.captures}: {exc}") from None
        tables.check_frame_size(cs.width, cs.height, f"the replay set {cfg.replay.captures}")
    else:
        tables.check_frame_size(cfg.camera.width, cfg.camera.height, "the [camera] width x height")
    missing = [b for b in cfg.sync.order if b not in tables.bands]
    if missing:
        raise ConfigError(f"[sync] order cycles {', '.join(missing)} but the tables in {tables.root} hold only "
                          f"{', '.join(tables.bands)}; remove {', '.join(missing)} from [sync] order or "
                          "calibrate with every band", path=cfg.source)
    zenoh_config(zenoh_settings(cfg))
