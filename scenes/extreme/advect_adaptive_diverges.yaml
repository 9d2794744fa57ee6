# Stiff case: the adaptive DOPRI5 with a tolerance so loose (1000 dx per step) that its controller keeps
# growing the step into the unstable range of the ALE term: the blow-up check stops it (exit 1).
name: advect_adaptive_diverges
runtime: {arch: cpu, precision: f64, seed: 0}
cloud: {layout: halton, n: 400, boundary_layers: 2}
advect: {t_end: 2.0, gamma: 1.0, integrator: dopri5, tol: 1000.0, frames_every: 0, stokes_every: 0.5}
outputs: {image: false, plots: false}
