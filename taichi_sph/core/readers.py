"""Clouds made elsewhere: readers by file extension (docs/domains.md, "Clouds from elsewhere"). NumPy only.

Every reader returns an :class:`ImportedCloud`: positions, and the volumes and fixed flags when the
file has them. ``.npz`` is either the package's own file (``x, volume, fixed[, domain]``) or PySPH's
``dump`` (pickled dictionaries: read with :class:`RestrictedUnpickler`, which admits dicts, lists,
strings, numbers and arrays, nothing else); ``.csv/.txt/.xyz`` are text with a header naming the
columns; ``.vtu/.vtk/.ply`` go through meshio; ``.hdf5/.h5`` are PySPH's HDF5 dumps (h5py). Any
file that cannot be read raises CloudError "cannot read PATH as a cloud: expected ...".
"""

from __future__ import annotations

import contextlib
import copy
import difflib
import functools
import io
import json
import math
import os
import pickle
import zipfile
import zlib
from dataclasses import dataclass, field, replace
from pathlib import Path
from typing import Callable

import numpy as np

from taichi_sph.core.layouts import RESOLUTION, bad_volumes, check_scale, first_non_finite
from taichi_sph.errors import CloudError, SceneError
from taichi_sph.files import not_a_file, sha256_of

TRUE_WORDS = {"true", "t", "yes", "y"}
FALSE_WORDS = {"false", "f", "no", "n"}
PYSPH_KEYS = {"version", "particles", "solver_data"}   # what PySPH's NumpyOutput writes (version 2)
OWN_KEYS = {"x", "volume", "fixed"}                    # what CloudArrays.save writes (plus domain)
NPZ_FORM = ("an .npz file with arrays x (N, 2 or 3), volume (N,) and fixed (N,) (np.savez; this package's), or a "
            "PySPH dump (version, particles, solver_data)")
NUMERIC_KINDS = {"x": "iuf", "volume": "iuf", "fixed": "biuf"}   # NumPy dtype kinds read as numbers


@dataclass
class ImportedCloud:
    """A cloud as a file holds it: x (N, d); volume (N,) and fixed (N,) bool when present; domain (2, d) if stored."""

    x: np.ndarray
    volume: np.ndarray | None = None
    fixed: np.ndarray | None = None
    domain: np.ndarray | None = None
    spec: dict | None = None          # the domain's scene mapping (this package's files of non-box domains)
    format: str = ""
    notes: list[str] = field(default_factory=list)


def _refuse(path: Path, expected: str, detail: str = "") -> CloudError:
    more = f" ({detail})" if detail else ""
    return CloudError(f"cloud.path: cannot read {path} as a cloud: expected {expected}{more}")


# --------------------------------------------------------------------------------------------- .npz

class RestrictedUnpickler(pickle.Unpickler):
    """Unpickles only what PySPH's .npz dumps hold: containers, strings, numbers and NumPy arrays.

    The arrays themselves arrive through numpy's array reconstructor; every other global is refused,
    so a crafted file cannot run code.
    """

    ALLOWED = {
        ("numpy.core.multiarray", "_reconstruct"), ("numpy._core.multiarray", "_reconstruct"),
        ("numpy.core.multiarray", "scalar"), ("numpy._core.multiarray", "scalar"),
        ("numpy", "ndarray"), ("numpy", "dtype"), ("builtins", "dict"), ("builtins", "list"),
        ("builtins", "tuple"), ("builtins", "set"), ("builtins", "frozenset"), ("builtins", "complex"),
        ("_codecs", "encode"),
    }

    def find_class(self, module: str, name: str):
        if (module, name) in self.ALLOWED:
            return super().find_class(module, name)
        raise pickle.UnpicklingError(f"refused global {module}.{name}")


def _npy_object(raw: bytes):
    """The object stored in one .npy member whose dtype is object (its payload is a pickle)."""
    f = io.BytesIO(raw)
    version = np.lib.format.read_magic(f)
    shape, _, dtype = (np.lib.format.read_array_header_1_0(f) if version == (1, 0)
                       else np.lib.format.read_array_header_2_0(f))
    if dtype != object:
        f.seek(0)
        return np.lib.format.read_array(f, allow_pickle=False)
    value = RestrictedUnpickler(f, encoding="latin1").load()
    return value


def _npz_members(z: zipfile.ZipFile) -> dict[str, str]:
    """Each member's array name (its name less .npy) -> its name in the archive."""
    return {name[:-4] if name.endswith(".npy") else name: name for name in z.namelist()}


def read_npz(path: Path) -> ImportedCloud:
    """The package's own .npz (x, volume, fixed[, domain]) or a PySPH dump (version, particles, solver_data)."""
    try:
        z = zipfile.ZipFile(path)
    except (zipfile.BadZipFile, OSError) as exc:
        with open(path, "rb") as fh:
            single = fh.read(6) == b"\x93NUMPY"
        raise _refuse(path, NPZ_FORM, "it holds a single array (np.save)" if single else
                      f"it is not an .npz archive: {exc}") from None
    try:
        with z:
            return _read_npz(path, z)
    except (zipfile.BadZipFile, OSError, EOFError, zlib.error) as exc:   # a member cut short or corrupted
        raise _refuse(path, NPZ_FORM, f"it is a damaged .npz archive: {str(exc)[:100]}") from None


