"""src/analysis/mixtures.py: the fits are scikit-learn's, and AIC finds well-separated clusters."""
from __future__ import annotations

import numpy as np
from sklearn.mixture import GaussianMixture

from src.analysis.mixtures import information_criteria, mixture_fits


def test_aic_picks_three_separated_clusters_and_matches_sklearn():
    rng = np.random.default_rng(0)
    x = np.concatenate([rng.normal(m, 0.05, 60) for m in (0.0, 1.0, 2.0)]).reshape(-1, 1)
    fits = mixture_fits(x, range(1, 6), n_init=2, seed=0)
    aic, bic = information_criteria(x, fits)
    assert [f.n_components for f in fits] == [1, 2, 3, 4, 5] and int(np.argmin(aic)) + 1 == 3
    direct = GaussianMixture(3, n_init=2, random_state=0).fit(x)
    assert np.isclose(aic[2], direct.aic(x)) and np.isclose(bic[2], direct.bic(x))
    assert sorted(np.round(fits[2].means_.ravel(), 1)) == [0.0, 1.0, 2.0]
