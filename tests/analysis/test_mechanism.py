"""src/analysis/mechanism.py: the per-cluster summary against a hand computation (the curves and the
whole check on a real store: tests/tools/test_regime_mechanism.py)."""
import numpy as np

from src.analysis import mechanism


def test_cluster_summary_against_a_hand_computation():
    # 6 scenes, 2 clusters (scene mod 2), 3 bases: cluster 0 leans on basis 2, cluster 1 on basis 0
    rows = [{"level_seed": str(m), "episodes": "5", "rho_0": str(r0), "rho_1": "0.1", "rho_2": str(r2)}
            for m, r0, r2 in [(0, 0.1, 0.6), (1, 0.5, 0.2), (2, 0.1, 0.4), (3, 0.7, 0.2), (4, 0.1, 0.5), (5, 0.6, 0.2)]]
    s = mechanism.cluster_summary(rows, 2)
    assert np.allclose(s["rho"], [[0.1, 0.1, 0.5], [0.6, 0.1, 0.2]])
    assert s["top_basis"] == [2, 0] and s["clusters_with_own_basis"] == 2 and s["num_bases"] == 3
    assert np.allclose(s["top_share"], [0.5 / 0.7, 0.6 / 0.9])
    same = mechanism.cluster_summary([{**r, "rho_0": "0.9"} for r in rows], 2)  # both lean on basis 0
    assert same["top_basis"] == [0, 0] and same["clusters_with_own_basis"] == 0
