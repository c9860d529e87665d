"""PPOModule and A2CModule on fixed batches: training_step against an independent computation of
the loss (and of its gradient), the optimizer and clip settings read back from the built objects,
and one real update moving the loss the right way."""
from __future__ import annotations

import pytest
import torch
from omegaconf import OmegaConf
from torch.distributions import Categorical

from nav_tiny import tiny_overrides, write_tiny_data_dir
from src.algos import build_module
from src.algos.losses import balance_loss
from src.config import load_config
from src.run.trainer import build_trainer

T, B = 6, 4
SMALL = ["model.channels=[4,8,8]", "model.hidden_size=32", "model.num_basis=3", "trainer.channels_last=false"]


def _module(config: str, *extra: str):
    torch.manual_seed(0)
    return build_module(load_config(config, [*SMALL, *extra]))


def _ppo_batch(module, perturb_old: float = 0.0, seed: int = 1) -> dict:
    """A rollout-like batch whose logprob and value are the agent's own (the first minibatch of an
    update), or, with perturb_old, an older policy's (a later minibatch)."""
    g = torch.Generator().manual_seed(seed)
    obs = torch.randint(0, 256, (T, B, 64, 64, 3), generator=g, dtype=torch.uint8)
    first = torch.zeros(T, B, dtype=torch.bool)
    first[0] = True
    first[3, 1] = True
    prev_action = torch.randint(0, 15, (T, B), generator=g)
    prev_reward = torch.randn(T, B, generator=g)
    state = tuple(torch.randn(1, B, 32, generator=g) * 0.1 for _ in range(2))
    with torch.no_grad():
        out = module.agent(obs, prev_action, prev_reward, first, state)
    dist = Categorical(logits=out["logits"])
    action = torch.multinomial(dist.probs.reshape(T * B, -1), 1, generator=g).view(T, B)
    logprob = dist.log_prob(action) - perturb_old * torch.rand(T, B, generator=g)
    value = out["value"] + perturb_old * torch.randn(T, B, generator=g)
    return {"obs": obs, "prev_action": prev_action, "prev_reward": prev_reward, "first": first,
            "state": state, "action": action, "logprob": logprob, "value": value,
            "advantages": torch.randn(T, B, generator=g), "returns": torch.randn(T, B, generator=g)}


def _reference_ppo_loss(module, batch: dict) -> dict:
    """The clipped PPO objective written out here, independently of src.algos.losses."""
    a = module.cfg.algo
    out = module.agent(batch["obs"], batch["prev_action"], batch["prev_reward"], batch["first"], batch["state"])
    logp_all = torch.log_softmax(out["logits"].float(), -1)
    new_logprob = logp_all.gather(-1, batch["action"].unsqueeze(-1)).squeeze(-1)
    entropy = -(logp_all.exp() * logp_all).sum(-1).mean()
    adv = batch["advantages"]
    adv = (adv - adv.mean()) / (adv.std() + 1e-8)
    ratio = (new_logprob - batch["logprob"]).exp()
    pg = torch.max(-adv * ratio, -adv * ratio.clamp(1 - a.clip_coef, 1 + a.clip_coef)).mean()
    v, v_old, ret = out["value"].float(), batch["value"], batch["returns"]
    v_clip = v_old + (v - v_old).clamp(-a.clip_coef, a.clip_coef)
    vloss = 0.5 * torch.max((v - ret) ** 2, (v_clip - ret) ** 2).mean()
    return {"loss": pg - a.ent_coef * entropy + a.vf_coef * vloss, "policy": pg, "value": vloss,
            "entropy": entropy, "clipfrac": ((ratio - 1).abs() > a.clip_coef).float().mean(),
            "approx_kl": ((ratio - 1) - (new_logprob - batch["logprob"])).mean()}


def _grads(module) -> list:
    return [p.grad.clone() if p.grad is not None else None for p in module.agent.parameters()]


@pytest.mark.parametrize("critic", ["baseline", "dynamic", "control"])
def test_ppo_training_step_equals_the_reference_loss_and_gradient(critic):
    module = _module(f"coinrun_{critic}.yaml")
    batch = _ppo_batch(module, perturb_old=0.3)  # a later minibatch: old != new, some ratios clipped
    module.agent.zero_grad()
    loss = module.training_step(batch, 0)
    loss.backward()
    got = _grads(module)
    module.agent.zero_grad()
    ref = _reference_ppo_loss(module, batch)
    ref["loss"].backward()
    torch.testing.assert_close(loss, ref["loss"], rtol=1e-5, atol=1e-6)
    for g, r in zip(got, _grads(module)):
        if r is None:
            assert g is None
        else:
            torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-6)
    logged = {k: m.compute().item() for k, m in module.loss_means.items()}
    for k in ("policy", "value", "entropy", "approx_kl", "clipfrac"):
        assert logged[k] == pytest.approx(ref[k].item(), rel=1e-5, abs=1e-6), k
    assert 0 < logged["clipfrac"] < 1 and logged["approx_kl"] > 0


