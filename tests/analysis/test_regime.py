"""src/analysis/regime.py: the per-run measures from real MLflow histories, the paired comparison and
power statement against a hand computation, earlier records filling cells, the table and figure."""
import json

import mlflow
import numpy as np
import pytest
from scipy.stats import t as t_dist, ttest_1samp

from src.analysis import regime
from src.runtime.runs import children_by_cell
from src.errors import ConfigError
from tools import regime_map


def test_the_grid_orders_its_cells_setting_critic_seed_and_its_key_names_the_whole_grid():
    grid = regime.Grid(("no_cue", "shared_goal"), ("baseline", "dynamic"), 3, 4096)
    assert grid.cells[:4] == [("no_cue", "baseline", 0), ("no_cue", "baseline", 1), ("no_cue", "baseline", 2),
                              ("no_cue", "dynamic", 0)] and len(grid.cells) == 12
    keys = {grid.key, regime.Grid(("no_cue",), ("baseline", "dynamic"), 3, 4096).key,
            regime.Grid(("no_cue", "shared_goal"), ("baseline", "dynamic"), 3, 4096, ("seed=1",)).key,
            regime.Grid(("no_cue", "shared_goal"), ("baseline", "dynamic"), 3, 8192).key}
    assert len(keys) == 4 and all(len(k) == 16 for k in keys)
    assert regime.Grid(("a",), ("b",), 1, 1, ("x=1", "y=2")).key == regime.Grid(("a",), ("b",), 1, 1, ("y=2", "x=1")).key
    # the key of the grid recorded in docs/ (its parent run carries it): the formula must not drift
    full = regime.Grid(tuple(regime.SETTINGS), ("baseline", "dynamic"), 10, 40960, ("trainer.torch_threads=1",))
    assert full.key == "bd0458c289086b8d"
    assert regime.Grid(tuple(regime.SETTINGS), ("baseline", "dynamic"), 10, 40960, ("trainer.torch_threads=1",),
                       first_seed=0).key == full.key


def test_a_replication_grid_takes_new_seeds_and_names_another_sweep():
    grid = regime.Grid(("small_net",), ("baseline", "dynamic"), 3, 4096, first_seed=100)
    assert grid.seed_list == [100, 101, 102]
    assert grid.cells == [("small_net", c, s) for c in ("baseline", "dynamic") for s in (100, 101, 102)]
    assert grid.key != regime.Grid(("small_net",), ("baseline", "dynamic"), 3, 4096).key


