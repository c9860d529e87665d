"""tools/dump_thor_scenes.py: the BFS-records -> offline format conversion through the real writer
(THOR-like fake events), and the CLI's fast exit 2 where the simulator is unavailable."""
import importlib.util
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from src.envs import nav_moves as nm
from src.envs import nav_scenes as ns
from tools import dump_thor_scenes as dump

ROOT = Path(__file__).resolve().parents[2]
REACHABLE = [{"x": x, "y": 0.9, "z": z} for x in (-1.25, -1.0) for z in (0.5, 0.75, 1.0)]
APPLE = "Apple|-01.75|+00.90|+00.62"
SINK = "Sink|-00.70|+00.93|+01.25|SinkBasin"   # THOR appends the part's name for sub-objects


class FakeEvent:
    """The metadata a THOR event carries, as far as the conversion reads it."""

    def __init__(self, x, z, rot, hor, visible):
        self.metadata = {"agent": {"position": {"x": x, "y": 0.9, "z": z}, "rotation": {"x": 0.0, "y": rot + 1e-4, "z": 0.0},
                                   "cameraHorizon": hor - 1e-4},
                         "objects": [{"objectId": APPLE, "visible": APPLE in visible},
                                     {"objectId": SINK, "visible": SINK in visible}]}


def fake_records(shape=(8, 7, 7), skip=None):
    """One (event, features) per state, as the BFS would record them; the apple is visible facing
    -x (270) from x = -1.25, the sink facing +z from z = 1.0 looking down."""
    records = []
    for i, state in enumerate(nm.motion_graph([(p["x"], p["z"]) for p in REACHABLE]).nodes):
        if state == skip:
            continue
        x, z, rot, hor = nm.parse_state(state)
        seen = ({APPLE} if (x == -1.25 and rot == 270) else set()) | ({SINK} if (z == 1.0 and rot == 0 and hor == 30) else set())
        records.append((FakeEvent(x, z, rot, hor, seen), np.full(shape, i / 10, dtype=np.float32)))
    return records


def test_bfs_records_become_a_loadable_scene(tmp_path):
    folder = dump.records_to_scene(tmp_path / "FloorPlan27", "FloorPlan27", REACHABLE, fake_records())
    scene = ns.load_scene(folder)
    assert scene.name == "FloorPlan27" and scene.room_type == "kitchen" and scene.number == 27
    assert scene.metadata["source"] == "ai2thor" and scene.features.shape == (len(REACHABLE) * 16, 8, 7, 7)
    assert scene.metadata["generator"]["gridSize"] == 0.25 and scene.metadata["generator"]["rotateStepDegrees"] == 45
    assert set(scene.objects) == {APPLE, SINK} and set(scene.visible) == {"Apple", "Sink"}
    apple = {scene.states[i] for i in scene.objects[APPLE]}
    assert apple == {nm.state_key(-1.25, z, 270, h) for z in (0.5, 0.75, 1.0) for h in nm.HORIZONS}
    assert {scene.states[i] for i in scene.visible["Sink"]} == {nm.state_key(x, 1.0, 0, 30) for x in (-1.25, -1.0)}
    # features were matched to their states, not to record order
    order = list(nm.motion_graph([(p["x"], p["z"]) for p in REACHABLE]).nodes)
    for i, s in enumerate(scene.states):
        assert scene.features[i, 0, 0, 0] == np.float16(order.index(s) / 10)
    # the rounding of THOR's float rotations and horizons lands on the grid's states
    assert scene.distances("Apple")[scene.states.index(nm.state_key(-1.0, 0.5, 270, 0))] == 1


def test_records_off_the_grid_or_missing_are_refused(tmp_path):
    missing = nm.state_key(-1.0, 0.75, 90, 30)
    with pytest.raises(ns.NavSceneError, match=rf"FloorPlan27: no record for state {missing}"):
        dump.records_to_scene(tmp_path / "FloorPlan27", "FloorPlan27", REACHABLE, fake_records(skip=missing))
    stray = fake_records() + [(FakeEvent(3.0, 3.0, 0, 0, set()), np.zeros((8, 7, 7)))]
    with pytest.raises(ns.NavSceneError, match="not a state of the reachable grid"):
        dump.records_to_scene(tmp_path / "FloorPlan27", "FloorPlan27", REACHABLE, stray)
    assert list(tmp_path.iterdir()) == []


@pytest.mark.skipif(importlib.util.find_spec("ai2thor") is not None, reason="ai2thor is installed here")
def test_cli_exits_2_fast_without_the_simulator(tmp_path):
    proc = subprocess.run([sys.executable, "-m", "tools.dump_thor_scenes", "--out", str(tmp_path / "thor"),
                           "--scenes", "FloorPlan1"], cwd=ROOT, capture_output=True, text=True, timeout=60)  # a hang guard
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1
    assert proc.stderr.startswith("error: ai2thor is not installed")
    assert not (tmp_path / "thor").exists()
    with pytest.raises(SystemExit) as info:
        dump.main(["--out", str(tmp_path), "--scenes", "Kitchen7"])
    assert info.value.code == 2
