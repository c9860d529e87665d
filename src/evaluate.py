"""Evaluate a checkpoint, or pick a run's best checkpoint on val and report it on test.

    python -m src.evaluate --checkpoint PATH [--episodes N] [--num-envs 32]
    python -m src.evaluate --run-id ID [--checkpoint last|best] [--video N] [--tracking-uri URI] [--episodes N]
    python -m src.evaluate --best-of CHECKPOINT_DIR [--episodes N] [--num-envs 32]
    python -m src.evaluate --untrained CONFIG [key=value ...]

--checkpoint logs eval/train_levels/* and eval/test_levels/* (navigation checkpoints: eval/val/*
and eval/test/*, SPL, success and total reward with 95% intervals and their _L5 variants, on the
val and test scenes' fixed episodes) to the checkpoint's own MLflow run, at its env-step count.

--run-id evaluates a run's last.ckpt, found through MLflow (the run's `checkpoint_dir` tag, in
--tracking-uri or the default store), or with --checkpoint best the one --best-of chose (its
`best_checkpoint` tag), and logs to that run as --checkpoint does.

--video N (with --checkpoint PATH or --run-id) also records N episodes per split as GIFs with the
critic's estimates drawn in (src/diagnostics/video.py) into the run, under
videos/evaluate_step<env steps>/.

--best-of is SAVN's model selection (allenai/savn evaluates its checkpoints on val and reports
test for the one with the best val success): every checkpoint of a run's folder (update*.ckpt
and last.ckpt; one per env-step count) is evaluated on val, the one with the highest val success
on test, all on the same fixed episodes. Ties go as in SAVN's full_eval.py (a strict > over the
checkpoints in step order): the earliest of the tied checkpoints. When every val success is 0,
SAVN's selection picks none; this says so in one line and reports the last checkpoint, tagged
best_selected=false. It logs select/val/* per checkpoint at its env step, best/val/* and
best/test/* at the chosen one's, and the tags best_checkpoint, best_env_steps and best_selected;
tools/paper_table.py reports Table 2 from best/*. Families without a val split (Procgen,
multi-scene) are refused in one line.

--untrained evaluates a config's initial weights (seeded by its `seed`) on the same splits and
episodes, printing the metrics and logging nothing: the untrained reference row of a table.

--episodes defaults to the run's final evaluation size (src.config.schema.final_episodes): for
navigation, the whole fixed list of each split.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import mlflow
import torch

from src.cli import ArgumentParser
from src.config import load_config
from src.errors import ConfigError
from src.diagnostics.video import log_videos
from src.envs import eval_splits
from src.models.build import build_agent
from src.rollout.evaluation import evaluate_splits
from src.run.checkpoints import CheckpointError, datamodule_state, load_checkpoint, read_checkpoint
from src.runtime.quiet import quiet_third_party
from src.runtime.tracking import tracking_uri
from src.config.schema import final_episodes

SEED_OFFSET = 20_000


def _client(ckpt: dict, cfg, uri: str | None):
    run = ckpt.get("mlflow")
    return run, (mlflow.MlflowClient(uri or run.get("tracking_uri") or tracking_uri(cfg)) if run else None)


def evaluate_checkpoint(path: Path, episodes: int | None, num_envs: int, max_steps: int,
                        log: bool = True, uri: str | None = None, video: int = 0) -> dict:
    """Evaluates and logs to the checkpoint's run; `video` > 0 also records that many episodes per
    split as GIFs into it (videos/evaluate_step<env steps>/, src/diagnostics/video.py)."""
    cfg, agent, ckpt = load_checkpoint(Path(path))
    run, client = _client(ckpt, cfg, uri)
    if video and not (log and run):
        raise ConfigError(f"--video {video}: {path} has no MLflow run to log the videos to"
                          if log else f"--video {video} logs GIFs to the run; drop --no-log")
    metrics = evaluate_splits(agent, cfg, episodes or final_episodes(cfg), num_envs, max_steps, seed_offset=SEED_OFFSET)
    env_steps = int(datamodule_state(ckpt).get("env_steps", 0))
    result = {"run_id": run and run["run_id"], "env_steps": env_steps, "metrics": metrics}
    if log and run:
        for key, value in metrics.items():
            client.log_metric(run["run_id"], key, float(value), step=env_steps)
        client.set_tag(run["run_id"], "evaluated_checkpoint", str(Path(path).resolve()))
    if video:
        tag = f"evaluate_step{env_steps}"
        result["videos"] = {"artifact_path": f"videos/{tag}",
                            **log_videos(client, run["run_id"], agent, cfg, tag, video)}
    return result


def run_checkpoint(run_id: str, uri: str | None = None, which: str = "last") -> Path:
    """A run's last.ckpt (from its MLflow `checkpoint_dir` tag) or, `which`="best", the checkpoint
    --best-of chose (its `best_checkpoint` tag); a ConfigError names what is missing."""
    uri = uri or tracking_uri()
    try:
        run = mlflow.MlflowClient(uri).get_run(run_id)
    except Exception:
        raise ConfigError(f"--run-id {run_id}: no such run in the MLflow store {uri} (--tracking-uri picks another)") \
            from None
    if which == "best":
        best = run.data.tags.get("best_checkpoint")
        if best is None:
            raise ConfigError(f"--run-id {run_id} ({run.info.run_name}): the run has no best checkpoint (python -m "
                              "src.evaluate --best-of chooses one, on navigation); use --checkpoint last")
        path = Path(best)
        if not path.exists():
            raise ConfigError(f"--run-id {run_id} ({run.info.run_name}): its best checkpoint {path} is gone")
        return path
    folder = run.data.tags.get("checkpoint_dir")
    if folder is None:
        raise ConfigError(f"--run-id {run_id} ({run.info.run_name}): the run has no checkpoint_dir tag (not a "
                          "src.train run); evaluate a file with --checkpoint PATH")
    path = Path(folder) / "last.ckpt"
    if not path.exists():
        raise ConfigError(f"--run-id {run_id} ({run.info.run_name}): no checkpoint at {path}")
    return path


def evaluate_untrained(config: str, overrides: list, episodes: int | None, num_envs: int, max_steps: int) -> dict:
    """A config's initial agent (torch seeded with its `seed`) on its evaluation splits."""
    cfg = load_config(config, overrides)
    torch.manual_seed(cfg.seed)
    agent = build_agent(cfg)
    return {"config": config, "seed": cfg.seed, "env_steps": 0,
            "metrics": evaluate_splits(agent, cfg, episodes or final_episodes(cfg), num_envs, max_steps, SEED_OFFSET)}


