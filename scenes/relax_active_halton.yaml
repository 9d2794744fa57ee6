# FIRE on an active set against FIRE (docs/relax.md, "active"): 64 000 Halton nodes, two fixed layers, class,
# relaxed to max-norm 0.3 by both methods (docs/relax.md has the benchmark); metrics.json gives each run's
# evaluations and times.
name: relax_active_halton
dim: 2
runtime: {arch: auto, precision: f64, seed: 0}
cloud: {layout: halton, n: 64000, boundary_layers: 2}
kernel: {name: wendland_c2, h_factor: 1.2}
relax: {gradient: class, threshold: 0.3, norm: max, method: active, history_every: 10}
stokes: {gradients: [class]}
sweep:
  relax.method: [fire, active]
outputs: {image: false, plots: false}
