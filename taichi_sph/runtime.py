"""Explicit Taichi initialisation: arch and precision are chosen here, never at import."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

ARCHS = ("auto", "cpu", "cuda", "vulkan")
PRECISIONS = ("f32", "f64")


@dataclass(frozen=True)
class Runtime:
    arch: str        # the backend Taichi actually runs on: "cpu", "cuda", "vulkan"
    precision: str   # "f32" or "f64"

    @property
    def real(self) -> type:
        """NumPy dtype of every real field."""
        return np.float64 if self.precision == "f64" else np.float32


_current: Runtime | None = None


def init(arch: str = "auto", precision: str = "f64", seed: int = 0, verbose: bool = False,
         quiet: bool = False) -> Runtime:
    """Initialise Taichi once; a later call with another arch or precision resets it (old fields become invalid),
    one with the same returns the runtime as it is (``seed`` seeds Taichi's ti.random, which no kernel of the
    package uses: the clouds' randomness is NumPy's, seeded by the scene).

    ``auto`` tries CUDA, then Vulkan, and falls back to the CPU; the arch obtained is returned.
    """
    global _current
    import taichi as ti

    if arch not in ARCHS:
        raise ValueError(f"arch: expected one of {', '.join(ARCHS)}, got {arch!r}")
    if precision not in PRECISIONS:
        raise ValueError(f"precision: expected one of {', '.join(PRECISIONS)}, got {precision!r}")
    if _current is not None and _current.precision == precision and arch in ("auto", _current.arch):
        return _current
    if _current is not None:
        ti.reset()
    from taichi.lang.misc import is_arch_supported

    fp = ti.f64 if precision == "f64" else ti.f32
    backends = {"cpu": ti.cpu, "cuda": ti.cuda, "vulkan": ti.vulkan}
    if arch == "auto":   # a machine without a GPU is not worth a warning ("libcuda.so lib not found")
        ti.set_logging_level(ti.INFO if verbose else ti.ERROR)
        got = next((name for name in ("cuda", "vulkan") if is_arch_supported(backends[name])), "cpu")
    elif arch != "cpu" and not is_arch_supported(backends[arch]):
        raise RuntimeError(f"arch {arch!r} is not available on this machine (use arch 'cpu' or 'auto'; on the "
                           "command line --arch cpu or auto)")
    else:
        got = arch
    ti.init(arch=backends[got], default_fp=fp, default_ip=ti.i32, random_seed=seed,
            log_level="info" if verbose else ("error" if quiet else "warn"))
    got = _arch_name(ti.lang.impl.current_cfg().arch)
    _current = Runtime(arch=got, precision=precision)
    return _current


def current() -> Runtime:
    """The runtime set by :func:`init`; raises if Taichi was not initialised."""
    if _current is None:
        raise RuntimeError("Taichi is not initialised: call taichi_sph.runtime.init(arch, precision) first")
    return _current


def _arch_name(arch) -> str:
    name = str(arch).split(".")[-1]
    return {"x64": "cpu", "arm64": "cpu"}.get(name, name)
