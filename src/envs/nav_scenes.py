"""The offline AI2-THOR navigation scene format (SAVN, Wortsman et al. 2019), one writer, one loader.

A data dir holds `embeddings.hdf5` (one dataset per object class: its word embedding, GloVe
300-d in the paper) and one folder per scene, named like THOR (FloorPlan{offset + i}):
  grid.json                reachable agent positions, a list of {"x", "y", "z"} (metres)
  graph.json               networkx node_link_data of a DiGraph: nodes are the agent states
                           "{x:.2f}|{z:.2f}|{rotation}|{horizon}", edges the legal moves, each
                           with an "action" attribute (MoveAhead, RotateLeft, ...)
  visible_object_map.json  THOR objectId ("Class|+x.xx|+y.yy|+z.zz") -> states it is visible from
  features.hdf5            one dataset per state: its C x H x W feature map (float16 or float32;
                           512 x 7 x 7 ResNet-18 maps for real THOR dumps)
  metadata.json            room_type, scene_name, feature_shape, source (synthetic | ai2thor),
                           grid_size, generator (version, seed, ...)
Both the synthetic generator (src/envs/nav_generator.py) and the THOR dump tool write through
`write_scene` (validated, then written to a temp folder and renamed); `load_scene` checks every
file and raises NavSceneError (a ConfigError: one line naming the file and what is wrong).
States, moves and THOR names live in src/envs/nav_moves.py.
"""
from __future__ import annotations

import json
import os
import re
import shutil
import uuid
from dataclasses import dataclass, field
from pathlib import Path

import h5py
import networkx as nx
import numpy as np

from src.errors import ConfigError
from src.envs.nav_moves import (ACTIONS, DONE, GRID_SIZE, MOVES, ROOM_OFFSETS, apply_action, coord, object_class,
                                parse_state, scene_number)

SOURCES = ("synthetic", "ai2thor")
FORMAT_VERSION = 1
FILES = ("metadata.json", "grid.json", "graph.json", "visible_object_map.json", "features.hdf5")
EMBEDDINGS_FILE = "embeddings.hdf5"
_NUM = r"[+-]?\d+(\.\d+)?"
OBJECT_ID = re.compile(rf"^([A-Za-z][A-Za-z0-9_]*)\|{_NUM}\|{_NUM}\|{_NUM}(\|[^|]+)*$")  # THOR may append |Part


class NavSceneError(ConfigError):
    """A missing or malformed navigation scene or embedding file; one line naming it."""


ROOT = Path(__file__).resolve().parents[2]


def data_dir(nav) -> Path:
    """env.navigation.data_dir, relative to the repository unless absolute."""
    path = Path(nav.data_dir)
    return path if path.is_absolute() else ROOT / path


# ---- loading ---------------------------------------------------------------------------------
@dataclass
class NavScene:
    """A loaded, validated scene: states indexed 0..N-1, features in memory, moves as a table."""
    name: str
    number: int                     # the FloorPlan number: StepResult.level_seed
    room_type: str
    states: list                    # state strings, index = state id
    features: np.ndarray            # [N, C, H, W] float16
    transitions: np.ndarray         # [N, len(ACTIONS)] int64 next state id (blocked / Done: itself)
    visible: dict                   # class name -> sorted int64 array of state ids seeing an instance
    objects: dict                   # objectId -> int64 array of state ids it is visible from
    metadata: dict = field(default_factory=dict)

    def distances(self, target_class: str) -> np.ndarray:
        """Shortest path in actions from every state to a state seeing `target_class` (int64,
        -1 where unreachable): multi-source breadth-first search over the reversed moves."""
        n = len(self.states)
        dist = np.full(n, -1, dtype=np.int64)
        frontier = np.zeros(n, dtype=bool)
        frontier[self.visible[target_class]] = True
        moves = self.transitions[:, :DONE]
        d = 0
        while frontier.any():
            dist[frontier] = d
            frontier = np.isin(moves, np.flatnonzero(frontier)).any(1) & (dist < 0)
            d += 1
        return dist


