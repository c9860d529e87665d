"""AI2-THOR visual navigation (paper §5; SAVN's offline setup, Wortsman et al. 2019) as a VecEnv.

Training episodes, as SAVN's `BasicEpisode` draws them: each env cycles through the split's room
types in its own shuffled order (SAVN's workers' `idx`), one episode each; the scene is drawn
uniformly among that room type's scenes; the target class in proportion to its instances in the
scene (SAVN's list has one entry per object of a target class), among env.navigation.targets of
the room type; the start uniformly among the states at horizon 0 (SAVN's `randomize_state`), the
target possibly already in view (L = 0). env.navigation.max_shortest_path > 0 (a sanity setting,
not SAVN's) keeps only starts with L <= it. Val and test episodes are fixed lists instead
(src/envs/nav_episodes.py, SAVN's test_val_split/*.pkl): env i of a batch plays its share
list[i::B] in order, the same episodes for every checkpoint and every system.
Observation: {"features": the state's feature map (float16 [C, H, W]), "target": the class's
word embedding (float32 [D])}. Actions (SAVN's order): MoveAhead, RotateLeft, RotateRight,
LookUp, LookDown, Done; a move the scene graph has no edge for is blocked (a collision: the state
stays, the step counts). Reward step_reward (-0.01) per step; Done while an instance of the
target class is visible is a success and pays success_reward (5) instead (SAVN's judge). Any
Done ends the episode, and so does reaching the cap: train_max_steps (30) in training; at
evaluation eval_max_steps (100), or eval_max_steps_by_room (SAVN's savn_val.py: 200 in living
rooms). Then the env auto-resets. Episode dicts add success, shortest_path (L, in actions),
target and scene to the usual keys; length = P counts every action, the final Done included (as
SAVN counts).

Splits per room type: scenes 1..train_scenes train; the val_scenes + test_scenes after them
alternate, val first (SAVN's lists: val the odd 21, 23, ..., 29, test the even 22, ..., 30).
level_seed = the FloorPlan number. Stepping is numpy indexing over the split's scenes, loaded once
per process (`scene_set`).
"""
from __future__ import annotations

import sys
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
from omegaconf import DictConfig

from src.machine import usable_cores
from src.envs import nav_moves as nm
from src.envs import nav_scenes as ns
from src.envs.nav_episodes import split_episode_list
from src.envs.nav_generator import ensure_scenes
from src.envs.base import EnvSpec, EpisodeTracker, StepResult, VecEnv, state_repeat

SPLITS = ("train", "val", "test")
_CACHE: dict = {}


def split_indices(nav, split: str) -> list:
    """The scene indices (1-based, per room type) of a split: train 1..train_scenes; the eval
    scenes after them alternate val, test, val, ... (one split takes the rest once the other is full)."""
    if split not in SPLITS:
        raise ValueError(f"split={split!r}: choose one of {', '.join(SPLITS)}")
    if split == "train":
        return list(range(1, nav.train_scenes + 1))
    want, got, turn = {"val": nav.val_scenes, "test": nav.test_scenes}, {"val": [], "test": []}, "val"
    for i in range(nav.train_scenes + 1, nav.train_scenes + nav.val_scenes + nav.test_scenes + 1):
        if len(got[turn]) >= want[turn]:
            turn = "test" if turn == "val" else "val"
        got[turn].append(i)
        turn = "test" if turn == "val" else "val"
    return got[split]


def split_scenes(nav, split: str) -> list:
    """Scene folders of a split, room type by room type (see `split_indices`)."""
    root = ns.data_dir(nav)
    return [root / nm.scene_name(rt, i) for rt in nav.room_types for i in split_indices(nav, split)]


def prepare(nav) -> Path:
    """The data dir, generated first if env.navigation.generate and scenes are missing."""
    def progress(done, total):
        if done == 0:
            print(f"generating {total} synthetic navigation scenes into {ns.data_dir(nav)} (once)", file=sys.stderr)

    ensure_scenes(nav, ns.data_dir(nav), workers=min(4, usable_cores()), progress=progress)
    return ns.data_dir(nav)


def spec(env) -> EnvSpec:
    return navigation_spec(env.navigation)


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
    return EnvSpec(num_actions=len(nm.ACTIONS),
                   obs_shape={"features": tuple(shape), "target": (int(dim),)},
                   obs_dtype={"features": "float16", "target": "float32"}, supports_cloning=True,
                   episode_fields=("success",))


