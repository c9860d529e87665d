"""The one table of env-family facts: what each env.name is (`FamilySpec`, as algorithms.py is for
algo.name). The env registry (src/envs/__init__.py) builds its VecEnvs from it; config checks, the
model builder, evaluation, the memory preflight, the diagnostics and tracking ask a spec; no other
file compares a family's name (tests/test_layers.py). The facts that need the env's code (one
level's env, its data on disk) are VecEnv class methods (src/envs/base.py); the VecEnv module's
`spec(env)` gives the per-config shapes (EnvSpec). Adding a family: docs/layout.md.
"""
from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

PROCGEN_EPISODE_CAP = 1000  # Procgen ends every episode at 1000 steps at the latest


@dataclass(frozen=True)
class FamilySpec:
    vec_env: str                     # "package.module:Class" of its VecEnv, imported only when an env is made
    splits: tuple                    # its env splits; evaluation reports val and test where there is a val split
    section: Optional[str]           # its own settings, env.<section> of the schema (None: env's common keys only)
    eval_episode_cap: Callable       # env -> the longest an evaluation episode can be (steps)
    impala_agent: bool = True        # the IMPALA-CNN (+ LSTM) ActorCritic with a conv trunk; else SAVN's
                                     # navigation model (features in, dropout, SAVN's critic initialisation)
    procgen_game: bool = False       # env.game is a Procgen game: its list, modes and level ranges are checked
    frames: bool = True              # observations and views are RGB frames (recorded videos; 64x64 Monte Carlo)
    success_metrics: bool = False    # episodes report success and SPL (SAVN's metrics), headline and console too
    run_name_algo: bool = False      # run names carry algo.name (the family trains with several algorithms)
    fixed_eval_episodes: Optional[Callable] = None  # env -> episodes in each fixed val/test list (SAVN's);
                                     # None: evaluation samples episodes
    designed_scenes: bool = False    # scenes in designed clusters, one designed start state each, and a state
                                     # can be set into any scene (the trained-alpha measure, all-entry true values)
    training_levels: Optional[Callable] = None      # env -> (first, end) of the numbered training levels
    true_value_horizon: Optional[Callable] = None   # env -> true-value states are drawn at steps [0, this);
                                     # None: diagnostics.true_values_max_start (episodes of no fixed length)
    oracle_alpha: Optional[Callable] = None  # env -> (number of designed clusters, the first episode step
                                     # that shows the cue, or None: never): the oracle critics' alpha*;
                                     # None: the family's scenes have no known clusters (no oracle critic)


def _multiscene_oracle(env) -> tuple:
    """The multi-scene benchmark's clusters and the step its cue first shows (src/envs/multiscene.py
    `cue_shown`: t = 0 for start and always, cue_delay for delayed, never for none)."""
    m = env.multiscene
    return m.num_clusters, {"start": 0, "always": 0, "delayed": m.cue_delay, "none": None}[m.cue]


def _navigation_cap(env) -> int:
    nav = env.navigation
    return max([nav.eval_max_steps, *dict(nav.eval_max_steps_by_room).values()])


FAMILIES = {
    "procgen": FamilySpec("src.envs.procgen:ProcgenVecEnv", ("train", "test"), None,
                          eval_episode_cap=lambda env: PROCGEN_EPISODE_CAP, procgen_game=True,
                          training_levels=lambda env: (env.start_level, env.start_level + env.num_levels)),
    "multiscene": FamilySpec("src.envs.multiscene:MultiSceneVecEnv", ("train", "test"), "multiscene",
                             eval_episode_cap=lambda env: env.multiscene.horizon, frames=False, designed_scenes=True,
                             training_levels=lambda env: (0, env.multiscene.num_scenes),
                             true_value_horizon=lambda env: env.multiscene.horizon,
                             oracle_alpha=_multiscene_oracle),
    "navigation": FamilySpec("src.envs.navigation:NavigationVecEnv", ("train", "val", "test"), "navigation",
                             eval_episode_cap=_navigation_cap, impala_agent=False, frames=False,
                             success_metrics=True, run_name_algo=True,
                             fixed_eval_episodes=lambda env: len(env.navigation.room_types) *
                             env.navigation.eval_episodes_per_room,
                             true_value_horizon=lambda env: env.navigation.train_max_steps),
}


def family_spec(cfg_or_name) -> FamilySpec:
    """The spec of a config's env.name (or of a name, or of a run's `env` section)."""
    if isinstance(cfg_or_name, str):
        name = cfg_or_name
    else:
        name = cfg_or_name.env.name if "env" in cfg_or_name else cfg_or_name.name
    if name not in FAMILIES:
        raise ValueError(f"env.name={name!r} is not a known environment family; choose one of: {', '.join(FAMILIES)}")
    return FAMILIES[name]


def reports_success(name: str) -> bool:
    """Whether the family named `name` (a config's env.name or a run's env_family tag; an unknown
    name does not) reports success and SPL rather than returns alone."""
    spec = FAMILIES.get(name)
    return spec is not None and spec.success_metrics
