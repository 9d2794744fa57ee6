"""Compatibility relaxation (paper §2.6): move the free nodes until the Stokes default is below a threshold."""

from taichi_sph.relax.problem import RelaxProblem
from taichi_sph.relax.relaxation import METHODS, RelaxResult, relax_cloud

__all__ = ["METHODS", "RelaxProblem", "RelaxResult", "relax_cloud"]
