# Precision: the figure-1 cloud run in f32 and in f64 (override with --precision). Measured difference
# (docs/bad_input.md): mean Stokes defaults agree to ~1e-7 relative, per node to ~1e-5 of the mean; the
# round-off floor of a lattice is ~1e-4 in f32 against ~1e-13 in f64.
name: f32_vs_f64
runtime: {arch: cpu, precision: f32, seed: 0}
cloud: {layout: halton, n: 2500, boundary_layers: 2}
stokes: {gradients: [class, r0, r1]}
outputs: {image: false, plots: false, fields: true}
