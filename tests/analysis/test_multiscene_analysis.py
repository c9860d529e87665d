"""src/analysis/multiscene.py: the per-variant summary against src/stats, the GMM/AIC fits on values
with a known number of clusters, and the table's formatting (the whole table from real runs:
tests/tools/test_multiscene_table.py)."""
import numpy as np

from src import stats
from src.analysis import multiscene
from src.config.schema import VARIANTS


def _runs():
    rng = np.random.default_rng(0)
    runs = []
    for seed in range(3):
        for k, v in enumerate(VARIANTS):
            values = np.concatenate([c + 0.01 * rng.standard_normal(20) for c in (0.0, 1.0, 2.0)])
            runs.append({"variant": v, "seed": seed, "run_id": f"{v}{seed}", "designed_clusters": 3,
                         "final": {key: float(seed + k) for key, _, _ in multiscene.COLUMNS},
                         "true_values": values, "v_hat": np.full(60, 0.5) + 0.01 * rng.standard_normal(60),
                         "curve": ([0, 1024], [1.0, 0.5])})
    return runs


def test_summarize_is_each_variants_mean_and_interval_over_seeds():
    runs = _runs()
    runs[0]["final"]["return_test"] = float("nan")  # a run without a test evaluation drops out of that column
    table = multiscene.summarize(runs, reps=500)
    for k, v in enumerate(VARIANTS):
        assert table[v]["n_seeds"] == 3
        assert np.allclose(table[v]["return_train"], stats.mean_ci(np.array([0.0, 1, 2]) + k))
    assert np.allclose(table[VARIANTS[0]]["return_test"], stats.mean_ci(np.array([1.0, 2.0])))
    assert multiscene.fmt((1.0, 0.5, 1.5)) == "1.000 ± 0.500" and multiscene.fmt((np.nan,) * 3) == "n/a"


def test_the_bic_finds_three_well_separated_clusters_and_one_for_a_single_lump(tmp_path):
    runs = _runs()
    multiscene.fit_mixtures(runs, n_init=3)
    # 20 values a cluster: no fit merges clusters, most find exactly 3 (a sample of 20 may look
    # bimodal, and the AIC penalises less than the BIC); the single lump is one component
    bic_best = [int(np.argmin(r["bic_true"])) + 1 for r in runs]
    assert min(bic_best) >= 3 and min(r["gmm_true"] for r in runs) >= 3 and bic_best.count(3) > len(runs) / 2
    assert all(r["gmm_vhat"] == 1 for r in runs)
    assert all(len(r["aic_true"]) == multiscene.MAX_COMPONENTS and multiscene._delta_aic(r) >= 0 for r in runs)
    md = multiscene.markdown(multiscene.summarize(runs, reps=200), runs, seeds=3, quick=True, wall=120.0)
    picks = sum(r["gmm_true"] == 3 for r in runs)
    assert f"the AIC picks the designed 3 clusters in {picks} of {len(runs)} runs" in md
    assert f"the BIC picks 3 in {bic_best.count(3)} of {len(runs)}" in md
    assert "Training time: 2.0 min summed over" in md and "(--quick)" in md
    multiscene.write_gmm_csv(tmp_path / "gmm.csv", runs)
    assert len((tmp_path / "gmm.csv").read_text().splitlines()) == 1 + 2 * len(runs)
    files = multiscene.plot(tmp_path, runs, reps=100)
    assert all(f.stat().st_size > 5_000 for f in files)
