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

Dropout (SAVN's --dropout_rate, 0.25 in navigation_base.yaml) after the image embedding's ReLU and
after the pointwise conv's ReLU, in training mode only. The workers act without a graph and take
the loss from a replay of the segment, so a forward pass that draws its masks returns them
(out["dropout_masks"], bool [T, B, 2, 64, H, W]: the keep masks of the two layers); the rollout
storage keeps them with the step (an extra), and the replay passes them back (`dropout_masks=`),
so that it reproduces the acting pass exactly.

Initialisation as SAVN's BaseModel: `weights_init` on every Linear and Conv (Glorot uniform,
U(+-sqrt(6 / (fan_in + fan_out))), zero bias; the LSTM cell keeps PyTorch's default weights),
conv1 (the image embedding) scaled by the ReLU gain, the actor by `norm_col_init(0.01)` and the
critic by `norm_col_init(1.0)` (each output row a Gaussian vector of that norm), zero biases
there and in the LSTM. The dynamic and control critics' layers get the critic's scheme.
"""
from __future__ import annotations

import torch
from torch import nn
from torch.nn import functional as F

from src.models.critics import make_critic
from src.models.stepwise_lstm import StepwiseLSTM


def norm_col_init(weight: torch.Tensor, std: float) -> None:
    """SAVN's norm_col_init, in place: Gaussian rows, each scaled to norm `std`."""
    with torch.no_grad():
        x = torch.randn(weight.shape)
        weight.copy_(x * std / x.pow(2).sum(1, keepdim=True).sqrt())


class NavigationAgent(nn.Module):
    def __init__(self, num_actions: int = 6, feature_shape=(512, 7, 7), target_dim: int = 300,
                 critic: str = "baseline", num_basis: int = 6, hidden_size: int = 512, dropout: float = 0.0,
                 alpha_temperature: float = 1.0):
        super().__init__()
        C, H, W = feature_shape
        self.num_actions, self.hidden_size, self.grid = num_actions, hidden_size, (H, W)
        self.dropout = float(dropout)
        self.image = nn.Conv2d(C, 64, 1)
        self.target = nn.Linear(target_dim, 64)
        self.action = nn.Linear(num_actions, 10)
        self.pointwise = nn.Conv2d(64 + 64 + 10, 64, 1)
        self.lstm = nn.LSTMCell(64 * H * W, hidden_size)
        self.actor = nn.Linear(hidden_size, num_actions)
        # SAVN's initialisation below sets the critic's weights, so of the dynamic critic's open
        # choices only the temperature applies here
        self.critic = make_critic(critic, hidden_size, num_basis, alpha_temperature=alpha_temperature)
        self._savn_init()
        self.stepwise_grads = True  # StepwiseLSTM's one-matmul weight gradients (first order only)

    def _savn_init(self) -> None:
        """SAVN's BaseModel initialisation (see the module docstring)."""
        for m in self.modules():
            if isinstance(m, (nn.Linear, nn.Conv2d)):  # weights_init: Glorot uniform over fan_in + fan_out
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)
        with torch.no_grad():
            self.image.weight.mul_(nn.init.calculate_gain("relu"))
        norm_col_init(self.actor.weight, 0.01)
        for m in self.critic.modules():
            if isinstance(m, nn.Linear):
                norm_col_init(m.weight, 1.0)
        nn.init.zeros_(self.lstm.bias_ih)
        nn.init.zeros_(self.lstm.bias_hh)

    def initial_state(self, batch_size: int, device=None) -> tuple:
        zeros = lambda n: torch.zeros(1, batch_size, n, device=device)  # noqa: E731
        return zeros(self.hidden_size), zeros(self.hidden_size), zeros(self.num_actions)

    def _tile(self, x: torch.Tensor) -> torch.Tensor:
        return x[..., None, None].expand(*x.shape, *self.grid)

    def forward(self, obs: dict, prev_action: torch.Tensor, prev_reward: torch.Tensor,
                first: torch.Tensor, state: tuple, dropout_masks: torch.Tensor | None = None) -> dict:
        """obs {"features": [T, B, C, H, W], "target": [T, B, D]}; first [T, B]; state (h, c, p) at t=0.

        prev_action and prev_reward are accepted for ActorCritic's signature and not used: the
        model conditions on the previous action *distribution* instead, as SAVN's does.
        dropout_masks: the keep masks of an earlier pass to reuse (training mode); without them a
        training-mode pass draws its own and returns them as out["dropout_masks"].
        """
        feats, target = obs["features"], obs["target"]
        T, B = first.shape
        drop = self.training and self.dropout > 0
        if drop and dropout_masks is None:
            dropout_masks = torch.rand(T, B, 2, 64, *self.grid, device=feats.device) >= self.dropout
        with torch.autocast(device_type=feats.device.type, enabled=False):
            # The non-recurrent parts for all T x B steps at once.
            dtype = self.image.weight.dtype  # fp32 (float64 in the gradient-check tests)
            image = F.relu(self.image(feats.reshape(T * B, *feats.shape[2:]).to(dtype)))
            if drop:
                scale = dropout_masks.reshape(T * B, 2, 64, *self.grid).to(dtype) / (1.0 - self.dropout)
                image = image * scale[:, 0]
                scale = scale[:, 1].view(T, B, 64, *self.grid)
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
                if drop:
                    x = x * scale[t]
                h, c = lstm(x.flatten(1), (h, c))
                logits.append(self.actor(h))
                p = torch.softmax(logits[-1], -1)
                hs.append(h)
            out = self.critic(torch.stack(hs))
            out["logits"] = torch.stack(logits)
        out["state"] = (h.unsqueeze(0), c.unsqueeze(0), p.unsqueeze(0))
        if drop:
            out["dropout_masks"] = dropout_masks
        return out

    def num_parameters(self) -> int:
        return sum(p.numel() for p in self.parameters())
