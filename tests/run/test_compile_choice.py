"""`trainer.compile: auto`: the faster of eager and compiled by a timing of the run's own shapes
(a patched clock here), recorded as true/false in the run's params and checkpoint."""
from __future__ import annotations

from pathlib import Path

import mlflow
import pytest
import torch

from src.config import load_config
from src.errors import ConfigError
from src.models.impala import ImpalaCNN
from src.run import compile_choice
from src.train import train
from tiny import tiny_cfg

SMALL = ["model.channels=[4,8,8]", "model.hidden_size=32", "env.num_envs=4", "algo.num_steps=8",
         "algo.num_minibatches=2", "algo.update_epochs=3"]


@pytest.fixture
def clock(monkeypatch):
    """A fake clock that a trunk call advances by cost[mode] seconds per frame (mode: eager or
    compiled), and a compile that only marks the trunk: no inductor in the default suite."""
    state = {"now": 0.0, "cost": {"eager": 1.0, "compiled": 1.0}, "compiles": 0}
    forward = ImpalaCNN.forward

    def timed_forward(self, obs):
        state["now"] += state["cost"]["compiled" if getattr(self, "_marked", False) else "eager"] * obs.shape[0]
        return forward(self, obs)

    def mark(self, *args, **kwargs):
        state["compiles"] += 1
        self._marked = True

    monkeypatch.setattr(ImpalaCNN, "forward", timed_forward)
    monkeypatch.setattr(ImpalaCNN, "compile", mark)
    monkeypatch.setattr(compile_choice, "TIMER", lambda: state["now"])
    return state


@pytest.mark.parametrize("compiled_cost, expected", [(0.5, True), (2.0, False), (1.0, False)])  # a tie stays eager
def test_auto_takes_the_faster_of_eager_and_compiled_per_update(clock, compiled_cost, expected):
    clock["cost"]["compiled"] = compiled_cost
    cfg = load_config("coinrun_dynamic.yaml", [*SMALL, "trainer.compile=auto"])
    rng = torch.get_rng_state()
    resolved, choice = compile_choice.resolve(cfg)
    assert torch.equal(torch.get_rng_state(), rng)  # the run's init is untouched
    assert resolved.trainer.compile is expected and choice.compile is expected
    # per update: T=8 inference calls at B=4 frames, 3 epochs x 2 minibatches of 4*8/2 = 16 frames
    frames = 8 * 4 + 3 * 2 * 16
    assert choice.eager_s == pytest.approx(frames * 1.0) and choice.compiled_s == pytest.approx(frames * compiled_cost)
    assert choice.params() == {"compile_auto.eager_s_per_update": frames * 1.0,
                               "compile_auto.compiled_s_per_update": frames * compiled_cost,
                               "compile_auto.choice": expected}
    assert choice.line().startswith(f"compile auto: {'compiled' if expected else 'eager'}, ")
    assert f"{frames * compiled_cost:.3f} s compiled against {frames:.3f} s eager" in choice.line()
    assert resolved.trainer.compile is expected and compile_choice.resolve(resolved) == (resolved, None)


def test_explicit_values_are_not_timed_and_auto_is_false_where_nothing_is_shared(clock, monkeypatch):
    monkeypatch.setattr(compile_choice, "choose", lambda cfg: pytest.fail("timed"))
    for value in ("true", "false"):
        cfg = load_config("coinrun_dynamic.yaml", [f"trainer.compile={value}"])
        assert compile_choice.resolve(cfg) == (cfg, None)
    for name in ("navigation_dynamic_a3c.yaml", "navigation_a2c.yaml", "navigation_dynamic_savn.yaml"):
        resolved, choice = compile_choice.resolve(load_config(name, ["trainer.compile=auto"]))
        assert resolved.trainer.compile is False and choice.params() == {} and "no conv trunk" in choice.line()


def test_auto_is_refused_with_ddp_and_other_values_name_the_choices():
    with pytest.raises(ConfigError, match=r"trainer.compile=auto times one process.*true or false"):
        load_config("coinrun_dynamic.yaml", ["trainer.compile=auto", "trainer.devices=2"])
    with pytest.raises(ConfigError, match=r"trainer.compile='fast' is not allowed; choose one of: true, false, auto"):
        load_config("coinrun_dynamic.yaml", ["trainer.compile=fast"])


@pytest.mark.parametrize("compiled_cost, expected", [(0.25, True), (4.0, False)])
def test_a_run_records_the_choice_and_both_timings(clock, tmp_path, mlflow_uri, compiled_cost, expected, capsys):
    clock["cost"]["compiled"] = compiled_cost
    result = train(tiny_cfg(tmp_path, mlflow_uri, 1, "trainer.compile=auto"))
    params = mlflow.MlflowClient(mlflow_uri).get_run(result["run_id"]).data.params
    assert params["trainer.compile"] == str(expected) and params["compile_auto.choice"] == str(expected)
    eager, compiled = float(params["compile_auto.eager_s_per_update"]), float(params["compile_auto.compiled_s_per_update"])
    assert compiled == pytest.approx(eager * compiled_cost) and eager > 0
    saved = torch.load(Path(result["checkpoint_dir"]) / "last.ckpt", weights_only=True)["hyper_parameters"]["cfg"]
    assert saved["trainer"]["compile"] is expected  # a resume takes the choice, not `auto`
    assert clock["compiles"] == 1 + expected  # the timing's copy, and the run's trunk when chosen
    assert f"compile auto: {'compiled' if expected else 'eager'}, " in capsys.readouterr().out


@pytest.mark.slow  # inductor compiles C++ kernels: about a minute on 2 cores
def test_the_real_timing_compiles_one_graph_for_both_batch_sizes_and_picks_the_faster():
    from torch._dynamo.utils import counters

    torch._dynamo.reset()
    counters.clear()
    cfg = load_config("coinrun_dynamic.yaml", [*SMALL, "trainer.compile=auto", "trainer.torch_threads=1"])
    choice = compile_choice.choose(cfg)
    assert counters["stats"]["unique_graphs"] == 2  # one graph per grad mode serves both batch sizes
    assert choice.eager_s > 0 and choice.compiled_s > 0
    assert choice.compile is (choice.compiled_s < choice.eager_s)
