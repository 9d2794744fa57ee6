# Stiff case: gradient descent with relax.step = 1e6, a million times the stable step (about 1 in
# units of h^2). The step rule cuts it: each move is capped at max_move dx and Armijo backtracking on
# the functional V halves the step until V decreases. Expected: converges (10 iterations, effective
# steps 0.35-0.95), V decreasing at every accepted step, nothing non-finite.
name: relax_step_huge
runtime: {arch: cpu, precision: f64, seed: 0}
cloud: {layout: halton, n: 400, boundary_layers: 2}
relax: {gradient: class, threshold: 1.0, method: descent, step: 1e6, max_move: 0.5, max_iterations: 3000}
stokes: {gradients: [class]}
outputs: {image: false, plots: false}
