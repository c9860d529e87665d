"""NavigationVecEnv on the hand-built scene (tests/nav_tiny.py): moves, success rule, rewards,
episode ends and dicts, auto-reset and SAVN's training draws (horizon-0 starts, targets by
instance, room types in turn), splits and config wiring."""
import numpy as np
import pytest

from nav_tiny import FEATURE_SHAPE, POSITIONS, tiny_embeddings, tiny_overrides, tiny_scene_data, write_tiny_data_dir
from src.config import load_config
from src.envs import env_spec, make_env
from src.envs import nav_moves as nm
from src.envs import nav_scenes as ns
from src.envs.navigation import NavigationVecEnv, SceneSet

MOVE, LEFT, RIGHT, UP, DOWN, DONE = range(6)


@pytest.fixture
def data(tmp_path):
    write_tiny_data_dir(tmp_path)
    return tmp_path


def tiny_env(data, num_envs=8, max_steps=30, seed=0, targets=("Toaster",)):
    scenes = SceneSet.build([ns.load_scene(data / "FloorPlan1")], data / ns.EMBEDDINGS_FILE,
                            {"kitchen": list(targets)})
    return NavigationVecEnv(scenes, num_envs, max_steps=max_steps, seed=seed)


STATES = list(nm.motion_graph(POSITIONS).nodes)  # graph order = the value in each feature map


def state_id(env, key):
    return int(np.flatnonzero(env.set.features[:, 0, 0, 0] == STATES.index(key))[0])


def key_of(env, i):
    return STATES[int(env.set.features[env.state[i], 0, 0, 0])]


def put(env, keys):
    """Place env i at state keys[i], at the start of an episode."""
    state = env.get_state()
    state["state"] = np.array([state_id(env, k) for k in keys])
    state["t"][:] = 0
    state["episode_return"][:], state["episode_length"][:] = 0, 0
    env.set_state(state)


def test_move_ahead_along_each_of_the_8_rotations(data):
    env = tiny_env(data)
    put(env, [nm.state_key(0.25, 0.25, r, 0) for r in nm.ROTATIONS])
    res = env.step(np.full(8, MOVE))
    expected = {0: (0.25, 0.5), 45: (0.25, 0.25), 90: (0.5, 0.25), 135: (0.5, 0.0), 180: (0.25, 0.0),
                225: (0.0, 0.0), 270: (0.0, 0.25), 315: (0.0, 0.5)}  # 45: (0.5, 0.5) is not reachable
    for i, r in enumerate(nm.ROTATIONS):
        assert key_of(env, i) == nm.state_key(*expected[r], r, 0), r
    assert (res.reward == np.float32(-0.01)).all() and not res.first.any() and res.episodes == []
    # the observation is the new state's feature map
    assert (res.obs["features"][:, 0, 0, 0] == [STATES.index(key_of(env, i)) for i in range(8)]).all()


def test_rotations_wrap_and_horizons_stop_at_0_and_30(data):
    env = tiny_env(data, num_envs=4)
    put(env, [nm.state_key(0, 0, 315, 0), nm.state_key(0, 0, 0, 0), nm.state_key(0, 0, 0, 0),
              nm.state_key(0, 0, 0, 30)])
    env.step(np.array([RIGHT, LEFT, UP, DOWN]))
    assert [key_of(env, i) for i in range(4)] == [nm.state_key(0, 0, 0, 0), nm.state_key(0, 0, 315, 0),
                                                  nm.state_key(0, 0, 0, 0), nm.state_key(0, 0, 0, 30)]
    env.step(np.array([RIGHT, LEFT, DOWN, UP]))
    assert [key_of(env, i) for i in range(4)] == [nm.state_key(0, 0, 45, 0), nm.state_key(0, 0, 270, 0),
                                                  nm.state_key(0, 0, 0, 30), nm.state_key(0, 0, 0, 0)]


