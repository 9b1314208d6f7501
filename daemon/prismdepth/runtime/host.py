"""What the daemon reads of the host it runs on: CPUs, temperature, throttling, memory, its state and cache dirs.

Plain reads of ``/proc`` and ``/sys`` (no subprocess), each returning None or
NaN where the host does not have it (this machine has no Pi's ``throttled``).
"""

from __future__ import annotations

import json
import logging
import os
from pathlib import Path

from ..formats.atomic import atomic_write

__all__ = ["read_cpu_temperature_c", "read_throttled", "state_dir", "cache_dir", "count_start", "pipeline_workers",
           "MAX_AUTO_WORKERS", "rss_mb"]

log = logging.getLogger("prismdepth")


def read_cpu_temperature_c(path: str = "/sys/class/thermal/thermal_zone0/temp") -> float | None:
    """SoC temperature in degC where the kernel exposes it (a Pi does; this machine may not)."""
    try:
        return int(Path(path).read_text().strip()) / 1000.0
    except (OSError, ValueError):
        return None


def read_throttled(path: str = "/sys/devices/platform/soc/soc:firmware/get_throttled") -> int | None:
    """The Pi firmware's throttling bits (as ``vcgencmd get_throttled``), None off a Pi."""
    try:
        return int(Path(path).read_text().strip(), 16)
    except (OSError, ValueError):
        return None


def state_dir() -> Path:
    """The daemon's state directory: systemd's StateDirectory=, else ``$XDG_STATE_HOME/prismdepth``."""
    env = os.environ.get("STATE_DIRECTORY")  # set by systemd's StateDirectory=
    if env:
        return Path(env.split(":")[0])
    return Path(os.environ.get("XDG_STATE_HOME", Path.home() / ".local" / "state")) / "prismdepth"


def cache_dir() -> Path:
    """The daemon's cache directory: systemd's CacheDirectory=, else ``$XDG_CACHE_HOME/prismdepth``."""
    env = os.environ.get("CACHE_DIRECTORY")  # systemd's CacheDirectory=
    if env:
        return Path(env.split(":")[0])
    return Path(os.environ.get("XDG_CACHE_HOME", Path.home() / ".cache")) / "prismdepth"


def count_start() -> int:
    """Restarts of the service since boot: a start counter kept in the state directory, per boot id."""
    try:
        boot = Path("/proc/sys/kernel/random/boot_id").read_text().strip()
    except OSError:
        boot = "unknown"
    path = state_dir() / "starts.json"
    try:
        data = json.loads(path.read_text())
        starts = data["starts"] + 1 if data.get("boot_id") == boot else 1
    except (OSError, ValueError, KeyError, TypeError):
        starts = 1
    try:
        atomic_write(path, json.dumps({"boot_id": boot, "starts": starts}))
    except OSError as exc:
        log.warning("cannot record the start count in %s: %s", path, exc)
    return starts - 1


#: ``[pipeline] workers = 0`` starts one worker per usable CPU, but no more than this: a band frame
#: is matched by one worker, and at 30 frames/s more than four in flight only add latency.
MAX_AUTO_WORKERS = 4


def pipeline_workers(configured: int) -> int:
    """The number of band-frame workers for ``[pipeline] workers`` (0: one per usable CPU, at most 4)."""
    if configured > 0:
        return configured
    try:
        cpus = len(os.sched_getaffinity(0))  # what this process may run on (CPUAffinity=, taskset, cgroups)
    except (AttributeError, OSError):  # not Linux
        cpus = os.cpu_count() or 1
    return max(1, min(MAX_AUTO_WORKERS, cpus))


def rss_mb() -> float:
    """This process's resident set size, MB (NaN where /proc is not there)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    except OSError:
        pass
    return float("nan")
