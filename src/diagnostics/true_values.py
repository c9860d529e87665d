"""True values V(s_t, M), Q(s_t, a_t, M) under the current policy and the decomposition of Eq. 5.

The paper (§7.1) approximates V(s, M) by fine-tuning a critic per scene under a frozen policy; an
env that can clone its state allows a direct Monte Carlo estimate under exactly the current policy.
For env families that can clone their state (EnvSpec.supports_cloning: multiscene, Procgen,
navigation), when a run asks for it (diagnostics.true_values; on in the multiscene configs):
  * states are sampled on-policy: a fresh env batch (train scenes, drawn as in training) is run
    by the current agent from t=0 to a step t* < horizon per env, t* stratified uniformly (the
    step distribution of fixed-length episodes); the snapshot is
    the env state at t* (positions, scene, t, the observation already drawn), the LSTM state
    before o_t* and the RL^2 inputs (a_{t*-1}, r_{t*-1}). Fresh trajectories rather than the
    rollout storage: the storage holds no env states, and its trajectories (and t=0 LSTM
    states) come from the previous policy, while the truth is wanted for the updated one;
  * Q(s, a, M) for every action a by Monte Carlo: K rollouts per (state, a) from copies of the
    snapshot (a separate env whose batch is N x A x K), the LSTM state and RL^2 inputs cloned,
    first action a, then the policy, until the episode ends; returns are discounted by gamma;
  * V(s, M) = sum_a pi(a | h) Q(s, a, M): the expectation over the first action is exact,
    only the continuation is sampled; standard errors from the K rollouts.
Eq. 5 with a_t ~ pi sampled once per state (as in a rollout): minimal = E[(Q - V)^2],
prediction_error = E[(V - V_hat)^2], total = E[(Q - V_hat)^2]; their residual is the sampled
cross term 2 E[(Q - V)(V - V_hat)], zero in expectation because E_a[Q - V] = 0. Monte Carlo
noise biases each term upward by the variance of its estimate: prediction_error by about
mc_stderr_v^2, total by mc_stderr^2, minimal by mc_bias_minimal (estimated and logged).
Rewards are raw (the multiscene configs set norm_reward=false), so V_hat is in the same units.
"""
from __future__ import annotations

import numpy as np
import torch

from src.config.families import family_spec
from src.diagnostics.base import DiagnosticCallback
from src.envs import make_env
from src.envs.base import state_assign, state_rows
from src.envs.multiscene import CENTER
from src.envs.obs import obs_from_numpy
from src.rollout.runner import Carry, RecurrentRunner, StepOutput, policy_step
from src.runtime.figures import subplots


def snapshot_carry(snapshot: dict) -> Carry:
    """The RL^2 carry a snapshot resumes from: its observation and `first`, its RL^2 inputs and state,
    its scenes and episode steps."""
    es = snapshot["env_state"]
    return Carry(obs_from_numpy(es["obs"]), torch.from_numpy(es["first"]), snapshot["prev_action"],
                 snapshot["prev_reward"], snapshot["state"], snapshot["level_seed"], snapshot["episode_step"])


@torch.no_grad()
def sample_on_policy(agent, env, stop_at: np.ndarray, generator: torch.Generator) -> dict:
    """Run `agent` on a fresh `env` (every env at t=0); env i is snapshotted at step stop_at[i]."""
    if (getattr(env, "t", np.zeros(1)) != 0).any():  # Procgen: a fresh env has no t
        raise ValueError("sample_on_policy needs a freshly reset env (all t == 0)")
    runner = RecurrentRunner(env, agent, generator=generator)
    c = runner.carry
    snap = {"env_state": None, "prev_action": c.prev_action.clone(), "prev_reward": c.prev_reward.clone(),
            "level_seed": c.level_seed.clone(), "episode_step": c.episode_step.clone(),
            "state": None if c.state is None else tuple(s.clone().cpu() for s in c.state)}
    for step in range(int(stop_at.max()) + 1):
        take = np.flatnonzero(stop_at == step)
        c = runner.carry
        if len(take):
            current = env.get_state()
            if snap["env_state"] is None:
                snap["env_state"] = state_rows(current, slice(None))
            state_assign(snap["env_state"], take, current)
            for key in ("prev_action", "prev_reward", "level_seed", "episode_step"):
                snap[key][take] = getattr(c, key)[take]
            if c.state is not None:
                for dst, src in zip(snap["state"], c.state):
                    dst[:, take] = src[:, take].cpu()
        if step == stop_at.max():
            break
        runner.step(runner.act())
    return snap


