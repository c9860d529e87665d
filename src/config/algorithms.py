"""The one table of algorithm facts: what each algo.name is (`AlgoSpec`, as the env registry's
EnvSpec is for env families). Config checks, the model builder, the run's wiring and the memory
preflight ask a spec; no other file compares an algorithm's name. The modules themselves are built
by src.algos.build_module (imported only then)."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class AlgoSpec:
    module: str               # "package.module:Class", imported only when built (config checks import this file)
    env_batch: str            # the setting that sizes a rollout's env batch (src/config/schema.py rollout_envs)
    asynchronous: bool        # Hogwild worker processes (src/algos/worker_pool.py): each clips its own gradients,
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
