# The reduced gamma-h sweep of docs/advect.md (figures 18-20): as gamma_sweep.yaml but t_end = 10
# (reversed at 5; the level is averaged over t in [1, 9]) and N <= 10000: 35 runs, ~15 minutes on a
# 2-core CPU. Fitted there: s ~ gamma^-0.650 h^0.300 (paper: gamma^-0.65 h^0.35).
name: gamma_sweep_reduced
dim: 2
runtime: {arch: auto, precision: f64, seed: 0}
cloud: {layout: cartesian, n: 2500, boundary_layers: 2}
kernel: {name: wendland_c2, h_factor: 1.2}
advect:
  velocity: {name: taylor_green, amplitude: 1.0, reverse_at: 5.0}
  t_end: 10.0
  gradient: class
  integrator: rkc       # stabilised: stages grow like sqrt(dt rho), rho ~ 3-4 gamma/h^2
  dt: auto              # adaptive, local error <= tol dx per step
  tol: 1.0e-3
  frames_every: 0.0
  stokes_every: 0.25
  stokes_gradients: [r1]
sweep:
  advect.gamma: [0.3, 0.1, 0.03, 0.01, 0.003, 0.001, 0.0]
  cloud.n: [400, 900, 2500, 4900, 10000]
fits:
  - {name: stokes_gamma_h, y: advect.stokes_time_average, x: [advect.gamma, cloud.h]}
  - {name: ale_speed_gamma_h, y: advect.ale_speed_time_average, x: [advect.gamma, cloud.h]}
  - {name: r1_stokes_gamma_h, y: advect.stokes_time_average_by_gradient.r1, x: [advect.gamma, cloud.h]}
  - {name: stokes_h, y: advect.stokes_time_average, x: cloud.h, by: [advect.gamma]}
  - {name: stokes_gamma, y: advect.stokes_time_average, x: advect.gamma, by: [cloud.n]}
study: gamma_sweep
outputs: {image: false, plots: true, frames: false, gif: false}
