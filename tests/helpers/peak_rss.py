"""`python tests/helpers/peak_rss.py a3c|savn DATA_DIR`: the peak-RSS growth (bytes) of one worker's
first update on the hand-built scenes, with whole 30-step episodes (the agent never says Done:
SAVN takes its 4 inner steps), printed as JSON with the inner-step count and the parameter
count. A fresh process per measurement, its RSS high-water mark (VmHWM) reset before the update
(a forked child starts with its parent's: under pytest that would hide the growth)."""
import json
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]
sys.path[:0] = [str(ROOT), str(ROOT / "tests")]

import torch  # noqa: E402

from nav_tiny import tiny_overrides  # noqa: E402
from src.algos import build_module  # noqa: E402
from src.algos.a3c import WorkerRollouts  # noqa: E402
from src.algos.savn import SAVNRollouts  # noqa: E402
from src.config import load_config  # noqa: E402

algo, data = sys.argv[1], Path(sys.argv[2])
torch.set_num_threads(1)
cfg = load_config(f"navigation_dynamic_{algo}.yaml", [*tiny_overrides(data), "env.navigation.train_max_steps=30",
                                                      "algo.num_workers=1", "algo.num_steps=30"])
module = build_module(cfg)
with torch.no_grad():
    module.agent.actor.bias[5] = -30.0  # never Done
worker = (SAVNRollouts if algo == "savn" else WorkerRollouts)(cfg, 0, module.agent, module.configure_optimizers())


def high_water() -> int:
    status = Path("/proc/self/status").read_text()
    return int(next(line for line in status.splitlines() if line.startswith("VmHWM:")).split()[1]) * 1024


Path("/proc/self/clear_refs").write_text("5")  # reset VmHWM to the current RSS
before = high_water()
report = worker.rollout_and_update()
after = high_water()
print(json.dumps({"growth": after - before, "inner_steps": report.extra.get("inner_steps", 0),
                  "steps": report.num_transitions, "parameters": sum(p.numel() for p in module.agent.parameters())}))
