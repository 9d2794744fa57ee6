# Extreme case: moving node 3 at (1.5, 0.5), outside the unit-square domain (fixed nodes may lie outside).
# Expected: exit 2, "cloud: moving node 3 at [1.5, 0.5] is outside the domain [[0.0, 0.0], [1.0, 1.0]]".
name: outside
runtime: {arch: cpu, precision: f64, seed: 0}
cloud: {layout: file, path: clouds/outside.npz}
stokes: {gradients: [class]}
