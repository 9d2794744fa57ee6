# Diffusion on a disc (docs/domains.md): h-convergence of -Δu = s with u* = sin(πx) sin(πy) on Halton
# clouds filling the disc of radius 0.5 about (0.5, 0.5), fixed layers on the level sets (k - 1/2) dx
# outside the circle (Dirichlet values u* there), the raw cloud (threshold null) and the cloud relaxed with
# R1 (FIRE, moving nodes kept inside by the signed distance) until the max-norm Stokes default is below 1 or 0.3;
# weak Laplacian (eq. 16) with R1. The study fits the orders (docs/domains.md reports them: about 2 after
# relaxation, as in the box). 15 runs; a few minutes on two cores.
name: disc_convergence
dim: 2
runtime: {arch: auto, precision: f64, seed: 0}
cloud:
  layout: halton
  n: 1000
  boundary_layers: auto
  domain: {disc: {centre: [0.5, 0.5], radius: 0.5}}
kernel: {name: wendland_c2, h_factor: 1.2}
relax: {gradient: r1, threshold: 1.0, norm: max, method: fire, max_iterations: 20000}
diffusion: {gradient: r1, laplacian: weak, solution: trig, solver: auto, tol: 1.0e-10}
sweep:
  "relax.gradient,diffusion.gradient": [[r1, r1]]
  relax.threshold: [null, 1.0, 0.3]
  cloud.n: [400, 800, 1600, 3200, 6400]
study: diffusion_convergence
outputs: {image: false, plots: true}
