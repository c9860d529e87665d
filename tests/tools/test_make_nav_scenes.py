"""The synthetic scene generator (src/envs/nav_generator.py) and its CLI (tools/make_nav_scenes.py):
output loads back, edges are legal moves, visibility respects range / field of view / occlusion,
determinism, auto-generation through the config, CLI exit codes."""
import json
import threading
from types import SimpleNamespace

import numpy as np
import pytest

from src.config.schema import NAV_TARGETS
from src.config import load_config
from src.envs import env_spec, make_env
from src.envs import nav_generator as gen
from src.envs import nav_moves as nm
from src.envs import nav_scenes as ns
from tools import make_nav_scenes

C = 8  # feature channels in these tests


@pytest.fixture(scope="module")
def scenes(tmp_path_factory):
    """Scene 1 of each room type, generated once for the module."""
    root = tmp_path_factory.mktemp("nav")
    return {rt: gen.make_scene(root, rt, 1, seed=0, channels=C) for rt in nm.ROOM_OFFSETS}


def test_output_loads_back_with_the_targets(scenes):
    for rt, folder in scenes.items():
        scene = ns.load_scene(folder)
        assert scene.room_type == rt and scene.features.shape[1:] == (C, 7, 7)
        assert len(scene.states) >= 16 * gen.MIN_POSITIONS and np.isfinite(scene.features.astype(np.float32)).all()
        targets = [c for c in NAV_TARGETS[rt] if c in scene.visible]
        assert len(targets) >= 2, (rt, list(scene.visible))
        # features differ between states (the extractor sees the view) and depend on the horizon
        assert len({f.tobytes() for f in scene.features}) > 0.5 * len(scene.states)
        meta = json.loads((folder / "metadata.json").read_text())
        assert meta["source"] == "synthetic" and meta["generator"]["seed"] == 0 and meta["generator"]["feature_channels"] == C


def test_every_edge_is_a_legal_move_and_every_legal_move_an_edge(scenes):
    for rt, folder in scenes.items():
        graph = json.loads((folder / "graph.json").read_text())
        room = gen.room_for(rt, 1, seed=0)
        reach = {(round(x, 2), round(z, 2)) for x, z in room.positions}
        assert reach == {(round(p["x"], 2), round(p["z"], 2)) for p in json.loads((folder / "grid.json").read_text())}
        for x, z in reach:  # no reachable position touches floor furniture
            for b, (_, box) in enumerate(room.boxes):
                if box[2] == 0:
                    x0, x1, _, _, z0, z1 = room.box_metres(b)
                    assert np.hypot(max(x0 - x, 0, x - x1), max(z0 - z, 0, z - z1)) >= gen.AGENT_RADIUS
        edges = {(e["source"], e["action"]): e["target"] for e in graph["links"]}
        assert len(edges) == len(graph["links"])
        for node in (n["id"] for n in graph["nodes"]):
            x, z, rot, hor = nm.parse_state(node)
            step = 0.25
            dx = round(np.sin(np.deg2rad(rot)))
            dz = round(np.cos(np.deg2rad(rot)))
            ahead = (round(x + dx * step, 2), round(z + dz * step, 2))
            legal_move = ahead in reach and (not (dx and dz) or
                                             ((round(x + dx * step, 2), z) in reach and (x, round(z + dz * step, 2)) in reach))
            expected = {"RotateLeft": f"{x:.2f}|{z:.2f}|{(rot - 45) % 360}|{hor}",
                        "RotateRight": f"{x:.2f}|{z:.2f}|{(rot + 45) % 360}|{hor}",
                        "LookDown": f"{x:.2f}|{z:.2f}|{rot}|30" if hor == 0 else None,
                        "LookUp": f"{x:.2f}|{z:.2f}|{rot}|0" if hor == 30 else None,
                        "MoveAhead": f"{ahead[0]:.2f}|{ahead[1]:.2f}|{rot}|{hor}" if legal_move else None}
            for action, target in expected.items():
                assert edges.get((node, action)) == target, (rt, node, action)


def _view(state, point):
    """Independent geometry: (distance from the camera, horizontal angle off the facing direction,
    vertical angle off the view centre) of a point from a state."""
    x, z, rot, hor = nm.parse_state(state)
    v = np.array(point) - np.array([x, gen.CAMERA_HEIGHT, z])
    dist = np.linalg.norm(v)
    facing = np.array([np.sin(np.deg2rad(rot)), np.cos(np.deg2rad(rot))])
    flat = np.array([v[0], v[2]])
    yaw = np.rad2deg(np.arccos(np.clip(flat @ facing / max(np.linalg.norm(flat), 1e-12), -1, 1)))
    pitch = np.rad2deg(np.arctan2(v[1], np.linalg.norm(flat))) + hor
    return dist, yaw, pitch


