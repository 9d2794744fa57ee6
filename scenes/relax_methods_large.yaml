# The study of scenes/relax_methods_diffusion.yaml on larger clouds (22 500, 40 000, 90 000 nodes), where the active
# set is far from the whole cloud: FIRE against FIRE on an active set for each gradient at thresholds 1, 0.5, 0.3,
# the weak R1/class/r0 error of each against FIRE's. 54 runs, about 10-15 minutes on two cores. docs/relax.md
# ("r1's level at threshold 1") reports the numbers.
name: relax_methods_large
dim: 2
runtime: {arch: auto, precision: f64, seed: 0}
cloud: {layout: halton, n: 2500, boundary_layers: 2}
kernel: {name: wendland_c2, h_factor: 1.2}
relax: {gradient: r1, threshold: 1.0, norm: max, method: fire, max_iterations: 50000, history_every: 50}
diffusion: {gradient: r1, laplacian: weak, solution: trig, solver: auto, tol: 1.0e-10}
sweep:
  "relax.gradient,diffusion.gradient": [[class, class], [r0, r0], [r1, r1]]
  relax.method: [fire, active]
  relax.threshold: [1, 0.5, 0.3]
  cloud.n: [22500, 40000, 90000]
study: relax_methods
outputs: {image: false, plots: true, frames: false, gif: false, fields: false}
