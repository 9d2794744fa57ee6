"""Clouds from other codes: every format gives back the same arrays, bad files are refused with CloudError."""

import pickle
import re
from pathlib import Path

import meshio
import numpy as np
import pytest

from taichi_sph import reference as ref
from taichi_sph.core.layouts import make_cloud
from taichi_sph.core.readers import RestrictedUnpickler, read_cloud
from taichi_sph.errors import CloudError


@pytest.fixture(scope="module")
def cloud():
    return make_cloud("halton", 2, 300, [[0, 0], [1, 1]], layers=2, seed=3)


def _stokes(x, volume, h):
    return ref.stokes_default(x, volume, "class", h=h)


def _same_cloud(c, got, with_flags=True):
    np.testing.assert_array_equal(got.x, c.x)
    if got.volume is not None:
        np.testing.assert_allclose(got.volume, c.volume, rtol=1e-15)
    if with_flags:
        np.testing.assert_array_equal(got.fixed, c.fixed)
    h = 1.2 * c.dx
    np.testing.assert_allclose(_stokes(got.x, got.volume if got.volume is not None else c.volume, h),
                               _stokes(c.x, c.volume, h), rtol=0, atol=1e-12)


def test_own_npz(tmp_path, cloud):
    got = read_cloud(cloud.save(tmp_path / "c.npz"), dim=2)
    assert got.format == "npz"
    _same_cloud(cloud, got)


@pytest.mark.parametrize("sep,hash_,flag", [(",", "#", "int"), (" ", "", "word"), ("\t", "# ", "float")])
def test_text(tmp_path, cloud, sep, hash_, flag):
    words = {"int": ("1", "0"), "word": ("true", "False"), "float": ("1.0", "0e0")}[flag]
    lines = [f"{hash_}x{sep}y{sep}volume{sep}fixed"]
    for p, v, f in zip(cloud.x, cloud.volume, cloud.fixed):
        lines.append(sep.join([repr(float(p[0])), repr(float(p[1])), repr(float(v)), words[0] if f else words[1]]))
    path = tmp_path / "c.csv"
    path.write_text("\n".join(lines) + "\n")
    _same_cloud(cloud, read_cloud(path, dim=2))


def test_text_without_volume(tmp_path, cloud):
    path = tmp_path / "c.xyz"
    path.write_text("x y\n" + "\n".join(f"{float(p[0])!r} {float(p[1])!r}" for p in cloud.x))
    got = read_cloud(path)
    assert got.volume is None and got.fixed is None
    np.testing.assert_array_equal(got.x, cloud.x)


def test_meshio_vtu_3d_zero_z_dropped(tmp_path, cloud):
    pts = np.column_stack([cloud.x, np.zeros(len(cloud.x))])
    path = tmp_path / "c.vtu"
    meshio.write(path, meshio.Mesh(pts, [("vertex", np.arange(len(pts))[:, None])],
                                   point_data={"volume": cloud.volume, "fixed": cloud.fixed.astype(np.int32)}))
    got = read_cloud(path, dim=2)
    assert any("dropped" in n for n in got.notes)
    _same_cloud(cloud, got)


def _pysph_arrays(cloud, rho=1000.0):
    n = len(cloud.x)
    return {"x": cloud.x[:, 0].copy(), "y": cloud.x[:, 1].copy(), "z": np.zeros(n),
            "m": cloud.volume * rho, "rho": np.full(n, rho), "h": np.full(n, 0.1)}


def test_pysph_npz(tmp_path, cloud):
    # the layout of PySPH's NumpyOutput (version 2): pickled dictionaries inside an .npz
    arrays = _pysph_arrays(cloud)
    particles = {"fluid": {"arrays": arrays, "properties": {k: {"name": k, "type": "double"} for k in arrays},
                           "constants": {}, "output_property_arrays": []}}
    path = tmp_path / "fluid_100.npz"
    np.savez(path, version=2, particles=particles, solver_data={"t": 0.5, "dt": 1e-3, "count": 100})
    got = read_cloud(path, dim=2)
    assert got.format == "pysph-npz" and got.fixed is None
    _same_cloud(cloud, got, with_flags=False)


def test_pysph_hdf5(tmp_path, cloud):
    h5py = pytest.importorskip("h5py")
    path = tmp_path / "fluid_100.hdf5"
    with h5py.File(path, "w") as f:
        grp = f.create_group("particles").create_group("fluid")
        grp.create_group("constants")
        arr = grp.create_group("arrays")
        for k, v in _pysph_arrays(cloud).items():
            arr.create_dataset(k, data=v)
        f.create_group("solver_data").attrs["t"] = 0.5
    got = read_cloud(path, dim=2)
    assert got.format == "pysph-hdf5"
    _same_cloud(cloud, got, with_flags=False)



