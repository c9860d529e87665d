"""The three critic heads of the paper's Fig. 3, side by side.

Each maps the 256-d LSTM output h_t (which summarises s_t and tau^{t-}) to V_hat(s_t) and
returns a dict with at least "value"; the dynamic critic also returns "alpha" and "mu". Beyond the
paper, the oracle critic is Eq. 8-9 with the true alpha*: what a perfectly trained alpha would give.
What each head is: src/config/critics.py.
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

    reads_scene = False  # True: forward also takes each step's scene (the oracle critic)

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

    reads_scene = False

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

    reads_scene = False

    def __init__(self, in_features: int = 256, num_basis: int = 6):
        super().__init__()
        self.hidden = _init(nn.Linear(in_features, 2 * num_basis), 2 ** 0.5)
        self.out = _init(nn.Linear(2 * num_basis, 1), 1.0)

    def forward(self, h: torch.Tensor) -> dict:
        return {"value": self.out(torch.relu(self.hidden(h))).squeeze(-1)}


class OracleCritic(nn.Module):
    """Beyond the paper: Eq. 8-9 with alpha* in place of the learned alpha. mu = FC(h) as in the
    dynamic critic (learned); alpha* = one-hot of the true cluster of the step's scene, k(M) =
    M mod N_b (the multi-scene benchmark's design). `cue_step`: alpha* is uniform before the episode
    step at which the cue is first shown (None: never shown, uniform throughout), the true one-hot
    from then on; `cue_step=0` gives alpha* from t = 0. It reads each step's scene and episode step
    (`scene`: (level_seed, episode_step), each [...] like h's leading dims)."""

    reads_scene = True

    def __init__(self, in_features: int = 256, num_basis: int = 3, cue_step: int | None = 0):
        super().__init__()
        self.mu = _init(nn.Linear(in_features, num_basis), 1.0)
        self.num_basis, self.cue_step = num_basis, cue_step

    def oracle_alpha(self, level_seed: torch.Tensor, episode_step: torch.Tensor) -> torch.Tensor:
        """alpha* [..., N_b] of steps in scenes `level_seed` at episode steps `episode_step`."""
        onehot = nn.functional.one_hot(level_seed.long() % self.num_basis, self.num_basis).float()
        known = (episode_step >= self.cue_step) if self.cue_step is not None else torch.zeros_like(episode_step, dtype=torch.bool)
        return torch.where(known.unsqueeze(-1), onehot, torch.full_like(onehot, 1.0 / self.num_basis))

    def forward(self, h: torch.Tensor, scene: tuple | None = None) -> dict:
        if scene is None:
            raise ValueError("the oracle critic reads each step's scene and episode step: pass scene=(level_seed, episode_step)")
        alpha = self.oracle_alpha(*(x.to(h.device) for x in scene))
        mu = self.mu(h)
        return {"value": (alpha * mu).sum(-1), "alpha": alpha, "mu": mu}


def make_critic(kind: str, in_features: int, num_basis: int, cue_step: int | None = 0,
                **dynamic_options) -> nn.Module:
    """The critic head `kind` (src/config/critics.py); `dynamic_options` (alpha_init_gain,
    mu_bias_spread, alpha_temperature) go to the dynamic critic, `cue_step` to oracle_after_cue."""
    if kind == "baseline":
        return BaselineCritic(in_features)
    if kind == "dynamic":
        return DynamicCritic(in_features, num_basis, **dynamic_options)
    if kind == "control":
        return ControlCritic(in_features, num_basis)
    if kind == "oracle":
        return OracleCritic(in_features, num_basis, cue_step=0)
    if kind == "oracle_after_cue":
        return OracleCritic(in_features, num_basis, cue_step=cue_step)
    raise ValueError(f"model.critic={kind!r}: choose baseline, dynamic, control, oracle or oracle_after_cue")
