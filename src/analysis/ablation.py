"""The dynamic critic's paper-silent choices, ablated (tools/ablation.py is its command line).

A fixed grid, written down before it is run: the regime map's `default` and `delayed_cue` settings
x the VARIANTS below x seeds, each a multi-scene dynamic run at the map's budget. Per run: the
regime map's MEASURES (return, prediction error, E[psi^2], KL) from its MLflow history and the
trained alpha of its final checkpoint (src/analysis/trained_alpha.py: accuracy of argmax alpha
under the best basis -> cluster map, NMI, clusters with a basis of their own; test scenes).
Per setting and variant: variant - today's choice (`default`), paired by seed (src/stats.py's
paired test), one family for the whole table (Holm's p and Benjamini-Hochberg's q of each t-test).
"""
from __future__ import annotations

import hashlib
import json
from dataclasses import dataclass

import numpy as np

from src import stats
from src.analysis import regime
from src.analysis.mechanism import checkpoint_of
from src.analysis.trained_alpha import measure_checkpoint

SETTINGS = ("default", "delayed_cue")
# name -> (overrides of multiscene_dynamic.yaml, what it changes); "default" is today's choice of each
VARIANTS = {
    "default": ((), "today's choices: alpha layer gain 0.01, mu biases 0, temperature 1, one learning rate"),
    "alpha_gain_1": (("model.alpha_init_gain=1.0",), "alpha layer's orthogonal init gain 1 (alpha starts non-uniform)"),
    "mu_spread_1": (("model.mu_bias_spread=1.0",), "mu biases start evenly spaced over [-1, +1]"),
    "temperature_0.5": (("model.alpha_temperature=0.5",), "alpha = softmax(logits / 0.5)"),
    "critic_lr_x3": (("algo.critic_lr_scale=3.0",), "the critic head learns at 3 x the agent's rate"),
    "balance_0.1": (("algo.balance_coef=0.1",), "beyond the paper: + 0.1 x KL(mean alpha || uniform)"),
}
ALPHA = ("accuracy", "nmi", "own_basis")  # of the test scenes' trained alpha
MEASURES = (*regime.MEASURES, *(f"alpha_{k}" for k in ALPHA))


@dataclass(frozen=True)
class Grid:
    settings: tuple
    variants: tuple
    seeds: int
    steps: int
    overrides: tuple = ()

    @property
    def cells(self) -> list:
        return [(g, v, s) for g in self.settings for v in self.variants for s in range(self.seeds)]

    @property
    def key(self) -> str:
        return hashlib.sha1(json.dumps(["ablation", list(self.settings), list(self.variants), self.seeds, self.steps,
                                        sorted(self.overrides)]).encode()).hexdigest()[:16]

    def overrides_of(self, setting: str, variant: str, seed: int) -> tuple:
        return (*regime.SETTINGS[setting][0], *VARIANTS[variant][0], f"seed={seed}",
                f"trainer.total_steps={self.steps}", *self.overrides)


def run_record(client, run, alpha_episodes: int, seed: int) -> dict:
    """A finished run's MEASURES: the regime map's, and its checkpoint's trained alpha (None without one)."""
    out = regime.run_measures(client, run)
    ckpt = checkpoint_of(run)
    alpha = measure_checkpoint(ckpt, alpha_episodes, seed=seed)["test"] if ckpt and alpha_episodes else None
    out.update({f"alpha_{k}": (float(alpha[k]) if alpha else None) for k in ALPHA})
    return out


