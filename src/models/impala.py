"""IMPALA CNN (Espeholt et al. 2018), as used by Cobbe et al. 2019 and in the paper's Fig. 3."""
from __future__ import annotations

import torch
from torch import nn


class ResidualBlock(nn.Module):
    def __init__(self, channels: int):
        super().__init__()
        self.conv0 = nn.Conv2d(channels, channels, 3, padding=1)
        self.conv1 = nn.Conv2d(channels, channels, 3, padding=1)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        out = self.conv0(torch.relu(x))
        out = self.conv1(torch.relu(out))
        return x + out


class ConvSequence(nn.Module):
    """conv3x3 -> maxpool 3/2 -> two residual blocks."""

    def __init__(self, in_channels: int, out_channels: int):
        super().__init__()
        self.conv = nn.Conv2d(in_channels, out_channels, 3, padding=1)
        self.pool = nn.MaxPool2d(3, stride=2, padding=1)
        self.res0 = ResidualBlock(out_channels)
        self.res1 = ResidualBlock(out_channels)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.res1(self.res0(self.pool(self.conv(x))))


class ImpalaCNN(nn.Module):
    """uint8 NHWC frames -> 256 features: three ConvSequences, ReLU, FC 256, ReLU."""

    def __init__(self, obs_shape=(64, 64, 3), channels=(16, 32, 32), out_features: int = 256):
        super().__init__()
        h, w, c = obs_shape
        self.obs_shape = tuple(obs_shape)  # (H, W, C) uint8 frames
        stages = []
        for out_c in channels:
            stages.append(ConvSequence(c, out_c))
            c, h, w = out_c, (h + 1) // 2, (w + 1) // 2
        self.stages = nn.Sequential(*stages)
        self.fc = nn.Linear(c * h * w, out_features)
        self.out_features = out_features

    def forward(self, obs: torch.Tensor) -> torch.Tensor:
        # NHWC uint8 -> NCHW float in [0, 1]; the permuted view already has channels_last strides.
        x = obs.permute(0, 3, 1, 2).float() / 255.0
        x = x.contiguous(memory_format=torch.channels_last if self._channels_last else torch.contiguous_format)
        x = self.stages(x)
        x = torch.relu(torch.flatten(x, 1))
        return torch.relu(self.fc(x))

    _channels_last = False

    def compile(self, *args, **kwargs) -> None:
        """torch.compile in place (state_dict keys unchanged), with the frame batch marked dynamic:
        one graph serves the rollout's, the minibatch's and evaluation's batch sizes. Unmarked,
        the 64 frames of a rollout step would be duck-sized with the 64-pixel image (one graph with
        batch == height), and the next batch size would compile again."""
        super().compile(*args, **kwargs)
        compiled = self._compiled_call_impl

        def call(obs, *rest, **kw):
            torch._dynamo.maybe_mark_dynamic(obs, 0)
            return compiled(obs, *rest, **kw)

        self._compiled_call_impl = call

    def use_channels_last(self, enabled: bool = True) -> "ImpalaCNN":
        self._channels_last = enabled
        # both ways: a benchmark's NCHW mode on an agent built channels_last gets NCHW weights back
        self.stages.to(memory_format=torch.channels_last if enabled else torch.contiguous_format)
        return self
