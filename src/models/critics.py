"""The three critic heads of the paper's Fig. 3, side by side.

Each maps the 256-d LSTM output h_t (which summarises s_t and tau^{t-}) to V_hat(s_t) and
returns a dict with at least "value"; the dynamic critic also returns "alpha" and "mu".
"""
from __future__ import annotations

import torch
from torch import nn


def _init(layer: nn.Linear, gain: float) -> nn.Linear:
    nn.init.orthogonal_(layer.weight, gain)
    nn.init.zeros_(layer.bias)
    return layer


class BaselineCritic(nn.Module):
    """RL^2 baseline (Fig. 3a): V_hat = FC(256 -> 1)."""

    def __init__(self, in_features: int = 256):
        super().__init__()
        self.fc = _init(nn.Linear(in_features, 1), 1.0)

    def forward(self, h: torch.Tensor) -> dict:
        return {"value": self.fc(h).squeeze(-1)}


class DynamicCritic(nn.Module):
    """Dynamic value estimation (Fig. 3b, Eq. 8-9).

    alpha_i = softmax(FC(h) / T)_i = P(M_{b_i} | s_t, tau^{t-}),  mu_i = FC(h)_i = V_hat(s_t, M_{b_i}),
    V_hat(s_t, M) = sum_i alpha_i mu_i.
    The paper leaves open the alpha layer's init gain (0.01 here, so alpha starts uniform), the mu
    biases' start (all 0, or evenly spaced over [-mu_bias_spread, +mu_bias_spread]) and the
    temperature T (1).
    """

    def __init__(self, in_features: int = 256, num_basis: int = 6, alpha_init_gain: float = 0.01,
                 mu_bias_spread: float = 0.0, alpha_temperature: float = 1.0):
        super().__init__()
        self.alpha_logits = _init(nn.Linear(in_features, num_basis), alpha_init_gain)
        self.mu = _init(nn.Linear(in_features, num_basis), 1.0)
        if mu_bias_spread:
            with torch.no_grad():
                self.mu.bias.copy_(torch.linspace(-mu_bias_spread, mu_bias_spread, num_basis))
        self.temperature = float(alpha_temperature)

    def forward(self, h: torch.Tensor) -> dict:
        logits = self.alpha_logits(h)
        alpha = torch.softmax(logits if self.temperature == 1.0 else logits / self.temperature, dim=-1)
        mu = self.mu(h)
        return {"value": (alpha * mu).sum(-1), "alpha": alpha, "mu": mu}


class ControlCritic(nn.Module):
    """Parameter-matched control (Fig. 3c): FC(256 -> 2 N_b) -> ReLU -> FC(2 N_b -> 1)."""

    def __init__(self, in_features: int = 256, num_basis: int = 6):
        super().__init__()
        self.hidden = _init(nn.Linear(in_features, 2 * num_basis), 2 ** 0.5)
        self.out = _init(nn.Linear(2 * num_basis, 1), 1.0)

    def forward(self, h: torch.Tensor) -> dict:
        return {"value": self.out(torch.relu(self.hidden(h))).squeeze(-1)}


def make_critic(kind: str, in_features: int, num_basis: int, **dynamic_options) -> nn.Module:
    """The critic head `kind`; `dynamic_options` (alpha_init_gain, mu_bias_spread,
    alpha_temperature) go to the dynamic critic."""
    if kind == "baseline":
        return BaselineCritic(in_features)
    if kind == "dynamic":
        return DynamicCritic(in_features, num_basis, **dynamic_options)
    if kind == "control":
        return ControlCritic(in_features, num_basis)
    raise ValueError(f"model.critic={kind!r}: choose baseline, dynamic or control")
