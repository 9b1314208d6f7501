"""The ``prismdepth`` command.

Subcommands::

    prismdepth design   --rig RIG [--z 600:1200:100] [--precision 0.1] [--plot FILE.png] [--json]
    prismdepth simulate calibration --rig RIG --z 600:1200:100 --out DIR [--frames N] [--size WxH]
    prismdepth simulate scene --rig RIG --scene SCENE --out DIR [--cycles N] [--size WxH]
    prismdepth calibrate --captures DIR --out calib_tables/NAME
    prismdepth calibrate --live --z 600:1200:100 [--frames N] [--yes] [--sim] [--config FILE]
    prismdepth depth    --tables DIR --captures DIR --out FILE.npz [--lookup dense|paper]
    prismdepth score    --depth FILE.npz --captures DIR   (against the simulator's ground truth)
    prismdepth render   --rig RIG --scene SCENE --band red --out FILE.png   (one frame, for a look)
    prismdepth run      [--config FILE] [--sim] [--connect EP] [--listen EP] [--duration S]   (the daemon)
    prismdepth config   default | check FILE
    prismdepth warm     [--config FILE] [--tables DIR]   (fill numba's cache, as install-pi.sh does)
    prismdepth echo     [--connect EP] [--listen EP] [--device NAME|*] [--duration S] [--count N] [--json]
    prismdepth snapshot --out depth.png [--connect EP] [--device NAME] [--size WxH] [--z-range MIN:MAX]
    prismdepth view     [--connect EP] [--device NAME|*] [--port 8765]   (Foxglove live view)
    prismdepth record   --out FILE.mcap [--connect EP] [--device NAME|*] [--duration S]   (MCAP, ros2 profile)

``RIG`` and ``SCENE`` are files (TOML or JSON) or the names of packaged ones
(``default``). Errors print one clear line and exit with status 2; set
``DEBUG=1`` to see the traceback.
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import traceback
from typing import Sequence

from .. import __version__
from ..errors import PrismDepthError
from ..formats.bands import BANDS

__all__ = ["main"]


#: The largest frame side --size takes, px: above any Pi camera's (the 64 MP sensors are 9152 wide); a typo
#: such as 164000x123200 would otherwise try to allocate hundreds of GiB before it fails.
MAX_SIZE_PX = 10_000


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(p) for p in text.lower().split("x"))
        if w <= 0 or h <= 0:
            raise ValueError
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT such as 820x616, found {text!r}") from None
    if max(w, h) > MAX_SIZE_PX:
        raise argparse.ArgumentTypeError(f"expected WIDTHxHEIGHT with sides of at most {MAX_SIZE_PX} px, "
                                         f"such as 1640x1232, found {text!r}")
    return w, h


def _seed(text: str) -> int:
    try:
        value = int(text)
    except ValueError:
        value = -1
    if value < 0:
        raise argparse.ArgumentTypeError(f"expected a whole number 0 or more, found {text!r}")
    return value


def _bands(text: str) -> list[str]:
    bands = [b.strip() for b in text.split(",") if b.strip()]
    bad = [b for b in bands if b not in BANDS]
    if bad or not bands or len(set(bands)) != len(bands):
        raise argparse.ArgumentTypeError(f"expected a comma-separated list of distinct bands from "
                                         f"{','.join(BANDS)}, found {text!r}")
    return bands


def _positive_float(text: str) -> float:
    try:
        value = float(text)
    except ValueError:
        raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
    if not (value > 0 and value < float("inf")):
        raise argparse.ArgumentTypeError(f"expected a positive, finite number, got {text!r}")
    return value


def _z_list(text: str) -> list[float]:
    from ..sim.simulate import parse_z_list

    try:
        return parse_z_list(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


def _add_zenoh_options(p: argparse.ArgumentParser, *, daemon: bool) -> None:
    """The Zenoh options, defined once: for ``run`` (``daemon``), or for the subscribers echo and snapshot.

    ``run`` lays them over the config's [zenoh] section, so an option not given
    is None there (the config's value stands). The subscribers have no config
    file: they also take the mode, scouting and key prefix.
    """
    if daemon:
        p.add_argument("--zenoh-config", help="Zenoh JSON5 config file (overrides [zenoh] config_file)")
    else:
        p.add_argument("--zenoh-config", metavar="FILE", help="Zenoh JSON5 config file (default: Zenoh's defaults)")
        p.add_argument("--mode", choices=("peer", "client", "router"),
                       help="Zenoh mode (default: the file's, or peer)")
    p.add_argument("--connect", action="append", metavar="ENDPOINT",
                   help="Zenoh endpoint to connect to" + ("" if daemon else ", e.g. tcp/192.168.1.10:7447")
                   + " (repeatable)")
    p.add_argument("--listen", action="append", metavar="ENDPOINT", help="Zenoh endpoint to listen on (repeatable)")
    if not daemon:
        p.add_argument("--no-multicast-scouting", action="store_true",
                       help="find peers only through --connect/--listen (tests, busy networks)")
        p.add_argument("--prefix", default="prismdepth", help="key prefix (default: %(default)s)")


def _parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="prismdepth", description=__doc__.split("\n\n")[0])
    parser.add_argument("--version", action="version", version=f"prismdepth {__version__}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    d = sub.add_parser("design", help="print the design figures of a rig")
    d.add_argument("--rig", default="default", help="rig file or packaged rig name (default: %(default)s)")
    # A string default: argparse converts it only when `design` runs, so building the parser
    # (every command, echo's start-up included) does not import the simulator and numba.
    d.add_argument("--z", type=_z_list, default="600:1200:100", help="distances, mm (default 600:1200:100)")
    d.add_argument("--precision", type=_positive_float, default=0.1,
                   help="matching precision Delta d, px (default 0.1)")
    d.add_argument("--size", type=_size, help="image size WxH (default: the rig's)")
    d.add_argument("--plot", metavar="FILE.png", help="also draw the binocular region and disparity curves")
    d.add_argument("--json", action="store_true", help="print the figures as JSON")

    s = sub.add_parser("simulate", help="render capture sets with the built-in simulated rig")
    ssub = s.add_subparsers(dest="what", required=True, metavar="WHAT")
    common = argparse.ArgumentParser(add_help=False)
    common.add_argument("--rig", default="default", help="rig file or packaged rig name (default: %(default)s)")
    common.add_argument("--out", required=True, help="capture set directory to write")
    common.add_argument("--size", type=_size, help="render size WxH, same aspect as the rig (default: the rig's)")
    common.add_argument("--seed", type=_seed, default=0, help="noise seed (default 0): same seed, same bytes")
    common.add_argument("--overwrite", action="store_true", help="replace an existing capture set at --out")
    common.add_argument("--reuse", action="store_true",
                        help="keep a set at --out simulated from the same rig, request and seed (else render it)")
    sc = ssub.add_parser("calibration", parents=[common], help="the dot board at known distances, each band")
    sc.add_argument("--z", type=_z_list, help="distances, mm: START:STOP:STEP or Z1,Z2,... (unless --poses)")
    sc.add_argument("--poses", help="tilted/shifted board poses instead of --z, for virtual-stereo calibration: "
                    "'standard' (12 poses) or a JSON file holding a list of {z_mm, offset_mm, tilt_deg}")
    sc.add_argument("--bands", type=_bands, default="red,green,blue", help="bands to render (default red,green,blue)")
    sc.add_argument("--frames", type=int, default=1, help="frames per (distance, band) (default 1)")
    sc.add_argument("--truth", action="store_true", help="also save per-pixel ground truth (large)")
    ss = ssub.add_parser("scene", parents=[common], help="R/G/B cycles of a scene")
    ss.add_argument("--scene", default="default", help="scene file or packaged scene name (default: %(default)s)")
    ss.add_argument("--cycles", type=int, default=1, help="R/G/B cycles to render (default 1)")
    ss.add_argument("--no-truth", action="store_true", help="do not save per-pixel ground truth")

    c = sub.add_parser("calibrate", help="build look-up tables from a calibration capture set")
    c.add_argument("--captures", help="calibration capture set (prismdepth.capture/1); with --live, "
                   "where to save the one captured (default: beside --out, named by the date)")
    c.add_argument("--out", help="table directory to write, e.g. calib_tables/NAME "
                   "(with --live, default: the config's [tables] dir)")
    c.add_argument("--live", action="store_true",
                   help="capture the board with the camera and LEDs now, one distance at a time, then calibrate")
    c.add_argument("--z", type=_z_list, help="--live: board distances, mm (e.g. 600:1200:100)")
    c.add_argument("--frames", type=int, default=3, help="--live: frames per band and distance (default 3)")
    c.add_argument("--yes", action="store_true",
                   help="--live: do not wait for Enter (the sim rig moves its own board)")
    c.add_argument("--sim", action="store_true", help="--live: the built-in sim rig, its camera and mock pins")
    c.add_argument("--config", help="--live: daemon config for the camera and LEDs (default: packaged)")
    c.add_argument("--grid-step", type=float, default=4.0, help="pixel grid step of the dense tables (default 4)")
    c.add_argument("--disp-step", type=float, default=0.1, help="disparity step of the depth table, px (default 0.1)")
    c.add_argument("--no-plots", action="store_true", help="write report.json only")
    c.add_argument("--overwrite", action="store_true",
                   help="replace the table set already at --out (it is kept until the new one has passed its checks)")
    c.add_argument("--focal-px", type=_positive_float,
                   help="the lens's focal length, px, if far from the default guess (0.83 x image width): it sets "
                        "the largest dot size detection accepts")
    c.add_argument("--method", default="model-free",
                   help="model-free (default; also the tables angle-per-pixel uses) or virtual-stereo, or the "
                        "exact method --correct fits for (see prismdepth.baselines.methods.METHODS)")
    c.add_argument("--posed", help="virtual-stereo: a capture set of the board at tilted poses (simulate --poses)")
    c.add_argument("--correct", metavar="MODEL.json",
                   help="also fit paper 001's error model of --method on these calibration frames and write it")

    dp = sub.add_parser("depth", help="3-D points from the R/G/B cycles of a scene capture set")
    dp.add_argument("--tables", required=True, help="table directory written by prismdepth calibrate")
    dp.add_argument("--captures", required=True, help="scene capture set (frames with seq)")
    dp.add_argument("--out", required=True, help="output .npz, or .ply for a binary PLY cloud of every cycle "
                    "(x, y, z, sigma in mm, n_bands, seq; formats: daemon/docs/formats.md)")
    dp.add_argument("--lookup", choices=("dense", "paper"), default="dense",
                    help="dense table (default) or the paper's 8-sample lookup in C_P")
    dp.add_argument("--method", help="depth method (default model-free-LOOKUP): virtual-stereo-sgbm[+prefilter]"
                    "[+wls], angle-per-pixel[-circular], model-free-dense, model-free-paper")
    dp.add_argument("--correct", metavar="MODEL.json", help="apply an error model fitted by calibrate --correct")
    dp.add_argument("--nearest", action="store_true",
                    help="also print the nearest object of each cycle (centroid, extent, points) as JSON")

    sc = sub.add_parser("score", help="compare a depth file with a simulated scene's ground truth")
    sc.add_argument("--depth", required=True, help="depth .npz written by prismdepth depth")
    sc.add_argument("--captures", required=True, help="the simulated scene capture set it came from")

    rn = sub.add_parser("run", help="the depth daemon: LEDs, camera, matching, Zenoh (runs until stopped)")
    rn.add_argument("--config", help="daemon config file (TOML; default: the packaged defaults)")
    rn.add_argument("--sim", action="store_true",
                    help="run against the built-in sim rig: sim camera, mock pins, calib_tables/sim-default")
    _add_zenoh_options(rn, daemon=True)
    rn.add_argument("--device", help="device name in the Zenoh keys (overrides [device] name)")
    rn.add_argument("--tables", help="table directory (overrides [tables] dir)")
    rn.add_argument("--duration", type=_positive_float, metavar="SECONDS", help="stop cleanly after this long")
    rn.add_argument("--log-level", default="INFO", choices=("DEBUG", "INFO", "WARNING", "ERROR"))

    cf = sub.add_parser("config", help="the daemon's config: print the commented default, or check a file")
    cfsub = cf.add_subparsers(dest="what", required=True, metavar="WHAT")
    cfsub.add_parser("default", help="print the packaged default config (every key, commented)")
    cfc = cfsub.add_parser("check", help="validate a config file and print the effective config as JSON")
    cfc.add_argument("file")

    w = sub.add_parser("warm", help="compile the daemon's kernels into numba's cache (install time), and time it")
    w.add_argument("--config", help="daemon config file whose [depth] settings to warm (default: the packaged one)")
    w.add_argument("--tables", help="any table set of the rig's frame size (default: the config's [tables] dir)")

    r = sub.add_parser("render", help="render one band frame to a PNG, for a look")
    r.add_argument("--rig", default="default")
    r.add_argument("--scene", default="default", help="scene file, packaged scene name, or board:Z_MM")
    r.add_argument("--band", choices=BANDS, default="green")
    r.add_argument("--size", type=_size)
    r.add_argument("--seed", type=_seed, default=0)
    r.add_argument("--out", required=True, help="PNG file to write")

    # echo and snapshot: Zenoh subscribers of a running daemon (prismdepth.runtime.outlet)
    zc = argparse.ArgumentParser(add_help=False)
    _add_zenoh_options(zc, daemon=False)
    ec = sub.add_parser("echo", parents=[zc], help="print the points (and status) a daemon publishes")
    ec.add_argument("--device", default="*", help="device name, or * for every device (default)")
    ec.add_argument("--duration", type=_positive_float, metavar="SECONDS", help="stop after this long")
    ec.add_argument("--count", type=int, metavar="N", help="stop after N points messages (exit 1 if fewer came)")
    ec.add_argument("--json", action="store_true", help="one JSON object per line instead of text")
    ec.add_argument("--no-status", action="store_true", help="points only")
    sn = sub.add_parser("snapshot", parents=[zc], help="draw the next fused points message to a PNG")
    sn.add_argument("--out", required=True, help="PNG file to write")
    sn.add_argument("--device", default="*", help="device name, or * for the first that publishes (default)")
    sn.add_argument("--size", type=_size, help="full frame size WxH (default: from the daemon's info)")
    sn.add_argument("--z-range", metavar="MIN:MAX", help="depth of the colour scale's ends, mm "
                    "(default: the tables' calibrated range)")
    sn.add_argument("--timeout", type=_positive_float, default=5.0, help="seconds to wait for points (default 5)")
    rc = sub.add_parser("record", parents=[zc], help="record a daemon's points and status as MCAP (ros2 profile)")
    rc.add_argument("--out", required=True, help="MCAP file to write (FILE.mcap)")
    rc.add_argument("--device", default="*", help="device name, or * for every device (default)")
    rc.add_argument("--duration", type=_positive_float, metavar="SECONDS", help="stop after this long (else Ctrl-C)")
    rc.add_argument("--frame-id", default="prismdepth_optical_frame",
                    help="header.frame_id of the clouds (default: %(default)s, as [ros2] frame_id)")
    vw = sub.add_parser("view", parents=[zc], help="serve a daemon's points and status to Foxglove (WebSocket)")
    vw.add_argument("--device", default="*", help="device name, or * for every device (default)")
    vw.add_argument("--port", type=int, default=8765, help="WebSocket port (default %(default)s; 0: any free one)")
    vw.add_argument("--host", default="127.0.0.1",
                    help="address to serve on (default %(default)s; 0.0.0.0 for other hosts)")
    vw.add_argument("--duration", type=_positive_float, metavar="SECONDS", help="stop after this long (else Ctrl-C)")
    vw.add_argument("--frame-id", default="prismdepth_optical_frame", help="frame of the clouds (default: %(default)s)")
    return parser


def _cmd_design(args: argparse.Namespace) -> int:
    from ..optics.design import design_report, format_report, plot_report
    from ..optics.rig import load_rig

    rig = load_rig(args.rig)
    w, h = args.size or (None, None)
    report = design_report(rig, args.z, args.precision, width=w, height=h)
    if args.json:
        print(json.dumps(report.to_dict(), indent=2))
    else:
        print(format_report(report))
    if args.plot:
        plot_report(report, args.plot)
        print(f"wrote {args.plot}", file=sys.stderr)
    return 0


def _cmd_simulate(args: argparse.Namespace) -> int:
    from ..optics.rig import load_rig
    from ..sim.scene import load_scene
    from ..sim.simulate import simulate_calibration, simulate_scene

    rig = load_rig(args.rig)
    w, h = args.size or (None, None)
    if args.what == "calibration":
        if args.frames < 1:
            raise PrismDepthError(f"--frames: expected 1 or more, found {args.frames}")
        from ..sim.simulate import parse_poses

        try:
            poses = parse_poses(args.poses) if args.poses else None
        except ValueError as exc:
            raise PrismDepthError(f"--poses: {exc}") from None
        if not poses and not args.z:
            raise PrismDepthError("simulate calibration needs --z START:STOP:STEP (or --poses standard)")
        cs = simulate_calibration(rig, args.z or [], args.out, frames=args.frames, width=w, height=h, seed=args.seed,
                                  truth=args.truth, overwrite=args.overwrite or args.reuse, reuse=args.reuse,
                                  poses=poses, bands=args.bands)
    else:
        if args.cycles < 1:
            raise PrismDepthError(f"--cycles: expected 1 or more, found {args.cycles}")
        cs = simulate_scene(rig, load_scene(args.scene), args.out, cycles=args.cycles, width=w, height=h,
                            seed=args.seed, truth=not args.no_truth, overwrite=args.overwrite or args.reuse,
                            reuse=args.reuse)
    print(f"wrote {len(cs.frames)} frames ({cs.width}x{cs.height}) to {args.out}")
    return 0


def _cmd_calibrate(args: argparse.Namespace) -> int:
    from ..calib.run import format_loo, run_calibration

    if args.live:
        from ..calib.live import SimRigHooks, run_live

        return run_live(args, sim=SimRigHooks(open_camera=_sim_live_camera, focal_px=_sim_focal_px))
    if not args.captures or not args.out:
        raise PrismDepthError("calibrate needs --captures DIR and --out DIR (or --live to capture the board now)")
    if args.method != "model-free":
        from ..baselines.methods import calibrate_method

        print(calibrate_method(args.method, args.captures, args.out, posed=args.posed, correct=args.correct,
                               grid_step_px=args.grid_step, disp_step_px=args.disp_step,
                               overwrite=args.overwrite, focal_px_hint=args.focal_px))
        return 0
    tables, report = run_calibration(args.captures, args.out, grid_step_px=args.grid_step,
                                     disp_step_px=args.disp_step, plots=not args.no_plots,
                                     overwrite=args.overwrite, focal_px_hint=args.focal_px)
    print(format_loo(report["leave_one_distance_out"]))
    print(f"wrote tables {args.out} (id {tables.table_id}, bands {', '.join(tables.bands)}) "
          f"and report.json{' with ' + ', '.join(report['plots']) if report['plots'] else ''} "
          f"in {report['elapsed_s']:.0f} s")
    if args.correct:
        from ..baselines.methods import fit_and_save_correction

        print(fit_and_save_correction("model-free-dense", tables, args.captures, args.correct))
    return 0


def _cmd_depth(args: argparse.Namespace) -> int:
    from ..baselines.methods import depth_capture_set

    if args.nearest and str(args.out).lower().endswith(".ply"):
        raise PrismDepthError(f"--nearest reads the depth file back as .npz, found --out {args.out}; write "
                              "FILE.npz for --nearest, or leave --nearest out for the PLY")
    summary = depth_capture_set(args.method or f"model-free-{args.lookup}", args.tables, args.captures, args.out,
                                correct=args.correct)
    per_band = f", per band {summary['per_band']}" if summary.get("per_band") else ""
    print(f"wrote {summary['points']} points from {summary['cycles']} cycle(s) to {args.out} "
          f"({summary['method']}{', corrected' if summary['corrected'] else ''}{per_band})")
    _warn_unused_frames(summary)
    if args.nearest:
        from ..baselines.methods import nearest_per_cycle

        for row in nearest_per_cycle(args.out):
            print(json.dumps(row))
    return 0


def _warn_unused_frames(summary: dict) -> None:
    """Say on stderr what the depth file leaves out: extra frames of a band in a cycle, cycles short of a band."""
    if summary.get("ignored_frames"):
        print(f"note: {summary['ignored_frames']} frame(s) not used: a cycle (seq) held more than one frame of a "
              f"band, and only the first listed in capture.json was", file=sys.stderr)
    incomplete = summary.get("incomplete") or {}
    if incomplete:
        shown = ", ".join(f"seq {s} without {'/'.join(b)}" for s, b in list(incomplete.items())[:5])
        more = f" and {len(incomplete) - 5} more" if len(incomplete) > 5 else ""
        print(f"note: {len(incomplete)} cycle(s) fused from fewer bands than the set holds ({shown}{more}); "
              f"check the frames' band labels in capture.json", file=sys.stderr)


def _cmd_score(args: argparse.Namespace) -> int:
    from ..sim.score import format_scores, score_depth

    print(format_scores(score_depth(args.depth, args.captures)))
    return 0


def _cmd_render(args: argparse.Namespace) -> int:
    import cv2

    from ..formats.capture import DEFAULT_TARGET
    from ..optics.rig import load_rig
    from ..sim.render import render_band
    from ..sim.scene import calibration_scene, load_scene

    if not args.out.lower().endswith(".png"):
        raise PrismDepthError(f"--out {args.out}: expected a file name ending in .png (frames are stored as PNG)")
    rig = load_rig(args.rig)
    if args.scene.startswith("board:"):
        try:
            z_mm = _z_list(args.scene[6:])
        except argparse.ArgumentTypeError as exc:
            raise PrismDepthError(f"--scene {args.scene}: {exc}; board:Z_MM takes one distance, such as board:900") \
                from None
        if len(z_mm) != 1:
            raise PrismDepthError(f"--scene {args.scene}: board:Z_MM takes one distance, such as board:900")
        scene = calibration_scene(DEFAULT_TARGET, z_mm[0])
    else:
        scene = load_scene(args.scene)
    w, h = args.size or (None, None)
    frame = render_band(rig, scene, args.band, width=w, height=h, seed=args.seed)
    try:
        written = cv2.imwrite(args.out, frame.image[:, :, ::-1])
    except cv2.error:
        written = False
    if not written:
        raise PrismDepthError(f"{args.out}: could not write the PNG; does its folder exist and is it writable?")
    print(f"wrote {args.out}")
    return 0


def _cmd_run(args: argparse.Namespace) -> int:
    import faulthandler
    import logging

    from ..runtime.daemon import run
    from ..runtime.wiring import CAMERA_BACKENDS

    # When systemd's watchdog kills a hung daemon (SIGABRT), every thread's stack goes to the journal.
    faulthandler.enable()
    logging.basicConfig(level=args.log_level, format="%(levelname)s %(name)s: %(message)s")
    overrides = {"zenoh__config_file": args.zenoh_config, "zenoh__connect": args.connect,
                 "zenoh__listen": args.listen, "device__name": args.device, "tables__dir": args.tables}
    return run(args.config, overrides=overrides, duration_s=args.duration, sim=args.sim,
               camera_backends={**CAMERA_BACKENDS, "sim": _sim_camera})


# The simulator's camera, handed to the daemon and the live calibration (which never import the simulator);
# imported only when a config asks for it, so a Pi's daemon does not load the renderer.
def _sim_camera(cfg, leds):
    from ..sim.camera import open_sim_camera

    return open_sim_camera(cfg, leds)


def _sim_live_camera(cfg, leds, target, z_mm: float):
    from ..sim.camera import open_sim_camera
    from ..sim.scene import calibration_scene

    return open_sim_camera(cfg, leds, scene=calibration_scene(target, z_mm))


def _sim_focal_px(cfg) -> float:
    from ..sim.camera import sim_focal_px

    return sim_focal_px(cfg)


def _cmd_config(args: argparse.Namespace) -> int:
    from ..runtime.config import config_to_dict, default_config_text, load_config

    if args.what == "default":
        sys.stdout.write(default_config_text())
        return 0
    print(json.dumps(config_to_dict(load_config(args.file)), indent=2))
    return 0


def _cmd_warm(args: argparse.Namespace) -> int:
    from ..formats.tables import load_tables
    from ..runtime.config import load_config
    from ..runtime.daemon import warm_kernels

    cfg = load_config(args.config)
    tables = load_tables(args.tables or cfg.tables.dir)
    _, _, took_s = warm_kernels(cfg, tables)
    # The cache directory is known only now: the package keys it by its sources when imported (_numbacache).
    print(f"warmed the kernels for {', '.join(tables.bands)} at {tables.width}x{tables.height} in {took_s:.1f} s; "
          f"numba cache: {os.environ.get('NUMBA_CACHE_DIR', '(numba default)')}")
    return 0


def _zenoh_settings(args: argparse.Namespace):
    from pathlib import Path

    from ..runtime.outlet import ZenohSettings

    return ZenohSettings(config_file=Path(args.zenoh_config) if args.zenoh_config else None, mode=args.mode,
                         connect=args.connect or [], listen=args.listen or [], prefix=args.prefix,
                         multicast_scouting=False if args.no_multicast_scouting else None)


def _cmd_echo(args: argparse.Namespace) -> int:
    from .echo import echo

    return echo(_zenoh_settings(args), device=args.device, duration_s=args.duration, count=args.count,
                as_json=args.json, status=not args.no_status)


def _cmd_snapshot(args: argparse.Namespace) -> int:
    from .snapshot import snapshot

    z_range = None
    if args.z_range:
        try:
            z_range = tuple(float(p) for p in args.z_range.split(":"))
            if len(z_range) != 2 or not z_range[1] > z_range[0]:
                raise ValueError
        except ValueError:
            raise PrismDepthError(f"--z-range: expected MIN:MAX in mm with MIN < MAX, such as 600:1200, "
                                  f"found {args.z_range!r}") from None
    r = snapshot(_zenoh_settings(args), args.out, device=args.device, size=args.size, z_range_mm=z_range,
                 timeout_s=args.timeout)
    zr = f"z {r['z_range_mm'][0]:.0f}..{r['z_range_mm'][1]:.0f} mm" if r["z_range_mm"] else "z: the points' range"
    print(f"wrote {r['out']}: {r['count']} points of seq {r['seq']} from {r['key']} "
          f"(frame {r['frame'][0]}x{r['frame'][1]}, {zr})")
    return 0


def _cmd_record(args: argparse.Namespace) -> int:
    from .record import record

    record(_zenoh_settings(args), args.out, device=args.device, duration_s=args.duration, frame_id=args.frame_id)
    return 0


def _cmd_view(args: argparse.Namespace) -> int:
    from .view import view

    view(_zenoh_settings(args), device=args.device, port=args.port, host=args.host, frame_id=args.frame_id,
         duration_s=args.duration)
    return 0


def main(argv: Sequence[str] | None = None) -> int:
    """Run the ``prismdepth`` command; returns the exit status."""
    args = _parser().parse_args(argv)
    handlers = {"design": _cmd_design, "simulate": _cmd_simulate, "render": _cmd_render,
                "calibrate": _cmd_calibrate, "depth": _cmd_depth, "score": _cmd_score,
                "run": _cmd_run, "config": _cmd_config, "warm": _cmd_warm, "echo": _cmd_echo,
                "snapshot": _cmd_snapshot, "record": _cmd_record, "view": _cmd_view}
    try:
        return handlers[args.command](args)
    except (PrismDepthError, RuntimeError) as exc:
        if os.environ.get("DEBUG"):
            traceback.print_exc()
        print(f"prismdepth {args.command}: error: {exc}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"prismdepth {args.command}: interrupted; nothing half-written was left behind", file=sys.stderr)
        return 130
