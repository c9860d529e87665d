"""The one recurrent step loop: the RL^2 carry of a batch of envs, and a policy stepping them.

What goes into an agent's next step is recurrent PPO's most bug-prone bookkeeping: the observation,
its `first` flag (an episode starts here; the agent resets its state and zeroes the RL^2 inputs),
the previous action and the previous *raw* reward (RL^2, Duan et al. 2016), and the recurrent
state. `Carry` holds them for B envs; `policy_step` runs the agent one step on a carry and samples
an action (or takes a given one); `RecurrentRunner` steps a VecEnv with a policy and advances the
carry. Rollout collection, evaluation, the Monte Carlo true values and the analysis tools all go
through these, and so do the asynchronous workers.
"""
from __future__ import annotations

import time
from dataclasses import dataclass, field
from typing import Optional

import torch
from torch.distributions import Categorical

from src.envs.base import StepResult
from src.envs.obs import map_obs, obs_from_numpy


@dataclass
class Carry:
    """The inputs of B envs' next step. Tensors are on the CPU except `state` (the agent's own
    recurrent state tuple, each [1, B, ...], wherever the agent left it; None: feed-forward)."""
    obs: object                   # [B, ...] tensor, or a dict of them
    first: torch.Tensor           # [B] bool: obs starts an episode
    prev_action: torch.Tensor     # [B] long: a_{t-1}
    prev_reward: torch.Tensor     # [B] float: r_{t-1}, raw
    state: Optional[tuple]
    level_seed: Optional[torch.Tensor] = None  # [B] scene of obs
    episode_step: Optional[torch.Tensor] = None  # [B] long: obs is step t of its episode (0 where `first`)

    @classmethod
    def start(cls, result: StepResult, state: Optional[tuple], episode_step: Optional[torch.Tensor] = None) -> "Carry":
        """The carry of an env batch's current observation, with zero RL^2 inputs; its episode
        steps are `episode_step` (default 0: the envs have just been reset)."""
        B = len(result.first)
        step = torch.zeros(B, dtype=torch.long) if episode_step is None else episode_step.long().clone()
        return cls(obs_from_numpy(result.obs), torch.from_numpy(result.first), torch.zeros(B, dtype=torch.long),
                   torch.zeros(B), state, torch.from_numpy(result.level_seed), step)

    @property
    def num_envs(self) -> int:
        return len(self.first)

    def select(self, idx) -> "Carry":
        """The carry of the envs `idx` (a copy)."""
        return Carry(map_obs(lambda x: x[idx], self.obs), self.first[idx], self.prev_action[idx],
                     self.prev_reward[idx], None if self.state is None else tuple(s[:, idx] for s in self.state),
                     None if self.level_seed is None else self.level_seed[idx],
                     None if self.episode_step is None else self.episode_step[idx])

    def scene(self) -> tuple:
        """(level_seed, episode_step) of its observations: what an oracle critic reads."""
        if self.level_seed is None or self.episode_step is None:
            raise ValueError("this carry does not know its scenes and episode steps (an oracle critic reads them)")
        return self.level_seed, self.episode_step

    def advance(self, action: torch.Tensor, result: StepResult, state: Optional[tuple], active=None) -> None:
        """After env.step(action): the next step's inputs. `state` is the policy's new state, for
        the `active` envs only when given (the others keep theirs)."""
        self.obs = obs_from_numpy(result.obs)
        self.first = torch.from_numpy(result.first)
        self.prev_action = action.clone()
        self.prev_reward = torch.from_numpy(result.reward)
        self.level_seed = torch.from_numpy(result.level_seed)
        if self.episode_step is not None:
            self.episode_step = torch.where(self.first, 0, self.episode_step + 1)
        if active is None or state is None:
            self.state = state
        else:
            for dst, src in zip(self.state, state):
                dst[:, active] = src


@dataclass
class StepOutput:
    """One policy step of B envs. CPU tensors, but `state` (the next recurrent state, on the agent's
    device); `extras` holds the agent's other outputs: the critic's besides the value (dynamic:
    alpha, mu), and the navigation agent's dropout masks (bool) in training mode."""
    action: torch.Tensor          # [B] long
    logprob: torch.Tensor         # [B] log pi(a | .)
    value: torch.Tensor           # [B] V_hat
    logits: torch.Tensor          # [B, A]
    state: Optional[tuple]
    extras: dict = field(default_factory=dict)


def sample_actions(logits: torch.Tensor, generator: Optional[torch.Generator] = None) -> torch.Tensor:
    """a ~ softmax(logits): from torch's global RNG, or from `generator` (reproducible streams; the
    probabilities go to the generator's device, so a CPU generator serves CUDA logits too and the
    stream is the same on either)."""
    if generator is None:
        return Categorical(logits=logits, validate_args=False).sample()
    probs = torch.softmax(logits.float(), -1).to(generator.device)
    return torch.multinomial(probs, 1, generator=generator).squeeze(-1).to(logits.device)


