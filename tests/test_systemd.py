"""The unit file and the Pi installer, checked with the real tools as subprocesses.

``systemd-analyze`` rates and verifies systemd/prismdepth.service exactly as it
is in the tree; scripts/install-pi.sh runs for real into a temp root (where it
places files and only shows the steps that would change the machine) and in
--dry-run. Nothing here touches the machine's own systemd, users or /etc.
"""

from __future__ import annotations

import functools
import json
import os
import re
import shutil
import subprocess
import sys
import sysconfig
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
UNIT = REPO / "systemd" / "prismdepth.service"
RULES = REPO / "systemd" / "60-prismdepth.rules"
INSTALLER = REPO / "scripts" / "install-pi.sh"
SYSTEMD_ANALYZE = shutil.which("systemd-analyze")
needs_analyze = pytest.mark.skipif(
    SYSTEMD_ANALYZE is None, reason="systemd-analyze is not installed (apt-get install systemd)"
)
MAX_EXPOSURE = 2.5
# The devices the daemon must still reach under DevicePolicy=closed, as
# systemd lists them after resolving the unit (/proc/devices group names).
CAMERA_AND_GPIO = ("char-video4linux:rw", "char-media:rw", "char-dma_heap:rw", "char-gpiochip:rw")
#: and, write only, the CPU wake-up latency request ([pipeline] cpu_wakeup_latency_us)
PM_QOS = ("/dev/cpu_dma_latency:w",)


def unit_directives(text: str) -> list[tuple[str, str, str]]:
    """(section, key, value) for every assignment, in order; keys may repeat, as in systemd."""
    out, section = [], ""
    for raw in text.splitlines():
        line = raw.strip()
        if not line or line[0] in "#;":
            continue
        if line.startswith("["):
            section = line.strip("[]")
            continue
        key, _, value = line.partition("=")
        out.append((section, key.strip(), value.strip()))
    return out


def values(key: str, section: str = "Service") -> list[str]:
    return [v for s, k, v in unit_directives(UNIT.read_text()) if s == section and k == key]


def analyze(*args: str, cwd: Path | None = None) -> subprocess.CompletedProcess:
    return subprocess.run(
        [SYSTEMD_ANALYZE, "--no-pager", *args], capture_output=True, text=True, timeout=120, cwd=cwd
    )


def exposure(unit_path: Path) -> float:
    proc = analyze("security", "--offline=true", str(unit_path))
    # systemd 252 prints "→ Overall exposure level for NAME: 1.5 OK 🙂".
    match = re.search(r"Overall exposure level for \S+: (\d+(?:\.\d+)?)", proc.stdout + proc.stderr)
    assert match, f"no exposure level in systemd-analyze's output:\n{proc.stdout}\n{proc.stderr}"
    return float(match.group(1))


# -- the unit -------------------------------------------------------------------------


@needs_analyze
def test_security_exposure_is_at_most_2_5():
    score = exposure(UNIT)
    print(f"systemd-analyze security --offline=true {UNIT.name}: {score}")
    assert score <= MAX_EXPOSURE


@needs_analyze
def test_exposure_parser_rates_a_bare_unit_as_exposed(tmp_path):
    # The same parse on a unit with no hardening: proves the number read above
    # is the score, not something that happens to be small.
    bare = tmp_path / "bare.service"
    bare.write_text("[Service]\nExecStart=/bin/true\n")
    assert exposure(bare) > 9.0


@needs_analyze
def test_device_policy_still_reaches_camera_and_gpio():
    proc = analyze("security", "--offline=true", "--json=short", str(UNIT))
    assert proc.returncode == 0, proc.stderr
    rows = {row["name"]: row for row in json.loads(proc.stdout)}
    # systemd's own reading of DevicePolicy=closed + DeviceAllow=.
    device_acl = rows["DeviceAllow="]["description"]
    for allowance in CAMERA_AND_GPIO + PM_QOS:
        assert allowance in device_acl, f"{allowance} missing from {device_acl!r}"
    # PrivateDevices=yes would give the service a /dev without these nodes.
    assert rows["PrivateDevices="]["set"] is False
    assert values("PrivateDevices") == ["no"]
    assert values("DevicePolicy") == ["closed"]
    assert sorted(values("DeviceAllow")) == sorted(a.replace(":", " ") for a in CAMERA_AND_GPIO + PM_QOS)
    assert values("SupplementaryGroups") == ["video gpio"]