def test_measures_and_the_paired_comparison_against_a_hand_computation(tmp_path):
    """Children with known histories in a real MLflow store: each measure is the mean or the last
    value of its metric; the comparison pairs by seed (a seed missing on one side drops out)."""
    client = mlflow.MlflowClient(f"sqlite:///{tmp_path}/mlflow.db")
    grid = regime.Grid(("default",), ("baseline", "dynamic"), 4, 40960)
    exp_id = client.create_experiment("multiscene")
    parent = client.create_run(exp_id, tags={"sweep_key": grid.key}).info.run_id
    rng = np.random.default_rng(0)
    truth = {}
    for i, (g, critic, seed) in enumerate(grid.cells):
        if critic == "dynamic" and seed == 3:
            continue  # cell not finished: the pair drops out
        rid = client.create_run(exp_id, tags={"mlflow.parentRunId": parent, "sweep_cell": str(i)}).info.run_id
        hist = {m: rng.normal(size=5) + (1.0 if critic == "dynamic" else 0.0) for m in
                {metric for metric, _, _ in regime.MEASURES.values()}}
        for metric, values in hist.items():
            for step, v in enumerate(values):
                client.log_metric(rid, metric, float(v), step=step)
        client.set_terminated(rid, "FINISHED")
        truth[(critic, seed)] = {name: (hist[metric].mean() if how == "mean" else hist[metric][-1])
                                 for name, (metric, how, _) in regime.MEASURES.items()}
    done = children_by_cell(client, exp_id, parent, "FINISHED")
    result = regime.collect(grid, client, done, parent)
    assert result["key"] == grid.key and all(r["parent_run_id"] == parent for r in result["runs"] if r["run_id"])
    got = {(r["critic"], r["seed"]): r for r in result["runs"] if r["run_id"]}
    assert set(got) == set(truth)
    for k, want in truth.items():
        assert all(np.isclose(got[k][m], want[m]) for m in regime.MEASURES)
    cmp = result["settings"][0]["vs_baseline"]["dynamic"]["return_auc"]
    d = np.array([truth[("dynamic", s)]["return_auc"] - truth[("baseline", s)]["return_auc"] for s in range(3)])
    assert cmp["pairs"] == 3 and np.isclose(cmp["diff"], d.mean()) and np.isclose(cmp["median"], np.median(d))
    half = t_dist.ppf(0.975, 2) * d.std(ddof=1) / np.sqrt(3)
    assert np.allclose([cmp["ci_low"], cmp["ci_high"]], [d.mean() - half, d.mean() + half])
    assert np.isclose(cmp["p_t"], ttest_1samp(d, 0).pvalue)
    signs = np.array(np.meshgrid(*[[-1, 1]] * 3)).reshape(3, -1).T  # the 8 sign patterns, exactly
    assert np.isclose(cmp["p_signflip"], np.mean(np.abs(signs @ d) >= abs(d.sum()) - 1e-12))
    # the family is the table's 6 tests: Holm's smallest p is 6 x the smallest raw p
    family = result["settings"][0]["vs_baseline"]["dynamic"]
    raw = min(c["p_t"] for c in family.values())
    assert np.isclose(min(c["p_holm"] for c in family.values()), min(1.0, 6 * raw))
    assert all(c["q_bh"] <= c["p_holm"] + 1e-12 for c in family.values())
    assert np.isclose(cmp["detectable"], 2.801585 * d.std(ddof=1) / np.sqrt(3), rtol=1e-5)
    dyn = np.array([truth[("dynamic", s)]["return_auc"] for s in range(3)])
    base = np.array([truth[("baseline", s)]["return_auc"] for s in range(3)])
    assert np.isclose(cmp["p_greater"], np.mean([(a > b) + 0.5 * (a == b) for a in dyn for b in base]))
    md = regime.markdown(result, [])
    assert "| default | dynamic − baseline | 3 | " in md and f"{cmp['p_greater']:.2f}" in md
    assert "Family: 6 tests." in md and "Surviving Holm (family-wise 5%, on p_t)" in md
    assert f"Runs finished: 7 of 8; by the parent run (store) they were measured in: {parent} 7." in md
    regime.plot(result, tmp_path / "map.png")
    assert (tmp_path / "map.png").stat().st_size > 10_000

    # --previous: an earlier store's record fills the cell this store has not finished, and only that one
    missing = next(i for i, c in enumerate(grid.cells) if c == ("default", "dynamic", 3))
    earlier = {"parent_run_id": "elsewhere", "key": grid.key, "runs": [
        {"cell": missing, "setting": "default", "critic": "dynamic", "seed": 3, "run_id": "r3",
         **{m: 100.0 for m in regime.MEASURES}},
        {"cell": 0, "setting": "default", "critic": "baseline", "seed": 0, "run_id": "r0", **{m: -100.0 for m in regime.MEASURES}}]}
    (tmp_path / "prev.json").write_text(json.dumps(earlier))
    merged = regime.collect(grid, client, done, parent, [tmp_path / "prev.json"])
    assert merged["runs"][missing]["run_id"] == "r3" and merged["runs"][missing]["parent_run_id"] == "elsewhere"
    assert merged["runs"][0]["run_id"] != "r0" and np.isclose(merged["runs"][0]["kl"], truth[("baseline", 0)]["kl"])
    assert merged["settings"][0]["vs_baseline"]["dynamic"]["return_auc"]["pairs"] == 4
    assert f"{parent} 7, elsewhere 1." in regime.markdown(merged, [])
    for change, says in [({"key": "0" * 16}, "sweep key 0000000000000000"),
                         ({"key": "0" * 16, "overrides": [], "steps": 99}, "same --steps"),
                         ({"settings": [{"setting": "default", "overrides": ["seed=1"]}]}, "setting default ran with"),
                         ({"runs": None}, "not a readable")]:
        (tmp_path / "prev.json").write_text(json.dumps({**earlier, **change}))
        with pytest.raises(ConfigError, match=says):
            regime.collect(grid, client, done, parent, [tmp_path / "prev.json"])

    # another sweep of the grid with the same steps and overrides (here: with control too) takes the
    # runs by (setting, critic, seed) and does not run them: only its control cells are left to run
    (tmp_path / "prev.json").write_text(json.dumps({**earlier, "key": "0" * 16, "overrides": [], "steps": grid.steps}))
    wider = regime.Grid(("default",), ("baseline", "dynamic", "control"), 4, 40960)
    filled = regime.previous_runs([tmp_path / "prev.json"], wider)
    assert sorted(filled) == [0, 4 + 3]  # baseline seed 0 and dynamic seed 3, at their cells in the wider grid
    assert filled[7]["run_id"] == "r3" and filled[7]["cell"] == 7

    # --previous twice: the first file that has a cell fills it, the second fills what the first lacks
    second = {**earlier, "parent_run_id": "second", "key": "0" * 16, "overrides": [], "steps": grid.steps, "runs": [
        {"cell": 0, "setting": "default", "critic": "dynamic", "seed": 3, "run_id": "other r3", **{m: 1.0 for m in regime.MEASURES}},
        {"cell": 1, "setting": "default", "critic": "control", "seed": 1, "run_id": "c1", **{m: 2.0 for m in regime.MEASURES}}]}
    (tmp_path / "second.json").write_text(json.dumps(second))
    filled = regime.previous_runs([tmp_path / "prev.json", tmp_path / "second.json"], wider)
    assert sorted(filled) == [0, 7, 8 + 1] and filled[7]["run_id"] == "r3" and filled[9]["parent_run_id"] == "second"