def run_checkpoints(folder: Path) -> list:
    """(env steps, path) of each checkpoint in a run's folder, one per env-step count (an
    update<N>.ckpt before a last.ckpt of the same step), in step order."""
    folder = Path(folder)
    if not folder.is_dir():
        raise CheckpointError(f"--best-of {folder}: not a folder (give a run's checkpoint folder, its "
                              "checkpoint_dir tag in MLflow)")
    paths = sorted(folder.glob("update*.ckpt")) + sorted(folder.glob("last.ckpt"))
    if not paths:
        raise CheckpointError(f"--best-of {folder}: holds no update*.ckpt or last.ckpt")
    by_step = {}
    for p in paths:
        by_step.setdefault(int(datamodule_state(read_checkpoint(p)).get("env_steps", 0)), p)
    return sorted(by_step.items())


def select_best(folder: Path, episodes: int | None, num_envs: int, max_steps: int,
                log: bool = True, uri: str | None = None) -> dict:
    """SAVN's model selection over a run's checkpoints (see the module docstring)."""
    candidates, first = [], None
    for env_steps, path in run_checkpoints(folder):
        cfg, agent, ckpt = load_checkpoint(path)
        if "val" not in eval_splits(cfg):
            raise CheckpointError(f"--best-of {folder}: env.name={cfg.env.name} has no val split to select on "
                                  "(navigation has); use --checkpoint")
        n = episodes or final_episodes(cfg)
        val = evaluate_splits(agent, cfg, n, num_envs, max_steps, SEED_OFFSET, splits=("val",))
        candidates.append({"path": path, "env_steps": env_steps, "val": val})
        first = first or (cfg, ckpt, n)
        print(f"{path.name} ({env_steps} env steps): val success {val['eval/val/success']:.3f}, "
              f"SPL {val['eval/val/spl']:.3f}", file=sys.stderr)
    best = None
    for c in candidates:  # step order, strict >: the earliest of tied checkpoints, none if all are 0 (as SAVN)
        if c["val"]["eval/val/success"] > (best["val"]["eval/val/success"] if best else 0.0):
            best = c
    selected = best is not None
    if not selected:
        best = candidates[-1]
        print(f"--best-of {folder}: every checkpoint's val success is 0, so SAVN's selection picks none; "
              f"reporting the last checkpoint, {best['path'].name} ({best['env_steps']} env steps), "
              "tagged best_selected=false", file=sys.stderr)
    cfg, agent, _ = load_checkpoint(best["path"])
    test = evaluate_splits(agent, cfg, first[2], num_envs, max_steps, SEED_OFFSET, splits=("test",))
    run, client = _client(first[1], first[0], uri)
    rename = lambda metrics, prefix: {prefix + k[len("eval/"):]: v for k, v in metrics.items()}  # noqa: E731
    chosen = {**rename(best["val"], "best/"), **rename(test, "best/")}
    if log and run:
        for c in candidates:
            for key, value in rename(c["val"], "select/").items():
                client.log_metric(run["run_id"], key, float(value), step=c["env_steps"])
        for key, value in chosen.items():
            client.log_metric(run["run_id"], key, float(value), step=best["env_steps"])
        client.set_tag(run["run_id"], "best_checkpoint", str(best["path"].resolve()))
        client.set_tag(run["run_id"], "best_env_steps", str(best["env_steps"]))
        client.set_tag(run["run_id"], "best_selected", str(selected).lower())
    return {"run_id": run and run["run_id"], "best_checkpoint": str(best["path"]), "env_steps": best["env_steps"],
            "selected": selected,
            "episodes": first[2], "candidates": [{"checkpoint": str(c["path"]), "env_steps": c["env_steps"],
                                                  "val_success": c["val"]["eval/val/success"],
                                                  "val_spl": c["val"]["eval/val/spl"]} for c in candidates],
            "metrics": chosen}