def test_unit_matches_the_daemon_and_the_installer():
    installer = INSTALLER.read_text()
    venv = re.search(r"^readonly VENV=(\S+)$", installer, re.M).group(1)
    conf_file = re.search(r"^readonly CONF_FILE=\$CONF_DIR/(\S+)$", installer, re.M).group(1)
    conf_dir = re.search(r"^readonly CONF_DIR=(\S+)$", installer, re.M).group(1)
    user = re.search(r"^readonly SERVICE_USER=(\S+)$", installer, re.M).group(1)
    assert values("ExecStart") == [f"{venv}/bin/prismdepth run --config {conf_dir}/{conf_file}"]
    assert values("User") == [user] and values("Group") == [user]
    assert values("Type") == ["notify"] and values("NotifyAccess") == ["main"]
    assert values("ExecReload") == ["/bin/kill -HUP $MAINPID"]
    # The daemon stops within 2 s; systemd must wait at least that long before SIGKILL.
    (stop,) = values("TimeoutStopSec")
    assert stop.endswith("s") and float(stop[:-1]) >= 2
    # numba's JIT cache lives in the CacheDirectory (%C is /var/cache for system units).
    assert values("CacheDirectory") == ["prismdepth"]
    assert "NUMBA_CACHE_DIR=%C/prismdepth/numba" in values("Environment")
    assert values("StateDirectory") == ["prismdepth"]
    assert values("ConfigurationDirectory") == ["prismdepth"]


# -- the installer --------------------------------------------------------------------


def run_installer(*args: str, env_extra: dict[str, str] | None = None, user: int | None = None):
    cmd = ["bash", str(INSTALLER), *args]
    if user is not None:
        cmd = ["setpriv", f"--reuid={user}", f"--regid={user}", "--clear-groups", *cmd]
    env = dict(os.environ, **(env_extra or {}))
    return subprocess.run(cmd, capture_output=True, text=True, timeout=300, env=env, cwd="/")


@functools.lru_cache(maxsize=None)
def installer_env() -> tuple[list[str], dict[str, str]]:
    """--python and PYTHONPATH so the temp root's venv sees this venv's dependencies.

    On a Pi the venv finds numpy & co among the system's site packages (apt);
    here the base interpreter of the test venv plus PYTHONPATH stand in for
    that, and --offline keeps pip off the network.
    """
    paths = dict.fromkeys([sysconfig.get_paths()["purelib"], sysconfig.get_paths()["platlib"]])
    env = {"PYTHONPATH": os.pathsep.join(paths)}
    # No picamera2 here (it needs Raspberry Pi OS's libcamera), and warming numba's cache for a new venv is a
    # minute and more of compiling: scripts/check-arm64 runs both steps for real, in a Debian 12 arm64 root.
    return ["--python", _offline_base_python(env), "--offline", "--no-camera", "--no-warm"], env


def _offline_base_python(env: dict[str, str]) -> str:
    # The same Python version as this venv (its compiled modules must load),
    # and setuptools with wheel support, which an offline build needs.
    probe = (
        "import sys, importlib.util as u\n"
        f"ok = sys.version_info[:2] == {tuple(sys.version_info[:2])} and u.find_spec('setuptools')"
        " and (u.find_spec('wheel') or u.find_spec('setuptools.command.bdist_wheel'))\n"
        "sys.exit(not ok)\n"
    )
    candidates = [getattr(sys, "_base_executable", sys.executable), "/usr/bin/python3", shutil.which("python3")]
    for python in dict.fromkeys(c for c in candidates if c):
        probe_run = subprocess.run([python, "-c", probe], env=dict(os.environ, **env), capture_output=True, timeout=60)
        if probe_run.returncode == 0:
            return python
    pytest.skip(f"no Python {sys.version_info.major}.{sys.version_info.minor} with setuptools and wheel "
                f"to build the package offline (tried {candidates})")


@pytest.fixture(scope="module")
def installed_root(tmp_path_factory):
    """A temp root after one real install-pi.sh --root run: (root, output, files as placed)."""
    root = tmp_path_factory.mktemp("pi-root")
    args, env = installer_env()
    proc = run_installer("--root", str(root), *args, env_extra=env)
    assert proc.returncode == 0, f"install-pi.sh failed:\n{proc.stdout}\n{proc.stderr}"
    placed = {
        p: (root / p.lstrip("/")).read_bytes()
        for p in ("/etc/systemd/system/prismdepth.service", "/etc/prismdepth/prismdepth.toml")
    }
    return root, proc.stdout + proc.stderr, placed


