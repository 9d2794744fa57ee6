# Figure 1 of the paper: 2500 Halton nodes, two fixed boundary layers, the Stokes default of the
# three gradients. The default scene of the README.
name: halton_2500
dim: 2
runtime: {arch: auto, precision: f64, seed: 0}
cloud: {layout: halton, n: 2500, boundary_layers: 2}
kernel: {name: wendland_c2, h_factor: 1.2}
stokes: {gradients: [class, r0, r1]}
outputs: {image: true}
