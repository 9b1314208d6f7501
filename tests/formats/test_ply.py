"""The PLY export of ``prismdepth depth --out FILE.ply``, read back by plyfile and by a parser written here."""

from __future__ import annotations

import numpy as np
import pytest
from plyfile import PlyData

from prismdepth.cli.main import main
from prismdepth.formats.depthfile import DEPTH_KEYS, save_depth


def _arrays(rng, n=57):
    a = {"seq": np.repeat([3, 4, 9], [20, 30, n - 50]), "u": rng.uniform(0, 400, n), "v": rng.uniform(0, 600, n),
         "x_mm": rng.normal(0, 50, n), "y_mm": rng.normal(0, 50, n), "z_mm": rng.uniform(600, 1200, n),
         "n_bands": rng.integers(1, 4, n), "sigma_mm": rng.uniform(1, 5, n)}
    a["sigma_mm"][0] = np.nan
    return {k: np.asarray(v).astype(DEPTH_KEYS[k]) for k, v in a.items()}


def _parse(raw: bytes) -> tuple[list[str], np.ndarray]:
    """A minimal binary_little_endian PLY reader: the header lines and the vertex records."""
    end = raw.index(b"end_header\n") + len(b"end_header\n")
    header = raw[:end].decode("ascii").splitlines()
    assert header[0] == "ply" and header[1] == "format binary_little_endian 1.0"
    count = int(next(line for line in header if line.startswith("element vertex")).split()[2])
    types = {"float": "<f4", "uchar": "u1", "int": "<i4"}
    props = [line.split()[1:] for line in header if line.startswith("property")]
    dtype = np.dtype([(name, types[kind]) for kind, name in props])
    assert len(raw) - end == count * dtype.itemsize  # nothing after the vertices
    return header, np.frombuffer(raw[end:], dtype)


def test_ply_reads_back_with_plyfile_and_an_own_parser(rng, tmp_path):
    a = _arrays(rng)
    save_depth(tmp_path / "d.ply", a)
    raw = (tmp_path / "d.ply").read_bytes()
    header, v = _parse(raw)
    assert "comment units mm" in header
    ply = PlyData.read(str(tmp_path / "d.ply"))
    vertex = ply["vertex"]
    assert [p.name for p in vertex.properties] == ["x", "y", "z", "sigma", "n_bands", "seq"]
    for name, key in (("x", "x_mm"), ("y", "y_mm"), ("z", "z_mm"), ("sigma", "sigma_mm"), ("n_bands", "n_bands"),
                      ("seq", "seq")):
        assert np.array_equal(vertex[name], a[key], equal_nan=True)
        assert np.array_equal(v[name], a[key], equal_nan=True)


def test_an_empty_ply_is_valid(tmp_path):
    save_depth(tmp_path / "e.ply", {k: np.zeros(0, dt) for k, dt in DEPTH_KEYS.items()})
    assert PlyData.read(str(tmp_path / "e.ply"))["vertex"].count == 0


def test_depth_out_ply_holds_the_same_points_as_the_npz(small_calibration, small_scene, tmp_path, capsys):
    for out in ("d.npz", "d.ply"):
        assert main(["depth", "--tables", str(small_calibration.tables_dir), "--captures",
                     str(small_scene.captures), "--out", str(tmp_path / out)]) == 0
    npz = np.load(tmp_path / "d.npz")
    vertex = PlyData.read(str(tmp_path / "d.ply"))["vertex"]
    assert vertex.count == npz["z_mm"].size > 100
    assert np.array_equal(vertex["z"], npz["z_mm"]) and np.array_equal(vertex["seq"], npz["seq"])


def test_nearest_with_a_ply_out_is_refused_before_matching(tmp_path, capsys):
    assert main(["depth", "--tables", str(tmp_path), "--captures", str(tmp_path), "--out", str(tmp_path / "d.ply"),
                 "--nearest"]) == 2
    assert "--nearest reads the depth file back as .npz" in capsys.readouterr().err
    assert not (tmp_path / "d.ply").exists()


@pytest.mark.parametrize("name", ["D.PLY"])
def test_the_suffix_is_case_blind(rng, tmp_path, name):
    save_depth(tmp_path / name, _arrays(rng, 51))
    assert (tmp_path / name).read_bytes().startswith(b"ply\n")
