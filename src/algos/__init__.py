"""The algorithms (ActorCriticModule subclasses), losses and returns; `ALGORITHMS` is the one
table of what each algo.name is (`AlgoSpec`, as the env registry's EnvSpec is for env families),
and `build_module` maps algo.name to its LightningModule (train, resume and tests use it). No other
file compares an algorithm's name: they ask its spec."""
from __future__ import annotations

from dataclasses import dataclass
from importlib import import_module

from omegaconf import DictConfig, OmegaConf


@dataclass(frozen=True)
class AlgoSpec:
    module: str               # "package.module:Class", imported only when built (config checks import this file)
    env_batch: str            # the setting that sizes a rollout's env batch (src/schema.py rollout_envs)
    asynchronous: bool        # Hogwild worker processes (src/rollout/workers.py): each clips its own gradients,
                              # no minibatches, CPU only, algo.update_steps sizes an update
    single_pass: bool = False  # each rollout is used once (algo.update_epochs must be 1)
    adapts: bool = False      # adapts within episodes (SAVN): its own model, algo.savn, its inner-step memory


ALGORITHMS = {
    "ppo": AlgoSpec("src.algos.ppo:PPOModule", "env.num_envs", asynchronous=False),
    "a2c": AlgoSpec("src.algos.a2c:A2CModule", "algo.num_workers", asynchronous=False, single_pass=True),
    "a3c": AlgoSpec("src.algos.a3c:A3CModule", "algo.num_workers", asynchronous=True),
    "savn": AlgoSpec("src.algos.savn:SAVNModule", "algo.num_workers", asynchronous=True, adapts=True),
}


def algo_spec(cfg_or_name) -> AlgoSpec:
    """The spec of a config's algo.name (or of a name)."""
    return ALGORITHMS[cfg_or_name if isinstance(cfg_or_name, str) else cfg_or_name.algo.name]


def module_class(name: str):
    path, cls = ALGORITHMS[name].module.split(":")
    return getattr(import_module(path), cls)


def build_module(cfg: DictConfig):
    """The LightningModule of cfg.algo.name (PPO; A2C, the synchronous A3C), from a validated config."""
    return module_class(cfg.algo.name)(OmegaConf.to_container(cfg, resolve=True))
