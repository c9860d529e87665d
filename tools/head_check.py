"""The supervised check of the critic heads on frozen features (the paper's §6.1 protocol, in small).

    python -m tools.head_check CHECKPOINT [CHECKPOINT ...] [--states 2048] [--rollouts 8]
        [--restarts 5] [--steps 2000] [--heads linear,dynamic,...] [--threads 1] [--out outputs/head_check]

For each multi-scene dynamic checkpoint (a run's last.ckpt): on-policy states of its train scenes,
the LSTM features h_t, the scenes' clusters and the Monte Carlo true values V(s, M); then only a
head is fitted on the frozen h, `--restarts` times each (linear, dynamic as initialised here,
dynamic with alpha gain 1 and spread mu biases, control, an MLP as the ceiling of what h allows,
and the oracle: Eq. 8-9 with the true one-hot alpha from the cue's step on, uniform before it), to
V and to a positive control that a cluster-naming alpha fits and a linear head cannot
(src/analysis/head_check.py). Per checkpoint and target: each head's held-out prediction error, over
all states and apart before the cue and from it on, and its alpha separation
(src/analysis/trained_alpha.py's measures). Writes <out>/head_check.{json,md}.
Exit 0; 2 on bad arguments or a checkpoint that is not a multi-scene dynamic run's.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

from src.analysis import head_check, regime
from src.analysis.trained_alpha import cue_start
from src.cli import ArgumentParser
from src.config.critics import critic_spec
from src.config.families import family_spec
from src.errors import ConfigError
from src.run.checkpoints import datamodule_state, load_checkpoint
from src.runtime.quiet import quiet_third_party
from tools.cli import one_line_errors, require_positive


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.head_check", description=__doc__.split("\n")[0])
    p.add_argument("checkpoints", nargs="+", type=Path, help="multi-scene dynamic runs' checkpoints (last.ckpt)")
    p.add_argument("--states", type=int, default=2048, help="on-policy states per checkpoint (half fit, half test)")
    p.add_argument("--rollouts", type=int, default=8, help="Monte Carlo rollouts per state and first action")
    p.add_argument("--restarts", type=int, default=5, help="initialisations per head")
    p.add_argument("--steps", type=int, default=2000, help="full-batch Adam steps per fit")
    p.add_argument("--heads", default=",".join(head_check.HEADS), help="comma-separated heads to fit")
    p.add_argument("--threads", type=int, default=1, help="torch threads")
    p.add_argument("--out", type=Path, default=Path("outputs/head_check"), help="where head_check.{json,md} go")
    args = p.parse_args(argv)
    require_positive(args, "states", "rollouts", "restarts", "steps", "threads")
    if args.states < 4:
        raise ConfigError(f"--states must be >= 4 (half fit, half test), got {args.states}")
    args.head_names = [h for h in args.heads.split(",") if h]
    if not args.head_names or not set(args.head_names) <= set(head_check.HEADS):
        raise ConfigError(f"--heads {args.heads!r}: names from {', '.join(head_check.HEADS)}")
    missing = [str(c) for c in args.checkpoints if not c.is_file()]
    if missing:
        raise ConfigError(f"no checkpoint file at {', '.join(missing)}")
    return args


def _fmt(values) -> str:
    values = np.asarray(values, dtype=float)
    return f"{values.mean():.3g} ± {values.std(ddof=1) if len(values) > 1 else 0.0:.2g}"


def markdown(results: list, args) -> str:
    lines = ["# Supervised head check: heads fitted on frozen LSTM features", "",
             f"{args.states} on-policy states per checkpoint (half fit, half held out), V(s, M) by {args.rollouts} "
             f"Monte Carlo rollouts per first action; each head fitted {args.restarts} times ({args.steps} full-batch "
             "Adam steps); mean ± sd over the restarts of the held-out prediction error, and for heads with an α its "
             "separation of the clusters on the held-out states from the cue on (accuracy beside the largest "
             "cluster's share, NMI, clusters with a basis of their own).", ""]
    for r in results:
        lines += [f"## {r['setting']} (seed {r['seed']}, {r['env_steps']} env steps; {r['checkpoint']})", "",
                  f"The trained head's own error on the held-out states: {r['check']['trained_head_error']:.3g}. "
                  f"A linear probe of the cluster on h (held out, from the cue on): accuracy "
                  f"{r['check']['probe_accuracy']:.3f}.", ""]
        for target in ("true_value", "positive_control"):
            t = r["check"][target]
            lines += [f"**{target}** (variance of the target on the held-out states: {t['target_var']:.3g})", "",
                      "| head | prediction error | before the cue | from the cue on | accuracy | largest share | NMI | own basis |",
                      "|---|---|---|---|---|---|---|---|"]
            for head, recs in t["heads"].items():
                alpha = [_fmt([x[k] for x in recs]) if "accuracy" in recs[0] else "–"
                         for k in ("accuracy", "largest_share", "nmi", "own_basis")]
                errors = [_fmt([x[k] for x in recs]) if np.isfinite(recs[0].get(k, np.nan)) else "–"
                          for k in ("pred_error", "pred_error_before_cue", "pred_error_after_cue")]
                lines.append(f"| {head} | " + " | ".join(errors + alpha) + " |")
            lines.append("")
    return "\n".join(lines) + "\n"


@one_line_errors
def main(argv=None) -> int:
    args = parse_args(argv)
    quiet_third_party()
    torch.set_num_threads(args.threads)
    results = []
    for path in args.checkpoints:
        start = time.perf_counter()
        cfg, agent, ckpt = load_checkpoint(path)
        if not family_spec(cfg).designed_scenes or not critic_spec(cfg).learns_alpha:
            raise ConfigError(f"{path}: a {cfg.env.name} {cfg.model.critic} run; the check takes multi-scene dynamic runs")
        data = head_check.record(agent, cfg, args.states, args.rollouts, seed=int(cfg.seed))
        check = head_check.check(data, int(cfg.env.multiscene.num_clusters), int(cfg.model.num_basis),
                                 cue_start(cfg.env), args.restarts, args.steps, args.head_names)
        results.append({"checkpoint": str(path), "setting": regime.setting_of(cfg), "seed": int(cfg.seed),
                        "env_steps": int(datamodule_state(ckpt).get("env_steps", 0)), "check": check,
                        "seconds": time.perf_counter() - start})
        print(f"{path}: {results[-1]['setting']} seed {cfg.seed}, {results[-1]['seconds']:.0f} s", file=sys.stderr)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "head_check.json").write_text(json.dumps(results, indent=1))
    md = markdown(results, args)
    (args.out / "head_check.md").write_text(md)
    print(md, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
