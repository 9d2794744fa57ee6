# docs/domains.md ("Fixed layers", straight edges at 30 degrees to the lattice): weak R1 h-convergence on
# clouds relaxed with R1 to max-norm 0.3 in a unit square turned by 30 degrees. Run: taichi-sph run docs/data/layers/rotated_square.yaml
# (about 40 s); the docs' "before" column: python -m taichi_sph run ... with PYTHONPATH on a worktree of 07c4bd2.
cloud:
  boundary_layers: auto
  domain:
    polygon:
      vertices:
      - - 0.316987298108
        - -0.183012701892
      - - 1.183012701892
        - 0.316987298108
      - - 0.683012701892
        - 1.183012701892
      - - -0.183012701892
        - 0.683012701892
  layout: halton
  n: 2000
diffusion:
  gradient: r1
  laplacian: weak
  solution: trig
dim: 2
name: rotated_square
outputs:
  image: false
  plots: false
relax:
  gradient: r1
  max_iterations: 20000
  method: auto
  threshold: 0.3
runtime:
  seed: 0
study: diffusion_convergence
sweep:
  cloud.n:
  - 2000
  - 4000
  - 8000
  - 16000
  - 32000
