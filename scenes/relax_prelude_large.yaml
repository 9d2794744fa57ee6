# r1's class prelude at the sizes where its clouds lost accuracy: scenes/relax_prelude_diffusion.yaml on 22 500,
# 40 000 and 90 000 nodes (FIRE against class then r1 on the active set, then the smooth correction; thresholds 1,
# 0.5, 0.3). The study relax_methods reports the geometric mean over N of the error ratio and both fitted orders.
# 18 runs, about 6 minutes on two cores. docs/relax.md ("The smooth correction") reports the numbers;
# docs/data/relax_prelude_large/ holds them.
name: relax_prelude_large
dim: 2
runtime: {arch: auto, precision: f64, seed: 0}
cloud: {layout: halton, n: 2500, boundary_layers: 2}
kernel: {name: wendland_c2, h_factor: 1.2}
relax: {gradient: r1, threshold: 1.0, norm: max, method: fire, max_iterations: 50000, history_every: 50}
diffusion: {gradient: r1, laplacian: weak, solution: trig, solver: auto, tol: 1.0e-10}
sweep:
  "relax.method,relax.prelude": [[fire, none], [active, class]]
  relax.threshold: [1, 0.5, 0.3]
  cloud.n: [22500, 40000, 90000]
study: relax_methods
outputs: {image: false, plots: true, frames: false, gif: false, fields: false}
