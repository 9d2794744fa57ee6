"""The smooth correction of r1 after its class prelude (docs/relax.md, "The smooth correction").

The class prelude leaves a smooth R1 defect that r1's max-norm threshold does not see and the weak Laplacian does
(docs/conventions.md §2, "Smooth part"). A smooth displacement δ changes the node density by −div δ with the volumes
fixed, so ∇\\*1 by about −∇(div δ). With δ = ∇φ and φ = Σ_k c_k Π_a cos(k_a π u_a) over the domain's box (u the
position in box units, 0 <= k_a <= MODES: no motion across the walls), mode k answers −∇Δφ_k = |k|² ∇φ_k, so

    c_k = −<∇\\*1, ∇φ_k> / (|k|² ||∇φ_k||²)    (inner products: Σ_i V_i over the moving nodes, norms of the box)

cancels the projection of ∇\\*1 on the modes. Host NumPy (O(N MODES^d)), once per relaxation.
"""

from __future__ import annotations

import numpy as np

MODES = 8   # wavenumbers 0..MODES per axis (8 measured at 2.25-9·10^4 nodes: 16 or a second pass removed no more)
# from this many moving nodes per axis (30 000 in 2D): at 4900-22 500 nodes in 2D the correction made the weak R1
# error 3-7 % larger, from 40 000 on smaller (docs/relax.md, "The smooth correction"); 3D was not measured
MIN_PER_AXIS = 30_000 ** 0.5


def applies(n_moving: int, dim: int) -> bool:
    """Whether a cloud of n_moving moving nodes gets the correction (deterministic: resumed runs agree)."""
    return n_moving ** (1.0 / dim) >= MIN_PER_AXIS


def smooth_correction(x: np.ndarray, dual_one: np.ndarray, volume: np.ndarray, moving: np.ndarray, box,
                      modes: int = MODES) -> np.ndarray:
    """δ (n_moving, d) of the moving nodes, in the order of x[moving], that cancels the modes' part of ∇*1."""
    box = np.asarray(box, dtype=np.float64)
    lo, length = box[0], box[1] - box[0]
    u = (np.asarray(x, dtype=np.float64)[moving] - lo) / length
    g = np.asarray(dual_one, dtype=np.float64)[moving]
    w = np.asarray(volume, dtype=np.float64)[moving]
    dim = u.shape[1]
    k = np.arange(modes + 1)
    cos = [np.cos(np.pi * np.outer(u[:, a], k)) for a in range(dim)]          # (n, modes + 1) per axis
    sin = [np.sin(np.pi * np.outer(u[:, a], k)) for a in range(dim)]
    # the factor of ∂/∂x_a of mode k: k_a π / L_a
    waves = np.meshgrid(*[np.pi * k / length[a] for a in range(dim)], indexing="ij")
    k2 = sum(q * q for q in waves)
    half = np.meshgrid(*[np.where(k > 0, 0.5, 1.0)] * dim, indexing="ij")
    norm = k2 * np.prod(length) * np.prod(half, axis=0)                         # ||∇φ_k||² over the box
    # component a of ∇φ_k is −(k_a π / L_a) sin(k_a π u_a) Π_{b≠a} cos(k_b π u_b)
    factors = [[sin[b] if b == a else cos[b] for b in range(dim)] for a in range(dim)]
    letters = "klm"[:dim]
    project = "n," + ",".join(f"n{c}" for c in letters) + "->" + letters           # Σ_i w_i f_i Π_b F_b[i, k_b]
    evaluate = ",".join(["n" + letters[0], letters] + [f"n{c}" for c in letters[1:]]) + "->n"
    inner = sum(-waves[a] * np.einsum(project, w * g[:, a], *factors[a], optimize=True) for a in range(dim))
    c = np.zeros_like(k2)
    c[k2 > 0] = -inner[k2 > 0] / (k2[k2 > 0] * norm[k2 > 0])
    delta = np.empty_like(g)
    for a in range(dim):
        f = factors[a]
        delta[:, a] = np.einsum(evaluate, f[0], -waves[a] * c, *f[1:], optimize=True)
    return delta
