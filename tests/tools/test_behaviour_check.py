"""tools.behaviour_check: a run's histories from a real MLflow store without the wall-clock
metrics, and the comparison that names what differs."""
from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import mlflow

from tools import behaviour_check as bc

ROOT = Path(__file__).resolve().parents[2]


def test_histories_keep_every_metric_but_the_wall_clock_ones(tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    client = mlflow.MlflowClient(uri)
    run = client.create_run(client.create_experiment("x")).info.run_id
    client.log_param(run, "trainer.precision", "32-true")
    for step in (2, 0, 1):
        for name in ("losses/value", "charts/SPS", "system/cpu_utilization_percentage", "eval/video_seconds_per_episode"):
            client.log_metric(run, name, float(step) / 3, step=step)
    got = bc.histories(uri)
    assert set(got["metrics"]) == {"losses/value"} and got["params"] == {"trainer.precision": "32-true"}
    assert got["metrics"]["losses/value"] == [[0, 0.0], [1, 1 / 3], [2, 2 / 3]]  # in step order, exact


def test_the_comparison_names_each_metric_that_differs_and_the_cli_exits_accordingly(tmp_path):
    base = {"commit": "a" * 40, "runs": {"a3c": {"metrics": {"losses/value": [[0, 1.0], [1, 0.5]],
                                                             "charts/episodes": [[0, 3.0]]}, "params": {}}}}
    same = json.loads(json.dumps(base))
    assert bc.differences(base, same) == []
    other = json.loads(json.dumps(base))
    other["runs"]["a3c"]["metrics"]["losses/value"][1][1] = 0.5000000000000001  # one ulp away
    del other["runs"]["a3c"]["metrics"]["charts/episodes"]
    other["runs"]["savn"] = {"metrics": {}, "params": {}}
    lines = bc.differences(base, other)
    assert lines == ["a3c charts/episodes: only in the first",
                     "a3c losses/value: differs at entry 1: [1, 0.5] vs [1, 0.5000000000000001] (2 vs 2 entries)",
                     "savn: only in the second"]
    for name, data in (("a", base), ("b", same), ("c", other)):
        (tmp_path / f"{name}.json").write_text(json.dumps(data))

    def cli(*args):
        return subprocess.run([sys.executable, "-m", "tools.behaviour_check", *args], cwd=ROOT, capture_output=True,
                              text=True, timeout=120)

    ok, bad = cli("--compare", str(tmp_path / "a.json"), str(tmp_path / "b.json")), \
        cli("--compare", str(tmp_path / "a.json"), str(tmp_path / "c.json"))
    assert ok.returncode == 0 and ok.stdout.startswith("bit-identical: aaaaaaaa")
    assert bad.returncode == 1 and "a3c losses/value: differs at entry 1" in bad.stdout
    missing = cli("--compare", str(tmp_path / "a.json"), str(tmp_path / "nope.json"))
    assert missing.returncode == 2 and missing.stderr.strip().count("\n") == 0 and "not a readable" in missing.stderr
    assert cli("--out", str(tmp_path / "x.json"), "--runs", "bogus").returncode == 2
