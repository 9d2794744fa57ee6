# Extreme case: a 3 x 3 lattice (9 interior nodes, dx = 1/3) with two fixed layers (49 nodes in all).
# Expected: runs; class and r0 Stokes defaults at round-off (complete lattice), r1 about 0.12 (its fixed
# nodes' B are incomplete with 2 layers; boundary_layers: auto brings it to round-off).
name: nine_nodes
runtime: {arch: cpu, precision: f64, seed: 0}
cloud: {layout: cartesian, n: 9, boundary_layers: 2}
stokes: {gradients: [class, r0, r1]}