@dataclass
class SceneSet:
    """Scenes concatenated: global state ids, their features and moves, targets per scene."""
    names: list
    numbers: np.ndarray        # [S] FloorPlan numbers
    room_types: list           # [S] each scene's room type
    offsets: np.ndarray        # [S + 1] first global state id of each scene
    states: list               # [N] state strings ("x|z|rotation|horizon")
    features: np.ndarray       # [N, C, H, W] float16
    transitions: np.ndarray    # [N, A] global next state ids
    classes: list              # target classes over the set; index k
    visible: np.ndarray        # [N, K] bool: an instance of class k is visible from the state
    embeddings: np.ndarray     # [K, D] float32
    instances: list            # per scene: class index k of each instance of a usable target (SAVN's draw)
    starts: dict               # (scene, k) -> (global start state ids at horizon 0, their shortest paths L)
    distances: dict            # (scene, k) -> [states of the scene] L from each (-1: unreachable)
    objects: list = field(default_factory=list)  # per scene: k -> [n, 2] (x, z) of its instances (the map's)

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
        starts, distances, instances, objects = {}, {}, [], []
        for s, (sc, usable) in enumerate(zip(scenes, per_scene)):
            level = np.array([nm.parse_state(key)[3] == 0 for key in sc.states])
            drawn = []
            for c in usable:
                k = k_of[c]
                visible[offsets[s] + sc.visible[c], k] = True
                dist = distances[(s, k)] = sc.distances(c)
                ok = level & (dist >= 0) & ((dist <= max_shortest_path) if max_shortest_path else True)
                idx = np.flatnonzero(ok)
                if len(idx):
                    starts[(s, k)] = (offsets[s] + idx, dist[idx])
                    drawn += [k] * sum(1 for oid, where in sc.objects.items()
                                       if nm.object_class(oid) == c and len(where))
            if not drawn:
                limit = f" with L <= {max_shortest_path} (env.navigation.max_shortest_path)" if max_shortest_path else ""
                raise ns.NavSceneError(f"{sc.name}: no start state at horizon 0{limit} for any of its targets")
            instances.append(np.array(drawn, dtype=np.int64))
            objects.append({k_of[c]: np.array([[float(v) for v in oid.split("|")[1:4:2]] for oid in sc.objects
                                               if nm.object_class(oid) == c], dtype=np.float64).reshape(-1, 2)
                            for c in usable})
        return cls([sc.name for sc in scenes], np.array([sc.number for sc in scenes], dtype=np.int64),
                   [sc.room_type for sc in scenes], offsets, [key for sc in scenes for key in sc.states],
                   np.concatenate([sc.features for sc in scenes]),
                   np.concatenate([sc.transitions + o for sc, o in zip(scenes, offsets)]),
                   classes, visible, np.stack([emb[c] for c in classes]), instances, starts, distances, objects)

    def scenes_of(self, room_type: str) -> np.ndarray:
        return np.array([s for s, rt in enumerate(self.room_types) if rt == room_type], dtype=np.int64)

    def draw(self, rng: np.random.Generator, s: int) -> tuple[int, int, int]:
        """An episode in scene s as SAVN's BasicEpisode draws it: (target k by instance, a start
        state uniform among the valid ones at horizon 0, its L)."""
        k = int(self.instances[s][int(rng.integers(len(self.instances[s])))])
        states, dist = self.starts[(s, k)]
        j = int(rng.integers(len(states)))
        return k, int(states[j]), int(dist[j])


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


def episode_caps(nav, split: str, room_types: list) -> np.ndarray:
    """Each scene's episode cap: train_max_steps in training; at evaluation eval_max_steps, or the
    room type's entry of eval_max_steps_by_room (SAVN: 200 in living rooms)."""
    if split == "train":
        return np.full(len(room_types), nav.train_max_steps, dtype=np.int64)
    by_room = dict(nav.eval_max_steps_by_room)
    return np.array([by_room.get(rt, nav.eval_max_steps) for rt in room_types], dtype=np.int64)


