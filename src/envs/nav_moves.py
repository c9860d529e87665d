"""States, moves and THOR scene names of the offline navigation scenes (src/envs/nav_scenes.py).

Moves (THOR's conventions, SAVN's offline controller): rotation 0 faces +z, 90 faces +x;
MoveAhead moves one grid cell along each non-zero axis of the facing direction (so diagonal
moves cover 0.25*sqrt(2) m); RotateLeft/Right turn 45 degrees; LookDown/LookUp switch the
camera horizon between 0 and 30 degrees (down is positive). A move without an edge is blocked.
"""
from __future__ import annotations

import networkx as nx
import numpy as np

ACTIONS = ("MoveAhead", "RotateLeft", "RotateRight", "LookUp", "LookDown", "Done")
MOVES = ACTIONS[:5]
DONE = ACTIONS.index("Done")
ROTATIONS = tuple(range(0, 360, 45))
HORIZONS = (0, 30)
GRID_SIZE = 0.25
ROOM_OFFSETS = {"kitchen": 0, "living_room": 200, "bedroom": 300, "bathroom": 400}


def coord(v: float) -> str:
    """Metres as state strings write them: 2 decimals, never "-0.00"."""
    return f"{round(float(v), 2) + 0.0:.2f}"  # + 0.0: no "-0.00"


def state_key(x: float, z: float, rotation: int, horizon: int) -> str:
    return f"{coord(x)}|{coord(z)}|{int(rotation)}|{int(horizon)}"


def parse_state(key: str) -> tuple[float, float, int, int]:
    """(x, z, rotation, horizon) of a state string; ValueError if it is not one."""
    parts = str(key).split("|")
    if len(parts) != 4:
        raise ValueError(f"state {key!r} is not 'x|z|rotation|horizon'")
    x, z, rot, hor = float(parts[0]), float(parts[1]), int(parts[2]), int(parts[3])
    if rot not in ROTATIONS or hor not in HORIZONS:
        raise ValueError(f"state {key!r}: rotation must be one of {ROTATIONS}, horizon one of {HORIZONS}")
    return x, z, rot, hor


def ahead(rotation: int) -> tuple[int, int]:
    """Grid steps (dx, dz) of MoveAhead facing `rotation` (0: +z, 90: +x)."""
    r = np.deg2rad(rotation)
    return int(np.rint(np.sin(r))), int(np.rint(np.cos(r)))


def apply_action(key: str, action: str, grid_size: float = GRID_SIZE) -> str | None:
    """The state a move leads to if it is not blocked (None: the move cannot exist, e.g. LookUp at
    horizon 0). Done leaves the state unchanged."""
    x, z, rot, hor = parse_state(key)
    if action == "MoveAhead":
        dx, dz = ahead(rot)
        return state_key(x + dx * grid_size, z + dz * grid_size, rot, hor)
    if action in ("RotateLeft", "RotateRight"):
        return state_key(x, z, (rot + (45 if action == "RotateRight" else -45)) % 360, hor)
    if action == "LookDown":
        return state_key(x, z, rot, 30) if hor == 0 else None
    if action == "LookUp":
        return state_key(x, z, rot, 0) if hor == 30 else None
    if action == "Done":
        return key
    raise ValueError(f"unknown action {action!r}; actions: {', '.join(ACTIONS)}")


def motion_graph(points, grid_size: float = GRID_SIZE):
    """The DiGraph of every state at the reachable (x, z) `points` and its legal moves: turns and
    horizon changes always; MoveAhead when the cell ahead is reachable and, for a diagonal move,
    both cells beside the diagonal are too (no cutting past a blocked corner)."""
    reach = {(coord(x), coord(z)) for x, z in points}
    graph = nx.DiGraph()
    for x, z in sorted(reach, key=lambda p: (float(p[0]), float(p[1]))):
        for rot in ROTATIONS:
            for hor in HORIZONS:
                graph.add_node(state_key(float(x), float(z), rot, hor))
    for node in list(graph.nodes):
        x, z, rot, _ = parse_state(node)
        for action in MOVES:
            nxt = apply_action(node, action, grid_size)
            if nxt is None:
                continue
            if action == "MoveAhead":
                dx, dz = ahead(rot)
                cells = [(x + dx * grid_size, z + dz * grid_size)]
                if dx and dz:
                    cells += [(x + dx * grid_size, z), (x, z + dz * grid_size)]
                if not all((coord(cx), coord(cz)) in reach for cx, cz in cells):
                    continue
            graph.add_edge(node, nxt, action=action)
    return graph


def object_class(object_id: str) -> str:
    return str(object_id).split("|", 1)[0]


def object_id(cls: str, x: float, y: float, z: float) -> str:
    return f"{cls}|{x:+.2f}|{y:+.2f}|{z:+.2f}"


def scene_name(room_type: str, index: int) -> str:
    """THOR's name of scene `index` (1-based) of a room type: FloorPlan{offset + index}."""
    return f"FloorPlan{ROOM_OFFSETS[room_type] + int(index)}"


def scene_number(name: str) -> int:
    return int(str(name).removeprefix("FloorPlan").split("_")[0])


def room_type_of(number: int) -> str:
    """THOR's room type of FloorPlan{number}: 1-99 kitchen, 201- living room, 301- bedroom, 401- bathroom."""
    for room_type, offset in ROOM_OFFSETS.items():
        if 0 < int(number) - offset < 100:
            return room_type
    raise ValueError(f"FloorPlan{number} is not a THOR room (1-99, 201-299, 301-399, 401-499)")
