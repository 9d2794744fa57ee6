# Figures 10 and 15 of the paper: 2500 nodes on a Cartesian lattice (two fixed outer layers) advected
# by the Taylor-Green vortex, reversed at t = 50, without ALE correction (gamma = 0). The cloud comes
# back to its start (return_error ~ 1e-7: the motion is time-reversible), and the mean Stokes default
# rises from 0 to a plateau and falls back symmetrically about t = 50.
name: taylor_green
dim: 2
runtime: {arch: auto, precision: f64, seed: 0}
cloud: {layout: cartesian, n: 2500, boundary_layers: 2}
kernel: {name: wendland_c2, h_factor: 1.2}
advect:
  velocity: {name: taylor_green, amplitude: 1.0, reverse_at: 50.0}
  t_end: 100.0
  gamma: 0.0
  gradient: class
  integrator: rk4
  dt: auto              # CFL: 0.25 h / U = 0.006
  frames_every: 1.0
  stokes_every: 0.5
  stokes_gradients: [r0, r1]
outputs: {image: true, plots: true, frames: true, gif: true, fields: false}
