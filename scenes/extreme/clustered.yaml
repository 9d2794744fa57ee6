# Extreme case: 1500 of 1900 moving nodes packed in a disc of radius 0.01 (h = 0.06): a node sees up to
# 1518 neighbours, 40 times the uniform estimate. Expected: the cell list grows its table and the results
# equal the brute-force reference (every neighbour found).
name: clustered
runtime: {arch: cpu, precision: f64, seed: 0}
cloud: {layout: file, path: clouds/clustered.npz}
stokes: {gradients: [class, r0, r1]}