def start_snapshot(agent, env, scenes: np.ndarray) -> dict:
    """Snapshots of s_0 (centre, t=0, cue shown, fresh noise) of the given scenes; env has len(scenes) envs."""
    n = len(scenes)
    pos, t = np.full((n, 2), CENTER), np.zeros(n, dtype=np.int64)
    scenes = np.asarray(scenes, dtype=np.int64)
    env.set_state({"pos": pos, "scene": scenes, "t": t, "obs": env.render(pos, t, scenes),
                   "first": np.ones(n, dtype=bool)})
    state = env.get_state()
    state.pop("rng")
    return {"env_state": state, "prev_action": torch.zeros(n, dtype=torch.long),
            "prev_reward": torch.zeros(n), "state": agent.initial_state(n),
            "level_seed": torch.from_numpy(scenes), "episode_step": torch.zeros(n, dtype=torch.long)}


@torch.no_grad()
def monte_carlo_q(agent, snapshot: dict, env, num_rollouts: int, gamma: float,
                  generator: torch.Generator) -> dict:
    """Q(s, a, M) of every action by `num_rollouts` rollouts from clones of each snapshot state.

    `env` has N * A * num_rollouts envs (order: state, first action, rollout). Returns tensors
    pi [N, A], v_hat [N], q [N, A], q_se [N, A], v [N], v_se [N], and the raw returns [N, A, K].
    """
    es = snapshot["env_state"]
    N, K = len(es["first"]), num_rollouts
    start = policy_step(agent, snapshot_carry(snapshot), action=torch.zeros(N, dtype=torch.long))
    A = start.logits.shape[-1]
    if env.num_envs != N * A * K:
        raise ValueError(f"Monte Carlo env has {env.num_envs} envs, need {N} x {A} x {K}")
    env.set_state_tiled(es, A * K)  # any env with get_state/set_state_tiled (multiscene, Procgen, navigation)
    state = None if start.state is None else tuple(s.repeat_interleave(A * K, dim=1) for s in start.state)
    steps = snapshot["episode_step"].repeat_interleave(A * K)
    runner = RecurrentRunner(env, agent, carry=Carry.start(env.observe(), None, steps), generator=generator)
    first_actions = StepOutput(torch.arange(A).repeat_interleave(K).repeat(N), None, None, None, state)
    returns, discount = torch.zeros(N * A * K, dtype=torch.float64), 1.0
    alive = torch.ones(N * A * K, dtype=torch.bool)
    res = runner.step(first_actions)
    while True:
        reward = torch.from_numpy(res.reward)
        returns += discount * alive * reward.double()
        alive &= ~torch.from_numpy(res.first)
        discount *= gamma
        idx = torch.nonzero(alive).flatten()
        if len(idx) == 0:
            break
        res = runner.step(runner.act(active=idx), active=idx)  # the ended episodes step with action 0
    returns = returns.view(N, A, K)
    pi = torch.softmax(start.logits, -1).double()
    q = returns.mean(-1)
    q_se = returns.std(-1, unbiased=True) / K ** 0.5 if K > 1 else torch.zeros_like(q)
    v = (pi * q).sum(-1)
    v_se = ((pi ** 2) * q_se ** 2).sum(-1).sqrt()
    return {"pi": pi, "v_hat": start.value.double(), "q": q, "q_se": q_se, "v": v, "v_se": v_se,
            "returns": returns}


def variance_decomposition(q: torch.Tensor, v: torch.Tensor, v_hat: torch.Tensor) -> dict:
    """Eq. 5 over sampled (s, a, M): minimal, prediction_error, total and their residual."""
    minimal = ((q - v) ** 2).mean()
    prediction_error = ((v - v_hat) ** 2).mean()
    total = ((q - v_hat) ** 2).mean()
    return {"minimal": minimal, "prediction_error": prediction_error, "total": total,
            "residual": total - minimal - prediction_error}


def minimal_mc_bias(pi: torch.Tensor, q_se: torch.Tensor, a_t: torch.Tensor) -> torch.Tensor:
    """E over states of Var(Q_hat(a_t) - V_hat_MC) = (1 - pi_a)^2 se_a^2 + sum_{b != a} pi_b^2 se_b^2."""
    w = -pi.clone()
    w.scatter_add_(1, a_t[:, None], torch.ones_like(pi[:, :1]))
    return ((w ** 2) * q_se ** 2).sum(-1).mean()


def start_horizon(cfg) -> int:
    """States are drawn at steps [0, this): the episode horizon (multiscene's fixed length,
    navigation's training step limit), or diagnostics.true_values_max_start (Procgen)."""
    fixed = family_spec(cfg).true_value_horizon
    return fixed(cfg.env) if fixed is not None else cfg.diagnostics.true_values_max_start