def _read_npz(path: Path, z: zipfile.ZipFile) -> ImportedCloud:
    """:func:`read_npz` on the open archive: each array read from its member's stream (one copy in memory)."""
    members = _npz_members(z)
    keys = set(members)
    if PYSPH_KEYS <= keys:
        return _read_pysph_npz(path, z.read(members["particles"]))
    if not OWN_KEYS <= keys:
        lacks = sorted(OWN_KEYS - keys, key=["x", "volume", "fixed"].index)[0]
        raise _refuse(path, NPZ_FORM, f"it lacks array {lacks!r}; it has {', '.join(sorted(keys)) or 'none'}")
    arrays = {}
    for k in sorted(OWN_KEYS | ({"domain", "domain_spec", "relaxed"} & keys)):
        try:
            with z.open(members[k]) as fh:
                arrays[k] = np.lib.format.read_array(fh, allow_pickle=False)
        except ValueError:   # an object array (it would need unpickling) or a corrupt member
            raise _refuse(path, NPZ_FORM, f"array {k!r} cannot be read as numbers") from None
    try:
        spec = json.loads(str(arrays["domain_spec"])) if "domain_spec" in arrays else None
    except ValueError as exc:
        raise _refuse(path, "a domain_spec of JSON text", str(exc)[:80]) from None
    return ImportedCloud(x=arrays["x"], volume=arrays["volume"], fixed=arrays["fixed"],
                         domain=arrays.get("domain"), spec=spec, format="npz",
                         notes=relaxed_note(arrays["relaxed"]) if "relaxed" in arrays else [])


def relaxed_note(record: np.ndarray) -> list[str]:
    """The note that says what this package relaxed a cloud for (the ``relaxed`` record of CloudArrays.save): its
    Stokes default is small for that gradient, kernel and h, not for others; an unreadable record is no note."""
    try:
        r = json.loads(str(record))
        r = {k: (v[:40] if isinstance(v, str) else v) for k, v in r.items()}   # a file's words, bounded
        return [f"relaxed by taichi_sph for {r['gradient']} with {r['kernel']}, h = {float(r['h']):.6g} "
                f"({float(r['h_dx']):.4g} dx), to {r['norm']} {float(r['reached']):.4g} (threshold "
                f"{float(r['threshold']):.4g}); its Stokes default is that small for these, not for another h"]
    except (ValueError, KeyError, TypeError, AttributeError):   # not a mapping of those keys
        return []


def _pysph_fluid(path: Path, particles: dict) -> tuple[str, dict]:
    """The particle array to read: the only one, or the one named 'fluid'."""
    if not isinstance(particles, dict) or not particles:
        raise _refuse(path, "a PySPH dump with at least one particle array")
    name = "fluid" if "fluid" in particles else sorted(particles)[0]
    if len(particles) > 1 and name != "fluid":
        raise _refuse(path, "a PySPH dump with one particle array or one named 'fluid'",
                      f"found {', '.join(sorted(particles))}")
    return name, particles[name]


def _others_note(particles: dict, name: str) -> list[str]:
    """The note naming the particle arrays besides ``name`` that are not read (a solid wall, a probe)."""
    others = sorted(k for k in particles if k != name)
    return [f"particle array{'s' if len(others) > 1 else ''} not read: {', '.join(others)} (read: {name!r})"] \
        if others else []


def _from_pysph_props(path: Path, props: dict, fmt: str, name: str) -> ImportedCloud:
    for key in ("x", "y"):
        if key not in props:
            raise _refuse(path, "PySPH properties x, y[, z, m, rho]", f"array {name!r} lacks {key!r}")
    arrays = {k: np.asarray(props[k]) for k in ("x", "y", "z", "m", "rho") if k in props}
    for k, a in arrays.items():   # strings, or columns of other lengths: refused before any conversion
        if a.dtype.kind not in NUMERIC_KINDS["x"] or a.ndim != 1 or a.shape != arrays["x"].shape:
            raise _refuse(path, "PySPH properties x, y[, z, m, rho]: numbers, one per particle",
                          f"array {name!r}: {k!r} holds {a.dtype} values of shape {a.shape}, x {arrays['x'].shape}")
    cols = [arrays[k].astype(np.float64) for k in ("x", "y", "z") if k in arrays]
    x = np.stack(cols, axis=1)
    notes = [f"PySPH {fmt}: particle array {name!r}, {len(x)} particles"]
    volume = None
    if "m" in props and "rho" in props:
        volume = _mass_volume(path, arrays["m"], arrays["rho"], "particle")
        notes.append("volumes V = m / rho")
    return ImportedCloud(x=x, volume=volume, format=f"pysph-{fmt}", notes=notes)


def _read_pysph_npz(path: Path, raw: bytes) -> ImportedCloud:
    try:
        particles = _npz_object_dict(raw)
    except (pickle.UnpicklingError, ValueError, EOFError, TypeError, AttributeError) as exc:
        raise _refuse(path, "a PySPH dump holding only dictionaries, lists, strings, numbers and arrays",
                      str(exc)[:100]) from None
    name, info = _pysph_fluid(path, particles)
    arrays = info.get("arrays") if isinstance(info, dict) else None
    if not isinstance(arrays, dict):
        raise _refuse(path, "a PySPH version-2 dump (particles[name]['arrays'])")
    c = _from_pysph_props(path, arrays, "npz", name)
    c.notes += _others_note(particles, name)
    return c


