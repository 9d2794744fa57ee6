# Stiff case: FIRE with relax.step (dt_max / h) = 1e6. FIRE's own rule (halve dt when the power turns
# negative) cannot reach a stable dt from so far; moves stay capped at max_move dx. Expected (measured):
# no convergence; the run stops after `patience` iterations without progress with converged: false and
# "stagnated: ..." in relax.message; all results finite. The relaxed cloud can be worse than the start.
name: relax_fire_step_huge
runtime: {arch: cpu, precision: f64, seed: 0}
cloud: {layout: halton, n: 400, boundary_layers: 2}
relax: {gradient: class, threshold: 1.0, method: fire, step: 1e6, max_move: 0.5, max_iterations: 2000, patience: 50}
stokes: {gradients: [class]}
outputs: {image: false, plots: false}
