"""The daemon config: packaged default in step with the schema, strict parsing, overrides."""

from __future__ import annotations

import dataclasses
import subprocess
import sys

import pytest

from prismdepth.depth.params import DepthParams
from prismdepth.errors import ConfigError, ZenohError
from prismdepth.runtime.config import (
    DaemonConfig,
    apply_overrides,
    config_to_dict,
    default_config_text,
    load_config,
    parse_config,
    tomllib,
)


def test_packaged_default_lists_every_key_with_the_schema_default():
    text = default_config_text()
    data = tomllib.loads(text)
    schema = config_to_dict(DaemonConfig())
    # TOML has no null: a key whose default is "not set" (None) is listed commented out.
    unset = {(sec, key) for sec, keys in schema.items() for key, v in keys.items() if v is None}
    for sec, key in unset:
        assert f"\n# {key} = " in text.split(f"[{sec}]")[1].split("\n[")[0], f"[{sec}] {key} is not listed"
        del schema[sec][key]
    assert data == schema, "data/daemon.toml and the schema in config.py disagree"


def test_packaged_default_documents_every_key_with_a_comment():
    lines = default_config_text().splitlines()
    for i, line in enumerate(lines):
        if "=" in line and not line.lstrip().startswith("#"):
            above = [ln for ln in lines[max(0, i - 12):i]]
            # Each key, or the block of keys it belongs to, has a comment above it within its section.
            assert any(ln.lstrip().startswith("#") for ln in above), f"no comment near {line!r}"


def test_every_problem_is_reported_at_once_with_section_and_key(tmp_path):
    path = tmp_path / "bad.toml"
    path.write_text("""
[camera]
backend = "usb"
exposure_us = "long"
widht = 640

[leds.pins]
red = 17
green = 17

[zenoh]
connect = ["127.0.0.1"]

[nonsense]
""")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    msg = str(err.value)
    for needle in ("[camera] backend: expected one of 'picamera2', 'sim', 'replay', found 'usb'",
                   "[camera] exposure_us: expected an integer, found 'long'",
                   "[camera] widht: unknown key",
                   "[leds.pins]: each band needs its own pin",
                   "[zenoh] connect: expected Zenoh endpoints",
                   "[nonsense]: unknown section"):
        assert needle in msg
    assert msg.count(str(path)) >= 6
    assert "6 problem(s)" in msg


def test_a_frame_too_short_for_exposure_and_readout_is_refused():
    with pytest.raises(ConfigError, match="leaves no gap between frames"):
        parse_config({"camera": {"exposure_us": 20000, "readout_us": 18000, "frame_duration_us": 33333}})


@pytest.mark.parametrize("section,key,value,needle", [
    ("camera", "width", 10, "expected a value in 64..4656"),
    ("camera", "colour_gains", [1.0], "two positive numbers"),
    ("sync", "order", ["red", "red"], "each of red, green, blue at most once"),
    # Regression: sorted()/set() of these raised a bare TypeError ("'<' not supported", "unhashable
    # type: 'list'") with no file, section or key.
    ("sync", "order", ["red", 1], "x.toml: [sync] order: expected each of red, green, blue at most once"),
    ("sync", "order", [["red"]], "x.toml: [sync] order: expected each of red, green, blue at most once"),
    ("zenoh", "mode", "pear", "expected one of '', 'peer', 'client', 'router'"),
    ("zenoh", "multicast_scouting", "off", "[zenoh] multicast_scouting: expected true or false, found 'off'"),
    ("leds", "brightness", {"red": 1.5}, "brightness in (0, 1]"),
    ("leds", "pins", {"uv": 5}, "unknown band"),
    ("device", "name", "bot/1", "Zenoh key segment"),
    ("pipeline", "workers", True, "expected an integer, found True"),
    ("camera", "backend", "replay", "the replay backend needs a capture set"),
    ("depth", "edge_tol_rel", 0.0, "expected a value in 0.01..1"),
    ("depth", "patch_radius_px", 1, "[depth] patch_radius_px: expected a value in 2..15"),
    ("depth", "refine_radius_px", 16, "[depth] refine_radius_px: expected a value in 1..15"),
    ("depth", "illumination_block_px", 12, "[depth] illumination_block_px: expected one of 0, 2, 4"),
    ("depth", "min_zncc", 1.5, "[depth] min_zncc: expected a value in 0.0..1.0, found 1.5"),
    ("depth", "max_disparity_sigma_px", -0.1, "[depth] max_disparity_sigma_px"),
])
def test_bad_values(section, key, value, needle):
    with pytest.raises(ConfigError, match=None) as err:
        parse_config({section: {key: value}}, "x.toml")
    assert needle in str(err.value)


def test_depth_section_reaches_the_depth_params():
    from prismdepth.runtime.wiring import depth_params

    cfg = parse_config({"depth": {"cell_px": 6, "edge_guard": False, "edge_tol_rel": 0.2, "lr_check": False}})
    p = depth_params(cfg)
    assert (p.cell_px, p.edge_guard, p.edge_tol_rel, p.lr_check) == (6, False, 0.2, False)
    assert depth_params(load_config(None)).edge_guard is True  # on by default, as offline