@pytest.mark.parametrize("key, value, why", [
    ("y", np.array([b"a"] * 3), "'y' holds |S1 values of shape (3,), x (3,)"),
    ("y", np.zeros(2), "'y' holds float64 values of shape (2,), x (3,)"),
    ("rho", np.array([b"a"] * 3), "'rho' holds |S1 values"),
])
def test_pysph_hdf5_of_strings_or_short_columns_is_refused(tmp_path, key, value, why):
    h5py = pytest.importorskip("h5py")
    path = tmp_path / "fluid_0.hdf5"
    props = {"x": np.array([0.1, 0.5, 0.9]), "y": np.array([0.2, 0.4, 0.6]), "m": np.ones(3), "rho": np.ones(3)}
    props[key] = value
    with h5py.File(path, "w") as f:
        arr = f.create_group("particles").create_group("fluid").create_group("arrays")
        for k, v in props.items():
            arr.create_dataset(k, data=v)
    with pytest.raises(CloudError, match=re.escape(why)):   # before: a ValueError traceback from NumPy
        read_cloud(path)


class _Evil:
    def __reduce__(self):
        import os
        return (os.system, ("echo pwned > /dev/null",))


def test_malicious_pickle_refused(tmp_path):
    arr = np.empty((), dtype=object)
    arr[()] = {"fluid": {"arrays": {"x": _Evil()}}}
    path = tmp_path / "evil.npz"
    np.savez(path, version=2, particles=arr, solver_data={})
    with pytest.raises(CloudError, match="cannot read .* as a cloud: expected a PySPH dump holding only") as e:
        read_cloud(path)
    assert "pickle" not in str(e.value).replace(str(path), "")
    with pytest.raises(pickle.UnpicklingError):
        import io
        RestrictedUnpickler(io.BytesIO(pickle.dumps(_Evil()))).load()


@pytest.mark.parametrize("name,content,match", [
    ("c.csv", "a,b\n1,2\n", "header line naming the columns"),
    ("c.csv", "", "the file is empty"),
    ("c.csv", "x,y\n1,2\n3\n", "2 values on every line"),
    ("c.csv", "x,y,fixed\n1,2,maybe\n", "'fixed' column of 0/1"),
    ("c.csv", "x,y\n1,abc\n", "numbers in the x, y, z"),
    ("c.npz", "not a zip", "an .npz archive"),
    ("c.vtu", "<xml>garbage", "meshio can read"),
    ("c.hdf5", "nope", "an HDF5 file"),
])
def test_malformed_files(tmp_path, name, content, match):
    path = tmp_path / name
    path.write_text(content)
    with pytest.raises(CloudError, match=match) as e:
        read_cloud(path)
    assert "pickle" not in str(e.value).replace(str(path), "") and str(path) in str(e.value)


@pytest.mark.parametrize("content", ["x,y\n0.1,0.2\nnan,0.3\n0.5,0.5\n", "x,y\n0.1,0.2\n0.2,inf\n0.5,0.5\n"])
def test_non_finite_positions_refused_before_volumes(tmp_path, content):
    """A NaN or inf position is named by node (file order), not reported as a NaN bounding box later."""
    path = tmp_path / "c.csv"
    path.write_text(content)
    with pytest.raises(CloudError, match=r"node 1 \(0-based, in file order\) has a non-finite position"):
        read_cloud(path)


def test_wrong_keys_and_extension(tmp_path):
    np.savez(tmp_path / "a.npz", positions=np.zeros((3, 2)))
    with pytest.raises(CloudError, match="lacks array .x.; it has positions"):
        read_cloud(tmp_path / "a.npz")
    (tmp_path / "a.obj").write_text("v 0 0 0")
    with pytest.raises(CloudError, match="expected one of the extensions"):
        read_cloud(tmp_path / "a.obj")
    with pytest.raises(CloudError, match="no such file"):
        read_cloud(tmp_path / "missing.csv")
    with pytest.raises(CloudError, match="is a folder, not a file"):
        read_cloud(tmp_path)


def test_dim_mismatch(tmp_path):
    path = tmp_path / "c.csv"
    path.write_text("x,y,z\n0,0,1\n1,1,0.5\n")
    with pytest.raises(CloudError, match="3D positions .* dim: 2"):
        read_cloud(path, dim=2)


def test_dim_auto_drops_a_zero_z_column_only(tmp_path):
    from taichi_sph.core.readers import AUTO

    flat, deep = tmp_path / "flat.csv", tmp_path / "deep.csv"
    flat.write_text("x,y,z\n0,0,0\n1,1,0\n0,1,0\n")
    deep.write_text("x,y,z\n0,0,1\n1,1,0.5\n0,1,0\n1,0,0\n")
    a, b = read_cloud(flat, dim=AUTO), read_cloud(deep, dim=AUTO)
    assert a.x.shape == (3, 2) and "z column of zeros dropped (dim: 2)" in a.notes
    assert b.x.shape == (4, 3) and np.array_equal(b.x[:, 2], [1.0, 0.5, 0.0, 0.0])