def measure_true_values(agent, cfg, num_states: int, num_rollouts: int, seed: int) -> dict:
    """One measurement of variance/* at on-policy states of the train scenes."""
    generator = torch.Generator().manual_seed(seed)
    env = make_env(cfg, "train", num_envs=num_states, seed_offset=seed)
    rng = getattr(env, "rng", None) or np.random.default_rng(seed)  # Procgen envs keep no numpy RNG
    stop_at = rng.permutation(np.arange(num_states) % start_horizon(cfg))
    snap = sample_on_policy(agent, env, stop_at, generator)
    A = env.spec.num_actions
    mc_env = make_env(cfg, "train", num_envs=num_states * A * num_rollouts, seed_offset=seed + 1)
    est = monte_carlo_q(agent, snap, mc_env, num_rollouts, cfg.algo.gamma, generator)
    a_t = torch.multinomial(est["pi"].float(), 1, generator=generator).squeeze(-1)
    q_t = est["q"].gather(1, a_t[:, None]).squeeze(1)
    q_se_t = est["q_se"].gather(1, a_t[:, None]).squeeze(1)
    out = {f"variance/{k}": v for k, v in variance_decomposition(q_t, est["v"], est["v_hat"]).items()}
    out.update({"variance/mc_stderr": (q_se_t ** 2).mean().sqrt(),
                "variance/mc_stderr_v": (est["v_se"] ** 2).mean().sqrt(),
                "variance/mc_bias_minimal": minimal_mc_bias(est["pi"], est["q_se"], a_t),
                "variance/minimal_all_actions": (est["pi"] * (est["q"] - est["v"][:, None]) ** 2).sum(-1).mean(),
                "variance/true_value_mean": est["v"].mean(), "variance/value_pred_mean": est["v_hat"].mean()})
    return {k: float(v) for k, v in out.items()}


def scene_values(agent, cfg, num_rollouts: int, seed: int) -> list:
    """[scene, cluster, background, V(s_0, M), stderr, V_hat(s_0, M)] for every train scene."""
    m = cfg.env.multiscene
    scenes = np.arange(m.num_scenes)
    env = make_env(cfg, "train", num_envs=len(scenes), seed_offset=seed)
    snap = start_snapshot(agent, env, scenes)
    A = env.spec.num_actions
    mc_env = make_env(cfg, "train", num_envs=len(scenes) * A * num_rollouts, seed_offset=seed + 1)
    est = monte_carlo_q(agent, snap, mc_env, num_rollouts, cfg.algo.gamma, torch.Generator().manual_seed(seed))
    return [[int(s), int(env.cluster[s]), float(env.background[s]), float(est["v"][i]), float(est["v_se"][i]),
             float(est["v_hat"][i])] for i, s in enumerate(scenes)]


def value_histogram(rows: list):
    """True V(s_0, M) across scenes, coloured by designed cluster, next to V_hat (paper Fig. 2)."""
    rows = np.array(rows, dtype=float)
    fig, axes = subplots(1, 2, figsize=(9, 3.2), sharex=True)
    bins = np.linspace(min(rows[:, 3].min(), rows[:, 5].min()), max(rows[:, 3].max(), rows[:, 5].max()), 40)
    for k in np.unique(rows[:, 1]).astype(int):
        axes[0].hist(rows[rows[:, 1] == k, 3], bins, alpha=0.7, label=f"cluster {k}")
    axes[0].set(title="true V(s0, M)", xlabel="value", ylabel="scenes")
    axes[0].legend(fontsize=7)
    axes[1].hist(rows[:, 5], bins, color="gray")
    axes[1].set(title="critic V_hat(s0, M)", xlabel="value")
    fig.tight_layout()
    return fig


class TrueValueCallback(DiagnosticCallback):
    """variance/* every `every_n_updates` updates and at the last (with `final_states` states);
    V(s_0, M) of every train scene at the end (true_values/scene_values.csv and a figure)."""

    HEADER = ["scene", "cluster", "background_reward", "true_value", "stderr", "v_hat"]

    def __init__(self, cfg, every_n_updates: int = 5, num_states: int = 64, num_rollouts: int = 8,
                 final_states: int = 256):
        super().__init__(every_n_updates)
        self.cfg, self.num_states, self.num_rollouts = cfg, num_states, num_rollouts
        self.final_states = final_states
        self.rows = None

    def measure(self, trainer, pl_module) -> None:
        update = trainer.current_epoch + 1
        last = update >= trainer.max_epochs
        if not (last or (self.every_n_updates and update % self.every_n_updates == 0)):
            return
        seed = self.cfg.seed * 100_000 + 20_000 + 2 * update
        with trainer.precision_plugin.forward_context():
            metrics = measure_true_values(pl_module.agent, self.cfg, self.final_states if last else self.num_states,
                                          self.num_rollouts, seed)
            if last and family_spec(self.cfg).designed_scenes:  # scenes with one designed start state
                self.rows = scene_values(pl_module.agent, self.cfg, self.num_rollouts, seed + 7)
        self.log_metrics(pl_module, metrics)

    def finish(self, trainer, pl_module) -> None:
        if self.rows:
            self.log_csv(trainer, self.rows, self.HEADER, "true_values/scene_values.csv")
            self.log_figures(trainer, [("figures/true_values_final.png", lambda: value_histogram(self.rows))])
