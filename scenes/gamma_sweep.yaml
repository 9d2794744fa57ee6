# Figures 18-20 of the paper: the time-averaged mean Stokes default (t in [10, 90]) of Cartesian
# clouds advected by the reversed Taylor-Green flow with the ALE term, over gamma x N. Fits of
# s ~ gamma^a h^b and of the ALE speed gamma s (gamma > 0 only; the paper: gamma^-0.65 h^0.35 and
# gamma^0.35 h^0.35); figure 19: the R1 defect of the same clouds (advected with the class term).
# 42 runs to t = 100: hours on a laptop CPU (the stiff corner gamma = 0.3, N = 22500 has
# rho ~ 14000, which RKC takes with ~9 stages per step); `--resume` keeps finished runs.
# docs/advect.md reports the reduced version scenes/gamma_sweep_reduced.yaml (t_end 10, N <= 10000).
name: gamma_sweep
dim: 2
runtime: {arch: auto, precision: f64, seed: 0}
cloud: {layout: cartesian, n: 2500, boundary_layers: 2}
kernel: {name: wendland_c2, h_factor: 1.2}
advect:
  velocity: {name: taylor_green, amplitude: 1.0, reverse_at: 50.0}
  t_end: 100.0
  gradient: class
  integrator: rkc       # stabilised: stages grow like sqrt(dt rho), rho ~ 3-4 gamma/h^2
  dt: auto              # adaptive, local error <= tol dx per step
  tol: 1.0e-3
  frames_every: 0.0
  stokes_every: 0.5
  stokes_gradients: [r1]
  checkpoint_every: 5.0  # time units; not in the scene hash: --resume goes on from the last one
sweep:
  advect.gamma: [0.3, 0.1, 0.03, 0.01, 0.003, 0.001, 0.0]
  cloud.n: [400, 900, 2500, 4900, 10000, 22500]
fits:
  - {name: stokes_gamma_h, y: advect.stokes_time_average, x: [advect.gamma, cloud.h]}
  - {name: ale_speed_gamma_h, y: advect.ale_speed_time_average, x: [advect.gamma, cloud.h]}
  - {name: r1_stokes_gamma_h, y: advect.stokes_time_average_by_gradient.r1, x: [advect.gamma, cloud.h]}
  - {name: stokes_h, y: advect.stokes_time_average, x: cloud.h, by: [advect.gamma]}
  - {name: stokes_gamma, y: advect.stokes_time_average, x: advect.gamma, by: [cloud.n]}
study: gamma_sweep
outputs: {image: false, plots: true, frames: false, gif: false}
