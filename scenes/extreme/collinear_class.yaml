# The same collinear cloud as collinear_r1.yaml, without r1: class and r0 need no B, so the run succeeds
# and (the line being out of everyone's reach) gives exactly the Stokes defaults of the cloud without it.
name: collinear_class
runtime: {arch: cpu, precision: f64, seed: 0}
cloud: {layout: file, path: clouds/collinear.npz}
stokes: {gradients: [class, r0]}
