"""The shared actor-critic of the paper's Fig. 3: IMPALA-CNN -> LSTM(256) -> actor FC + critic head.

The LSTM input carries the previous action (one-hot) and reward (RL^2, Duan et al. 2016), both
zeroed at an episode's first step; `recurrent=False` gives the feed-forward IMPALA-CNN baseline of
Cobbe et al. 2019. Sequences are laid out time-major, [T, B, ...].
"""
from __future__ import annotations

from typing import Optional

import torch
from torch import nn
from torch.nn import functional as F

from src.models.critics import make_critic
from src.models.impala import ImpalaCNN

State = Optional[tuple]  # (h, c), each [1, B, hidden]; None for the feed-forward agent


class ActorCritic(nn.Module):
    def __init__(self, num_actions: int, obs_shape=(64, 64, 3), critic: str = "dynamic",
                 num_basis: int = 6, recurrent: bool = True, rl2_inputs: bool = True,
                 channels=(16, 32, 32), hidden_size: int = 256, critic_options: dict | None = None):
        super().__init__()
        self.num_actions = num_actions
        self.recurrent = recurrent
        self.rl2_inputs = recurrent and rl2_inputs
        self.hidden_size = hidden_size
        self.trunk = ImpalaCNN(obs_shape, tuple(channels), hidden_size)
        if recurrent:
            extra = num_actions + 1 if self.rl2_inputs else 0
            self.lstm = nn.LSTM(hidden_size + extra, hidden_size)
            for name, p in self.lstm.named_parameters():
                if "bias" in name:
                    nn.init.zeros_(p)
                else:
                    nn.init.orthogonal_(p, 1.0)
        self.actor = nn.Linear(hidden_size, num_actions)
        nn.init.orthogonal_(self.actor.weight, 0.01)
        nn.init.zeros_(self.actor.bias)
        self.critic = make_critic(critic, hidden_size, num_basis, **(critic_options or {}))
        self.reads_scene = self.critic.reads_scene  # the oracle critic: forward needs `scene`

    def initial_state(self, batch_size: int, device=None) -> State:
        if not self.recurrent:
            return None
        zeros = torch.zeros(1, batch_size, self.hidden_size, device=device)
        return zeros, zeros.clone()

    def _memory(self, feats: torch.Tensor, prev_action: torch.Tensor, prev_reward: torch.Tensor,
                first: torch.Tensor, state: State):
        """Run the LSTM over [T, B] with resets where `first`; one cuDNN/MKL call per segment.

        A segment boundary is any t where some env starts an episode: within a segment no state is
        reset, so the result equals the step-by-step masked loop, at a fraction of the calls.
        """
        T, B = first.shape
        keep = (1.0 - first.float())
        if self.rl2_inputs:
            extra = torch.cat([F.one_hot(prev_action.long(), self.num_actions).float(),
                               prev_reward.float().unsqueeze(-1)], dim=-1)
            feats = torch.cat([feats, extra * keep.unsqueeze(-1)], dim=-1)
        # segment bounds from the host (nonzero().tolist() on a device tensor waits for the device);
        # one step (the rollout's) is one segment
        starts = [0] if T == 1 else [0] + torch.nonzero(first[1:].any(dim=1).cpu()).flatten().add(1).tolist()
        bounds = starts + [T]
        h, c = state
        outputs = []
        for a, b in zip(bounds[:-1], bounds[1:]):
            mask = keep[a].view(1, B, 1)
            out, (h, c) = self.lstm(feats[a:b], (h * mask, c * mask))
            outputs.append(out)
        return torch.cat(outputs, dim=0), (h, c)

    def forward(self, obs: torch.Tensor, prev_action: torch.Tensor, prev_reward: torch.Tensor,
                first: torch.Tensor, state: State, scene: tuple | None = None) -> dict:
        """obs [T, B, H, W, C] uint8; prev_action, prev_reward, first [T, B]; state at t=0;
        `scene`: (level_seed, episode_step), each [T, B], for a critic that reads them (oracle)."""
        T, B = obs.shape[:2]
        feats = self.trunk(obs.reshape(T * B, *obs.shape[2:])).view(T, B, -1)
        # Mixed precision covers the conv trunk only: the LSTM and the heads run in fp32 (on
        # CPU a bf16 LSTM is ~100x slower, and fp32 keeps alpha, mu and V_hat exact).
        with torch.autocast(device_type=obs.device.type, enabled=False):
            feats = feats.float()
            if self.recurrent:
                feats, state = self._memory(feats, prev_action, prev_reward, first, state)
            out = self.critic(feats, scene) if self.reads_scene else self.critic(feats)
            out["logits"] = self.actor(feats)
        out["state"] = state
        return out

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
