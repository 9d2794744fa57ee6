"""Time integrators for the node motion dx_i/dt = v(x_i) - gamma grad*_i 1 (paper eq. 23-24): their coefficients.

NumPy only (no Taichi): Butcher tableaux of the explicit Runge-Kutta pairs, the real stability
boundaries that bound the ALE step, and the Runge-Kutta-Chebyshev (RKC) coefficients. The device
side (stages, rebuilds, grad*1) is in :mod:`taichi_sph.advect.steppers`, whose registry takes each
tableau of :data:`TABLEAUX`.

The ALE term is stiff: its Jacobian (a multiple of the Hessian of the functional of eq. 19 for
``class``) has real negative eigenvalues down to -rho with rho ~ 3.0-3.5 gamma/h^2. An explicit
method with real stability boundary beta is stable for dt <= beta/rho:

=========  =====  ========  ===============================================================
name       order  adaptive  stability on the negative real axis
=========  =====  ========  ===============================================================
rk4        4      no        beta = 2.785 (fixed step; refused beyond the bound)
dopri5     5(4)   yes       beta = 3.307 (the error control keeps the step near the bound)
rkc        2      yes       beta(s) = (1 + w0)/w1 ~ 0.65 s^2 with s stages (any step, cost ~ sqrt(dt rho))
=========  =====  ========  ===============================================================

RKC is the damped second-order Runge-Kutta-Chebyshev method of Sommeijer, Shampine and Verwer
(J. Comput. Appl. Math. 88, 1997), damping eps = 2/13, with its embedded error estimate.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class Tableau:
    """An explicit Runge-Kutta pair: A (S, S) strictly lower, weights b, embedded weights b_hat (or None), nodes c."""

    name: str
    order: int
    A: np.ndarray
    b: np.ndarray
    b_hat: np.ndarray | None
    c: np.ndarray
    fsal: bool = False      # the last stage is f(x_{n+1}) (first same as last)

    @property
    def stages(self) -> int:
        return len(self.b)

    def stability_function(self, z: complex) -> complex:
        """R(z) = 1 + z b^T (I - z A)^-1 1: the amplification of dx/dt = lambda x with z = lambda dt."""
        n = self.stages
        return complex(1 + z * self.b @ np.linalg.solve(np.eye(n) - z * self.A, np.ones(n)))


RK4 = Tableau(
    name="rk4", order=4,
    A=np.array([[0, 0, 0, 0], [0.5, 0, 0, 0], [0, 0.5, 0, 0], [0, 0, 1, 0]], float),
    b=np.array([1, 2, 2, 1], float) / 6, b_hat=None, c=np.array([0, 0.5, 0.5, 1], float))

_DP_A = np.array([
    [0, 0, 0, 0, 0, 0, 0],
    [1 / 5, 0, 0, 0, 0, 0, 0],
    [3 / 40, 9 / 40, 0, 0, 0, 0, 0],
    [44 / 45, -56 / 15, 32 / 9, 0, 0, 0, 0],
    [19372 / 6561, -25360 / 2187, 64448 / 6561, -212 / 729, 0, 0, 0],
    [9017 / 3168, -355 / 33, 46732 / 5247, 49 / 176, -5103 / 18656, 0, 0],
    [35 / 384, 0, 500 / 1113, 125 / 192, -2187 / 6784, 11 / 84, 0]])
DOPRI5 = Tableau(
    name="dopri5", order=5, A=_DP_A, b=_DP_A[6].copy(),
    b_hat=np.array([5179 / 57600, 0, 7571 / 16695, 393 / 640, -92097 / 339200, 187 / 2100, 1 / 40]),
    c=np.array([0, 1 / 5, 3 / 10, 4 / 5, 8 / 9, 1, 1]), fsal=True)

TABLEAUX = {"rk4": RK4, "dopri5": DOPRI5}


def real_stability_boundary(tab: Tableau, upper: float = 10.0, resolution: float = 1e-6) -> float:
    """Largest beta with |R(-y)| <= 1 for all y in [0, beta] (rk4: 2.785, dopri5: 3.307)."""
    ys = np.arange(0.0, upper, 1e-3)
    bad = np.flatnonzero([abs(tab.stability_function(-y)) > 1 + 1e-12 for y in ys])
    if not len(bad):
        return upper
    lo, hi = ys[bad[0] - 1], ys[bad[0]]
    while hi - lo > resolution:
        mid = 0.5 * (lo + hi)
        lo, hi = (mid, hi) if abs(tab.stability_function(-mid)) <= 1 + 1e-12 else (lo, mid)
    return lo


# real_stability_boundary(RK4), (DOPRI5) to 1e-6 (recomputed by the tests; not at import: it is slow)
BETA = {"rk4": 2.785293, "dopri5": 3.306567}

# ---------------------------------------------------------------- Runge-Kutta-Chebyshev (RKC)

RKC_DAMPING = 2.0 / 13.0
RKC_MAX_STAGES = 250     # beyond this the Chebyshev recursion loses internal stability in round-off


def _chebyshev(s: int, w0: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """T_j(w0), T_j'(w0), T_j''(w0) for j = 0..s."""
    t, dt, ddt = np.zeros(s + 1), np.zeros(s + 1), np.zeros(s + 1)
    t[0], t[1], dt[1] = 1.0, w0, 1.0
    for j in range(2, s + 1):
        t[j] = 2 * w0 * t[j - 1] - t[j - 2]
        dt[j] = 2 * t[j - 1] + 2 * w0 * dt[j - 1] - dt[j - 2]
        ddt[j] = 4 * dt[j - 1] + 2 * w0 * ddt[j - 1] - ddt[j - 2]
    return t, dt, ddt


