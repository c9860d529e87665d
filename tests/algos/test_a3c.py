"""A3C's and SAVN's workers against independent computations: the loss replays the acting steps, an
update equals a hand computation, the worker seeds, the shared optimizer's state across a
checkpoint, what a report holds, and the non-finite guard."""
from __future__ import annotations

from pathlib import Path

import pytest
import torch

from a3c_tiny import a3c_overrides
from nav_tiny import write_tiny_data_dir
from src.algos import build_module
from src.algos.a3c import WorkerRollouts
from src.config import load_config

ROOT = Path(__file__).resolve().parents[2]


def test_the_loss_replays_the_acting_steps_exactly(tmp_path, monkeypatch):
    """The worker acts without a graph and computes its loss from one forward pass over the
    segment: that pass must see the acting steps' log-probs and values (on-policy), with SAVN's
    dropout on (the replay reuses the masks drawn while acting), and its gradient must reach the
    shared parameters through one shared-optimizer step."""
    import src.algos.a3c as a3c

    write_tiny_data_dir(tmp_path / "scenes")
    cfg = load_config("navigation_dynamic_a3c.yaml", a3c_overrides(tmp_path / "scenes", tmp_path, "sqlite:///x", 400, 1))
    module = build_module(cfg)
    optimizer = module.configure_optimizers()
    seen = {}

    def spy(logprob, entropy, value, advantages, returns, ent_coef, vf_coef):
        seen.update(logprob=logprob.detach(), value=value.detach(), returns=returns)
        return a3c_loss(logprob, entropy, value, advantages, returns, ent_coef, vf_coef)

    a3c_loss = a3c.a2c_loss
    monkeypatch.setattr(a3c, "a2c_loss", spy)
    worker = WorkerRollouts(cfg, 0, module.agent, optimizer)
    update, local = worker._update, {}

    def recorded_update(loss):  # the local weights the loss was computed with
        local["params"] = [p.detach().clone() for p in worker.agent.parameters()]
        update(loss)

    worker._update = recorded_update
    mid_episode = 0  # rollouts that start from a carried (non-zero) LSTM state
    while mid_episode < 2:
        before = [p.detach().clone() for p in module.agent.parameters()]
        report = worker.rollout_and_update()
        assert all(torch.equal(a, b) for a, b in zip(local["params"], before))  # synced from the shared weights
        fields = report.storage["fields"]
        torch.testing.assert_close(seen["logprob"], torch.from_numpy(fields["logprob"]), rtol=0, atol=1e-5)
        torch.testing.assert_close(seen["value"], torch.from_numpy(fields["value"]), rtol=0, atol=1e-5)
        assert seen["logprob"].shape == (report.num_transitions, 1)
        assert report.optimizer_steps == optimizer.steps
        assert any(not torch.equal(a, b) for a, b in zip(before, module.agent.parameters()))
        mid_episode += not bool(fields["first"][0, 0])
        assert report.optimizer_steps < 50, "no rollout started mid-episode"
    assert worker.agent.training and worker.agent.dropout == 0.25
    masks = torch.from_numpy(report.storage["extras"]["dropout_masks"])
    assert masks.dtype == torch.bool and masks.shape[1:] == (1, 2, 64, 2, 2)
    assert 0.15 < 1 - masks.float().mean() < 0.35  # a quarter dropped


