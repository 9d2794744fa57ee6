"""Power-law fits of gathered results: exponents of log y = sum_k a_k log x_k + c, convergence orders."""

from __future__ import annotations

import numpy as np


def fit_power_law(xs: np.ndarray, y: np.ndarray) -> tuple[list[float], float]:
    """Least squares of log y = sum_k a_k log x_k + c; xs is (k, n), y is (n,); returns (exponents a, c).
    ValueError where the data do not determine every exponent (log x collinear, with the constant)."""
    xs = np.atleast_2d(np.asarray(xs, float))
    design = np.column_stack([np.log(xs.T), np.ones(xs.shape[1])])
    sv = np.linalg.svd(design, compute_uv=False)
    if len(sv) < design.shape[1] or sv[-1] <= 1e-9 * sv[0]:   # lstsq would return one of many exponent sets
        raise ValueError("the x values are collinear in log (or too few): only a combination of the exponents is "
                         "determined")
    coef, *_ = np.linalg.lstsq(design, np.log(np.asarray(y, float)), rcond=None)
    return [float(a) for a in coef[:-1]], float(coef[-1])


def fit_order(dx, err) -> float:
    """Observed order of convergence: the least-squares slope of log(err) against log(dx), non-positive or
    non-finite pairs left out."""
    dx, err = np.asarray(dx, float), np.asarray(err, float)
    keep = np.isfinite(dx) & np.isfinite(err) & (dx > 0) & (err > 0)
    if np.count_nonzero(keep) < 2 or np.ptp(dx[keep]) == 0:
        raise ValueError("fit_order: needs at least two distinct positive spacings with positive errors")
    (slope,), _ = fit_power_law(dx[keep][None, :], err[keep])
    return slope
