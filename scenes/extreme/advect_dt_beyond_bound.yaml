# Stiff case: the ALE term with gamma = 1 on a 20 x 20 cloud (h = 0.06): RK4 is stable only for
# dt <~ 0.8 h^2 / gamma ~ 3e-3. A fixed dt = 0.05 is refused before anything computes (exit 2), with the bound.
name: advect_dt_beyond_bound
runtime: {arch: cpu, precision: f64, seed: 0}
cloud: {layout: cartesian, n: 400, boundary_layers: 2}
advect: {t_end: 1.0, gamma: 1.0, integrator: rk4, dt: 0.05, frames_every: 0, stokes_every: 0.5}
outputs: {image: false, plots: false}
