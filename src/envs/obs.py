"""Observations are a tensor (Procgen, multiscene: uint8 frames) or a dict of tensors (navigation:
{"features", "target"}); these helpers treat both alike, so the rollout path has one code path."""
from __future__ import annotations

from typing import Callable, Union

import numpy as np
import torch

Obs = Union[torch.Tensor, dict]


def map_obs(fn: Callable, obs):
    """fn applied to the tensor, or to every value of the dict (same keys)."""
    if isinstance(obs, dict):
        return {k: fn(v) for k, v in obs.items()}
    return fn(obs)


def obs_from_numpy(obs) -> Obs:
    """An env's numpy observation (array or dict of arrays) as tensors sharing its memory."""
    return map_obs(torch.from_numpy, obs)


def obs_batch_size(obs) -> int:
    first = next(iter(obs.values())) if isinstance(obs, dict) else obs
    return first.shape[0]


def allocate_obs(leading: tuple, shape, dtype="uint8") -> Obs:
    """Zeros of shape (*leading, *shape); `shape`/`dtype` a tuple/str, or dicts name -> tuple/str."""
    if isinstance(shape, dict):
        dtypes = dtype if isinstance(dtype, dict) else {k: dtype for k in shape}
        return {k: allocate_obs(leading, s, dtypes[k]) for k, s in shape.items()}
    return torch.zeros((*leading, *shape), dtype=torch.from_numpy(np.zeros(0, dtype=np.dtype(dtype))).dtype)


def assign_obs(dst, index, src) -> None:
    """dst[index] = src, key by key for dicts (in place: dst is preallocated)."""
    if isinstance(dst, dict):
        for k, v in dst.items():
            v[index] = src[k]
    else:
        dst[index] = src
