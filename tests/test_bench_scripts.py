"""The benchmark scripts' own plumbing (scripts/bench_daemon.py, which soak.py shares)."""

from __future__ import annotations

import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import pytest

SCRIPTS = Path(__file__).resolve().parents[1] / "scripts"


def _state(pid: int) -> str | None:
    """The process's state letter from /proc (None: gone); a zombie ("Z") has exited."""
    try:
        stat = Path(f"/proc/{pid}/stat").read_text()
    except FileNotFoundError:
        return None
    return stat.rsplit(")", 1)[1].split()[0]


@pytest.mark.skipif(not sys.platform.startswith("linux"), reason="PR_SET_PDEATHSIG is Linux's")
def test_a_benchmark_killed_outright_takes_its_daemon_with_it(tmp_path):
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    log = tmp_path / "child.log"
    # The benchmark's process: starts a long-running prismdepth command the way its rows do, then idles.
    parent_code = f"""
import os, sys, time
from pathlib import Path
sys.path.insert(0, {str(SCRIPTS)!r})
import bench_daemon
proc = bench_daemon._spawn(["echo", "--listen", "tcp/127.0.0.1:{port}", "--no-multicast-scouting",
                            "--duration", "120"], dict(os.environ), Path({str(log)!r}))
print(proc.pid, flush=True)
time.sleep(120)
"""
    parent = subprocess.Popen([sys.executable, "-c", parent_code], stdout=subprocess.PIPE, text=True)
    child = None
    try:
        child = int(parent.stdout.readline())
        deadline = time.monotonic() + 60
        # Wait until the launcher has asked for the signal and exec'd prismdepth.
        while b"-m\0prismdepth\0" not in Path(f"/proc/{child}/cmdline").read_bytes():
            assert time.monotonic() < deadline, log.read_text()
            time.sleep(0.05)
        assert _state(child) not in (None, "Z")
        parent.kill()  # SIGKILL: no finally, no _shutdown
        parent.wait(10)
        deadline = time.monotonic() + 15
        while _state(child) not in (None, "Z"):
            assert time.monotonic() < deadline, f"the child outlived its benchmark: {log.read_text()[-2000:]}"
            time.sleep(0.05)
    finally:
        if parent.poll() is None:
            parent.kill()
        if child is not None and _state(child) not in (None, "Z"):
            os.kill(child, signal.SIGKILL)
