# A 3D part from a surface mesh (docs/domains.md): scenes/meshes/capsule.stl (a closed triangulated capsule,
# radius 0.25, length 0.5 + two half spheres), sampled once onto a grid of signed distances; 4000 Halton
# nodes inside, two fixed layers on its level sets, relaxed with the class gradient (FIRE), and the Stokes
# default of the three gradients. Pictures are (x, y) projections.
name: capsule_3d
dim: 3
runtime: {arch: auto, precision: f64, seed: 0}
cloud:
  layout: halton
  n: 4000
  boundary_layers: 2
  domain: {mesh: {path: meshes/capsule.stl}}
kernel: {name: wendland_c2, h_factor: 1.2}
relax: {gradient: class, threshold: 0.1, norm: max, method: fire, max_iterations: 1500, history_every: 5}
stokes: {gradients: [class, r0]}
outputs: {image: true, plots: true, vtk: true}
