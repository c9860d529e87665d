"""The oracle critics (beyond the paper): Eq. 8-9 with the true alpha*, checked by hand, through the
rollout (the carry's episode step, the stored minibatch's replay) and in a real training run."""
import subprocess
import sys

import numpy as np
import pytest
import torch

from src.config import load_config
from src.config.critics import CRITICS, critic_spec
from src.envs import make_env
from src.errors import ConfigError
from src.models.build import build_agent
from src.models.critics import OracleCritic, make_critic
from src.rollout.collector import collect_segment
from src.rollout.runner import RecurrentRunner
from src.rollout.storage import RolloutStorage, replay_inputs

DELAYED = ["env.multiscene.cue=delayed", "env.multiscene.cue_delay=4"]


def test_oracle_value_on_hand_set_weights():
    # N_b = 3, mu = identity(h): for h = [1, 2, 4], mu = [1, 2, 4]. Scene 5 is in cluster 5 mod 3 = 2.
    critic = OracleCritic(in_features=3, num_basis=3, cue_step=4)
    with torch.no_grad():
        critic.mu.weight.copy_(torch.eye(3))
        critic.mu.bias.zero_()
    h = torch.tensor([[1.0, 2.0, 4.0]] * 3)
    out = critic(h, (torch.tensor([5, 5, 3]), torch.tensor([3, 4, 9])))
    # t = 3 < 4: uniform, V = 7/3; t = 4: one-hot cluster 2, V = 4; scene 3 (cluster 0) at t = 9: V = 1.
    assert torch.allclose(out["alpha"][0], torch.full((3,), 1 / 3))
    assert out["alpha"][1].tolist() == [0.0, 0.0, 1.0] and out["alpha"][2].tolist() == [1.0, 0.0, 0.0]
    assert torch.allclose(out["value"], torch.tensor([7 / 3, 4.0, 1.0]))
    assert torch.equal(out["mu"], h)


def test_the_oracle_from_t0_is_one_hot_at_every_step_and_a_never_shown_cue_leaves_it_uniform():
    scene = (torch.arange(6), torch.zeros(6, dtype=torch.long))
    assert torch.equal(make_critic("oracle", 4, 3, cue_step=7)(torch.ones(6, 4), scene)["alpha"].argmax(-1),
                       torch.arange(6) % 3)  # `oracle` ignores the cue step
    never = make_critic("oracle_after_cue", 4, 3, cue_step=None)(torch.ones(6, 4), (scene[0], scene[1] + 15))
    assert torch.allclose(never["alpha"], torch.full((6, 3), 1 / 3))


def test_the_oracle_refuses_a_forward_without_the_scene():
    with pytest.raises(ValueError, match="scene"):
        OracleCritic(4, 3)(torch.zeros(2, 4))


def test_gradients_reach_mu_only():
    critic = OracleCritic(4, 3)
    critic(torch.randn(5, 4), (torch.arange(5), torch.zeros(5, dtype=torch.long)))["value"].sum().backward()
    assert critic.mu.weight.grad.abs().sum() > 0 and [n for n, _ in critic.named_parameters()] == ["mu.weight", "mu.bias"]


def test_the_table_marks_the_oracles_as_mixtures_beyond_the_paper():
    assert [n for n, s in CRITICS.items() if s.paper] == ["baseline", "dynamic", "control"]
    assert critic_spec("oracle_after_cue").mixture and critic_spec("oracle_after_cue").after_cue
    assert not critic_spec("oracle").after_cue


@pytest.mark.parametrize("extra, match", [
    (["env.name=procgen", "env.game=coinrun"], "known clusters"),
    (["model.num_basis=4"], "num_clusters=3"),
    (["model.alpha_temperature=2"], "dynamic critic only"),
])
def test_config_checks_refuse_the_oracle_where_it_has_no_meaning(extra, match):
    with pytest.raises(ConfigError, match=match):
        load_config("multiscene_dynamic.yaml", ["model.critic=oracle", *extra])


def test_the_cli_refuses_an_oracle_outside_multiscene_in_one_line(tmp_path):
    r = subprocess.run([sys.executable, "-m", "src.train", "--config", "coinrun_dynamic.yaml", "model.critic=oracle",
                        f"output_dir={tmp_path}"], capture_output=True, text=True, timeout=120)
    assert r.returncode == 2 and len(r.stderr.strip().splitlines()) == 1 and "known clusters" in r.stderr


def test_acting_sees_the_true_cluster_from_the_cue_step_and_the_replay_gives_the_acting_values():
    cfg = load_config("multiscene_dynamic.yaml", ["model.critic=oracle_after_cue", *DELAYED])
    agent = build_agent(cfg)
    env = make_env(cfg, "train", num_envs=4)
    runner = RecurrentRunner(env, agent, generator=torch.Generator().manual_seed(0))
    storage = RolloutStorage(40, 4, env.spec.obs_shape, hidden_size=cfg.model.hidden_size)
    with torch.no_grad():
        for _ in range(21):  # into the second episode, off the rollout's start
            assert np.array_equal(runner.carry.episode_step.numpy(), env.t)  # the carry counts the env's step
            runner.step(runner.act())
    seg = collect_segment(runner, storage, 0.95, 0.95)
    s = seg.storage
    alpha = s.extras["alpha"]
    cluster = s.level_seed % 3
    known = s.episode_step >= 4
    assert torch.equal(alpha[known].argmax(-1), cluster[known]) and torch.all(alpha[known].max(-1).values == 1)
    assert torch.allclose(alpha[~known], torch.full_like(alpha[~known], 1 / 3))
    batch = s.minibatch(torch.arange(4))
    with torch.no_grad():
        out = agent(batch["obs"], batch["prev_action"], batch["prev_reward"], batch["first"], batch["state"],
                    **replay_inputs(batch, agent))
    assert torch.allclose(out["value"], s.value, atol=1e-5)  # the update's forward pass is the acting one


def test_an_oracle_run_trains_and_logs_the_mixture_diagnostics(tmp_path, mlflow_uri):
    import mlflow
    from src.run.fit import train
    cfg = load_config("multiscene_dynamic.yaml", [
        "model.critic=oracle_after_cue", *DELAYED, "trainer.total_steps=2048", "eval.num_episodes=8",
        "diagnostics.true_values_states=8", "diagnostics.true_values_final_states=8", "eval.video_episodes=0",
        "diagnostics.frame_figures=false", f"logger.tracking_uri={mlflow_uri}", f"output_dir={tmp_path}/out"])
    train(cfg)
    run, = mlflow.MlflowClient(mlflow_uri).search_runs(mlflow.MlflowClient(mlflow_uri).search_experiments()[0].experiment_id)
    m = run.data.metrics
    assert run.data.tags["variant"] == "oracle_after_cue" and np.isfinite(m["losses/value"])
    # after the cue (12 of 16 steps) alpha is one-hot, before it uniform: delta is 1 on 4 of 16 steps
    assert 0.0 < m["diagnostics/confusion"] < 1.0 and "variance/prediction_error" in m
