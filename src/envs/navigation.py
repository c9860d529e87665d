"""AI2-THOR visual navigation (paper §5; SAVN's offline setup, Wortsman et al. 2019) as a VecEnv.

An episode: a scene drawn uniformly from the split, a target class drawn uniformly from the
scene's targets (env.navigation.targets of its room type that are visible from some state), a
start state drawn uniformly from those with shortest path L >= 1 to a state seeing the target.
Observation: {"features": the state's feature map (float16 [C, H, W]), "target": the class's
word embedding (float32 [D])}. Actions (SAVN's order): MoveAhead, RotateLeft, RotateRight,
LookUp, LookDown, Done; a move the scene graph has no edge for is blocked (a collision: the state
stays, the step counts). Reward step_reward (-0.01) per step; Done while an instance of the
target class is visible is a success and pays success_reward (5) instead (SAVN's judge). Any
Done ends the episode, and so does reaching max_steps (30 train, 100 val/test); then the env
auto-resets. Episode dicts add success, shortest_path (L), target and scene to the usual keys;
length = P counts every action, the final Done included (as SAVN counts).

Splits per room type: scenes 1..train_scenes train, the next val_scenes val, the next
test_scenes test (SAVN's 1-20 / 21-25 / 26-30). level_seed = the FloorPlan number.
Stepping is numpy indexing over the split's scenes, loaded once per process (`scene_set`).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
from omegaconf import DictConfig

from src.cores import usable_cores
from src.envs import nav_scenes as ns
from src.envs.base import EnvSpec, EpisodeTracker, StepResult, VecEnv, state_repeat

ROOT = Path(__file__).resolve().parent.parent.parent
SPLITS = ("train", "val", "test")
_CACHE: dict = {}


def data_dir(nav) -> Path:
    path = Path(nav.data_dir)
    return path if path.is_absolute() else ROOT / path


def split_scenes(nav, split: str) -> list:
    """Scene folders of a split: per room type, indices 1..train, then val, then test."""
    if split not in SPLITS:
        raise ValueError(f"split={split!r}: choose one of {', '.join(SPLITS)}")
    lo = {"train": 0, "val": nav.train_scenes, "test": nav.train_scenes + nav.val_scenes}[split]
    n = {"train": nav.train_scenes, "val": nav.val_scenes, "test": nav.test_scenes}[split]
    root = data_dir(nav)
    return [root / ns.scene_name(rt, i) for rt in nav.room_types for i in range(lo + 1, lo + n + 1)]


def prepare(nav) -> Path:
    """The data dir, generated first if env.navigation.generate and scenes are missing."""
    import sys

    from src.envs.nav_generator import ensure_scenes

    def progress(done, total):
        if done == 0:
            print(f"generating {total} synthetic navigation scenes into {data_dir(nav)} (once)", file=sys.stderr)

    ensure_scenes(nav, data_dir(nav), workers=min(4, usable_cores()), progress=progress)
    return data_dir(nav)


def spec(cfg) -> EnvSpec:
    return navigation_spec(cfg.env.navigation)


def navigation_spec(nav) -> EnvSpec:
    """Shapes from the data (generating it first if needed), without loading any features."""
    root = prepare(nav)
    folders = [f for split in SPLITS for f in split_scenes(nav, split)]
    shapes = {f.name: ns.read_metadata(f)["feature_shape"] for f in folders}
    shape = shapes[folders[0].name]
    odd = [name for name, s in shapes.items() if s != shape]
    if odd:
        raise ns.NavSceneError(f"{root / odd[0]}: feature_shape {shapes[odd[0]]}, but {folders[0].name} has "
                               f"{shape}; every scene of a data dir needs the same shape")
    emb = ns.load_embeddings(root / ns.EMBEDDINGS_FILE)
    if not emb:
        raise ns.NavSceneError(f"{root / ns.EMBEDDINGS_FILE}: holds no embeddings")
    dim = next(iter(emb.values())).shape[0]
    return EnvSpec(num_actions=len(ns.ACTIONS),
                   obs_shape={"features": tuple(shape), "target": (int(dim),)},
                   obs_dtype={"features": "float16", "target": "float32"}, supports_cloning=True,
                   episode_fields=("success",))


@dataclass
class SceneSet:
    """Scenes concatenated: global state ids, their features and moves, targets per scene."""
    names: list
    numbers: np.ndarray        # [S] FloorPlan numbers
    offsets: np.ndarray        # [S + 1] first global state id of each scene
    features: np.ndarray       # [N, C, H, W] float16
    transitions: np.ndarray    # [N, A] global next state ids
    classes: list              # target classes over the set; index k
    visible: np.ndarray        # [N, K] bool: an instance of class k is visible from the state
    embeddings: np.ndarray     # [K, D] float32
    targets: list              # per scene: class indices k usable as targets
    starts: dict               # (scene, k) -> (global start state ids, their shortest paths L)

    @classmethod
    def build(cls, scenes: list, embeddings_path, targets: dict, max_shortest_path: int = 0) -> "SceneSet":
        per_scene, classes = [], set()
        for sc in scenes:
            if sc.features.shape[1:] != scenes[0].features.shape[1:]:
                raise ns.NavSceneError(f"{sc.name}: features {sc.features.shape[1:]}, but {scenes[0].name} has "
                                       f"{scenes[0].features.shape[1:]}; all scenes need the same shape")
            usable = [c for c in targets.get(sc.room_type, []) if c in sc.visible]
            if not usable:
                raise ns.NavSceneError(f"{sc.name}: none of the target classes {list(targets.get(sc.room_type, []))} "
                                       f"of room type {sc.room_type} is visible from any state")
            per_scene.append(usable)
            classes.update(usable)
        classes = sorted(classes)
        emb = ns.load_embeddings(embeddings_path, classes)
        k_of = {c: k for k, c in enumerate(classes)}
        sizes = [len(sc.states) for sc in scenes]
        offsets = np.concatenate([[0], np.cumsum(sizes)]).astype(np.int64)
        visible = np.zeros((offsets[-1], len(classes)), dtype=bool)
        starts, scene_targets = {}, []
        for s, (sc, usable) in enumerate(zip(scenes, per_scene)):
            ok = []
            for c in usable:
                visible[offsets[s] + sc.visible[c], k_of[c]] = True
                dist = sc.distances(c)
                idx = np.flatnonzero((dist >= 1) & ((dist <= max_shortest_path) if max_shortest_path else True))
                if len(idx):
                    starts[(s, k_of[c])] = (offsets[s] + idx, dist[idx])
                    ok.append(k_of[c])
            if not ok:
                limit = f" and L <= {max_shortest_path} (env.navigation.max_shortest_path)" if max_shortest_path else ""
                raise ns.NavSceneError(f"{sc.name}: no start state with L >= 1{limit} for any of its targets")
            scene_targets.append(ok)
        return cls([sc.name for sc in scenes], np.array([sc.number for sc in scenes], dtype=np.int64), offsets,
                   np.concatenate([sc.features for sc in scenes]),
                   np.concatenate([sc.transitions + o for sc, o in zip(scenes, offsets)]),
                   classes, visible, np.stack([emb[c] for c in classes]), scene_targets, starts)


def scene_set(folders: list, embeddings_path, targets: dict, max_shortest_path: int = 0) -> SceneSet:
    """Load (once per process: cached by folder list, targets, start limit and file times) a split's scenes."""
    folders = [Path(f) for f in folders]
    stamp = tuple((str(f), (f / "metadata.json").stat().st_mtime_ns if (f / "metadata.json").exists() else 0)
                  for f in folders)
    key = (stamp, str(embeddings_path), tuple(sorted((k, tuple(v)) for k, v in targets.items())), max_shortest_path)
    if key not in _CACHE:
        if len(_CACHE) >= 4:
            _CACHE.pop(next(iter(_CACHE)))
        _CACHE[key] = SceneSet.build([ns.load_scene(f) for f in folders], embeddings_path, targets, max_shortest_path)
    return _CACHE[key]


