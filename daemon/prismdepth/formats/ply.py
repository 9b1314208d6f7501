"""The offline depth file as a binary PLY point cloud (``prismdepth depth ... --out FILE.ply``).

For Open3D, CloudCompare and MeshLab: one file holding every R/G/B cycle of the
scene set, one vertex per point, the cycle in its ``seq`` property. Binary
little-endian PLY 1.0; the vertex properties, in this order::

    float x, y, z      the point in the calibration frame (formats.md), millimetres
    float sigma        1-sigma depth uncertainty, mm (NaN if unknown)
    uchar n_bands      bands fused into the point (1..3)
    int seq            the cycle (capture.json's seq) the point came from

PLY has no units; the header says ``comment units mm`` (CloudCompare and MeshLab
show comments). The pixel coordinates u, v of the .npz are left out: a point
cloud tool has no use for them.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .atomic import atomic_write

__all__ = ["PLY_DTYPE", "ply_header", "write_ply"]

#: One vertex as written (packed, little-endian).
PLY_DTYPE = np.dtype([("x", "<f4"), ("y", "<f4"), ("z", "<f4"), ("sigma", "<f4"), ("n_bands", "u1"),
                      ("seq", "<i4")])

_PLY_TYPES = {"<f4": "float", "u1": "uchar", "<i4": "int"}


def ply_header(count: int) -> bytes:
    lines = ["ply", "format binary_little_endian 1.0", "comment prismdepth offline depth: every cycle of the "
             "scene set, cycle in seq", "comment units mm", f"element vertex {count}"]
    lines += [f"property {_PLY_TYPES[PLY_DTYPE[name].str.replace('|', '')]} {name}" for name in PLY_DTYPE.names]
    lines.append("end_header")
    return ("\n".join(lines) + "\n").encode("ascii")


def write_ply(path: str | Path, arrays: dict[str, np.ndarray]) -> None:
    """Write the depth file's arrays (``x_mm`` ... ``seq``, formats.md) as binary PLY, atomically."""
    vertices = np.zeros(len(arrays["x_mm"]), PLY_DTYPE)
    for name, key in (("x", "x_mm"), ("y", "y_mm"), ("z", "z_mm"), ("sigma", "sigma_mm"), ("n_bands", "n_bands"),
                      ("seq", "seq")):
        vertices[name] = arrays[key]
    atomic_write(path, ply_header(vertices.size) + vertices.tobytes())