def _npz_object_dict(raw: bytes) -> dict:
    value = _npy_object(raw)
    if isinstance(value, np.ndarray) and value.dtype == object and value.size == 1:
        value = value.reshape(()).item()
    if not isinstance(value, dict):
        raise ValueError(f"expected a dictionary, got {type(value).__name__}")
    return {(k.decode() if isinstance(k, bytes) else k): v for k, v in value.items()}


def read_hdf5(path: Path) -> ImportedCloud:
    """A PySPH HDF5 dump: particles/<name>/arrays/<property> datasets."""
    try:
        import h5py
    except ImportError:  # pragma: no cover - h5py is a dependency
        raise _refuse(path, "an HDF5 file, which needs h5py (pip install h5py)") from None
    try:
        with h5py.File(path, "r") as f:
            form = "a PySPH HDF5 dump (groups particles/<name>/arrays of datasets)"
            if not isinstance(f.get("particles"), h5py.Group):
                raise _refuse(path, form, f"found {', '.join(f.keys()) or 'nothing'}"
                              + (" ('particles' is not a group)" if "particles" in f else ""))
            groups = {k: g for k, g in f["particles"].items() if isinstance(g, h5py.Group)}
            if not groups:
                raise _refuse(path, form, "'particles' holds no group")
            name, grp = _pysph_fluid(path, groups)
            if not isinstance(grp.get("arrays"), h5py.Group):
                raise _refuse(path, form, f"particles/{name}/arrays is missing or not a group")
            odd = [k for k, v in grp["arrays"].items() if not isinstance(v, h5py.Dataset)]
            if odd:
                raise _refuse(path, form, f"particles/{name}/arrays/{odd[0]} is a group, not a dataset")
            # PySPH writes properties it has no values for as empty datasets: left out, except the positions
            empty = {k: v.shape for k, v in grp["arrays"].items() if not (v.shape and v.shape[0] > 0)}
            for key in ("x", "y"):
                if key in empty:
                    raise _refuse(path, "PySPH properties x, y[, z, m, rho]: numbers, one per particle",
                                  f"array {name!r}: {key!r} holds no particles (shape {empty[key]})")
            props = {k: np.asarray(v) for k, v in grp["arrays"].items() if k not in empty}
            others = _others_note(groups, name)
    except OSError as exc:
        raise _refuse(path, "an HDF5 file", str(exc)[:100]) from None
    c = _from_pysph_props(path, props, "hdf5", name)
    c.notes += others
    return c


# --------------------------------------------------------------------------------------------- text

def _separator(line: str) -> str | None:
    """The header's separator, used for every line: a comma, else a semicolon (what spreadsheets write where the
    decimal mark is a comma), else whitespace (None)."""
    return "," if "," in line else ";" if ";" in line else None


def _split(line: str, sep: str | None) -> list[str]:
    fields = [t for t in line.split(sep) if t.strip() != ""]
    return [t.replace(",", ".") for t in fields] if sep == ";" else fields   # 0,25;0,5 is 0.25 and 0.5


# other names of the columns read: ParaView's CSV export of point data, and SPH codes' mass and density
ALIASES = {"points:0": "x", "points:1": "y", "points:2": "z", "mass": "m", "density": "rho"}
COLUMNS = ("x", "y", "z", "volume", "fixed")   # the columns read; any other is left out, with a note
MASS = ("m", "rho")   # ... and these two, for V = m / rho, in a file without volumes


def _names(line: str) -> list[str]:
    """The column names of a header line as written, lower case and unquoted."""
    line = line.lstrip().lstrip("#")
    return [h.strip().strip("\"'").strip().lower() for h in _split(line, _separator(line))]


def _header(line: str) -> list[str]:
    """The columns of a header line: :func:`_names`, read through :data:`ALIASES`."""
    return [ALIASES.get(h, h) for h in _names(line)]


def _flags(path: Path, column: np.ndarray) -> np.ndarray:
    low = np.char.lower(np.char.strip(column))
    out = np.zeros(len(low), bool)
    words = np.isin(low, list(TRUE_WORDS | FALSE_WORDS))
    out[words] = np.isin(low[words], list(TRUE_WORDS))
    try:
        num = low[~words].astype(np.float64)
    except ValueError:
        bad = next(k for k in np.flatnonzero(~words) if not _is_number(low[k]))
        raise _refuse(path, "a 'fixed' column of 0/1 or true/false",
                      f"data line {bad + 1} has {str(column[bad]).strip()[:40]!r}") from None
    if not np.all((num == 0) | (num == 1)):
        raise _refuse(path, "a 'fixed' column of 0/1 or true/false", f"found {num[(num != 0) & (num != 1)][0]:g}")
    out[~words] = num == 1
    return out


def _is_number(text: str) -> bool:
    try:
        float(text)
    except ValueError:
        return False
    return True