@pytest.mark.parametrize("key, value, dtype", [
    ("x", np.array([["a", "b"], ["c", "d"], ["e", "f"]]), "<U1"),
    ("x", np.full((3, 2), 0.5 + 1j), "complex128"),         # not silently cut to its real part
    ("volume", np.array(["0.1", "0.1", "0.1"]), "<U3"),
    ("fixed", np.array(["no", "no", "yes"]), "<U3"),
    ("x", np.array([[True, False], [False, True], [True, True]]), "bool"),
])
def test_arrays_of_what_are_not_numbers_are_refused(tmp_path, capsys, key, value, dtype):
    from taichi_sph.app.cli import main

    arrays = dict(x=np.array([[0.1, 0.2], [0.5, 0.5], [0.8, 0.3]]), volume=np.full(3, 0.1), fixed=np.zeros(3, bool))
    arrays[key] = value
    np.savez(tmp_path / "c.npz", **arrays)
    why = rf"array '{key}' holds {dtype} values, not numbers"
    with pytest.raises(CloudError, match=why):
        read_cloud(tmp_path / "c.npz")
    assert main(["diagnose", str(tmp_path / "c.npz")]) == 2     # before: a ValueError traceback
    assert why.replace("\\", "") in capsys.readouterr().err


@pytest.mark.parametrize("flags, first", [([0, 1, 2], "node 2 has 2; 1 of 3 nodes"), ([0.5, 0, 1], "node 0 has 0.5")])
def test_fixed_flags_other_than_0_and_1_are_refused(tmp_path, flags, first):
    np.savez(tmp_path / "c.npz", x=np.array([[0.1, 0.2], [0.5, 0.5], [0.8, 0.3]]), volume=np.full(3, 0.1),
             fixed=np.array(flags))
    with pytest.raises(CloudError, match=rf"expected fixed flags of 0/1 or true/false \({first}"):
        read_cloud(tmp_path / "c.npz")
    np.savez(tmp_path / "ok.npz", x=np.array([[0.1, 0.2], [0.5, 0.5], [0.8, 0.3]]), volume=np.full(3, 0.1),
             fixed=np.array([0, 1, 0]))
    assert read_cloud(tmp_path / "ok.npz").fixed.tolist() == [False, True, False]



def test_a_damaged_compressed_npz_is_refused_not_a_zlib_traceback(tmp_path, capsys):
    from taichi_sph.app.cli import main

    rng = np.random.default_rng(0)
    np.savez_compressed(tmp_path / "c.npz", x=rng.random((1000, 2)), volume=np.full(1000, 1e-3),
                        fixed=np.zeros(1000, bool))
    raw = bytearray((tmp_path / "c.npz").read_bytes())
    raw[200:260] = bytes(60)                      # inside the first member's deflated data
    (tmp_path / "c.npz").write_bytes(bytes(raw))
    with pytest.raises(CloudError, match=r"it is a damaged \.npz archive: Error -3 while decompressing"):
        read_cloud(tmp_path / "c.npz")
    assert main(["diagnose", str(tmp_path / "c.npz"), "--out", str(tmp_path / "d")]) == 2   # before: zlib.error
    assert "damaged .npz archive" in capsys.readouterr().err


@pytest.mark.parametrize("form", ["bom", "semicolons", "savetxt", "comments"])
def test_text_as_spreadsheets_and_numpy_write_it(tmp_path, form):
    """A UTF-8 byte-order mark, ';' with decimal commas, np.savetxt's '# x,y' header, comment lines before it."""
    x = np.random.default_rng(3).random((40, 2))
    path = tmp_path / "c.csv"
    lines = [f"{float(a)!r},{float(b)!r}" for a, b in x]
    if form == "bom":
        path.write_text("x,y\n" + "\n".join(lines) + "\n", encoding="utf-8-sig")
    elif form == "semicolons":
        path.write_text("x;y\n" + "\n".join(f"{float(a)!r};{float(b)!r}".replace(".", ",") for a, b in x) + "\n")
    elif form == "savetxt":
        np.savetxt(path, x, delimiter=",", header="x,y", fmt="%.17g")
    else:
        path.write_text("# made by hand\n# two columns\nx,y\n" + "\n".join(lines) + "\n")
    got = read_cloud(path)
    assert np.array_equal(got.x, x)


