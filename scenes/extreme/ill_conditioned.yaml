# Extreme case: the collinear line of collinear_r1.yaml bent by +-3e-4 dx: B^-1 has condition number ~3.6e7,
# below the refusal limit (|det| > 1e-8 scale, i.e. cond below ~2e8). Expected: the run succeeds; R1 is
# still exact on linear fields at those nodes (to 1e-11 in f64, 1e-3 in f32).
name: ill_conditioned
runtime: {arch: cpu, precision: f64, seed: 0}
cloud: {layout: file, path: clouds/ill_conditioned.npz}
stokes: {gradients: [class, r0, r1]}
