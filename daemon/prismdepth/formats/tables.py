"""The calibration table set ``prismdepth.tables/1``: plain ``.npy`` files plus ``tables.json``.

Layout of a table directory (one per rig)::

    tables.json                 format, image size, bands, z range, grids, every file's
                                shape, dtype and SHA-256, source capture set, target,
                                quality figures, creation time
    cz.npy                      (K,) float64 calibrated distances, mm (the paper's C_Z)
    <band>_epi.npy              (K, nv, nu, 2) float32 right-half match of each left grid point at z_k
    <band>_epi_back.npy         (K, nv', nu', 2) float32 left-half match of each right grid point
    <band>_disp0.npy            (nv, nu) float32 disparity u_R - u_L at z_min (NaN: not calibrated)
    <band>_off_max.npy          (nv, nu) float32 disparity offset of z_max from disp0 (lookups stop there)
    <band>_xyz.npy              (J, nv, nu, 3) float32 X, Y, Z at disparity offset j * disp_step_px
    <band>_samples.npy          (M, 9) float64 the paper's C_P with C_Z: row, col, z, x, y, u_l, v_l, u_r, v_r
    <band>_lattice_left.npy     (K, rows, cols, 2) float64 dot centres per distance, left half
    <band>_lattice_right.npy    (K, rows, cols, 2) float64 the same, right half

Every array loads with ``np.load(path, mmap_mode="r")``. :func:`load_tables`
checks everything against ``tables.json`` and refuses a bad set with an error
naming the file and what is wrong; :func:`write_tables` builds the set in a
temporary directory, fsyncs every file and the directory, and renames it into
place (then fsyncs the parent), so neither an interrupted calibration nor a power
cut after it leaves a half-written set where a good one was.
"""

from __future__ import annotations

import datetime as _dt
import hashlib
import json
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
from numpy.typing import NDArray

from ..errors import TablesError
from ._json import plain
from .atomic import atomic_dir, write_synced
from .bands import BANDS
from .capture import Target

__all__ = ["FORMAT", "Tables", "BandTables", "BandSamples", "GridSpec", "END_TOLERANCE_PX", "write_tables",
           "write_table_files", "load_tables", "check_destination", "json_text"]

FORMAT = "prismdepth.tables/1"
_PER_BAND = ("epi", "epi_back", "disp0", "off_max", "xyz", "samples", "lattice_left", "lattice_right")
#: The dtype each file must hold (by the part of its name after ``<band>_``), whatever tables.json says.
_REQUIRED_DTYPE = {"cz": np.dtype(np.float64), "epi": np.dtype(np.float32), "epi_back": np.dtype(np.float32),
                   "disp0": np.dtype(np.float32), "off_max": np.dtype(np.float32), "xyz": np.dtype(np.float32),
                   "samples": np.dtype(np.float64), "lattice_left": np.dtype(np.float64),
                   "lattice_right": np.dtype(np.float64)}
#: Columns of ``<band>_samples.npy``: row, col, z, x, y, u_l, v_l, u_r, v_r.
SAMPLE_COLUMNS = 9


def _kind_of(name: str) -> str | None:
    """``xyz`` for ``green_xyz.npy``, ``cz`` for ``cz.npy``; None for a name outside the format."""
    stem = name[:-4] if name.endswith(".npy") else name
    if stem == "cz":
        return "cz"
    band, _, kind = stem.partition("_")
    return kind if band in BANDS and kind in _PER_BAND else None


#: A lookup within this many px of disparity beyond z_min or z_max is taken as at
#: that end (the calibration's own disparity noise is ~0.03 px); further out, nothing.
END_TOLERANCE_PX = 0.02


