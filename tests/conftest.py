import pytest

from taichi_sph import runtime


@pytest.fixture(scope="session", autouse=True)
def ti_cpu_f64():
    """One Taichi runtime for the whole test session: CPU, f64 (tests that need f32 re-init and restore)."""
    return runtime.init(arch="cpu", precision="f64")
