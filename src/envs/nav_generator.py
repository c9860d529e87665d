"""Synthetic AI2-THOR-like rooms in the offline scene format (src/envs/nav_scenes.py).

A stand-in for THOR + ResNet-18 + GloVe where the simulator cannot run. Each scene is a
rectangular room of one of THOR's four types, furnished from a per-type catalogue (classes typical
of the type, several shared across types, SAVN's target classes among them), as axis-aligned
boxes on a voxel grid (0.125 m across, 0.1 m up). Agent positions lie on a 0.25 m grid; one is
reachable when the agent's disc (radius 0.15 m) touches no floor furniture, and the largest
connected set is kept. Moves follow `motion_graph` (the THOR dump tool uses the same).

Visibility (as THOR's `visible` with visibilityDistance 1.5): an object is visible from a state
when one of its sample points (voxel centres) lies within 1.5 m of the camera (height 1.5 m),
inside the 90 x 90 degree field of view (rotation +- 45 degrees across; the camera pitched down
by the horizon, +- 45 degrees up and down), and the straight line to it crosses no other
object's voxel.
Features: an egocentric polar "image" of the view cone (14 angle bins across the 90 degrees x
14 distance bins up to 2 m): per bin, the class colour of the highest thing the camera sees
there (within the horizon-dependent vertical view; walls, floor; hidden behind nearer, taller
things: blank) times the scene's lighting, its height, and whether the bin is inside the room;
passed through a FIXED random conv extractor (seeded, 3x3 conv + ReLU, 3x3 stride-2 conv + ReLU)
to C x 7 x 7, stored float16 (C = 32 by default: 3 KiB a state; 512 gives ResNet-18's shape).
Embeddings: seeded random unit vectors (300-d), one per class, standing in for GloVe.
"""
from __future__ import annotations

import multiprocessing
import zlib
from concurrent.futures import ProcessPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from src.envs import nav_moves as nm
from src.envs import nav_scenes as ns
from src.envs.nav_catalogue import ALL_CLASSES, CATALOGUE, SURFACES, F, W

GENERATOR_NAME, GENERATOR_VERSION = "src.envs.nav_generator", 1
VOXEL, LAYER, ROOM_HEIGHT = 0.125, 0.1, 2.5
CAMERA_HEIGHT, FOV, VISIBILITY_DISTANCE, AGENT_RADIUS = 1.5, 90.0, 1.5, 0.15
MAP_BINS, MAP_RANGE, COLOUR_DIMS = 14, 2.0, 8
EMBEDDING_DIM = 300
ROOM_SIZES = (2.0, 2.25, 2.5, 2.75)  # metres per side: 7-10 grid positions across, before furniture
MIN_POSITIONS = 12

@dataclass
class Room:
    room_type: str
    size: tuple                     # (Lx, Lz) metres
    boxes: list                     # (class, (i0, i1, k0, k1, j0, j1)): voxels x, y(layers), z; half-open
    voxels: np.ndarray              # [nx, ny, nz] int: 1 + index into boxes, 0 empty
    positions: list = field(default_factory=list)   # reachable (x, z)
    brightness: float = 1.0

    def box_metres(self, b: int) -> np.ndarray:
        i0, i1, k0, k1, j0, j1 = self.boxes[b][1]
        return np.array([i0 * VOXEL, i1 * VOXEL, k0 * LAYER, k1 * LAYER, j0 * VOXEL, j1 * VOXEL])

    def object_ids(self) -> list:
        out = []
        for b, (cls, _) in enumerate(self.boxes):
            x0, x1, y0, y1, z0, z1 = self.box_metres(b)
            out.append(nm.object_id(cls, (x0 + x1) / 2, (y0 + y1) / 2, (z0 + z1) / 2))
        return out

    def sample_points(self, b: int, limit: int = 24) -> np.ndarray:
        """[Q, 3] (x, y, z) voxel centres of object b, evenly thinned to at most `limit`."""
        i, k, j = np.nonzero(self.voxels == b + 1)
        pts = np.stack([(i + 0.5) * VOXEL, (k + 0.5) * LAYER, (j + 0.5) * VOXEL], 1)
        return pts[np.linspace(0, len(pts) - 1, min(limit, len(pts))).astype(int)] if len(pts) else pts


# ---- rooms -------------------------------------------------------------------------------------
def _overlap(a, b) -> bool:
    return all(a[2 * d] < b[2 * d + 1] and b[2 * d] < a[2 * d + 1] for d in range(3))


