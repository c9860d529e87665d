"""Dump real AI2-THOR scenes into the offline navigation format (docs/navigation.md), SAVN-style.

    pip install -e '.[thor]' torchvision        # on a machine that can run the simulator
    python tools/dump_thor_scenes.py --out DIR [--scenes FloorPlan1 FloorPlan201 ...]
        [--scenes-per-split 20 5 5] [--room-types kitchen ...] [--start-timeout 120] [--batch 64]

Per scene: ai2thor.controller.Controller (platform CloudRendering, gridSize 0.25, rotateStepDegrees
45, visibilityDistance 1.5, fieldOfView 90, 300 x 300 frames) -> GetReachablePositions -> the motion
graph of src.envs.nav_scenes.motion_graph (the same moves as the synthetic scenes) -> a breadth-
first search over its states (8 rotations x horizons 0 and 30), teleporting to each and recording
the objects THOR reports visible and the frame -> ImageNet ResNet-18 (torchvision) layer4 features
512 x 7 x 7 -> `records_to_scene` -> src.envs.nav_scenes.write_scene. Embeddings: GloVe is not
bundled; pass --embeddings FILE (an HDF5 map class -> vector) to copy into DIR/embeddings.hdf5; without it,
seeded random unit vectors stand in (as for the synthetic scenes).
Where ai2thor or torchvision is missing, or the simulator does not start within --start-timeout
seconds (no GPU / Vulkan, no network to fetch the Unity build), it prints one 'error:' line and
exits 2 before writing anything.
"""
from __future__ import annotations

import importlib.util
import signal
import sys
from pathlib import Path

import networkx as nx
import numpy as np

from src.cli import ArgumentParser
from src.config.schema import NAV_ROOM_TYPES
from src.envs import nav_moves as nm
from src.envs import nav_scenes as ns
from src.envs.nav_generator import ALL_CLASSES, make_embeddings
from src.errors import ConfigError
from tools.cli import one_line_errors

FRAME = 300
CONTROLLER = dict(gridSize=nm.GRID_SIZE, rotateStepDegrees=45, visibilityDistance=1.5, fieldOfView=90,
                  width=FRAME, height=FRAME, snapToGrid=True)


class Refusal(ConfigError):
    """A reason to stop: one 'error:' line, exit 2."""


# ---- the pure part: BFS records -> the offline format ------------------------------------------
def state_of_event(event) -> str:
    """The state string of where an event's agent stands (position on the grid, rotation, horizon)."""
    agent = event.metadata["agent"]
    rot = int(round(agent["rotation"]["y"])) % 360
    return nm.state_key(agent["position"]["x"], agent["position"]["z"], rot, int(round(agent["cameraHorizon"])))


def records_to_scene(folder, scene_name: str, reachable: list, records: list, extractor: str = "resnet18-imagenet",
                     overwrite: bool = False) -> Path:
    """Write one scene from a breadth-first dump: `reachable` is GetReachablePositions' list of
    {x, y, z}; `records` a list of (event, features [C, H, W]) with THOR-like events (.metadata
    with "agent" {"position", "rotation", "cameraHorizon"} and "objects" [{"objectId", "visible"}]),
    one per state of the motion graph. NavSceneError if a record is off the graph or a state has none."""
    graph = nm.motion_graph([(p["x"], p["z"]) for p in reachable])
    features, visible = {}, {}
    for event, feats in records:
        state = state_of_event(event)
        if state not in graph:
            raise ns.NavSceneError(f"{scene_name}: a record at {state} is not a state of the reachable grid")
        features[state] = np.asarray(feats, dtype=np.float16)
        for obj in event.metadata["objects"]:
            if obj.get("visible"):
                visible.setdefault(obj["objectId"], []).append(state)
    missing = [s for s in graph.nodes if s not in features]
    if missing:
        raise ns.NavSceneError(f"{scene_name}: no record for state {missing[0]} ({len(missing)} of "
                               f"{graph.number_of_nodes()} states missing)")
    shape = next(iter(features.values())).shape
    number = nm.scene_number(scene_name)
    meta = {"scene_name": scene_name, "room_type": nm.room_type_of(number), "source": "ai2thor",
            "feature_shape": list(shape), "feature_dtype": "float16", "grid_size": nm.GRID_SIZE,
            "visibility_distance": CONTROLLER["visibilityDistance"],
            "generator": {"name": "tools/dump_thor_scenes.py", "extractor": extractor, **CONTROLLER}}
    grid = [{"x": float(p["x"]), "y": float(p.get("y", 0.0)), "z": float(p["z"])} for p in reachable]
    return ns.write_scene(folder, grid=grid, graph=graph, visible=visible, features=features, metadata=meta,
                          overwrite=overwrite)


