"""Peak memory of whole runs against the budget's estimate (taichi_sph.app.budget), one process per case.

    python benchmarks/bench_memory.py                              # the cases of docs/bad_input.md, "Budgets"
    python benchmarks/bench_memory.py --cases cloud,diffusion_cg --sizes 2:1e5,3:1e4
    python benchmarks/bench_memory.py --list                       # the case names
    python benchmarks/bench_memory.py --cases mesh_box,mesh_ico5,mesh_ico6,mesh_ico7,mesh_ico8 --sizes 3:2e3
    python benchmarks/bench_memory.py --cases cloud,stokes,advect --sizes 2:1e6 --h-factor 3   # a wide kernel
    python benchmarks/bench_memory.py --cases cloud,stokes --sizes 2:1e6 --precision f32

Each case writes a scene (a Halton cloud of N interior nodes, two fixed layers, Wendland C2, h = 1.2 dx (--h-factor),
CPU, f64 (--precision),
outputs at their defaults unless the case says; a ``mesh_`` case puts the cloud in the unit box or, for
``mesh_icoK``, in ``trimesh.creation.icosphere(K, radius=0.5)`` centred in it, a binary STL written beside the
scene, 3D only) and runs ``python -m taichi_sph run SCENE --out DIR`` as a child
process; the peak is the child's ru_maxrss (os.wait4: that process alone, Taichi's allocations included). The
estimate is ``budget.estimate(scene).total``, computed here without Taichi. A ratio estimate / peak below 1 is an
estimate that is not an upper bound; the budget aims at 1 to 1.5 on uniform clouds. Cases run one at a time (a
peak is only that process's if nothing else is heavy).
"""

from __future__ import annotations

import argparse
import json
import re
import os
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

from harness import ROOT, machine, machine_line, markdown_header, markdown_row

GIB = 2**30
ADVECT = {"t_end": 0.003, "frames_every": 0.001, "stokes_every": 0.001}   # rk4, dt auto: a few steps
# each case: the scene's sections beyond the cloud (short runs: memory peaks early)
CASES = {
    "cloud": {},
    "relax_class": {"relax": {"gradient": "class", "threshold": 1e-9, "max_iterations": 20}},
    "relax_r1": {"relax": {"gradient": "r1", "threshold": 1e-9, "max_iterations": 20}},
    "relax_fire": {"relax": {"gradient": "class", "method": "fire", "threshold": 1e-9, "max_iterations": 20}},
    "relax_lattice": {"relax": {"gradient": "class", "start": "lattice", "threshold": 1e-9, "max_iterations": 20}},
    "stokes": {"stokes": {"gradients": ["class", "r0", "r1"]}},
    "diffusion_cg": {"diffusion": {"solver": "cg", "maxiter": 50}},
    "diffusion_auto": {"diffusion": {"maxiter": 50}},
    "diffusion_direct": {"diffusion": {"solver": "direct"}},
    "diffusion_strong_direct": {"diffusion": {"laplacian": "strong", "solver": "direct"}},
    "diffusion_strong": {"diffusion": {"laplacian": "strong", "solver": "gmres", "maxiter": 50}},
    "diffusion_fm": {"diffusion": {"laplacian": "fatehi_manzari", "solver": "cg", "maxiter": 50}},
    "advect": {"advect": ADVECT,
               "outputs": {"gif": False}},
    "advect_gif": {"advect": ADVECT,
                   "outputs": {"gif": True}},
    "advect_dopri5": {"advect": dict(ADVECT, t_end=0.001, integrator="dopri5", gamma=0.05)},
    "advect_rkc": {"advect": dict(ADVECT, integrator="rkc", gamma=0.05)},
    "all": {"relax": {"gradient": "class", "threshold": 1e-9, "max_iterations": 20},
            "stokes": {"gradients": ["class", "r0", "r1"]}, "diffusion": {"solver": "cg", "maxiter": 50},
            "advect": {"t_end": 0.02, "dt": 0.005, "frames_every": 0.01, "stokes_every": 0.01}},
}
MESH_STOKES = {"stokes": {"gradients": ["class"]}, "outputs": {"image": False, "plots": False}}
CASES["mesh_box"] = MESH_STOKES
CASES.update({f"mesh_ico{k}": MESH_STOKES for k in (5, 6, 7, 8)})   # 20 480 to 1 310 720 triangles
ENV = dict(os.environ, PYTHONPATH=str(ROOT) + os.pathsep + os.environ.get("PYTHONPATH", ""))
DEFAULT_SIZES = "2:1e5,2:3e5,2:1e6,3:1e4,3:1e5"


def icosphere(work: Path, subdivisions: int) -> str:
    """The sphere of radius 0.5 centred in the unit box, as a binary STL in ``work``: its file name. Made by a child
    process, as :func:`estimate` runs in one."""
    path = work / f"ico{subdivisions}.stl"
    if not path.exists():
        subprocess.run([sys.executable, "-c", "import sys, trimesh; m = trimesh.creation.icosphere("
                        "subdivisions=int(sys.argv[1]), radius=0.5); m.apply_translation([0.5, 0.5, 0.5]); "
                        "m.export(sys.argv[2])", str(subdivisions), str(path)], check=True)
    return path.name