@dataclass(frozen=True)
class BandSamples:
    """All calibration samples of one band: the lattices at each distance."""

    band: str
    z_mm: NDArray[np.float64]  #: (K,) ascending
    left: NDArray[np.float64]  #: (K, rows, cols, 2)
    right: NDArray[np.float64]  #: (K, rows, cols, 2)

    @property
    def shared(self) -> NDArray[np.bool_]:
        """(K, rows, cols): dots seen by both halves at each distance."""
        return np.isfinite(self.left[..., 0]) & np.isfinite(self.right[..., 0])

    def without(self, k: int) -> "BandSamples":
        keep = np.arange(self.z_mm.size) != k
        return BandSamples(self.band, self.z_mm[keep], self.left[keep], self.right[keep])

    def sparse(self, target: Target) -> NDArray[np.float64]:
        """The paper's C_P with C_Z: rows (row, col, z, x, y, u_l, v_l, u_r, v_r) of dots seen by both halves."""
        rows = []
        for k, (z, both) in enumerate(zip(self.z_mm, self.shared)):
            rr, cc = np.nonzero(both)
            x, y = target.dot_xy_mm(rr, cc)
            rows.append(np.column_stack([rr, cc, np.full(rr.size, z), x, y,
                                         self.left[k, rr, cc], self.right[k, rr, cc]]))
        return np.concatenate(rows) if rows else np.zeros((0, 9))


@dataclass(frozen=True)
class GridSpec:
    """A regular pixel grid: ``u = u0 + i * step``, ``v = v0 + j * step``."""

    u0: float
    v0: float
    step: float
    nu: int
    nv: int

    def points(self) -> NDArray[np.float64]:
        u = self.u0 + self.step * np.arange(self.nu)
        v = self.v0 + self.step * np.arange(self.nv)
        uu, vv = np.meshgrid(u, v)
        return np.column_stack([uu.ravel(), vv.ravel()])


@dataclass(frozen=True)
class BandTables:
    """The dense tables of one band (see module docstring)."""

    band: str
    z_mm: NDArray[np.float64]  #: (K,) C_Z
    grid: GridSpec  #: over the left half
    epi: NDArray[np.float32]  #: (K, nv, nu, 2) right-half match at each z_k
    back_grid: GridSpec  #: over the right half
    epi_back: NDArray[np.float32]  #: (K, nv', nu', 2) left-half match at each z_k
    disp0: NDArray[np.float32]  #: (nv, nu) disparity u_R - u_L at z_min
    off_max: NDArray[np.float32]  #: (nv, nu) disparity offset of z_max: lookups stop there
    disp_step: float  #: disparity offset step of the depth table, px
    disp_sign: float  #: +1 if disparity grows with z, -1 if it shrinks
    xyz: NDArray[np.float32]  #: (J, nv, nu, 3) X, Y, Z at offset j * disp_step
    sparse: NDArray[np.float64]  #: (M, 9) the paper's C_P with C_Z (see BandSamples.sparse)


@dataclass(frozen=True)
class Tables:
    """A loaded table set: per band the dense tables and the sparse samples."""

    root: Path
    meta: dict[str, Any]
    width: int
    height: int
    target: Target
    bands: dict[str, BandTables]
    samples: dict[str, BandSamples]

    @property
    def table_id(self) -> str:
        """Short identity of the set: the first 12 hex digits of its tables.json SHA-256."""
        return self.meta.get("_sha256", "")[:12]

    def check_frame_size(self, width: int, height: int, what: str) -> None:
        if (width, height) != (self.width, self.height):
            raise TablesError(
                f"built for {self.width}x{self.height} frames but {what} is {width}x{height}; "
                f"recalibrate at this size or capture at {self.width}x{self.height}",
                path=str(self.root / "tables.json"),
            )