def test_a_cloud_file_is_read_once_while_it_stays_the_same(tmp_path, monkeypatch):
    """validate, the budget and every case of a sweep ask for N: a 20-case sweep over a 10^7-node file took 53 s."""
    import os

    from taichi_sph.core import readers
    from taichi_sph.core.readers import check_cloud_file
    from taichi_sph.errors import SceneError

    calls = []
    real = readers.read_cloud
    monkeypatch.setattr(readers, "read_cloud", lambda path, dim=None: calls.append(path) or real(path, dim))
    path = tmp_path / "c.npz"
    np.savez(path, x=np.random.default_rng(0).random((7, 2)), volume=np.full(7, 0.1), fixed=np.zeros(7, bool))
    assert check_cloud_file(path) == 7 and check_cloud_file(path) == 7 and len(calls) == 1
    np.savez(path, x=np.random.default_rng(0).random((9, 2)), volume=np.full(9, 0.1), fixed=np.zeros(9, bool))
    os.utime(path, ns=(1, 1))                     # another size, another time: read again
    assert check_cloud_file(path) == 9 and len(calls) == 2
    np.savez(path, x=np.zeros((9, 2)) + 1j, volume=np.full(9, 0.1), fixed=np.zeros(9, bool))
    for _ in range(2):                            # a refusal is never kept
        with pytest.raises(SceneError, match="holds complex128 values"):
            check_cloud_file(path)
    assert len(calls) == 4


def test_the_last_file_is_read_once_and_each_caller_gets_its_own_arrays(tmp_path, monkeypatch):
    """A run's validation (N, its fixed flags) and its build read a 10^6-node CSV once, not three times (4.5 s
    each before)."""
    import os

    from taichi_sph.core import readers

    calls = []
    real = readers.READERS[".csv"]
    monkeypatch.setitem(readers.READERS, ".csv", lambda p: calls.append(p) or real(p))
    x = np.random.default_rng(5).random((30, 2))
    path = tmp_path / "c.csv"
    path.write_text("x,y,fixed\n" + "\n".join(f"{a!r},{b!r},{int(a < 0.2)}" for a, b in x.tolist()) + "\n")
    first = read_cloud(path, 2)
    first.x[0] = -1.0
    first.fixed[:] = True
    second = read_cloud(str(path), 2)
    assert len(calls) == 1 and np.array_equal(second.x, x) and np.array_equal(second.fixed, x[:, 0] < 0.2)
    path.write_text("x,y\n" + "\n".join(f"{a!r},{b!r}" for a, b in x[:20].tolist()) + "\n")
    os.utime(path, ns=(1, 1))                      # rewritten: read again
    assert len(read_cloud(path, 2).x) == 20 and len(calls) == 2
    stamp = os.stat(path)                          # rewritten with as many bytes and the same times: read again too
    path.write_text(path.read_text().replace(repr(float(x[3, 0])), repr(float(x[3, 0]))[:-1] + "0"))
    os.utime(path, ns=(stamp.st_atime_ns, stamp.st_mtime_ns))
    assert os.stat(path).st_size == stamp.st_size and read_cloud(path, 2).x[3, 0] != x[3, 0] and len(calls) == 3


@pytest.mark.parametrize("sep", [",", ", ", ";", " ", "\t", "  "])
def test_text_numbers_as_python_reads_them(tmp_path, sep):
    """The C parser of the fast path against float() of each field, in every notation np.savetxt, repr and people
    write; lines it cannot read (an empty field, a word) go by the line-by-line path to the same numbers."""
    rng = np.random.default_rng(7)
    v = np.concatenate([rng.random(50), -rng.random(20) * 1e-7, rng.random(20) * 1e12, [0.0, -0.0, 1.0, 5e-324]])
    forms = [repr, lambda a: f"{a:.17g}", lambda a: f"{a:.6e}", lambda a: f"{a:+.3f}", lambda a: f"{a:E}"]
    rows = [[forms[k % len(forms)](float(v[k])), forms[(k + 2) % len(forms)](float(v[-k - 1]))] for k in range(len(v))]
    dec = (lambda t: t.replace(".", ",")) if sep == ";" else (lambda t: t)
    text = "x" + sep + "y\n" + "\n".join(sep.join(dec(t) for t in r) for r in rows) + "\n"
    want = np.array([[float(t) for t in r] for r in rows])
    for extra in ("", "# a comment line\n", "0.5" + sep + sep + "0.25\n"):   # the last: an empty field
        path = tmp_path / f"c{len(extra)}.csv"
        path.write_text(text + extra)
        got = read_cloud(path, 2).x
        expect = np.vstack([want, [[0.5, 0.25]]]) if sep + sep in extra else want
        assert np.array_equal(got, expect) and np.array_equal(np.signbit(got), np.signbit(expect))


@pytest.mark.parametrize("layout, why", [
    ("particles_dataset", "found particles ('particles' is not a group)"),
    ("arrays_dataset", "particles/fluid/arrays is missing or not a group"),
    ("x_group", "particles/fluid/arrays/x is a group, not a dataset"),
])
def test_pysph_hdf5_of_another_layout_is_refused(tmp_path, layout, why):
    """A hostile user's HDF5 files: an IndexError or AttributeError traceback from h5py before."""
    h5py = pytest.importorskip("h5py")
    path = tmp_path / "odd.hdf5"
    with h5py.File(path, "w") as f:
        if layout == "particles_dataset":
            f.create_dataset("particles", data=np.zeros(3))
        elif layout == "arrays_dataset":
            f.create_group("particles").create_group("fluid").create_dataset("arrays", data=np.zeros(3))
        else:
            arr = f.create_group("particles").create_group("fluid").create_group("arrays")
            arr.create_group("x")
            arr.create_dataset("y", data=np.zeros(3))
    with pytest.raises(CloudError, match=re.escape(why)):
        read_cloud(path)


