"""Does a bf16 run learn like an fp32 run? Train both precisions over seeds and compare.

    python -m tools.precision_check [--config multiscene_dynamic.yaml] [--seeds 3] [--tracking-uri URI]
        [--out outputs/precision_check] [--launcher local --jobs 2 | --launcher slurm ...] [overrides ...]
    ... --init | --cell INDEX | --collect     as tools/variance_saturation.py

For each seed, one run with trainer.precision=32-true and one with bf16-mixed (the conv trunk
in bf16 autocast; the LSTM, the heads and PPO's ratios, advantages and losses stay fp32), as the
cells of a sweep on the sweep engine (src/sweep.py: one MLflow parent, nested children, finished
cells skipped, killed ones resumed; cell index = 2 x seed + (0 for fp32, 1 for bf16)). Reported per
precision, with 95% t-intervals over seeds (src/stats.py): the final evaluation returns, the
final training return, and (where the env clones its state) the final value prediction error
E[(V - V_hat)^2] of Eq. 5. Paired by seed, bf16 - fp32: the mean with its t-interval, the t-test
and the exact sign-flip test (src/stats.paired_test), Holm-adjusted over the measures. The
verdict follows the rule fixed before the 10-seed check ran (docs/speed.md): on the final test
return, bf16 changes learning when the sign-flip p < 0.05; it is equivalent when not, and the
interval lies within +-MARGIN of fp32's mean; else inconclusive. Writes precision_check.md / .json
to --out and logs them to the parent run. Exit 0 when every cell finished, 1 when some failed or
are missing, 2 on bad arguments.
"""
from __future__ import annotations

import hashlib
import json
import sys
from pathlib import Path

import numpy as np

from src import stats, sweep
from src.analysis.outputs import publish
from src.config import load_config
from src.errors import ConfigError
from src.runtime.tracking import experiment_name, tracking_uri
from src.cli import ArgumentParser
from tools.cli import (
    add_launcher_arguments,
    add_sweep_modes,
    one_line_errors,
    require_positive,
    run_sweep_modes,
    sweep_cells,
)

KIND = "precision_check"
PRECISIONS = ("32-true", "bf16-mixed")
METRICS = {"return_train": "eval/train_levels/episode_return", "return_test": "eval/test_levels/episode_return",
           "episode_return": "charts/episode_return", "prediction_error": "variance/prediction_error"}


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.precision_check", description=__doc__.split("\n")[0])
    p.add_argument("--config", default="multiscene_dynamic.yaml", help="config trained at each precision")
    p.add_argument("--seeds", type=int, default=3, help="seeds 0..S-1 per precision")
    p.add_argument("--tracking-uri", default=None, help="MLflow store (default: the config's)")
    p.add_argument("--name", default=None, help="parent run name (default precision_check)")
    p.add_argument("--out", type=Path, default=Path("outputs/precision_check"),
                   help="folder of the comparison JSON and table")
    add_launcher_arguments(p)
    add_sweep_modes(p)
    p.add_argument("overrides", nargs="*", help="key=value overrides for every run")
    args = p.parse_args(argv)
    if args.seeds < 2:
        raise ConfigError(f"--seeds must be >= 2 for a confidence interval, got {args.seeds}")
    require_positive(args, "jobs")
    args.cells = sweep_cells(args, [(seed, prec) for seed in range(args.seeds) for prec in PRECISIONS])
    return args


def definition(args) -> "sweep.Sweep":
    """One cell per (seed, precision) of --config; nothing is created."""
    cfg = load_config(args.config, list(args.overrides))
    cells = [sweep.Cell(args.config, (*args.overrides, f"seed={seed}", f"trainer.precision={prec}"),
                        (("seed", seed), ("precision", prec))) for seed, prec in args.cells]
    key = hashlib.sha1(json.dumps([KIND, args.config, args.seeds, sorted(args.overrides)]).encode()).hexdigest()[:16]
    return sweep.Sweep(KIND, args.name or KIND, experiment_name(cfg), args.tracking_uri or tracking_uri(cfg), cells,
                       out=args.out / key, params={"config": args.config, "seeds": args.seeds,
                                                   "overrides": " ".join(args.overrides)}, key=key)


def collect(args, tracker, parent: str) -> dict:
    """{precision: {measure: [final value per seed, in seed order]}} of the finished cells (the last
    value of each metric, as MLflow holds it)."""
    done = tracker.children(parent, "FINISHED")
    final = {prec: {k: [] for k in METRICS} for prec in PRECISIONS}
    for i, (seed, prec) in enumerate(args.cells):
        if i in done:
            logged = done[i][0].data.metrics
            for key, metric in METRICS.items():
                if metric in logged:
                    final[prec][key].append(logged[metric])
    return final


