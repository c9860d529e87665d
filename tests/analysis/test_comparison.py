"""src/analysis/comparison.py: tag filters as MLflow search strings, the variant order, and the
summary's seed threshold (the whole comparison on seeded stores: tests/tools/test_compare_runs.py)."""
import numpy as np
import pytest
from scipy.stats import ttest_ind

from src import stats
from src.analysis import comparison


def test_tags_become_a_finished_runs_filter_quoted_around_what_the_value_holds():
    tags = comparison.parse_tags(["sweep=abc", " seed = 1", "note=it's"])
    assert tags == {"sweep": "abc", "seed": " 1", "note": "it's"}
    assert comparison.filter_string(tags) == ("attributes.status = 'FINISHED' and tags.`sweep` = 'abc' and "
                                              "tags.`seed` = ' 1' and tags.`note` = \"it's\"")
    for bad in ("novalue", "=x", "q=it's \"both\""):
        with pytest.raises(comparison.Refusal, match="bad --tag"):
            comparison.parse_tags([bad])


def test_variants_in_paper_order_then_by_name_and_a_split_below_min_seeds_is_not_compared():
    assert comparison.ordered({"zeta", "control", "alpha", "baseline", "dynamic"}) == [
        "baseline", "dynamic", "control", "alpha", "zeta"]
    rec = lambda train, test: {"train": train, "test": test}  # noqa: E731
    runs = {"baseline": {"g": [rec(1.0, np.nan), rec(2.0, np.nan), rec(3.0, 1.0)]},
            "dynamic": {"g": [rec(2.0, 1.0), rec(3.0, 2.0), rec(4.0, 3.0)]}}
    rows, poi = comparison.summarize(runs, ["g"], min_seeds=3, reps=300)
    assert rows["baseline"]["train_n_seeds"] == 3 and rows["baseline"]["test_n_seeds"] == 1
    assert "test_mean" not in rows["baseline"] and np.isclose(rows["dynamic"]["train_mean"], 3.0)
    (label, cell), = poi
    assert label == "P(dynamic > baseline)" and cell["test"] is None
    want = stats.probability_of_improvement_ci({"g": np.array([2.0, 3, 4])}, {"g": np.array([1.0, 2, 3])}, reps=300)
    assert np.allclose(cell["train"], want)


def test_each_task_and_split_gets_welchs_test_and_the_table_is_one_family():
    rec = lambda train, test: {"train": train, "test": test, "train_fallback": False}  # noqa: E731
    runs = {"baseline": {"g": [rec(1.0, np.nan), rec(2.0, 0.0), rec(3.0, 1.0)], "h": [rec(5.0, 5.0)] * 3},
            "dynamic": {"g": [rec(12.0, 1.0), rec(13.0, 2.0), rec(14.0, 3.0)], "h": [rec(5.0, 5.0)] * 3},
            "control": {"g": [rec(1.5, 1.0), rec(2.5, 2.0), rec(3.5, 3.0)]}}
    family = comparison.tests(runs, ["g", "h"], min_seeds=2)
    got = {(t["comparison"], t["game"]): t for t in family}
    # g and h train/test for dynamic - baseline (h: identical values, no test possible, NaN p), g for - control
    assert set(got) == {("dynamic − baseline, train", "g"), ("dynamic − baseline, test", "g"),
                        ("dynamic − baseline, train", "h"), ("dynamic − baseline, test", "h"),
                        ("dynamic − control, train", "g"), ("dynamic − control, test", "g")}
    t = got["dynamic − baseline, train", "g"]
    assert t["mean"] == 11.0 and np.isclose(t["p_t"], ttest_ind([12.0, 13, 14], [1.0, 2, 3], equal_var=False).pvalue)
    assert np.isnan(got["dynamic − baseline, train", "h"]["p_t"])
    finite = [x["p_t"] for x in family if np.isfinite(x["p_t"])]
    assert np.isclose(t["p_holm"], min(1.0, len(finite) * t["p_t"]))  # the smallest p of the 4 finite ones
    md = comparison.markdown(runs, *comparison.summarize(runs, ["g", "h"], 2, 100), ["g", "h"], {}, 100, 2, family)
    assert f"Tests (one family of {len(family)}" in md and "| dynamic − baseline, train | g | 3 | **+11" in md
