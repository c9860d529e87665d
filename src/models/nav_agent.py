"""SAVN's non-adaptive A3C navigation model (Wortsman et al. 2019), with the paper's three critics.

Per step (Fig. 3 critics on top, paper §5):
    features [C, H, W] (ResNet-18 map) -> 1x1 conv C->64, ReLU            (image embedding)
    target word embedding [D]          -> FC D->64, ReLU, tiled to H x W   (what to find)
    previous action distribution [6]   -> FC 6->10, ReLU, tiled to H x W
    concat (138 channels) -> 1x1 conv ->64, ReLU -> flatten (64 H W) -> LSTM cell (512)
    -> actor FC(512->6) and a critic from src.models.critics (baseline | dynamic | control).
The previous action distribution is softmax(logits) of the step before, zero at an episode's
first step, where the LSTM state is reset too (SAVN resets both at each episode start). It is
part of the recurrent state, (h, c, prev_probs), each [1, B, ...] like nn.LSTM's states, so the
rollout storage can keep and slice it as any other state. Gradients flow through prev_probs
within a sequence, as in SAVN's A3C (which detaches it only between updates).
Not used here: SAVN's dropout after both convs: this A2C recomputes the rollout's
forward pass for the gradient, and dropout would make the two passes disagree.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from src.models.critics import make_critic
from src.models.stepwise_lstm import StepwiseLSTM


class NavigationAgent(nn.Module):
    def __init__(self, num_actions: int = 6, feature_shape=(512, 7, 7), target_dim: int = 300,
                 critic: str = "baseline", num_basis: int = 6, hidden_size: int = 512):
        super().__init__()
        C, H, W = feature_shape
        self.num_actions, self.hidden_size, self.grid = num_actions, hidden_size, (H, W)
        self.image = nn.Conv2d(C, 64, 1)
        self.target = nn.Linear(target_dim, 64)
        self.action = nn.Linear(num_actions, 10)
        self.pointwise = nn.Conv2d(64 + 64 + 10, 64, 1)
        self.lstm = nn.LSTMCell(64 * H * W, hidden_size)
        nn.init.zeros_(self.lstm.bias_ih)
        nn.init.zeros_(self.lstm.bias_hh)
        self.actor = nn.Linear(hidden_size, num_actions)
        nn.init.orthogonal_(self.actor.weight, 0.01)
        nn.init.zeros_(self.actor.bias)
        self.critic = make_critic(critic, hidden_size, num_basis)
        self.stepwise_grads = True  # StepwiseLSTM's one-matmul weight gradients (first order only)

    def initial_state(self, batch_size: int, device=None) -> tuple:
        zeros = lambda n: torch.zeros(1, batch_size, n, device=device)  # noqa: E731
        return zeros(self.hidden_size), zeros(self.hidden_size), zeros(self.num_actions)

    def _tile(self, x: torch.Tensor) -> torch.Tensor:
        return x[..., None, None].expand(*x.shape, *self.grid)

    def forward(self, obs: dict, prev_action: torch.Tensor, prev_reward: torch.Tensor,
                first: torch.Tensor, state: tuple) -> dict:
        """obs {"features": [T, B, C, H, W], "target": [T, B, D]}; first [T, B]; state (h, c, p) at t=0.

        prev_action and prev_reward are accepted for ActorCritic's signature and not used: the
        model conditions on the previous action *distribution* instead, as SAVN's does.
        """
        feats, target = obs["features"], obs["target"]
        T, B = first.shape
        with torch.autocast(device_type=feats.device.type, enabled=False):
            # The non-recurrent parts for all T x B steps at once.
            dtype = self.image.weight.dtype  # fp32 (float64 in the gradient-check tests)
            image = F.relu(self.image(feats.reshape(T * B, *feats.shape[2:]).to(dtype)))
            goal = self._tile(F.relu(self.target(target.reshape(T * B, -1).to(dtype))))
            static = torch.cat([image, goal], 1).view(T, B, 128, *self.grid)
            h, c, p = (x[0] for x in state)
            keep = 1.0 - first.to(dtype).unsqueeze(-1)
            hs, logits = [], []
            lstm = StepwiseLSTM(self.lstm, gather=self.stepwise_grads)  # weight gradients as one matmul per sequence
            for t in range(T):
                h, c, p = h * keep[t], c * keep[t], p * keep[t]
                act = self._tile(F.relu(self.action(p)))
                x = F.relu(self.pointwise(torch.cat([static[t], act], 1)))
                h, c = lstm(x.flatten(1), (h, c))
                logits.append(self.actor(h))
                p = torch.softmax(logits[-1], -1)
                hs.append(h)
            out = self.critic(torch.stack(hs))
            out["logits"] = torch.stack(logits)
        out["state"] = (h.unsqueeze(0), c.unsqueeze(0), p.unsqueeze(0))
        return out

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
