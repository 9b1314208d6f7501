"""Shared fixtures: the packaged rig, small render sizes, seeded generators.

Renders at the full 1640x1232 take seconds each, so tests use reduced sizes
(same field of view) wherever the size does not matter.
"""

from __future__ import annotations

import numpy as np
import pytest

from prismdepth.rig import load_rig

#: Half the sensor size: dots of 10 mm at 600-1200 mm are 6-11 px across.
HALF = (820, 616)
#: A fifth of the sensor size, for tests about geometry rather than detail.
SMALL = (328, 246)


@pytest.fixture(scope="session")
def rig():
    return load_rig("default")


@pytest.fixture
def rng(request):
    # One seed per test, derived from its name: reproducible, never global.
    return np.random.default_rng(abs(hash(request.node.nodeid)) % 2**32)
