# Stiff case: the same fixed step with the stability check switched off (stability_check: false): the run
# starts, the unstable ALE mode grows, and the blow-up check stops it (exit 1) naming the step, the time
# and a node; nothing non-finite is written.
name: advect_unchecked_blowup
runtime: {arch: cpu, precision: f64, seed: 0}
cloud: {layout: halton, n: 400, boundary_layers: 2}
advect: {t_end: 1.0, gamma: 1.0, integrator: rk4, dt: 0.05, stability_check: false, frames_every: 0, stokes_every: 0.5}
outputs: {image: false, plots: false}
