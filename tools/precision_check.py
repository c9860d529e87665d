"""Does a bf16 run learn like an fp32 run? Train both precisions over seeds and compare.

    python tools/precision_check.py [--config multiscene_dynamic.yaml] [--seeds 3]
        [--tracking-uri URI] [--out outputs/precision_check] [overrides ...]

For each seed, one run with trainer.precision=32-true and one with bf16-mixed (the conv trunk
in bf16 autocast; the LSTM, the heads and PPO's ratios, advantages and losses stay fp32), both
ordinary tracked runs tagged precision_check=<id>. Reported per precision, with 95% bootstrap
CIs over seeds (src/stats.py): the final evaluation returns, the final training return, and
(where the env clones its state) the final value prediction error E[(V - V_hat)^2] of Eq. 5;
plus P(bf16 > fp32) on the test return. Writes precision_check.md / .json to --out.
"""
from __future__ import annotations

import json
import sys
import uuid
from pathlib import Path

import numpy as np

from src import stats
from tools.cli import ArgumentParser, one_line_errors

PRECISIONS = ("32-true", "bf16-mixed")
METRICS = {"return_train": "eval/train_levels/episode_return", "return_test": "eval/test_levels/episode_return",
           "episode_return": "charts/episode_return", "prediction_error": "variance/prediction_error"}


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.precision_check", description=__doc__.split("\n")[0])
    p.add_argument("--config", default="multiscene_dynamic.yaml", help="config trained at each precision")
    p.add_argument("--seeds", type=int, default=3, help="seeds 0..S-1 per precision")
    p.add_argument("--tracking-uri", default=None, help="MLflow store (default: $MLFLOW_TRACKING_URI or sqlite:///mlruns/mlflow.db)")
    p.add_argument("--out", default="outputs/precision_check", help="folder of the comparison JSON and table")
    p.add_argument("overrides", nargs="*", help="key=value overrides for every run")
    args = p.parse_args(argv)
    if args.seeds < 2:
        p.error("--seeds must be >= 2 for a confidence interval")
    return args


def run_all(args, check_id: str) -> dict:
    import mlflow

    from src.config import load_config
    from src.runtime.tracking import tracking_uri
    from src.train import train

    final = {prec: {k: [] for k in METRICS} for prec in PRECISIONS}
    extra = [f"logger.tracking_uri={args.tracking_uri}"] if args.tracking_uri else []
    for seed in range(args.seeds):
        for prec in PRECISIONS:
            cfg = load_config(args.config, [*args.overrides, *extra, f"seed={seed}", f"trainer.precision={prec}",
                                            f"logger.tags.precision_check={check_id}", "trainer.progress_bar=false"])
            result = train(cfg)
            # the last value of each metric, as MLflow holds it (evaluation logs to MLflow directly)
            logged = mlflow.MlflowClient(tracking_uri(cfg)).get_run(result["run_id"]).data.metrics
            for key, metric in METRICS.items():
                if metric in logged:
                    final[prec][key].append(logged[metric])
            print(f"seed {seed} {prec}: " + ", ".join(f"{k}={v[-1]:.4g}" for k, v in final[prec].items() if v),
                  flush=True)
    return final


def summarize(final: dict) -> dict:
    rows = {}
    for prec, values in final.items():
        rows[prec] = {k: dict(zip(("mean", "ci_low", "ci_high"), stats.mean_ci(np.array(v))), n=len(v))
                      for k, v in values.items() if len(v) >= 2}
    for key in METRICS:  # same seed, two precisions: the paired difference removes the seed's luck
        x, y = np.array(final["bf16-mixed"][key]), np.array(final["32-true"][key])
        if len(x) >= 2 and len(x) == len(y):
            rows.setdefault("paired_difference", {})[key] = dict(zip(("mean", "ci_low", "ci_high"),
                                                                     stats.mean_ci(x - y)), n=len(x))
    x, y = np.array(final["bf16-mixed"]["return_test"]), np.array(final["32-true"]["return_test"])
    if len(x) >= 2 and len(x) == len(y):
        point, lo, hi = stats.probability_of_improvement_ci(x, y)
        rows["p_bf16_gt_fp32_test_return"] = {"p": point, "ci_low": lo, "ci_high": hi}
    return rows


def markdown(rows: dict, args, check_id: str) -> str:
    keys = [k for k in METRICS if all(k in rows.get(p, {}) for p in PRECISIONS)]
    lines = [f"# bf16 vs fp32 learning check ({args.config}, {args.seeds} seeds, id {check_id})", "",
             "| precision | " + " | ".join(keys) + " |", "|---" * (len(keys) + 1) + "|"]
    for prec in PRECISIONS:
        cells = [f"{rows[prec][k]['mean']:.4g} [{rows[prec][k]['ci_low']:.4g}, {rows[prec][k]['ci_high']:.4g}]"
                 for k in keys]
        lines.append(f"| {prec} | " + " | ".join(cells) + " |")
    if "paired_difference" in rows:
        d = rows["paired_difference"]
        cells = [f"{d[k]['mean']:+.4g} [{d[k]['ci_low']:+.4g}, {d[k]['ci_high']:+.4g}]" if k in d else "" for k in keys]
        lines.append("| bf16 − fp32 (paired by seed) | " + " | ".join(cells) + " |")
    if "p_bf16_gt_fp32_test_return" in rows:
        r = rows["p_bf16_gt_fp32_test_return"]
        lines += ["", f"P(bf16 > fp32) on the test return: {r['p']:.2f} [{r['ci_low']:.2f}, {r['ci_high']:.2f}]"]
    lines += ["", "Means over seeds with 95% bootstrap CIs; overrides: " + (" ".join(args.overrides) or "none")]
    return "\n".join(lines) + "\n"


@one_line_errors
def main(argv=None) -> int:
    args = parse_args(argv)
    check_id = uuid.uuid4().hex[:8]
    final = run_all(args, check_id)
    rows = summarize(final)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    text = markdown(rows, args, check_id)
    (out / "precision_check.md").write_text(text)
    (out / "precision_check.json").write_text(json.dumps({"final": final, "summary": rows}, indent=2))
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
