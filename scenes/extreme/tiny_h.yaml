# Extreme case: h = 1e-6 on a cloud with dx = 0.1: no node has a neighbour.
# Expected: exit 2, "cloud: node 0 ... has no neighbour within the support R = 2e-06 (196 such nodes):
# h is too small for this cloud (kernel.h = 1e-06)".
name: tiny_h
runtime: {arch: cpu, precision: f64, seed: 0}
cloud: {layout: halton, n: 100}
kernel: {h: 1.0e-6}
stokes: {gradients: [class]}
