"""build_agent's fast-path options: trainer.compile (torch.compile of the conv trunk)."""
from __future__ import annotations

import pytest
import torch

from src.config import load_config
from src.models.build import build_agent

SMALL = ["model.channels=[4,8,8]", "model.hidden_size=32"]


def test_compile_keeps_checkpoint_keys_and_marks_only_the_trunk():
    eager = build_agent(load_config("coinrun_dynamic.yaml", SMALL))
    compiled = build_agent(load_config("coinrun_dynamic.yaml", [*SMALL, "trainer.compile=true"]))
    assert list(compiled.state_dict()) == list(eager.state_dict())  # checkpoints interchange
    assert compiled.trunk._compiled_call_impl is not None and eager.trunk._compiled_call_impl is None
    assert compiled.lstm._compiled_call_impl is None


@pytest.mark.parametrize("channels_last", [True, False])
def test_one_compiled_graph_serves_the_rollout_minibatch_and_evaluation_batches(channels_last):
    """CoinRun's frame batches: 64 per rollout step (as many as the image has rows, which dynamo
    would duck-size into one static graph), 2,048 per minibatch, 32 per evaluation step. A
    graph-counting backend stands in for inductor: dynamo's guards, and so its recompiles, are the
    same."""
    from src.models.impala import ImpalaCNN

    graphs = []

    def backend(gm, example_inputs):
        graphs.append(gm)
        return gm.forward

    torch._dynamo.reset()
    trunk = ImpalaCNN((64, 64, 3), (4, 4, 4)).use_channels_last(channels_last)
    eager = [trunk(torch.full((2, 64, 64, 3), 7, dtype=torch.uint8))]
    trunk.compile(backend=backend)
    for batch in (64, 2048, 32, 64, 100):
        obs = torch.randint(0, 256, (batch, 64, 64, 3), dtype=torch.uint8)
        assert trunk(obs).shape == (batch, 256)
    assert len(graphs) == 1
    torch.testing.assert_close(trunk(torch.full((2, 64, 64, 3), 7, dtype=torch.uint8)), eager[0])


@pytest.mark.slow  # inductor compiles C++ kernels: about a minute on 2 cores
def test_compiled_trunk_matches_eager():
    torch.manual_seed(0)
    eager = build_agent(load_config("coinrun_dynamic.yaml", [*SMALL, "trainer.channels_last=false"]))
    compiled = build_agent(load_config("coinrun_dynamic.yaml", [*SMALL, "trainer.channels_last=false",
                                                                "trainer.compile=true"]))
    compiled.load_state_dict(eager.state_dict())
    obs = torch.randint(0, 256, (2, 3, 64, 64, 3), dtype=torch.uint8)
    args = (obs, torch.zeros(2, 3, dtype=torch.long), torch.zeros(2, 3), torch.zeros(2, 3, dtype=torch.bool),
            eager.initial_state(3))
    a, b = eager(*args), compiled(*args)
    torch.testing.assert_close(b["value"], a["value"], rtol=1e-4, atol=1e-5)
    torch.testing.assert_close(b["logits"], a["logits"], rtol=1e-4, atol=1e-5)


@pytest.mark.parametrize("recurrent", [True, False])
def test_a_run_of_the_lstm_and_feed_forward_agents_compiles_one_trunk_graph_per_grad_mode(tmp_path, mlflow_uri,
                                                                                          monkeypatch, recurrent):
    """A real tiny run with trainer.compile=true, rollout (4 frames a step), minibatches (the LSTM's
    2 env sequences x 32 steps, the feed-forward agent's 64 single steps) and two evaluations (8
    envs, episodes ending unevenly): the graph-counting backend sees two graphs, one under no_grad
    (the rollout's and evaluation's inference) and one with autograd (the minibatches; dynamo keys a
    graph on the grad mode), so no batch size recompiles it."""
    from src.models.impala import ImpalaCNN
    from src.train import train
    from tiny import tiny_cfg

    grad_modes = []

    def backend(gm, example_inputs):
        grad_modes.append(torch.is_grad_enabled())
        return gm.forward

    compile_ = ImpalaCNN.compile
    monkeypatch.setattr(ImpalaCNN, "compile", lambda self: compile_(self, backend=backend))
    torch._dynamo.reset()
    train(tiny_cfg(tmp_path, mlflow_uri, 2, "trainer.compile=true", f"model.recurrent={str(recurrent).lower()}",
                   *SMALL, "eval.every_n_updates=1", "eval.num_envs=8", "eval.num_episodes=8"))
    assert sorted(grad_modes) == [False, True]