def test_blocked_moves_keep_the_state_and_count_as_steps(data):
    env = tiny_env(data, num_envs=3)
    # into the missing cell, out of the grid, and cutting past the missing corner
    keys = [nm.state_key(0.25, 0.5, 90, 0), nm.state_key(0, 0, 180, 30), nm.state_key(0.5, 0.25, 315, 0)]
    put(env, keys)
    res = env.step(np.full(3, MOVE))
    assert [key_of(env, i) for i in range(3)] == keys
    assert (res.reward == np.float32(-0.01)).all() and (env.t == 1).all()


def test_done_with_the_target_visible_is_a_success_and_resets(data):
    env = tiny_env(data, num_envs=3)
    put(env, [nm.state_key(0.5, 0, 90, 30), nm.state_key(0.5, 0, 0, 0), nm.state_key(0, 0, 90, 0)])
    env.step(np.array([LEFT, RIGHT, MOVE]))    # env 0 turns away from the toaster; env 2 walks towards it
    env.step(np.array([RIGHT, RIGHT, MOVE]))   # env 0 back; env 1 now faces it; env 2 arrives
    res = env.step(np.array([DONE, DONE, DONE]))
    assert res.first.all()
    assert res.reward.tolist() == pytest.approx([5.0, 5.0, 5.0])
    assert sorted(e["env"] for e in res.episodes) == [0, 1, 2]
    for e in res.episodes:
        assert e["success"] is True and e["length"] == 3 and e["target"] == "Toaster"
        assert e["return"] == pytest.approx(5.0 - 0.02) and e["scene"] == "FloorPlan1" and e["level_seed"] == 1
    # auto-reset: new episodes at horizon-0 starts (SAVN's randomize_state), t = 0
    assert (env.t == 0).all() and all(key_of(env, i).endswith("|0") for i in range(3))


def test_done_without_the_target_ends_without_success(data):
    env = tiny_env(data, num_envs=2)
    put(env, [nm.state_key(0.5, 0, 0, 0), nm.state_key(0.25, 0, 90, 0)])  # next to it, not facing / not there
    res = env.step(np.array([DONE, DONE]))
    assert res.first.all() and res.reward.tolist() == pytest.approx([-0.01, -0.01])
    assert [e["success"] for e in res.episodes] == [False, False]
    assert [e["length"] for e in res.episodes] == [1, 1]


def test_visibility_needs_the_target_class_and_the_horizon(data):
    env = tiny_env(data, num_envs=2, targets=("Toaster", "Fridge"))
    put(env, [nm.state_key(0, 0.5, 270, 0), nm.state_key(0, 0.5, 270, 0)])
    fridge = env.set.classes.index("Fridge")
    env.target[:] = fridge
    res = env.step(np.array([DONE, DOWN]))     # the fridge is seen only looking down
    assert res.episodes[0]["success"] is False and res.episodes[0]["target"] == "Fridge"
    env.target[1] = fridge
    res = env.step(np.array([LEFT, DONE]))
    assert [e["success"] for e in res.episodes] == [True] and res.reward[1] == pytest.approx(5.0)


def test_max_steps_ends_the_episode(data):
    env = tiny_env(data, num_envs=2, max_steps=30)
    put(env, [nm.state_key(0, 0, 0, 0)] * 2)
    for t in range(1, 31):
        res = env.step(np.array([LEFT, UP]))
        assert res.first.all() == (t == 30) and res.first.any() == (t == 30)
    assert [e["length"] for e in res.episodes] == [30, 30]
    assert [e["success"] for e in res.episodes] == [False, False]
    assert [e["return"] for e in res.episodes] == pytest.approx([-0.30, -0.30], abs=1e-5)


def test_shortest_paths_are_bfs_distances_to_seeing_states(data):
    scene = ns.load_scene(data / "FloorPlan1")
    dist = scene.distances("Toaster")
    at = lambda *s: int(dist[scene.states.index(nm.state_key(*s))])  # noqa: E731
    assert at(0.5, 0, 90, 30) == 0 and at(0, 0, 90, 0) == 2 and at(0.5, 0, 0, 0) == 2
    assert at(0.25, 0, 270, 30) == 5 and at(0.25, 0.25, 135, 0) == 2
    env = tiny_env(data, num_envs=16, seed=3)
    starts = set()
    for _ in range(200):  # many resets: each start's L is its BFS distance; starts are at horizon 0
        env.step(np.full(16, DONE))
        s = [STATES.index(key_of(env, i)) for i in range(16)]
        assert (dist[s] == env.shortest).all()
        starts.update(key_of(env, i) for i in range(16))
    level = {k for k in STATES if k.endswith("|0")}
    assert starts == level  # every horizon-0 state, the one already seeing the toaster (L = 0) included
    assert at(0.5, 0, 90, 0) == 0 and nm.state_key(0.5, 0, 90, 0) in starts