# ---- the simulator part -------------------------------------------------------------------------
def resnet18_extractor(device: str = "cpu"):
    """frames [B, 300, 300, 3] uint8 -> [B, 512, 7, 7] float32: ImageNet ResNet-18 up to layer4."""
    require_modules()
    import torch  # lazy and optional: torchvision and ai2thor come with the [thor] extra, checked above
    import torchvision

    net = torchvision.models.resnet18(weights=torchvision.models.ResNet18_Weights.IMAGENET1K_V1)
    trunk = torch.nn.Sequential(*list(net.children())[:-2]).eval().to(device)
    mean = torch.tensor([0.485, 0.456, 0.406], device=device).view(1, 3, 1, 1)
    std = torch.tensor([0.229, 0.224, 0.225], device=device).view(1, 3, 1, 1)

    def extract(frames: np.ndarray) -> np.ndarray:
        with torch.no_grad():
            x = torch.from_numpy(np.ascontiguousarray(frames)).to(device).permute(0, 3, 1, 2).float() / 255.0
            x = torch.nn.functional.interpolate(x, size=(224, 224), mode="bilinear", align_corners=False)
            return trunk((x - mean) / std).cpu().numpy()
    return extract


def start_controller(timeout_s: int):
    require_modules()
    from ai2thor.controller import Controller  # lazy and optional, as in resnet18_extractor
    from ai2thor.platform import CloudRendering

    def _timeout(*_):
        raise TimeoutError(f"no simulator after {timeout_s} s")

    old = signal.signal(signal.SIGALRM, _timeout)
    signal.alarm(max(1, int(timeout_s)))
    try:
        return Controller(platform=CloudRendering, **CONTROLLER)
    except Exception as exc:  # missing Vulkan / GPU, failed download, timeout
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else ""
        raise Refusal(f"AI2-THOR did not start ({type(exc).__name__}: {first})") from None
    finally:
        signal.alarm(0)
        signal.signal(signal.SIGALRM, old)


def dump_scene(controller, extract, scene_name: str, out: Path, batch: int = 64) -> Path:
    """Breadth-first over the scene's motion graph: teleport to each state, keep its event and features."""
    controller.reset(scene=scene_name)
    event = controller.step(action="GetReachablePositions")
    reachable = event.metadata["actionReturn"]
    y = float(reachable[0]["y"])
    graph = nm.motion_graph([(p["x"], p["z"]) for p in reachable])
    start = next(iter(graph.nodes))
    order = list(nx.bfs_tree(graph, start))
    reached = set(order)
    order += [s for s in graph.nodes if s not in reached]  # positions the grid does not connect
    records, pending = [], []
    for state in order:
        x, z, rot, hor = nm.parse_state(state)
        ev = controller.step(action="Teleport", position=dict(x=x, y=y, z=z), rotation=dict(x=0, y=rot, z=0),
                             horizon=hor, standing=True)
        if not ev.metadata["lastActionSuccess"]:
            raise ns.NavSceneError(f"{scene_name}: cannot teleport to reachable state {state} "
                                   f"({ev.metadata.get('errorMessage', '')})")
        pending.append((_Snapshot(ev.metadata), ev.frame.copy()))
        if len(pending) == batch or state == order[-1]:
            feats = extract(np.stack([f for _, f in pending]))
            records += [(m, f) for (m, _), f in zip(pending, feats)]
            pending = []
    return records_to_scene(out / scene_name, scene_name, reachable, records)


