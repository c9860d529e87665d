"""The rollout DataModule: it owns the training envs, the rollout storage and reward normalization.

It collects and hands over; its learner (the algorithm's LightningModule) drives it. Before each
update the learner hands over (`hand_over`) that update's batches, a generator of its own
(src/algos/base.py); one pass over the train dataloader yields them: one Lightning epoch = one
update. The generator's first step calls `collect()` (the agent, given here at construction, acts
under no_grad for `algo.num_steps` steps of every env) and keeps the returned `Rollout`
(src/rollout/rollout.py); the rest are its minibatches. Nothing here calls back into the learner.
"""
from __future__ import annotations

import time
import warnings
from typing import Iterator

import lightning as L
import torch
from omegaconf import DictConfig
from torch.utils.data import DataLoader, IterableDataset

from src.rollout.collector import collect_segment
from src.rollout.returns import RewardNormalizer
from src.errors import ConfigError
from src.config.schema import rollout_envs
from src.envs import env_spec, make_env
from src.rollout.rollout import Rollout
from src.rollout.runner import Carry, RecurrentRunner
from src.rollout.storage import RolloutStorage
from src.runtime.progress import RunHooks

# Our iterable is consumed in the main process only (num_workers=0), so its __len__ is exact.
warnings.filterwarnings("ignore", message=r"Your `IterableDataset` has `__len__` defined")


class HandedOver(IterableDataset):
    """One update's batches, as the learner handed them to the DataModule `dm` (its `batches`),
    yielded once; a DataModule's train dataloader iterates it (num_workers=0)."""

    def __init__(self, dm):
        self.dm = dm

    def __iter__(self):
        batches, self.dm.batches = self.dm.batches, None
        if batches is None:
            raise RuntimeError(f"no batches were handed over to {type(self.dm).__name__}: the learner hands "
                               "them over (hand_over) before every update")
        yield from batches


class _Minibatches(HandedOver):
    """PPO's and A2C's: a known number per update, so Lightning counts the update's progress."""

    def __len__(self) -> int:
        return self.dm.batches_per_update


class RolloutDataModule(L.LightningDataModule):
    """`agent` acts in every rollout; `batches_per_update`: how many minibatches the learner hands
    over per update (the epoch's length, which Lightning reads once)."""

    def __init__(self, cfg: DictConfig, agent, batches_per_update: int):
        super().__init__()
        self.cfg = cfg
        self.agent = agent
        self.batches_per_update = int(batches_per_update)
        self.batches: Iterator[dict] | None = None
        self.spec = env_spec(cfg.env)
        self.env = None
        self.storage = None
        self.env_steps = 0
        self._pending_state: dict | None = None

    # ---- lifecycle -------------------------------------------------------------------------
    def setup(self, stage: str = "fit") -> None:
        if self.env is not None:
            return
        cfg = self.cfg
        rank = self.trainer.global_rank if self.trainer is not None else 0
        self.env = make_env(cfg, "train", num_envs=rollout_envs(cfg), seed_offset=rank)
        B = self.env.num_envs
        state = self.agent.initial_state(B)  # the agent's own tuple: (h, c), (h, c, prev_probs) or None
        state = None if state is None else tuple(x.detach().float().cpu() for x in state)
        self.storage = RolloutStorage(cfg.algo.num_steps, B, self.spec.obs_shape, obs_dtype=self.spec.obs_dtype,
                                      initial_state=state)
        # the running std of the discounted return, with OpenAI's VecNormalize discount (0.99 by default)
        self.normalizer = RewardNormalizer(B, cfg.algo.reward_norm_gamma) if cfg.algo.norm_reward else None
        self.runner = RecurrentRunner(self.env, self.agent, carry=Carry.start(self.env.observe(), state))
        if self._pending_state is not None:
            self._restore(self._pending_state)

    def teardown(self, stage: str = "fit") -> None:
        if self.env is not None:
            self.env.close()
            self.env = None

    def train_dataloader(self) -> DataLoader:
        return DataLoader(_Minibatches(self), batch_size=None, num_workers=0)

    # ---- rollout ---------------------------------------------------------------------------
    def hand_over(self, batches: Iterator[dict]) -> None:
        """The minibatches the next pass over the train dataloader yields (`batches_per_update` of them)."""
        self.batches = batches

    @torch.no_grad()
    def collect(self, hooks: RunHooks | None = None) -> Rollout:
        """Fill the storage with `num_steps` steps of every env with the agent, with its GAE
        (src/rollout/collector.py). The storage lives on the agent's device (moved there on the
        first rollout), so that the update's minibatches are gathered there rather than on the host
        and copied over; on a GPU the policy reads each step's observation from the storage slot it
        was copied to once. `hooks`: the run's progress and stop (default: the trainer's `rollout`
        lines; a SIGTERM/SIGINT abandons the rollout at the next env step)."""
        cfg, runner = self.cfg, self.runner
        self.storage = self.storage.to(next(self.agent.parameters()).device)
        context = self.trainer.precision_plugin.forward_context() if self.trainer is not None \
            else torch.autocast("cpu", enabled=False)
        start = time.perf_counter()
        seg = collect_segment(runner, self.storage, cfg.algo.gamma, cfg.algo.gae_lambda, normalizer=self.normalizer,
                              hooks=hooks or RunHooks.of(self.trainer, "rollout"), context=context)
        self.env_steps += seg.num_transitions
        return Rollout([seg], time.perf_counter() - start, self.env_steps)

    # ---- checkpointing ---------------------------------------------------------------------
    def state_dict(self) -> dict:
        state = {"env_steps": self.env_steps}
        if getattr(self, "normalizer", None) is not None:
            state["normalizer"] = self.normalizer.state_dict()
        return state

    def load_state_dict(self, state: dict) -> None:
        if "env_steps" not in state:
            raise ConfigError("checkpoint's datamodule state lacks 'env_steps'; it was not written by this project")
        self._pending_state = state
        if self.env is not None:
            self._restore(state)

    def _restore(self, state: dict) -> None:
        self.env_steps = int(state["env_steps"])
        if self.normalizer is not None and "normalizer" in state:
            self.normalizer.load_state_dict(state["normalizer"])
            # The running return statistics carry over; the per-env discounted returns belonged to
            # the interrupted episodes, and the envs restart from fresh episodes.
            self.normalizer.ret.zero_()
        self._pending_state = None
