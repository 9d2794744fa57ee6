"""Meshless gradients, their duals, the Stokes default and the sparse export (paper eq. 2, 5-10, 19)."""

from taichi_sph.operators.gradients import GRADIENTS, Operators, SingularBError, gradient_id, stokes_stats

__all__ = ["GRADIENTS", "Operators", "SingularBError", "gradient_id", "stokes_stats"]
