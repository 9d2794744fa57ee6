# Extreme case: h = 50 dx on 40000 nodes: about 31416 neighbours per node, a 4.9 GiB neighbour table.
# Expected: exit 2 before that memory is allocated, "kernel.h_factor = 50, h = 0.25: ... O(N^2) (4.9 GiB)".
name: huge_h
runtime: {arch: cpu, precision: f64, seed: 0}
cloud: {layout: halton, n: 40000}
kernel: {h_factor: 50.0}
stokes: {gradients: [class]}