@pytest.mark.parametrize("domain, why", [
    (np.array([0.0, 1.0, 2.0]), "domain has shape (3,), x 2 columns"),
    (np.zeros((2, 3)), "domain has shape (2, 3), x 2 columns"),
    (np.array([["a", "b"], ["c", "d"]]), "domain holds <U1 values, not numbers"),
    (np.array([[0.0, 0.0], [np.nan, 1.0]]), "domain is [[0.0, 0.0], [nan, 1.0]]"),
    (np.array([[1.0, 1.0], [0.0, 0.0]]), "domain is [[1.0, 1.0], [0.0, 0.0]]"),
])
def test_an_npz_domain_that_is_no_box_is_refused(tmp_path, cloud, domain, why):
    """Before: a reshape ValueError traceback; a NaN box accepted, diagnose's smooth part then computed on it (r1
    4.158 against 5.166 without the box) and a run failing late at cloud.rounding_dx."""
    path = tmp_path / "c.npz"
    np.savez(path, x=cloud.x, volume=cloud.volume, fixed=cloud.fixed, domain=domain)
    with pytest.raises(CloudError, match=re.escape(why)):
        read_cloud(path, 2)


def test_validate_checks_the_file_s_dimension_against_the_scene_s(tmp_path, capsys):
    """A hostile user's find: `validate` said ok for a 3D file in a dim: 2 scene (and a 2D file in dim: 3), which
    `run` then refused."""
    from taichi_sph.app.cli import main

    for dim, cols, why in ((2, 3, "holds 3D positions (z not zero) but the scene says dim: 2"),
                           (3, 2, "holds 2D positions but the scene says dim: 3")):
        path = tmp_path / f"c{cols}.npz"
        np.savez(path, x=np.random.default_rng(cols).random((50, cols)), volume=np.full(50, 0.02),
                 fixed=np.zeros(50, bool))
        scene = tmp_path / f"s{dim}.yaml"
        scene.write_text(f"name: s\ndim: {dim}\ncloud: {{layout: file, path: {path}}}\nstokes: {{}}\n")
        assert main(["validate", str(scene)]) == 2
        assert why in capsys.readouterr().err


def test_a_pysph_density_of_zero_is_named_not_an_infinite_volume(tmp_path, capsys):
    """A hostile user's find: rho = 0 printed NumPy's divide-by-zero warning, then `node 0 has volume inf`."""
    import warnings

    h5py = pytest.importorskip("h5py")
    path = tmp_path / "fluid_0.hdf5"
    with h5py.File(path, "w") as f:
        arr = f.create_group("particles").create_group("fluid").create_group("arrays")
        for k, v in {"x": [0.1, 0.5, 0.9], "y": [0.2, 0.4, 0.6], "m": [1.0, 1.0, 1.0], "rho": [1.0, 0.0, 1.0]}.items():
            arr.create_dataset(k, data=np.array(v))
    with warnings.catch_warnings():
        warnings.simplefilter("error")   # no RuntimeWarning on the way
        with pytest.raises(CloudError, match=re.escape("expected a positive finite density rho for V = m / rho "
                                                       "(particle 1 has rho = 0)")):
            read_cloud(path)


def test_a_file_of_fixed_nodes_only_is_named_as_such(tmp_path, capsys):
    """A hostile user's find: `run` said `cannot give the nodes volumes (|bounding box| = 0.9025, 0 moving nodes)`."""
    from taichi_sph.app.cli import main

    g = np.linspace(0.025, 0.975, 20)
    path = tmp_path / "fixed.csv"
    x = np.stack(np.meshgrid(g, g), axis=-1).reshape(-1, 2)
    np.savetxt(path, np.c_[x, np.ones(len(x))], delimiter=",", header="x,y,fixed", comments="")
    scene = tmp_path / "s.yaml"
    scene.write_text(f"name: s\ncloud: {{layout: file, path: {path}}}\nstokes: {{}}\n")
    assert main(["run", str(scene), "--out", str(tmp_path / "o")]) == 2
    assert "every one of its 400 nodes is fixed: no moving node to compute on" in capsys.readouterr().err


def test_a_paraview_csv_reads_its_points_and_names_the_columns_left_out(tmp_path):
    """ParaView's "Save Data" CSV: quoted names, the positions as Points:0-2 after the point data. Every column but
    x, y, z, volume and fixed used to be refused, so no such file could be read without editing it."""
    x = np.random.default_rng(4).random((30, 2))
    path = tmp_path / "pv.csv"
    rows = [f"1000,0.1,{float(a)!r},{float(b)!r},0" for a, b in x]
    path.write_text('"rho","velocity:0","Points:0","Points:1","Points:2"\n' + "\n".join(rows) + "\n")
    got = read_cloud(path, 2)
    assert np.array_equal(got.x, x) and got.volume is None and got.fixed is None
    assert "2 columns not read: rho, velocity:0 (read: x, y, z)" in got.notes


