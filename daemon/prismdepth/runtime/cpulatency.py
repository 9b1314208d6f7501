"""A PM QoS request on the CPUs' wake-up latency, held while the daemon runs.

Between band frames the workers wait for the camera; an idle core goes to
sleep, and the frame that wakes it runs slower: its caches are cold and,
on a virtual machine, the host may have given the core away. On the 2-core
test machine (KVM, cpuidle ``haltpoll``) a band frame after a 2-30 ms pause
took 30-32 ms (median) against 21 ms back to back; with a wake-up latency
request of 0 us, 23-24 ms after 10-30 ms pauses (daemon/docs/benchmarks.md,
"scripts/bench_daemon.py"). On a Raspberry Pi the same request keeps the cores out of their
deeper idle states (where the kernel has any; the clock is the cpufreq
governor's, see systemd/README.md). Not measured on a Pi.

Linux's interface for this (``Documentation/power/pm_qos_interface.rst``):
open ``/dev/cpu_dma_latency``, write the largest acceptable wake-up latency
in microseconds as a 32-bit integer, and keep the file open; closing it
withdraws the request. The device is root's (mode 0600): install-pi.sh
gives the service's group write access by a udev rule. Without access the
request is not made, said once in the log and in the status message, and
the daemon runs as before, only slower.
"""

from __future__ import annotations

import logging
import os
import struct

__all__ = ["CpuLatencyRequest", "DEFAULT_PATH"]

log = logging.getLogger(__name__)

DEFAULT_PATH = "/dev/cpu_dma_latency"


class CpuLatencyRequest:
    """Hold ``max_us`` as the CPUs' wake-up latency limit until :meth:`close` (a context manager too).

    ``max_us`` < 0 makes no request. :meth:`open` never raises for a device
    that is missing or not writable: it returns False and :attr:`error`
    says what to do.
    """

    def __init__(self, max_us: int, path: str = DEFAULT_PATH):
        if int(max_us) != max_us or max_us > 2**31 - 1:
            raise ValueError(f"the CPU wake-up latency limit must be a whole number of us below 2**31, "
                             f"got {max_us!r}; -1 makes no request")
        self.max_us = int(max_us)
        self.path = path
        self.error: str | None = None
        self._fd: int | None = None

    @property
    def held(self) -> bool:
        return self._fd is not None

    def open(self) -> bool:
        """Make the request (once); True if it is held."""
        if self._fd is not None or self.max_us < 0:
            return self._fd is not None
        try:
            fd = os.open(self.path, os.O_WRONLY | os.O_CLOEXEC)
        except OSError as exc:
            self.error = (f"cannot open {self.path} ({exc.strerror}): no CPU wake-up latency request, so band "
                          f"frames after an idle pause run slower; give the service write access (install-pi.sh "
                          f"adds a udev rule: KERNEL==\"cpu_dma_latency\", GROUP=\"prismdepth\", MODE=\"0660\") "
                          f"or set [pipeline] cpu_wakeup_latency_us = -1 to stop asking")
            log.warning("%s", self.error)
            return False
        try:
            os.write(fd, struct.pack("=i", self.max_us))
        except OSError as exc:
            os.close(fd)
            self.error = (f"cannot write the CPU wake-up latency request to {self.path} ({exc.strerror}): "
                          f"running without it, so band frames after an idle pause run slower; check that "
                          f"{self.path} is the kernel's PM QoS device (a 32-bit write of the limit in us), "
                          f"or set [pipeline] cpu_wakeup_latency_us = -1 to stop asking")
            log.warning("%s", self.error)
            return False
        self._fd = fd
        self.error = None
        log.info("holding a CPU wake-up latency request of %d us (%s)", self.max_us, self.path)
        return True

    def close(self) -> None:
        """Withdraw the request (closing the file is what withdraws it). Safe twice."""
        fd, self._fd = self._fd, None
        if fd is not None:
            os.close(fd)

    def as_dict(self) -> dict:
        """For the status message: what was asked, whether it is held, and why not."""
        return {"requested_us": self.max_us if self.max_us >= 0 else None, "held": self.held, "error": self.error}

    def __enter__(self) -> CpuLatencyRequest:
        self.open()
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()
