"""The rollout DataModule: it owns the training envs, the rollout storage and reward normalization.

It is given its learner (the algorithm's LightningModule): the learner's agent acts, the
learner's schedule splits each rollout into minibatches, and the learner receives every rollout
as a typed `Rollout` (src/rollout/rollout.py). One pass over the train dataloader is one
Lightning epoch = one iteration: the first `next()` collects a fresh rollout with the current
agent (under no_grad), then the learner's schedule yields minibatches of whole env sequences.
"""
from __future__ import annotations

import time
import warnings

import lightning as L
import torch
from omegaconf import DictConfig
from torch.utils.data import DataLoader, IterableDataset

from src.rollout.collector import collect_segment
from src.rollout.returns import RewardNormalizer
from src.errors import ConfigError
from src.config.schema import rollout_envs
from src.envs import env_spec, make_env
from src.rollout.rollout import Rollout, Segment
from src.rollout.runner import Carry, RecurrentRunner
from src.rollout.storage import RolloutStorage
from src.runtime.progress import RunHooks

# Our iterable is consumed in the main process only (num_workers=0), so its __len__ is exact.
warnings.filterwarnings("ignore", message=r"Your `IterableDataset` has `__len__` defined")


class _RolloutIterable(IterableDataset):
    def __init__(self, dm: "RolloutDataModule"):
        self.dm = dm

    def __len__(self) -> int:
        return self.dm.learner.minibatches_per_update()

    def __iter__(self):
        dm = self.dm
        with dm.trainer.profiler.profile("rollout"):  # the phase a failed DDP collective names
            dm.learner.receive(dm.collect(dm.learner.agent))
        yield from dm.learner.minibatches(dm.storage)


class RolloutDataModule(L.LightningDataModule):
    """`learner`: anything with `agent`, `minibatches(storage)`, `minibatches_per_update()` and
    `receive(rollout)`; src.algos.base.MinibatchModule is one."""

    def __init__(self, cfg: DictConfig, learner):
        super().__init__()
        self.cfg = cfg
        self.learner = learner
        self.spec = env_spec(cfg.env)
        self.env = None
        self.storage = None
        self.rollout: Rollout | None = None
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
        state = self.learner.agent.initial_state(B)  # the agent's own tuple: (h, c), (h, c, prev_probs) or None
        state = None if state is None else tuple(x.detach().float().cpu() for x in state)
        self.storage = RolloutStorage(cfg.algo.num_steps, B, self.spec.obs_shape, obs_dtype=self.spec.obs_dtype,
                                      initial_state=state)
        # the running std of the discounted return, with OpenAI's VecNormalize discount (0.99 by default)
        self.normalizer = RewardNormalizer(B, cfg.algo.reward_norm_gamma) if cfg.algo.norm_reward else None
        self.runner = RecurrentRunner(self.env, self.learner.agent, carry=Carry.start(self.env.observe(), state))
        if self._pending_state is not None:
            self._restore(self._pending_state)

    def teardown(self, stage: str = "fit") -> None:
        if self.env is not None:
            self.env.close()
            self.env = None

    def train_dataloader(self) -> DataLoader:
        return DataLoader(_RolloutIterable(self), batch_size=None, num_workers=0)

    # ---- rollout ---------------------------------------------------------------------------
    @torch.no_grad()
    def collect(self, agent, hooks: RunHooks | None = None) -> Rollout:
        """Fill the storage with `num_steps` steps of every env with `agent`, with its GAE
        (src/rollout/collector.py). The storage lives on the agent's device (moved there on the
        first rollout), so that the update's minibatches are gathered there rather than on the host
        and copied over; on a GPU the policy reads each step's observation from the storage slot it
        was copied to once. `hooks`: the run's progress and stop (default: the trainer's `rollout`
        lines; a SIGTERM/SIGINT abandons the rollout at the next env step)."""
        cfg, runner = self.cfg, self.runner
        device = next(agent.parameters()).device
        self.storage = self.storage.to(device)
        runner.agent = agent
        context = self.trainer.precision_plugin.forward_context() if self.trainer is not None \
            else torch.autocast("cpu", enabled=False)
        start = time.perf_counter()
        seg = collect_segment(runner, self.storage, cfg.algo.gamma, cfg.algo.gae_lambda, normalizer=self.normalizer,
                              hooks=hooks or RunHooks.of(self.trainer, "rollout"), context=context)
        self.env_steps += seg.num_transitions
        self.rollout = Rollout([Segment(seg.storage, seg.next_value, torch.arange(seg.storage.num_envs))], seg.episodes,
                               time.perf_counter() - start, seg.env_seconds, self.env_steps)
        return self.rollout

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
