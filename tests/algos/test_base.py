"""src/algos/base.py: each module owns "collect, then learn"; its DataModule only hands batches over."""
from __future__ import annotations

import lightning as L
import pytest

from a3c_tiny import a3c_overrides
from nav_tiny import write_tiny_data_dir
from src.algos import build_module
from src.config import load_config

CONFIGS = {"ppo": ("multiscene_dynamic.yaml", ["env.num_envs=4", "algo.num_minibatches=1"]),
           "a2c": ("multiscene_dynamic.yaml", ["algo.name=a2c", "algo.num_workers=4", "algo.update_epochs=1",
                                               "algo.num_minibatches=1"]),
           "a3c": ("navigation_dynamic_a3c.yaml", None), "savn": ("navigation_dynamic_savn.yaml", None)}


@pytest.mark.parametrize("algo", sorted(CONFIGS))
def test_the_datamodule_holds_no_module_and_no_rollout(tmp_path, algo):
    """Nothing below the module calls back into it: its DataModule keeps no reference to a
    LightningModule (only the agent it acts with, or the worker class it starts), and no rollout:
    the module keeps the one copy (`module.rollout`)."""
    name, overrides = CONFIGS[algo]
    if overrides is None:
        write_tiny_data_dir(tmp_path / "scenes")
        overrides = a3c_overrides(tmp_path / "scenes", tmp_path, "sqlite:///x", 400, algo=algo)
    module = build_module(load_config(name, [*overrides, "trainer.torch_threads=1"]))
    dm = module.make_datamodule()
    held = [k for k, v in vars(dm).items() if isinstance(v, L.LightningModule)]
    assert held == [] and not hasattr(dm, "rollout") and hasattr(module, "rollout")
