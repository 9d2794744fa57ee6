# Extreme case: two nodes at the same position (a copy of node 7 appended as node 196).
# Expected: refused at the start of `run` (exit 2): "cloud: nodes 7 and 196 coincide at [...]".
name: duplicates
runtime: {arch: cpu, precision: f64, seed: 0}
cloud: {layout: file, path: clouds/duplicates.npz}
stokes: {gradients: [class]}