def test_visibility_respects_range_and_field_of_view(scenes):
    for rt, folder in scenes.items():
        room = gen.room_for(rt, 1, seed=0)
        ids = room.object_ids()
        vis = json.loads((folder / "visible_object_map.json").read_text())
        assert vis and set(vis) <= set(ids)
        for oid, states in vis.items():
            pts = room.sample_points(ids.index(oid))
            for s in states:
                views = [_view(s, p) for p in pts]
                assert any(d <= 1.5 + 1e-9 and yaw <= 45 + 1e-6 and abs(pitch) <= 45 + 1e-6 for d, yaw, pitch in views), (oid, s)
        # and each object is hidden from most states (range, field of view, occlusion)
        n = len(json.loads((folder / "graph.json").read_text())["nodes"])
        assert all(len(v) < 0.8 * n for v in vis.values())


def _room_with(boxes, size=(2.5, 2.5)):
    nx, nz, ny = round(size[0] / gen.VOXEL), round(size[1] / gen.VOXEL), round(gen.ROOM_HEIGHT / gen.LAYER)
    vox = np.zeros((nx, ny, nz), dtype=np.int32)
    for b, (_, (i0, i1, k0, k1, j0, j1)) in enumerate(boxes):
        vox[i0:i1, k0:k1, j0:j1] = b + 1
    return gen.Room("kitchen", size, boxes, vox)


def test_visibility_distance_view_cone_horizon_and_occlusion_by_construction():
    # a 0.25 m cube at x in [1.0, 1.25], z in [2.0, 2.25], y in [1.3, 1.5]: seen from (1.0+, ...) facing +z
    cube = ("Microwave", (8, 10, 13, 15, 16, 18))
    room = _room_with([cube])
    states = [nm.state_key(1.0, 1.0, 0, 0),    # ~1.0 m ahead: visible
              nm.state_key(1.0, 0.25, 0, 0),   # ~1.75 m ahead: out of range
              nm.state_key(1.0, 1.0, 180, 0),  # facing away
              nm.state_key(1.0, 1.0, 90, 0),   # 90 degrees off: outside the 90 degree cone
              nm.state_key(1.0, 1.0, 45, 0),   # 45 degrees off: on the cone's edge, the nearest corner inside
              nm.state_key(1.0, 1.75, 0, 0),   # close below eye level, horizon 0: steep, still within 45
              nm.state_key(1.0, 1.75, 0, 30)]  # same place looking down 30: the cube's top at the edge
    vis = gen.visibility(room, states)
    seen = set(vis[room.object_ids()[0]])
    assert states[0] in seen and states[1] not in seen and states[2] not in seen and states[3] not in seen
    assert states[4] in seen and states[5] in seen
    # a tall wardrobe between the camera and the cube hides it
    blocked = _room_with([cube, ("Fridge", (6, 12, 0, 20, 11, 13))])
    assert states[0] not in set(gen.visibility(blocked, states).get(blocked.object_ids()[0], []))
    # a low table in between does not (the line of sight passes above it)
    low = _room_with([cube, ("DiningTable", (6, 12, 0, 7, 11, 13))])
    assert states[0] in set(gen.visibility(low, states)[low.object_ids()[0]])
    # a floor object right in front is only seen looking down
    can = _room_with([("GarbageCan", (7, 9, 0, 3, 9, 11))])
    near = [nm.state_key(1.0, 0.75, 0, 0), nm.state_key(1.0, 0.75, 0, 30)]
    assert gen.visibility(can, near)[can.object_ids()[0]] == [near[1]]


def test_generation_is_deterministic_for_a_seed(tmp_path, scenes):
    again = gen.make_scene(tmp_path / "a", "kitchen", 1, seed=0, channels=C)
    other = gen.make_scene(tmp_path / "b", "kitchen", 1, seed=1, channels=C)
    first = scenes["kitchen"]
    for name in ("grid.json", "graph.json", "visible_object_map.json", "metadata.json"):
        assert (again / name).read_text() == (first / name).read_text(), name
    a, b = ns.load_scene(first), ns.load_scene(again)
    assert (a.features == b.features).all()
    assert (other / "graph.json").read_text() != (first / "graph.json").read_text()