def _hand_update(ref, ref_opt, report, carry, cfg):
    """One worker update written out from the reported segment: SAVN's returns (gamma, tau = 1:
    R_t = r_t + gamma R_{t+1}, from V_hat of the observation after the segment where it was cut,
    computed here from the worker's carry, 0 where the episode ended), its loss (sums over the
    segment), the clip, one Adam step with SAVN's eps placement."""
    a = cfg.algo
    seg = report.storage
    f = {k: torch.from_numpy(v) if not isinstance(v, dict) else {n: torch.from_numpy(x) for n, x in v.items()}
         for k, v in seg["fields"].items()}
    T = f["reward"].shape[0]
    ended = bool(carry.first.all())
    with torch.no_grad():
        one = lambda x: x.unsqueeze(0)  # noqa: E731
        boot = ref({k: one(v) for k, v in carry.obs.items()}, one(carry.prev_action), one(carry.prev_reward),
                   one(carry.first), carry.state)["value"]
    R = 0.0 if ended else float(boot[0, 0])
    returns = torch.zeros(T)
    for t in reversed(range(T)):
        R = float(f["reward"][t, 0]) + a.gamma * R
        returns[t] = R
    advantages = returns - f["value"][:, 0]
    state = tuple(torch.from_numpy(x) for x in seg["init_state"])
    out = ref(f["obs"], f["prev_action"], f["prev_reward"], f["first"], state)
    logp_all = torch.log_softmax(out["logits"][:, 0], -1)
    logp = logp_all.gather(-1, f["action"][:, 0:1]).squeeze(-1)
    entropy = -(logp_all.exp() * logp_all).sum(-1)
    loss = (-(logp * advantages).sum() + a.vf_coef * (0.5 * (returns - out["value"][:, 0]) ** 2).sum()
            - a.ent_coef * entropy.sum())
    ref_opt.zero_grad()
    loss.backward()
    grads = [p.grad for p in ref.parameters()]
    norm = torch.sqrt(sum((g ** 2).sum() for g in grads))
    scale = min(1.0, a.max_grad_norm / (float(norm) + 1e-6))
    for g in grads:
        g.mul_(scale)
    # SAVN's shared_adam.py adds eps to sqrt(v) before the bias correction: torch's Adam does the
    # same with eps / sqrt(1 - beta2^t) (src/algos/shared_adam.py; written out by hand in test_shared_adam.py)
    group = ref_opt.param_groups[0]
    group["steps_taken"] = group.get("steps_taken", 0) + 1
    group["eps"] = 1e-3 / (1 - group["betas"][1] ** group["steps_taken"]) ** 0.5
    ref_opt.step()
    return {"returns": returns, "advantages": advantages, "ended": ended, "norm": float(norm), "scale": scale}


def test_a_worker_update_equals_a_hand_computation(tmp_path):
    """Three updates of one worker against their hand computation on a copy of the shared agent
    with its own torch.optim.Adam(lr, eps=1e-3 on SAVN's placement, amsgrad=True): returns, advantages (one segment
    cut mid-episode, so its bootstrap value counts), the loss coefficients, the clip (set low
    here so that it binds) and the optimizer must all agree for the shared weights to match; the
    reported returns and advantages are checked too. Dropout off, so that the bootstrap value is
    recomputed exactly (the replay of the dropout masks has its own test above). The settings of
    navigation_a3c.yaml are read back from the built objects."""
    import copy

    write_tiny_data_dir(tmp_path / "scenes")
    base = load_config("navigation_a3c.yaml")
    opt = build_module(load_config("navigation_a3c.yaml", a3c_overrides(tmp_path / "scenes", tmp_path, "sqlite:///x", 400))) \
        .configure_optimizers()
    group = opt.param_groups[0]
    assert (group["lr"], group["eps"], group["amsgrad"], group["betas"], group["fused"]) == (1e-4, 1e-3, True, (0.9, 0.999), True)
    assert opt.eps_placement == "before_correction"
    assert (base.algo.gamma, base.algo.gae_lambda, base.algo.ent_coef, base.algo.vf_coef, base.algo.max_grad_norm) == \
        (0.99, 1.0, 0.01, 0.5, 100.0)
    for seed in range(8):  # a seed whose three rollouts include one cut mid-episode
        cfg = load_config("navigation_dynamic_a3c.yaml", [*a3c_overrides(tmp_path / "scenes", tmp_path, "sqlite:///x", 400),
                                                          "algo.num_steps=4", "algo.max_grad_norm=0.05", f"seed={seed}",
                                                          "model.dropout=0"])  # a deterministic bootstrap value
        module = build_module(cfg)
        shared_opt = module.configure_optimizers()
        ref = copy.deepcopy(module.agent)
        ref_opt = torch.optim.Adam(ref.parameters(), lr=cfg.algo.lr, eps=1e-3, amsgrad=True)
        worker = WorkerRollouts(cfg, 0, module.agent, shared_opt)
        hands = []
        for _ in range(3):
            report = worker.rollout_and_update()
            hands.append(_hand_update(ref, ref_opt, report, worker.runner.carry, cfg))
            stored = report.storage["fields"]
            torch.testing.assert_close(torch.from_numpy(stored["returns"][:, 0]), hands[-1]["returns"], rtol=1e-5, atol=1e-6)
            torch.testing.assert_close(torch.from_numpy(stored["advantages"][:, 0]), hands[-1]["advantages"],
                                       rtol=1e-5, atol=1e-6)
            for name, (mine, theirs) in zip([n for n, _ in ref.named_parameters()],
                                            zip(module.agent.parameters(), ref.parameters())):
                torch.testing.assert_close(mine, theirs, rtol=1e-5, atol=1e-7, msg=name)
        if any(not h["ended"] for h in hands):
            break
    assert any(not h["ended"] for h in hands), "no segment was cut mid-episode"
    assert all(h["scale"] < 1.0 for h in hands)  # the clip bound
    assert shared_opt.steps == 3


