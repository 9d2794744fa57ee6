"""Diffusion problems (paper §2.3-2.6): meshless Laplacians, Dirichlet elimination, solvers, manufactured solutions."""
