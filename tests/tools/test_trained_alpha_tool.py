"""tools/trained_alpha.py: a run folder's checkpoints in step order, each measured as the library
measures it, and the refusals."""
import json

import pytest

from src.analysis.trained_alpha import measure_checkpoint
from src.errors import ConfigError
from tiny import tiny_multiscene_run
from tools import trained_alpha


def test_every_checkpoint_of_a_run_folder_in_step_order(tmp_path, capsys):
    folder = str(tiny_multiscene_run(tmp_path, "trainer.total_steps=2048", "trainer.checkpoint_every_n_updates=1"))
    assert trained_alpha.main([folder, "--episodes", "8", "--out", str(tmp_path / "a.json")]) == 0
    records = json.loads((tmp_path / "a.json").read_text())
    assert [r["env_steps"] for r in records] == [1024, 2048]
    assert records[-1]["test"] == measure_checkpoint(records[-1]["checkpoint"], 8)["test"]
    assert capsys.readouterr().out.count("| test |") == 2
    (tmp_path / "empty").mkdir()
    for path, says in [(tmp_path / "empty", "no update"), (tmp_path / "nope.ckpt", "no such checkpoint")]:
        with pytest.raises(ConfigError, match=says):
            trained_alpha.parse_args([str(path)])
