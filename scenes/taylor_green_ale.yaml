# Figures 11-14 and 16 of the paper: the same cloud and flow as taylor_green.yaml, with the ALE
# velocity c_i = gamma grad*_i 1 of eq. 24 (classical gradient) for gamma = 0.003 and 0.1. The mean
# Stokes default settles on a plateau far below the gamma = 0 curve; the motion is no longer
# reversible (return_error of several dx, the non-uniform colours of figures 12 and 14).
name: taylor_green_ale
dim: 2
runtime: {arch: auto, precision: f64, seed: 0}
cloud: {layout: cartesian, n: 2500, boundary_layers: 2}
kernel: {name: wendland_c2, h_factor: 1.2}
advect:
  velocity: {name: taylor_green, amplitude: 1.0, reverse_at: 50.0}
  t_end: 100.0
  gamma: 0.1
  gradient: class
  integrator: rk4       # dt auto: min(CFL 0.006, 0.9 x 2.785 / (1.5 rho)) ~ 0.0032 at gamma = 0.1
  dt: auto
  frames_every: 2.0
  stokes_every: 0.5
sweep:
  advect.gamma: [0.003, 0.1]
outputs: {image: true, plots: true, frames: false, gif: true}