def test_default_depth_section_gives_the_offline_defaults():
    # The daemon and `prismdepth depth` / the benchmarks must match points the same way unless told otherwise.
    from prismdepth.runtime.wiring import depth_params

    assert depth_params(load_config(None)) == DepthParams()
    assert depth_params(parse_config({})) == DepthParams()


def test_default_pipeline_section_gives_the_pipeline_defaults():
    # Pipeline() built without the config (tests, benchmarks, embedding) must run as the daemon does
    # by default: a default changed in one place only would make every such measurement a different setup.
    import inspect

    from prismdepth.runtime.pipeline import Pipeline

    cfg = load_config(None).pipeline
    defaults = {name: p.default for name, p in inspect.signature(Pipeline).parameters.items()}
    # Not the same meaning: workers 0 is the daemon's "one per usable CPU", which it resolves before
    # Pipeline sees a count; nearest_band_mm reaches Pipeline only with publish_nearest on (None: off).
    shared = [f.name for f in dataclasses.fields(cfg) if f.name in defaults and f.name not in
              ("workers", "nearest_band_mm")]
    assert {"frame_threads", "fuse_threads", "queue_frames", "queue_take", "publish_bands"} <= set(shared)
    assert {k: getattr(cfg, k) for k in shared} == {k: defaults[k] for k in shared}
    assert defaults["max_cycle_ns"] == int(cfg.max_cycle_ms * 1e6)

def test_workers_0_means_one_per_usable_cpu_at_most_4(monkeypatch):
    import os

    from prismdepth.runtime.host import MAX_AUTO_WORKERS, pipeline_workers

    assert load_config(None).pipeline.workers == 0  # the packaged default: automatic
    assert pipeline_workers(3) == 3  # a number given is taken as it is
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {0, 1})
    assert pipeline_workers(0) == 2
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: set(range(64)))
    assert pipeline_workers(0) == MAX_AUTO_WORKERS == 4
    monkeypatch.setattr(os, "sched_getaffinity", lambda pid: {5})
    assert pipeline_workers(0) == 1
    with pytest.raises(ConfigError, match=r"\[pipeline\] workers: expected a value in 0..16, found -1"):
        parse_config({"pipeline": {"workers": -1}}, "x.toml")


def test_every_depth_key_is_a_depth_param_of_the_same_name_and_default():
    # One name and one default per setting: [depth] keys are DepthParams fields, their defaults DepthParams'.
    from prismdepth.runtime.config import DepthSection
    from prismdepth.runtime.wiring import depth_params

    section = {f.name: f.default for f in dataclasses.fields(DepthSection)}
    params = {f.name: f.default for f in dataclasses.fields(DepthParams)}
    assert section and set(section) <= set(params)
    assert {k: params[k] for k in section} == section
    p = depth_params(parse_config({"depth": {"patch_radius_px": 4, "min_zncc": 0.7, "max_disparity_sigma_px": 0.25,
                                             "refine_radius_px": 9, "illumination_block_px": 0}}))
    assert (p.patch_radius_px, p.min_zncc, p.max_disparity_sigma_px) == (4, 0.7, 0.25)
    assert (p.refine_radius_px, p.illumination_block_px) == (9, 0)
    assert p.margin_px == DepthParams().margin_px  # what the config does not name keeps its default


def test_overrides_go_through_the_same_checks():
    cfg = load_config(None)
    cfg2 = apply_overrides(cfg, zenoh__connect=["tcp/127.0.0.1:7447"], device__name="bot1", tables__dir=None)
    assert cfg2.zenoh.connect == ["tcp/127.0.0.1:7447"] and cfg2.device.name == "bot1"
    assert cfg2.tables == cfg.tables
    with pytest.raises(ConfigError, match="command line"):
        apply_overrides(cfg, device__name="")


