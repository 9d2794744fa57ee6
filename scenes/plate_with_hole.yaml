# A plate with a hole (docs/domains.md): the unit square minus the disc of radius 0.2 about its centre
# (CSG difference), 3000 Halton nodes, fixed layers that follow both the square's sides and the hole's
# circle, relaxed with the class gradient, Stokes default and the weak R1 Laplacian (u* = sin(πx) sin(πy)).
name: plate_with_hole
dim: 2
runtime: {arch: auto, precision: f64, seed: 0}
cloud:
  layout: halton
  n: 3000
  boundary_layers: auto
  domain:
    difference:
      - {box: {min: [0.0, 0.0], max: [1.0, 1.0]}}
      - {disc: {centre: [0.5, 0.5], radius: 0.2}}
kernel: {name: wendland_c2, h_factor: 1.2}
relax: {gradient: class, threshold: 0.05, norm: max, method: fire, max_iterations: 3000}
stokes: {gradients: [class, r0, r1]}
diffusion: {gradient: r1, laplacian: weak, solution: trig}
outputs: {image: true, plots: true, vtk: true}