def test_installer_places_unit_config_and_venv(installed_root):
    from prismdepth.runtime.config import default_config_text

    root, output, placed = installed_root
    assert placed["/etc/systemd/system/prismdepth.service"] == UNIT.read_bytes()
    assert placed["/etc/prismdepth/prismdepth.toml"].decode() == default_config_text()
    venv = root / "opt" / "prismdepth"
    assert re.search(r"^include-system-site-packages = true$", (venv / "pyvenv.cfg").read_text(), re.M)
    console = venv / "bin" / "prismdepth"
    assert console.is_file() and os.access(console, os.X_OK)
    # The venv runs its own copy of the package (not the checkout's editable one).
    _, env = installer_env()
    where = subprocess.run(
        [str(venv / "bin" / "python"), "-c", "import prismdepth.runtime.sdnotify as m; print(m.__file__)"],
        capture_output=True, text=True, timeout=60, env=dict(os.environ, **env), cwd="/",
    )
    assert where.returncode == 0, where.stderr
    assert Path(where.stdout.strip()).is_relative_to(venv)
    assert (root / "var" / "lib" / "prismdepth").is_dir() and (root / "var" / "cache" / "prismdepth").is_dir()
    # The group may write the CPU wake-up latency request's device ([pipeline] cpu_wakeup_latency_us).
    rule = (root / "etc" / "udev" / "rules.d" / "60-prismdepth.rules").read_text()
    assert re.search(r'^KERNEL=="cpu_dma_latency", GROUP="prismdepth", MODE="0660"$', rule, re.M), rule
    # What would change the machine is shown, not done.
    for step in ("useradd --system --user-group", "usermod --append --groups video,gpio prismdepth",
                 "udevadm control --reload", "udevadm trigger --sysname-match=cpu_dma_latency",
                 "systemctl daemon-reload", "systemctl enable prismdepth.service",
                 "chown -R prismdepth:prismdepth /var/lib/prismdepth /var/cache/prismdepth"):
        assert re.search(rf"^skipped \(--root\): {re.escape(step)}", output, re.M), step
    assert re.search(r"^\+ .* -m venv --system-site-packages ", output, re.M)
    assert not list(root.glob("etc/passwd*")), "the installer must not write users into the root"


def test_installer_again_keeps_config_and_venv(installed_root):
    root, _, _ = installed_root
    config = root / "etc" / "prismdepth" / "prismdepth.toml"
    config.write_text(config.read_text() + "# edited on the robot\n")
    venv_cfg = root / "opt" / "prismdepth" / "pyvenv.cfg"
    inode = venv_cfg.stat().st_ino
    args, env = installer_env()
    proc = run_installer("--root", str(root), *args, env_extra=env)
    assert proc.returncode == 0, f"second run failed:\n{proc.stdout}\n{proc.stderr}"
    assert config.read_text().endswith("# edited on the robot\n")
    assert venv_cfg.stat().st_ino == inode
    assert "prismdepth.toml exists: keeping it" in proc.stdout
    assert "prismdepth.service is up to date" in proc.stdout
    assert "60-prismdepth.rules is up to date" in proc.stdout
    assert f"venv {root}/opt/prismdepth exists: keeping it" in proc.stdout


def test_dry_run_shows_every_step_and_does_none(tmp_path):
    root = tmp_path / "root"
    root.mkdir()
    proc = run_installer("--dry-run", "--root", str(root), "--start", "--no-camera")
    assert proc.returncode == 0, proc.stderr
    assert list(root.iterdir()) == []
    lines = proc.stdout.splitlines()
    assert not [line for line in lines if line.startswith(("+ ", "skipped"))]
    for step in (
        "groupadd --system gpio",
        "useradd --system --user-group --home-dir /var/lib/prismdepth",
        f"-m venv --system-site-packages {root}/opt/prismdepth",
        f"{root}/opt/prismdepth/bin/python -m pip install --upgrade",
        f"install -D -m 0644 {UNIT} {root}/etc/systemd/system/prismdepth.service",
        f"{root}/opt/prismdepth/bin/prismdepth config default > {root}/etc/prismdepth/prismdepth.toml",
        f"install -D -m 0644 {RULES} {root}/etc/udev/rules.d/60-prismdepth.rules",
        f"env NUMBA_CACHE_DIR={root}/var/cache/prismdepth/numba {root}/opt/prismdepth/bin/prismdepth warm "
        f"--config {root}/etc/prismdepth/prismdepth.toml --tables {REPO}/calib_tables/sim-default",
        "systemctl daemon-reload",
        "systemctl enable prismdepth.service",
        "systemctl restart prismdepth.service",
    ):
        assert any(line.startswith("dry-run: ") and step in line for line in lines), step