def build_room(room_type: str, rng: np.random.Generator) -> Room:
    """A furnished room with at least MIN_POSITIONS connected reachable positions."""
    for _ in range(50):
        room = _try_room(room_type, rng)
        if len(room.positions) >= MIN_POSITIONS:
            return room
    raise RuntimeError(f"could not furnish a {room_type} with {MIN_POSITIONS} reachable positions")


def _try_room(room_type: str, rng: np.random.Generator) -> Room:
    Lx, Lz = (float(rng.choice(ROOM_SIZES)) for _ in range(2))
    nx, nz, ny = round(Lx / VOXEL), round(Lz / VOXEL), round(ROOM_HEIGHT / LAYER)
    boxes: list = []

    def free(box) -> bool:
        return all(not _overlap(box, other) for _, other in boxes)

    for kind, cls, across, depth, height, count, where in CATALOGUE[room_type]:
        for _ in range(int(rng.integers(count[0], count[1] + 1))):
            for _attempt in range(30):
                w, d = int(rng.integers(across[0], across[1] + 1)), int(rng.integers(depth[0], depth[1] + 1))
                if kind == F:
                    box = _floor_box(rng, nx, nz, w, d, height, against_wall=where)
                elif kind == W:
                    box = _wall_box(rng, nx, nz, w, height)
                else:
                    supports = [b for c, b in boxes if c in where]
                    if not supports:
                        break
                    s = supports[int(rng.integers(len(supports)))]
                    if s[1] - s[0] < w or s[5] - s[4] < d:
                        w, d = min(w, s[1] - s[0]), min(d, s[5] - s[4])
                    i0 = int(rng.integers(s[0], s[1] - w + 1))
                    j0 = int(rng.integers(s[4], s[5] - d + 1))
                    box = (i0, i0 + w, s[3], min(ny, s[3] + height), j0, j0 + d)
                if box is not None and free(box):
                    boxes.append((cls, box))
                    break
    voxels = np.zeros((nx, ny, nz), dtype=np.int32)
    for b, (_, (i0, i1, k0, k1, j0, j1)) in enumerate(boxes):
        voxels[i0:i1, k0:k1, j0:j1] = b + 1
    room = Room(room_type, (Lx, Lz), boxes, voxels, brightness=float(rng.uniform(0.8, 1.2)))
    room.positions = _reachable(room)
    return room


def _floor_box(rng, nx, nz, w, d, height, against_wall: bool):
    if against_wall:
        side = int(rng.integers(4))
        along, deep = (nx, nz) if side < 2 else (nz, nx)
        if w > along or d > deep:
            return None
        a0 = int(rng.integers(0, along - w + 1))
        b0 = 0 if side % 2 == 0 else deep - d
        return (a0, a0 + w, 0, height, b0, b0 + d) if side < 2 else (b0, b0 + d, 0, height, a0, a0 + w)
    if nx - 4 < w or nz - 4 < d:
        return None
    i0, j0 = int(rng.integers(2, nx - 2 - w + 1)), int(rng.integers(2, nz - 2 - d + 1))
    return (i0, i0 + w, 0, height, j0, j0 + d)


def _wall_box(rng, nx, nz, w, layers):
    side = int(rng.integers(4))
    along = nx if side < 2 else nz
    a0 = int(rng.integers(0, along - w + 1))
    k0, k1 = layers
    if side < 2:
        j = 0 if side == 0 else nz - 1
        return (a0, a0 + w, k0, k1, j, j + 1)
    i = 0 if side == 2 else nx - 1
    return (i, i + 1, k0, k1, a0, a0 + w)


def _reachable(room: Room) -> list:
    """The largest 4-connected set of grid positions whose agent disc touches no floor box."""
    Lx, Lz = room.size
    xs = [nm.GRID_SIZE * i for i in range(1, round(Lx / nm.GRID_SIZE))]
    zs = [nm.GRID_SIZE * j for j in range(1, round(Lz / nm.GRID_SIZE))]
    floor = [room.box_metres(b) for b, (_, box) in enumerate(room.boxes) if box[2] == 0]
    ok = set()
    for x in xs:
        for z in zs:
            if all(np.hypot(max(b[0] - x, 0, x - b[1]), max(b[4] - z, 0, z - b[5])) >= AGENT_RADIUS for b in floor):
                ok.add((round(x, 2), round(z, 2)))
    best: set = set()
    seen: set = set()
    for p in sorted(ok):
        if p in seen:
            continue
        comp, stack = set(), [p]
        while stack:
            q = stack.pop()
            if q in comp:
                continue
            comp.add(q)
            for dx, dz in ((1, 0), (-1, 0), (0, 1), (0, -1)):
                n = (round(q[0] + dx * nm.GRID_SIZE, 2), round(q[1] + dz * nm.GRID_SIZE, 2))
                if n in ok and n not in comp:
                    stack.append(n)
        seen |= comp
        if len(comp) > len(best):
            best = comp
    return sorted(best)


