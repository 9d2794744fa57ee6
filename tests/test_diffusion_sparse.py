"""The Taichi CSR kernels and the AMG fine level (taichi_sph.diffusion.sparse, .amg) against SciPy and pyamg:
products to round-off, Gauss-Seidel sweeps equal to pyamg's, the same hierarchy, the same CG solution, and
results bitwise equal from run to run and whatever the thread count."""

import json
import subprocess
import sys

import numpy as np
import pytest
import scipy.sparse as sp

from taichi_sph.core.cloud import Cloud
from taichi_sph.core.layouts import make_cloud
from taichi_sph.diffusion import amg, laplacians as D, solutions as U, solvers as S, sparse as T
from taichi_sph.operators.gradients import Operators


def _weak(n=2500, layout="halton", seed=3):
    arrays = make_cloud(layout, 2, n, [[0.0, 0.0], [1.0, 1.0]], layers=2, seed=seed)
    cloud = Cloud(arrays)
    cloud.rebuild()
    sol = U.solution("trig", 2)
    x = cloud.positions()
    return D.weak_system(Operators(cloud), "r1", sol.source(x), sol.u(x))


@pytest.fixture(scope="module")
def weak():
    return _weak()


def test_products_match_scipy_and_repeat_bitwise(weak):
    k = weak.matrix
    a = T.Csr.of(k)
    assert a.data is k.data or np.shares_memory(a.data, k.data)          # no copy of an int32 float64 CSR
    v = np.random.default_rng(0).standard_normal(k.shape[0])
    ref = k @ v
    scale = np.abs(k).sum(axis=1).A1 * np.abs(v).max()
    assert np.all(np.abs(a @ v - ref) <= 1e-14 * scale)
    assert np.array_equal(a @ v, a @ v)
    y = np.ones_like(v)
    a.add_matvec(v, y)
    assert np.all(np.abs(y - (1.0 + ref)) <= 1e-14 * (scale + 1.0))
    assert np.all(np.abs(a.residual(v, ref)) <= 1e-14 * scale)
    a32 = T.Csr.of(k, np.float32)                                     # float32 storage, float64 sums
    k32 = sp.csr_matrix(k, dtype=np.float32).astype(np.float64)
    assert np.all(np.abs(a32 @ v - k32 @ v) <= 1e-14 * scale)
    assert np.allclose(a.abs_row_sums(), np.abs(k).sum(axis=1).A1, rtol=1e-14, atol=0)


def test_cast_equals_numpy_astype():
    v = np.random.default_rng(6).standard_normal(10_000) * 1e3
    assert np.array_equal(T.cast(v, np.float32), v.astype(np.float32))
    assert T.cast(v, np.float64) is v


def test_gauss_seidel_one_chunk_equals_pyamg(weak):
    """With one chunk the hybrid sweep is Gauss-Seidel: pyamg's forward and backward sweeps to float32 round-off;
    from_zero equals a forward sweep from x = 0; several chunks stay deterministic."""
    from pyamg.relaxation.relaxation import gauss_seidel

    k32 = sp.csr_matrix(weak.matrix, dtype=np.float32)
    a = T.Csr.of(k32)
    n = k32.shape[0]
    b = np.random.default_rng(1).standard_normal(n).astype(np.float32)
    gs = T.GaussSeidel.on(a, rows=n)
    x = gs.from_zero(b)
    x_ref = np.zeros(n, np.float32)
    gauss_seidel(k32, x_ref, b, iterations=1, sweep="forward")
    assert np.abs(x - x_ref).max() <= 1e-5 * np.abs(x_ref).max()
    x_sweep = np.zeros(n, np.float32)
    gs.sweep(x_sweep, b, backward=False)
    assert np.abs(x_sweep - x).max() <= 1e-6 * np.abs(x).max()
    gs.sweep(x, b, backward=True)
    gauss_seidel(k32, x_ref, b, iterations=1, sweep="backward")
    assert np.abs(x - x_ref).max() <= 1e-5 * np.abs(x_ref).max()
    hybrid = T.GaussSeidel.on(a, rows=512)
    assert len(hybrid.chunks) > 3
    assert np.array_equal(hybrid.from_zero(b), hybrid.from_zero(b))