def test_the_first_minibatch_of_an_update_has_zero_kl_and_clipfrac():
    module = _module("coinrun_dynamic.yaml")
    module.training_step(_ppo_batch(module), 0)
    assert module.loss_means["approx_kl"].compute().item() == pytest.approx(0.0, abs=1e-6)
    assert module.loss_means["clipfrac"].compute().item() == 0.0


def test_loss_means_are_minibatch_size_weighted_over_the_update():
    module = _module("coinrun_baseline.yaml")
    b1, b2 = _ppo_batch(module, seed=1), _ppo_batch(module, seed=2)
    with torch.no_grad():
        v1, v2 = (_reference_ppo_loss(module, b)["value"].item() for b in (b1, b2))
        module.training_step(b1, 0)
        module.training_step(b2, 1)
    assert module.loss_means["value"].compute().item() == pytest.approx((v1 + v2) / 2, rel=1e-5)


def test_one_ppo_update_lowers_its_own_loss():
    module = _module("coinrun_dynamic.yaml")
    batch = _ppo_batch(module)
    opt = module.configure_optimizers()
    with torch.no_grad():
        before = _reference_ppo_loss(module, batch)
    for _ in range(3):
        opt.zero_grad()
        module.training_step(batch, 0).backward()
        opt.step()
    with torch.no_grad():
        after = _reference_ppo_loss(module, batch)
    assert after["loss"] < before["loss"]
    assert after["policy"] < before["policy"] and after["value"] < before["value"]
    assert after["approx_kl"] > 0  # the policy moved away from the batch's


@pytest.mark.parametrize("config,amsgrad,lr,eps", [("coinrun_dynamic.yaml", False, 5e-4, 1e-5),
                                                   ("navigation_a2c.yaml", True, 1e-4, 1e-3)])
def test_optimizer_settings_are_read_back_from_the_built_objects(tmp_path, config, amsgrad, lr, eps):
    extra = []
    if config.startswith("navigation"):
        write_tiny_data_dir(tmp_path / "scenes")
        extra = tiny_overrides(tmp_path / "scenes")
    cfg = load_config(config, [f"output_dir={tmp_path}", *extra])
    assert (cfg.algo.lr, cfg.algo.adam_eps, cfg.algo.amsgrad) == (lr, eps, amsgrad)  # the paper's / SAVN's
    module = build_module(cfg)
    opt = module.configure_optimizers()
    assert type(opt) is torch.optim.Adam
    (group,) = opt.param_groups
    assert (group["lr"], group["eps"], group["amsgrad"], group["betas"]) == (lr, eps, amsgrad, (0.9, 0.999))
    assert group["weight_decay"] == 0
    assert {id(p) for p in group["params"]} == {id(p) for p in module.agent.parameters()}
    trainer = build_trainer(cfg, logger=None, checkpoint_dir=tmp_path / "ckpt")
    assert trainer.gradient_clip_val == cfg.algo.max_grad_norm == (0.5 if "coinrun" in config else 100.0)
    assert trainer.gradient_clip_algorithm == "norm"


def _a2c_batch(module, seed: int = 3) -> dict:
    g = torch.Generator().manual_seed(seed)
    agent = module.agent
    obs = {"features": torch.rand(T, B, agent.image.in_channels, *agent.grid, generator=g).half(),
           "target": torch.randn(T, B, agent.target.in_features, generator=g)}
    first = torch.zeros(T, B, dtype=torch.bool)
    first[0] = True
    first[4, 2] = True
    return {"obs": obs, "prev_action": torch.zeros(T, B, dtype=torch.long), "prev_reward": torch.zeros(T, B),
            "first": first, "state": agent.initial_state(B), "action": torch.randint(0, 6, (T, B), generator=g),
            "logprob": torch.zeros(T, B), "value": torch.zeros(T, B),
            "advantages": torch.randn(T, B, generator=g), "returns": torch.randn(T, B, generator=g),
            "dropout_masks": torch.rand(T, B, 2, 64, *agent.grid, generator=g) >= agent.dropout}  # as drawn while acting


