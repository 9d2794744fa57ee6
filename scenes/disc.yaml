# A disc (docs/domains.md): 3000 Halton nodes inside the circle of radius 0.5 about (0.5, 0.5), auto fixed
# layers on the level sets (k - 1/2) dx outside it, relaxed with the class gradient (nodes kept inside by
# projection along the signed distance), the Stokes default of the three gradients and the weak R1
# Laplacian with u* = sin(πx) sin(πy) (Dirichlet values on the fixed nodes).
name: disc
dim: 2
runtime: {arch: auto, precision: f64, seed: 0}
cloud:
  layout: halton
  n: 3000
  boundary_layers: auto
  domain: {disc: {centre: [0.5, 0.5], radius: 0.5}}
kernel: {name: wendland_c2, h_factor: 1.2}
relax: {gradient: class, threshold: 0.05, norm: max, method: fire, max_iterations: 3000}
stokes: {gradients: [class, r0, r1]}
diffusion: {gradient: r1, laplacian: weak, solution: trig}
outputs: {image: true, plots: true, vtk: true}
