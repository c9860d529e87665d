"""Procgen (Cobbe et al. 2019) through its native gym3 vector API, reporting level seeds.

State cloning (`get_state` / `set_state`, gym3's callmethod): a snapshot carries each env's
level, RNG and game state, so a restored env replays bit-identically under the same actions.
It serves tools/estimate_true_values.py, and the Monte Carlo TrueValueCallback when a run asks
for it (`diagnostics.true_values=true`: costly on Procgen, so off in the Procgen configs).
"""
from __future__ import annotations

import numpy as np
from omegaconf import DictConfig, OmegaConf

from src.machine import usable_cores
from src.envs.base import EnvSpec, EpisodeTracker, StepResult, VecEnv

PROCGEN_SPEC = EnvSpec(num_actions=15, obs_shape=(64, 64, 3), supports_cloning=True)


def spec(env) -> EnvSpec:
    return PROCGEN_SPEC


def default_env_threads(local_ranks: int = 1) -> int:
    """Procgen's C++ stepping threads: the cores this process may use, shared among the DDP ranks
    of this machine (Procgen's own default is 4, whatever the machine)."""
    return max(1, usable_cores() // max(1, local_ranks))


class ProcgenVecEnv(VecEnv):
    """`num` Procgen envs stepping in C++ threads; levels drawn from [start_level, start_level+num_levels)."""

    spec = PROCGEN_SPEC

    def __init__(self, game: str, num_envs: int, num_levels: int, start_level: int,
                 distribution_mode: str, seed: int, num_threads: int = 0, render: bool = False):
        from procgen import ProcgenGym3Env  # lazy: procgen and gym load only for a Procgen run

        self.num_envs = num_envs
        self.levels = (start_level, start_level + num_levels)
        # render: Procgen also draws each state at 512x512 (info["rgb"]) for `view`; the 64x64
        # observations and the dynamics are the same either way
        self._env = ProcgenGym3Env(num=num_envs, env_name=game, num_levels=num_levels,
                                   start_level=start_level, distribution_mode=distribution_mode,
                                   rand_seed=int(seed), num_threads=num_threads or default_env_threads(),
                                   **({"render_mode": "rgb_array"} if render else {}))
        self.rendered = render
        self._tracker = EpisodeTracker(num_envs)
        self._level = self._levels()

    @classmethod
    def of_level(cls, env, level: int, num_envs: int, seed: int) -> "ProcgenVecEnv":
        return cls(env.game, num_envs, 1, level, env.distribution_mode, seed=seed)

    @classmethod
    def from_config(cls, env: DictConfig, split: str, num_envs: int, seed: int, render: bool = False,
                    local_ranks: int = 1):
        """From the run's `env` section; `local_ranks` (the DDP ranks on this machine) share its cores."""
        if split == "train":
            start, count = env.start_level, env.num_levels
        else:
            start = env.test_start_level if env.test_start_level is not None \
                else env.start_level + env.num_levels
            count = env.test_num_levels
        return cls(env.game, num_envs, count, start, env.distribution_mode, seed=seed,
                   num_threads=OmegaConf.select(env, "num_threads", default=0) or default_env_threads(local_ranks),
                   render=render)

    def _levels(self) -> np.ndarray:
        return np.fromiter((i["level_seed"] for i in self._env.get_info()), np.int64, self.num_envs)

    def observe(self) -> StepResult:
        reward, obs, first = self._env.observe()
        return StepResult(obs["rgb"], reward.astype(np.float32), first.astype(bool), self._level.copy())

    def step(self, actions: np.ndarray) -> StepResult:
        played = self._level
        self._env.act(np.asarray(actions, dtype=np.int32))
        reward, obs, first = self._env.observe()
        self._level = self._levels()
        episodes = self._tracker.update(reward, first, played)
        return StepResult(obs["rgb"], reward.astype(np.float32), first.astype(bool),
                          self._level.copy(), episodes)

    def view(self, i: int) -> dict:
        """What a picture of env i's current state is drawn from: its frame, Procgen's 512x512 render
        when the env was built with `render`, else the 64x64 observation."""
        frame = self._env.get_info()[i]["rgb"] if self.rendered else self._env.observe()[1]["rgb"][i]
        return {"frame": np.asarray(frame), "level_seed": int(self._level[i])}

    # ---- state cloning ---------------------------------------------------------------------
    def get_state(self) -> dict:
        """Every env's snapshot: the serialized game ("game", object array of bytes), the current
        observation ("obs": gym3 does not re-render on restore), "first" and "level_seed"."""
        _, obs, first = self._env.observe()
        game = np.empty(self.num_envs, dtype=object)
        game[:] = self._env.callmethod("get_state")
        return {"game": game, "obs": obs["rgb"].copy(), "first": first.astype(bool),
                "level_seed": self._level.copy()}

    def set_state(self, state: dict) -> None:
        """Load a snapshot batch of this env's size (each env takes the snapshot's level, whatever
        this env's level range); the episode counters restart."""
        if len(state["game"]) != self.num_envs:
            raise ValueError(f"state has {len(state['game'])} envs, this env {self.num_envs}")
        self._env.callmethod("set_state", [bytes(b) for b in state["game"]])
        self._level = self._levels()
        self._tracker = EpisodeTracker(self.num_envs)

    def set_state_tiled(self, state: dict, repeats: int) -> None:
        """Each snapshot repeated `repeats` times (env-major), for Monte Carlo rollouts."""
        self.set_state({"game": np.repeat(state["game"], repeats)})