class NavigationVecEnv(VecEnv):
    """`num_envs` navigation episodes over a SceneSet, stepped together in numpy."""

    def __init__(self, scenes: SceneSet, num_envs: int, max_steps: int = 30, step_reward: float = -0.01,
                 success_reward: float = 5.0, seed: int = 0):
        self.set, self.num_envs, self.max_steps = scenes, int(num_envs), int(max_steps)
        self.step_reward, self.success_reward = float(step_reward), float(success_reward)
        self.spec = EnvSpec(num_actions=len(ns.ACTIONS),
                            obs_shape={"features": scenes.features.shape[1:], "target": scenes.embeddings.shape[1:]},
                            obs_dtype={"features": "float16", "target": "float32"}, supports_cloning=True,
                            episode_fields=("success",))
        self.rng = np.random.default_rng(seed)
        self._tracker = EpisodeTracker(self.num_envs)
        B = self.num_envs
        self.state = np.zeros(B, dtype=np.int64)
        self.scene = np.zeros(B, dtype=np.int64)
        self.target = np.zeros(B, dtype=np.int64)
        self.shortest = np.zeros(B, dtype=np.int64)
        self.t = np.zeros(B, dtype=np.int64)
        self.first = np.ones(B, dtype=bool)
        for i in range(B):
            self._reset(i)

    @classmethod
    def from_config(cls, cfg: DictConfig, split: str, num_envs: int, seed: int):
        nav = cfg.env.navigation
        root = prepare(nav)
        scenes = scene_set(split_scenes(nav, split), root / ns.EMBEDDINGS_FILE,
                           {k: list(v) for k, v in nav.targets.items()}, nav.max_shortest_path)
        return cls(scenes, num_envs, nav.train_max_steps if split == "train" else nav.eval_max_steps,
                   nav.step_reward, nav.success_reward, seed=seed)

    # ---- episodes --------------------------------------------------------------------------
    def _reset(self, i: int) -> None:
        s = int(self.rng.integers(len(self.set.names)))
        k = self.set.targets[s][int(self.rng.integers(len(self.set.targets[s])))]
        states, dist = self.set.starts[(s, k)]
        j = int(self.rng.integers(len(states)))
        self.scene[i], self.target[i], self.state[i], self.shortest[i], self.t[i] = s, k, states[j], dist[j], 0

    def _obs(self) -> dict:
        return {"features": self.set.features[self.state], "target": self.set.embeddings[self.target]}

    def observe(self) -> StepResult:
        return StepResult(self._obs(), np.zeros(self.num_envs, np.float32), self.first.copy(),
                          self.set.numbers[self.scene])

    def step(self, actions: np.ndarray) -> StepResult:
        a = np.asarray(actions, dtype=np.int64)
        if a.shape != (self.num_envs,) or a.min() < 0 or a.max() >= len(ns.ACTIONS):
            raise ValueError(f"actions must be {self.num_envs} ints in [0, {len(ns.ACTIONS)}), got {a!r}")
        done_action = a == ns.DONE
        success = done_action & self.set.visible[self.state, self.target]
        self.state = self.set.transitions[self.state, a]
        self.t += 1
        reward = np.where(success, self.success_reward, self.step_reward).astype(np.float32)
        done = done_action | (self.t >= self.max_steps)
        played_scene, played_target, played_L = self.scene.copy(), self.target.copy(), self.shortest.copy()
        episodes = self._tracker.update(reward, done, self.set.numbers[played_scene])
        for e in episodes:
            i = e["env"]
            e.update(success=bool(success[i]), shortest_path=int(played_L[i]),
                     target=self.set.classes[played_target[i]], scene=self.set.names[played_scene[i]])
            self._reset(i)
        self.first = done
        return StepResult(self._obs(), reward, done.copy(), self.set.numbers[self.scene], episodes)

    # ---- state cloning: snapshots for Monte Carlo true values (src/diagnostics/true_values.py) --
    def get_state(self) -> dict:
        """Every env's position, episode and counters, its observation, and the RNG."""
        return {"state": self.state.copy(), "scene": self.scene.copy(), "target": self.target.copy(),
                "shortest": self.shortest.copy(), "t": self.t.copy(), "first": self.first.copy(),
                "episode_return": self._tracker.returns.copy(), "episode_length": self._tracker.lengths.copy(),
                "obs": {k: v.copy() for k, v in self._obs().items()}, "rng": self.rng.bit_generator.state}

    def set_state(self, state: dict) -> None:
        """Load a snapshot batch of this env's size (the observation follows from the state; the
        RNG is restored when the snapshot has one)."""
        if len(state["state"]) != self.num_envs:
            raise ValueError(f"state has {len(state['state'])} envs, this env {self.num_envs}")
        for k in ("state", "scene", "target", "shortest", "t", "first"):
            setattr(self, k, np.array(state[k], copy=True))
        self._tracker.returns[:], self._tracker.lengths[:] = state["episode_return"], state["episode_length"]
        if "rng" in state:
            self.rng.bit_generator.state = state["rng"]

    def set_state_tiled(self, state: dict, repeats: int) -> None:
        """Each snapshot repeated `repeats` times (env-major), for Monte Carlo rollouts."""
        self.set_state(state_repeat(state, repeats))
