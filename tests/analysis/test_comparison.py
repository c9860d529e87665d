"""src/analysis/comparison.py: tag filters as MLflow search strings, the variant order, and the
summary's seed threshold (the whole comparison on seeded stores: tests/tools/test_compare_runs.py)."""
import numpy as np
import pytest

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
