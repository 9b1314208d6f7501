"""The daemon config: packaged default in step with the schema, strict parsing, overrides."""

from __future__ import annotations

import dataclasses
import subprocess
import sys
import pytest

from prismdepth.config import (DaemonConfig, apply_overrides, config_to_dict, default_config_text, load_config,
                               parse_config, tomllib)
from prismdepth.errors import ConfigError


def test_packaged_default_lists_every_key_with_the_schema_default():
    data = tomllib.loads(default_config_text())
    schema = config_to_dict(DaemonConfig())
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
    ("leds", "brightness", {"red": 1.5}, "brightness in (0, 1]"),
    ("leds", "pins", {"uv": 5}, "unknown band"),
    ("device", "name", "bot/1", "Zenoh key segment"),
    ("pipeline", "workers", True, "expected an integer, found True"),
    ("camera", "backend", "replay", "the replay backend needs a capture set"),
    ("depth", "edge_tol_rel", 0.0, "expected a value in 0.01..1"),
])
def test_bad_values(section, key, value, needle):
    with pytest.raises(ConfigError, match=None) as err:
        parse_config({section: {key: value}}, "x.toml")
    assert needle in str(err.value)


def test_depth_section_reaches_the_depth_params():
    from prismdepth.daemon import depth_params

    cfg = parse_config({"depth": {"cell_px": 6, "edge_guard": False, "edge_tol_rel": 0.2, "lr_check": False}})
    p = depth_params(cfg)
    assert (p.cell_px, p.edge_guard, p.edge_tol_rel, p.lr_check) == (6, False, 0.2, False)
    assert depth_params(load_config(None)).edge_guard is True  # on by default, as offline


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
    out = subprocess.run([sys.executable, "-m", "prismdepth.cli", "config", "default"], capture_output=True,
                         text=True, check=True).stdout
    path = tmp_path / "c.toml"
    path.write_text(out)
    ok = subprocess.run([sys.executable, "-m", "prismdepth.cli", "config", "check", str(path)],
                        capture_output=True, text=True)
    assert ok.returncode == 0 and '"backend": "picamera2"' in ok.stdout
    path.write_text(out.replace('backend = "picamera2"', 'backend = "webcam"'))
    bad = subprocess.run([sys.executable, "-m", "prismdepth.cli", "config", "check", str(path)],
                         capture_output=True, text=True)
    assert bad.returncode == 2 and "[camera] backend" in bad.stderr and "webcam" in bad.stderr
