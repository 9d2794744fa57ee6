# Extreme case: node 0 alone at the centre of an empty disc wider than the support.
# Expected: exit 2, "cloud: node 0 at [0.5, 0.5] has no neighbour within the support R = 0.24 (1 such nodes)".
name: lonely
runtime: {arch: cpu, precision: f64, seed: 0}
cloud: {layout: file, path: clouds/lonely.npz}
stokes: {gradients: [class]}