@pytest.mark.parametrize("chunks", [2, 3])
def test_hybrid_sweep_is_gauss_seidel_per_chunk(weak, chunks):
    """From x = 0 the hybrid forward sweep is Gauss-Seidel on each chunk's diagonal block (pyamg's, to float32
    round-off), whichever thread ran which piece: with 3 chunks Taichi's two blocks of the sweep's loop split the
    middle chunk, whose second half waits for its first (a race would leave zeros in it); the same bits twice."""
    from pyamg.relaxation.relaxation import gauss_seidel

    k32 = sp.csr_matrix(weak.matrix, dtype=np.float32)
    n = k32.shape[0]
    b = np.random.default_rng(5).standard_normal(n).astype(np.float32)
    gs = T.GaussSeidel.on(T.Csr.of(k32), rows=-(-n // chunks))
    assert len(gs.chunks) == chunks + 1
    x = gs.from_zero(b)
    for lo, hi in zip(gs.chunks[:-1], gs.chunks[1:]):
        ref = np.zeros(hi - lo, np.float32)
        gauss_seidel(sp.csr_matrix(k32[lo:hi, lo:hi]), ref, b[lo:hi], iterations=1, sweep="forward")
        assert np.abs(x[lo:hi] - ref).max() <= 1e-5 * np.abs(ref).max()
    assert np.array_equal(x, gs.from_zero(b))
    y, y_again = x.copy(), x.copy()
    gs.sweep(y, b, backward=True)
    gs.sweep(y_again, b, backward=True)
    assert np.array_equal(y, y_again)


_NO_WAIT = """
import sys
import numpy as np
import scipy.sparse as sp
from taichi_sph import runtime
runtime.init("cpu", "f64")
from taichi_sph.diffusion import sparse as T
T.SPIN_LIMIT = 0              # before the sweep kernel compiles: every wait gives up at once
k = sp.diags([-1.0, 2.5, -1.0], [-1, 0, 1], shape=(5000, 5000), format="csr")
gs = T.GaussSeidel.on(T.Csr.of(k), rows=2500)
try:
    gs.from_zero(np.ones(5000))
except RuntimeError as exc:
    print("REFUSED", exc)
"""


def test_a_sweep_that_cannot_wait_fails_instead_of_hanging():
    """A piece that gives up waiting for its chunk's previous one (a scheduler this module does not expect) makes
    the sweep raise, naming the fix, rather than spin forever or return a wrong sweep silently."""
    out = subprocess.run([sys.executable, "-c", _NO_WAIT], capture_output=True, text=True, timeout=300, check=True)
    assert "REFUSED" in out.stdout and "one chunk" in out.stdout


def test_hierarchy_equals_pyamg(weak):
    """The fine level's P and the coarse operator equal pyamg's (same settings) to float32 round-off."""
    k = weak.matrix
    _, ref = S.amg_preconditioner(k, True, np.float32)
    fine, coarse = amg.hierarchy(k, np.float32)
    p = sp.csr_matrix((fine.p.data, fine.p.indices, fine.p.indptr), shape=fine.p.shape)
    p_ref = ref.levels[0].P
    assert p.shape == p_ref.shape and abs(p - p_ref).max() <= 1e-6 * abs(p_ref).max()
    a_c = ref.levels[1].A
    assert abs(coarse.levels[0].A - a_c).max() <= 1e-5 * abs(a_c).max()
    assert len(coarse.levels) == len(ref.levels) - 1


def test_cycle_is_symmetric_positive(weak):
    m, _ = S.fine_amg_preconditioner(weak.matrix)
    rng = np.random.default_rng(2)
    u, w = rng.standard_normal((2, weak.matrix.shape[0]))
    assert abs(u @ m(w) - w @ m(u)) <= 1e-5 * abs(u @ m(w)) and u @ m(u) > 0


def test_taichi_cg_same_solution_as_pyamg_and_bitwise_repeatable(weak):
    k, b = weak.matrix, weak.rhs
    x_ref, info_ref = S.solve(k, b, "cg", tol=1e-10, symmetric=True, backend="pyamg")
    x, info = S.solve(k, b, "cg", tol=1e-10, symmetric=True)
    x_again, _ = S.solve(k, b, "cg", tol=1e-10, symmetric=True, backend="taichi")
    assert info["backend"] == "taichi" and info_ref["backend"] == "pyamg"
    assert info["converged"] and info_ref["converged"]
    assert info["iterations"] <= 1.6 * info_ref["iterations"]         # one sweep before and after: more, cheaper
    assert np.linalg.norm(x - x_ref) <= 1e-7 * np.linalg.norm(x_ref)
    assert np.array_equal(x, x_again)
    with pytest.raises(ValueError, match="symmetric"):
        S.solve(k, b, "gmres", symmetric=False, backend="taichi")


_ONE_THREAD = """
import json, sys
import numpy as np
import taichi as ti
from taichi_sph import runtime
runtime.init("cpu", "f64")
ti.reset()
ti.init(arch=ti.cpu, default_fp=ti.f64, default_ip=ti.i32, cpu_max_num_threads=1, log_level="error")
sys.path.insert(0, sys.argv[1])
from test_diffusion_sparse import _weak
from taichi_sph.diffusion import solvers as S
system = _weak(1600, "jittered", 0)
x, info = S.solve(system.matrix, system.rhs, "cg", tol=1e-10, symmetric=True, backend="taichi")
print(json.dumps([x.tobytes().hex(), info["iterations"]]))
"""


def test_solve_independent_of_the_thread_count(tmp_path):
    """The same bits with one thread (a fresh process) as with the session's threads: no order varies."""
    from pathlib import Path

    system = _weak(1600, "jittered", 0)
    x, info = S.solve(system.matrix, system.rhs, "cg", tol=1e-10, symmetric=True, backend="taichi")
    out = subprocess.run([sys.executable, "-c", _ONE_THREAD, str(Path(__file__).parent)], capture_output=True,
                         text=True, timeout=300, check=True)
    bits, iterations = json.loads(out.stdout.strip().splitlines()[-1])
    assert iterations == info["iterations"] and bits == x.tobytes().hex()


@pytest.mark.parametrize("l1", [False, True])
def test_residual_after_a_sweep_equals_the_full_residual(weak, l1):
    k32 = sp.csr_matrix(weak.matrix, dtype=np.float32)
    a = T.Csr.of(k32)
    b = np.random.default_rng(4).standard_normal(k32.shape[0]).astype(np.float32)
    gs = T.GaussSeidel.on(a, rows=700, l1=l1)
    x = gs.from_zero(b)
    scale = np.abs(b).max()
    assert np.abs(gs.residual_after(x, from_zero=True) - a.residual(x, b)).max() <= 1e-5 * scale
    gs.sweep(x, b, backward=True)
    assert np.abs(gs.residual_after(x, from_zero=False) - a.residual(x, b)).max() <= 1e-5 * scale


@pytest.mark.parametrize("n", [0, 1, 2, 3])
def test_tiny_systems_sweep_and_solve(n):
    """The fine level's two chunks degenerate gracefully: no rows, one row (one chunk), a chunk of one row."""
    k = sp.csr_matrix((0, 0)) if n == 0 else sp.csr_matrix(2.5 * sp.eye(n) - sp.eye(n, k=1) - sp.eye(n, k=-1))
    k.sort_indices()
    gs = T.GaussSeidel.on(T.Csr.of(k), rows=max(1, -(-n // amg.SMOOTHER_CHUNKS)))
    b = np.ones(n)
    x = gs.from_zero(b)
    ref = np.zeros(n)
    for r in range(n):                       # forward Gauss-Seidel from zero within each chunk, by hand
        lo = gs.chunks[np.searchsorted(gs.chunks, r, side="right") - 1]
        ref[r] = (b[r] - sum(k[r, j] * ref[j] for j in range(lo, r))) / k[r, r]
    assert np.allclose(x, ref, rtol=1e-14, atol=0)
    if n:
        u, info = S.solve(k, b, "cg", tol=1e-10, symmetric=True, backend="taichi")
        assert info["converged"] and np.abs(k @ u - b).max() <= 1e-9


def _weak_nd(dim, n, layout="halton"):
    cloud = Cloud(make_cloud(layout, dim, n, [[0.0] * dim, [1.0] * dim], layers=2, seed=0))
    cloud.rebuild()
    sol = U.solution("trig", dim)
    x = cloud.positions()
    return D.assemble(Operators(cloud), "weak", "r1", sol.source(x), sol.u(x))


def test_border_share_counts_the_rows_that_read_another_chunk(weak):
    a = T.Csr.of(weak.matrix)
    n = a.shape[0]
    gs = T.GaussSeidel.on(a, rows=-(-n // 2))
    k = weak.matrix.tocsr()
    rows = np.repeat(np.arange(n), np.diff(k.indptr))
    cross = (rows < -(-n // 2)) != (k.indices < -(-n // 2))
    assert gs.border_share == pytest.approx(len(np.unique(rows[cross])) / n, abs=0)
    assert 0 < gs.border_share < 1 and T.GaussSeidel.on(a).border_share == 0.0


def test_the_taichi_fine_level_converges_in_3d():
    """3D weak R1 on 1e4 raw Halton nodes: two plain chunks left CG at 583 iterations (600 not converged at 3e4
    and 1e5), against pyamg's 18; 41 % of the rows read the other chunk there, so the fine level takes one chunk."""
    system = _weak_nd(3, 10_000)
    assert T.GaussSeidel.on(T.Csr.of(system.matrix), rows=-(-system.matrix.shape[0] // 2)).border_share > amg.BORDER_LIMIT
    _, ours = S.solve(system.matrix, system.rhs, "cg", tol=1e-8, maxiter=300, symmetric=True, backend="taichi")
    _, ref = S.solve(system.matrix, system.rhs, "cg", tol=1e-8, maxiter=300, symmetric=True, backend="pyamg")
    assert ours["converged"] and ref["converged"]
    assert ours["iterations"] <= 2 * ref["iterations"], (ours["iterations"], ref["iterations"])


def test_two_chunks_cost_few_iterations_on_a_raw_halton_system(monkeypatch):
    """2D raw Halton 4e4: one chunk 37 CG iterations, two plain chunks 58 (104 for 39 at 1e5); with the l1
    divisors on the border rows two chunks stay within 1.3 times one chunk's count."""
    system = _weak_nd(2, 40_000)
    assert amg.smoother(T.Csr.of(system.matrix)).border_share == 0.0   # below CHUNK_ROWS: one chunk
    _, one = S.solve(system.matrix, system.rhs, "cg", tol=1e-8, maxiter=300, symmetric=True, backend="taichi")
    monkeypatch.setattr(amg, "CHUNK_ROWS", 0)   # two chunks, as from 5e5 rows
    assert amg.smoother(T.Csr.of(system.matrix)).border_share > 0.0
    _, two = S.solve(system.matrix, system.rhs, "cg", tol=1e-8, maxiter=300, symmetric=True, backend="taichi")
    assert two["converged"] and one["converged"]
    assert two["iterations"] <= 1.3 * one["iterations"], (two["iterations"], one["iterations"])


def test_a_cg_breakdown_keeps_its_last_iterate_and_a_tolerance_below_round_off_is_refused():
    """tol 1e-300 ran CG into round-off until p.Ap <= 0 at iteration 309, and the solve then returned u = 0 (error 1.0)
    blaming the matrix; maxiter 1 did better (a hostile user's find, 2026-12-25)."""
    system = _weak_nd(2, 2500)
    x, info = S.krylov(system.matrix, system.rhs, "cg", tol=1e-300, maxiter=2000, backend="taichi")
    assert not info["converged"] and "broke down" in info["note"] and info["iterations"] > 10
    assert np.any(x != 0) and info["residual"] < 1e-12   # the iterate round-off stopped at, not zeros
    with pytest.raises(ValueError, match=r"diffusion.tol: expected a relative residual from 1e-15"):
        S.solve(system.matrix, system.rhs, "cg", tol=1e-300, symmetric=True)
