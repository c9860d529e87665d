"""tools/replication.py and src/analysis/replication.py: the plan's test on hand-made records."""
import json

import numpy as np
import pytest
from scipy.stats import ttest_1samp

from src.errors import ConfigError
from tools import replication as tool


def _record(setting, seeds, shift, rng, drop=()):
    runs = []
    for s in seeds:
        base = float(rng.normal(2.0, 0.3))
        runs.append({"setting": setting, "critic": "baseline", "seed": s, "return_auc": base})
        runs.append({"setting": setting, "critic": "dynamic", "seed": s,
                     "return_auc": None if s in drop else base + shift + float(rng.normal(0, 0.2))})
    return {"runs": runs}


def test_the_plans_test_holm_over_two_and_the_verdict(tmp_path):
    rng = np.random.default_rng(0)
    original = {"runs": _record("small_net", range(10), 0.2, rng)["runs"] + _record("delayed_cue", range(10), 0.2, rng)["runs"]}
    small = _record("small_net", range(100, 120), 0.4, rng, drop=(105,))
    delayed = _record("delayed_cue", range(100, 130), 0.0, rng)
    for name, rec in (("orig", original), ("small", small), ("delayed", delayed)):
        (tmp_path / f"{name}.json").write_text(json.dumps(rec))
    argv = ["--original", str(tmp_path / "orig.json"), "--new", f"small_net={tmp_path}/small.json",
            "--new", f"delayed_cue={tmp_path}/delayed.json", "--out", str(tmp_path / "out")]
    assert tool.main(argv) == 0
    rows = {r["setting"]: r for r in json.loads((tmp_path / "out" / "replication.json").read_text())}
    d = [r["return_auc"] for r in small["runs"] if r["critic"] == "dynamic" and r["return_auc"] is not None]
    b = [r["return_auc"] for r in small["runs"] if r["critic"] == "baseline" and r["seed"] != 105]
    p = ttest_1samp(np.array(d) - np.array(b), 0).pvalue
    s = rows["small_net"]
    assert s["pairs"] == 19 and s["left_out"] == 1 and s["seeds"] == [100, 119]
    assert s["p_ttest_rel"] == pytest.approx(p) and s["p_holm"] == pytest.approx(min(1, 2 * p)) and s["replicated"]
    assert not rows["delayed_cue"]["replicated"] and rows["delayed_cue"]["pooled"]["n"] == 40
    assert "| small_net | return_auc |" in (tmp_path / "out" / "replication.md").read_text()
    with pytest.raises(ConfigError, match="one record for each"):
        tool.parse_args(argv[:4])


def test_a_later_plans_hypothesis_with_its_log_ratio_and_a_bad_one_refused(tmp_path):
    rng = np.random.default_rng(2)
    def record(seeds, factor):
        runs = []
        for s in seeds:
            base = float(rng.uniform(0.8, 1.5))
            runs += [{"setting": "no_cue", "critic": "baseline", "seed": s, "pred_error_final": base},
                     {"setting": "no_cue", "critic": "dynamic", "seed": s, "pred_error_final": base * factor * float(rng.uniform(0.9, 1.1))}]
        return {"runs": runs}
    (tmp_path / "orig.json").write_text(json.dumps(record(range(10), 0.8)))
    new = record(range(100, 130), 0.8)
    (tmp_path / "new.json").write_text(json.dumps(new))
    assert tool.main(["--hypothesis", "no_cue:pred_error_final", "--original", str(tmp_path / "orig.json"),
                      "--new", f"no_cue={tmp_path}/new.json", "--out", str(tmp_path / "out")]) == 0
    row, = json.loads((tmp_path / "out" / "replication.json").read_text())
    by = {(r["critic"], r["seed"]): r["pred_error_final"] for r in new["runs"]}
    logs = np.array([np.log(by[("dynamic", s)]) - np.log(by[("baseline", s)]) for s in range(100, 130)])
    assert row["pairs"] == 30 and row["p_holm"] == pytest.approx(row["p_ttest_rel"]) and row["replicated"]
    assert row["log_ratio"]["mean"] == pytest.approx(logs.mean()) and row["mean"] < 0
    for bad in ("no_cue", "no_cue:nope", "nowhere:pred_error_final"):
        with pytest.raises(ConfigError, match="--hypothesis"):
            tool.parse_args(["--hypothesis", bad, "--new", f"no_cue={tmp_path}/new.json"])