def check_usage(args) -> str | None:
    """What is wrong with the combination of arguments, or None."""
    if args.run_id is not None:
        if args.checkpoint not in (None, "last", "best"):
            return f"--checkpoint {args.checkpoint} with --run-id: choose last or best"
    elif args.checkpoint is not None and (args.best_of is not None or args.untrained is not None):
        return "--checkpoint PATH, --run-id, --best-of and --untrained are exclusive: give one"
    elif args.checkpoint is None and args.best_of is None and args.untrained is None:
        return "give one of --checkpoint PATH, --run-id ID, --best-of CHECKPOINT_DIR, --untrained CONFIG"
    if args.video < 0:
        return f"--video must be >= 0, got {args.video}"
    if args.video and (args.best_of is not None or args.untrained is not None):
        return "--video records into a run: it goes with --checkpoint PATH or --run-id"
    return None


def main(argv=None) -> int:
    parser = ArgumentParser("python -m src.evaluate", description=__doc__.splitlines()[0])
    what = parser.add_mutually_exclusive_group()
    parser.add_argument("--checkpoint", help="one checkpoint file to evaluate on its splits; with --run-id: "
                                             "last (default) or best (the one --best-of chose)")
    what.add_argument("--run-id", help="a run's checkpoint, found through MLflow (in --tracking-uri)")
    what.add_argument("--best-of", type=Path, metavar="CHECKPOINT_DIR",
                      help="a run's checkpoint folder: pick the best on val, report it on test (navigation)")
    what.add_argument("--untrained", metavar="CONFIG", help="a config's initial weights (logs nothing)")
    parser.add_argument("overrides", nargs="*", metavar="key=value", help="config overrides (with --untrained)")
    parser.add_argument("--episodes", type=int, default=None,
                        help="episodes per split (default: the run's final evaluation size)")
    parser.add_argument("--num-envs", type=int, default=32, help="parallel eval envs")
    parser.add_argument("--max-steps", type=int, default=50_000,
                        help="safety bound on env steps per split (fixed navigation lists are always played out)")
    parser.add_argument("--tracking-uri", default=None,
                        help="the MLflow store of --run-id, or where to log instead of the checkpoint's own "
                             "(default: the checkpoint's; for --run-id $MLFLOW_TRACKING_URI or sqlite:///mlruns/mlflow.db)")
    parser.add_argument("--no-log", action="store_true", help="print only; log nothing to MLflow")
    parser.add_argument("--video", type=int, default=0, metavar="N",
                        help="also record N episodes per split as GIFs into the run (with --checkpoint or --run-id)")
    args = parser.parse_args(argv)
    usage = check_usage(args)
    if usage:
        print(f"error: {usage}", file=sys.stderr)
        return 2
    for name in ("episodes", "num_envs", "max_steps"):
        value = getattr(args, name)
        if value is not None and value <= 0:
            print(f"error: --{name.replace('_', '-')} must be > 0, got {value}", file=sys.stderr)
            return 2
    if args.overrides and args.untrained is None:
        print(f"error: config overrides ({args.overrides[0]} ...) go with --untrained only", file=sys.stderr)
        return 2
    quiet_third_party()
    try:
        if args.untrained is not None:
            result = evaluate_untrained(args.untrained, args.overrides, args.episodes, args.num_envs, args.max_steps)
        elif args.best_of is not None:
            result = select_best(args.best_of, args.episodes, args.num_envs, args.max_steps,
                                 log=not args.no_log, uri=args.tracking_uri)
        else:
            path = Path(args.checkpoint) if args.run_id is None else \
                run_checkpoint(args.run_id, args.tracking_uri, args.checkpoint or "last")
            result = evaluate_checkpoint(path, args.episodes, args.num_envs, args.max_steps,
                                         log=not args.no_log, uri=args.tracking_uri, video=args.video)
    except (ConfigError, ValueError) as exc:
        print(f"error: {' '.join(str(exc).split())}", file=sys.stderr)
        return 2
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