class NavigationVecEnv(VecEnv):
    """`num_envs` navigation episodes over a SceneSet, stepped together in numpy. `episodes` (a
    list of (scene, start state, target, L), global ids) makes the env play that fixed list, env i
    its share list[i::num_envs] in order (see `assign`); without it, episodes are drawn as in
    training. `max_steps`: one cap for every scene, or an array of per-scene caps."""

    def __init__(self, scenes: SceneSet, num_envs: int, max_steps=30, step_reward: float = -0.01,
                 success_reward: float = 5.0, seed: int = 0, episodes: list | None = None):
        self.set, self.num_envs = scenes, int(num_envs)
        self.caps = np.broadcast_to(np.asarray(max_steps, dtype=np.int64), (len(scenes.names),)).copy()
        self.step_reward, self.success_reward = float(step_reward), float(success_reward)
        self.spec = EnvSpec(num_actions=len(nm.ACTIONS),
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
        types = sorted(set(scenes.room_types))
        self._by_type = [scenes.scenes_of(rt) for rt in types]
        self.type_order = np.stack([self.rng.permutation(len(types)) for _ in range(B)])  # each env's cycle
        self.episode_count = np.zeros(B, dtype=np.int64)
        self.fixed = None if episodes is None else np.asarray(episodes, dtype=np.int64).reshape(-1, 4)
        self.queues = None
        if self.fixed is not None:
            self.assign(len(self.fixed))
        else:
            for i in range(B):
                self._reset(i)

    @classmethod
    def missing_data(cls, env) -> str | None:
        """env.navigation.data_dir, where its scenes have not been written yet."""
        return None if (ns.data_dir(env.navigation) / "embeddings.hdf5").exists() else "env.navigation.data_dir"

    @classmethod
    def from_config(cls, env: DictConfig, split: str, num_envs: int, seed: int, render: bool = False,
                    local_ranks: int = 1):
        """From the run's `env` section. `render` changes nothing (`view` draws from the state:
        src/diagnostics/pictures.py); neither does `local_ranks` (the envs step in this process)."""
        nav = env.navigation
        root = prepare(nav)
        scenes = scene_set(split_scenes(nav, split), root / ns.EMBEDDINGS_FILE,
                           {k: list(v) for k, v in nav.targets.items()}, nav.max_shortest_path)
        episodes = None if split == "train" else split_episode_list(nav, split, scenes)
        return cls(scenes, num_envs, episode_caps(nav, split, scenes.room_types), nav.step_reward,
                   nav.success_reward, seed=seed, episodes=episodes)

    @property
    def max_steps(self) -> int:
        """The longest episode cap over the scenes."""
        return int(self.caps.max())

    # ---- episodes --------------------------------------------------------------------------
    def assign(self, count: int, part: int = 0, parts: int = 1) -> np.ndarray:
        """Play the first `count` episodes of the fixed list, this batch's part `part` of `parts`
        (DDP ranks) of them, env i the i-th of every num_envs; every env restarts. Returns how many
        of them each env plays (its quota: evaluation keeps each env's first quota episodes; an env
        past its quota replays its share, or the list's first episode if it has none)."""
        if self.fixed is None:
            raise ValueError("assign() needs an env built with a fixed episode list (val and test)")
        if not 0 < count <= len(self.fixed):
            raise ValueError(f"{count} episodes asked of a fixed list of {len(self.fixed)}")
        mine = np.arange(count)[part::parts]
        self.queues = [mine[i::self.num_envs] if len(mine[i::self.num_envs]) else np.zeros(1, dtype=np.int64)
                       for i in range(self.num_envs)]
        quota = np.array([len(mine[i::self.num_envs]) for i in range(self.num_envs)], dtype=np.int64)
        self.episode_count[:] = 0
        self._tracker = EpisodeTracker(self.num_envs)
        self.first[:] = True
        for i in range(self.num_envs):
            self._reset(i)
        return quota

    def _reset(self, i: int) -> None:
        n = int(self.episode_count[i])
        if self.queues is not None:
            q = self.queues[i]
            s, g, k, L = (int(v) for v in self.fixed[q[n % len(q)]])
        else:
            order = self.type_order[i]
            pool = self._by_type[int(order[n % len(order)])]
            s = int(pool[int(self.rng.integers(len(pool)))])
            k, g, L = self.set.draw(self.rng, s)
        self.episode_count[i] += 1
        self.scene[i], self.target[i], self.state[i], self.shortest[i], self.t[i] = s, k, g, L, 0

    def _obs(self) -> dict:
        return {"features": self.set.features[self.state], "target": self.set.embeddings[self.target]}

    def observe(self) -> StepResult:
        return StepResult(self._obs(), np.zeros(self.num_envs, np.float32), self.first.copy(),
                          self.set.numbers[self.scene])

    def step(self, actions: np.ndarray) -> StepResult:
        a = np.asarray(actions, dtype=np.int64)
        if a.shape != (self.num_envs,) or a.min() < 0 or a.max() >= len(nm.ACTIONS):
            raise ValueError(f"actions must be {self.num_envs} ints in [0, {len(nm.ACTIONS)}), got {a!r}")
        done_action = a == nm.DONE
        success = done_action & self.set.visible[self.state, self.target]
        self.state = self.set.transitions[self.state, a]
        self.t += 1
        reward = np.where(success, self.success_reward, self.step_reward).astype(np.float32)
        done = done_action | (self.t >= self.caps[self.scene])
        played_scene, played_target, played_L = self.scene.copy(), self.target.copy(), self.shortest.copy()
        episodes = self._tracker.update(reward, done, self.set.numbers[played_scene])
        for e in episodes:
            i = e["env"]
            e.update(success=bool(success[i]), shortest_path=int(played_L[i]),
                     target=self.set.classes[played_target[i]], scene=self.set.names[played_scene[i]])
            self._reset(i)
        self.first = done
        return StepResult(self._obs(), reward, done.copy(), self.set.numbers[self.scene], episodes)

    def view(self, i: int) -> dict:
        """What a picture of env i's current state is drawn from (src/diagnostics/pictures.py): the
        agent's (x, z), rotation and camera horizon, the scene and target, whether the target is in
        view, the episode's L, and the scene's map for this target (`layout`)."""
        x, z, rotation, horizon = nm.parse_state(self.set.states[self.state[i]])
        s, k = int(self.scene[i]), int(self.target[i])
        return {"x": x, "z": z, "rotation": rotation, "horizon": horizon, "t": int(self.t[i]),
                "level_seed": int(self.set.numbers[s]), "scene": self.set.names[s], "target": self.set.classes[k],
                "visible": bool(self.set.visible[self.state[i], k]), "shortest_path": int(self.shortest[i]),
                "cap": int(self.caps[s]), "layout": self.layout(s, k)}

    def layout(self, s: int, k: int) -> dict:
        """The map of scene s for target k, computed once: every reachable (x, z), the (x, z) from
        which some rotation and horizon sees an instance, and the instances' own (x, z)."""
        cache = self.__dict__.setdefault("_layouts", {})
        if (s, k) not in cache:
            lo, hi = self.set.offsets[s], self.set.offsets[s + 1]
            xz = np.array([nm.parse_state(key)[:2] for key in self.set.states[lo:hi]], dtype=np.float64)
            cache[(s, k)] = {"points": np.unique(xz, axis=0), "seen_from": np.unique(xz[self.set.visible[lo:hi, k]], axis=0),
                             "targets": self.set.objects[s].get(k, np.zeros((0, 2)))}
        return cache[(s, k)]

    # ---- state cloning: snapshots for Monte Carlo true values (src/diagnostics/true_values.py) --
    CLONED = ("state", "scene", "target", "shortest", "t", "first", "type_order", "episode_count")

    def get_state(self) -> dict:
        """Every env's position, episode and counters, its observation, and the RNG."""
        return {**{k: getattr(self, k).copy() for k in self.CLONED},
                "episode_return": self._tracker.returns.copy(), "episode_length": self._tracker.lengths.copy(),
                "obs": {k: v.copy() for k, v in self._obs().items()}, "rng": self.rng.bit_generator.state}

    def set_state(self, state: dict) -> None:
        """Load a snapshot batch of this env's size (the observation follows from the state; the
        RNG is restored when the snapshot has one)."""
        if len(state["state"]) != self.num_envs:
            raise ValueError(f"state has {len(state['state'])} envs, this env {self.num_envs}")
        for k in self.CLONED:
            setattr(self, k, np.array(state[k], copy=True))
        self._tracker.returns[:], self._tracker.lengths[:] = state["episode_return"], state["episode_length"]
        if "rng" in state:
            self.rng.bit_generator.state = state["rng"]

    def set_state_tiled(self, state: dict, repeats: int) -> None:
        """Each snapshot repeated `repeats` times (env-major), for Monte Carlo rollouts."""
        self.set_state(state_repeat(state, repeats))
