"""Evaluate a checkpoint on its training levels and on unseen test levels.

    python -m src.evaluate --checkpoint PATH [--episodes 100] [--num-envs 32]

Logs eval/train_levels/* and eval/test_levels/* (navigation checkpoints: eval/val/* and
eval/test/*, SPL, success and total reward with their _L5 variants, on the val and test scenes)
to the checkpoint's own MLflow run, at the checkpoint's env-step count.
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import mlflow

from src.runtime.checkpoints import datamodule_state, load_checkpoint
from src.config import ConfigError
from src.rollout.evaluation import evaluate_splits
from src.runtime.tracking import tracking_uri

__all__ = ["load_checkpoint", "evaluate_checkpoint", "main"]  # load_checkpoint lives in src.runtime.checkpoints


def evaluate_checkpoint(path: Path, episodes: int, num_envs: int, max_steps: int,
                        log: bool = True, uri: str | None = None) -> dict:
    cfg, agent, ckpt = load_checkpoint(Path(path))
    metrics = evaluate_splits(agent, cfg, episodes, num_envs, max_steps, seed_offset=20_000)
    env_steps = int(datamodule_state(ckpt).get("env_steps", 0))
    run = ckpt.get("mlflow")
    if log and run:
        client = mlflow.MlflowClient(uri or run.get("tracking_uri") or tracking_uri(cfg))
        for key, value in metrics.items():
            client.log_metric(run["run_id"], key, float(value), step=env_steps)
        client.set_tag(run["run_id"], "evaluated_checkpoint", str(Path(path).resolve()))
    return {"run_id": run and run["run_id"], "env_steps": env_steps, "metrics": metrics}


def main(argv=None) -> int:
    parser = argparse.ArgumentParser(prog="python -m src.evaluate", description=__doc__.splitlines()[0])
    parser.add_argument("--checkpoint", required=True, type=Path)
    parser.add_argument("--episodes", type=int, default=100, help="episodes per split (default 100)")
    parser.add_argument("--num-envs", type=int, default=32, help="parallel eval envs (default 32)")
    parser.add_argument("--max-steps", type=int, default=50_000, help="safety bound on env steps per split")
    parser.add_argument("--tracking-uri", default=None, help="override the checkpoint's MLflow store")
    parser.add_argument("--no-log", action="store_true", help="print only; log nothing to MLflow")
    args = parser.parse_args(argv)
    for name in ("episodes", "num_envs", "max_steps"):
        if getattr(args, name) <= 0:
            print(f"error: --{name.replace('_', '-')} must be > 0, got {getattr(args, name)}", file=sys.stderr)
            return 2
    try:
        result = evaluate_checkpoint(args.checkpoint, args.episodes, args.num_envs, args.max_steps,
                                     log=not args.no_log, uri=args.tracking_uri)
    except ConfigError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
