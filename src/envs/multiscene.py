"""A CPU-cheap multi-MDP benchmark with known, clustered scene-specific values (paper §3.1, Eq. 5).

One task, many scenes M. The agent starts in the centre of a 5x5 grid and acts for `horizon`
steps (up, down, left, right; walls clip). Scene M belongs to cluster k(M) = M mod K, which fixes
  * its goal cell g_k (one of 8 cells two steps from the centre): +goal_reward per step on it;
  * its background reward b_M = cluster_gap * (k - (K-1)/2) + cluster_std * z_M, paid every
    step whatever the agent does (z_M ~ N(0, 1) clipped to [-2, 2], fixed per scene).
So V(s, M) = b_M * sum_t gamma^t + (goal part): clusters of values by design, with spread inside
each. Observation (16x16x3 uint8, + Gaussian noise of std obs_noise*255): the agent, the K
candidate goal cells (all drawn alike), a time bar, and, at t=0 only, a cue naming the cluster.
After t=0 the image is a function of (position, t) alone, identical for every scene; the cue
(remembered by the LSTM) and the rewards (RL^2 inputs) identify V(s, M) from the trajectory.

Knobs (docs/multiscene.md; the defaults are the setting above): `cue` shows the cue at the start,
always, only at t = cue_delay, or never; `cue_noise` makes an episode's cue name a uniformly drawn
cluster with that probability; `reward_noise` adds zero-mean Gaussian noise to every reward (so
that one reward does not give the scene away); `goal_layout: shared` puts every cluster's goal on
one cell, so that only the background reward (the value, not the policy) depends on the scene.
None of them changes the expected reward of a (scene, cell), so `scene_values_exact` stays exact.

Train split: scenes [0, num_scenes); test split: [num_scenes, num_scenes + test_num_scenes),
same cluster structure (fixed by `design_seed`, not by the run seed). `level_seed` is the scene.
State cloning: `get_state` / `set_state` (positions, scenes, timesteps, current obs, episode
counters, RNG);
`tile_state` repeats a batch of states for Monte Carlo rollouts (src/diagnostics/true_values.py).
"""
from __future__ import annotations

import numpy as np
from omegaconf import DictConfig

from src.envs.base import EnvSpec, EpisodeTracker, StepResult, VecEnv

GRID, IMG, CELL = 5, 16, 2
CENTER = GRID // 2
OFFSET = (IMG - GRID * CELL) // 2          # the grid occupies pixels [3, 13)
MOVES = np.array([[-1, 0], [1, 0], [0, -1], [0, 1]])   # up, down, left, right
GOAL_CELLS = CENTER + np.array([[-2, 0], [2, 0], [0, -2], [0, 2], [-1, -1], [1, 1], [-1, 1], [1, -1]])
MULTISCENE_SPEC = EnvSpec(num_actions=len(MOVES), obs_shape=(IMG, IMG, 3), supports_cloning=True)


def spec(env) -> EnvSpec:
    return MULTISCENE_SPEC
STATE_KEYS = ("pos", "scene", "t", "obs", "cue")
CUES = ("start", "always", "delayed", "none")


