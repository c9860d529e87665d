"""Scene-specific true values V(s, M) of a trained agent (paper §7.1) as an [N levels x K states] matrix.

    python tools/estimate_true_values.py --checkpoint PATH [--levels 50] [--states 1000]
        [--method finetune|rollout|both] [--rollouts 4] [--finetune-envs 16] [--finetune-steps 256]
        [--epochs 30] [--lr 1e-3] [--max-start-step 200] [--seed 0] [--out FILE.npz] [--force]
        [--threads 1] [--tracking-uri URI] [--no-log]

Levels: N level seeds drawn (without replacement, --seed) from the checkpoint's training levels
(Procgen [start_level, start_level + num_levels); multiscene scenes [0, num_scenes)).
States: K states sampled under the common policy pi (the checkpoint's, frozen), state k in its own
level M0(k) = levels[k % N]: a fresh env of that level runs pi from reset for t* steps (t* uniform
in [0, horizon) on multiscene, [0, --max-start-step) on Procgen). A state is the env snapshot, the
LSTM state before o_t* and the RL^2 inputs (a_{t*-1}, r_{t*-1}) (src/diagnostics/true_values.py's
sample_on_policy); its features h_k are the frozen trunk + LSTM output on it.

--method finetune (the paper's): for each level M, a copy of the critic head (the only trainable
part; trunk, LSTM and actor frozen) is fitted with the value loss 0.5 (V - R)^2 alone on
--finetune-envs x --finetune-steps steps of level M under pi; R are lambda-returns (algo.gamma,
algo.gae_lambda) bootstrapped with the head's own values, recomputed every epoch as in PPO.
  V_finetune[M, k] = head_M(h_k): level M's critic reading state k (sampled in level M0(k)).
--method rollout (Monte Carlo ground truth): the snapshot and the cloned recurrent state are
restored and pi rolled out --rollouts times per first action (monte_carlo_q: V = sum_a pi(a) Q(a)).
  multiscene: V_rollout[M, k] = return in scene M from state k's position, time, observation and
  context (the env state's scene set to M): the full matrix, comparable entry by entry;
  Procgen: a snapshot carries its level, so only V_rollout[M0(k), k] exists (NaN elsewhere).
Both are compared on the state's own level (the "diagonal" entries M = M0(k)), and on multiscene
also over the whole matrix and split into other levels of the state's designed cluster and levels
of other clusters: rmse, bias, the MC standard error, and rmse^2 - se^2 (the error with the
Monte Carlo noise removed). The common critic V_hat(h_k) is scored the same way, for reference.
Units: the critic is trained on rewards divided by the checkpoint's reward-normalizer scale
sigma (1 without norm_reward), so fine-tuning uses r / sigma and every value is saved in raw
reward units (x sigma), like the Monte Carlo returns.

Output: an npz (values = the fine-tuned matrix, or the rollout one with --method rollout; levels,
state_level, each method's matrix, stderr, v_hat, meta = JSON) written atomically, and an MLflow run
in experiment 'analysis' (tags kind=true_values, source_run_id = the checkpoint's run) with the
npz, summary.json and values.png. Bad arguments or files: one 'error:' line, exit 2, nothing written.
The estimators are in src/analysis/true_value_methods.py, their assembly in true_value_matrix.py.
"""
from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
import time
from dataclasses import fields
from pathlib import Path

from src.analysis import true_value_matrix as tvm
from src.analysis.outputs import publish, save_figure
from src.cli import ArgumentParser
from src.errors import ConfigError
from src.runtime.tracking import tool_run, tracking_uri
from tools.cli import one_line_errors, require_positive