def _mass_volume(path: Path, m: np.ndarray, rho: np.ndarray, what: str) -> np.ndarray:
    """V = m / rho (a file without volumes: PySPH's dumps, SPH codes' outputs); a density that is not positive and
    finite is named here, not as an infinite volume later."""
    rho = np.asarray(rho, dtype=np.float64)
    if not np.all(rho > 0) or not np.all(np.isfinite(rho)):
        bad = int(np.flatnonzero(~(rho > 0) | ~np.isfinite(rho))[0])
        raise _refuse(path, "a positive finite density rho for V = m / rho", f"{what} {bad} has rho = {rho[bad]:g}")
    return np.asarray(m, dtype=np.float64) / rho


def _cloud_of(path: Path, col: dict, fmt: str, notes: list[str]) -> ImportedCloud:
    """The cloud of the columns read (x, y[, z], volume, fixed, m, rho: arrays): V = m / rho without volume."""
    x = np.ascontiguousarray(np.stack([col[a] for a in ("x", "y", "z") if a in col], axis=1))
    volume = col.get("volume")
    if volume is None and "m" in col and "rho" in col:
        volume = _mass_volume(path, col["m"], col["rho"], "node")
        notes = notes + ["volumes V = m / rho"]
    volume = None if volume is None else np.ascontiguousarray(volume, dtype=np.float64)
    return ImportedCloud(x=x, volume=volume, fixed=col.get("fixed"), format=fmt, notes=notes)


def read_text(path: Path) -> ImportedCloud:
    """Columns named by a header line (``x, y[, z][, volume][, fixed]``, or ``m`` and ``rho`` for the volumes; '#'
    optional, after any comment lines), comma, semicolon or whitespace separated."""
    try:
        text = path.read_text(encoding="utf-8-sig")   # a spreadsheet's UTF-8 starts with a byte-order mark
    except (OSError, UnicodeDecodeError) as exc:
        raise _refuse(path, "a text file with a header line naming the columns", str(exc)[:80]) from None
    lines = [ln for ln in text.splitlines() if ln.strip()]
    if not lines:
        raise _refuse(path, "a header line naming the columns (x, y[, z][, volume][, fixed])", "the file is empty")
    names = ({"x", "y"} <= set(_header(ln)) for ln in lines)
    start = next((k for k, (ln, named) in enumerate(zip(lines, names)) if named or not ln.lstrip().startswith("#")), 0)
    lines = lines[start:]   # comment lines before the header left out
    header = _header(lines[0])
    named = [h for h in header if h in COLUMNS]
    if not {"x", "y"} <= set(header) or len(set(named)) != len(named):
        raise _refuse(path, "a header line naming the columns x, y[, z][, volume][, fixed] (or ParaView's Points:0, "
                      "Points:1[, Points:2]), each once", f"found {', '.join(_names(lines[0]))[:80]}")
    read = COLUMNS + (MASS if set(MASS) <= set(header) and "volume" not in header else ())
    note = _left_out(path, header, read, "column", "columns named x, y[, z][, volume][, fixed]")
    return _cloud_of(path, _text_columns(path, lines, header, read), "text", note)


def _left_out(path: Path, names: list[str], read: tuple, what: str, expected: str) -> list[str]:
    """The note naming the ``names`` not in ``read`` (none: []). A near miss of a name of ``read`` that is absent
    (volumes, is_fixed) is refused instead: left out, its values would be replaced without a word."""
    given = [n for n in names if n in read]
    left = [n for n in names if n not in read]
    for n in left:
        near = difflib.get_close_matches(n, [r for r in read if r not in given], n=1, cutoff=0.75)
        if near:
            raise _refuse(path, f"{expected} (any other is not read)", f"found a {what} {n}; did you mean {near[0]}?")
    if not left:
        return []
    return [f"{len(left)} {what}{'s' if len(left) > 1 else ''} not read: {', '.join(left[:8])}"
            f"{', ...' if len(left) > 8 else ''} (read: {', '.join(given) or 'the points'})"]


def _text_columns(path: Path, lines: list[str], header: list[str], read: tuple) -> dict[str, np.ndarray]:
    """The columns ``read`` of the data lines after the header of :func:`read_text`: floats, and fixed as
    booleans."""
    sep = _separator(lines[0].lstrip().lstrip("#"))
    data = lines[1:]
    if any("#" in ln for ln in data):
        data = [ln for ln in data if not ln.lstrip().startswith("#")]
    if (fast := _numeric_table(data, sep, header, read)) is not None:
        return fast
    rows = [_split(ln, sep) for ln in data]
    bad = next((k for k, r in enumerate(rows) if len(r) != len(header)), None)
    if bad is not None:
        raise _refuse(path, f"{len(header)} values on every line", f"data line {bad + 1} has {len(rows[bad])}")
    if not rows:
        raise _refuse(path, "at least one data line after the header")
    table = np.array(rows, dtype=str)
    col = {name: table[:, k] for k, name in enumerate(header) if name in read}
    for name, v in col.items():   # Python's float reads 1_0 as 10, np.loadtxt (the fast path) refuses it
        if len(odd := np.flatnonzero(np.char.find(v, "_") >= 0)):
            raise _refuse(path, f"numbers in the {name} column", f"data line {odd[0] + 1} has {v[odd[0]].strip()!r}")
    try:
        out = {name: v.astype(np.float64) for name, v in col.items() if name != "fixed"}
    except ValueError as exc:
        raise _refuse(path, "numbers in the x, y, z, volume, m and rho columns", str(exc)[:80]) from None
    if "fixed" in col:
        out["fixed"] = _flags(path, col["fixed"])
    return out