def test_episode_dicts_and_seeded_rng(data):
    a, b = tiny_env(data, num_envs=4, seed=7), tiny_env(data, num_envs=4, seed=7)
    rng = np.random.default_rng(0)
    keys = {"return", "length", "level_seed", "env", "success", "shortest_path", "target", "scene"}
    eps = []
    for _ in range(100):
        act = rng.integers(0, 6, 4)
        ra, rb = a.step(act), b.step(act)
        assert (ra.obs["features"] == rb.obs["features"]).all() and ra.episodes == rb.episodes
        eps += ra.episodes
    assert eps and all(set(e) == keys for e in eps)
    assert all(e["shortest_path"] >= 0 and 1 <= e["length"] <= 30 for e in eps)
    assert ra.obs["target"].dtype == np.float32 and ra.obs["features"].dtype == np.float16
    assert (ra.obs["target"] == tiny_embeddings()["Toaster"]).all()


def test_clone_restore_reproduces_the_future(data):
    a = tiny_env(data, num_envs=4, seed=1)
    rng = np.random.default_rng(5)
    for _ in range(13):
        a.step(rng.integers(0, 6, 4))
    b = tiny_env(data, num_envs=4, seed=2)
    b.set_state(a.get_state())
    for _ in range(40):
        act = rng.integers(0, 6, 4)
        ra, rb = a.step(act), b.step(act)
        assert (ra.obs["features"] == rb.obs["features"]).all() and ra.episodes == rb.episodes
        assert (ra.reward == rb.reward).all() and (ra.first == rb.first).all()


def test_config_splits_and_spec(data):
    cfg = load_config(None, tiny_overrides(data))
    spec = env_spec(cfg.env)
    assert spec.num_actions == 6 and spec.supports_cloning and spec.episode_fields == ("success",)
    assert spec.obs_shape == {"features": FEATURE_SHAPE, "target": (6,)}
    assert spec.obs_dtype == {"features": "float16", "target": "float32"}
    for split, number, steps in (("train", 1, 30), ("val", 2, 100), ("test", 3, 100)):
        env = make_env(cfg, split, num_envs=3)
        obs = env.observe()
        assert (obs.level_seed == number).all() and obs.first.all() and env.max_steps == steps
        assert (env.fixed is None) == (split == "train")  # val and test play fixed lists
        assert obs.obs["features"].shape == (3, *FEATURE_SHAPE) and obs.obs["target"].shape == (3, 6)
    with pytest.raises(ValueError, match="train, val or test"):
        make_env(cfg, "bogus")
    with pytest.raises(ValueError, match="train or test"):
        make_env(load_config("multiscene_dynamic.yaml"), "val")
    # seeds: the run seed and seed_offset pick the starts
    first = [make_env(load_config(None, tiny_overrides(data) + [f"seed={s}"]), "train", 16, o).state.tolist()
             for s, o in ((0, 0), (0, 0), (1, 0), (0, 1))]
    assert first[0] == first[1] and first[0] != first[2] and first[0] != first[3]
    # a data dir whose scenes disagree on the feature shape is refused before any model is sized
    odd = tiny_scene_data("FloorPlan3")
    odd["features"] = {k: v[:4] for k, v in odd["features"].items()}
    odd["metadata"]["feature_shape"] = [4, 2, 2]
    ns.write_scene(data / "FloorPlan3", **odd, overwrite=True)
    with pytest.raises(ns.NavSceneError, match=r"FloorPlan3: feature_shape \[4, 2, 2\], but FloorPlan1 has"):
        env_spec(cfg.env)


