"""A hand-built navigation scene for tests, written through the real writer.

Positions: the 3 x 3 grid {0, 0.25, 0.5}^2 without (0.5, 0.5). A Toaster is visible only from
(0.5, 0) facing +x (rotation 90), at both horizons; a Fridge only from (0, 0.5) facing -x
(rotation 270) looking down (horizon 30). Each state's feature map is filled with its index in
graph order, so an observation names its state.
"""
from __future__ import annotations

import numpy as np

from src.envs import nav_moves as nm
from src.envs import nav_scenes as ns

POSITIONS = [(x, z) for x in (0.0, 0.25, 0.5) for z in (0.0, 0.25, 0.5) if (x, z) != (0.5, 0.5)]
TOASTER = "Toaster|+0.75|+0.90|+0.00"
FRIDGE = "Fridge|-0.25|+0.90|+0.50"
FEATURE_SHAPE = (8, 2, 2)
EMBED_DIM = 6


def tiny_scene_data(name: str = "FloorPlan1", room_type: str = "kitchen") -> dict:
    graph = nm.motion_graph(POSITIONS)
    states = list(graph.nodes)
    visible = {TOASTER: [nm.state_key(0.5, 0.0, 90, h) for h in nm.HORIZONS],
               FRIDGE: [nm.state_key(0.0, 0.5, 270, 30)]}
    features = {s: np.full(FEATURE_SHAPE, i, dtype=np.float16) for i, s in enumerate(states)}
    meta = {"scene_name": name, "room_type": room_type, "source": "synthetic",
            "feature_shape": list(FEATURE_SHAPE), "generator": {"name": "tests/nav_tiny.py"}}
    grid = [{"x": x, "y": 0.9, "z": z} for x, z in POSITIONS]
    return dict(grid=grid, graph=graph, visible=visible, features=features, metadata=meta)


def write_tiny_scene(folder, name: str = "FloorPlan1", room_type: str = "kitchen"):
    return ns.write_scene(folder, **tiny_scene_data(name, room_type))


def tiny_embeddings() -> dict:
    return {c: np.eye(EMBED_DIM, dtype=np.float32)[i] for i, c in enumerate(["Toaster", "Fridge", "Bowl"])}


def write_tiny_data_dir(root, room_type: str = "kitchen", count: int = 3) -> list:
    """FloorPlan{offset+1..count} (all the hand-built scene) and the embeddings, under root."""
    folders = [write_tiny_scene(root / nm.scene_name(room_type, i), nm.scene_name(room_type, i), room_type)
               for i in range(1, count + 1)]
    ns.write_embeddings(root / ns.EMBEDDINGS_FILE, tiny_embeddings())
    return folders


def tiny_overrides(root) -> list:
    """Config overrides selecting the hand-built data dir: 1 train, 1 val, 1 test kitchen scene."""
    return ["env.name=navigation", f"env.navigation.data_dir={root}", "env.navigation.generate=false",
            "env.navigation.room_types=[kitchen]", "env.navigation.train_scenes=1",
            "env.navigation.val_scenes=1", "env.navigation.test_scenes=1",
            "env.navigation.targets={kitchen: [Toaster, Fridge]}"]
