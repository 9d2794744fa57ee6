# Extreme case: a thin 3D slab 1 x 1 x 0.1 (three lattice layers thick), two fixed layers.
# Expected: runs; class and r0 Stokes defaults at round-off (a complete lattice), r1 finite.
name: thin_slab
dim: 3
runtime: {arch: cpu, precision: f64, seed: 0}
cloud: {layout: cartesian, n: 3000, boundary_layers: 2, domain: [[0, 0, 0], [1, 1, 0.1]]}
stokes: {gradients: [class, r0, r1]}
