# Does r1's class prelude change the diffusion result? The r1 clouds of figures 7-9 (as in
# scenes/relax_methods_diffusion.yaml: Halton, two fixed layers, the weak Laplacian of eq. 16, u* = sin(πx) sin(πy))
# relaxed to the paper's thresholds 1, 0.5, 0.3 by FIRE and by class then r1 on the active set (relax.prelude: class,
# opt-in: auto does not add it). The study relax_methods reports the geometric mean
# over N of the error ratio (active with the prelude / FIRE) and both fitted orders per threshold.
# 42 runs, about 2 minutes on two cores. docs/relax.md ("The class prelude of r1") reports the numbers.
name: relax_prelude_diffusion
dim: 2
runtime: {arch: auto, precision: f64, seed: 0}
cloud: {layout: halton, n: 2500, boundary_layers: 2}
kernel: {name: wendland_c2, h_factor: 1.2}
relax: {gradient: r1, threshold: 1.0, norm: max, method: fire, max_iterations: 50000, history_every: 50}
diffusion: {gradient: r1, laplacian: weak, solution: trig, solver: auto, tol: 1.0e-10}
sweep:
  "relax.method,relax.prelude": [[fire, none], [active, class]]
  relax.threshold: [1, 0.5, 0.3]
  cloud.n: [400, 900, 1600, 2500, 4900, 10000, 22500]
study: relax_methods
outputs: {image: false, plots: true, frames: false, gif: false, fields: false}
