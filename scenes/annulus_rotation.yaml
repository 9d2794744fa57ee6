# An annulus (docs/domains.md): the disc of radius 0.5 minus the disc of radius 0.2 about (0.5, 0.5),
# 2000 Halton nodes advected by the solid-body rotation about the centre (tangent to both circles) with the
# ALE term gamma grad^class* 1, reversed at t = 1: the walls keep the nodes inside by the SDF normal.
name: annulus_rotation
dim: 2
runtime: {arch: auto, precision: f64, seed: 0}
cloud:
  layout: halton
  n: 2000
  boundary_layers: auto
  domain:
    difference:
      - {disc: {centre: [0.5, 0.5], radius: 0.5}}
      - {disc: {centre: [0.5, 0.5], radius: 0.2}}
kernel: {name: wendland_c2, h_factor: 1.2}
advect:
  velocity: {name: solid_rotation, amplitude: 1.0, reverse_at: 1.0}
  t_end: 2.0
  gamma: 0.05
  integrator: rk4
  frames_every: 0
  stokes_every: 0.1
outputs: {image: true, plots: true, vtk: true}