def test_a2c_training_step_equals_savns_loss_written_out(tmp_path):
    """SAVN's A3C loss per worker, summed over its steps, then averaged over the workers."""
    write_tiny_data_dir(tmp_path)
    module = _module("navigation_a2c.yaml", *tiny_overrides(tmp_path), "model.hidden_size=16")
    batch = _a2c_batch(module)
    module.agent.zero_grad()
    loss = module.training_step(batch, 0)
    loss.backward()
    got = _grads(module)
    module.agent.zero_grad()
    a = module.cfg.algo
    assert module.agent.training and module.agent.dropout == 0.25  # the replay takes the acting pass's masks
    out = module.agent(batch["obs"], batch["prev_action"], batch["prev_reward"], batch["first"], batch["state"],
                       dropout_masks=batch["dropout_masks"])
    logp_all = torch.log_softmax(out["logits"].float(), -1)
    logp = logp_all.gather(-1, batch["action"].unsqueeze(-1)).squeeze(-1)
    entropy = -(logp_all.exp() * logp_all).sum(-1)
    per_worker_pg = (-logp * batch["advantages"]).sum(0)
    per_worker_v = (0.5 * (batch["returns"] - out["value"].float()) ** 2).sum(0)
    ref = (per_worker_pg + a.vf_coef * per_worker_v - a.ent_coef * entropy.sum(0)).mean()
    ref.backward()
    torch.testing.assert_close(loss, ref, rtol=1e-5, atol=1e-6)
    for g, r in zip(got, _grads(module)):
        if r is not None:
            torch.testing.assert_close(g, r, rtol=1e-4, atol=1e-6)
    assert module.loss_means["value"].compute().item() == pytest.approx(per_worker_v.mean().item(), rel=1e-5)
    assert set(module.loss_means) == {"policy", "value", "entropy"}


def test_ppo_honours_clip_vloss_and_norm_adv_off():
    """algo.clip_vloss=false and algo.norm_adv=false reach the loss: raw advantages, no value clip."""
    module = _module("coinrun_baseline.yaml", "algo.clip_vloss=false", "algo.norm_adv=false")
    batch = _ppo_batch(module, perturb_old=0.3)
    with torch.no_grad():
        loss = module.training_step(batch, 0)
        a = module.cfg.algo
        out = module.agent(batch["obs"], batch["prev_action"], batch["prev_reward"], batch["first"], batch["state"])
        logp_all = torch.log_softmax(out["logits"].float(), -1)
        new_logprob = logp_all.gather(-1, batch["action"].unsqueeze(-1)).squeeze(-1)
        entropy = -(logp_all.exp() * logp_all).sum(-1).mean()
        adv, ratio = batch["advantages"], (new_logprob - batch["logprob"]).exp()
        pg = torch.max(-adv * ratio, -adv * ratio.clamp(1 - a.clip_coef, 1 + a.clip_coef)).mean()
        vloss = 0.5 * ((out["value"].float() - batch["returns"]) ** 2).mean()
    torch.testing.assert_close(loss, pg - a.ent_coef * entropy + a.vf_coef * vloss, rtol=1e-5, atol=1e-6)


def test_loss_means_weigh_each_minibatch_by_its_size():
    module = _module("coinrun_baseline.yaml")
    module.track_losses({k: torch.tensor(1.0) for k in module.loss_means}, 1)
    module.track_losses({k: torch.tensor(5.0) for k in module.loss_means}, 3)
    assert module.loss_means["value"].compute().item() == pytest.approx((1.0 + 3 * 5.0) / 4)


def test_the_module_keeps_its_config_as_hyperparameters_not_logged_by_lightning(tmp_path):
    from omegaconf import OmegaConf

    cfg = load_config("coinrun_dynamic.yaml", SMALL)
    module = build_module(cfg)
    assert OmegaConf.to_container(OmegaConf.create(module.hparams["cfg"])) == OmegaConf.to_container(cfg)
    assert set(module.hparams) == {"cfg"}
    assert module._log_hyperparams is False  # the run's params are logged by src.runtime.tracking instead


def test_navigation_modules_track_episode_success(tmp_path):
    write_tiny_data_dir(tmp_path / "scenes")
    module = build_module(load_config("navigation_a2c.yaml", tiny_overrides(tmp_path / "scenes")))
    assert "success" in module.episode_metrics.keys


def test_the_module_reads_the_runs_own_config_and_checkpoints_it_as_plain_data(tmp_path):
    """No rebuild of the config inside the module: it keeps train()'s typed, read-only DictConfig;
    the checkpoint's record of it is plain data that torch.load(weights_only=True) reads back."""
    cfg = load_config("coinrun_dynamic.yaml", SMALL)
    module = build_module(cfg)
    assert module.cfg is cfg and OmegaConf.is_readonly(module.cfg)
    saved = module.hparams["cfg"]
    assert type(saved) is dict and saved == OmegaConf.to_container(cfg, resolve=True)
    torch.save({"cfg": saved}, tmp_path / "h.pt")
    assert torch.load(tmp_path / "h.pt", weights_only=True)["cfg"] == saved


