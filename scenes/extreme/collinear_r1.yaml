# Extreme case: four fixed nodes on a line far below the cloud (nodes 196-199): their R1 matrix B^-1 (eq. 9)
# is singular. Expected: exit 2 before any stage computes, "r1: the matrix B^-1 of eq. 9 is singular or
# nearly so at fixed node 196 (x = [0.2, -0.6], 2 neighbours; 4 such nodes)". See collinear_class.yaml.
name: collinear_r1
runtime: {arch: cpu, precision: f64, seed: 0}
cloud: {layout: file, path: clouds/collinear.npz}
stokes: {gradients: [class, r0, r1]}
