"""The fixed val/test episode lists (src/envs/nav_episodes.py, SAVN's test_val_split) and their
evaluation: drawn once, seeded and keyed by their settings, checked on load, played in order by
each eval env, every episode played out, the same episodes for any agent."""
import json

import numpy as np
import pytest
import torch

from nav_tiny import tiny_overrides, write_tiny_data_dir
from src.config import load_config
from src.envs import make_env
from src.envs import nav_moves as nm
from src.envs import nav_scenes as ns
from src.envs.nav_episodes import FOLDER
from src.rollout.evaluation import split_episodes

DONE = nm.DONE


@pytest.fixture
def data(tmp_path):
    write_tiny_data_dir(tmp_path / "scenes", count=3)
    return tmp_path / "scenes"


def _cfg(data, *extra):
    return load_config(None, tiny_overrides(data) + list(extra))


def _files(data):
    return sorted(p.name for p in (data / FOLDER).glob("*.json"))


def test_lists_are_drawn_once_per_room_type_and_split_and_reused(data):
    cfg = _cfg(data)
    val = make_env(cfg, "val", num_envs=2)
    assert len(val.fixed) == 250 and len(_files(data)) == 1 and _files(data)[0].startswith("kitchen_val_")
    make_env(cfg, "test", num_envs=2)
    names = _files(data)
    assert len(names) == 2 and any(n.startswith("kitchen_test_") for n in names)
    payload = json.loads((data / FOLDER / names[1]).read_text())
    assert payload["count"] == 250 and payload["seed"] == 0 and payload["scenes"][0]["name"] == "FloorPlan2"
    episodes = payload["episodes"]
    assert {e["scene"] for e in episodes} == {"FloorPlan2"} and {e["target"] for e in episodes} == {"Toaster", "Fridge"}
    assert all(e["state"].endswith("|0") for e in episodes)  # SAVN's starts: horizon 0
    scene = ns.load_scene(data / "FloorPlan2")
    for e in episodes[:50]:
        assert e["shortest_path"] == scene.distances(e["target"])[scene.states.index(e["state"])]
    again = make_env(cfg, "val", num_envs=5)  # read back, not drawn again
    assert (again.fixed == val.fixed).all() and _files(data) == names
    other = make_env(_cfg(data, "env.navigation.episode_seed=1"), "val", num_envs=2)
    assert len(_files(data)) == 3 and not (other.fixed == val.fixed).all()  # another seed: another file


def test_the_draw_is_deterministic_from_the_settings(data, tmp_path):
    make_env(_cfg(data), "val", num_envs=1)
    (first,) = _files(data)
    text = (data / FOLDER / first).read_text()
    (data / FOLDER / first).unlink()
    make_env(_cfg(data), "val", num_envs=3)
    assert _files(data) == [first] and (data / FOLDER / first).read_text() == text


@pytest.mark.parametrize("damage,fragment", [
    (lambda p: p.write_text("{not json"), "not valid JSON"),
    (lambda p: p.write_text(json.dumps({**json.loads(p.read_text()), "seed": 5})), "settings do not match"),
    (lambda p: p.write_text(json.dumps({**json.loads(p.read_text()), "episodes": [
        {"scene": "FloorPlan2", "state": "9.00|9.00|0|0", "target": "Toaster", "shortest_path": 1}]})),
     "episode 0 .* is not in the scene data"),
    (lambda p: p.write_text(json.dumps({**(d := json.loads(p.read_text())), "episodes": [
        {**d["episodes"][0], "shortest_path": d["episodes"][0]["shortest_path"] + 1}]})), "the scene graph gives"),
])
def test_a_damaged_list_is_named_in_one_line(data, damage, fragment):
    make_env(_cfg(data), "val", num_envs=1)
    (name,) = _files(data)
    damage(data / FOLDER / name)
    with pytest.raises(ns.NavSceneError, match=fragment) as info:
        make_env(_cfg(data), "val", num_envs=1)
    assert name in str(info.value) and "delete the file" in str(info.value) and "\n" not in str(info.value)


def test_each_env_plays_its_share_of_the_list_in_order(data):
    """assign(7) on 3 envs: env i plays episodes i, i + 3, ... (quotas 3, 2, 2); a DDP part plays
    its own share; pressing Done at once ends each episode, so the order is visible."""
    env = make_env(_cfg(data), "val", num_envs=3)
    quota = env.assign(7)
    assert quota.tolist() == [3, 2, 2]
    seen = [[] for _ in range(3)]
    for _ in range(3):
        for i in range(3):
            seen[i].append((int(env.scene[i]), int(env.state[i]), int(env.target[i]), int(env.shortest[i])))
        env.step(np.full(3, DONE))
    listed = [tuple(int(v) for v in row) for row in env.fixed[:7]]
    for i in range(3):
        assert seen[i][:quota[i]] == listed[i::3], i
    assert env.assign(7, part=1, parts=2).tolist() == [1, 1, 1]  # episodes 1, 3, 5
    assert [int(env.state[i]) for i in range(3)] == [int(env.fixed[j][1]) for j in (1, 3, 5)]
    with pytest.raises(ValueError, match="251 episodes asked of a fixed list of 250"):
        env.assign(251)