def test_worker_seeds_give_each_rank_its_own_levels_and_a_rank_the_same_ones_again(tmp_path):
    """Worker i's env is seeded with offset i: ranks 0 and 1 draw different episodes, rank 0
    built twice the same ones."""
    write_tiny_data_dir(tmp_path / "scenes")
    cfg = load_config("navigation_dynamic_a3c.yaml", a3c_overrides(tmp_path / "scenes", tmp_path, "sqlite:///x", 400))
    module = build_module(cfg)
    opt = module.configure_optimizers()

    def draws(rank: int) -> list:
        env = WorkerRollouts(cfg, rank, module.agent, opt).env
        out = [torch.initial_seed()]  # the worker's own action-sampling stream
        for _ in range(20):
            out.append((int(env.scene[0]), int(env.state[0]), int(env.target[0])))
            env.step(torch.full((1,), 5).numpy())  # Done: the next episode
        return out

    zero, one, again = draws(0), draws(1), draws(0)
    assert zero == again and zero[1:] != one[1:] and zero[0] != one[0]  # the levels and the sampling both differ


def test_the_shared_optimizer_state_and_the_step_count_survive_a_checkpoint(tmp_path):
    """What a resume restores, without a run: SharedAdam's moments and step count after a worker
    update load back into a new SharedAdam and stay in shared memory; the workers' DataModule
    keeps its env-step count; a state without it is refused."""
    from src.algos.shared_adam import SharedAdam
    from src.errors import ConfigError
    from src.algos.worker_pool import WorkerDataModule

    write_tiny_data_dir(tmp_path / "scenes")
    cfg = load_config("navigation_dynamic_a3c.yaml", a3c_overrides(tmp_path / "scenes", tmp_path, "sqlite:///x", 400))
    module = build_module(cfg)
    opt = module.configure_optimizers()
    WorkerRollouts(cfg, 0, module.agent, opt).rollout_and_update()
    import io

    buffer = io.BytesIO()
    torch.save(opt.state_dict(), buffer)  # as a checkpoint holds it: plain tensors, not shared ones
    buffer.seek(0)
    saved = torch.load(buffer, weights_only=True)
    fresh = SharedAdam(module.agent.parameters(), lr=cfg.algo.lr, eps=cfg.algo.adam_eps, amsgrad=True)
    assert fresh.steps == 0
    fresh.load_state_dict(saved)
    assert fresh.steps == opt.steps == 1
    for p in module.agent.parameters():
        a, b = fresh.state[p], opt.state[p]
        for key in ("exp_avg", "exp_avg_sq", "max_exp_avg_sq"):
            assert torch.equal(a[key], b[key]) and a[key].is_shared(), key
    dm = WorkerDataModule(cfg, WorkerRollouts)
    dm.env_steps = 1234
    again = WorkerDataModule(cfg, WorkerRollouts)
    again.load_state_dict(dm.state_dict())
    assert again.env_steps == 1234
    with pytest.raises(ConfigError, match="lacks 'env_steps'"):
        again.load_state_dict({})


