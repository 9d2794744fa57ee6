# Figures 5-6 of the paper: the diffusion problem -Δu = s on the unit square with the manufactured
# solution u* = sin(πx) sin(πy), Dirichlet values u* on the two fixed layers, weak R1 Laplacian
# (eq. 16) on a 2500-node Halton cloud relaxed until max |grad^R1* 1| <= 0.5 (section 2.6).
# Writes diffusion.png (solution and signed error) and fields.npz (u, u*, error, source).
# Relative L2 error 8.8e-3 (max 2.8e-2; 2026-12-24); with relax.threshold: null (the raw Halton cloud, max|grad^R1*1|
# = 125) it is 0.96: poor compatibility, no accuracy (docs/diffusion.md).
name: diffusion_trig
dim: 2
runtime: {arch: auto, precision: f64, seed: 0}
cloud: {layout: halton, n: 2500, boundary_layers: 2}
kernel: {name: wendland_c2, h_factor: 1.2}
relax: {gradient: r1, threshold: 0.5, norm: max, method: fire, max_iterations: 20000, cache: true}
stokes: {gradients: [class, r0, r1]}
diffusion: {gradient: r1, laplacian: weak, solution: trig, solver: auto, tol: 1.0e-10}
outputs: {image: true, plots: true, fields: true}