def test_the_balance_term_joins_the_loss_and_its_log_and_the_critic_can_learn_at_its_own_rate():
    plain = _module("coinrun_dynamic.yaml", "model.alpha_init_gain=1")  # alpha away from uniform
    balanced = _module("coinrun_dynamic.yaml", "model.alpha_init_gain=1", "algo.balance_coef=0.5")
    batch = _ppo_batch(plain)
    with torch.no_grad():
        base = plain.training_step(batch, 0)
        total = balanced.training_step(batch, 0)
        out = balanced.agent(batch["obs"], batch["prev_action"], batch["prev_reward"], batch["first"], batch["state"])
    term = balance_loss(out["alpha"])
    assert torch.allclose(total, base + 0.5 * term) and term > 0  # same seed: same weights, same PPO terms
    assert balanced.loss_means["balance"].compute().item() == pytest.approx(term.item(), rel=1e-5)
    assert "balance" not in plain.loss_means
    scaled = _module("coinrun_dynamic.yaml", "algo.critic_lr_scale=4.0")
    groups = scaled.configure_optimizers().param_groups
    head = {id(p) for p in scaled.agent.critic.parameters()}
    assert [g["lr"] for g in groups] == [5e-4, 2e-3]
    assert {id(p) for p in groups[1]["params"]} == head and not head & {id(p) for p in groups[0]["params"]}
    assert sum(len(g["params"]) for g in groups) == len(list(scaled.agent.parameters()))
    assert len(plain.configure_optimizers().param_groups) == 1


def test_feed_forward_minibatches_are_single_steps_shuffled_over_the_rollout_and_recurrent_ones_whole_envs():
    """cleanrl's ppo_procgen and baselines' ppo2 draw a feed-forward policy's minibatches over the
    T x B steps; the recurrent agent's stay whole env sequences with their initial state."""
    from src.rollout.storage import RolloutStorage

    T, B, M = 6, 8, 4
    ff = _module("coinrun_baseline.yaml", "model.recurrent=false", f"env.num_envs={B}", f"algo.num_steps={T}",
                 f"algo.num_minibatches={M}", "algo.update_epochs=3")
    storage = RolloutStorage(T, B, (64, 64, 3))
    storage.value.copy_(torch.arange(T * B, dtype=torch.float).view(T, B))  # step (t, b) holds t * B + b
    storage.action.copy_(torch.arange(T * B).view(T, B) % 15)
    torch.manual_seed(0)
    batches = list(ff.minibatches(storage))
    assert len(batches) == ff.minibatches_per_update() == 3 * M
    epochs = []
    for e in range(3):
        steps = [b["value"].long() for b in batches[e * M:(e + 1) * M]]
        assert all(s.shape == (1, T * B // M) for s in steps)
        flat = torch.cat([s[0] for s in steps])
        assert sorted(flat.tolist()) == list(range(T * B))  # every step once per epoch
        epochs.append(flat.tolist())
    for b in batches:  # each field of a step travels with it
        assert torch.equal(b["action"], b["value"].long() % 15) and b["obs"].shape == (1, T * B // M, 64, 64, 3)
        assert "state" not in b
    assert len({tuple(e) for e in epochs}) == 3  # reshuffled every epoch
    mixed = [len({i % B for i in batches[k]["value"][0].long().tolist()}) for k in range(M)]
    assert max(mixed) > T * B // M // T  # a minibatch mixes envs and times, unlike whole sequences
    # the agent takes the step minibatch as sequences of length one
    out = ff.agent(batches[0]["obs"], batches[0]["prev_action"], batches[0]["prev_reward"], batches[0]["first"], None)
    assert out["value"].shape == (1, T * B // M)

    rec = _module("coinrun_baseline.yaml", f"env.num_envs={B}", f"algo.num_steps={T}", "algo.num_minibatches=4",
                  "model.hidden_size=16")
    rec_storage = RolloutStorage(T, B, (64, 64, 3), hidden_size=16)
    rec_storage.value.copy_(storage.value)
    for b in rec.minibatches(rec_storage):
        assert b["value"].shape == (T, 2) and b["state"][0].shape == (1, 2, 16)
        envs = b["value"][0].long().tolist()
        assert torch.equal(b["value"], rec_storage.value[:, envs])
    with pytest.raises(ValueError, match="feed-forward"):
        rec_storage.step_minibatch(torch.arange(4))
