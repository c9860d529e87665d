"""The offline scene format: one-line errors naming the file for each kind of corruption, the
writer's atomicity, moves and the motion graph."""
import json

import h5py
import numpy as np
import pytest

from nav_tiny import POSITIONS, tiny_embeddings, tiny_scene_data, write_tiny_scene
from src.errors import ConfigError
from src.envs import nav_moves as nm
from src.envs import nav_scenes as ns
from src.envs.navigation import SceneSet


def _json(name, edit):
    def corrupt(folder):
        path = folder / name
        path.write_text(json.dumps(edit(json.loads(path.read_text()))))
    return corrupt


def _h5(edit):
    def corrupt(folder):
        with h5py.File(folder / "features.hdf5", "a") as f:
            edit(f)
    return corrupt


def _replace(f, data):
    key = next(iter(f.keys()))
    del f[key]
    f.create_dataset(key, data=data)


def _first_link(g, **change):
    g["links"][0].update(change)
    return g


CORRUPTIONS = {
    "missing file": (lambda d: (d / "graph.json").unlink(), r"graph\.json: missing"),
    "bad json": (lambda d: (d / "visible_object_map.json").write_text("{oops"), r"visible_object_map\.json: not valid JSON"),
    "metadata key": (_json("metadata.json", lambda m: {k: v for k, v in m.items() if k != "feature_shape"}),
                     r"metadata\.json: missing key 'feature_shape'"),
    "room type": (_json("metadata.json", lambda m: {**m, "room_type": "garage"}), r"metadata\.json: room_type='garage'"),
    "source": (_json("metadata.json", lambda m: {**m, "source": "unity"}), r"metadata\.json: source='unity'"),
    "grid point": (_json("grid.json", lambda g: g + [{"x": 1.0, "z": 0.0}]), r"grid\.json: point 8"),
    "node off grid": (_json("grid.json", lambda g: g[1:]), r"graph\.json: node '0\.00\|0\.00\|0\|0' is at a position missing from grid\.json"),
    "bad node": (_json("graph.json", lambda g: {**g, "nodes": g["nodes"] + [{"id": "0.00|0.00|30|0"}]}), r"graph\.json: bad node"),
    "undirected": (_json("graph.json", lambda g: {**g, "directed": False}), r"graph\.json: the graph must be directed"),
    "edge to unknown node": (_json("graph.json", lambda g: _first_link(g, target="9.00|9.00|0|0")),
                             r"graph\.json: edge .* unknown node"),
    "edge action": (_json("graph.json", lambda g: _first_link(g, action="Jump")), r"graph\.json: edge .* action 'Jump'"),
    "edge inconsistent": (_json("graph.json", lambda g: _first_link(g, action="RotateLeft" if g["links"][0]["action"] != "RotateLeft" else "RotateRight")),
                          r"graph\.json: edge .* is labelled Rotate(Left|Right), which leads to"),
    "object id": (_json("visible_object_map.json", lambda v: {"Toaster": ["0.50|0.00|90|0"]}),
                  r"visible_object_map\.json: 'Toaster' is not a THOR objectId"),
    "visible from unknown state": (_json("visible_object_map.json", lambda v: {**v, "Bowl|+0.00|+0.00|+0.00": ["7.00|7.00|0|0"]}),
                                   r"visible_object_map\.json: Bowl\|.* is visible from unknown state '7\.00\|7\.00\|0\|0'"),
    "node without features": (_h5(lambda f: f.__delitem__("0.00|0.00|0|0")),
                              r"features\.hdf5: no feature dataset for graph node '0\.00\|0\.00\|0\|0'"),
    "feature shape": (_h5(lambda f: _replace(f, np.zeros((8, 3, 3), np.float16))),
                      r"features\.hdf5: dataset .* has shape \(8, 3, 3\), metadata\.json says feature_shape \[8, 2, 2\]"),
    "feature dtype": (_h5(lambda f: _replace(f, np.zeros((8, 2, 2), np.int32))), r"features\.hdf5: dataset .* is int32"),
    "feature nan": (_h5(lambda f: _replace(f, np.full((8, 2, 2), np.nan, np.float32))), r"features\.hdf5: features hold nan"),
    "not hdf5": (lambda d: (d / "features.hdf5").write_bytes(b"not an hdf5 file"), r"features\.hdf5: not a readable HDF5 file"),
}


