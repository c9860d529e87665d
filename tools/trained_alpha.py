"""The trained alpha of multi-scene dynamic checkpoints: does argmax alpha name the scene's cluster?

    python -m tools.trained_alpha CHECKPOINT_OR_FOLDER [...] [--episodes 256] [--threads 1] [--out FILE.json]
        [--curve FILE.md]
    python -m tools.trained_alpha --record regime_map.json [--tracking-uri URI] ...

Each checkpoint (a folder: every update<N>.ckpt and last.ckpt in it, in step order) plays fresh
episodes of its train and test scenes; alpha is taken at every step from the cue on
(src/analysis/trained_alpha.py). One line per checkpoint and split: env steps, steps measured,
argmax alpha's accuracy beside the largest cluster's share, the NMI, the clusters with a basis of
their own, each against the random-readout null (its mean, 95% range and the share of its 16
layers the trained alpha beats), the held-out probe of the cluster from h, and each cluster's top
basis with its mean alpha. A checkpoint of a critic without a learned alpha (baseline, control, an
oracle) gets the probe alone. --out writes the whole record as
JSON. --record takes every finished run of a regime-map record instead (tools.regime_map's
regime_map.json), each found through its MLflow run's checkpoint_dir tag in the store (--tracking-uri,
default the config's): every checkpoint of a run whose critic learns alpha, the last of the others
(the probe alone). --curve summarises the checkpoints along training (several runs' folders: the runs' mean and
t-interval per env-step count, test and train splits) as a markdown table, with the curve beside
it as FILE.png. Exit 0; 2 on bad arguments or a checkpoint that is not a multi-scene run's.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

import mlflow
import torch

from src.analysis.trained_alpha import TABLE_HEAD, measure_checkpoint, table_row, write_curve
from src.cli import ArgumentParser
from src.config import load_config
from src.config.critics import critic_spec
from src.errors import ConfigError
from src.evaluate import run_checkpoints
from src.runtime.quiet import quiet_third_party
from src.runtime.tracking import store_exists, tracking_uri
from tools.cli import one_line_errors, require_positive


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.trained_alpha", description=__doc__.split("\n")[0])
    p.add_argument("paths", nargs="*", type=Path, help="checkpoints, or run folders of checkpoints")
    p.add_argument("--record", type=Path, default=None, help="a regime_map.json: measure its finished runs")
    p.add_argument("--tracking-uri", default=None, help="with --record: the store its runs are in")
    p.add_argument("--episodes", type=int, default=256, help="fresh episodes per split")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--out", type=Path, default=None, help="write the record as JSON here")
    p.add_argument("--curve", type=Path, default=None, help="write the measures along training here (.md, and .png)")
    args = p.parse_args(argv)
    require_positive(args, "episodes", "threads")
    if args.curve is not None and args.curve.suffix != ".md":
        raise ConfigError(f"--curve {args.curve}: a .md file (the figure goes beside it as .png)")
    args.checkpoints = []
    if bool(args.paths) == bool(args.record):
        raise ConfigError("give checkpoints or run folders, or --record FILE.json, not both")
    if args.record:
        args.paths = record_checkpoints(args.record, args.tracking_uri)
    for path in args.paths:
        if path.is_dir():
            if not any(path.glob("update*.ckpt")) and not (path / "last.ckpt").exists():
                raise ConfigError(f"{path}: a folder with no update*.ckpt or last.ckpt")
            args.checkpoints += [c for _, c in run_checkpoints(path)]
        elif path.is_file():
            args.checkpoints.append(path)
        else:
            raise ConfigError(f"{path}: no such checkpoint or folder")
    return args


def record_checkpoints(path: Path, uri: str | None) -> list:
    """Per finished run of a regime_map.json: its checkpoint folder (a critic that learns alpha) or
    its last.ckpt (the others), in the record's order, from the runs' checkpoint_dir tags."""
    try:
        runs = [r for r in json.loads(path.read_text())["runs"] if r.get("run_id")]
    except (OSError, ValueError, KeyError, TypeError) as e:
        raise ConfigError(f"--record {path}: not a readable regime_map.json ({type(e).__name__}: {e})") from None
    uri = uri or tracking_uri(load_config("multiscene_dynamic.yaml"))
    if not store_exists(uri):
        raise ConfigError(f"--record {path}: the store {uri} does not exist (--tracking-uri picks another)")
    client, out = mlflow.MlflowClient(uri), []
    for r in runs:
        try:
            folder = Path(client.get_run(r["run_id"]).data.tags["checkpoint_dir"])
        except Exception:
            raise ConfigError(f"--record {path}: run {r['run_id']} has no checkpoint_dir in {uri}") from None
        out.append(folder if critic_spec(r["critic"]).learns_alpha else folder / "last.ckpt")
    return out


@one_line_errors
def main(argv=None) -> int:
    args = parse_args(argv)
    quiet_third_party()
    torch.set_num_threads(args.threads)
    records = []
    print(TABLE_HEAD)
    for path in args.checkpoints:
        rec = measure_checkpoint(path, args.episodes)
        records.append(rec)
        for split in ("train", "test"):
            print(table_row(rec, split))
    if args.out:
        args.out.write_text(json.dumps(records, indent=1))
    if args.curve:
        write_curve(records, args.curve)
    return 0


if __name__ == "__main__":
    sys.exit(main())
