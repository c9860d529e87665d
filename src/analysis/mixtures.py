"""Gaussian mixtures over true values (the paper's Fig. 2 and its choice of N_b by AIC): scikit-learn's
GaussianMixture, fitted with one BLAS/OpenMP thread (the fits are tiny: more threads only contend)."""
from __future__ import annotations

import numpy as np
from sklearn.mixture import GaussianMixture
from threadpoolctl import threadpool_limits


def mixture_fits(x: np.ndarray, components, covariance: str = "full", n_init: int = 1, seed: int = 0) -> list:
    """One GaussianMixture fitted to x [N, D] per component count in `components`."""
    x = np.asarray(x, dtype=float)
    with threadpool_limits(1):
        return [GaussianMixture(c, covariance_type=covariance, n_init=n_init, random_state=seed).fit(x)
                for c in components]


def information_criteria(x: np.ndarray, fits: list) -> tuple[list, list]:
    """(AIC, BIC) of each fit on x."""
    x = np.asarray(x, dtype=float)
    return [float(g.aic(x)) for g in fits], [float(g.bic(x)) for g in fits]