def _read_json(path: Path):
    if not path.is_file():
        raise NavSceneError(f"{path}: missing (a scene folder holds {', '.join(FILES)})")
    try:
        return json.loads(path.read_text())
    except (json.JSONDecodeError, UnicodeDecodeError) as exc:
        raise NavSceneError(f"{path}: not valid JSON ({exc})") from None


def _check_metadata(path: Path, meta) -> tuple:
    if not isinstance(meta, dict):
        raise NavSceneError(f"{path}: must be a JSON object")
    for key in ("scene_name", "room_type", "feature_shape", "source", "grid_size"):
        if key not in meta:
            raise NavSceneError(f"{path}: missing key {key!r}")
    if meta["room_type"] not in ROOM_OFFSETS:
        raise NavSceneError(f"{path}: room_type={meta['room_type']!r}; allowed: {', '.join(ROOM_OFFSETS)}")
    if meta["source"] not in SOURCES:
        raise NavSceneError(f"{path}: source={meta['source']!r}; allowed: {', '.join(SOURCES)}")
    shape = meta["feature_shape"]
    if not (isinstance(shape, list) and len(shape) == 3 and all(type(s) is int and s > 0 for s in shape)):
        raise NavSceneError(f"{path}: feature_shape={shape!r} must be three positive ints [C, H, W]")
    if not (isinstance(meta["grid_size"], (int, float)) and meta["grid_size"] > 0):
        raise NavSceneError(f"{path}: grid_size={meta['grid_size']!r} must be a positive number")
    return tuple(shape)


def _check_grid(path: Path, grid) -> set:
    if not isinstance(grid, list) or not grid:
        raise NavSceneError(f"{path}: must be a non-empty list of {{x, y, z}} points")
    points = set()
    for i, p in enumerate(grid):
        if not (isinstance(p, dict) and all(isinstance(p.get(k), (int, float)) for k in "xyz")):
            raise NavSceneError(f"{path}: point {i} ({p!r}) is not an {{x, y, z}} object of numbers")
        points.add((coord(p["x"]), coord(p["z"])))
    return points


def _check_graph(path: Path, data, points: set, grid_size: float) -> tuple[list, np.ndarray]:
    if not isinstance(data, dict) or not isinstance(data.get("nodes"), list):
        raise NavSceneError(f"{path}: not networkx node_link_data (needs 'nodes' and 'links' lists)")
    if data.get("directed") is not True:
        raise NavSceneError(f"{path}: the graph must be directed (\"directed\": true)")
    links = data.get("links", data.get("edges"))
    if not isinstance(links, list):
        raise NavSceneError(f"{path}: not networkx node_link_data (needs 'nodes' and 'links' lists)")
    states = [n.get("id") if isinstance(n, dict) else None for n in data["nodes"]]
    index = {}
    for s in states:
        try:
            x, z, _, _ = parse_state(s)
        except (ValueError, TypeError) as exc:
            raise NavSceneError(f"{path}: bad node: {exc}") from None
        if (coord(x), coord(z)) not in points:
            raise NavSceneError(f"{path}: node {s!r} is at a position missing from grid.json")
        if s in index:
            raise NavSceneError(f"{path}: node {s!r} appears twice")
        index[s] = len(index)
    if not states:
        raise NavSceneError(f"{path}: the graph has no nodes")
    trans = np.tile(np.arange(len(states), dtype=np.int64)[:, None], (1, len(ACTIONS)))
    seen = set()
    for e in links:
        src, dst, action = (e.get("source"), e.get("target"), e.get("action")) if isinstance(e, dict) else (None,) * 3
        if src not in index or dst not in index:
            raise NavSceneError(f"{path}: edge {src!r} -> {dst!r} goes to or from an unknown node")
        if action not in MOVES:
            raise NavSceneError(f"{path}: edge {src} -> {dst} has action {action!r}; allowed: {', '.join(MOVES)}")
        expected = apply_action(src, action, grid_size)
        if expected != dst:
            raise NavSceneError(f"{path}: edge {src} -> {dst} is labelled {action}, which leads to {expected}")
        if (src, action) in seen:
            raise NavSceneError(f"{path}: two {action} edges leave {src}")
        seen.add((src, action))
        trans[index[src], ACTIONS.index(action)] = index[dst]
    return states, trans


