"""tools/head_check.py on a real (tiny) multi-scene checkpoint: the written table and its refusals."""
import json

import pytest

from src.errors import ConfigError
from tiny import tiny_multiscene_run
from tools import head_check


@pytest.mark.slow  # ~15-30 s: a tiny training run and Monte Carlo values (the library: tests/analysis/test_head_check.py)
def test_the_check_on_a_real_checkpoint(tmp_path):
    ckpt = str(tiny_multiscene_run(tmp_path) / "last.ckpt")
    out = tmp_path / "check"
    assert head_check.main([ckpt, "--states", "16", "--rollouts", "1", "--restarts", "2", "--steps", "5",
                            "--out", str(out)]) == 0
    (result,) = json.loads((out / "head_check.json").read_text())
    assert result["setting"] == "default" and result["env_steps"] == 1024
    heads = result["check"]["true_value"]["heads"]
    assert set(heads) == {"linear", "dynamic", "dynamic_spread", "control", "oracle"} and len(heads["linear"]) == 2
    assert "accuracy" in heads["dynamic"][0] and "accuracy" not in heads["linear"][0]
    md = (out / "head_check.md").read_text()
    assert "## default (seed 0, 1024 env steps" in md and "| oracle |" in md


def test_what_the_command_line_refuses(tmp_path):
    ckpt = tmp_path / "last.ckpt"
    ckpt.write_bytes(b"")  # the file's contents are read only after the command line is checked
    for argv, says in [([str(tmp_path / "none.ckpt")], "no checkpoint file"), ([str(ckpt), "--states", "2"], "--states"),
                       ([str(ckpt), "--heads", "linear,nope"], "--heads"), ([str(ckpt), "--restarts", "0"], "--restarts")]:
        with pytest.raises(ConfigError, match=says):
            head_check.parse_args(argv)