@pytest.mark.skipif(os.geteuid() != 0 and shutil.which("setpriv") is None, reason="needs setpriv to drop root")
def test_a_real_install_needs_root():
    proc = run_installer(user=65534 if os.geteuid() == 0 else None)
    assert proc.returncode == 2
    assert "must be run as root" in proc.stderr and "sudo" in proc.stderr


def test_missing_picamera2_says_what_to_do_unless_no_camera(tmp_path):
    args, env = installer_env()
    if subprocess.run([args[1], "-c", "import picamera2"], env=dict(os.environ, **env),
                      capture_output=True, timeout=60).returncode == 0:
        pytest.skip("picamera2 imports here: this is a Pi")
    root = tmp_path / "root"
    root.mkdir()
    proc = run_installer("--dry-run", "--root", str(root), "--python", args[1], env_extra=env)
    assert proc.returncode == 2
    assert "python3-picamera2, from Raspberry Pi's archive, is missing" in proc.stderr
    assert "apt-get install python3-picamera2" in proc.stderr and "--no-camera" in proc.stderr
    proc = run_installer("--dry-run", "--root", str(root), "--python", args[1], "--no-camera", env_extra=env)
    assert proc.returncode == 0, proc.stderr
    assert 'set [camera] backend = "replay" or "sim"' in proc.stderr


def test_bad_arguments_say_what_was_expected(tmp_path):
    proc = run_installer("--bogus")
    assert proc.returncode == 2
    assert "unknown option '--bogus'; expected --dry-run" in proc.stderr
    proc = run_installer("--root", "relative/dir")
    assert proc.returncode == 2 and "--root must be an absolute path, got 'relative/dir'" in proc.stderr
    proc = run_installer("--root", str(tmp_path / "missing"))
    assert proc.returncode == 2 and "does not exist; create it first" in proc.stderr
    proc = run_installer("--root", "/")
    assert proc.returncode == 2 and "leave --root out" in proc.stderr
    proc = run_installer("--python")
    assert proc.returncode == 2 and "--python needs an interpreter path" in proc.stderr


@pytest.mark.skipif(shutil.which("shellcheck") is None,
                    reason="shellcheck is not installed (apt-get install shellcheck)")
def test_installer_passes_shellcheck():
    proc = subprocess.run(["shellcheck", str(INSTALLER)], capture_output=True, text=True, timeout=60)
    assert proc.returncode == 0, proc.stdout + proc.stderr


# -- systemd-analyze verify on the installed tree ------------------------------------


@needs_analyze
def test_verify_passes_on_the_installed_tree(installed_root, tmp_path):
    """``systemd-analyze verify --root`` on the unit the installer placed.

    verify needs ExecStart's binary to exist and the units the service
    depends on (sysinit.target, ...): the temp root has the installer's real
    venv and gets a copy of this machine's unit directory and kill(1).
    """
    root, _, _ = installed_root
    host_units = next((Path(p) for p in ("/usr/lib/systemd/system", "/lib/systemd/system")
                       if Path(p, "sysinit.target").exists()), None)
    if host_units is None:
        pytest.skip("this machine has no systemd unit directory to verify against")
    units = root / "usr" / "lib" / "systemd" / "system"
    if not units.exists():
        shutil.copytree(host_units, units, symlinks=True)
    (root / "bin").mkdir(exist_ok=True)
    shutil.copy2(shutil.which("kill") or "/bin/kill", root / "bin" / "kill")
    exec_start = values("ExecStart")[0].split()[0]
    assert os.access(root / exec_start.lstrip("/"), os.X_OK)

    proc = analyze("verify", f"--root={root}", "--man=no", "prismdepth.service", cwd=tmp_path)
    ours = [line for line in (proc.stdout + proc.stderr).splitlines() if "prismdepth" in line]
    assert proc.returncode == 0 and not ours, f"systemd-analyze verify:\n{proc.stdout}{proc.stderr}"

    # The same check on a copy with a typo must complain: warnings do not
    # change verify's exit status, which is why the output is read above.
    broken = root / "etc" / "systemd" / "system" / "prismdepth-typo.service"
    broken.write_text(UNIT.read_text().replace("ProtectSystem=strict", "ProtectSytem=strict"))
    proc = analyze("verify", f"--root={root}", "--man=no", "prismdepth-typo.service", cwd=tmp_path)
    assert "Unknown key" in proc.stdout + proc.stderr and "ProtectSytem" in proc.stdout + proc.stderr
    broken.unlink()
