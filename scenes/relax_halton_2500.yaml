# Figures 1-4 of the paper (section 2.6): 2500 Halton nodes with two fixed boundary layers, relaxed
# for each gradient until the max-norm Stokes default is below 0.1 (that takes the mean norm down
# by more than three orders of magnitude, as the paper reports), with the paper's gradient descent
# and with FIRE side by side. Each run writes relaxed_cloud.npz (loadable with layout: file),
# relax_before.png / relax_after.png (coloured by |grad*1|, fixed nodes as grey crosses) and
# plots/relax_history.png; the stokes stage reports all three Stokes defaults of the relaxed cloud.
name: relax_halton_2500
dim: 2
runtime: {arch: auto, precision: f64, seed: 0}
cloud: {layout: halton, n: 2500, boundary_layers: 2}
kernel: {name: wendland_c2, h_factor: 1.2}
relax: {gradient: class, threshold: 0.1, norm: max, max_iterations: 20000, method: descent, step: auto,
        history_every: 10}
stokes: {gradients: [class, r0, r1]}
sweep:
  relax.gradient: [class, r0, r1]
  relax.method: [descent, fire]
outputs: {image: true, plots: true}
