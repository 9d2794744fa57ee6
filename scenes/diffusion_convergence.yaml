# Figures 7-9 of the paper (section 2.6): h-convergence of the diffusion problem -Δu = s with
# u* = sin(πx) sin(πy) on Halton clouds with two fixed layers, for each gradient (class, r0, r1;
# weak Laplacian of eq. 16), the clouds relaxed with the same gradient until the max-norm Stokes
# default is below each of the paper's thresholds (null: the raw Halton cloud), and the
# Fatehi-Manzari Laplacian (eq. 17) on the same clouds. Relaxed clouds are cached (relax.cache) and
# shared by the two Laplacians. The study writes the convergence table, the least-squares orders
# per (Laplacian, gradient, threshold) next to the paper's 2.03, 2.08, 2.10 (R1 at 1, 0.5, 0.3),
# plots/diffusion_error_dx_<laplacian>_<gradient>.png and plots/diffusion_work_precision.png.
# 420 runs; the relaxations of class and r0 to 0.3 at N = 22500 dominate (FIRE). `--resume` keeps
# finished runs. docs/diffusion.md reports the numbers.
name: diffusion_convergence
dim: 2
runtime: {arch: auto, precision: f64, seed: 0}
cloud: {layout: halton, n: 2500, boundary_layers: 2}
kernel: {name: wendland_c2, h_factor: 1.2}
relax: {gradient: r1, threshold: 1.0, norm: max, method: fire, max_iterations: 50000, cache: true}
diffusion: {gradient: r1, laplacian: weak, solution: trig, solver: auto, tol: 1.0e-10}
sweep:
  "relax.gradient,diffusion.gradient": [[class, class], [r0, r0], [r1, r1]]
  relax.threshold: [null, 100, 50, 30, 10, 5, 3, 1, 0.5, 0.3]
  cloud.n: [400, 900, 1600, 2500, 4900, 10000, 22500]
  diffusion.laplacian: [weak, fatehi_manzari]
study: diffusion_convergence
outputs: {image: false, plots: true, frames: false, gif: false, fields: false}
