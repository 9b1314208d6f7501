"""Array helpers the numba stages share."""

from __future__ import annotations

import numpy as np
from numpy.typing import NDArray


def readonly(a: NDArray, dtype) -> NDArray:
    """``a`` as a C-contiguous, read-only array of ``dtype`` (a view when it already is one).

    The kernels' explicit signatures take read-only arrays, so that memory
    maps and the caches the daemon's workers share can be passed as they are;
    numba types a writeable array differently, so writeable inputs are viewed
    read-only here (no copy) rather than compiled twice.
    """
    a = np.ascontiguousarray(a, dtype=dtype)
    if a.flags.writeable:
        a = a.view()
        a.flags.writeable = False
    return a