@pytest.mark.parametrize("kind", ["a3c", "savn", "a3c_rl2", "a3c_feedforward"])
def test_a_workers_report_holds_what_the_learner_reads(tmp_path, monkeypatch, kind):
    """The report's fields that WorkerDataModule and the module read: the worker's rank on every
    finished episode, its loss terms as computed, the shared optimizer's step count, its env
    seconds (summed over the reports: the runner's own) and the bootstrap value (one per lane; 0
    after an episode's end); the loss on the acting steps' log-probs and values. Rank 1, so that
    a missing rank is not mistaken for env 0. Also A3C on the multi-scene benchmark: an LSTM agent
    with RL^2 inputs (previous action and reward, which the navigation agent does not take) and
    a feed-forward agent, whose runner carries no state."""
    import src.algos.a3c as a3c
    import src.algos.savn as savn
    from src.algos.a3c import A3CModule
    from src.algos.savn import SAVNRollouts

    seen = {}

    def spy(*args):
        terms = a3c_loss(*args)
        seen.update({k: float(terms[k].detach()) for k in A3CModule.LOSS_TERMS})
        seen["inputs"] = [x.detach() for x in args[:3:2]]  # log-probs, values
        return terms

    a3c_loss = a3c.a2c_loss
    monkeypatch.setattr(a3c, "a2c_loss", spy)
    monkeypatch.setattr(savn, "a2c_loss", spy)
    if kind.startswith("a3c_"):
        cfg = load_config("multiscene_dynamic.yaml", ["algo.name=a3c", f"model.recurrent={kind == 'a3c_rl2'}",
                                                      "algo.num_workers=2", "algo.num_steps=5", "model.hidden_size=32"])
    else:
        write_tiny_data_dir(tmp_path / "scenes")
        cfg = load_config(f"navigation_dynamic_{kind}.yaml",
                          a3c_overrides(tmp_path / "scenes", tmp_path, "sqlite:///x", 400, algo=kind))
    module = build_module(cfg)
    optimizer = module.configure_optimizers()
    worker = (SAVNRollouts if kind == "savn" else WorkerRollouts)(cfg, 1, module.agent, optimizer)
    env_seconds, reports = worker.runner.env_seconds, []
    while len(reports) < 3 or not any(r.episodes for r in reports):
        seen.clear()
        report = worker.rollout_and_update()
        reports.append(report)
        assert report.worker == 1 and report.optimizer_steps == len(reports) == optimizer.steps
        logprob, value = seen.pop("inputs")
        fields = report.storage["fields"]
        obs, dtype = fields["obs"], worker.env.spec.obs_dtype  # the env's own (real scenes' features are not integers)
        assert ({k: str(v.dtype) for k, v in obs.items()} if isinstance(obs, dict) else str(obs.dtype)) == dtype
        torch.testing.assert_close(logprob, torch.from_numpy(fields["logprob"]), rtol=0, atol=1e-5)
        torch.testing.assert_close(value, torch.from_numpy(fields["value"]), rtol=0, atol=1e-5)
        assert report.losses == seen and set(seen) == set(A3CModule.LOSS_TERMS)
        assert [e["env"] for e in report.episodes] == [1] * len(report.episodes)
        next_value, ended = report.next_value, bool(report.storage["next_first"].all())
        assert next_value.shape == (1,) and (not ended or next_value[0] == 0.0)
        assert bool(report.episodes) == ended and report.env_seconds > 0
        assert len(reports) < 40, "no episode ended"
    assert sum(r.env_seconds for r in reports) == pytest.approx(worker.runner.env_seconds - env_seconds, rel=1e-9)
    assert (worker.runner.carry.state is None) == (kind == "a3c_feedforward")
    if kind == "a3c_rl2":
        assert worker.agent.rl2_inputs


def test_a_non_finite_loss_or_gradient_stops_the_worker_before_the_shared_step(tmp_path):
    """A worker whose loss or gradient is not finite raises NonFiniteError saying which, with the
    loss, the gradient norm and the shared step count, and leaves the shared weights and the
    optimizer untouched (the pool turns it into the run's one-line failure)."""
    from src.runtime.faults import NonFiniteError

    write_tiny_data_dir(tmp_path / "scenes")
    cfg = load_config("navigation_dynamic_a3c.yaml", a3c_overrides(tmp_path / "scenes", tmp_path, "sqlite:///x", 400))
    module = build_module(cfg)
    optimizer = module.configure_optimizers()
    worker = WorkerRollouts(cfg, 0, module.agent, optimizer)
    before = [p.detach().clone() for p in module.agent.parameters()]
    weight = next(worker.agent.parameters())
    with pytest.raises(NonFiniteError, match=r"^non-finite loss \(loss nan, gradient norm nan\) after optimizer step 0; "
                                             r"the shared weights were not updated$"):
        worker._update(weight.sum() * float("nan"))
    with pytest.raises(NonFiniteError, match=r"^non-finite gradient \(loss 0.0, gradient norm nan\) after optimizer step 0;"):
        worker._update(torch.sqrt((weight * 0).sum()))  # a finite value with an infinite derivative
    assert optimizer.steps == 0
    assert all(torch.equal(a, b) for a, b in zip(before, module.agent.parameters()))