@pytest.mark.parametrize("kind", list(CORRUPTIONS))
def test_corrupt_scene_files_give_one_line_errors(tmp_path, kind):
    folder = write_tiny_scene(tmp_path / "FloorPlan1")
    ns.load_scene(folder)  # valid before
    corrupt, pattern = CORRUPTIONS[kind]
    corrupt(folder)
    with pytest.raises(ns.NavSceneError, match=pattern) as info:
        ns.load_scene(folder)
    assert isinstance(info.value, ConfigError) and "\n" not in str(info.value)
    assert str(folder) in str(info.value)


def test_missing_folder_and_embedding_errors(tmp_path):
    with pytest.raises(ns.NavSceneError, match="scene folder does not exist"):
        ns.load_scene(tmp_path / "FloorPlan9")
    scene = ns.load_scene(write_tiny_scene(tmp_path / "FloorPlan1"))
    emb = tmp_path / ns.EMBEDDINGS_FILE
    with pytest.raises(ns.NavSceneError, match="embeddings file missing"):
        SceneSet.build([scene], emb, {"kitchen": ["Toaster"]})
    ns.write_embeddings(emb, {"Toaster": np.ones(6)})
    with pytest.raises(ns.NavSceneError, match=r"embeddings\.hdf5: no embedding for target class 'Fridge'"):
        SceneSet.build([scene], emb, {"kitchen": ["Toaster", "Fridge"]})
    ns.write_embeddings(emb, {"Toaster": np.ones(6), "Fridge": np.ones(5)})
    with pytest.raises(ns.NavSceneError, match="1-D of one size"):
        SceneSet.build([scene], emb, {"kitchen": ["Toaster", "Fridge"]})
    ns.write_embeddings(emb, tiny_embeddings())
    other = tiny_scene_data("FloorPlan2")
    other["features"] = {k: v[:4] for k, v in other["features"].items()}
    other["metadata"]["feature_shape"] = [4, 2, 2]
    with pytest.raises(ns.NavSceneError, match=r"FloorPlan2: features \(4, 2, 2\), but FloorPlan1 has \(8, 2, 2\)"):
        SceneSet.build([scene, ns.load_scene(ns.write_scene(tmp_path / "FloorPlan2", **other))], emb,
                       {"kitchen": ["Toaster"]})
    with pytest.raises(ns.NavSceneError, match=r"FloorPlan1: none of the target classes \['Bowl'\]"):
        SceneSet.build([scene], emb, {"kitchen": ["Bowl"]})
    assert SceneSet.build([scene], emb, {"kitchen": ["Toaster", "Bowl"]}).classes == ["Toaster"]


def _leftovers(parent):
    return sorted(p.name for p in parent.iterdir())


