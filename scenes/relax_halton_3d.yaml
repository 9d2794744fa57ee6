# Section 2.6 in 3D: 8000 Halton nodes in the unit cube with two fixed boundary layers, relaxed with FIRE
# for each gradient until the max-norm Stokes default is below 0.1. Pictures are (x, y) projections;
# relaxed_cloud.npz of each run can be loaded by another scene with layout: file.
name: relax_halton_3d
dim: 3
runtime: {arch: auto, precision: f64, seed: 0}
cloud: {layout: halton, n: 8000, boundary_layers: 2}
kernel: {name: wendland_c2, h_factor: 1.2}
relax: {gradient: class, threshold: 0.1, norm: max, max_iterations: 20000, method: fire, step: auto,
        history_every: 5}
stokes: {gradients: [class, r0, r1]}
sweep:
  relax.gradient: [class, r0, r1]
outputs: {image: true, plots: true}
