"""src/analysis/value_clusters.py: the multivariate AIC on levels drawn from a known number of clusters,
the values file's checks, and where a written config goes (the tool end to end:
tests/tools/test_cluster_values.py)."""
import numpy as np
import pytest

from src.analysis import value_clusters as vc
from src.config.schema import CONFIG_DIR
from src.errors import ConfigError


def test_the_aic_over_levels_finds_the_three_clusters_the_levels_were_drawn_from():
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(3, 40))
    values = np.repeat(centres, 20, axis=0) + 0.05 * rng.normal(size=(60, 40))  # 60 levels x 40 states
    a = vc.multivariate_aic(values, vc.FitOptions(max_components=6))
    assert a["best"] == 3 and a["best_bic"] == 3 and a["components"] == [1, 2, 3, 4, 5, 6]
    assert a["pca_dims"] == 2 and a["pca_explained_variance"] >= 0.9  # 3 centres span 2 dims
    assert np.allclose(a["aic_per_level"], np.array(a["aic"]) / 60)
    assert vc.spread_states(values, 2) == [int(k) for k in np.argsort(-values.std(axis=0), kind="stable")[:2]]


def test_a_values_file_is_checked_before_any_fit(tmp_path):
    with pytest.raises(ConfigError, match="does not exist"):
        vc.load_values(tmp_path / "none.npz")
    np.savez(tmp_path / "one.npz", values=np.zeros((1, 5)))
    with pytest.raises(ConfigError, match=r"N, K >= 2, got shape \(1, 5\)"):
        vc.load_values(tmp_path / "one.npz")
    np.savez(tmp_path / "nan.npz", values=np.full((3, 3), np.nan))
    with pytest.raises(ConfigError, match="non-finite"):
        vc.load_values(tmp_path / "nan.npz")
    with pytest.raises(ConfigError, match="no 'rollout_values' array"):
        vc.load_values(tmp_path / "nan.npz", "rollout_values")
    (tmp_path / "text.npz").write_text("not a zip")
    with pytest.raises(ConfigError, match="cannot be read as an npz file"):
        vc.load_values(tmp_path / "text.npz")
    assert vc.config_path("coinrun_nb3") == CONFIG_DIR / "coinrun_nb3.yaml"
    assert str(vc.config_path("x.yaml")) == "x.yaml" and str(vc.config_path("a/b")) == "a/b"