def test_a_table_with_control_compares_dynamic_with_control_too_and_adjusts_over_all_its_tests(tmp_path):
    """rerender on a record: dynamic - baseline, control - baseline and dynamic - control per setting,
    one family of 3 x 6 tests; a difference strong enough survives Holm and is bold, the rest not."""
    rng = np.random.default_rng(1)
    runs = []
    for critic, shift in (("baseline", 0.0), ("dynamic", 3.0), ("control", 0.0)):
        for seed in range(10):
            runs.append({"setting": "default", "critic": critic, "seed": seed, "run_id": f"{critic}{seed}",
                         "parent_run_id": "p", **{m: float(rng.normal()) for m in regime.MEASURES},
                         "return_auc": float(seed + shift + 0.01 * rng.normal())})
    record = {"critics": ["baseline", "dynamic", "control"], "seeds": 10, "steps": 1, "runs": runs,
              "settings": [{"setting": "default"}]}
    result = regime.rerender(record)
    row = result["settings"][0]
    assert set(row["vs_baseline"]) == {"dynamic", "control"} and set(row["vs_control"]) == {"dynamic"}
    assert np.isclose(row["vs_control"]["dynamic"]["return_auc"]["diff"], 3.0, atol=0.02)
    found = [(label, m) for label, per in regime.comparisons(row) for m, c in per.items() if c["p_holm"] < 0.05]
    assert found == [("dynamic − baseline", "return_auc"), ("dynamic − control", "return_auc")]
    md = regime.markdown(result, [])
    assert "Family: 18 tests." in md and md.count("**") == 2 * 4  # two bold cells in the table, the same two in the leads
    assert "Surviving Holm (family-wise 5%, on p_t): 2 (default dynamic − baseline return_auc; default dynamic − control return_auc)." in md
    (tmp_path / "map.json").write_text(json.dumps(record))
    assert regime_map.main(["--render", str(tmp_path / "map.json")]) == 0
    assert json.loads((tmp_path / "map.json").read_text())["settings"][0]["vs_control"]["dynamic"]["return_auc"]["p_holm"] < 0.05
    assert (tmp_path / "map.md").read_text() == md and (tmp_path / "map.png").stat().st_size > 10_000


def test_a_pre_registered_analysis_takes_one_family_per_measure_the_sign_flip_p_and_log_ratios():
    rng = np.random.default_rng(3)
    settings, critics = ("default", "delayed_cue"), ("baseline", "dynamic", "oracle_after_cue")
    runs = [{"setting": g, "critic": c, "seed": s, **{m: float(rng.uniform(0.5, 2.0)) for m in regime.MEASURES}}
            for g in settings for c in critics for s in range(6)]
    analysis = {"families": "measure", "p_key": "p_signflip", "log_ratio": ["pred_error_auc"]}
    rows = regime.tabulate(runs, settings, critics, analysis)
    labels = [label for label, _ in regime.comparisons(rows[0])]
    assert labels == ["dynamic − baseline", "oracle_after_cue − baseline", "oracle_after_cue − dynamic"]
    by = {(r["setting"], r["critic"], r["seed"]): r for r in runs}
    cmp = rows[1]["vs_dynamic"]["oracle_after_cue"]["pred_error_auc"]
    d = np.array([np.log(by[("delayed_cue", "oracle_after_cue", s)]["pred_error_auc"])
                  - np.log(by[("delayed_cue", "dynamic", s)]["pred_error_auc"]) for s in range(6)])
    assert np.isclose(cmp["diff"], d.mean()) and cmp["log_ratio"]
    # each measure's family is its 2 settings x 3 contrasts, adjusted on the sign-flip p
    family = [per["pred_error_auc"] for row in rows for _, per in regime.comparisons(row)]
    assert len(family) == 6
    assert np.isclose(min(c["p_holm"] for c in family), min(1.0, 6 * min(c["p_signflip"] for c in family)))
    md = regime.markdown({"settings": rows, "runs": [], "analysis": analysis, "critics": list(critics)}, [])
    assert "Family pred_error_auc: 6 tests." in md and "exact sign-flip test survives Holm's correction over its measure's family" in md
    with pytest.raises(ConfigError, match="families is table or measure"):
        regime.tabulate(runs, settings, critics, {"families": "setting"})