class _Snapshot:
    """The part of an event the conversion reads (keeps frames out of memory)."""

    def __init__(self, metadata: dict):
        self.metadata = {"agent": metadata["agent"],
                         "objects": [{"objectId": o["objectId"], "visible": o["visible"]} for o in metadata["objects"]]}


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.dump_thor_scenes", description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True, help="data dir (env.navigation.data_dir)")
    p.add_argument("--scenes", nargs="+", default=None, help="FloorPlan names (default: all of --room-types)")
    p.add_argument("--room-types", nargs="+", default=list(NAV_ROOM_TYPES), choices=NAV_ROOM_TYPES, help="room types to dump")
    p.add_argument("--scenes-per-split", type=int, nargs=3, default=[20, 5, 5], metavar=("TRAIN", "VAL", "TEST"),
                   help="scenes per room type in each split (SAVN: 20 5 5)")
    p.add_argument("--embeddings", default=None, help="HDF5 map class -> vector (e.g. GloVe 300-d) to copy in")
    p.add_argument("--start-timeout", type=int, default=120, help="seconds to wait for the simulator")
    p.add_argument("--batch", type=int, default=64, help="frames per ResNet-18 batch")
    p.add_argument("--device", default="cpu", help="torch device of the extractor")
    args = p.parse_args(argv)
    if args.scenes is None:
        total = sum(args.scenes_per_split)
        if min(args.scenes_per_split) < 1 or total > 99:
            p.error("--scenes-per-split: each >= 1, sum <= 99")
        args.scenes = [nm.scene_name(rt, i) for rt in args.room_types for i in range(1, total + 1)]
    for name in args.scenes:
        try:
            nm.room_type_of(nm.scene_number(name))
        except ValueError:
            p.error(f"--scenes {name}: expected a THOR name FloorPlan<n>, n in 1-99, 201-299, 301-399 or 401-499")
    if args.start_timeout < 1 or args.batch < 1:
        p.error("--start-timeout and --batch must be >= 1")
    return args


def require_modules() -> None:
    """Fail fast, before anything slow, if the optional dependencies are missing."""
    if importlib.util.find_spec("ai2thor") is None:
        raise Refusal("ai2thor is not installed (pip install -e '.[thor]'); it also needs a machine that can run "
                      "the Unity simulator (CloudRendering: a GPU with Vulkan) and network access for its build")
    if importlib.util.find_spec("torchvision") is None:
        raise Refusal("torchvision is not installed (pip install torchvision): it provides the ImageNet "
                      "ResNet-18 whose 512 x 7 x 7 maps are the features")


@one_line_errors
def main(argv=None) -> int:
    args = parse_args(argv)
    out = Path(args.out)
    require_modules()
    emb = ns.load_embeddings(args.embeddings) if args.embeddings is not None else None
    controller = start_controller(args.start_timeout)
    extract = resnet18_extractor(args.device)
    classes = set()
    for name in args.scenes:
        if not (out / name / "metadata.json").is_file():
            dump_scene(controller, extract, name, out, args.batch)
        scene = ns.load_scene(out / name, read_features=False)
        classes |= set(scene.visible)
        print(f"{name}: {len(scene.states)} states, {len(scene.objects)} objects seen", file=sys.stderr)
    controller.stop()
    if emb is not None:
        ns.write_embeddings(out / ns.EMBEDDINGS_FILE, emb)
    elif not (out / ns.EMBEDDINGS_FILE).is_file():
        make_embeddings(out / ns.EMBEDDINGS_FILE, classes=sorted(classes | set(ALL_CLASSES)))
        print(f"note: no --embeddings given: wrote seeded random unit vectors (not GloVe) to "
              f"{out / ns.EMBEDDINGS_FILE}", file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
