"""Compatibility relaxation (paper §2.6): move the free nodes until the Stokes default is below a threshold."""

from taichi_sph.relax.relaxation import RelaxResult, relax_cloud

__all__ = ["RelaxResult", "relax_cloud"]