# ---- visibility and features -------------------------------------------------------------------
def state_arrays(states: list) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    x, z, rot, hor = (np.array(v, dtype=np.float64) for v in zip(*(nm.parse_state(s) for s in states)))
    return x, z, rot, hor


def in_view(x, z, rot, hor, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """For states [S] and points [Q, 3]: ([S, Q] inside the field of view and within the
    visibility distance of the camera, [S, Q] camera-to-point distance)."""
    dx, dz = pts[None, :, 0] - x[:, None], pts[None, :, 2] - z[:, None]
    dy = pts[None, :, 1] - CAMERA_HEIGHT
    flat = np.hypot(dx, dz)
    dist = np.sqrt(flat ** 2 + dy ** 2)
    yaw = (np.rad2deg(np.arctan2(dx, dz)) - rot[:, None] + 180.0) % 360.0 - 180.0
    pitch = np.rad2deg(np.arctan2(dy, flat)) + hor[:, None]   # 0 at the view centre
    half = FOV / 2 + 1e-9
    return (dist <= VISIBILITY_DISTANCE) & (np.abs(yaw) <= half) & (np.abs(pitch) <= half), dist


def visibility(room: Room, states: list) -> dict:
    """objectId -> states it is visible from (see the module docstring)."""
    x, z, rot, hor = state_arrays(states)
    nx, ny, nz = room.voxels.shape
    out = {}
    for b, oid in enumerate(room.object_ids()):
        pts = room.sample_points(b)
        cand, dist = in_view(x, z, rot, hor, pts)
        s_idx, q_idx = np.nonzero(cand)
        if len(s_idx) == 0:
            continue
        cam = np.stack([x[s_idx], np.full(len(s_idx), CAMERA_HEIGHT), z[s_idx]], 1)
        steps = np.arange(0.05, VISIBILITY_DISTANCE, 0.05)
        frac = steps[None, :] / dist[s_idx, q_idx][:, None]                   # [M, T]
        line = cam[:, None] + frac[..., None] * (pts[q_idx] - cam)[:, None]   # [M, T, 3]
        i = np.clip((line[..., 0] / VOXEL).astype(int), 0, nx - 1)
        k = np.clip((line[..., 1] / LAYER).astype(int), 0, ny - 1)
        j = np.clip((line[..., 2] / VOXEL).astype(int), 0, nz - 1)
        owner = room.voxels[i, k, j]
        blocked = ((owner != 0) & (owner != b + 1) & (frac < 1.0)).any(1)
        seen = np.zeros(len(states), dtype=bool)
        seen[s_idx[~blocked]] = True
        if seen.any():
            out[oid] = [states[s] for s in np.flatnonzero(seen)]
    return out


def class_colours(seed: int, classes=ALL_CLASSES + SURFACES) -> dict:
    """A fixed colour vector per class (the same in every scene of a seed)."""
    return {c: np.abs(np.random.default_rng([seed, zlib.crc32(c.encode())]).standard_normal(COLOUR_DIMS))
            for c in classes}


def view_images(room: Room, states: list, colours: dict) -> np.ndarray:
    """[S, COLOUR_DIMS + 2, MAP_BINS, MAP_BINS] egocentric polar images (rows: distance, cols: angle;
    channels: class colour x lighting, height of what is seen, inside the room)."""
    x, z, rot, hor = state_arrays(states)
    nx, ny, nz = room.voxels.shape
    B = MAP_BINS  # the shapes below: S states, B bins
    ang = np.deg2rad(rot[:, None] + (np.arange(B) + 0.5) / B * FOV - FOV / 2)      # [S, B]
    d = (np.arange(B) + 0.5) / B * MAP_RANGE                                       # [B]
    px = x[:, None, None] + d[None, :, None] * np.sin(ang)[:, None, :]            # [S, B(d), B(a)]
    pz = z[:, None, None] + d[None, :, None] * np.cos(ang)[:, None, :]
    inside = (px >= 0) & (px < room.size[0]) & (pz >= 0) & (pz < room.size[1])
    i = np.clip((px / VOXEL).astype(int), 0, nx - 1)
    j = np.clip((pz / VOXEL).astype(int), 0, nz - 1)
    cols = room.voxels[i, :, j]                                                    # [S, B, B, ny]
    h = np.deg2rad(hor)[:, None, None]
    lo = CAMERA_HEIGHT + d[None, :, None] * np.tan(-(h + np.deg2rad(FOV / 2)))
    hi = CAMERA_HEIGHT + d[None, :, None] * np.tan(np.deg2rad(FOV / 2) - h)
    layer_y = (np.arange(ny) + 0.5) * LAYER
    band = (layer_y >= lo[..., None]) & (layer_y <= hi[..., None]) & (cols > 0)
    top = np.where(band.any(-1), ny - 1 - np.argmax(band[..., ::-1], -1), -1)     # highest seen layer
    owner = np.where(top >= 0, np.take_along_axis(cols, np.maximum(top, 0)[..., None], -1)[..., 0], 0)
    height = np.where(top >= 0, (top + 1) * LAYER, 0.0)
    names = [c for c, _ in room.boxes]
    lut = np.stack([np.zeros(COLOUR_DIMS)] + [colours[c] for c in names])           # owner -> colour
    colour = lut[owner]
    floor_seen = (lo <= 0) & (top < 0) & inside
    colour[floor_seen] = colours["Floor"]
    colour[~inside] = colours["Wall"]
    height = np.where(~inside, ROOM_HEIGHT, height)
    # occlusion along each angle column: hidden if a nearer bin's top rises above the sight line
    sight = CAMERA_HEIGHT + (height[:, None, :, :] - CAMERA_HEIGHT) * (d[None, :, None, None] / d[None, None, :, None])
    nearer = np.tril(np.ones((B, B), dtype=bool), -1)[None, :, :, None]            # [1, r, r', 1]: r' < r
    hidden = (nearer & (height[:, None, :, :] > sight + 1e-9)).any(2) & (height > 0)
    colour[hidden] = 0.0
    height = np.where(hidden, 0.0, height)
    img = np.concatenate([colour * room.brightness, (height / ROOM_HEIGHT)[..., None],
                          inside[..., None].astype(np.float64)], -1)
    return img.transpose(0, 3, 1, 2).astype(np.float32)


def extract(images: np.ndarray, channels: int, seed: int) -> np.ndarray:
    """The fixed random conv extractor: [S, c, 14, 14] -> [S, channels, 7, 7] float16."""
    import torch  # lazy: only to extract features; make_nav_scenes' one-line errors come before torch loads
    import torch.nn.functional as tf  # lazy, as torch

    gen = torch.Generator().manual_seed(int(seed))
    cin, hidden = images.shape[1], 32
    w1 = torch.randn(hidden, cin, 3, 3, generator=gen) * np.sqrt(2.0 / (cin * 9))
    w2 = torch.randn(channels, hidden, 3, 3, generator=gen) * np.sqrt(2.0 / (hidden * 9))
    with torch.no_grad():
        h = tf.relu(tf.conv2d(torch.from_numpy(images), w1, padding=1))
        out = tf.relu(tf.conv2d(h, w2, stride=2, padding=1))
    return out.numpy().astype(np.float16)


def room_for(room_type: str, index: int, seed: int = 0) -> Room:
    """The room of scene `index` of `room_type`: a function of (seed, FloorPlan number) alone."""
    return build_room(room_type, np.random.default_rng([seed, nm.scene_number(nm.scene_name(room_type, index))]))


def make_scene(out_dir, room_type: str, index: int, seed: int = 0, channels: int = 32) -> Path:
    """Generate scene `index` (1-based) of `room_type` into out_dir/FloorPlan{n}, through write_scene."""
    name = nm.scene_name(room_type, index)
    room = room_for(room_type, index, seed)
    graph = nm.motion_graph(room.positions)
    states = list(graph.nodes)
    feats = extract(view_images(room, states, class_colours(seed)), channels, seed)
    meta = {"scene_name": name, "room_type": room_type, "source": "synthetic",
            "feature_shape": list(feats.shape[1:]), "feature_dtype": "float16",
            "grid_size": nm.GRID_SIZE, "visibility_distance": VISIBILITY_DISTANCE,
            "generator": {"name": GENERATOR_NAME, "version": GENERATOR_VERSION, "seed": int(seed),
                          "feature_channels": int(channels), "room_size_m": list(room.size)}}
    grid = [{"x": x, "y": 0.9, "z": z} for x, z in room.positions]
    return ns.write_scene(Path(out_dir) / name, grid=grid, graph=graph, visible=visibility(room, states),
                          features=dict(zip(states, feats)), metadata=meta)


def make_embeddings(path, seed: int = 0, classes=ALL_CLASSES, dim: int = EMBEDDING_DIM) -> Path:
    """Seeded random unit vectors per class (a stand-in for GloVe), written atomically."""
    vecs = {}
    for c in classes:
        v = np.random.default_rng([seed, 7, zlib.crc32(c.encode())]).standard_normal(dim)
        vecs[c] = v / np.linalg.norm(v)
    return ns.write_embeddings(path, vecs, attrs={"source": "random", "generator": GENERATOR_NAME, "seed": int(seed)})


def _make_if_missing(job: tuple) -> None:
    root, room_type, index, seed, channels = job
    folder = Path(root) / nm.scene_name(room_type, index)
    try:
        make_scene(root, room_type, index, seed, channels)
    except OSError:  # FileExistsError, or the rename lost a race: fine if the winner's scene is there
        if not (folder / "metadata.json").is_file():
            raise


def generator_settings(nav) -> dict:
    """What a synthetic scene must have been made with to be reused (bump GENERATOR_VERSION when
    the output of the same settings changes)."""
    return {"version": GENERATOR_VERSION, "seed": int(nav.generator_seed), "feature_channels": int(nav.feature_channels)}


def ensure_scenes(nav, data_dir=None, workers: int = 1, progress=None) -> list:
    """Make sure every configured scene (room_types x 1..train+val+test) and the embeddings exist
    under data_dir (default: nav.data_dir), generating the missing ones when nav.generate.
    Safe when processes race: each scene is published by one atomic rename; a loser drops its copy.
    workers > 1: generate in that many spawned processes. progress(done, total): before and per scene.
    Returns the scene folders. NavSceneError when scenes are missing and generation is off, or
    when existing synthetic scenes were made with other generator settings."""
    root = Path(data_dir if data_dir is not None else nav.data_dir)
    total = nav.train_scenes + nav.val_scenes + nav.test_scenes
    scenes = [(rt, i, root / nm.scene_name(rt, i)) for rt in nav.room_types for i in range(1, total + 1)]
    want = generator_settings(nav)
    missing = []
    for rt, i, f in scenes:
        if not (f / "metadata.json").is_file():
            missing.append((rt, i, f))
            continue
        meta = ns.read_metadata(f)
        gen = meta.get("generator", {})
        have = {k: gen.get(k) for k in want}
        if gen.get("name") == GENERATOR_NAME and have != want:
            raise ns.NavSceneError(f"{f}: made with generator settings {have}, the config asks for {want}; "
                                   f"use another env.navigation.data_dir or delete {root}")
    emb = root / ns.EMBEDDINGS_FILE
    if emb.is_file():
        attrs = ns.embeddings_attrs(emb)
        if attrs.get("generator") == GENERATOR_NAME and int(attrs.get("seed", -1)) != want["seed"]:
            raise ns.NavSceneError(f"{emb}: random embeddings of generator seed {attrs.get('seed')}, the config "
                                   f"asks for {want['seed']}; use another env.navigation.data_dir or delete {root}")
    if (missing or not emb.is_file()) and not nav.generate:
        what = missing[0][2] if missing else emb
        raise ns.NavSceneError(f"{what}: missing and env.navigation.generate=false; make scenes with "
                               f"python -m tools.make_nav_scenes --out {root} (or python -m tools.dump_thor_scenes)")
    jobs = [(str(root), rt, i, want["seed"], want["feature_channels"]) for rt, i, _ in missing]
    if jobs and progress:
        progress(0, len(jobs))
    if workers > 1 and len(jobs) >= 8:  # spawning workers costs seconds each
        with ProcessPoolExecutor(min(workers, len(jobs)), mp_context=multiprocessing.get_context("spawn")) as pool:
            for n, _ in enumerate(pool.map(_make_if_missing, jobs), 1):
                progress and progress(n, len(jobs))
    else:
        for n, job in enumerate(jobs, 1):
            _make_if_missing(job)
            progress and progress(n, len(jobs))
    if not emb.is_file():
        make_embeddings(emb, want["seed"])
    return [f for _, _, f in scenes]
