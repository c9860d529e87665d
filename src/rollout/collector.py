"""The one collector of every algorithm: a segment of experience through the recurrent runner into a
RolloutStorage, with its advantages.

`collect_segment` steps the runner up to `storage.num_steps` steps of its B envs: each step records
the observation o_t, its `first` flag, the RL^2 inputs (a_{t-1}, r_{t-1}) and the scene, acts,
records a_t, log pi(a_t|.), V_hat(o_t) and the critic's extras (logits for KL(old || new), alpha, mu,
dropout masks), steps the envs and records r_t (normalised by the reward normaliser, if any; the raw
reward kept too). It cuts the segment at `storage.num_steps` steps or, with `cut_at_episode_end`
(A3C, SAVN), once every env's episode has ended. It bootstraps V_hat(o_T) (zero where a cut segment
ended its episode) and computes GAE (Schulman et al. 2016) under no_grad, as Stable-Baselines3's
buffer owns `compute_returns_and_advantage`. PPO and A2C fill their preallocated [T, B] storage on
the learner's device; A3C's and SAVN's workers fill a [T, 1] one per rollout. SAVN acts with the
graph kept (`keep_graph`): its meta-gradient flows through the outputs returned in `outputs`.
Progress and stop reach the collector as injected `RunHooks` (src/runtime/progress.py).
"""
from __future__ import annotations

from contextlib import nullcontext

import torch
from lightning.pytorch.utilities.exceptions import SIGTERMException

from src.envs.obs import assign_obs, map_obs
from src.rollout.returns import gae
from src.rollout.rollout import Segment
from src.rollout.storage import RolloutStorage
from src.runtime.progress import RunHooks


def collect_segment(runner, storage: RolloutStorage, gamma: float, gae_lambda: float, *,
                    normalizer=None, cut_at_episode_end: bool = False, keep_graph: bool = False,
                    lanes: torch.Tensor | None = None, hooks: RunHooks = RunHooks(), context=None) -> Segment:
    """Up to storage.num_steps steps of `runner` (its agent acts) into `storage`; see the module's
    docstring; returns the Segment (src/rollout/rollout.py). `lanes`: the lane (worker) each env
    column continues, written into its episodes' `env` (default: the columns themselves); `context`: the forward passes' autocast context (the trainer's precision); `hooks`: a
    tick at each step, and a stop raises Lightning's SIGTERMException at once (the partial segment
    is discarded: the last completed update's checkpoint is the resume point)."""
    s, device = storage, storage.device
    on_device = device.type != "cpu"
    env_start = runner.env_seconds
    if s.init_state is not None:
        s.init_state = tuple(x.detach().float().to(device, copy=True) for x in runner.carry.state)
    episodes, outputs, steps = [], [], s.num_steps
    with (context or nullcontext()), (nullcontext() if keep_graph else torch.no_grad()):
        for t in range(s.num_steps):
            if hooks.stopping():
                raise SIGTERMException
            hooks.tick()
            c = runner.carry
            assign_obs(s.obs, t, c.obs)
            s.first[t], s.level_seed[t], s.episode_step[t] = c.first, c.level_seed, c.episode_step
            s.prev_action[t], s.prev_reward[t] = c.prev_action, c.prev_reward
            out = runner.act(obs=map_obs(lambda x: x[t], s.obs) if on_device else None)
            s.action[t], s.logprob[t], s.value[t] = out.action, out.logprob.detach(), out.value.detach()
            s.store_extra("logits", t, out.logits.detach())  # pi_old, for KL(old || new)
            for name, value in out.extras.items():  # the critic's (alpha, mu), the dropout masks
                s.store_extra(name, t, value.detach())
            res = runner.step(out)
            reward = runner.carry.prev_reward  # the raw reward of this step (the RL^2 input)
            s.raw_reward[t] = reward
            s.reward[t] = normalizer(reward, runner.carry.first) if normalizer is not None else reward
            episodes.extend(res.episodes if lanes is None else [{**e, "env": int(lanes[e["env"]])} for e in res.episodes])
            if keep_graph:
                outputs.append(out)
            if cut_at_episode_end and bool(runner.carry.first.all()):  # every episode ended: the segment too
                steps = t + 1
                break
        s = s.first_steps(steps)
        s.next_first = runner.carry.first.to(device, copy=True)
        ended = cut_at_episode_end and bool(s.next_first.all())
        with torch.no_grad():
            # Bootstrap V(o_T); the LSTM state it produces is discarded: o_T is step 0 next time.
            next_value = torch.zeros(s.num_envs) if ended else runner.bootstrap().value
    with torch.no_grad():
        advantages, returns = gae(s.reward, s.value, s.first, next_value.to(device), s.next_first, gamma, gae_lambda)
        s.advantages.copy_(advantages)  # into the (preallocated) storage
        s.returns.copy_(returns)
    return Segment(s, next_value, torch.arange(s.num_envs) if lanes is None else lanes, episodes,
                   runner.env_seconds - env_start, outputs)
