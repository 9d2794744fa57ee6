# Extreme case: two nodes at the same position (a copy of node 7 appended as node 196).
# Expected: refused by `validate` and `run` (exit 2): "node 196 (0-based, in file order) coincides with node 7 at [...]".
name: duplicates
runtime: {arch: cpu, precision: f64, seed: 0}
cloud: {layout: file, path: clouds/duplicates.npz}
stokes: {gradients: [class]}
