"""The rollout DataModule: it owns the training envs, the rollout storage and reward normalization.

One pass over its train dataloader is one Lightning epoch = one PPO iteration: the first
`next()` collects a fresh rollout with the LightningModule's current agent (under no_grad), then
`update_epochs` shuffled passes yield `num_minibatches` minibatches of whole env sequences.
"""
from __future__ import annotations

import time
import warnings

import lightning as L
import torch
from omegaconf import DictConfig
from torch.distributions import Categorical
from torch.utils.data import DataLoader, IterableDataset

from src.config import ConfigError, rollout_envs
from src.envs import env_spec, make_env
from src.obs import assign_obs, map_obs, obs_from_numpy
from src.returns import RewardNormalizer, gae
from src.storage import RolloutStorage

# Our iterable is consumed in the main process only (num_workers=0), so its __len__ is exact.
warnings.filterwarnings("ignore", message=r"Your `IterableDataset` has `__len__` defined")


class _RolloutIterable(IterableDataset):
    def __init__(self, dm: "RolloutDataModule"):
        self.dm = dm

    def __len__(self) -> int:
        return self.dm.cfg.algo.update_epochs * self.dm.cfg.algo.num_minibatches

    def __iter__(self):
        dm = self.dm
        with dm.trainer.profiler.profile("rollout"):  # the phase a failed DDP collective names
            dm.collect(dm.trainer.lightning_module.agent)
        for _ in range(dm.cfg.algo.update_epochs):
            perm = torch.randperm(dm.storage.num_envs)
            for env_idx in perm.chunk(dm.cfg.algo.num_minibatches):
                yield dm.storage.minibatch(env_idx)


class RolloutDataModule(L.LightningDataModule):
    def __init__(self, cfg: DictConfig):
        super().__init__()
        self.cfg = cfg
        self.spec = env_spec(cfg)
        self.env = None
        self.storage = None
        self.last_rollout: dict = {}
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
        state = self._initial_state(B)  # the agent's own tuple: (h, c), (h, c, prev_probs) or None
        self.storage = RolloutStorage(cfg.algo.num_steps, B, self.spec.obs_shape, obs_dtype=self.spec.obs_dtype,
                                      initial_state=state)
        self.normalizer = RewardNormalizer(self.env.num_envs, cfg.algo.gamma) if cfg.algo.norm_reward else None
        first = self.env.observe()
        self.carry = {"obs": obs_from_numpy(first.obs), "first": torch.from_numpy(first.first),
                      "level_seed": torch.from_numpy(first.level_seed),
                      "prev_action": torch.zeros(B, dtype=torch.long), "prev_reward": torch.zeros(B),
                      "state": state}
        if self._pending_state is not None:
            self._restore(self._pending_state)

    def _initial_state(self, B: int):
        """The agent's own initial recurrent state for B envs, on the CPU (None: feed-forward);
        without a trainer (no module to ask) an LSTM's zero (h, c) from the model config."""
        module = self.trainer.lightning_module if self.trainer is not None else None
        if module is not None and hasattr(module, "agent"):
            state = module.agent.initial_state(B)
            return None if state is None else tuple(x.detach().float().cpu() for x in state)
        hidden = self.cfg.model.hidden_size if self.cfg.model.recurrent else None
        return None if hidden is None else (torch.zeros(1, B, hidden), torch.zeros(1, B, hidden))

    def teardown(self, stage: str = "fit") -> None:
        if self.env is not None:
            self.env.close()
            self.env = None

    def train_dataloader(self) -> DataLoader:
        return DataLoader(_RolloutIterable(self), batch_size=None, num_workers=0)

    # ---- rollout ---------------------------------------------------------------------------
    @torch.no_grad()
    def collect(self, agent) -> dict:
        """Fill the storage with `num_steps` steps of every env, then compute GAE."""
        cfg, s, c = self.cfg, self.storage, self.carry
        device = next(agent.parameters()).device
        context = self.trainer.precision_plugin.forward_context() if self.trainer is not None \
            else torch.autocast("cpu", enabled=False)
        start = time.perf_counter()
        env_seconds = 0.0
        episodes = []
        if s.init_state is not None:
            s.init_state = tuple(x.clone() for x in c["state"])
        state = None if c["state"] is None else tuple(x.to(device) for x in c["state"])
        with context:
            for t in range(s.num_steps):
                self._check_stop()
                assign_obs(s.obs, t, c["obs"])
                s.first[t], s.level_seed[t] = c["first"], c["level_seed"]
                s.prev_action[t], s.prev_reward[t] = c["prev_action"], c["prev_reward"]
                out = agent(*self._step_inputs(c, device), state)
                state = out["state"]
                dist = Categorical(logits=out["logits"][0].float())
                action = dist.sample()
                s.action[t] = action.cpu()
                s.logprob[t] = dist.log_prob(action).cpu()
                s.value[t] = out["value"][0].float().cpu()
                s.store_extra("logits", t, out["logits"][0].float().cpu())  # pi_old, for KL(old || new)
                for name in ("alpha", "mu"):
                    if name in out:
                        s.store_extra(name, t, out[name][0].float().cpu())
                env_start = time.perf_counter()
                res = self.env.step(s.action[t].numpy())
                env_seconds += time.perf_counter() - env_start
                reward, first = torch.from_numpy(res.reward), torch.from_numpy(res.first)
                s.raw_reward[t] = reward
                s.reward[t] = self.normalizer(reward, first) if self.normalizer else reward
                c.update(obs=obs_from_numpy(res.obs), first=first, prev_action=s.action[t].clone(),
                         prev_reward=reward, level_seed=torch.from_numpy(res.level_seed))
                episodes.extend(res.episodes)
            # Bootstrap V(o_T); the LSTM state it produces is discarded: o_T is step 0 next time.
            next_value = agent(*self._step_inputs(c, device), state)["value"][0].float().cpu()
        if state is not None:
            c["state"] = tuple(x.float().cpu() for x in state)
        s.next_first = c["first"].clone()
        advantages, returns = gae(s.reward, s.value, s.first, next_value, s.next_first,
                                  cfg.algo.gamma, cfg.algo.gae_lambda)
        s.advantages.copy_(advantages)  # into the preallocated storage
        s.returns.copy_(returns)
        self.env_steps += s.num_steps * s.num_envs
        self.last_rollout = {"episodes": episodes, "seconds": time.perf_counter() - start,
                             "env_seconds": env_seconds, "next_value": next_value}
        return self.last_rollout

    def _check_stop(self) -> None:
        """A SIGTERM/SIGINT (see src/reliability.py) abandons the rollout at once: the partial
        rollout is discarded and the last completed update's checkpoint is the resume point."""
        if self.trainer is not None and self.trainer.received_sigterm:
            from lightning.pytorch.utilities.exceptions import SIGTERMException
            raise SIGTERMException

    @staticmethod
    def _step_inputs(c: dict, device) -> tuple:
        return (map_obs(lambda x: x.unsqueeze(0).to(device), c["obs"]), c["prev_action"].unsqueeze(0).to(device),
                c["prev_reward"].unsqueeze(0).to(device), c["first"].unsqueeze(0).to(device))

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