@pytest.mark.parametrize("header, says", [
    ("x,y,volumes", "found a column volumes; did you mean volume?"),
    ("x,y,is_fixed", "found a column is_fixed; did you mean fixed?"),
    ("x,y,Points:0", "each once (found x, y, points:0)"),
])
def test_a_misspelt_or_repeated_column_is_refused(tmp_path, header, says):
    """A column left out would be replaced without a word (volumes from the domain, every node moving)."""
    path = tmp_path / "c.csv"
    path.write_text(header + "\n0.1,0.2,1\n0.5,0.6,0\n")
    with pytest.raises(CloudError) as err:
        read_cloud(path, 2)
    assert says in str(err.value)


def test_a_run_says_which_columns_it_did_not_read(tmp_path, capsys, monkeypatch):
    from taichi_sph.app.cli import main

    monkeypatch.chdir(tmp_path)
    x = np.random.default_rng(5).random((300, 2))
    Path("pv.csv").write_text('"rho","Points:0","Points:1"\n' + "\n".join(f"1000,{float(a)!r},{float(b)!r}"
                                                                          for a, b in x) + "\n")
    Path("pv.yaml").write_text("cloud: {layout: file, path: pv.csv, domain: [[0, 0], [1, 1]]}\nstokes: {}\n"
                               "outputs: {image: false, plots: false}\n")
    assert main(["run", "pv.yaml", "--out", "o", "--arch", "cpu"]) == 0
    assert "[pv] cloud: 1 column not read: rho (read: x, y)" in capsys.readouterr().err


def test_a_paraview_polydata_file_is_refused_with_what_to_save_instead(tmp_path):
    path = tmp_path / "points.vtp"
    path.write_text('<VTKFile type="PolyData"></VTKFile>\n')
    with pytest.raises(CloudError, match=r"expected one of the extensions .*\(a VTK PolyData file: meshio has no "
                                         r"reader for it; in ParaView, save the points as \.vtu or \.csv\)"):
        read_cloud(path)


def test_vtu_point_data_are_read_as_text_columns_are(tmp_path):
    """Volume is volume (ParaView writes names as the code gave them), another array is named in the notes, a near
    miss is refused (before: Volume and volumes alike were left out without a word, the volumes recomputed)."""
    x = np.c_[np.random.default_rng(6).random((20, 2)), np.zeros(20)]
    cells = [("vertex", np.arange(20)[:, None])]
    data = {"Volume": np.full(20, 0.05), "rho": np.ones(20)}
    meshio.write(tmp_path / "a.vtu", meshio.Mesh(x, cells, point_data=data))
    got = read_cloud(tmp_path / "a.vtu", 2)
    assert np.array_equal(got.volume, data["Volume"]) and "1 point data array not read: rho (read: volume)" in got.notes
    meshio.write(tmp_path / "b.vtu", meshio.Mesh(x, cells, point_data={"volumes": np.ones(20)}))
    with pytest.raises(CloudError, match="found a point data array volumes; did you mean volume"):
        read_cloud(tmp_path / "b.vtu", 2)


@pytest.mark.parametrize("fmt", ["csv", "vtu"])
def test_volumes_from_mass_and_density_as_for_pysph_dumps(tmp_path, fmt):
    """An SPH code's output (mass and density, no volume) gives V = m / rho, as PySPH's dumps do; a density of 0 is
    named. Before 2026-12-24 both columns were refused (csv) or left out (vtu), the volumes taken from the domain."""
    rng = np.random.default_rng(7)
    x, m, rho = rng.random((25, 2)), rng.uniform(1, 2, 25), rng.uniform(900, 1100, 25)
    path = tmp_path / f"c.{fmt}"

    def write(rho):
        if fmt == "csv":
            path.write_text("x,y,Mass,Density\n" + "\n".join(f"{float(a)!r},{float(b)!r},{float(c)!r},{float(d)!r}"
                                                             for (a, b), c, d in zip(x, m, rho)) + "\n")
        else:
            meshio.write(path, meshio.Mesh(np.c_[x, np.zeros(25)], [("vertex", np.arange(25)[:, None])],
                                           point_data={"mass": m, "rho": rho}))

    write(rho)
    got = read_cloud(path, 2)
    assert np.allclose(got.volume, m / rho, rtol=1e-15, atol=0) and "volumes V = m / rho" in got.notes
    write(np.where(np.arange(25) == 3, 0.0, rho))
    with pytest.raises(CloudError, match=r"a positive finite density rho for V = m / rho \((node|point) 3 has rho = 0\)"):
        read_cloud(path, 2)


# ------------------------------------------------------------------ a hostile user's round (2026-12-25)


