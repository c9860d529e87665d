"""SAVN's workers (src/algos/savn.py): one whole episode per rollout with its inner steps, a
meta-update that reaches the learned loss through them, and a real Lightning run."""
from __future__ import annotations

import mlflow
import pytest
import torch

from nav_tiny import tiny_overrides, write_tiny_data_dir
from src.algos import build_module
from src.algos.savn import SAVNModule, SAVNRollouts
from src.config import load_config
from src.train import train
from tiny import count_runs, metric_steps

K, MAX_STEPS = 3, 10


def _overrides(data, tmp_path, uri: str, total: int, workers: int = 2) -> list:
    return [*tiny_overrides(data), f"env.navigation.train_max_steps={MAX_STEPS}", f"algo.num_steps={MAX_STEPS}",
            f"algo.num_workers={workers}", "algo.update_steps=0", f"algo.savn.adapt_every={K}",
            f"trainer.total_steps={total}", "model.hidden_size=32", "model.num_basis=3",
            "eval.every_n_updates=2", "eval.num_episodes=4", "eval.num_envs=2", "diagnostics.kl_envs=2",
            "diagnostics.figures_every_n_updates=0", "trainer.checkpoint_every_n_updates=1",
            "trainer.progress_bar=false", "trainer.torch_threads=1", f"logger.tracking_uri={uri}",
            f"output_dir={tmp_path}/out"]