def _check_visible(path: Path, vis, index: dict) -> dict:
    if not isinstance(vis, dict):
        raise NavSceneError(f"{path}: must map objectId -> list of states")
    objects = {}
    for oid, where in vis.items():
        if not OBJECT_ID.match(oid):
            raise NavSceneError(f"{path}: {oid!r} is not a THOR objectId 'Class|+x.xx|+y.yy|+z.zz'")
        if not isinstance(where, list):
            raise NavSceneError(f"{path}: {oid} must map to a list of states")
        unknown = [s for s in where if s not in index]
        if unknown:
            raise NavSceneError(f"{path}: {oid} is visible from unknown state {unknown[0]!r} (not a graph node)")
        objects[oid] = np.array(sorted(index[s] for s in set(where)), dtype=np.int64)
    return objects


def _read_features(path: Path, states: list, shape: tuple, read: bool = True) -> np.ndarray | None:
    if not path.is_file():
        raise NavSceneError(f"{path}: missing (a scene folder holds {', '.join(FILES)})")
    out = np.empty((len(states), *shape), dtype=np.float16)
    buf32 = np.empty(shape, dtype=np.float32)
    try:
        with h5py.File(path, "r") as f:  # h5py's low-level calls: ~10x faster per small dataset
            for i, s in enumerate(states):
                try:
                    ds = h5py.h5d.open(f.id, s.encode())
                except KeyError:
                    raise NavSceneError(f"{path}: no feature dataset for graph node {s!r}") from None
                if ds.shape != shape:
                    raise NavSceneError(f"{path}: dataset {s!r} has shape {ds.shape}, "
                                        f"metadata.json says feature_shape {list(shape)}")
                if ds.dtype not in (np.float16, np.float32):
                    raise NavSceneError(f"{path}: dataset {s!r} is {ds.dtype}; allowed: float16, float32")
                if read and ds.dtype == np.float16:
                    ds.read(h5py.h5s.ALL, h5py.h5s.ALL, out[i])
                elif read:
                    ds.read(h5py.h5s.ALL, h5py.h5s.ALL, buf32)
                    out[i] = buf32
    except OSError as exc:
        raise NavSceneError(f"{path}: not a readable HDF5 file ({str(exc).splitlines()[0]})") from None
    if not read:
        return None
    if not np.isfinite(out).all():
        raise NavSceneError(f"{path}: features hold nan or inf (float16 overflow?)")
    return out


def load_scene(folder, read_features: bool = True) -> NavScene:
    """Read and validate one scene folder (see the module docstring); NavSceneError if anything is off.
    read_features=False: check the feature datasets' presence, shapes and dtypes only (features None)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise NavSceneError(f"{folder}: scene folder does not exist")
    meta_path = folder / "metadata.json"
    meta = _read_json(meta_path)
    shape = _check_metadata(meta_path, meta)
    points = _check_grid(folder / "grid.json", _read_json(folder / "grid.json"))
    states, trans = _check_graph(folder / "graph.json", _read_json(folder / "graph.json"), points,
                                 float(meta["grid_size"]))
    index = {s: i for i, s in enumerate(states)}
    objects = _check_visible(folder / "visible_object_map.json",
                             _read_json(folder / "visible_object_map.json"), index)
    features = _read_features(folder / "features.hdf5", states, shape, read_features)
    visible: dict = {}
    for oid, where in objects.items():
        visible.setdefault(object_class(oid), []).append(where)
    visible = {c: np.unique(np.concatenate(v)) for c, v in sorted(visible.items())}
    return NavScene(str(meta["scene_name"]), scene_number(meta["scene_name"]), meta["room_type"], states,
                    features, trans, visible, objects, meta)


def read_metadata(folder) -> dict:
    """A scene's validated metadata.json alone (cheap: for shapes and provenance)."""
    path = Path(folder) / "metadata.json"
    meta = _read_json(path)
    _check_metadata(path, meta)
    return meta


