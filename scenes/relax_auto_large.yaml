# What the default relaxation gives on larger clouds (22 500, 40 000, 90 000 nodes): FIRE from the given cloud
# against relax.method: auto with relax.start: auto, which there places the nodes beyond the walls' band on one
# lattice and runs FIRE on an active set (the study files those runs as auto_lattice), for each gradient at the
# paper's thresholds 1, 0.5, 0.3; the weak error of each gradient's Laplacian against FIRE's. 54 runs, about 10-15
# minutes on two cores. docs/relax.md ("A lattice start") reports the numbers.
name: relax_auto_large
dim: 2
runtime: {arch: auto, precision: f64, seed: 0}
cloud: {layout: halton, n: 22500, boundary_layers: 2}
kernel: {name: wendland_c2, h_factor: 1.2}
relax: {gradient: r1, threshold: 1.0, norm: max, method: fire, max_iterations: 50000, history_every: 50}
diffusion: {gradient: r1, laplacian: weak, solution: trig, solver: auto, tol: 1.0e-10}
sweep:
  "relax.gradient,diffusion.gradient": [[class, class], [r0, r0], [r1, r1]]
  relax.method: [fire, auto]
  relax.threshold: [1, 0.5, 0.3]
  cloud.n: [22500, 40000, 90000]
study: relax_methods
outputs: {image: false, plots: true, frames: false, gif: false, fields: false}