def test_partial_file_keeps_defaults_and_band_tables_merge(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('[leds.pins]\nred = "GPIO5"\n[camera]\nanalogue_gain = 4\n')
    cfg = load_config(path)
    assert cfg.leds.pins == {"red": "GPIO5", "green": 27, "blue": 22}
    assert cfg.camera.analogue_gain == 4.0 and isinstance(cfg.camera.analogue_gain, float)
    assert dataclasses.replace(cfg, leds=DaemonConfig().leds, camera=DaemonConfig().camera) == DaemonConfig()


def test_cli_config_check_and_default(tmp_path):
    out = subprocess.run([sys.executable, "-m", "prismdepth", "config", "default"], capture_output=True,
                         text=True, check=True).stdout
    path = tmp_path / "c.toml"
    path.write_text(out)
    ok = subprocess.run([sys.executable, "-m", "prismdepth", "config", "check", str(path)],
                        capture_output=True, text=True)
    assert ok.returncode == 0 and '"backend": "picamera2"' in ok.stdout
    path.write_text(out.replace('backend = "picamera2"', 'backend = "webcam"'))
    bad = subprocess.run([sys.executable, "-m", "prismdepth", "config", "check", str(path)],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "[camera] backend" in bad.stderr and "webcam" in bad.stderr


def test_a_bad_order_is_reported_with_the_other_problems(tmp_path):
    path = tmp_path / "c.toml"
    path.write_text('[sync]\norder = ["red", ["green"]]\n[camera]\nwidth = 1\n')
    with pytest.raises(ConfigError) as err:
        load_config(path)
    msg = str(err.value)
    assert "2 problem(s)" in msg and f"{path}: [sync] order: expected each of red, green, blue" in msg
    assert "[camera] width" in msg


def test_zenoh_mode_and_scouting_are_unset_unless_given():
    # Regression: mode "peer" and multicast_scouting true were defaults, always passed as overrides, so
    # a Zenoh JSON5 file could never set either. Now they override only where the config gives them.
    cfg = load_config(None)
    assert cfg.zenoh.mode == "" and cfg.zenoh.multicast_scouting is None
    cfg = parse_config({"zenoh": {"mode": "client", "multicast_scouting": False}})
    assert (cfg.zenoh.mode, cfg.zenoh.multicast_scouting) == ("client", False)
    # An override keeps both as they are (None passes through the effective config).
    again = apply_overrides(cfg, zenoh__connect=["tcp/127.0.0.1:7447"])
    assert (again.zenoh.mode, again.zenoh.multicast_scouting) == ("client", False)
    assert apply_overrides(load_config(None), device__name="b").zenoh.multicast_scouting is None


def test_nan_and_infinity_are_refused_with_the_other_problems(tmp_path):
    # Regression: TOML has nan and inf, and every range check is false for NaN, so `interval_s = nan`,
    # `max_cycle_ms = nan` or `min_score = inf` (no upper bound) passed `config check` and broke the
    # daemon later (int(nan) at start-up, a status loop or a fuser that never fires).
    path = tmp_path / "c.toml"
    path.write_text("[status]\ninterval_s = nan\n[pipeline]\nmax_cycle_ms = nan\n[depth]\nmin_score = inf\n"
                    "[replay]\nfps = -nan\n[camera]\ncolour_gains = [inf, 1.0]\n")
    with pytest.raises(ConfigError) as err:
        load_config(path)
    msg = str(err.value)
    assert "5 problem(s)" in msg, msg
    for needle in ("[status] interval_s: expected a finite number, found nan",
                   "[pipeline] max_cycle_ms: expected a finite number, found nan",
                   "[depth] min_score: expected a finite number, found inf",
                   "[replay] fps: expected a finite number, found nan",
                   "[camera] colour_gains: expected two positive numbers [red_gain, blue_gain], both finite"):
        assert f"{path}: {needle}" in msg, msg
    # The command line goes through the same check.
    with pytest.raises(ConfigError, match=r"command line: \[status\] interval_s: expected a finite number"):
        apply_overrides(load_config(None), status__interval_s=float("nan"))


@pytest.mark.parametrize("endpoint", ["tcp/127.0.0.1 7447", "TCP/127.0.0.1:7447", "/127.0.0.1:7447", "tcp/"])
def test_endpoints_the_session_would_refuse_are_refused_by_the_config_check(endpoint):
    # Regression: the config only asked for a "/", so these passed `config check` and start-up then
    # stopped with "--connect '...': expected a Zenoh endpoint" (a flag the user never gave, and no file,
    # section or key). Now both use zenoh_io.ENDPOINT.
    from prismdepth.runtime.wiring import zenoh_settings
    from prismdepth.runtime.outlet import ZenohSettings, zenoh_config

    with pytest.raises(ZenohError, match="expected a Zenoh endpoint <protocol>/<address>"):
        zenoh_config(ZenohSettings(connect=[endpoint]))  # what start-up would say
    for key in ("connect", "listen"):
        with pytest.raises(ConfigError, match=rf"x.toml: \[zenoh\] {key}: expected Zenoh endpoints "
                                              r"<protocol>/<address>"):
            parse_config({"zenoh": {key: ["tcp/127.0.0.1:7447", endpoint]}}, "x.toml")
    with pytest.raises(ConfigError, match=r"command line: \[zenoh\] connect: expected Zenoh endpoints"):
        apply_overrides(load_config(None), zenoh__connect=[endpoint])
    good = parse_config({"zenoh": {"connect": ["tcp/127.0.0.1:7447", "udp/[::1]:7447", "tcp/host:1#iface=lo"]}})
    zenoh_config(zenoh_settings(good))  # what the config accepts, the session accepts


def test_a_config_file_that_is_not_utf8_is_a_config_error(tmp_path):
    # A UnicodeDecodeError (a ValueError, not a ConfigError) escaped load_config: a traceback at start,
    # and on SIGHUP the end of a running daemon.
    path = tmp_path / "latin1.toml"
    path.write_bytes(b"# caf\xe9\n[device]\nname = \"x\"\n")
    with pytest.raises(ConfigError, match=r"latin1.toml: not UTF-8 text \(byte 5: invalid continuation byte\); "
                                          r"TOML files are UTF-8"):
        load_config(path)
