"""The PM QoS CPU wake-up latency request: on a plain file (what is written), on the real device, and refused."""

from __future__ import annotations

import os
import struct

import pytest

from prismdepth.runtime.cpulatency import DEFAULT_PATH, CpuLatencyRequest


def test_the_request_is_a_32_bit_integer_held_until_closed(tmp_path):
    path = tmp_path / "cpu_dma_latency"
    path.write_bytes(b"")
    with CpuLatencyRequest(25, str(path)) as req:
        assert req.held and req.error is None
        assert req.as_dict() == {"requested_us": 25, "held": True, "error": None}
        assert path.read_bytes() == struct.pack("=i", 25)
    assert not req.held
    req.close()  # twice: nothing happens


@pytest.mark.skipif(not os.access(DEFAULT_PATH, os.R_OK | os.W_OK), reason=f"{DEFAULT_PATH} not writable here")
def test_the_kernel_applies_the_request_while_it_is_held_and_drops_it_after():
    def effective_us():
        with open(DEFAULT_PATH, "rb") as f:
            return struct.unpack("=i", f.read(4))[0]

    before = effective_us()
    with CpuLatencyRequest(7):
        assert effective_us() == min(before, 7)
    assert effective_us() == before


def test_a_device_that_cannot_be_opened_is_reported_and_not_fatal(tmp_path):
    req = CpuLatencyRequest(0, str(tmp_path / "missing"))
    assert req.open() is False and not req.held
    assert str(tmp_path / "missing") in req.error
    assert "udev" in req.error and "cpu_wakeup_latency_us = -1" in req.error
    assert req.as_dict()["held"] is False and req.as_dict()["requested_us"] == 0


def test_minus_one_makes_no_request_and_bad_limits_are_refused(tmp_path):
    path = tmp_path / "cpu_dma_latency"
    path.write_bytes(b"")
    req = CpuLatencyRequest(-1, str(path))
    assert req.open() is False and req.error is None
    assert path.read_bytes() == b"" and req.as_dict() == {"requested_us": None, "held": False, "error": None}
    for bad in (1.5, 2**31):
        with pytest.raises(ValueError, match="whole number of us"):
            CpuLatencyRequest(bad)


@pytest.mark.skipif(not os.access("/dev/full", os.W_OK), reason="/dev/full not writable here")
def test_a_device_that_refuses_the_write_is_reported_and_not_fatal():
    req = CpuLatencyRequest(0, "/dev/full")  # opens, and every write fails (ENOSPC)
    assert req.open() is False and not req.held
    assert "/dev/full" in req.error and "cpu_wakeup_latency_us = -1" in req.error
    req.close()  # nothing held: nothing to close