EXPERIMENT = "analysis"


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.estimate_true_values", description=__doc__.split("\n")[0])
    p.add_argument("--checkpoint", required=True, type=Path, help="the trained run's checkpoint (.ckpt)")
    p.add_argument("--levels", type=int, default=50, help="N levels (default 50)")
    p.add_argument("--states", type=int, default=1000, help="K sampled states (default 1000)")
    p.add_argument("--method", choices=tvm.METHODS, default="finetune",
                   help="finetune a critic per level (the paper's), Monte Carlo rollouts, or both")
    p.add_argument("--rollouts", type=int, default=4, help="MC rollouts per (state, first action)")
    p.add_argument("--finetune-envs", type=int, default=16, help="envs collecting each level's finetuning data")
    p.add_argument("--finetune-steps", type=int, default=256, help="steps per env of each level's data")
    p.add_argument("--epochs", type=int, default=30, help="passes over each level's data")
    p.add_argument("--lr", type=float, default=1e-3, help="finetuning learning rate")
    p.add_argument("--max-start-step", type=int, default=200, help="Procgen: t* < this")
    p.add_argument("--seed", type=int, default=0, help="level and state sampling seed")
    p.add_argument("--out", type=Path, default=None, help="default outputs/true_values/<run>_<method>.npz")
    p.add_argument("--force", action="store_true", help="overwrite --out")
    p.add_argument("--tracking-uri", default=None, help="default: the checkpoint's store")
    p.add_argument("--no-log", action="store_true", help="write the npz only; log nothing to MLflow")
    p.add_argument("--threads", type=int, default=1, help="torch threads (default 1: tiny batches contend)")
    args = p.parse_args(argv)
    require_positive(args, "threads", "levels", "states", "rollouts", "finetune_envs", "finetune_steps", "epochs",
                     "max_start_step", "lr")
    if args.states < args.levels:
        raise ConfigError(f"--states={args.states} must be >= --levels={args.levels} (states are drawn per level)")
    return args


def log_run(uri: str, out: Path, result: dict) -> str:
    """The analysis run (experiment 'analysis', kind=true_values): parameters, the summary's
    metrics, the npz, summary.json and values.png."""
    meta = result["meta"]
    tags = {"kind": "true_values", "source_run_id": str(meta["source_run_id"]),
            "source_checkpoint": meta["checkpoint"], "method": meta["method"]}
    with tool_run(uri, EXPERIMENT, f"true_values_{meta['game']}_{meta['method']}", tags) as (client, rid):
        for key in ("method", "num_levels", "num_states", "rollouts", "finetune_steps", "epochs", "seed", "game"):
            client.log_param(rid, key, meta[key])
        for name, part in meta["summary"].items():
            for key, value in part.items():
                client.log_metric(rid, f"{name}/{key}", float(value))
        for key, value in meta["seconds"].items():
            client.log_metric(rid, f"seconds/{key}", value)
        with tempfile.TemporaryDirectory() as tmp:
            summary = Path(tmp) / "summary.json"
            summary.write_text(json.dumps({k: v for k, v in meta.items() if k != "config_yaml"}, indent=2))
            fig = tvm.figure(result, f"{meta['game']} {meta['critic']} @ {meta['env_steps']} env steps: "
                                 f"N={meta['num_levels']} levels, K={meta['num_states']} states")
            publish((out, summary, save_figure(fig, Path(tmp) / "values.png", tight=False)), client, rid)
    return rid


def default_out(args, result) -> Path:
    """--out, or outputs/true_values/<source run>_<method>.npz."""
    return args.out or Path("outputs/true_values") / f"{result['meta']['source_run_id'] or 'checkpoint'}_{args.method}.npz"


@one_line_errors
def main(argv=None) -> int:
    args = parse_args(argv)
    if args.out is not None and args.out.exists() and not args.force:
        raise ConfigError(f"--out {args.out} exists; pass --force to overwrite")
    start = time.perf_counter()
    options = tvm.Options(**{f.name: getattr(args, f.name) for f in fields(tvm.Options)})
    result = tvm.estimate(options, log=lambda m: print(m, file=sys.stderr))
    meta = result["meta"]
    out = default_out(args, result)
    if out.exists() and not args.force:
        raise ConfigError(f"--out {out} exists; pass --force to overwrite")
    meta["seconds"]["total"] = time.perf_counter() - start
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=".true_values."))
    rid = None
    try:  # written and logged under its final name in a temp folder, then renamed into place
        tvm.write_npz(tmp / out.name, result)
        if not args.no_log:
            rid = log_run(args.tracking_uri or meta["source_tracking_uri"] or tracking_uri(), tmp / out.name,
                          result)
        os.replace(tmp / out.name, out)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    print(json.dumps({"out": str(out), "analysis_run_id": rid, "shape": list(result["values"].shape),
                      "seconds": meta["seconds"], "summary": meta["summary"]}, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
