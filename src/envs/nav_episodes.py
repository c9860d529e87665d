"""The fixed val and test episodes of visual navigation, as SAVN's `test_val_split/<room>_<split>.pkl`.

allenai/savn's `main_eval.py` evaluates every checkpoint and method on the same episodes: 250 per
room type and split, each a scene, a start state and a target, read in order by its
`TestValEpisode`. Here they are drawn once per room type and split from the scene data, the way
training episodes are drawn (`SceneSet.draw`: a scene uniformly among the split's scenes of the
room type, the target class by instances, a start at horizon 0), from a seeded generator
(env.navigation.episode_seed), and kept in the data dir as
`episodes/<room_type>_<split>_<key>.json`. The key hashes everything the list depends on: the
format, the seed, the count (env.navigation.eval_episodes_per_room), the split's scene names and
their metadata (generator version and settings, or the THOR dump's), the room type's targets and
env.navigation.max_shortest_path; another setting gives another file, never a stale one. A list is
checked when it is loaded (every scene, state and target in the data, every L equal to the scene
graph's); a file that fails the check is an error naming it.

A split's list interleaves its room types (kitchen 0, living room 0, bedroom 0, bathroom 0,
kitchen 1, ...), so any prefix of it, such as a periodic evaluation's eval.num_episodes, holds
the room types in equal shares.
"""
from __future__ import annotations

import hashlib
import json
import os
import uuid
from pathlib import Path

import numpy as np

from src.envs import nav_moves as nm
from src.envs import nav_scenes as ns

FORMAT_VERSION = 1
FOLDER = "episodes"


def list_settings(nav, room_type: str, split: str, scenes) -> dict:
    """What the list of `room_type` in `split` depends on (hashed into its file name)."""
    names = [scenes.names[s] for s in scenes.scenes_of(room_type)]
    meta = {name: ns.read_metadata(ns.data_dir(nav) / name) for name in names}
    return {"format_version": FORMAT_VERSION, "room_type": room_type, "split": split,
            "seed": int(nav.episode_seed), "count": int(nav.eval_episodes_per_room),
            "scenes": [{"name": n, "source": meta[n]["source"], "generator": meta[n].get("generator"),
                        "format_version": meta[n].get("format_version")} for n in names],
            "targets": list(nav.targets.get(room_type, [])), "max_shortest_path": int(nav.max_shortest_path)}


def list_path(nav, settings: dict) -> Path:
    key = hashlib.sha1(json.dumps(settings, sort_keys=True).encode()).hexdigest()[:10]
    return ns.data_dir(nav) / FOLDER / f"{settings['room_type']}_{settings['split']}_{key}.json"


def draw_list(scenes, room_type: str, split: str, count: int, seed: int) -> list:
    """`count` episodes of `room_type` in a split's SceneSet, as dicts of names (scene, state,
    target, shortest_path), from a generator of (seed, room type, split)."""
    rng = np.random.default_rng([seed, nm.ROOM_OFFSETS[room_type], {"val": 1, "test": 2}[split]])
    pool = scenes.scenes_of(room_type)
    out = []
    for _ in range(count):
        s = int(pool[int(rng.integers(len(pool)))])
        k, g, L = scenes.draw(rng, s)
        out.append({"scene": scenes.names[s], "state": scenes.states[g], "target": scenes.classes[k],
                    "shortest_path": L})
    return out


def _write(path: Path, payload: dict) -> None:
    """Atomically (a temp file renamed into place): processes that race write the same content."""
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.parent / f".{path.name}.tmp-{uuid.uuid4().hex[:8]}"
    try:
        tmp.write_text(json.dumps(payload, indent=0))
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()


def resolve(path: Path, episodes, scenes) -> list:
    """Each episode as global ids (scene, start state, target, L), checked against the scene data."""
    index = {name: s for s, name in enumerate(scenes.names)}
    k_of = {c: k for k, c in enumerate(scenes.classes)}
    out = []
    if not isinstance(episodes, list) or not episodes:
        raise ns.NavSceneError(f"{path}: 'episodes' must be a non-empty list; delete the file to draw it again")
    for i, e in enumerate(episodes):
        try:
            s, k = index[e["scene"]], k_of[e["target"]]
            lo, hi = scenes.offsets[s], scenes.offsets[s + 1]
            g = lo + scenes.states[lo:hi].index(e["state"])
            L = int(scenes.distances[(s, k)][g - lo])
        except (KeyError, TypeError, ValueError) as exc:
            raise ns.NavSceneError(f"{path}: episode {i} ({e!r}) is not in the scene data ({type(exc).__name__}: "
                                   f"{exc}); delete the file to draw it again") from None
        if L != e.get("shortest_path"):
            raise ns.NavSceneError(f"{path}: episode {i} says shortest_path={e.get('shortest_path')!r}, the scene "
                                   f"graph gives {L}; delete the file to draw it again")
        out.append((s, g, k, L))
    return out


def room_list(nav, room_type: str, split: str, scenes) -> list:
    """The fixed list of one room type and split, drawn and written on first use."""
    settings = list_settings(nav, room_type, split, scenes)
    path = list_path(nav, settings)
    if not path.is_file():
        _write(path, {**settings, "episodes": draw_list(scenes, room_type, split, settings["count"], settings["seed"])})
    try:
        payload = json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise ns.NavSceneError(f"{path}: not valid JSON ({exc}); delete the file to draw it again") from None
    if not isinstance(payload, dict) or {k: payload.get(k) for k in settings} != settings:
        raise ns.NavSceneError(f"{path}: its settings do not match its name; delete the file to draw it again")
    return resolve(path, payload["episodes"], scenes)


def split_episode_list(nav, split: str, scenes) -> list:
    """The split's fixed episodes, its room types interleaved (global ids, see `resolve`)."""
    per_room = [room_list(nav, rt, split, scenes) for rt in nav.room_types]
    return [lst[i] for i in range(max(map(len, per_room))) for lst in per_room if i < len(lst)]