def test_auto_generation_through_the_config(tmp_path):
    root = tmp_path / "auto"
    over = ["env.name=navigation", f"env.navigation.data_dir={root}", "env.navigation.room_types=[bathroom]",
            "env.navigation.train_scenes=1", "env.navigation.val_scenes=1", "env.navigation.test_scenes=1",
            f"env.navigation.feature_channels={C}"]
    cfg = load_config(None, over)
    spec = env_spec(cfg.env)  # generates the 3 scenes and the embeddings first
    assert spec.obs_shape == {"features": (C, 7, 7), "target": (300,)}
    assert sorted(p.name for p in root.iterdir()) == ["FloorPlan401", "FloorPlan402", "FloorPlan403", "embeddings.hdf5"]
    emb = ns.load_embeddings(root / ns.EMBEDDINGS_FILE)
    assert all(abs(np.linalg.norm(v) - 1) < 1e-5 for v in emb.values()) and set(NAV_TARGETS["bathroom"]) <= set(emb)
    env = make_env(cfg, "test", num_envs=4)
    assert (env.observe().level_seed == 403).all()
    # other generator settings on the same folder: a clear error, nothing regenerated
    with pytest.raises(ns.NavSceneError, match="made with generator settings"):
        env_spec(load_config(None, over[:-1] + ["env.navigation.feature_channels=16"]).env)
    assert ns.embeddings_attrs(root / ns.EMBEDDINGS_FILE)["seed"] == 0
    other = tmp_path / "other"
    gen.make_embeddings(other / ns.EMBEDDINGS_FILE, seed=1)
    with pytest.raises(ns.NavSceneError, match="random embeddings of generator seed 1, the config asks for 0"):
        env_spec(load_config(None, over + [f"env.navigation.data_dir={other}"]).env)
    assert sorted(p.name for p in other.iterdir()) == ["embeddings.hdf5"]  # refused before generating
    # generation off and a scene missing: a clear error naming it
    with pytest.raises(ns.NavSceneError, match=r"FloorPlan404: missing and env.navigation.generate=false"):
        env_spec(load_config(None, over + ["env.navigation.generate=false", "env.navigation.test_scenes=2"]).env)


def test_racing_generators_publish_each_scene_once(tmp_path):
    nav = SimpleNamespace(room_types=["bedroom"], train_scenes=1, val_scenes=1, test_scenes=0, generate=True,
                          generator_seed=0, feature_channels=C)
    errors = []

    def run():
        try:
            gen.ensure_scenes(nav, tmp_path)
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=run) for _ in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert errors == []
    assert sorted(p.name for p in tmp_path.iterdir()) == ["FloorPlan301", "FloorPlan302", "embeddings.hdf5"]
    ns.load_scene(tmp_path / "FloorPlan302")


def test_cli_writes_scenes_and_rejects_bad_arguments(tmp_path, capsys):
    out = tmp_path / "cli"
    assert make_nav_scenes.main(["--out", str(out), "--scenes-per-split", "1", "1", "1", "--room-types", "bathroom",
                                 "--feature-channels", str(C), "--workers", "1"]) == 0
    assert ns.load_scene(out / "FloorPlan402").features.shape[1:] == (C, 7, 7)
    assert "3 scenes in" in capsys.readouterr().err
    for bad in (["--out", str(out), "--feature-channels", "0"], ["--out", str(out), "--room-types", "garage"],
                ["--out", str(out), "--scenes-per-split", "90", "10", "5"], ["--feature-channels", "8"],
                ["--out", str(out), "--seed", "x"]):
        with pytest.raises(SystemExit) as info:
            make_nav_scenes.main(bad)
        err = capsys.readouterr().err
        assert info.value.code == 2 and err.startswith("error:") and err.count("\n") == 1, (bad, err)
    # existing scenes made with other settings: exit 2, one line
    assert make_nav_scenes.main(["--out", str(out), "--scenes-per-split", "1", "1", "1", "--room-types", "bathroom",
                                 "--feature-channels", "16", "--workers", "1"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error:") and "generator settings" in err and err.count("\n") == 1


def test_a_shortest_path_policy_solves_every_generated_episode(scenes, tmp_path):
    """Greedy on the BFS distances, then Done: success 1, P = L + 1, SPL 1 (SAVN's counting)."""
    from src.envs.navigation import NavigationVecEnv, SceneSet
    from src.envs.nav_metrics import navigation_metrics

    gen.make_embeddings(tmp_path / ns.EMBEDDINGS_FILE)
    loaded = [ns.load_scene(f) for f in scenes.values()]
    env = NavigationVecEnv(SceneSet.build(loaded, tmp_path / ns.EMBEDDINGS_FILE, NAV_TARGETS), 8, max_steps=30)
    dist = {(s, k): loaded[s].distances(c) for s in range(len(loaded)) for k, c in enumerate(env.set.classes)
            if c in loaded[s].visible}
    episodes = []
    for _ in range(200):
        actions = np.full(8, nm.DONE)
        for i in range(8):
            s, k, g = int(env.scene[i]), int(env.target[i]), int(env.state[i])
            d, off = dist[(s, k)], env.set.offsets[s]
            if d[g - off] > 0:
                actions[i] = next(a for a in range(nm.DONE) if d[env.set.transitions[g, a] - off] == d[g - off] - 1)
        episodes += env.step(actions).episodes
    assert len(episodes) > 80 and all(e["success"] and e["length"] == e["shortest_path"] + 1 for e in episodes)
    assert all(e["return"] == pytest.approx(5.0 - 0.01 * e["shortest_path"], abs=1e-4) for e in episodes)
    m = navigation_metrics(episodes)
    assert m["success"] == 1.0
    assert m["spl"] == 1.0
    assert len({e["target"] for e in episodes}) >= 8 and len({e["scene"] for e in episodes}) == 4
