"""src/analysis/true_value_matrix.py: its options against the tool's, the saved npz, the designed
clusters and the figure (the estimate end to end on real checkpoints:
tests/tools/test_estimate_true_values.py)."""
import json
from dataclasses import fields
from pathlib import Path

import numpy as np

from src.analysis import true_value_matrix as tvm
from src.config import load_config
from tools import estimate_true_values as etv


def test_every_option_of_the_estimate_is_an_option_of_the_tool_with_the_same_default():
    args = etv.parse_args(["--checkpoint", "x.ckpt"])
    opts = tvm.Options(**{f.name: getattr(args, f.name) for f in fields(tvm.Options)})
    assert opts == tvm.Options(checkpoint=Path("x.ckpt"))
    assert etv.parse_args(["--checkpoint", "x.ckpt", "--method", "rollout"]).method in tvm.METHODS


def test_the_npz_holds_every_array_and_the_meta_as_json(tmp_path):
    result = {"levels": np.array([3, 7]), "values": np.arange(6.0).reshape(2, 3),
              "state_level": np.array([3, 7, 7]), "meta": {"method": "finetune", "summary": {}}}
    tvm.write_npz(tmp_path / "v.npz", result)
    data = np.load(tmp_path / "v.npz", allow_pickle=False)
    assert sorted(data.files) == ["levels", "meta", "state_level", "values"]
    assert (data["values"] == result["values"]).all() and json.loads(str(data["meta"])) == result["meta"]


def test_scene_clusters_are_the_environments_design():
    cfg = load_config("multiscene_baseline.yaml", ["env.multiscene.num_clusters=4"])
    assert tvm.scene_cluster(cfg, 10).tolist() == [0, 1, 2, 3, 0, 1, 2, 3, 0, 1]


def test_the_figure_adds_the_monte_carlo_panel_only_with_both_methods():
    rng = np.random.default_rng(0)
    V = rng.normal(size=(2, 4))
    one = {"values": V, "state_level": np.array([1, 0, 1, 0]), "levels": np.array([0, 1])}
    assert len(tvm.figure(one, "t").axes) == 2  # the matrix and its colour bar
    both = dict(one, finetune_values=V, rollout_values=V + 0.1, rollout_stderr=np.full_like(V, 0.05),
                v_hat=rng.normal(size=4))
    fig = tvm.figure(both, "t")
    assert len(fig.axes) == 3 and fig.axes[1].get_title() == "own-level entries"
    assert len(fig.axes[1].collections) >= 1  # the common critic's scatter
