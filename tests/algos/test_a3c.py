"""Asynchronous A3C with real spawned workers: one shared parameter set and one shared optimizer
state, a Lightning run stopped by SIGTERM and resumed, a failing worker, and no process left behind."""
from __future__ import annotations

import os
import queue
import signal
import subprocess
import sys
import time
from pathlib import Path

import mlflow
import pytest
import torch

from nav_tiny import tiny_overrides, write_tiny_data_dir
from src.algos import build_module
from src.algos.a3c import WorkerRollouts
from src.config import load_config
from src.rollout.workers import WorkerPool
from src.train import main, resume, train
from tiny import count_runs, metric_steps

ROOT = Path(__file__).resolve().parents[2]
WORKERS, STEPS = 4, 10  # an update (Lightning epoch) = 4 x 10 reported env steps


def _overrides(data: Path, tmp_path: Path, uri: str, total: int, workers: int = WORKERS, algo: str = "a3c") -> list:
    # SAVN: whole episodes of at most STEPS steps, an inner step after every 3
    savn = ["env.navigation.train_max_steps=10", "algo.update_steps=0", "algo.savn.adapt_every=3"] if algo == "savn" else []
    return [*tiny_overrides(data), *savn, f"algo.num_workers={workers}", f"algo.num_steps={STEPS}",
            f"trainer.total_steps={total}", "model.hidden_size=32", "model.num_basis=3",
            "eval.every_n_updates=3", "eval.num_episodes=4", "eval.num_envs=2", "diagnostics.kl_envs=2",
            "diagnostics.figures_every_n_updates=0", "trainer.checkpoint_every_n_updates=1",
            "trainer.progress_bar=false", "trainer.torch_threads=1", f"logger.tracking_uri={uri}",
            f"output_dir={tmp_path}/out"]