@pytest.mark.parametrize("dim, thin, shape", [(2, 0.0, "line"), (2, 1e-9, "line"), (3, 1e-9, "plane")])
def test_a_cloud_on_a_line_or_plane_not_along_an_axis_is_refused(tmp_path, dim, thin, shape):
    """Nodes on a diagonal line were accepted and reported as a perfect cloud (class interior 1.4e-14): every axis
    had an extent, and only a flat bounding box was refused."""
    rng = np.random.default_rng(0)
    t = rng.random((500, dim - 1))
    x = np.c_[t, t.sum(1) / (dim - 1) + thin * rng.random(500)] if dim == 2 else \
        np.c_[t, 0.3 * t[:, 0] + 0.2 * t[:, 1] + thin * rng.random(500)]
    path = tmp_path / "c.csv"
    path.write_text(("x,y\n" if dim == 2 else "x,y,z\n") + "\n".join(",".join(map(repr, map(float, p))) for p in x))
    with pytest.raises(CloudError, match=rf"the nodes lie on a {shape} .*expected a {dim}D cloud"):
        read_cloud(path, dim=dim)
    x[:, -1] += 1e-3 * rng.random(500)   # a thin cloud, not a flat one: read
    path.write_text(("x,y\n" if dim == 2 else "x,y,z\n") + "\n".join(",".join(map(repr, map(float, p))) for p in x))
    assert read_cloud(path, dim=dim).x.shape == (500, dim)


@pytest.mark.parametrize("text, says", [
    # before: 'lies 0.5 from the origin ... dx = 0 (the domain's width is lost to rounding) ... shift them'
    ("x,y\n0.5,0.5\n", r"expected a cloud of more than one node \(the file holds one\)"),
    ("x,y,fixed\n0,0,0\n1,0,maybe\n0,1,1\n", r"a 'fixed' column of 0/1 or true/false \(data line 2 has 'maybe'\)"),
    # '1_0' was read as 10 by Python's float on the line-by-line path (another line sent the file there)
    ("x,y,fixed\n0,0,no\n1_0,0,0\n0,1,1\n", r"numbers in the x column \(data line 2 has '1_0'\)"),
], ids=["one-node", "flag", "underscore"])
def test_a_text_file_s_refusal_names_what_it_found(tmp_path, text, says):
    path = tmp_path / "c.csv"
    path.write_text(text)
    with pytest.raises(CloudError, match=says):
        read_cloud(path)


def test_vtu_of_no_points_and_point_data_of_two_columns(tmp_path):
    x = np.random.default_rng(0).random((20, 3))
    cells = [("vertex", np.arange(20)[:, None])]
    meshio.write(tmp_path / "two.vtu", meshio.Mesh(x, cells, point_data={"fixed": np.zeros((20, 2))}))
    with pytest.raises(CloudError, match=r"point data 'fixed' of one value a point \(it has shape \(20, 2\), 20 "):
        read_cloud(tmp_path / "two.vtu", dim=3)
    meshio.write(tmp_path / "none.vtu", meshio.Mesh(np.zeros((0, 3)), []))
    with pytest.raises(CloudError, match=r"expected points \(the file has none\)"):   # meshio: need at least one array
        read_cloud(tmp_path / "none.vtu")


def test_pysph_hdf5_of_empty_positions_and_of_two_particle_arrays(tmp_path, cloud):
    h5py = pytest.importorskip("h5py")

    def dump(path, groups):
        with h5py.File(path, "w") as f:
            for name, props in groups.items():
                arr = f.create_group(f"particles/{name}/arrays")
                for k, v in props.items():
                    arr.create_dataset(k, data=v)

    dump(tmp_path / "empty.hdf5", {"fluid": {"x": np.zeros(0), "y": np.zeros(0)}})
    with pytest.raises(CloudError, match=r"'x' holds no particles \(shape \(0,\)\)"):   # before: lacks 'x'
        read_cloud(tmp_path / "empty.hdf5")
    wall = {"x": np.array([-0.1, 1.1]), "y": np.array([-0.1, 1.1])}
    dump(tmp_path / "two.hdf5", {"fluid": _pysph_arrays(cloud), "wall": wall})
    got = read_cloud(tmp_path / "two.hdf5", dim=2)   # the wall was dropped without a word
    assert len(got.x) == len(cloud.x) and "particle array not read: wall (read: 'fluid')" in got.notes


def test_pysph_npz_of_two_particle_arrays_says_which_it_read(tmp_path, cloud):
    arrays = _pysph_arrays(cloud)
    particles = {name: {"arrays": a, "properties": {}, "constants": {}, "output_property_arrays": []}
                 for name, a in (("fluid", arrays), ("wall", arrays), ("probe", arrays))}
    path = tmp_path / "fluid_100.npz"
    np.savez(path, version=2, particles=particles, solver_data={"t": 0.5})
    assert "particle arrays not read: probe, wall (read: 'fluid')" in read_cloud(path, dim=2).notes