def _numeric_table(data: list[str], sep: str | None, header: list[str], read: tuple) -> dict[str, np.ndarray] | None:
    """The columns of :func:`_text_columns` by np.loadtxt's C parser when every field is a number and every line has
    one per column (10^6 lines: 1.3 s against 6.8 s line by line, docs/domains.md); None otherwise, and the line-by-
    line path reads them, naming the line or value it refuses."""
    if not data:
        return None
    if sep == ";":
        data = [ln.replace(",", ".") for ln in data]
    try:
        table = np.loadtxt(data, delimiter=sep, dtype=np.float64, ndmin=2, comments=None)
    except ValueError:
        return None
    if table.shape != (len(data), len(header)):
        return None
    col = {name: table[:, k] for k, name in enumerate(header) if name in read}
    fixed = col.get("fixed")
    if fixed is not None:
        if not np.all((fixed == 0) | (fixed == 1)):
            return None
        col["fixed"] = fixed == 1
    return col


# --------------------------------------------------------------------------------------------- meshio

def read_meshio(path: Path) -> ImportedCloud:
    """The points of a .vtu/.vtk/.ply file (meshio), with point data 'volume' (or 'm' and 'rho') and 'fixed' when
    present."""
    import meshio

    said = io.StringIO()
    try:
        with contextlib.redirect_stdout(said), contextlib.redirect_stderr(said):
            mesh = meshio.read(path)
    except (Exception, SystemExit) as exc:  # noqa: BLE001 - meshio raises many types (and exits) on a bad file
        if "need at least one array to concatenate" in str(exc):   # meshio's words for a file of no points
            raise _refuse(path, "points", "the file has none") from None
        raise _refuse(path, f"a {path.suffix} file meshio can read", (str(exc) if str(exc) not in ("", "1")
                                                                      else said.getvalue().strip())[:100]) from None
    x = np.asarray(mesh.points, dtype=np.float64)
    if x.ndim != 2 or len(x) == 0:
        raise _refuse(path, "points", "the file has none")
    names = [ALIASES.get(n, n) for n in (k.strip().lower() for k in mesh.point_data)]   # as text columns are
    if len(set(names)) != len(names):
        raise _refuse(path, "point data named once each, whatever the case", f"found {', '.join(mesh.point_data)[:80]}")
    read = ("volume", "fixed") + (MASS if set(MASS) <= set(names) and "volume" not in names else ())
    note = _left_out(path, names, read, "point data array", "point data named volume and fixed")
    data = dict(zip(names, mesh.point_data.values()))
    for key, v in data.items():   # one value a point ((N,) or (N, 1)), before any reshape hides a second column
        if key in read and np.shape(v) not in ((len(x),), (len(x), 1)):
            raise _refuse(path, f"point data {key!r} of one value a point", f"it has shape {np.shape(v)}, "
                          f"{len(x)} points")
    volume = np.asarray(data["volume"], dtype=np.float64).reshape(-1) if "volume" in data else None
    if "m" in read:
        volume = _mass_volume(path, np.reshape(data["m"], -1), np.reshape(data["rho"], -1), "point")
        note.append("volumes V = m / rho")
    fixed = np.asarray(data["fixed"]).reshape(-1) if "fixed" in data else None
    if fixed is not None:
        if not np.all((fixed == 0) | (fixed == 1)):
            raise _refuse(path, "point data 'fixed' of 0/1")
        fixed = fixed.astype(bool)
    return ImportedCloud(x=x, volume=volume, fixed=fixed, format=path.suffix.lstrip("."), notes=note)


READERS: dict[str, Callable[[Path], ImportedCloud]] = {
    ".npz": read_npz, ".csv": read_text, ".txt": read_text, ".xyz": read_text,
    ".vtu": read_meshio, ".vtk": read_meshio, ".ply": read_meshio, ".hdf5": read_hdf5, ".h5": read_hdf5,
}


# formats users have that no reader here takes, and what to write instead
OTHER_FORMATS = {".vtp": "a VTK PolyData file: meshio has no reader for it; in ParaView, save the points as .vtu or "
                         ".csv",
                 ".pvtu": "a parallel VTK file: in ParaView, merge the pieces (Merge Blocks) and save as .vtu",
                 ".vtm": "a VTK multiblock file: in ParaView, merge its blocks (Merge Blocks) and save as .vtu",
                 ".xlsx": "a spreadsheet: save it as .csv"}


def repeated_node(x: np.ndarray) -> tuple[int, int, int] | None:
    """(i, j, count): the first node j, in file order, equal to an earlier node i, and how many nodes repeat an
    earlier one; None when all rows of the finite positions x differ. Rows are hashed and only those sharing a hash
    compared (np.unique): about 10x quicker than np.unique over all rows at 10^6-10^7 nodes (docs/bad_input.md)."""
    bits = np.ascontiguousarray(x + 0.0).view(np.uint64)     # + 0.0: -0.0 and 0.0 are the same position
    h = np.zeros(len(x), np.uint64)
    for a in range(bits.shape[1]):
        h = (h ^ bits[:, a]) * np.uint64(0x9E3779B97F4A7C15) + np.uint64(a + 1)   # wraps mod 2^64
    order = np.argsort(h, kind="stable")
    sorted_h = h[order]
    same = sorted_h[1:] == sorted_h[:-1]
    shared = np.sort(order[np.r_[same, False] | np.r_[False, same]])
    return repeated_row(x, shared) if len(shared) else None


