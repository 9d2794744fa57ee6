# Extreme case: h = 0.002 on a cloud with dx = 0.1: no node has a neighbour (h below 0.01 dx, such as 1e-6, is
# refused by validate already: docs/bad_input.md).
# Expected: exit 2, "cloud: node 0 ... has no neighbour within the support R = 0.004 (196 such nodes):
# h is too small for this cloud (kernel.h = 0.002)".
name: tiny_h
runtime: {arch: cpu, precision: f64, seed: 0}
cloud: {layout: halton, n: 100}
kernel: {h: 0.002}
stokes: {gradients: [class]}