def test_targets_are_drawn_by_instance_and_room_types_in_turn(tmp_path):
    """SAVN's draws: a class with three instances is the target three times as often as one with
    one; each env plays the split's room types in its own shuffled order, one episode each."""
    from nav_tiny import TOASTER, tiny_embeddings
    data = tiny_scene_data()
    data["visible"]["Toaster|+0.75|+0.50|+0.00"] = data["visible"][TOASTER]
    data["visible"]["Toaster|+0.75|+0.20|+0.00"] = data["visible"][TOASTER]
    kitchen = ns.load_scene(ns.write_scene(tmp_path / "FloorPlan1", **data))
    bedroom = ns.load_scene(ns.write_scene(tmp_path / "FloorPlan301", **tiny_scene_data("FloorPlan301", "bedroom")))
    ns.write_embeddings(tmp_path / ns.EMBEDDINGS_FILE, tiny_embeddings())
    scenes = SceneSet.build([kitchen, bedroom], tmp_path / ns.EMBEDDINGS_FILE,
                            {"kitchen": ["Toaster", "Fridge"], "bedroom": ["Fridge"]})
    env = NavigationVecEnv(scenes, 8, seed=1)
    played = [[] for _ in range(8)]
    targets = []
    for _ in range(300):
        for i in range(8):
            played[i].append(int(env.scene[i]))
            if env.scene[i] == 0:
                targets.append(env.set.classes[int(env.target[i])])
        env.step(np.full(8, DONE))
    for seq in played:  # kitchen, bedroom, kitchen, ... or bedroom, kitchen, ...
        assert all(a != b for a, b in zip(seq, seq[1:])), seq
    assert {seq[0] for seq in played} == {0, 1}  # the order is each env's own
    share = targets.count("Toaster") / len(targets)
    assert len(targets) == 1200 and abs(share - 0.75) < 0.05, share  # 3 of 4 instances; sd 0.0125


def test_evaluation_caps_depend_on_the_room_type(tmp_path):
    """SAVN's savn_val.py: 200 steps in living rooms, 100 elsewhere; 30 in training."""
    from src.envs.navigation import episode_caps
    cfg = load_config("navigation_a3c.yaml")
    nav = cfg.env.navigation
    rooms = ["kitchen", "living_room", "bedroom", "bathroom"]
    assert episode_caps(nav, "val", rooms).tolist() == [100, 200, 100, 100]
    assert episode_caps(nav, "test", rooms).tolist() == [100, 200, 100, 100]
    assert episode_caps(nav, "train", rooms).tolist() == [30] * 4
    living = ns.load_scene(ns.write_scene(tmp_path / "FloorPlan201", **tiny_scene_data("FloorPlan201", "living_room")))
    ns.write_embeddings(tmp_path / ns.EMBEDDINGS_FILE, tiny_embeddings())
    scenes = SceneSet.build([living], tmp_path / ns.EMBEDDINGS_FILE, {"living_room": ["Toaster"]})
    env = NavigationVecEnv(scenes, 1, episode_caps(nav, "val", scenes.room_types))
    lengths = []
    while not lengths:
        lengths = [e["length"] for e in env.step(np.array([LEFT])).episodes]
    assert lengths == [200]


def test_val_and_test_scenes_alternate_after_the_training_ones():
    """SAVN's lists: val the odd scenes 21-29 of each room type, test the even 22-30."""
    from src.envs.navigation import split_indices, split_scenes
    nav = load_config("navigation_a3c.yaml").env.navigation
    assert split_indices(nav, "train") == list(range(1, 21))
    assert split_indices(nav, "val") == [21, 23, 25, 27, 29] and split_indices(nav, "test") == [22, 24, 26, 28, 30]
    assert [f.name for f in split_scenes(nav, "val")][5:7] == ["FloorPlan221", "FloorPlan223"]  # living rooms
    odd = load_config("navigation_a3c.yaml", ["env.navigation.val_scenes=2", "env.navigation.test_scenes=4"]).env.navigation
    assert split_indices(odd, "val") == [21, 23] and split_indices(odd, "test") == [22, 24, 25, 26]