def repeated_row(x: np.ndarray, rows: np.ndarray | None = None) -> tuple[int, int, int] | None:
    """:func:`repeated_node` by np.unique over the listed rows (increasing; default all of them)."""
    rows = np.arange(len(x)) if rows is None else rows
    _, first, inverse = np.unique(x[rows] + 0.0, axis=0, return_index=True, return_inverse=True)
    earlier = first[inverse.ravel()]
    repeat = np.flatnonzero(earlier != np.arange(len(rows)))
    if not len(repeat):
        return None
    k = repeat[0]
    return int(rows[earlier[k]]), int(rows[k]), len(repeat)


def coarse_hint(x: np.ndarray) -> str:
    """A hint for repeated nodes that float64 itself made equal: coordinates so large that their resolution is over
    RESOLUTION (the limit of layouts.check_scale) of the mean node spacing (a survey or a mesh written as absolute
    numbers far from its origin)."""
    size = float(np.max(np.abs(x)))
    extent = np.ptp(x, axis=0)
    spacing = float(np.prod(extent[extent > 0]) / len(x)) ** (1.0 / max(1, np.count_nonzero(extent > 0)))
    ulp = float(np.spacing(size))
    if not size or ulp <= RESOLUTION * spacing:
        return ""
    return (f"; the coordinates reach {size:.3g}, where float64 resolves only {ulp:.3g}, {ulp / spacing:.2g} of the "
            f"mean node spacing {spacing:.3g}: distinct nodes may have been rounded together when the file was "
            "written; write them relative to a point of the cloud instead")


AUTO = "auto"   # read_cloud's dim for "2 if the z column is all zero, else as the file has it" (diagnose)


def read_cloud(path: str | Path, dim: int | str | None = None) -> ImportedCloud:
    """Read any supported cloud file (by extension) and check its shapes; a zero z column is dropped for dim 2 (and
    for dim AUTO, which keeps a z column that is not all zero). The last file read is remembered while its size and
    bytes stay, so a run's validation and its build parse it once; each call gets its own arrays."""
    path = Path(path)
    if (why := not_a_file(path)) is not None:
        raise CloudError(f"cloud.path: {why}")
    try:   # the project's one hash of a file's bytes: file times change only every few ms, too coarse a key
        digest = sha256_of(path)
    except OSError as exc:
        raise _refuse(path, "a readable file", str(exc)[:80]) from None
    c = _read_cloud_once(str(path), str(path.resolve()), digest)
    c = replace(c, **{k: getattr(c, k).copy() for k in ("x", "volume", "fixed", "domain")
                      if getattr(c, k) is not None}, notes=list(c.notes),
                spec=None if c.spec is None else copy.deepcopy(c.spec))
    if dim in (2, AUTO) and c.x.shape[1] == 3:
        if np.any(c.x[:, 2] != 0.0):
            if dim == 2:
                raise CloudError(f"cloud.path: {path} holds 3D positions (z not zero) but the scene says dim: 2 (also "
                                 "the default when dim is not given); set dim: 3 for a 3D cloud")
        else:
            c.x = np.ascontiguousarray(c.x[:, :2])
            c.domain = None if c.domain is None else np.ascontiguousarray(c.domain[:, :2])
            c.notes.append("z column of zeros dropped (dim: 2)")
    if dim not in (None, AUTO) and c.x.shape[1] != dim:
        raise CloudError(f"cloud.path: {path} holds {c.x.shape[1]}D positions but the scene says dim: {dim}")
    check_span(path, c.x)
    return c


