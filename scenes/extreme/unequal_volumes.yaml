# Extreme case: volumes V_i = V (1 + 0.5 u_i), u_i uniform in [-1, 1], on a Halton cloud. Expected: runs;
# every sum uses the actual V_j, so r0* 1 = 2 class* 1, R1 exactness on linear fields and summation by
# parts still hold; dx = (mean V of the moving nodes)^(1/d).
name: unequal_volumes
runtime: {arch: cpu, precision: f64, seed: 0}
cloud: {layout: file, path: clouds/unequal_volumes.npz}
stokes: {gradients: [class, r0, r1]}