def test_writer_is_atomic(tmp_path, monkeypatch):
    data = tiny_scene_data()
    # invalid content: validated before publishing, nothing left behind
    bad = {**data, "visible": {**data["visible"], "Bowl|+0.00|+0.00|+0.00": ["9.00|9.00|0|0"]}}
    with pytest.raises(ns.NavSceneError, match="unknown state"):
        ns.write_scene(tmp_path / "FloorPlan1", **bad)
    assert _leftovers(tmp_path) == []
    # a crash half way through the features file: nothing left behind either
    calls = {"n": 0}
    real = h5py.Group.create_dataset

    def flaky(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 50:
            raise OSError("disk full")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(h5py.Group, "create_dataset", flaky)
    with pytest.raises(OSError, match="disk full"):
        ns.write_scene(tmp_path / "FloorPlan1", **data)
    assert _leftovers(tmp_path) == []
    monkeypatch.undo()
    # a published scene is never overwritten unless asked; a failed overwrite keeps the old one
    folder = ns.write_scene(tmp_path / "FloorPlan1", **data)
    with pytest.raises(FileExistsError):
        ns.write_scene(folder, **data)
    with pytest.raises(ns.NavSceneError):
        ns.write_scene(folder, **bad, overwrite=True)
    assert _leftovers(tmp_path) == ["FloorPlan1"] and len(ns.load_scene(folder).states) == len(POSITIONS) * 16
    smaller = tiny_scene_data()
    smaller["features"] = {k: v[:, :1] for k, v in smaller["features"].items()}
    smaller["metadata"] = {**smaller["metadata"], "feature_shape": [8, 1, 2]}
    ns.write_scene(folder, **smaller, overwrite=True)
    assert _leftovers(tmp_path) == ["FloorPlan1"] and ns.load_scene(folder).features.shape[1:] == (8, 1, 2)
    # the embeddings writer: temp file + rename
    with pytest.raises(Exception):
        ns.write_embeddings(tmp_path / ns.EMBEDDINGS_FILE, {"Bad": "not a vector"})
    assert _leftovers(tmp_path) == ["FloorPlan1"]


def test_loaded_scene_matches_what_was_written(tmp_path):
    data = tiny_scene_data()
    scene = ns.load_scene(ns.write_scene(tmp_path / "FloorPlan1", **data))
    assert scene.name == "FloorPlan1" and scene.number == 1 and scene.room_type == "kitchen"
    assert scene.states == list(data["graph"].nodes) and scene.features.dtype == np.float16
    for i, s in enumerate(scene.states):
        assert (scene.features[i] == data["features"][s]).all()
        for a, action in enumerate(nm.ACTIONS):
            nxt = scene.states[scene.transitions[i, a]]
            if data["graph"].has_edge(s, nxt) and data["graph"].edges[s, nxt]["action"] == action:
                continue
            assert nxt == s  # no edge for this action: blocked (Done always stays)
    assert set(scene.visible) == {"Toaster", "Fridge"} and len(scene.visible["Toaster"]) == 2


def test_moves_and_state_strings():
    assert nm.state_key(-0.0, 1.254, 45, 30) == "0.00|1.25|45|30"
    assert nm.parse_state("-1.25|0.50|315|0") == (-1.25, 0.5, 315, 0)
    with pytest.raises(ValueError):
        nm.parse_state("0.00|0.00|30|0")
    assert [nm.ahead(r) for r in nm.ROTATIONS] == [(0, 1), (1, 1), (1, 0), (1, -1), (0, -1), (-1, -1), (-1, 0), (-1, 1)]
    assert nm.apply_action("0.00|0.00|315|0", "RotateRight") == "0.00|0.00|0|0"
    assert nm.apply_action("0.00|0.00|0|0", "RotateLeft") == "0.00|0.00|315|0"
    assert nm.apply_action("0.00|0.00|0|0", "LookUp") is None and nm.apply_action("0.00|0.00|0|30", "LookDown") is None
    assert nm.apply_action("0.25|0.25|225|0", "MoveAhead") == "0.00|0.00|225|0"
    assert nm.scene_name("bathroom", 26) == "FloorPlan426" and nm.scene_number("FloorPlan426") == 426
    g = nm.motion_graph(POSITIONS)
    assert g.number_of_nodes() == len(POSITIONS) * 16
    # corner cutting past the missing (0.5, 0.5) is blocked, the open diagonal is not
    assert not g.has_edge("0.50|0.25|315|0", "0.25|0.50|315|0")
    assert g.edges["0.25|0.25|315|0", "0.00|0.50|315|0"]["action"] == "MoveAhead"
