"""Post-processing of sweeps: power-law fits, the diffusion convergence and the advection gamma-h studies."""