def collect(grid: Grid, client, done: dict, parent: str, alpha_episodes: int = 256) -> dict:
    """The record: per cell its run and MEASURES; per setting and variant the paired comparison with
    the default, adjusted over the table."""
    runs = []
    for i, (g, v, seed) in enumerate(grid.cells):
        run = done[i][0] if i in done else None
        runs.append({"cell": i, "setting": g, "variant": v, "seed": seed, "run_id": run and run.info.run_id,
                     **({k: None for k in MEASURES} if run is None else run_record(client, run, alpha_episodes, seed))})
    rows = []
    for g in grid.settings:
        by = {v: {r["seed"]: r for r in runs if r["setting"] == g and r["variant"] == v} for v in grid.variants}
        for v in grid.variants[1:]:
            rows.append({"setting": g, "variant": v, "what": VARIANTS[v][1],
                         "vs_default": {m: regime.compare({s: r[m] for s, r in by[grid.variants[0]].items()},
                                                          {s: r[m] for s, r in by[v].items()}) for m in MEASURES},
                         "means": {m: _mean([r[m] for r in by[v].values()]) for m in MEASURES}})
        rows.append({"setting": g, "variant": grid.variants[0], "what": VARIANTS[grid.variants[0]][1], "vs_default": {},
                     "means": {m: _mean([r[m] for r in by[grid.variants[0]].values()]) for m in MEASURES}})
    stats.adjust_family([c for row in rows for c in row["vs_default"].values() if c.get("pairs")])
    return {"parent_run_id": parent, "key": grid.key, "steps": grid.steps, "seeds": grid.seeds,
            "variants": list(grid.variants), "overrides": list(grid.overrides), "runs": runs, "rows": rows}


def _mean(values) -> float | None:
    values = [x for x in values if x is not None]
    return float(np.mean(values)) if values else None


def _cell(c: dict) -> str:
    if not c.get("pairs"):
        return "n/a"
    text = f"{c['diff']:+.3g} [{c['ci_low']:+.3g}, {c['ci_high']:+.3g}]"
    return f"**{text}**" if c.get("p_holm", 1.0) < 0.05 else text


SHOWN = ("return_auc", "return_final", "pred_error_final", "alpha_accuracy", "alpha_nmi", "alpha_own_basis")


def markdown(result: dict) -> str:
    """Per setting: each variant's means, and its paired difference from the default (bold:
    survives Holm over the table); the family's summary."""
    lines = []
    for g in dict.fromkeys(r["setting"] for r in result["rows"]):
        lines += [f"## {g}", "", "| variant | " + " | ".join(SHOWN) + " |", "|---|" + "---|" * len(SHOWN)]
        for row in (r for r in result["rows"] if r["setting"] == g):
            means = " | ".join("n/a" if row["means"][m] is None else f"{row['means'][m]:.3g}" for m in SHOWN)
            lines.append(f"| {row['variant']} (mean) | {means} |")
            if row["vs_default"]:
                lines.append(f"| − default | " + " | ".join(_cell(row["vs_default"][m]) for m in SHOWN) + " |")
        lines.append("")
    tests = [c for row in result["rows"] for c in row["vs_default"].values() if c.get("pairs")]
    found = [(row["setting"], row["variant"], m) for row in result["rows"] for m, c in row["vs_default"].items()
             if c.get("p_holm", 1.0) < 0.05]
    raw = sum(c["p_t"] < 0.05 for c in tests if np.isfinite(c["p_t"]))
    lines += [f"Differences: variant − default, paired by seed, mean [95% t-interval]; bold: the paired t-test survives "
              f"Holm over the table's {len(tests)} tests (all measures, both settings). Raw p < 0.05: {raw} "
              f"(chance alone about {0.05 * len(tests):.1f}); surviving Holm: {len(found)}"
              + (" (" + "; ".join(" ".join(f) for f in found) + ")." if found else "."), "",
              "| variant | what it changes | overrides |", "|---|---|---|"]
    lines += [f"| {v} | {VARIANTS[v][1]} | {' '.join(VARIANTS[v][0]) or '(none)'} |" for v in result["variants"]]
    done = sum(r["run_id"] is not None for r in result["runs"])
    lines += ["", f"Runs finished: {done} of {len(result['runs'])} ({result['seeds']} seeds, {result['steps']} env steps a run)."]
    return "\n".join(lines) + "\n"