@functools.lru_cache(maxsize=1)
def _read_cloud_once(given: str, where: str, digest: str) -> ImportedCloud:
    """The file ``given`` read and checked as it is, whatever the dimension asked (``where`` resolved and ``digest``
    of its bytes: the key); a refusal is not kept (lru_cache keeps no exception)."""
    path = Path(given)
    reader = READERS.get(path.suffix.lower())
    if reader is None:
        hint = OTHER_FORMATS.get(path.suffix.lower(), "")
        raise CloudError(f"cloud.path: {path.name}: expected one of the extensions {', '.join(sorted(READERS))}"
                         + (f" ({hint})" if hint else ""))
    c = reader(path)
    npz = path.suffix.lower() == ".npz"
    for key in ("x", "volume", "fixed"):   # strings or complex numbers: refused, not converted or truncated
        dtype = None if getattr(c, key) is None else np.asarray(getattr(c, key)).dtype
        if dtype is not None and dtype.kind not in NUMERIC_KINDS[key]:
            raise _refuse(path, NPZ_FORM if npz else f"numbers in {key}",
                          f"array {key!r} holds {dtype} values, not numbers")
    x = np.asarray(c.x, dtype=np.float64)
    if x.ndim != 2 or x.shape[1] not in (2, 3) or len(x) == 0:
        raise _refuse(path, NPZ_FORM if npz else "positions of shape (N, 2) or (N, 3)", f"x has shape {x.shape}")
    n = len(x)
    if n < 2:
        raise _refuse(path, "a cloud of more than one node", "the file holds one")
    for key in ("volume", "fixed"):
        v = getattr(c, key)
        if v is not None and np.shape(v) != (n,):
            raise _refuse(path, NPZ_FORM if npz else f"{key} of shape ({n},)",
                          f"{key} has shape {np.shape(v)}, x {x.shape}")
    if (bad := first_non_finite(x)) is not None:   # before any volume or bounding box is computed from x
        count = int(np.count_nonzero(~np.all(np.isfinite(x), axis=1)))
        raise CloudError(f"cloud.path: {path}: node {bad} (0-based, in file order) has a non-finite position "
                         f"{x[bad].tolist()} (non-finite: {count} of {n} nodes); expected finite numbers")
    if (pair := repeated_node(x)) is not None:   # shared vertices of an exported mesh, a cloud written twice
        i, j, count = pair
        raise CloudError(f"cloud.path: {path}: node {j} (0-based, in file order) coincides with node {i} at "
                         f"{x[j].tolist()} ({count} of {n} nodes repeat an earlier one); remove the duplicates: "
                         f"kernel gradients and eq. 17 are undefined at zero distance{coarse_hint(x)}")
    c.x = x
    if c.fixed is not None:
        flags = np.asarray(c.fixed)
        odd = np.flatnonzero((flags != 0) & (flags != 1))
        if len(odd):   # a 2 or 0.5 is no flag: casting it to bool would fix the node without saying so
            raise _refuse(path, "fixed flags of 0/1 or true/false", f"node {odd[0]} has {flags[odd[0]].item()!r}; "
                                                                     f"{len(odd)} of {n} nodes")
        c.fixed = flags.astype(bool)
    if c.domain is not None:
        c.domain = _box_of(path, c.domain, x.shape[1])
    return c


FLAT = 1e-6   # a cloud thinner than this across, against its extent along it, lies on a line or plane (as a domain)


def check_span(path: Path, x: np.ndarray) -> None:
    """CloudError if the nodes lie on a line or plane that is not along an axis (a diagonal line: every axis has an
    extent, and layouts.check_scale, which refuses a flat bounding box, lets it through): the smallest principal
    spread is below FLAT times the largest. The volumes and kernel sums of such a cloud are not d-dimensional. A
    cloud that is flat only because one node lies far from the others (a unit square and a node at 1e7) is named by
    that node (:func:`far_node`)."""
    with np.errstate(over="ignore"):   # coordinates of +-1e308: their extent is inf, still an extent
        if not np.all(np.ptp(x, axis=0) > 0):
            return   # a flat bounding box: check_scale names its axis (or the rounding that lost it)
    scale = float(np.max(np.abs(x)))
    y = x / scale   # of size 1: no sum or product of coordinates of 1e300 overflows, nor of 1e-162 underflows
    spread = _spread(y)
    if not spread[0] > FLAT * spread[-1]:
        d = x.shape[1]
        if (far := far_node(y)) is not None:
            raise CloudError(far_message(path, x, far, scale, "line" if d == 2 else "line or plane"))
        raise CloudError(f"cloud.path: {path}: the nodes lie on a {'line' if d == 2 or spread[1] <= FLAT * spread[-1] else 'plane'} "
                         f"(their spread across it is {spread[0] / spread[-1]:.2g} of their spread along it, less "
                         f"than {FLAT:g}); expected a {d}D cloud")


def _spread(y: np.ndarray) -> np.ndarray:
    """The principal spreads (ascending) of the positions y (of size about 1)."""
    centred = y - y.mean(axis=0)
    centred /= np.max(np.abs(centred))   # of size 1: the products of coordinates of 1e-162 underflow
    return np.sqrt(np.maximum(np.linalg.eigvalsh(centred.T @ centred), 0.0))   # ascending


def far_node(y: np.ndarray) -> int | None:
    """The node farthest from the median of the positions y (of size about 1) when it alone makes the cloud look
    flat: without it the others are a d-dimensional cloud (no axis without extent, no principal spread below FLAT
    of the largest). None otherwise. O(N), on the path of a refusal only."""
    if len(y) < 4:
        return None
    i = int(np.argmax(np.sum((y - np.median(y, axis=0)) ** 2, axis=1)))
    rest = np.delete(y, i, axis=0)
    if not np.all(np.ptp(rest, axis=0) > 0):
        return None
    spread = _spread(rest)
    return i if spread[0] > FLAT * spread[-1] else None


def _box_spacing(lengths: np.ndarray, n: int) -> float:
    """(prod lengths / n)^(1/d), in logs (no product overflows or underflows)."""
    with np.errstate(divide="ignore"):
        return float(np.exp((np.sum(np.log(lengths)) - math.log(n)) / len(lengths)))