# A hostile user's find (2026-12-25): `validate` passed these cloud files and `run` refused them (exit 2), some
# only once Taichi had started; a file of coordinates ~1e300 also printed NumPy's `RuntimeWarning: overflow
# encountered in reduce` first, and a unit square with one node at 1e7 was refused as lying "on a line". Both now
# refuse them, before anything is computed, with the message of readers.check_contents (or check_span).
_LATTICE = np.stack(np.meshgrid(*[np.linspace(0.025, 0.975, 20)] * 2), axis=-1).reshape(-1, 2)
_BAD_FILES = {
    "allfixed": (np.c_[_LATTICE, np.ones(400)], "x,y,fixed",
                 "every one of its 400 nodes is fixed: no moving node to compute on; expected some nodes with "
                 "fixed = 0 (or no fixed column: every node then moves)"),
    "negvol": (np.c_[_LATTICE, np.full(400, -1e-3)], "x,y,volume",
               "node 0 (0-based, in file order) has volume -0.001 (400 of 400 nodes); expected a positive finite "
               "volume"),
    "zerovol": (np.c_[_LATTICE, np.r_[np.full(7, 2e-3), 0.0, np.full(392, 2e-3)]], "x,y,volume",
                "node 7 (0-based, in file order) has volume 0.0 (1 of 400 nodes); expected a positive finite volume"),
    "nanvol": (np.c_[_LATTICE, np.full(400, np.nan)], "x,y,volume",
               "node 0 (0-based, in file order) has volume nan (400 of 400 nodes); expected a positive finite volume"),
    "huge": (_LATTICE * 1e300, "x,y",
             "its bounding box [[2.5e+298, 2.5e+298], [9.75e+299, 9.75e+299]] spans 9.5e+299; expected a domain at "
             "most 1e+30 across"),
    "hugeoff": (_LATTICE + 1e12, "x,y",
                "its bounding box [[1e+12, 1e+12], [1e+12, 1e+12]] (400 nodes) lies 1e+12 from the origin, where "
                "float64 resolves only steps of 0.00022 (eps |x|), more than 0.001 of the node spacing dx = 0.0475"),
    "tiny": (_LATTICE * 1e-300, "x,y",
             "its node spacing dx = (|box| / n)^(1/d) would be about 4.75e-302 (400 nodes in the bounding box "
             "[[2.5e-302, 2.5e-302], [9.75e-301, 9.75e-301]]), less than 1e-30"),
    "outlier": (np.r_[_LATTICE, [[1e7, 1e7]]], "x,y",
                "node 400 (0-based, in file order) at [10000000.0, 10000000.0] lies far from the others: 1.41e+07 "
                "from the nearest, while the other 400 span 0.95; its bounding box gives a node spacing "
                "(|box| / N)^(1/d) of 4.99e+05, against 0.0475 without it, and with it the nodes seem to lie on a "
                "line; expected every node near the others (remove it, or correct its coordinates)"),
}


@pytest.mark.filterwarnings("error::RuntimeWarning")   # no NumPy overflow warning on the way (huge)
@pytest.mark.parametrize("name", sorted(_BAD_FILES))
def test_validate_refuses_the_cloud_files_run_refuses_with_its_message(tmp_path, capsys, name):
    from taichi_sph.app.cli import main
    from taichi_sph.core.build import load_cloud

    rows, header, why = _BAD_FILES[name]
    path = tmp_path / f"{name}.csv"
    np.savetxt(path, rows, delimiter=",", header=header, comments="")
    scene = tmp_path / "s.yaml"
    scene.write_text(f"name: s\ncloud: {{layout: file, path: {path}}}\nstokes: {{}}\noutputs: {{image: false}}\n")
    said = f"cloud.path: {path}: {why}"
    assert main(["validate", str(scene)]) == 2
    assert said in capsys.readouterr().err
    assert main(["run", str(scene), "--out", str(tmp_path / "o")]) == 2
    assert said in capsys.readouterr().err
    assert not (tmp_path / "o").exists()
    with pytest.raises(CloudError) as got:   # the library's reader of a file cloud: the same check, not a copy
        load_cloud(path, 2)
    assert why in str(got.value)


def test_a_huge_file_cloud_inside_a_given_domain_is_left_to_the_domain_checks(tmp_path):
    """The bounding-box scale check is the run's only without a domain: with cloud.domain the nodes are checked
    against it instead (readers.check_contents, region)."""
    from taichi_sph.core.readers import check_cloud_file
    from taichi_sph.errors import SceneError

    path = tmp_path / "huge.csv"
    np.savetxt(path, _LATTICE * 1e300, delimiter=",", header="x,y", comments="")
    assert check_cloud_file(path, "", 2, domain=True) == 400
    with pytest.raises(SceneError, match=r"spans 9.5e\+299; expected a domain at most 1e\+30 across"):
        check_cloud_file(path, "", 2, domain=False)