def scene_table(num_total: int, num_clusters: int, cluster_gap: float, cluster_std: float,
                design_seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(cluster [N], background reward [N]) of scenes 0..N-1; scene M is in cluster M mod K."""
    cluster = np.arange(num_total) % num_clusters
    z = np.clip(np.random.default_rng(design_seed).standard_normal(num_total), -2.0, 2.0)
    background = cluster_gap * (cluster - (num_clusters - 1) / 2.0) + cluster_std * z
    return cluster, background.astype(np.float64)


def goal_of(cluster: np.ndarray) -> np.ndarray:
    return GOAL_CELLS[np.asarray(cluster) % len(GOAL_CELLS)]


def tile_state(state: dict, repeats: int) -> dict:
    """Each env's state repeated `repeats` times (env-major), without the RNG."""
    return {k: np.repeat(state[k], repeats, axis=0) for k in STATE_KEYS}


def index_state(state: dict, idx) -> dict:
    return {k: state[k][idx].copy() for k in STATE_KEYS}


class MultiSceneVecEnv(VecEnv):
    """`num_envs` episodes in numpy; new episodes draw their scene uniformly from `scenes`."""

    spec = MULTISCENE_SPEC

    def __init__(self, num_envs: int, scenes: tuple[int, int], num_clusters: int = 3,
                 horizon: int = 16, obs_noise: float = 0.1, cluster_gap: float = 0.1,
                 cluster_std: float = 0.015, goal_reward: float = 0.5, design_seed: int = 0,
                 seed: int = 0, cue: str = "start", cue_delay: int = 0, cue_noise: float = 0.0,
                 reward_noise: float = 0.0, goal_layout: str = "per_cluster"):
        if cue not in CUES or goal_layout not in ("per_cluster", "shared"):
            raise ValueError(f"cue={cue!r} (one of {CUES}), goal_layout={goal_layout!r} (per_cluster, shared)")
        self.num_envs, self.scenes = num_envs, (int(scenes[0]), int(scenes[1]))
        self.num_clusters, self.horizon, self.obs_noise = num_clusters, horizon, obs_noise
        self.goal_reward = goal_reward
        self.cue_mode, self.cue_delay, self.cue_noise, self.reward_noise = cue, cue_delay, cue_noise, reward_noise
        self.goals = goal_of(np.arange(num_clusters) if goal_layout == "per_cluster" else np.zeros(num_clusters, int))
        self.cluster, self.background = scene_table(self.scenes[1], num_clusters, cluster_gap,
                                                    cluster_std, design_seed)
        self.rng = np.random.default_rng(seed)
        self._tracker = EpisodeTracker(num_envs)
        self._base = self._static_image()
        self.pos = np.full((num_envs, 2), CENTER, dtype=np.int64)
        self.t = np.zeros(num_envs, dtype=np.int64)
        self.scene = self._draw_scenes(num_envs)
        self.cue = self._draw_cues(self.scene)
        self.first = np.ones(num_envs, dtype=bool)
        self.obs = self.render(self.pos, self.t, self.scene, cue=self.cue)

    @classmethod
    def of_level(cls, env, level: int, num_envs: int, seed: int) -> "MultiSceneVecEnv":
        return cls._of_scenes(env, (level, level + 1), num_envs, seed)

    @classmethod
    def from_config(cls, env: DictConfig, split: str, num_envs: int, seed: int, render: bool = False,
                    local_ranks: int = 1):
        """From the run's `env` section. `render` changes nothing (`view` draws from the state:
        src/diagnostics/pictures.py); neither does `local_ranks` (the envs step in this process)."""
        m = env.multiscene
        lo = 0 if split == "train" else m.num_scenes
        hi = m.num_scenes if split == "train" else m.num_scenes + m.test_num_scenes
        return cls._of_scenes(env, (lo, hi), num_envs, seed)

    @classmethod
    def _of_scenes(cls, env, scenes: tuple, num_envs: int, seed: int) -> "MultiSceneVecEnv":
        """Scenes [lo, hi) with every setting of env.multiscene (the cue, noise and goal layout too)."""
        m = env.multiscene
        return cls(num_envs, scenes, m.num_clusters, m.horizon, m.obs_noise,
                   m.cluster_gap, m.cluster_std, m.goal_reward, m.design_seed, seed=seed, cue=m.cue,
                   cue_delay=m.cue_delay, cue_noise=m.cue_noise, reward_noise=m.reward_noise,
                   goal_layout=m.goal_layout)

    # ---- dynamics --------------------------------------------------------------------------
    def _draw_scenes(self, n: int) -> np.ndarray:
        return self.rng.integers(self.scenes[0], self.scenes[1], n)

    def _draw_cues(self, scenes: np.ndarray) -> np.ndarray:
        """The cluster each new episode's cue names: its own, or with probability cue_noise a
        uniformly drawn one (no draw at cue_noise 0, so the default setting's stream is unchanged)."""
        cue = self.cluster[scenes]
        if self.cue_noise > 0:
            wrong = self.rng.random(len(scenes)) < self.cue_noise
            cue = np.where(wrong, self.rng.integers(0, self.num_clusters, len(scenes)), cue)
        return cue

    def reward(self, scene: np.ndarray, pos: np.ndarray) -> np.ndarray:
        """r(s_t, a_t, s_{t+1}) of arriving at `pos` in `scene`: background + goal bonus."""
        on_goal = (pos == self.goals[self.cluster[scene]]).all(-1)
        return self.background[scene] + self.goal_reward * on_goal

    def observe(self) -> StepResult:
        return StepResult(self.obs.copy(), np.zeros(self.num_envs, np.float32), self.first.copy(),
                          self.scene.copy())

    def step(self, actions: np.ndarray) -> StepResult:
        played = self.scene.copy()
        self.pos = np.clip(self.pos + MOVES[np.asarray(actions, dtype=np.int64)], 0, GRID - 1)
        reward = self.reward(self.scene, self.pos)
        if self.reward_noise > 0:
            reward = reward + self.reward_noise * self.rng.standard_normal(len(reward))
        reward = reward.astype(np.float32)
        self.t = self.t + 1
        done = self.t >= self.horizon
        if done.any():
            self.pos[done], self.t[done] = CENTER, 0
            self.scene[done] = self._draw_scenes(int(done.sum()))
            self.cue[done] = self._draw_cues(self.scene[done])
        self.first = done
        self.obs = self.render(self.pos, self.t, self.scene, cue=self.cue)
        episodes = self._tracker.update(reward, done, played)
        return StepResult(self.obs.copy(), reward, done.copy(), self.scene.copy(), episodes)

    def view(self, i: int) -> dict:
        """What a picture of env i's current state is drawn from (src/diagnostics/pictures.py): the
        agent's cell, the step, the scene's cluster and goal, every cluster's goal cell, and the
        cluster the cue names where it is shown at this step (else None)."""
        k = int(self.cluster[self.scene[i]])
        shown = bool(self.cue_shown(self.t[i]))
        return {"pos": tuple(int(v) for v in self.pos[i]), "t": int(self.t[i]), "horizon": self.horizon,
                "level_seed": int(self.scene[i]), "cluster": k, "num_clusters": self.num_clusters,
                "goal": tuple(int(v) for v in self.goals[k]), "goals": [tuple(int(v) for v in g) for g in self.goals],
                "background": float(self.background[self.scene[i]]),
                "cue": int(self.cue[i]) if shown else None}

    # ---- observation -----------------------------------------------------------------------
    def _static_image(self) -> np.ndarray:
        img = np.zeros((IMG, IMG, 3), dtype=np.float32)
        for r, c in np.unique(self.goals, axis=0):
            img[OFFSET + CELL * r:OFFSET + CELL * (r + 1), OFFSET + CELL * c:OFFSET + CELL * (c + 1), 1] = 96
        return img

    def cue_shown(self, t: np.ndarray) -> np.ndarray:
        """Which of the steps t show the cue."""
        t = np.asarray(t)
        return {"start": t == 0, "always": np.ones(t.shape, bool), "delayed": t == self.cue_delay,
                "none": np.zeros(t.shape, bool)}[self.cue_mode]

    def render(self, pos: np.ndarray, t: np.ndarray, scene: np.ndarray, noise: bool = True,
               cue: np.ndarray | None = None) -> np.ndarray:
        """[B, 16, 16, 3] uint8; depends on the scene only through the cluster cue (`cue`: the
        cluster it names, by default the scene's own), at the steps `cue_shown` picks."""
        B = len(t)
        named = self.cluster[scene] if cue is None else np.asarray(cue)
        img = np.repeat(self._base[None], B, axis=0)
        b = np.arange(B)[:, None, None]
        rows = OFFSET + CELL * pos[:, 0, None, None] + np.arange(CELL)[None, :, None]
        cols = OFFSET + CELL * pos[:, 1, None, None] + np.arange(CELL)[None, None, :]
        img[b, rows, cols] = 255.0
        img[:, IMG - 1, :, 2] = np.where(np.arange(IMG)[None] < (IMG * t[:, None]) // self.horizon, 255.0, 0.0)
        cue = self.cue_shown(t)
        if cue.any():
            width = IMG // self.num_clusters
            k = named[cue]
            lit = (np.arange(IMG)[None] >= width * k[:, None]) & (np.arange(IMG)[None] < width * (k[:, None] + 1))
            img[np.flatnonzero(cue)[:, None], 0, np.arange(IMG)[None], 0] = np.where(lit, 255.0, 0.0)
            img[cue, 1] = img[cue, 0]
        if noise and self.obs_noise > 0:
            img += self.rng.standard_normal(img.shape, dtype=np.float32) * (255.0 * self.obs_noise)
        return np.clip(np.rint(img), 0, 255).astype(np.uint8)

    # ---- state cloning ---------------------------------------------------------------------
    def get_state(self) -> dict:
        """Copies of every env's state (pos [B,2], scene, t, obs, first, the running episode
        return and length) and the batch RNG's state."""
        state = {k: getattr(self, k).copy() for k in STATE_KEYS}
        state.update(first=self.first.copy(), episode_return=self._tracker.returns.copy(),
                     episode_length=self._tracker.lengths.copy(), rng=self.rng.bit_generator.state)
        return state

    def set_state(self, state: dict) -> None:
        """Load a state batch of this env's size; optional keys (cue, first, episode_return,
        episode_length, rng) default to the scenes' own clusters, first = (t == 0), a fresh episode
        count, this env's RNG."""
        if len(state["t"]) != self.num_envs:
            raise ValueError(f"state has {len(state['t'])} envs, this env {self.num_envs}")
        state = {"cue": self.cluster[np.asarray(state["scene"])], **state}
        for k in STATE_KEYS:
            setattr(self, k, np.array(state[k], copy=True))
        self.first = np.array(state["first"], copy=True) if "first" in state else self.t == 0
        self._tracker = EpisodeTracker(self.num_envs)
        if "episode_return" in state:
            self._tracker.returns[:] = state["episode_return"]
            self._tracker.lengths[:] = state["episode_length"]
        if "rng" in state:
            self.rng.bit_generator.state = state["rng"]

    def set_state_tiled(self, state: dict, repeats: int) -> None:
        """Each env's state repeated `repeats` times (env-major), for Monte Carlo rollouts."""
        self.set_state({**tile_state(state, repeats), "first": np.repeat(state["first"], repeats)})

    def scene_values_exact(self, scene: int, gamma: float, action_probs=None) -> np.ndarray:
        """V[t, row, col] of `scene` for a Markov policy pi(a | t, pos) by backward induction.

        action_probs: [horizon, GRID, GRID, A] (default uniform). Exact: the dynamics are
        deterministic and the rewards do not depend on the (noisy) observation.
        """
        A = len(MOVES)
        probs = np.full((self.horizon, GRID, GRID, A), 1.0 / A) if action_probs is None else action_probs
        cells = np.stack(np.meshgrid(np.arange(GRID), np.arange(GRID), indexing="ij"), -1).reshape(-1, 2)
        nxt = np.clip(cells[:, None] + MOVES[None], 0, GRID - 1)                    # [25, A, 2]
        r = self.reward(np.full(nxt.shape[:2], scene), nxt)                       # [25, A]
        V = np.zeros((self.horizon + 1, GRID, GRID))
        for t in reversed(range(self.horizon)):
            q = r + gamma * V[t + 1][nxt[..., 0], nxt[..., 1]]
            V[t] = (probs[t].reshape(-1, A) * q).sum(-1).reshape(GRID, GRID)
        return V[:-1]
