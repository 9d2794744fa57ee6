# Extreme case: a small cloud (50 interior + 72 fixed nodes) with h = 8 dx: the whole cloud is one
# neighbourhood (every node sees the 121 others). Small, so accepted (the refusal is for more than 4096
# expected neighbours per node); results equal the brute-force reference.
name: one_neighbourhood
runtime: {arch: cpu, precision: f64, seed: 0}
cloud: {layout: halton, n: 50, boundary_layers: 2}
kernel: {h_factor: 8.0}
stokes: {gradients: [class, r0, r1]}
