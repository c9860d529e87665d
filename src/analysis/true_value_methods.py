"""The two estimators of tools/estimate_true_values.py (see its docstring for what they compute):
per-level fine-tuned critic heads (paper §7.1) and Monte Carlo rollouts from cloned states,
on the states sampled under the common policy, plus their comparison."""
from __future__ import annotations

import copy

import numpy as np
import torch

from src.diagnostics.true_values import monte_carlo_q, sample_on_policy, snapshot_carry
from src.config.families import family_spec
from src.envs import family_class, make_env
from src.errors import ConfigError
from src.rollout.returns import gae
from src.rollout.runner import RecurrentRunner, policy_step
from src.run.checkpoints import datamodule_state

MAX_MC_ENVS = 4096  # Monte Carlo envs per batch (states x actions x rollouts)

# ---- envs of one level ---------------------------------------------------------------------------
def training_levels(cfg) -> tuple[int, int]:
    return family_spec(cfg).training_levels(cfg.env)


def level_env(cfg, level: int, num_envs: int, seed: int):
    """`num_envs` envs that play level `level` only: the family's `of_level` (those whose levels
    are numbered, FamilySpec.training_levels)."""
    if family_spec(cfg).training_levels is None:
        raise ConfigError(f"env.name={cfg.env.name}: its levels are not numbered; no env of one level to play")
    return family_class(cfg.env).of_level(cfg.env, level, num_envs, seed)


def reward_scale(cfg, ckpt) -> float:
    """sigma: the critic learned V of r / sigma (src/returns.RewardNormalizer, frozen at the checkpoint)."""
    if not cfg.algo.norm_reward:
        return 1.0
    rms = datamodule_state(ckpt).get("normalizer", {}).get("rms")
    if rms is None:
        raise ConfigError("checkpoint has algo.norm_reward=true but no saved reward normalizer")
    return float((rms["var"] + 1e-8) ** 0.5)


class Features:
    """Captures the critic head's input h_t (the LSTM output) on every agent forward."""

    def __init__(self, agent):
        self.last = None
        self._hook = agent.critic.register_forward_pre_hook(self._grab)

    def _grab(self, module, args):
        self.last = args[0].detach()

    def close(self):
        self._hook.remove()


# ---- sampling states ----------------------------------------------------------------------------
def sample_states(agent, cfg, levels: np.ndarray, num_states: int, max_start: int, seed: int, feats):
    """K snapshots, state k in level levels[k % N], concatenated level by level, and their h_k."""
    gen = torch.Generator().manual_seed(seed)
    rng = np.random.default_rng(seed)
    fixed = family_spec(cfg).true_value_horizon
    horizon = fixed(cfg.env) if fixed is not None else max_start
    parts, state_level = [], []
    for i, level in enumerate(levels):
        n = len(range(i, num_states, len(levels)))
        env = level_env(cfg, int(level), n, seed=seed * 1000 + 7 + i)
        stop_at = rng.integers(0, horizon, n)
        parts.append(sample_on_policy(agent, env, stop_at, gen))
        state_level += [int(level)] * n
        env.close()
    snap = {"env_state": {k: np.concatenate([p["env_state"][k] for p in parts]) for k in parts[0]["env_state"]},
            "prev_action": torch.cat([p["prev_action"] for p in parts]),
            "prev_reward": torch.cat([p["prev_reward"] for p in parts]),
            "level_seed": torch.cat([p["level_seed"] for p in parts]),
            "episode_step": torch.cat([p["episode_step"] for p in parts]),
            "state": None if parts[0]["state"] is None else
            tuple(torch.cat([p["state"][j] for p in parts], dim=1) for j in range(2))}
    with torch.no_grad():
        v_hat = policy_step(agent, snapshot_carry(snap), action=torch.zeros(len(state_level), dtype=torch.long)).value
    return snap, np.array(state_level), feats.last[0].clone(), v_hat.double().numpy()


def index_snapshot(snap: dict, idx, scene=None) -> dict:
    """States `idx` of a snapshot; multiscene: with their scene replaced by `scene`."""
    es = {k: v[idx].copy() for k, v in snap["env_state"].items()}
    if scene is not None:
        es["scene"] = np.full(len(idx), scene, dtype=np.int64)
    level = snap["level_seed"][idx] if scene is None else torch.full((len(idx),), scene, dtype=torch.long)
    return {"env_state": es, "prev_action": snap["prev_action"][idx], "prev_reward": snap["prev_reward"][idx],
            "level_seed": level, "episode_step": snap["episode_step"][idx],
            "state": None if snap["state"] is None else tuple(s[:, idx] for s in snap["state"])}


# ---- the paper's estimate: one fine-tuned critic head per level --------------------------------------
def level_data(agent, env, steps: int, gen, feats) -> dict:
    """h_t, rewards and firsts of `steps` steps of pi on `env`, and h of the bootstrap observation."""
    runner = RecurrentRunner(env, agent, generator=gen)
    h, rewards, firsts = [], [], []
    with torch.no_grad():
        for _ in range(steps):
            firsts.append(runner.carry.first.clone())
            out = runner.act()
            h.append(feats.last[0].clone())
            runner.step(out)
            rewards.append(runner.carry.prev_reward.clone())
        runner.bootstrap()  # h of the bootstrap observation
    return {"h": torch.stack(h), "reward": torch.stack(rewards), "first": torch.stack(firsts),
            "next_h": feats.last[0].clone(), "next_first": runner.carry.first.clone()}