def kept_outputs(out: dict) -> dict:
    """Of an agent's output for a length-1 sequence, what a step keeps besides the action, log-prob
    and value: the logits (fp32) and the agent's extras, [B, ...] (the critic's alpha and mu in fp32;
    the navigation model's dropout masks, bool). The memory preflight sizes the storage by this."""
    return {"logits": out["logits"][0].float(),
            **{k: v[0] if v.dtype == torch.bool else v[0].float() for k, v in out.items()
               if k not in ("value", "logits", "state")}}


def policy_step(agent, carry: Carry, action: Optional[torch.Tensor] = None,
                generator: Optional[torch.Generator] = None, obs=None) -> StepOutput:
    """The agent's output for one step of `carry` (a length-1 sequence on the agent's device), and
    an action sampled from it unless `action` is given. The carry itself is not changed. `obs`:
    the carry's observation already on the agent's device (a rollout storage slot), not copied again."""
    device = next(agent.parameters()).device
    to = lambda x: x.unsqueeze(0).to(device)  # noqa: E731
    state = None if carry.state is None else tuple(s.to(device) for s in carry.state)
    obs = map_obs(to, carry.obs if obs is None else obs)
    scene = {"scene": tuple(to(x) for x in carry.scene())} if getattr(agent, "reads_scene", False) else {}
    out = agent(obs, to(carry.prev_action), to(carry.prev_reward.float()), to(carry.first), state, **scene)
    kept = kept_outputs(out)
    logits = kept["logits"]
    if action is None:
        action = sample_actions(logits, generator)
    action = action.to(device)
    logprob = Categorical(logits=logits, validate_args=False).log_prob(action)
    host = to_host({"action": action, "logprob": logprob, "value": out["value"][0].float(), **kept})
    return StepOutput(host.pop("action"), host.pop("logprob"), host.pop("value"), host.pop("logits"), out["state"], host)


def to_host(tensors: dict, pack: bool | None = None) -> dict:
    """A step's [B, ...] outputs on the CPU. From a device, with one device-to-host copy (`pack`):
    each flattened to [B, n] float32, concatenated, copied once and split back, long and bool
    restored exactly (actions and masks are small integers). On the CPU they are returned as
    they are (no copy at all)."""
    first = next(iter(tensors.values()))
    if not (first.device.type != "cpu" if pack is None else pack):
        return dict(tensors)
    B = first.shape[0]
    flat = [t.reshape(B, -1).float() for t in tensors.values()]
    host = torch.cat(flat, 1).cpu()
    out, i = {}, 0
    for (name, t), f in zip(tensors.items(), flat):
        part = host[:, i:i + f.shape[1]].reshape(t.shape)
        i += f.shape[1]
        out[name] = part if t.dtype == torch.float32 else part.to(t.dtype)
    return out


class RecurrentRunner:
    """Steps `env` with `agent`: `act()` is the policy's output on the current carry, `step(out)`
    applies its action to the env and advances the carry. With `active` (an index of envs) only
    those envs are run through the agent, and the others step with action 0 (Monte Carlo rollouts
    whose episodes have ended). `env_seconds` accumulates the time spent in env.step."""

    def __init__(self, env, agent, carry: Optional[Carry] = None, generator: Optional[torch.Generator] = None):
        self.env, self.agent, self.generator = env, agent, generator
        if carry is None:
            device = next(agent.parameters()).device
            carry = Carry.start(env.observe(), agent.initial_state(env.num_envs, device))
        self.carry = carry
        self.env_seconds = 0.0

    def act(self, action: Optional[torch.Tensor] = None, active=None, obs=None) -> StepOutput:
        carry = self.carry if active is None else self.carry.select(active)
        return policy_step(self.agent, carry, action, self.generator, obs)

    def bootstrap(self) -> StepOutput:
        """The policy's output on the current carry with no action sampled (no RNG drawn): V_hat of
        the observation a rollout ends on. Its `state` is meant to be discarded."""
        return policy_step(self.agent, self.carry, action=torch.zeros(self.carry.num_envs, dtype=torch.long))

    def step(self, out: StepOutput, active=None) -> StepResult:
        action = out.action
        if active is not None:
            action = torch.zeros(self.carry.num_envs, dtype=torch.long)
            action[active] = out.action
        start = time.perf_counter()
        result = self.env.step(action.numpy())
        self.env_seconds += time.perf_counter() - start
        self.carry.advance(action, result, out.state, active)
        return result
