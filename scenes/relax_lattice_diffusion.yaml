# Does the lattice start change the diffusion result? The clouds of figures 7-9 (scenes/diffusion_convergence.yaml:
# Halton, two fixed layers, the weak Laplacian of eq. 16, u* = sin(πx) sin(πy)) relaxed by FIRE to the paper's
# thresholds 1, 0.5, 0.3 from the given cloud and from the lattice start (relax.start: lattice: the moving nodes
# beyond a band of two kernel supports at the walls placed one to one on one hexagonal lattice first; add
# lattice_band: 0 to relax for the start without the band), for each gradient. The study relax_methods reports the
# geometric mean over N of the error ratio (fire_lattice / fire) and both fitted orders per (gradient, threshold),
# and remakes figures 7-9 from each start's clouds. 126 runs; docs/relax.md, "A lattice start", reports the numbers.
name: relax_lattice_diffusion
dim: 2
runtime: {arch: auto, precision: f64, seed: 0}
cloud: {layout: halton, n: 2500, boundary_layers: 2}
kernel: {name: wendland_c2, h_factor: 1.2}
relax: {gradient: r1, threshold: 1.0, norm: max, method: fire, max_iterations: 50000, history_every: 50}
diffusion: {gradient: r1, laplacian: weak, solution: trig, solver: auto, tol: 1.0e-10}
sweep:
  "relax.gradient,diffusion.gradient": [[class, class], [r0, r0], [r1, r1]]
  relax.start: [given, lattice]
  relax.threshold: [1, 0.5, 0.3]
  cloud.n: [400, 900, 1600, 2500, 4900, 10000, 22500]
study: relax_methods
outputs: {image: false, plots: true, frames: false, gif: false, fields: false}