def finetune_head(critic, data: dict, scale: float, gamma: float, lam: float, epochs: int, lr: float,
                  gen, minibatches: int = 8):
    """A copy of `critic` fitted to lambda-returns of r / scale on `data` (value loss only)."""
    head = copy.deepcopy(critic).train()
    head._forward_pre_hooks.clear()  # the copy would inherit the Features hook
    opt = torch.optim.Adam(head.parameters(), lr=lr)
    T, B = data["reward"].shape
    h, reward = data["h"].reshape(T * B, -1), data["reward"] / scale
    for _ in range(epochs):
        with torch.no_grad():
            values = head(h)["value"].view(T, B)
            next_value = head(data["next_h"])["value"]
            _, returns = gae(reward, values, data["first"], next_value, data["next_first"], gamma, lam)
        returns = returns.reshape(-1)
        for idx in torch.randperm(T * B, generator=gen).chunk(minibatches):
            loss = 0.5 * ((head(h[idx])["value"] - returns[idx]) ** 2).mean()
            opt.zero_grad()
            loss.backward()
            opt.step()
    return head.eval()


def finetune_matrix(agent, cfg, levels, h_eval, scale, opts, feats, log=print) -> np.ndarray:
    """V[i, k] = a copy of the critic head fine-tuned on level levels[i] (paper §7.1), read at the
    sampled states' recurrent states h_eval (rescaled to raw reward units). `opts` carries seed,
    finetune_envs, finetune_steps, epochs and lr (true_value_matrix.Options)."""
    gen = torch.Generator().manual_seed(opts.seed + 1)
    V = np.zeros((len(levels), len(h_eval)))
    for i, level in enumerate(levels):
        env = level_env(cfg, int(level), opts.finetune_envs, seed=opts.seed * 1000 + 300 + i)
        data = level_data(agent, env, opts.finetune_steps, gen, feats)
        env.close()
        head = finetune_head(agent.critic, data, scale, cfg.algo.gamma, cfg.algo.gae_lambda, opts.epochs,
                             opts.lr, gen)
        with torch.no_grad():
            V[i] = head(h_eval)["value"].double().numpy() * scale
        if (i + 1) % max(1, len(levels) // 5) == 0:
            log(f"  fine-tuned {i + 1}/{len(levels)} level heads")
    return V


# ---- Monte Carlo ground truth ---------------------------------------------------------------------
def mc_env(cfg, num_envs: int, seed: int):
    """An env of `num_envs` whose state is then overwritten by set_state_tiled."""
    if family_spec(cfg).designed_scenes:  # any state can be set into the training scenes' env
        return make_env(cfg, "train", num_envs=num_envs, seed_offset=seed)
    return level_env(cfg, cfg.env.start_level, num_envs, seed)


def rollout_values(agent, cfg, snap, levels, state_level, rollouts: int, seed: int):
    """(V [N, K], stderr [N, K]) by monte_carlo_q; Procgen fills only the own-level entries."""
    gen = torch.Generator().manual_seed(seed + 2)
    N, K = len(levels), len(state_level)
    A = agent.num_actions
    max_envs = MAX_MC_ENVS // 4 if family_spec(cfg).frames else MAX_MC_ENVS  # 64x64 frames
    V, se = np.full((N, K), np.nan), np.full((N, K), np.nan)
    if family_spec(cfg).designed_scenes:
        jobs = [(i, np.arange(K), int(level)) for i, level in enumerate(levels)]
    else:  # a Procgen snapshot carries its level: the state's own level only
        jobs = [(i, np.flatnonzero(state_level == level), None) for i, level in enumerate(levels)]
    chunk = max(1, max_envs // (A * rollouts))
    for i, idx, scene in jobs:
        for start in range(0, len(idx), chunk):
            part = idx[start:start + chunk]
            env = mc_env(cfg, len(part) * A * rollouts, seed=seed + 11 + start)
            est = monte_carlo_q(agent, index_snapshot(snap, part, scene), env, rollouts, cfg.algo.gamma, gen)
            env.close()
            V[i, part], se[i, part] = est["v"].numpy(), est["v_se"].numpy()
    return V, se


def compare(estimate: np.ndarray, truth: np.ndarray, stderr: np.ndarray) -> dict:
    """Error of `estimate` against Monte Carlo `truth` over the entries where truth exists."""
    ok = np.isfinite(truth)
    d, se = estimate[ok] - truth[ok], stderr[ok]
    mse, se2 = float(np.mean(d ** 2)), float(np.mean(se ** 2))
    return {"entries": int(ok.sum()), "rmse": mse ** 0.5, "bias": float(d.mean()), "mae": float(np.abs(d).mean()),
            "mc_stderr": se2 ** 0.5, "rmse_noise_corrected": max(mse - se2, 0.0) ** 0.5,
            "truth_std": float(truth[ok].std()),
            "correlation": float(np.corrcoef(estimate[ok], truth[ok])[0, 1]) if ok.sum() > 2 else float("nan")}
