"""Preallocated rollout storage, time-major [T, B, ...]; observations keep the env's dtype (uint8
frames, or one buffer per key of a dict observation)."""
from __future__ import annotations

from typing import Optional

import torch

from src.envs.obs import allocate_obs, map_obs


class RolloutStorage:
    """One rollout of `num_steps` x `num_envs` transitions plus each env's recurrent state at t=0,
    on the CPU (`to(device)` moves it: the learner's device).

    Step t holds the observation o_t, its `first` flag, the RL^2 inputs (a_{t-1}, r_{t-1}),
    the action a_t taken from it, log pi(a_t|.), V_hat(o_t), the reward r_t (normalized; raw
    kept in `raw_reward`), the scene `level_seed` of o_t and its step in its episode `episode_step`,
    and, after GAE, advantages and returns.
    Extra per-step critic outputs (the dynamic critic's alpha and mu) are stored by name.
    `obs_shape`/`obs_dtype` are a tuple/str, or dicts name -> tuple/str (EnvSpec's). The initial
    state is the agent's own tuple, each tensor [1, B, ...]: pass `initial_state` (e.g.
    agent.initial_state(B): (h, c) or (h, c, prev_probs)), or `hidden_size` for an LSTM's (h, c).
    """

    SEQUENCE_KEYS = ("obs", "prev_action", "prev_reward", "first", "action", "logprob",
                     "value", "advantages", "returns")
    REPLAYED = ("dropout_masks",)  # extras an agent takes back when it replays a stored step
    SCENE_KEYS = ("level_seed", "episode_step")  # what an oracle critic reads (`scene_inputs`)
    FIELDS = SEQUENCE_KEYS + ("reward", "raw_reward") + SCENE_KEYS  # the [T, B, ...] buffers

    def __init__(self, num_steps: int, num_envs: int, obs_shape, hidden_size: Optional[int] = None,
                 obs_dtype="uint8", initial_state: Optional[tuple] = None):
        T, B = num_steps, num_envs
        self.num_steps, self.num_envs = T, B
        self.device = torch.device("cpu")
        self.obs = allocate_obs((T, B), obs_shape, obs_dtype)
        self.first = torch.zeros((T, B), dtype=torch.bool)
        self.prev_action = torch.zeros((T, B), dtype=torch.long)
        self.prev_reward = torch.zeros((T, B))
        self.action = torch.zeros((T, B), dtype=torch.long)
        self.logprob = torch.zeros((T, B))
        self.value = torch.zeros((T, B))
        self.reward = torch.zeros((T, B))
        self.raw_reward = torch.zeros((T, B))
        self.level_seed = torch.zeros((T, B), dtype=torch.long)
        self.episode_step = torch.zeros((T, B), dtype=torch.long)
        self.advantages = torch.zeros((T, B))
        self.returns = torch.zeros((T, B))
        self.next_first = torch.zeros(B, dtype=torch.bool)
        if initial_state is None and hidden_size is not None:
            initial_state = (torch.zeros(1, B, hidden_size), torch.zeros(1, B, hidden_size))
        self.init_state = None if initial_state is None else tuple(x.detach().float().cpu().clone()
                                                                   for x in initial_state)
        self.extras: dict = {}

    def buffer_bytes(self) -> dict:
        """{buffer: bytes} of every buffer it holds: the [T, B] fields (a dict observation's keys
        as `obs.<key>`), next_first, the initial state and each extra; the memory preflight sums
        them on a storage built on the meta device."""
        out = {}
        for name, value in vars(self).items():
            if name == "extras":
                out.update({k: v.numel() * v.element_size() for k, v in value.items()})
            elif isinstance(value, dict):
                out.update({f"{name}.{k}": v.numel() * v.element_size() for k, v in value.items()})
            elif isinstance(value, tuple):
                out[name] = sum(x.numel() * x.element_size() for x in value)
            elif torch.is_tensor(value):
                out[name] = value.numel() * value.element_size()
        return out

    def store_extra(self, name: str, t: int, value: torch.Tensor) -> None:
        if name not in self.extras:
            self.extras[name] = torch.zeros((self.num_steps, *value.shape), dtype=value.dtype, device=self.device)
        self.extras[name][t] = value

    def first_steps(self, T: int) -> "RolloutStorage":
        """The first T steps (itself when T is all of them): views of this storage's buffers, for a
        segment cut at an episode's end (A3C, SAVN)."""
        if T == self.num_steps:
            return self
        s = RolloutStorage.__new__(RolloutStorage)
        s.num_steps, s.num_envs, s.device = T, self.num_envs, self.device
        for k in self.FIELDS:
            setattr(s, k, map_obs(lambda x: x[:T], getattr(self, k)))
        s.next_first, s.init_state = self.next_first, self.init_state
        s.extras = {k: v[:T] for k, v in self.extras.items()}
        return s

    def to(self, device) -> "RolloutStorage":
        """This storage on `device` (itself when it is there already; else a copy of every buffer):
        the learner keeps its rollout where it learns, so that minibatches are gathered there."""
        device = torch.device(device)
        if device == self.device:
            return self
        move = lambda x: x.to(device)  # noqa: E731
        s = RolloutStorage.__new__(RolloutStorage)
        s.num_steps, s.num_envs, s.device = self.num_steps, self.num_envs, device
        for k in (*self.FIELDS, "next_first"):
            setattr(s, k, map_obs(move, getattr(self, k)))
        s.init_state = None if self.init_state is None else tuple(move(x) for x in self.init_state)
        s.extras = {k: move(v) for k, v in self.extras.items()}
        return s

    def minibatch(self, env_idx: torch.Tensor) -> dict:
        """Whole sequences of the envs in `env_idx`, with their stored initial recurrent state and
        the extras a replay feeds back to the agent (REPLAYED; see `replay_inputs`), gathered on
        the storage's device."""
        env_idx = env_idx.to(self.device)
        batch = {k: map_obs(lambda x: x[:, env_idx], getattr(self, k)) for k in self.SEQUENCE_KEYS + self.SCENE_KEYS}
        batch.update({k: self.extras[k][:, env_idx] for k in self.REPLAYED if k in self.extras})
        if self.init_state is not None:
            batch["state"] = tuple(s[:, env_idx] for s in self.init_state)
        return batch

    def step_minibatch(self, step_idx: torch.Tensor) -> dict:
        """Single steps of the flattened [T x B] rollout (index t * B + b), as one batch of
        sequences of length 1 ([1, len(step_idx), ...]): a feed-forward agent's minibatch, drawn
        over steps as cleanrl's ppo_procgen and baselines' ppo2 draw theirs."""
        if self.init_state is not None:
            raise ValueError("step minibatches are for a feed-forward agent: this storage holds a recurrent state")
        step_idx = step_idx.to(self.device)
        pick = lambda x: x.reshape(-1, *x.shape[2:])[step_idx].unsqueeze(0)  # noqa: E731
        batch = {k: map_obs(pick, getattr(self, k)) for k in self.SEQUENCE_KEYS + self.SCENE_KEYS}
        batch.update({k: pick(self.extras[k]) for k in self.REPLAYED if k in self.extras})
        return batch

    # ---- across processes (A3C workers report their segments as plain numpy arrays) ---------
    def to_arrays(self) -> dict:
        """Every buffer as numpy (pickled by value: no shared-memory handle per tensor)."""
        np_ = lambda x: x.numpy()  # noqa: E731
        return {"fields": {k: map_obs(np_, getattr(self, k)) for k in self.FIELDS},
                "extras": {k: np_(v) for k, v in self.extras.items()}, "next_first": np_(self.next_first),
                "init_state": None if self.init_state is None else tuple(np_(x) for x in self.init_state)}

    @classmethod
    def from_arrays(cls, arrays: dict) -> "RolloutStorage":
        fields = arrays["fields"]
        action = fields["action"]
        s = cls.__new__(cls)
        s.num_steps, s.num_envs = action.shape
        s.device = torch.device("cpu")
        for k, v in fields.items():
            setattr(s, k, map_obs(torch.from_numpy, v))
        s.extras = {k: torch.from_numpy(v) for k, v in arrays["extras"].items()}
        s.next_first = torch.from_numpy(arrays["next_first"])
        s.init_state = None if arrays["init_state"] is None else tuple(torch.from_numpy(x) for x in arrays["init_state"])
        return s


def replay_inputs(batch: dict, agent=None) -> dict:
    """The keyword arguments that make an agent's forward pass on a stored minibatch replay the
    acting pass: the dropout masks it drew then (src/models/nav_agent.py), when there are any, and
    for an `agent` whose critic reads them (the oracle critic) the steps' scenes and episode steps."""
    out = {k: batch[k] for k in RolloutStorage.REPLAYED if k in batch}
    if getattr(agent, "reads_scene", False):
        out["scene"] = tuple(batch[k] for k in RolloutStorage.SCENE_KEYS)
    return out