def scene(name: str, dim: int, n: int, work: Path, h_factor: float = 1.2, precision: str = "f64") -> dict:
    data = {"name": f"mem_{name}_{dim}d_{n}", "dim": dim, "runtime": {"arch": "cpu", "precision": precision, "seed": 0},
            "cloud": {"layout": "halton", "n": n, "boundary_layers": 2},
            "kernel": {"name": "wendland_c2", "h_factor": h_factor}}
    if name.startswith("mesh_ico"):
        data["cloud"]["domain"] = {"mesh": {"path": icosphere(work, int(name[len("mesh_ico"):]))}}
    for key, value in CASES[name].items():
        data[key] = {**data.get(key, {}), **value}
    if "advect" in data and dim == 3:
        data["advect"]["velocity"] = {"name": "taylor_green_3d"}
    return data


def estimate(path: Path) -> dict:
    """``budget.estimate`` of the scene, in a child process: loading a scene reads its mesh, and a child forked from
    a parent that held one would count the parent's pages in its ru_maxrss (Linux keeps the peak from before exec)."""
    code = ("import json, sys; from taichi_sph.app import budget; from taichi_sph.app.scene import load_scene; "
            "e = budget.estimate(load_scene(sys.argv[1])); print(json.dumps({'total': e.total, 'terms': e.terms}))")
    done = subprocess.run([sys.executable, "-c", code, str(path)], capture_output=True, text=True, check=True,
                          cwd=path.parent, env=ENV)
    return json.loads(done.stdout.splitlines()[-1])


def run_one(name: str, dim: int, n: int, work: Path, timeout: float, h_factor: float = 1.2,
            precision: str = "f64") -> dict:
    """One case in a child process: its peak RSS, its wall time, the estimate and its terms."""
    import yaml

    path = work / f"{name}_{dim}d_{n}.yaml"
    path.write_text(yaml.safe_dump(scene(name, dim, n, work, h_factor, precision)))
    est = estimate(path)
    out = work / f"out_{name}_{dim}d_{n}"
    t0 = time.perf_counter()
    with open(work / f"{name}_{dim}d_{n}.log", "w") as log:
        proc = subprocess.Popen([sys.executable, "-m", "taichi_sph", "run", str(path), "--out", str(out), "--force"],
                                stdout=log, stderr=subprocess.STDOUT, cwd=work, env=ENV)
        timer = threading.Timer(timeout, proc.kill)   # wait4 reaps the child itself (Popen.wait would first)
        timer.start()
        _, status, usage = os.wait4(proc.pid, 0)
        timer.cancel()
        proc.returncode = os.waitstatus_to_exitcode(status)
    wall = time.perf_counter() - t0
    rc = proc.returncode
    log = (work / f"{name}_{dim}d_{n}.log").read_text()
    nnz = re.findall(r"([0-9.]+) nonzeros per row", log)   # the diffusion stage's matrix, as the run logs it
    return {"case": name, "dim": dim, "n": n, "h_factor": h_factor, "precision": precision, "rc": rc,
            "wall_s": round(wall, 1), "peak": usage.ru_maxrss * 1024,
            "estimate": est["total"], "nonzeros_per_row": float(nnz[0]) if nnz else None,
            "terms": {k: round(v / GIB, 3) for k, v in est["terms"].items()}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--cases", default=",".join(c for c in CASES if not c.startswith("mesh_")),
                    help="comma-separated case names (--list; the mesh_ cases only when named)")
    ap.add_argument("--sizes", default=DEFAULT_SIZES, help="comma-separated dim:N, e.g. 2:1e5,3:1e4")
    ap.add_argument("--h-factor", type=float, default=1.2, help="kernel.h_factor of every case (h = this many dx)")
    ap.add_argument("--precision", choices=["f64", "f32"], default="f64", help="runtime.precision of every case")
    ap.add_argument("--timeout", type=float, default=600.0, help="seconds per case")
    ap.add_argument("--json", help="append each result as a JSON line to this file")
    ap.add_argument("--list", action="store_true", help="print the case names and exit")
    args = ap.parse_args()
    if args.list:
        print("\n".join(CASES))
        return
    cases = args.cases.split(",")
    unknown = [c for c in cases if c not in CASES]
    if unknown:
        ap.error(f"--cases: unknown {', '.join(unknown)} (known: {', '.join(CASES)})")
    sizes = [(int(s.split(":")[0]), int(float(s.split(":")[1]))) for s in args.sizes.split(",")]
    before = machine()
    print(markdown_header(["case", "dim", "N", "peak GiB", "estimate GiB", "estimate / peak", "wall s", "exit"],
                          ["---", "---:", "---:", "---:", "---:", "---:", "---:", "---:"]), flush=True)
    with tempfile.TemporaryDirectory(prefix="bench_memory_") as tmp:
        for dim, n in sizes:
            for name in cases:
                if name.startswith("mesh_") and dim != 3:
                    continue
                r = run_one(name, dim, n, Path(tmp), args.timeout, args.h_factor, args.precision)
                print(markdown_row([name, dim, f"{n:.0e}", f"{r['peak'] / GIB:.2f}", f"{r['estimate'] / GIB:.2f}",
                                    f"{r['estimate'] / r['peak']:.2f}", r["wall_s"], r["rc"]]), flush=True)
                if args.json:
                    with open(args.json, "a") as fh:
                        fh.write(json.dumps(r) + "\n")
    print(machine_line(before, machine()))


if __name__ == "__main__":
    sys.path.insert(0, str(ROOT))
    main()