def _stat(pid: int):
    """(state, parent pid) of a process, None once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return fields[0], int(fields[1])


def _children(pid: int) -> set:
    """Live processes whose parent is `pid`, but multiprocessing's resource tracker (one per
    process that ever spawned, alive as long as that process)."""
    found = set()
    for entry in Path("/proc").iterdir():
        stat = _stat(int(entry.name)) if entry.name.isdigit() else None
        if stat and stat[1] == pid and stat[0] != "Z":
            try:
                if b"resource_tracker" not in (entry / "cmdline").read_bytes():
                    found.add(int(entry.name))
            except OSError:
                pass
    return found


def _alive(pids) -> set:
    return {p for p in pids if (_stat(p) or ("Z",))[0] != "Z"}


def test_two_workers_update_one_shared_parameter_set_and_optimizer(tmp_path):
    write_tiny_data_dir(tmp_path / "scenes")
    cfg = load_config("navigation_dynamic_a3c.yaml", _overrides(tmp_path / "scenes", tmp_path, "sqlite:///x", 400, 2))
    module = build_module(cfg)
    optimizer = module.configure_optimizers()
    assert all(p.is_shared() for p in module.agent.parameters())
    assert all(v.is_shared() for s in optimizer.state.values() for v in s.values())
    before = [p.detach().clone() for p in module.agent.parameters()]
    pool = WorkerPool(cfg, WorkerRollouts, module.agent, optimizer)
    try:
        pool.resume()
        reports, deadline = [], time.monotonic() + 120
        while min(sum(r.worker == w for r in reports) for w in (0, 1)) < 4:  # spawn start-up differs
            assert time.monotonic() < deadline, "both workers did not report four updates"
            reports.append(pool.get())
        reports += pool.pause()
        # paused: every worker has acknowledged (nothing more comes), the shared weights hold
        # still, and they moved away from the initial ones
        frozen = [p.detach().clone() for p in module.agent.parameters()]
        with pytest.raises(queue.Empty):
            pool.reports.get(timeout=1.0)
        assert all(torch.equal(a, b) for a, b in zip(frozen, module.agent.parameters()))
        assert any(not torch.equal(a, b) for a, b in zip(before, frozen))
        by_worker = {w: [r.optimizer_steps for r in reports if r.worker == w] for w in (0, 1)}
        assert by_worker[0] and by_worker[1]  # both workers stepped
        # one step counter for both: this process sees every step either worker took, and each
        # worker's count jumps over the other's steps (with separate states each would count 1, 2, ...)
        assert optimizer.steps == max(r.optimizer_steps for r in reports) >= len(reports) - 1
        for w in (0, 1):
            assert by_worker[w][-1] > len(by_worker[w])
        assert all(r.env_steps <= STEPS for r in reports) and {r.worker for r in reports} == {0, 1}
    finally:
        pool.close()
    assert not any(p.is_alive() for p in pool.procs)


@pytest.mark.slow  # ~80 s each: two runs of 4 spawned workers; the failing-worker test checks the teardown in the default suite
@pytest.mark.parametrize("algo", ["a3c", "savn"])
def test_sigterm_leaves_a_checkpoint_a_killed_run_and_no_worker_and_resume_continues(tmp_path, mlflow_uri, algo):
    write_tiny_data_dir(tmp_path / "scenes")
    overrides = _overrides(tmp_path / "scenes", tmp_path, mlflow_uri, 400_000, algo=algo)
    proc = subprocess.Popen([sys.executable, "-m", "src.train", "--config", f"navigation_dynamic_{algo}.yaml", *overrides],
                            cwd=ROOT, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    deadline, workers = time.monotonic() + 240, set()
    while len(metric_steps(mlflow_uri)) < 3:  # three updates logged: mid-run
        assert proc.poll() is None, proc.communicate()[1][-3000:]
        assert time.monotonic() < deadline, "the A3C run did not reach three updates"
        workers |= _children(proc.pid)
        time.sleep(0.2)
    workers |= _children(proc.pid)
    assert len(workers) >= WORKERS  # the spawned workers (and multiprocessing's resource tracker)
    proc.send_signal(signal.SIGTERM)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 143, err[-3000:]
    assert err.strip().splitlines()[-1].startswith("stopped: interrupted by SIGTERM"), err[-2000:]
    time.sleep(0.5)
    assert not _alive(workers), "a worker outlived the run"
    client = mlflow.MlflowClient(mlflow_uri)
    (run,) = client.search_runs([client.get_experiment_by_name("navigation").experiment_id])
    assert run.info.status == "KILLED"
    last = Path(run.data.tags["checkpoint_dir"]) / "last.ckpt"
    ckpt = torch.load(last, weights_only=True)
    steps = metric_steps(mlflow_uri)
    assert ckpt["epoch"] == len(steps) - 1 and ckpt["global_step"] >= len(steps) * WORKERS
    assert ckpt["WorkerDataModule"]["env_steps"] == steps[-1] >= 3 * WORKERS * STEPS
    assert int(ckpt["optimizer_states"][0]["state"][0]["step"]) > 0  # the shared optimizer's state

    budget = steps[-1] + 3 * WORKERS * STEPS
    result = resume(str(last), overrides=[f"trainer.total_steps={budget}"])
    assert result["run_id"] == run.info.run_id and result["env_steps"] >= budget and count_runs(mlflow_uri) == 1
    run = client.get_run(run.info.run_id)
    assert run.info.status == "FINISHED"
    resumed = metric_steps(mlflow_uri)
    assert resumed[:len(steps)] == steps and resumed[-1] == result["env_steps"] and len(resumed) > len(steps)
    m = run.data.metrics
    assert {"eval/val/success", "eval/test/spl", "charts/episode_success", "charts/optimizer_steps",
            "diagnostics/alpha/0", "diagnostics/confusion", "diagnostics/advantage_variance",
            "diagnostics/kl_old_new"} <= set(m)
    assert m["charts/optimizer_steps"] > int(ckpt["optimizer_states"][0]["state"][0]["step"])
    assert sum(m[f"diagnostics/alpha/{i}"] for i in range(3)) == pytest.approx(1.0, abs=1e-4)
    assert run.data.tags["algo"] == algo
    if algo == "savn":
        assert m["savn/inner_steps"] > 0 and m["savn/learned_loss"] > 0


def test_a_failing_worker_stops_the_run_with_one_line_and_a_failed_run(tmp_path, mlflow_uri, capsys):
    write_tiny_data_dir(tmp_path / "scenes")
    (tmp_path / "scenes" / "FloorPlan1" / "features.hdf5").write_bytes(b"not an hdf5 file")  # the train scene
    start = time.monotonic()
    code = main(["--config", "navigation_dynamic_a3c.yaml", *_overrides(tmp_path / "scenes", tmp_path, mlflow_uri, 4000)])
    assert code == 5 and time.monotonic() - start < 120
    errors = [line for line in capsys.readouterr().err.splitlines() if line.startswith("error:")]
    assert len(errors) == 1 and "A3C worker" in errors[0] and "features.hdf5: not a readable HDF5 file" in errors[0]
    client = mlflow.MlflowClient(mlflow_uri)
    (run,) = client.search_runs([client.get_experiment_by_name("navigation").experiment_id])
    assert run.info.status == "FAILED" and "features.hdf5" in run.data.tags["failure"]
    time.sleep(0.5)
    assert not _children(os.getpid()), "a worker outlived the run"


def test_the_loss_replays_the_acting_steps_exactly(tmp_path, monkeypatch):
    """The worker acts without a graph and computes its loss from one forward pass over the
    segment: that pass must see the acting steps' log-probs and values (on-policy), with SAVN's
    dropout on (the replay reuses the masks drawn while acting), and its gradient must reach the
    shared parameters through one shared-optimizer step."""
    import src.algos.a3c as a3c

    write_tiny_data_dir(tmp_path / "scenes")
    cfg = load_config("navigation_dynamic_a3c.yaml", _overrides(tmp_path / "scenes", tmp_path, "sqlite:///x", 400, 1))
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
        assert seen["logprob"].shape == (report.env_steps, 1)
        assert report.optimizer_steps == optimizer.steps
        assert any(not torch.equal(a, b) for a, b in zip(before, module.agent.parameters()))
        mid_episode += not bool(fields["first"][0, 0])
        assert report.optimizer_steps < 50, "no rollout started mid-episode"
    assert worker.agent.training and worker.agent.dropout == 0.25
    masks = torch.from_numpy(report.storage["extras"]["dropout_masks"])
    assert masks.dtype == torch.bool and masks.shape[1:] == (1, 2, 64, 2, 2)
    assert 0.15 < 1 - masks.float().mean() < 0.35  # a quarter dropped


def test_the_run_ends_at_the_first_update_that_reaches_the_budget(tmp_path, mlflow_uri):
    """Each update is at least algo.update_steps env steps (segments in flight at the pause add
    more), so a fixed number of epochs would overshoot trainer.total_steps: the run stops at the
    first update that reaches it, and the final evaluation is the only one at that step."""
    write_tiny_data_dir(tmp_path / "scenes")
    total = 100
    result = train(load_config("navigation_dynamic_a3c.yaml", _overrides(
        tmp_path / "scenes", tmp_path, mlflow_uri, total, workers=2) + ["eval.every_n_updates=1"]))
    steps = metric_steps(mlflow_uri)
    assert steps[-1] == result["env_steps"] >= total and all(s < total for s in steps[:-1])
    assert len(steps) < -(-total // (2 * STEPS))  # fewer updates than max_epochs
    evals = metric_steps(mlflow_uri, "eval/val/success")
    assert evals == steps  # one evaluation per update, none twice at the last step
    assert count_runs(mlflow_uri) == 1


@pytest.mark.timeout(120)  # a hang guard: a death left unnoticed loops on the live worker's reports
def test_a_worker_killed_while_paused_neither_hangs_the_pool_nor_leaves_a_process(tmp_path):
    """A worker SIGKILLed while it idles (as the OOM killer did to a SAVN worker) is reported, and
    closing the pool returns at once. With multiprocessing Events it did not: the dead waiter
    never acknowledged the wake-up, so the next Event.set() blocked for ever."""
    import threading

    from src.rollout.workers import WorkerFailure

    write_tiny_data_dir(tmp_path / "scenes")
    cfg = load_config("navigation_dynamic_a3c.yaml", _overrides(tmp_path / "scenes", tmp_path, "sqlite:///x", 400, 2))
    module = build_module(cfg)
    pool = WorkerPool(cfg, WorkerRollouts, module.agent, module.configure_optimizers())
    try:
        pool.resume()
        pool.get()  # both running
        pool.pause()
        time.sleep(0.5)  # idle, polling their flags
        os.kill(pool.procs[0].pid, signal.SIGKILL)
        pool.procs[0].join(timeout=10)
        pool.resume()  # must not block
        with pytest.raises(WorkerFailure, match="worker 0 died"):
            while True:
                pool.get()
    finally:
        closer = threading.Thread(target=pool.close, daemon=True)
        closer.start()
        closer.join(timeout=30)
        assert not closer.is_alive(), "closing the pool hung"
    assert not any(p.is_alive() for p in pool.procs)


def _hand_update(ref, ref_opt, report, carry, cfg):
    """One worker update written out from the reported segment: SAVN's returns (gamma, tau = 1:
    R_t = r_t + gamma R_{t+1}, from V_hat of the observation after the segment where it was cut,
    computed here from the worker's carry, 0 where the episode ended), its loss (sums over the
    segment), the clip, one torch Adam step."""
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
    ref_opt.step()
    return {"returns": returns, "advantages": advantages, "ended": ended, "norm": float(norm), "scale": scale}


def test_a_worker_update_equals_a_hand_computation(tmp_path):
    """Three updates of one worker against their hand computation on a copy of the shared agent
    with its own torch.optim.Adam(lr, eps=1e-3, amsgrad=True): returns, advantages (one segment
    cut mid-episode, so its bootstrap value counts), the loss coefficients, the clip (set low
    here so that it binds) and the optimizer must all agree for the shared weights to match; the
    reported returns and advantages are checked too. Dropout off, so that the bootstrap value is
    recomputed exactly (the replay of the dropout masks has its own test above). The settings of
    navigation_a3c.yaml are read back from the built objects."""
    import copy

    write_tiny_data_dir(tmp_path / "scenes")
    base = load_config("navigation_a3c.yaml")
    opt = build_module(load_config("navigation_a3c.yaml", _overrides(tmp_path / "scenes", tmp_path, "sqlite:///x", 400))) \
        .configure_optimizers()
    group = opt.param_groups[0]
    assert (group["lr"], group["eps"], group["amsgrad"], group["betas"], group["fused"]) == (1e-4, 1e-3, True, (0.9, 0.999), True)
    assert (base.algo.gamma, base.algo.gae_lambda, base.algo.ent_coef, base.algo.vf_coef, base.algo.max_grad_norm) == \
        (0.99, 1.0, 0.01, 0.5, 100.0)
    for seed in range(8):  # a seed whose three rollouts include one cut mid-episode
        cfg = load_config("navigation_dynamic_a3c.yaml", [*_overrides(tmp_path / "scenes", tmp_path, "sqlite:///x", 400),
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
    cfg = load_config("navigation_dynamic_a3c.yaml", _overrides(tmp_path / "scenes", tmp_path, "sqlite:///x", 400))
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
    from src.rollout.workers import WorkerDataModule

    write_tiny_data_dir(tmp_path / "scenes")
    cfg = load_config("navigation_dynamic_a3c.yaml", _overrides(tmp_path / "scenes", tmp_path, "sqlite:///x", 400))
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
    dm = WorkerDataModule(cfg, module, WorkerRollouts)
    dm.env_steps = 1234
    again = WorkerDataModule(cfg, module, WorkerRollouts)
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
                          _overrides(tmp_path / "scenes", tmp_path, "sqlite:///x", 400, algo=kind))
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
    cfg = load_config("navigation_dynamic_a3c.yaml", _overrides(tmp_path / "scenes", tmp_path, "sqlite:///x", 400))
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


def test_count_optimizer_step_moves_global_step(tmp_path):
    """The one place that touches Lightning's internals (src/algos/a3c.py): if Lightning renames or
    stops reading the manual-optimization step progress, global_step no longer follows it here."""
    import lightning as L

    from src.algos.a3c import count_optimizer_step

    class Module(L.LightningModule):
        def __init__(self):
            super().__init__()
            self.automatic_optimization = False
            self.layer = torch.nn.Linear(1, 1)

        def training_step(self, batch, batch_idx):
            for _ in range(2):
                count_optimizer_step(self.trainer)

        def configure_optimizers(self):
            return torch.optim.SGD(self.parameters(), lr=0.0)

        def train_dataloader(self):
            return torch.utils.data.DataLoader(torch.zeros(3, 1), batch_size=1)

    trainer = L.Trainer(max_epochs=1, logger=False, enable_checkpointing=False, enable_progress_bar=False,
                        enable_model_summary=False, default_root_dir=tmp_path)
    trainer.fit(Module())
    assert trainer.global_step == 3 * 2