def summarize(final: dict) -> dict:
    rows = {}
    for prec, values in final.items():
        rows[prec] = {k: dict(zip(("mean", "ci_low", "ci_high"), stats.mean_ci(np.array(v))), n=len(v))
                      for k, v in values.items() if len(v) >= 2}
    tests = {}
    for key in METRICS:  # same seed, two precisions: the paired difference removes the seed's luck
        x, y = np.array(final["bf16-mixed"][key]), np.array(final["32-true"][key])
        if len(x) >= 2 and len(x) == len(y):
            tests[key] = stats.paired_test(x - y).as_dict()
    if tests:
        stats.adjust_family(list(tests.values()), key="p_perm")  # Holm and BH over the measures
        rows["paired_difference"] = tests
    rows["verdict"] = verdict(rows)
    x, y = np.array(final["bf16-mixed"]["return_test"]), np.array(final["32-true"]["return_test"])
    if len(x) >= 2 and len(x) == len(y):
        point, lo, hi = stats.probability_of_improvement_ci(x, y)
        rows["p_bf16_gt_fp32_test_return"] = {"p": point, "ci_low": lo, "ci_high": hi}
    return rows


MARGIN = 0.02  # equivalence: the paired interval within +-2% of fp32's mean final test return


def verdict(rows: dict) -> dict:
    """The pre-registered rule on the final test return (module docstring)."""
    d, fp32 = rows.get("paired_difference", {}).get("return_test"), rows.get("32-true", {}).get("return_test")
    if d is None or fp32 is None:
        return {"verdict": "not measured"}
    bound = MARGIN * abs(fp32["mean"])
    if d["p_perm"] < 0.05:
        word = "changes learning"
    elif -bound <= d["ci_low"] and d["ci_high"] <= bound:
        word = "equivalent"
    else:
        word = "inconclusive"
    return {"verdict": word, "margin": bound, "p_perm": d["p_perm"], "ci_low": d["ci_low"], "ci_high": d["ci_high"]}


def markdown(rows: dict, args, parent: str) -> str:
    keys = [k for k in METRICS if all(k in rows.get(p, {}) for p in PRECISIONS)]
    lines = [f"# bf16 vs fp32 learning check ({args.config}, {args.seeds} seeds, parent run {parent})", "",
             "| precision | " + " | ".join(keys) + " |", "|---" * (len(keys) + 1) + "|"]
    for prec in PRECISIONS:
        cells = [f"{rows[prec][k]['mean']:.4g} [{rows[prec][k]['ci_low']:.4g}, {rows[prec][k]['ci_high']:.4g}]"
                 for k in keys]
        lines.append(f"| {prec} | " + " | ".join(cells) + " |")
    if "paired_difference" in rows:
        d = rows["paired_difference"]
        cells = [f"{d[k]['mean']:+.4g} [{d[k]['ci_low']:+.4g}, {d[k]['ci_high']:+.4g}]" if k in d else "" for k in keys]
        lines.append("| bf16 − fp32 (paired by seed) | " + " | ".join(cells) + " |")
        cells = [f"t {d[k]['p_t']:.3g}, sign flip {d[k]['p_perm']:.3g} (Holm {d[k]['p_holm']:.3g})" if k in d else ""
                 for k in keys]
        lines.append("| paired p, two-sided | " + " | ".join(cells) + " |")
    v = rows.get("verdict", {})
    if "margin" in v:
        lines += ["", f"Verdict on the final test return (the rule fixed in advance: sign-flip p < 0.05, or the "
                      f"interval within ±{v['margin']:.3g}, ±{MARGIN:.0%} of fp32's mean): **{v['verdict']}** "
                      f"(p {v['p_perm']:.3g}, interval [{v['ci_low']:+.4g}, {v['ci_high']:+.4g}])"]
    if "p_bf16_gt_fp32_test_return" in rows:
        r = rows["p_bf16_gt_fp32_test_return"]
        lines += ["", f"P(bf16 > fp32) on the test return: {r['p']:.2f} [{r['ci_low']:.2f}, {r['ci_high']:.2f}]"]
    lines += ["", "Means over seeds with 95% t-intervals; overrides: " + (" ".join(args.overrides) or "none")]
    return "\n".join(lines) + "\n"


def finish(args, tracker, parent: str, out: Path, failures: list, status: str | None = None) -> int:
    final = collect(args, tracker, parent)
    rows = summarize(final)
    text = markdown(rows, args, parent)
    args.out.mkdir(parents=True, exist_ok=True)
    files = [args.out / "precision_check.md", args.out / "precision_check.json"]
    files[0].write_text(text)
    files[1].write_text(json.dumps({"parent_run_id": parent, "final": final, "summary": rows}, indent=2))
    publish(files, tracker.client, parent)
    missing = tracker.finish(parent, status)
    print(text)
    if missing:
        print(f"parent run {parent}: missing cells {missing}", file=sys.stderr)
    return 1 if missing else 0


@one_line_errors
def main(argv=None) -> int:
    args = parse_args(argv)
    return run_sweep_modes(args, definition(args), finish)


if __name__ == "__main__":
    sys.exit(main())