def embeddings_attrs(path) -> dict:
    with h5py.File(path, "r") as f:
        return dict(f.attrs)


def load_embeddings(path, classes=None) -> dict:
    """class name -> float32 [D] from an embeddings HDF5 file; every class in `classes` must be there."""
    path = Path(path)
    if not path.is_file():
        raise NavSceneError(f"{path}: embeddings file missing (one dataset per object class)")
    try:
        with h5py.File(path, "r") as f:
            wanted = sorted(f.keys()) if classes is None else sorted(set(classes))
            missing = [c for c in wanted if c not in f]
            if missing:
                raise NavSceneError(f"{path}: no embedding for target class {missing[0]!r} "
                                    f"({len(missing)} missing)")
            out = {c: np.asarray(f[c][()], dtype=np.float32) for c in wanted}
    except OSError as exc:
        raise NavSceneError(f"{path}: not a readable HDF5 file ({str(exc).splitlines()[0]})") from None
    dims = {v.shape for v in out.values()}
    if len(dims) > 1 or any(len(d) != 1 for d in dims):
        raise NavSceneError(f"{path}: embeddings must all be 1-D of one size, got shapes {sorted(dims)}")
    return out


# ---- writing ---------------------------------------------------------------------------------
def _temp_sibling(target: Path) -> Path:
    return target.parent / f".{target.name}.tmp-{uuid.uuid4().hex[:8]}"


def write_scene(folder, *, grid: list, graph, visible: dict, features: dict, metadata: dict,
                overwrite: bool = False) -> Path:
    """Write a scene folder atomically and return it: everything goes into a temp folder beside
    `folder`, is loaded back through `load_scene` (so nothing invalid is ever published), and
    is renamed into place. `graph`: a networkx DiGraph; `visible`: objectId -> states;
    `features`: state -> [C, H, W] array. If `folder` exists: FileExistsError unless `overwrite`
    (a concurrent writer that got there first leaves its scene in place)."""
    folder = Path(folder)
    if folder.exists() and not overwrite:
        raise FileExistsError(f"{folder}: scene folder exists")
    folder.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_sibling(folder)
    try:
        tmp.mkdir()
        meta = {"format_version": FORMAT_VERSION, "grid_size": GRID_SIZE, **metadata}
        (tmp / "metadata.json").write_text(json.dumps(meta, indent=1, sort_keys=True))
        (tmp / "grid.json").write_text(json.dumps(grid))
        (tmp / "graph.json").write_text(json.dumps(nx.node_link_data(graph, edges="links")))
        (tmp / "visible_object_map.json").write_text(json.dumps({k: sorted(v) for k, v in visible.items()}))
        with h5py.File(tmp / "features.hdf5", "w") as f:
            for state, value in features.items():
                value = np.asarray(value)
                if value.dtype in (np.float16, np.float32) and not np.isfinite(value).all():
                    raise NavSceneError(f"{tmp / 'features.hdf5'}: features hold nan or inf ({state})")
                f.create_dataset(state, data=value)
        load_scene(tmp, read_features=False)  # the values were checked above
        if folder.exists():  # overwrite: move the old one aside first, so a failure loses nothing
            old = _temp_sibling(folder)
            os.rename(folder, old)
            os.rename(tmp, folder)
            shutil.rmtree(old, ignore_errors=True)
        else:
            os.rename(tmp, folder)  # fails if another writer published it meanwhile
    finally:
        if tmp.exists():
            shutil.rmtree(tmp, ignore_errors=True)
    return folder


def write_embeddings(path, embeddings: dict, attrs: dict | None = None) -> Path:
    """class name -> 1-D vector, written to a temp file and renamed over `path`; `attrs`: file
    attributes recording where the vectors come from."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = _temp_sibling(path)
    try:
        with h5py.File(tmp, "w") as f:
            for cls, vec in sorted(embeddings.items()):
                f.create_dataset(cls, data=np.asarray(vec, dtype=np.float32))
            f.attrs.update(attrs or {})
        os.replace(tmp, path)
    finally:
        if tmp.exists():
            tmp.unlink()
    return path