def _sha256(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def json_text(obj: Any) -> str:
    """``obj`` as strict JSON (indented): NaN and infinities become ``null``.

    ``json.dumps`` would write bare ``NaN`` tokens (the leave-one-distance-out
    rows of the end distances always hold NaN), which JavaScript, Go and Rust
    parsers refuse. :func:`load_tables` reads ``null`` in ``quality`` back as NaN.
    """
    return json.dumps(plain(obj), indent=2, allow_nan=False) + "\n"


def _nan_for_null(obj: Any) -> Any:
    """The inverse inside ``quality``: every ``null`` there was a NaN figure."""
    if obj is None:
        return math.nan
    if isinstance(obj, dict):
        return {k: _nan_for_null(v) for k, v in obj.items()}
    if isinstance(obj, list):
        return [_nan_for_null(v) for v in obj]
    return obj


def _grid_json(g: GridSpec) -> dict[str, Any]:
    return {"u0": g.u0, "v0": g.v0, "step": g.step, "nu": g.nu, "nv": g.nv}


def write_tables(path: str | Path, *, width: int, height: int, target: Target, tables: dict[str, BandTables],
                 samples: dict[str, BandSamples], source: dict[str, Any], quality: dict[str, Any],
                 overwrite: bool = False) -> Path:
    """Write a table set atomically (:func:`~prismdepth.formats.atomic.atomic_dir`); returns its ``tables.json``.

    An existing table set at ``path`` is replaced only with ``overwrite=True``;
    anything else there (a directory without ``tables.json``) never is.
    :func:`prismdepth.calib.run.run_calibration` stages the set itself, with
    :func:`write_table_files`, to check it and add its report before the swap.
    """
    dest = Path(os.path.abspath(path))
    with atomic_dir(dest, replace=lambda p: check_destination(p, overwrite)) as staging:
        write_table_files(staging, width=width, height=height, target=target, tables=tables, samples=samples,
                          source=source, quality=quality)
    return dest / "tables.json"


def write_table_files(directory: Path, *, width: int, height: int, target: Target, tables: dict[str, BandTables],
                      samples: dict[str, BandSamples], source: dict[str, Any], quality: dict[str, Any]) -> Path:
    """Write the files of a table set into ``directory``, each fsynced; returns its ``tables.json``.

    Not atomic by itself: ``directory`` is the staging directory of an
    :func:`~prismdepth.formats.atomic.atomic_dir` block, as in :func:`write_tables`.
    """
    files: dict[str, Any] = {}

    def save(name: str, array: np.ndarray) -> None:
        p = directory / f"{name}.npy"
        write_synced(p, lambda f: np.save(f, np.ascontiguousarray(array)))
        files[p.name] = {"shape": list(array.shape), "dtype": str(array.dtype), "sha256": _sha256(p)}

    z_all = None
    band_meta = {}
    for band, t in tables.items():
        if z_all is None:
            z_all = t.z_mm
        s = samples[band]
        save(f"{band}_epi", t.epi)
        save(f"{band}_epi_back", t.epi_back)
        save(f"{band}_disp0", t.disp0)
        save(f"{band}_off_max", t.off_max)
        save(f"{band}_xyz", t.xyz)
        save(f"{band}_samples", t.sparse)
        save(f"{band}_lattice_left", s.left)
        save(f"{band}_lattice_right", s.right)
        band_meta[band] = {"z_mm": [float(z) for z in t.z_mm], "grid": _grid_json(t.grid),
                           "back_grid": _grid_json(t.back_grid), "disp_step_px": t.disp_step,
                           "disp_sign": t.disp_sign}
    assert z_all is not None
    save("cz", np.asarray(z_all, dtype=np.float64))
    meta = {
        "format": FORMAT,
        "created": _dt.datetime.now(_dt.timezone.utc).isoformat(timespec="seconds"),
        "image": {"width": width, "height": height},
        "bands": list(tables),
        "z_mm": {"min": float(min(z_all)), "max": float(max(z_all)), "values": [float(z) for z in z_all]},
        "target": target.to_json(),
        "band_tables": band_meta,
        "files": files,
        "source": source,
        "quality": quality,
    }
    write_synced(directory / "tables.json", json_text(meta))
    return directory / "tables.json"


def check_destination(dest: Path, overwrite: bool) -> None:
    """Refuse to write a table set at ``dest`` when that would lose something.

    A new path or an empty directory is fine; an existing table set only with
    ``overwrite``; anything else never.
    """
    if not (dest.exists() or dest.is_symlink()):
        return
    if dest.is_dir() and not any(dest.iterdir()):
        return
    if not (dest / "tables.json").is_file():
        raise TablesError("exists and is not a table set (no tables.json); expected a new or empty directory or "
                          "a table set to replace; choose another --out or remove it yourself", path=str(dest))
    if not overwrite:
        raise TablesError("already holds a table set; expected a new directory, or overwrite=True to replace it "
                          "(command line: prismdepth calibrate --overwrite); nothing was changed", path=str(dest))


def _grid_from(d: Any, where: str, problems: list[str]) -> GridSpec | None:
    try:
        g = GridSpec(float(d["u0"]), float(d["v0"]), float(d["step"]), int(d["nu"]), int(d["nv"]))
    except (KeyError, TypeError, ValueError):
        problems.append(f"{where}: expected an object with u0, v0, step, nu, nv; found {d!r}")
        return None
    if g.step <= 0 or g.nu < 1 or g.nv < 1:
        problems.append(f"{where}: a grid needs step > 0 and nu, nv >= 1; found {d!r}")
        return None
    return g


def _whole(value: Any) -> int:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or value != int(value) or value < 1:
        raise ValueError(f"{value!r}")
    return int(value)


def _list(value: Any) -> list:
    if not isinstance(value, list):
        raise TypeError(f"a JSON {type(value).__name__}, not a list")
    return list(value)


def _numpy_would_unpickle(path: Path) -> bool:
    """Whether np.load would take ``path`` for a pickle: neither .npy (magic string) nor .npz (zip), nor empty.

    Unreadable files are left to np.load, whose error the loader reports.
    """
    try:
        with open(path, "rb") as f:
            head = f.read(6)
    except OSError:
        return False
    return len(head) > 0 and not head.startswith((b"\x93NUMPY", b"PK\x03\x04"))


def load_tables(path: str | Path, *, verify_hashes: bool = True) -> Tables:
    """Load and validate a table set; arrays are memory-mapped read-only.

    Raises
    ------
    TablesError
        Naming the file and what is wrong: a missing or unreadable file, a
        format, shape, dtype or SHA-256 that differs from ``tables.json``, or
        tables that contradict each other.
    """
    root = Path(path)
    meta_path = root / "tables.json"
    if root.is_file():
        raise TablesError("is a file; expected a table set's directory (the one holding tables.json), as "
                          "prismdepth calibrate --out writes it", path=str(root))
    try:
        raw = meta_path.read_bytes()
        meta = json.loads(raw)
    except FileNotFoundError:
        raise TablesError(f"no tables.json in {root}; calibrate first (prismdepth calibrate --captures DIR "
                          f"--out {root})", path=str(root)) from None
    except (OSError, ValueError) as exc:
        raise TablesError(f"unreadable or not JSON ({exc}); recalibrate to rebuild it", path=str(meta_path)) from None
    if not isinstance(meta, dict) or meta.get("format") != FORMAT:
        found = (f"format {meta.get('format')!r}" if isinstance(meta, dict)
                 else f"a JSON {type(meta).__name__}, not an object")
        raise TablesError(f"expected an object of format {FORMAT!r}, found {found}; this is not a prismdepth "
                          f"table set's tables.json: recalibrate (prismdepth calibrate) to rebuild it",
                          path=str(meta_path))
    meta["_sha256"] = hashlib.sha256(raw).hexdigest()
    if isinstance(meta.get("quality"), dict):
        # Sets written since the figures are strict JSON hold null for NaN; older ones bare NaN (both load).
        meta["quality"] = _nan_for_null(meta["quality"])
    problems: list[str] = []
    def field(key: str, expected: str, parse):
        try:
            return parse()
        except KeyError:
            raise TablesError(f"{key}: missing; expected {expected}; recalibrate to rebuild it",
                              path=str(meta_path)) from None
        except (TypeError, ValueError) as exc:
            raise TablesError(f"{key}: expected {expected}, found a malformed value ({exc}); recalibrate to "
                              f"rebuild it", path=str(meta_path)) from None

    width = field("image.width", "a whole number of px", lambda: _whole(meta["image"]["width"]))
    height = field("image.height", "a whole number of px", lambda: _whole(meta["image"]["height"]))
    bands = field("bands", "a list of band names", lambda: _list(meta["bands"]))
    target = field("target", "the board's description (rows, cols, pitch_mm, ...)",
                   lambda: Target.from_json(meta["target"]))
    files = field("files", "an object of file name -> shape, dtype, sha256", lambda: dict(meta["files"]))
    band_meta = field("band_tables", "an object of band -> its tables' grids and steps",
                      lambda: dict(meta["band_tables"]))
    z_values = field("z_mm.values", "a list of distances in mm",
                     lambda: np.asarray(meta["z_mm"]["values"], dtype=np.float64))
    bad_bands = [b for b in bands if b not in BANDS]
    if bad_bands or not bands:
        raise TablesError(f"bands must be some of {list(BANDS)}, found {bands}", path=str(meta_path))

    arrays: dict[str, np.ndarray] = {}
    for name, spec in files.items():
        p = root / name
        if not p.is_file():
            problems.append(f"{name}: missing (listed in tables.json)")
            continue
        if _numpy_would_unpickle(p):
            # np.load would take it for a pickle and suggest allow_pickle=True: loading untrusted data.
            problems.append(f"{name}: not a .npy file (it does not start with NumPy's .npy header); expected a "
                            f".npy array as tables.json lists it")
            continue
        try:
            arr = np.load(p, mmap_mode="r", allow_pickle=False)
        except Exception as exc:  # noqa: BLE001 - EOFError (0 bytes), OSError, ValueError, ...: all mean the same
            problems.append(f"{name}: not a readable .npy file ({type(exc).__name__}: {exc or 'empty file'}); "
                            f"expected a .npy array as tables.json lists it")
            continue
        if not isinstance(arr, np.ndarray):
            # An .npz (or any zip) saved under the .npy name loads as an NpzFile.
            kind = type(arr).__name__
            if hasattr(arr, "close"):
                arr.close()
            problems.append(f"{name}: expected a .npy array, found a {kind} (an .npz archive under a .npy name?)")
            continue
        want = _REQUIRED_DTYPE.get(_kind_of(name))
        if want is not None and arr.dtype != want:
            problems.append(f"{name}: expected dtype {want}, found {arr.dtype} (prismdepth.tables/1 fixes each "
                            f"file's dtype: the lookups read the tables in place, a copy per lookup otherwise)")
            continue
        if list(arr.shape) != list(spec.get("shape", [])) or str(arr.dtype) != spec.get("dtype"):
            problems.append(f"{name}: tables.json says {spec.get('dtype')} {spec.get('shape')}, "
                            f"the file holds {arr.dtype} {list(arr.shape)}")
            continue
        if verify_hashes and _sha256(p) != spec.get("sha256"):
            problems.append(f"{name}: SHA-256 differs from tables.json (the file was changed or is corrupt)")
            continue
        arrays[name] = arr
    band_tables: dict[str, BandTables] = {}
    band_samples: dict[str, BandSamples] = {}
    for band in bands:
        need = [f"{band}_{k}.npy" for k in _PER_BAND] + ["cz.npy"]
        missing = [n for n in need if n not in files]
        if missing:
            problems.append(f"band {band}: tables.json lists no {', '.join(missing)}")
            continue
        if any(n not in arrays for n in need):
            continue  # already reported
        bm = band_meta.get(band, {})
        grid = _grid_from(bm.get("grid"), f"band_tables.{band}.grid", problems)
        back = _grid_from(bm.get("back_grid"), f"band_tables.{band}.back_grid", problems)
        if grid is None or back is None:
            continue
        step, sign = bm.get("disp_step_px"), bm.get("disp_sign")
        where = f"tables.json: band_tables.{band}"
        if not isinstance(step, (int, float)) or isinstance(step, bool) or not (math.isfinite(step) and step > 0):
            problems.append(f"{where}.disp_step_px: expected the depth table's disparity step, a finite number "
                            f"> 0 px, found {step!r}" + (" (missing)" if "disp_step_px" not in bm else ""))
            continue
        if sign not in (1, -1, 1.0, -1.0) or isinstance(sign, bool):
            problems.append(f"{where}.disp_sign: expected +1 or -1 (whether disparity grows with z), found "
                            f"{sign!r}" + (" (missing)" if "disp_sign" not in bm else ""))
            continue
        try:
            z = np.asarray(bm.get("z_mm", []), dtype=np.float64)
        except (TypeError, ValueError):
            problems.append(f"{where}.z_mm: expected a list of distances in mm, found {bm.get('z_mm')!r}")
            continue
        cz = np.asarray(arrays["cz.npy"])
        if z.shape != cz.shape or not np.array_equal(z, cz):
            problems.append(f"{where}.z_mm: expected the distances of cz.npy {cz.tolist()}, found {z.tolist()}")
            continue
        if z.shape != z_values.shape or not np.array_equal(z, z_values):
            problems.append(f"{where}.z_mm: expected the set's z_mm.values {z_values.tolist()}, found {z.tolist()}")
            continue
        epi, epi_back = arrays[f"{band}_epi.npy"], arrays[f"{band}_epi_back.npy"]
        disp0, xyz = arrays[f"{band}_disp0.npy"], arrays[f"{band}_xyz.npy"]
        off_max = arrays[f"{band}_off_max.npy"]
        lat_l, lat_r = arrays[f"{band}_lattice_left.npy"], arrays[f"{band}_lattice_right.npy"]
        samples_arr = arrays[f"{band}_samples.npy"]
        checks = [
            (epi.shape == (z.size, grid.nv, grid.nu, 2), f"{band}_epi.npy",
             f"(K={z.size}, {grid.nv}, {grid.nu}, 2)", epi.shape),
            (epi_back.shape == (z.size, back.nv, back.nu, 2), f"{band}_epi_back.npy",
             f"(K={z.size}, {back.nv}, {back.nu}, 2)", epi_back.shape),
            (disp0.shape == (grid.nv, grid.nu), f"{band}_disp0.npy", f"({grid.nv}, {grid.nu})", disp0.shape),
            (off_max.shape == (grid.nv, grid.nu), f"{band}_off_max.npy", f"({grid.nv}, {grid.nu})", off_max.shape),
            (xyz.ndim == 4 and xyz.shape[1:] == (grid.nv, grid.nu, 3), f"{band}_xyz.npy",
             f"(J, {grid.nv}, {grid.nu}, 3)", xyz.shape),
            (lat_l.shape == (z.size, target.rows, target.cols, 2) and lat_r.shape == lat_l.shape,
             f"{band}_lattice_*.npy", f"(K={z.size}, {target.rows}, {target.cols}, 2)", lat_l.shape),
            (z.size >= 2 and bool(np.all(np.diff(z) > 0)), "tables.json", "z_mm ascending, 2 or more", z.tolist()),
            (samples_arr.ndim == 2 and samples_arr.shape[1] == SAMPLE_COLUMNS, f"{band}_samples.npy",
             f"(M, {SAMPLE_COLUMNS}): row, col, z, x, y, u_l, v_l, u_r, v_r", samples_arr.shape),
        ]
        bad = [f"{f}: expected shape {e}, found {tuple(found) if not isinstance(found, list) else found}"
               for ok, f, e, found in checks if not ok]
        if bad:
            problems.extend(bad)
            continue
        # The depth table must reach the largest offset off_max allows, in steps of disp_step_px: a
        # wrong step (e.g. 0.1 for a set built at 0.5) would put every lookup at the wrong depth.
        reach = (xyz.shape[0] - 1) * float(step)
        with np.errstate(all="ignore"):
            top = float(np.nanmax(off_max)) if np.isfinite(off_max).any() else 0.0
        if not top <= reach + 1e-3 * float(step):
            problems.append(f"{band}_xyz.npy: holds {xyz.shape[0]} disparity steps of disp_step_px = {step:g} px "
                            f"(offsets up to {reach:.3g} px), but {band}_off_max.npy reaches {top:.3g} px: "
                            f"disp_step_px in tables.json does not match the table")
            continue
        band_tables[band] = BandTables(band, z, grid, epi, back, epi_back, disp0, off_max, float(step),
                                       float(sign), xyz, samples_arr)
        band_samples[band] = BandSamples(band, z, np.asarray(lat_l), np.asarray(lat_r))
    if problems:
        raise TablesError(f"{len(problems)} problem(s) in the table set; recalibrate to rebuild it:\n  "
                          + "\n  ".join(problems), path=str(root))
    return Tables(root, meta, width, height, target, band_tables, band_samples)