class _Agent(torch.nn.Module):
    """A policy that never presses Done (every episode runs to its cap) or always does."""

    def __init__(self, done: bool):
        super().__init__()
        self.w = torch.nn.Parameter(torch.zeros(1))
        self.done = done

    def initial_state(self, batch_size, device=None):
        return (torch.zeros(1, batch_size, 1),)

    def forward(self, obs, prev_action, prev_reward, first, state):
        T, B = first.shape
        logits = torch.full((T, B, 6), -1e9)
        logits[..., DONE if self.done else 1] = 0.0
        return {"logits": logits, "value": torch.zeros(T, B), "state": state}


def test_split_episodes_plays_exactly_the_first_n_to_their_end(data):
    """However small eval.max_steps, every listed episode is played out (the cap bounds each), and
    two agents are measured on the same episodes in the same order per env."""
    cfg = _cfg(data, "env.navigation.eval_max_steps=20")
    slow = split_episodes(_Agent(done=False), cfg, "val", num_episodes=10, num_envs=4, max_steps=5)
    fast = split_episodes(_Agent(done=True), cfg, "val", num_episodes=10, num_envs=4, max_steps=5)
    assert len(slow) == len(fast) == 10
    assert all(e["length"] == 20 for e in slow) and all(e["length"] == 1 for e in fast)
    key = lambda e: (e["env"], e["target"], e["shortest_path"])  # noqa: E731
    assert [key(e) for e in sorted(slow, key=key)] == [key(e) for e in sorted(fast, key=key)]
    listed = make_env(cfg, "val", num_envs=1).fixed[:10]
    assert sorted(e["shortest_path"] for e in fast) == sorted(int(row[3]) for row in listed)
    halves = [split_episodes(_Agent(done=True), cfg, "val", 10, 4, 5, part=r, parts=2) for r in (0, 1)]
    assert sorted(e["shortest_path"] for h in halves for e in h) == sorted(int(row[3]) for row in listed)


def test_the_default_targets_are_savns_effective_classes_on_generated_scenes(tmp_path):
    """SAVN's episode files never ask for CoffeeMaker (THOR names it CoffeeMachine) or LightSwitch:
    the generated scenes' lists hold neither by default, and the override adds them back."""
    effective = {"kitchen": {"Toaster", "Microwave", "Fridge", "GarbageCan", "Bowl"},
                 "living_room": {"Pillow", "Laptop", "Television", "GarbageCan", "Bowl"},
                 "bedroom": {"HousePlant", "Lamp", "Book", "AlarmClock"},
                 "bathroom": {"Sink", "ToiletPaper", "SoapBottle"}}
    small = [f"env.navigation.data_dir={tmp_path}", "env.navigation.train_scenes=1", "env.navigation.val_scenes=1",
             "env.navigation.test_scenes=1", "env.navigation.feature_channels=8",
             "env.navigation.eval_episodes_per_room=100"]

    def targets(*extra):
        make_env(load_config("navigation_a3c.yaml", small + list(extra)), "val", num_envs=2)
        lists = [json.loads(p.read_text()) for p in (tmp_path / FOLDER).glob("*_val_*.json")]
        return {payload["room_type"]: {e["target"] for e in payload["episodes"]} for payload in lists}

    drawn = targets()
    assert set(drawn) == set(effective)
    for room, classes in drawn.items():
        visible = set(ns.load_scene(tmp_path / json.loads(
            next((tmp_path / FOLDER).glob(f"{room}_val_*.json")).read_text())["scenes"][0]["name"]).visible)
        assert classes == {c for c in effective[room] if c in visible}, room
    assert "CoffeeMachine" in ns.load_scene(tmp_path / "FloorPlan2").visible  # the room has one; no episode asks for it
    for path in (tmp_path / FOLDER).glob("*.json"):
        path.unlink()
    listed = targets("env.navigation.targets.kitchen=[Toaster,Microwave,Fridge,CoffeeMachine,GarbageCan,Bowl]")
    assert "CoffeeMachine" in listed["kitchen"] and listed["bathroom"] == drawn["bathroom"]
