"""Power-law fits of gathered results: exponents of log y = sum_k a_k log x_k + c, convergence orders."""

from __future__ import annotations

import numpy as np


# the smallest ratio of singular values of the centred log x (several keys) that still determines each exponent: a
# sweep of gamma proportional to h^2 typed to 3 digits has 2.5e-5 and gave gamma^-22.8 h^44.7; a full grid has ~0.3
FIT_MIN_SEPARATION = 1e-2


def fit_power_law(xs: np.ndarray, y: np.ndarray, stderr: bool = False):
    """Least squares of log y = sum_k a_k log x_k + c; xs is (k, n), y is (n,); returns (exponents a, c), and with
    ``stderr`` their standard errors too (None where the runs are no more than the unknowns). ValueError where
    the data do not determine every exponent: log x collinear with the constant, or several x keys nearly collinear
    in log (FIT_MIN_SEPARATION)."""
    xs = np.atleast_2d(np.asarray(xs, float))
    design = np.column_stack([np.log(xs.T), np.ones(xs.shape[1])])
    sv = np.linalg.svd(design, compute_uv=False)
    if len(sv) < design.shape[1] or sv[-1] <= 1e-9 * sv[0]:   # lstsq would return one of many exponent sets
        raise ValueError("the x values are collinear in log (or too few): only a combination of the exponents is "
                         "determined")
    if xs.shape[0] > 1:
        centred = np.linalg.svd(design[:, :-1] - design[:, :-1].mean(axis=0), compute_uv=False)
        if centred[-1] < FIT_MIN_SEPARATION * centred[0]:
            raise ValueError(f"the x values are nearly collinear in log (singular values {centred[-1]:.2g} against "
                             f"{centred[0]:.2g}): the exponents are not determined apart, only a combination of them")
    logy = np.log(np.asarray(y, float))
    coef, *_ = np.linalg.lstsq(design, logy, rcond=None)
    exps, c = [float(a) for a in coef[:-1]], float(coef[-1])
    if not stderr:
        return exps, c
    dof = len(logy) - design.shape[1]
    if dof <= 0:
        return exps, c, None
    sigma2 = float(np.sum((design @ coef - logy) ** 2)) / dof
    cov = sigma2 * np.linalg.inv(design.T @ design)
    return exps, c, [float(np.sqrt(max(cov[k, k], 0.0))) for k in range(len(exps))]


def fit_order(dx, err) -> float:
    """Observed order of convergence: the least-squares slope of log(err) against log(dx), non-positive or
    non-finite pairs left out."""
    dx, err = np.asarray(dx, float), np.asarray(err, float)
    keep = np.isfinite(dx) & np.isfinite(err) & (dx > 0) & (err > 0)
    if np.count_nonzero(keep) < 2 or np.ptp(dx[keep]) == 0:
        raise ValueError("fit_order: needs at least two distinct positive spacings with positive errors")
    (slope,), _ = fit_power_law(dx[keep][None, :], err[keep])
    return slope