@dataclass(frozen=True)
class RKCCoefficients:
    """Y_j = (1 - mu_j - nu_j) Y_0 + mu_j Y_{j-1} + nu_j Y_{j-2} + mu_t_j dt F(Y_{j-1}) + gamma_t_j dt F(Y_0).

    Index j = 1..s (index 0 unused); Y_1 = Y_0 + mu_t_1 dt F(Y_0); c_j are the stage times in units of dt.
    """

    s: int
    mu: np.ndarray
    nu: np.ndarray
    mu_t: np.ndarray
    gamma_t: np.ndarray
    c: np.ndarray
    beta: float            # real stability boundary (1 + w0)/w1


def rkc_coefficients(s: int, eps: float = RKC_DAMPING) -> RKCCoefficients:
    """Coefficients of the s-stage damped RKC method (Sommeijer, Shampine, Verwer 1997, eq. 2.1-2.6)."""
    if s < 2:
        raise ValueError(f"rkc: at least 2 stages, got {s}")
    w0 = 1.0 + eps / s**2
    t, dt, ddt = _chebyshev(s, w0)
    w1 = dt[s] / ddt[s]
    b = np.zeros(s + 1)
    b[2:] = ddt[2:] / dt[2:] ** 2
    b[0] = b[1] = b[2]
    a = 1.0 - b * t
    mu, nu, mu_t, gamma_t, c = (np.zeros(s + 1) for _ in range(5))
    mu_t[1] = b[1] * w1
    for j in range(2, s + 1):
        mu[j] = 2 * b[j] * w0 / b[j - 1]
        nu[j] = -b[j] / b[j - 2]
        mu_t[j] = 2 * b[j] * w1 / b[j - 1]
        gamma_t[j] = -a[j - 1] * mu_t[j]
    c[2:] = w1 * ddt[2:] / dt[2:]
    c[1] = c[2] / dt[2]
    c[s] = 1.0
    return RKCCoefficients(s=s, mu=mu, nu=nu, mu_t=mu_t, gamma_t=gamma_t, c=c, beta=(1.0 + w0) / w1)


def rkc_stages(dt_rho: float, max_stages: int = RKC_MAX_STAGES) -> int:
    """Fewest stages s >= 2 whose stability boundary beta(s) covers dt * rho; raises ValueError beyond max_stages."""
    s = max(2, int(math.ceil(math.sqrt(max(dt_rho, 0.0) / 0.653))) - 1)
    while rkc_coefficients(s).beta < dt_rho:
        s += 1
        if s > max_stages:
            raise ValueError(f"rkc: dt * rho = {dt_rho:.4g} needs more than {max_stages} stages")
    return s


def rkc_max_step(rho: float, max_stages: int = RKC_MAX_STAGES) -> float:
    """The largest step RKC with at most max_stages stages is stable for at spectral radius rho."""
    return rkc_coefficients(max_stages).beta / rho if rho > 0 else math.inf