def test_a_rollout_is_one_episode_whose_meta_update_trains_the_learned_loss(tmp_path):
    write_tiny_data_dir(tmp_path / "scenes")
    cfg = load_config("navigation_dynamic_savn.yaml", _overrides(tmp_path / "scenes", tmp_path, "sqlite:///x", 400))
    module = build_module(cfg)
    assert isinstance(module, SAVNModule)
    optimizer = module.configure_optimizers()
    worker = SAVNRollouts(cfg, 0, module.agent, optimizer)
    learned = lambda: [p.detach().clone() for n, p in module.agent.named_parameters() if n.startswith("learned_loss.")]  # noqa: E731
    adapted = 0
    shared_grads = lambda: [p.grad for n, p in module.agent.named_parameters() if n.startswith("learned_loss.")]  # noqa: E731
    for _ in range(12):
        before, others = learned(), [p.detach().clone() for p in module.agent.lstm.parameters()]
        report = worker.rollout_and_update()
        fields = report.storage["fields"]
        length = report.num_transitions
        assert fields["first"][0, 0] and not fields["first"][1:].any()  # one whole episode, from its start
        (episode,) = report.episodes
        assert episode["length"] == length <= MAX_STEPS
        inner = report.extra["inner_steps"]
        assert inner == min(cfg.algo.savn.gradient_limit, (length - 1) // K)
        assert len(report.extra["learned_losses"]) == inner
        assert any(not torch.equal(a, b) for a, b in zip(others, module.agent.lstm.parameters()))
        moved = any(not torch.equal(a, b) for a, b in zip(before, learned()))
        # the learned loss gets a gradient only through an inner step (the meta-gradient); without
        # one it gets zeros, not None (SAVN's transfer_gradient_to_shared), so that Adam's moments
        # keep moving it once an inner step has started them
        grads = shared_grads()
        assert all(g is not None for g in grads)
        assert any(g.abs().sum() > 0 for g in grads) == (inner > 0), inner
        assert moved == (inner > 0 or adapted > 0), (inner, moved, adapted)
        adapted += inner > 0
    assert adapted >= 2


def test_a_savn_run_finishes_with_its_inner_step_metrics_evaluation_and_diagnostics(tmp_path, mlflow_uri):
    write_tiny_data_dir(tmp_path / "scenes")
    total = 120
    media = ["eval.video_episodes=1", "diagnostics.frame_levels=2"]  # one GIF per split, frames of two scenes
    result = train(load_config("navigation_dynamic_savn.yaml", _overrides(tmp_path / "scenes", tmp_path, mlflow_uri, total)
                               + media))
    assert result["env_steps"] >= total and count_runs(mlflow_uri) == 1
    client = mlflow.MlflowClient(mlflow_uri)
    run = client.get_run(result["run_id"])
    assert run.info.status == "FINISHED" and run.data.tags["algo"] == "savn"
    m = run.data.metrics
    assert {"eval/val/success", "eval/val/spl", "eval/test/success", "eval/test/total_reward", "charts/optimizer_steps",
            "diagnostics/alpha/0", "diagnostics/confusion", "savn/inner_steps", "savn/learned_loss"} <= set(m)
    assert 0 < m["savn/inner_steps"] <= cfg_limit() and m["savn/learned_loss"] > 0
    assert sum(m[f"diagnostics/alpha/{i}"] for i in range(3)) == pytest.approx(1.0, abs=1e-4)
    assert metric_steps(mlflow_uri, "savn/inner_steps") == metric_steps(mlflow_uri)
    files = {a.path for d in ("videos/final", "figures") for a in client.list_artifacts(run.info.run_id, d)}
    assert sum(f.endswith(".gif") for f in files) == 2 and m["eval/video_frames"] > 0
    assert {"figures/confusion_frames_final.png", "figures/contribution_frames_final.png"} <= files


def cfg_limit() -> int:
    return load_config("navigation_savn.yaml", []).algo.savn.gradient_limit


def test_the_kl_diagnostic_replays_the_adapted_acting_policy(tmp_path):
    """With the weights unchanged, replaying a stored episode through the agent's episode policy
    (inner steps included) gives the acting logits again, so diagnostics/kl_old_new measures the
    update and not the adaptation; the unadapted agent alone does not reproduce them."""
    import contextlib
    from types import SimpleNamespace

    from src.diagnostics.kl import KLCallback, _adapted_logits
    from src.rollout.rollout import Segment

    write_tiny_data_dir(tmp_path / "scenes")
    cfg = load_config("navigation_dynamic_savn.yaml", _overrides(tmp_path / "scenes", tmp_path, "sqlite:///x", 400)
                      + ["algo.savn.inner_lr=0.5"])
    module = build_module(cfg)
    worker = SAVNRollouts(cfg, 0, module.agent, module.configure_optimizers())
    worker._update = lambda loss: None  # keep theta_0 as it acted
    report = None
    while report is None or report.extra["inner_steps"] < 2:
        report = worker.rollout_and_update()
    s = Segment.from_report(report).storage
    batch = s.minibatch(torch.arange(1))
    stored = s.extras["logits"]
    with torch.no_grad():
        replayed = _adapted_logits(module.agent.episode_policy(), batch)
        plain = module.agent(batch["obs"], batch["prev_action"], batch["prev_reward"], batch["first"], batch["state"])
    torch.testing.assert_close(replayed, stored, rtol=0, atol=1e-5)
    assert (plain["logits"] - stored).abs().max() > 1e-3  # the inner steps changed the policy
    trainer = SimpleNamespace(precision_plugin=SimpleNamespace(forward_context=contextlib.nullcontext))
    kl = KLCallback._kl(trainer, SimpleNamespace(agent=module.agent, device=torch.device("cpu")), s, torch.arange(1))
    assert abs(float(kl)) < 1e-6  # the callback's own path replays the adaptation


def test_the_meta_gradient_is_not_clipped_and_a3cs_gradient_is(tmp_path, monkeypatch):
    """SAVN's savn_train.py steps Adam with the raw meta-gradient; its nonadaptivea3c_train.py clips
    A3C's at 100. The configs say so, and the workers clip with what the config says."""
    import src.algos.a3c as a3c
    from src.algos.a3c import WorkerRollouts

    write_tiny_data_dir(tmp_path / "scenes")
    used = []
    clip = torch.nn.utils.clip_grad_norm_
    monkeypatch.setattr(a3c.torch.nn.utils, "clip_grad_norm_",
                        lambda params, max_norm, **kw: (used.append(max_norm), clip(params, max_norm, **kw))[1])
    for config, work, expected in (("navigation_dynamic_savn.yaml", SAVNRollouts, float("inf")),
                                   ("navigation_dynamic_a3c.yaml", WorkerRollouts, 100.0)):
        cfg = load_config(config, _overrides(tmp_path / "scenes", tmp_path, "sqlite:///x", 400))
        assert cfg.algo.max_grad_norm == expected
        module = build_module(cfg)
        used.clear()
        work(cfg, 0, module.agent, module.configure_optimizers()).rollout_and_update()
        assert used == [expected], config


def _replayed_meta_gradient(agent, theta0: dict, report: dict, cfg, names: list) -> dict:
    """SAVN's meta-gradient of one stored episode, written out: the agent under theta_j
    (functional_call) with the acting dropout masks, an SGD step on the learned loss of the last k
    rows [h_t, pi_t] before steps k, 2k, ... (up to the gradient limit, with create_graph), A3C's
    loss on hand returns (the episode ended: R_T = 0) and the gradient with respect to theta_0."""
    from torch.func import functional_call

    a, s = cfg.algo, cfg.algo.savn
    seg = report.storage
    f = {k: torch.from_numpy(v) if not isinstance(v, dict) else {n: torch.from_numpy(x) for n, x in v.items()}
         for k, v in seg["fields"].items()}
    masks = torch.from_numpy(seg["extras"]["dropout_masks"])
    T = f["reward"].shape[0]
    adapted = [n for n in theta0 if not n.startswith("learned_loss.")]
    params, state, rows, inner = dict(theta0), tuple(torch.from_numpy(x) for x in seg["init_state"]), [], 0
    logps, entropies, values = [], [], []
    for t in range(T):
        if len(rows) >= s.adapt_every and inner < s.gradient_limit:
            loss = agent.learned_loss(torch.stack(rows[-s.adapt_every:]))
            grads = torch.autograd.grad(loss, [params[n] for n in adapted], create_graph=True, allow_unused=True)
            params = {**params, **{n: params[n] - s.inner_lr * g for n, g in zip(adapted, grads) if g is not None}}
            rows, inner = [], inner + 1
        step = slice(t, t + 1)
        obs = {k: v[step] for k, v in f["obs"].items()}
        out = functional_call(agent, params, (obs, f["prev_action"][step], f["prev_reward"][step], f["first"][step],
                                              state), {"dropout_masks": masks[step]})
        state = out["state"]
        rows.append(torch.cat([state[0][0, 0], state[2][0, 0]]))
        logp_all = torch.log_softmax(out["logits"][0, 0], -1)
        logps.append(logp_all[f["action"][t, 0]])
        entropies.append(-(logp_all.exp() * logp_all).sum())
        values.append(out["value"][0, 0])
    R, returns = 0.0, []
    for t in reversed(range(T)):
        R = float(f["reward"][t, 0]) + a.gamma * R
        returns.insert(0, R)
    returns, values = torch.tensor(returns), torch.stack(values)
    advantages = returns - values.detach()
    loss = (-(torch.stack(logps) * advantages).sum() + a.vf_coef * (0.5 * (returns - values) ** 2).sum()
            - a.ent_coef * torch.stack(entropies).sum())
    grads = torch.autograd.grad(loss, [theta0[n] for n in names], allow_unused=True)
    return {"grads": dict(zip(names, grads)), "inner": inner, "returns": returns}


def test_the_meta_gradient_equals_an_independent_replay_of_the_episode(tmp_path):
    """The gradient the SAVN worker hands to the shared learned loss and critic equals the one of
    an independent replay of its stored episode (fast weights, inner steps, dropout masks) with
    hand returns, in an episode that took inner steps; a detached value term or a first-order inner
    step would change it."""
    import copy

    write_tiny_data_dir(tmp_path / "scenes")
    cfg = load_config("navigation_dynamic_savn.yaml", _overrides(tmp_path / "scenes", tmp_path, "sqlite:///x", 400))
    assert cfg.model.dropout == 0.25 and cfg.algo.max_grad_norm == float("inf")
    module = build_module(cfg)
    worker = SAVNRollouts(cfg, 0, module.agent, module.configure_optimizers())
    ref = copy.deepcopy(module.agent)
    names = [n for n, _ in module.agent.named_parameters() if n.startswith(("learned_loss.", "critic."))]
    for _ in range(30):  # an episode long enough for an inner step
        ref.load_state_dict(module.agent.state_dict())
        theta0 = dict(ref.named_parameters())
        report = worker.rollout_and_update()
        if report.extra["inner_steps"] > 0:
            break
    assert report.extra["inner_steps"] > 0, "no episode reached an inner step"
    hand = _replayed_meta_gradient(ref, theta0, report, cfg, names)
    assert hand["inner"] == report.extra["inner_steps"]
    torch.testing.assert_close(torch.from_numpy(report.storage["fields"]["returns"][:, 0]),
                               hand["returns"], rtol=1e-5, atol=1e-6)
    shared = dict(module.agent.named_parameters())
    for name in names:
        want = hand["grads"][name]
        want = torch.zeros_like(shared[name]) if want is None else want
        torch.testing.assert_close(shared[name].grad, want, rtol=1e-4, atol=1e-7, msg=name)
    assert any(hand["grads"][n].abs().sum() > 0 for n in names if n.startswith("learned_loss."))


def test_a_savn_rollout_refuses_to_start_mid_episode_or_to_outrun_algo_num_steps(tmp_path):
    """The meta-update spans one whole episode: a rollout that would start inside one, or end
    before its episode does (num_steps below the episode's length, which the config's validation
    rules out), stops with a RuntimeError that says which."""
    from omegaconf import OmegaConf

    write_tiny_data_dir(tmp_path / "scenes")
    cfg = load_config("navigation_savn.yaml", _overrides(tmp_path / "scenes", tmp_path, "sqlite:///x", 400))
    module = build_module(cfg)
    worker = SAVNRollouts(cfg, 0, module.agent, module.configure_optimizers())
    worker.runner.carry.first[:] = False
    with pytest.raises(RuntimeError, match="^a SAVN rollout must start at an episode's start$"):
        worker.rollout_and_update()
    short = OmegaConf.merge(cfg, {"algo": {"num_steps": 1}})  # past validation, as a bug would be
    worker = SAVNRollouts(short, 0, module.agent, module.configure_optimizers())
    with pytest.raises(RuntimeError, match=r"^a SAVN episode ran past algo.num_steps=1 steps without ending$"):
        for _ in range(20):  # until an episode outlasts its first step
            worker.rollout_and_update()


def test_the_module_logs_the_mean_inner_steps_and_learned_loss_of_each_update(tmp_path, monkeypatch):
    """savn/inner_steps is the mean over the update's episodes, savn/learned_loss the mean over
    all of its inner steps (not over episodes); both start again at the next update, and an
    update without an inner step logs no learned loss."""
    from src.algos.a3c import A3CModule
    from src.rollout.rollout import WorkerReport

    write_tiny_data_dir(tmp_path / "scenes")
    module = build_module(load_config("navigation_savn.yaml", _overrides(tmp_path / "scenes", tmp_path, "sqlite:///x", 400)))
    passed = []
    monkeypatch.setattr(A3CModule, "training_step", lambda self, report, batch_idx: passed.append((report, batch_idx)))
    monkeypatch.setattr(A3CModule, "on_train_epoch_end", lambda self: None)
    logged = {}

    def log(name, value, **kw):
        assert kw == {"on_step": False, "on_epoch": True}  # one value per update
        logged[name] = float(value)

    monkeypatch.setattr(module, "log", log)
    updates = [[(2, [0.5, 1.5]), (1, [4.0]), (0, [])], [(0, [])]]
    sent = []
    for reports in updates:
        logged.clear()
        for i, (inner, losses) in enumerate(reports):
            sent.append((WorkerReport(0, 1, [], {}, i, 0.0, {}, None, {"inner_steps": inner, "learned_losses": losses}), i))
            module.training_step(*sent[-1])
        module.on_train_epoch_end()
        if reports is updates[0]:
            assert logged == {"savn/inner_steps": 1.0, "savn/learned_loss": 2.0}
    assert logged == {"savn/inner_steps": 0.0}
    assert [(id(r), i) for r, i in passed] == [(id(r), i) for r, i in sent]  # A3C's step still takes each report