def far_message(path: Path, x: np.ndarray, i: int, scale: float, flat: str) -> str:
    """Node i far from the others: where it is, how far, and the spacing the bounding box it stretches implies."""
    y = x / scale
    others = np.delete(y, i, axis=0)
    gap = float(np.sqrt(np.min(np.sum((others - y[i]) ** 2, axis=1)))) * scale
    lengths, rest = np.ptp(y, axis=0) * scale, np.ptp(others, axis=0) * scale
    n = len(x)
    return (f"cloud.path: {path}: node {i} (0-based, in file order) at {x[i].tolist()} lies far from the others: "
            f"{gap:.3g} from the nearest, while the other {n - 1} span {float(np.max(rest)):.3g}; its bounding box "
            f"gives a node spacing (|box| / N)^(1/d) of {_box_spacing(lengths, n):.3g}, against "
            f"{_box_spacing(rest, n - 1):.3g} without it, and with it the nodes seem to lie on a {flat}; expected "
            "every node near the others (remove it, or correct its coordinates)")


def _box_of(path: Path, domain, dim: int) -> np.ndarray:
    """An .npz's domain array as the box (2, d) [[lo...], [hi...]] of finite numbers with hi > lo, or CloudError."""
    d = np.asarray(domain)
    expected = f"a domain array [[lo...], [hi...]] of shape (2, {dim}), finite, hi > lo"
    if d.dtype.kind not in "iuf":
        raise _refuse(path, expected, f"domain holds {d.dtype} values, not numbers")
    if d.shape != (2, dim):
        raise _refuse(path, expected, f"domain has shape {d.shape}, x {dim} columns")
    d = d.astype(np.float64)
    if not np.all(np.isfinite(d)) or not np.all(d[1] > d[0]):
        raise _refuse(path, expected, f"domain is {d.tolist()}")
    return d


def check_contents(path, c: ImportedCloud, region: bool | None) -> int:
    """The checks of a cloud file's values that the run makes before computing anything: a moving node, a bounding
    box float64 carries (layouts.check_scale; only without a domain, ``region`` False: None, not known, leaves it
    to the run), positive finite volumes. core.build.file_cloud makes them, and validate through
    :func:`check_cloud_file`: one source for both. Returns the moving nodes (those not flagged fixed)."""
    n = len(c.x)
    n_moving = n if c.fixed is None else int(np.count_nonzero(~c.fixed))
    if n_moving == 0:   # layers added around a scene's domain are fixed too
        raise CloudError(f"cloud.path: {path}: every one of its {n} nodes is fixed: no moving node to compute "
                         "on; expected some nodes with fixed = 0 (or no fixed column: every node then moves)")
    if region is False and c.domain is None and c.spec is None and n > 1:   # before a volume |box| / N underflows
        check_scale(np.array([c.x.min(axis=0), c.x.max(axis=0)]), n_moving, f"cloud.path: {path}")
    if c.volume is not None and len(bad := bad_volumes(c.volume)):
        raise CloudError(f"cloud.path: {path}: node {int(bad[0])} (0-based, in file order) has volume "
                         f"{float(np.asarray(c.volume, float)[bad[0]])!r} ({len(bad)} of {n} nodes); expected a "
                         "positive finite volume")
    return n_moving


def check_cloud_file(path: str | Path, prefix: str = "", dim: int | None = None, domain: bool | None = None) -> int:
    """Refuse a cloud file that :func:`read_cloud` or :func:`check_contents` refuses (this package's .npz must hold
    numeric x, volume, fixed of matching shapes); returns N. ``domain``: whether the scene gives cloud.domain (None:
    not known). Read once per process while the file's size and modification time stay (validation, the budget and
    every case of a sweep ask again); ``prefix`` goes before the message."""
    return cloud_file_counts(path, prefix, dim, domain)[0]


def cloud_file_counts(path: str | Path, prefix: str = "", dim: int | None = None,
                      domain: bool | None = None) -> tuple[int, int, float]:
    """(N, the moving nodes: those the file does not flag fixed, their spacing (mean V)^(1/d) as the run takes it:
    V = |bounding box| / N without volumes) of a cloud file, as :func:`check_cloud_file` reads and refuses it."""
    try:
        if not os.path.isfile(path):
            read_cloud(path, dim)   # refused, named as what it is
        st = os.stat(path)
        return _cloud_file_nodes(str(path), os.path.abspath(path), st.st_mtime_ns, st.st_size, dim, domain)
    except SceneError as exc:
        raise SceneError(f"{prefix}{exc}") from None


@functools.lru_cache(maxsize=8)
def _cloud_file_nodes(path: str, where: str, mtime_ns: int, size: int, dim: int | None,
                      region: bool | None = None) -> tuple[int, int, float]:
    """(N, moving nodes, their spacing) of the cloud file ``path`` read for ``dim`` (its dimension checked against
    the scene's; ``where`` in full, its modification time and size in the key) and checked by
    :func:`check_contents`; a refusal is not kept (lru_cache keeps no exception)."""
    c = read_cloud(path, dim)
    n_moving = check_contents(path, c, region)
    n, d = c.x.shape
    moving = ~c.fixed if c.fixed is not None else np.ones(n, bool)
    if c.volume is not None:
        with np.errstate(over="ignore"):   # volumes of 1e308: their mean is inf
            volume = float(np.mean(np.asarray(c.volume, float)[moving]))
        return n, n_moving, volume ** (1.0 / d)
    with np.errstate(over="ignore"):   # sides of +-1e308: inf
        lengths = c.x.max(axis=0) - c.x.min(axis=0)
    return n, n_moving, _box_spacing(lengths, n) if np.all(lengths > 0) else math.nan
