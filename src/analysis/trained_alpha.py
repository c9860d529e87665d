"""Does the trained alpha name the scene's cluster? A direct measure of a dynamic critic's alpha
(Eq. 8-9) on the multi-scene benchmark, from a checkpoint, on fresh episodes.

The agent plays `episodes` new episodes of the train and of the test scenes (its own sampled
actions, eval mode, env seeds apart from training's and evaluation's). Every step from the cue on
(t >= cue_delay with the delayed cue, every step otherwise) gives alpha_t and the scene's designed
cluster k(M) = M mod K; no weighting by confusion or by value. Per split:

  mean_alpha         K x N_b: each cluster's mean alpha
  accuracy           the share of steps whose argmax alpha names the cluster under the best basis ->
                     cluster map (each basis to the cluster most of its argmax steps belong to)
  largest_share      the largest cluster's share of the steps: what naming one cluster always scores
  nmi                the normalised mutual information of argmax alpha and the cluster
                     (sklearn.metrics.normalized_mutual_info_score: 0 independent, 1 one-to-one)
  own_basis          how many clusters have a basis of their own: a top basis (largest mean alpha)
                     no other cluster shares
  top_basis, top_alpha  per cluster its top basis and that basis' mean alpha

Against the right chance level: h, which alpha reads, encodes the cluster, so any softmax readout
of h names clusters to some degree. `null` replaces the trained alpha layer by NULL_LAYERS random
layers of the trained weight's Frobenius norm (bias 0, the trained temperature) on the same steps
(alpha does not act: the episodes are the same) and gives, for accuracy, NMI and own_basis, the
null's mean, its 95% range (2.5th-97.5th percentiles) and the share of null layers the trained alpha
beats (ties count a half). `probe` is the ceiling of what h allows a linear readout: a logistic
regression of the cluster on h, its accuracy held out by episode (5-fold GroupKFold), beside the
largest cluster's share. A checkpoint whose critic has no learned alpha (baseline, control, an
oracle) gets the probe alone.

curve() summarises several runs' checkpoints along training: each measure's mean over the runs
per env-step count, with its t-interval, beside the return and prediction error the runs logged
by then.
"""
from __future__ import annotations

import json
from pathlib import Path

import mlflow
import numpy as np
import torch
from mlflow.exceptions import MlflowException
from sklearn.linear_model import LogisticRegression
from sklearn.metrics import normalized_mutual_info_score
from sklearn.model_selection import GroupKFold, cross_val_score
from sklearn.pipeline import make_pipeline
from sklearn.preprocessing import StandardScaler

from src.analysis.outputs import save_figure
from src.runtime.runs import metric_history
from src.config.families import family_spec
from src.envs import make_env
from src.errors import ConfigError
from src.rollout.evaluation import acting
from src.rollout.runner import RecurrentRunner
from src.run.checkpoints import datamodule_state, load_checkpoint
from src.runtime.figures import subplots
from src.runtime.tracking import tracking_uri
from src.stats import mean_ci

SEED_OFFSET = 7_919  # the measure's env seeds, apart from training's and the evaluation's
NULL_LAYERS = 16     # random alpha layers per checkpoint and split
NULL_MEASURES = ("accuracy", "nmi", "own_basis")


def cue_start(env_cfg) -> int:
    """The first step whose alpha can know the cue: t = cue_delay for the delayed cue, else 0."""
    m = env_cfg.multiscene
    return int(m.cue_delay) if m.cue == "delayed" else 0


def learned_alpha(agent):
    """The critic's learned alpha layer (the dynamic critic's), else None."""
    return getattr(getattr(agent, "critic", None), "alpha_logits", None)


@torch.no_grad()
def play(agent, cfg, split: str, episodes: int, num_envs: int = 32, seed: int = 0, need_alpha: bool = True) -> dict:
    """Of every step from the cue on, over `episodes` fresh episodes per split (whole batches of
    `num_envs`, rounded up): alpha [N, N_b] (None where the critic has none and not `need_alpha`),
    h [N, hidden] (the critic's input), cluster [N] and episode [N] (an index per episode)."""
    env = make_env(cfg, split, num_envs, seed_offset=SEED_OFFSET + seed)
    start, horizon = cue_start(cfg.env), int(cfg.env.multiscene.horizon)
    alphas, clusters, feats, episode = [], [], [], []
    torch.manual_seed(SEED_OFFSET + seed)
    with acting(agent) as policy:
        seen = []
        hook = policy.critic.register_forward_pre_hook(lambda _, args: seen.append(args[0][0].clone()))
        try:
            runner = RecurrentRunner(env, policy)
            for step in range(-(-episodes // num_envs) * horizon):
                t, cluster = env.t.copy(), env.cluster[env.scene]
                seen.clear()
                out = runner.act()
                if "alpha" not in out.extras and need_alpha:
                    raise ConfigError(f"model.critic={cfg.model.critic!r}: only the dynamic critic has an alpha to measure")
                keep = t >= start
                if "alpha" in out.extras:
                    alphas.append(out.extras["alpha"].numpy()[keep])
                feats.append(seen[0].float().cpu().numpy()[keep])
                clusters.append(cluster[keep])
                episode.append(((step // horizon) * num_envs + np.arange(num_envs))[keep])
                runner.step(out)
        finally:
            hook.remove()
    return {"alpha": np.concatenate(alphas) if alphas else None, "h": np.concatenate(feats),
            "cluster": np.concatenate(clusters), "episode": np.concatenate(episode)}


def null(h: np.ndarray, cluster: np.ndarray, trained: dict, weight_norm: float, num_basis: int,
         num_clusters: int, temperature: float = 1.0, layers: int = NULL_LAYERS, seed: int = 0) -> dict:
    """The random-readout null of the module docstring: per NULL_MEASURES the null's mean, 95% range
    and the share of its layers the `trained` measures beat."""
    rng = np.random.default_rng(seed)
    values = {m: [] for m in NULL_MEASURES}
    for _ in range(layers):
        w = rng.standard_normal((num_basis, h.shape[1]))
        logits = h @ (w * weight_norm / np.linalg.norm(w)).T / temperature
        alpha = np.exp(logits - logits.max(1, keepdims=True))
        m = measures(alpha / alpha.sum(1, keepdims=True), cluster, num_clusters)
        for k in NULL_MEASURES:
            values[k].append(m[k])
    out = {"layers": layers}
    for k, v in values.items():
        v = np.array(v, dtype=float)
        out[k] = {"mean": float(v.mean()), "low": float(np.percentile(v, 2.5)), "high": float(np.percentile(v, 97.5)),
                  "beaten": float(np.mean((trained[k] > v) + 0.5 * (trained[k] == v)))}
    return out


def cluster_probe():
    """The linear probe of the cluster on h: a logistic regression on standardised features."""
    return make_pipeline(StandardScaler(), LogisticRegression(max_iter=2000))


def probe(h: np.ndarray, cluster: np.ndarray, episode: np.ndarray, folds: int = 5) -> dict:
    """cluster_probe's accuracy held out by episode (GroupKFold), beside the largest cluster's share."""
    scores = cross_val_score(cluster_probe(), h, cluster, groups=episode, cv=GroupKFold(min(folds, len(np.unique(episode)))))
    return {"accuracy": float(scores.mean()), "folds": len(scores),
            "largest_share": float(np.bincount(cluster).max() / len(cluster))}


def measures(alpha: np.ndarray, cluster: np.ndarray, num_clusters: int) -> dict:
    """The module docstring's measures of steps' alpha [N, N_b] and their clusters [N]."""
    alpha, cluster = np.asarray(alpha, dtype=float), np.asarray(cluster, dtype=int)
    num_basis = alpha.shape[1]
    mean = np.array([alpha[cluster == k].mean(0) if (cluster == k).any() else np.full(num_basis, np.nan)
                     for k in range(num_clusters)])
    pred = alpha.argmax(1)
    counts = np.zeros((num_basis, num_clusters))
    np.add.at(counts, (pred, cluster), 1)
    top = [int(np.nanargmax(row)) if np.isfinite(row).any() else -1 for row in mean]
    return {"steps": int(len(cluster)), "mean_alpha": mean.tolist(),
            "accuracy": float(counts.max(1).sum() / len(cluster)),
            "largest_share": float(np.bincount(cluster, minlength=num_clusters).max() / len(cluster)),
            "nmi": float(normalized_mutual_info_score(cluster, pred)),
            "own_basis": int(sum(b >= 0 and top.count(b) == 1 for b in top)),
            "top_basis": top, "top_alpha": [float(row[b]) if b >= 0 else float("nan") for row, b in zip(mean, top)]}


def measure_agent(agent, cfg, episodes: int = 256, num_envs: int = 32, seed: int = 0,
                  probe_only: bool = False) -> dict:
    """{split: measures, with the null and the probe} for train and test of a dynamic agent on its
    multi-scene config; `probe_only` (any critic): {split: {"steps", "probe"}}."""
    if not family_spec(cfg).designed_scenes:
        raise ConfigError(f"env.name={cfg.env.name!r}: the trained-alpha measure needs the multi-scene benchmark, "
                          "whose scenes have designed clusters")
    k = int(cfg.env.multiscene.num_clusters)
    layer = learned_alpha(agent)
    out = {}
    for split in ("train", "test"):
        p = play(agent, cfg, split, episodes, num_envs, seed, need_alpha=not probe_only)
        found = {"steps": int(len(p["cluster"])), "probe": probe(p["h"], p["cluster"], p["episode"])}
        if not probe_only:
            if layer is None:
                raise ConfigError(f"model.critic={cfg.model.critic!r}: only the dynamic critic has a learned alpha to measure")
            m = measures(p["alpha"], p["cluster"], k)
            found = {**m, **found, "null": null(p["h"], p["cluster"], m, float(layer.weight.detach().norm()), layer.out_features, k,
                                               float(agent.critic.temperature), seed=seed)}
        out[split] = found
    return out


LOGGED = {"return": "eval/train_levels/episode_return", "pred_error": "variance/prediction_error"}


def logged_at(ckpt: dict, cfg, env_steps: int) -> dict:
    """What the checkpoint's own run logged up to its env steps (LOGGED: the last value at a step
    <= env_steps, None where nothing was logged), from its MLflow store; {} if the store or the run
    is not there."""
    run = ckpt.get("mlflow") or {}
    try:
        client = mlflow.MlflowClient(run.get("tracking_uri") or tracking_uri(cfg))
        hist = {k: metric_history(client, run["run_id"], m) for k, m in LOGGED.items()}
    except (KeyError, MlflowException):
        return {}
    return {k: next((m.value for m in reversed(h) if m.step <= env_steps), None) for k, h in hist.items()}


def measure_checkpoint(path: Path, episodes: int = 256, num_envs: int = 32, seed: int = 0) -> dict:
    """measure_agent on a checkpoint's agent (the probe alone where its critic learns no alpha),
    with its critic, the env steps it was taken at and what its run logged by then (logged_at)."""
    cfg, agent, ckpt = load_checkpoint(Path(path))
    env_steps = int(datamodule_state(ckpt).get("env_steps", 0))
    return {"checkpoint": str(path), "critic": str(cfg.model.critic), "env_steps": env_steps,
            "logged": logged_at(ckpt, cfg, env_steps),
            **measure_agent(agent, cfg, episodes, num_envs, seed, probe_only=learned_alpha(agent) is None)}


TABLE_HEAD = ("| checkpoint | critic | env steps | split | steps | accuracy (null mean [95% range], beats) | "
              "largest share | NMI (null mean [95% range], beats) | own basis (null mean, beats) | "
              "probe of h (held out) | top basis: mean α |\n|---|---|---|---|---|---|---|---|---|---|---|")


def _null_cell(a: dict, k: str) -> str:
    """A measure beside its random-readout null: 'value (null mean [95% range], share beaten)'."""
    n = a["null"][k]
    return f"{a[k]:.2f} ({n['mean']:.2f} [{n['low']:.2f}, {n['high']:.2f}], {n['beaten']:.2f})"


def table_row(rec: dict, split: str) -> str:
    """One line of TABLE_HEAD: a checkpoint's split; "–" where its critic learns no alpha."""
    a = rec[split]
    probe_cell = f"{a['probe']['accuracy']:.2f}"
    if "null" not in a:
        return (f"| {rec['checkpoint']} | {rec.get('critic', '')} | {rec['env_steps']} | {split} | {a['steps']} | – | "
                f"{a['probe']['largest_share']:.2f} | – | – | {probe_cell} | – |")
    n = a["null"]
    tops = ", ".join(f"{b}: {x:.2f}" for b, x in zip(a["top_basis"], a["top_alpha"]))
    return (f"| {rec['checkpoint']} | {rec.get('critic', 'dynamic')} | {rec['env_steps']} | {split} | {a['steps']} | "
            f"{_null_cell(a, 'accuracy')} | {a['largest_share']:.2f} | {_null_cell(a, 'nmi')} | {a['own_basis']} "
            f"({n['own_basis']['mean']:.1f}, {n['own_basis']['beaten']:.2f}) | {probe_cell} | {tops} |")


def final_summary(blocks: dict, split: str = "test") -> str:
    """{label: (a regime-map record, the trained-alpha records of its runs' checkpoints)} as one
    markdown table: per run its setting, critic and seed and its last checkpoint's measures, a
    learned alpha beside its random-readout null (mean [95% range], share beaten), and the probe of
    h for every critic."""
    lines = ["| block | setting | critic | seed | env steps | accuracy (null mean [95% range], beats) | NMI (null mean "
             "[95% range], beats) | clusters with a basis of their own (null mean) | probe of h (largest share) |",
             "|---|---|---|---|---|---|---|---|---|"]
    for label, (regime_record, records) in blocks.items():
        runs = {r["run_id"]: r for r in regime_record["runs"] if r.get("run_id")}
        last = {}
        for rec in records:  # a run's checkpoints lie in <output>/<run id>/checkpoints/: its last one
            run_id = Path(rec["checkpoint"]).parent.parent.name
            if run_id not in last or rec["env_steps"] > last[run_id]["env_steps"]:
                last[run_id] = rec
        for run_id, rec in sorted(last.items(), key=lambda kv: runs[kv[0]]["cell"]):
            a, r = rec[split], runs[run_id]
            p = f"{a['probe']['accuracy']:.2f} ({a['probe']['largest_share']:.2f})"
            if "null" in a:
                cols = [_null_cell(a, "accuracy"), _null_cell(a, "nmi"), f"{a['own_basis']} ({a['null']['own_basis']['mean']:.1f})"]
            else:
                cols = ["–", "–", "–"]
            lines.append(f"| {label} | {r['setting']} | {r['critic']} | {r['seed']} | {rec['env_steps']:,} | "
                         + " | ".join(cols) + f" | {p} |")
    return "\n".join(lines) + "\n"


def load_blocks(folder: Path) -> dict:
    """final_summary's input from a folder of seed blocks (<folder>/seed_S/regime_map.json and
    trained_alpha.json, as the functional test's plan writes them), in seed order."""
    blocks = {}
    for d in sorted(Path(folder).glob("seed_*"), key=lambda p: int(p.name.split("_")[1])):
        if (d / "trained_alpha.json").is_file():
            blocks[d.name.split("_")[1]] = (json.loads((d / "regime_map.json").read_text()),
                                            json.loads((d / "trained_alpha.json").read_text()))
    return blocks


CURVE_MEASURES = ("accuracy", "largest_share", "nmi", "own_basis")


def curve(records: list, split: str = "test") -> list:
    """The measures along training: one row per env-step count of `records` (measure_checkpoint's,
    several runs' checkpoints), with each measure's mean over the runs and its Student t-interval
    (src/stats.py's mean_ci) as {measure: (mean, low, high)}, and n, the runs at that count; the
    runs' LOGGED values too, where every run at that count has one (else None)."""
    by_steps = {}
    for rec in records:
        by_steps.setdefault(int(rec["env_steps"]), []).append(rec)
    rows = []
    for steps, recs in sorted(by_steps.items()):
        shape = np.shape(recs[0][split].get("mean_alpha", []))  # K x N_b: own_basis counts at most min(K, N_b)
        bases = min(shape) if len(shape) == 2 else np.inf
        bounds = {"own_basis": (0, bases)}
        row = {"env_steps": steps, "n": len(recs),
               **{m: mean_ci([r[split][m] for r in recs], bounds=bounds.get(m, (0.0, 1.0))) for m in CURVE_MEASURES}}
        nulls = [r[split].get("null") for r in recs]
        row["null_accuracy"] = mean_ci([n["accuracy"]["mean"] for n in nulls]) if all(nulls) else None
        probes = [r[split].get("probe") for r in recs]
        row["probe"] = mean_ci([p["accuracy"] for p in probes]) if all(probes) else None
        for k in LOGGED:
            values = [(r.get("logged") or {}).get(k) for r in recs]
            row[k] = mean_ci(values) if all(v is not None for v in values) else None
        rows.append(row)
    return rows


def curve_markdown(rows: list, split: str = "test") -> str:
    """curve()'s rows as a markdown table: mean [95% t-interval] over the runs per env-step count."""
    def cell(v, digits=2):
        if v is None:
            return "–"
        mean, low, high = v
        return f"{mean:.{digits}f}" if not np.isfinite(low) else f"{mean:.{digits}f} [{low:.{digits}f}, {high:.{digits}f}]"
    extra = any(r.get("null_accuracy") or r.get("probe") for r in rows)  # records with the null and the probe
    head = (f"| env steps | runs | accuracy ({split}) | largest share | NMI | clusters with a basis of their own "
            + ("| random-readout accuracy (the null's mean) | probe of h (held out) " if extra else "")
            + "| return (the run's last evaluation, train scenes) | prediction error (the run's last) |\n"
            + "|---" * (10 if extra else 8) + "|")
    return "\n".join([head, *(f"| {r['env_steps']:,} | {r['n']} | " + " | ".join(cell(r[m]) for m in CURVE_MEASURES)
                              + (f" | {cell(r.get('null_accuracy'))} | {cell(r.get('probe'))}" if extra else "")
                              + f" | {cell(r['return'])} | {cell(r['pred_error'], 3)} |" for r in rows)])


def write_curve(records: list, path: Path) -> None:
    """The curve as markdown at `path` (test scenes, then train) and a figure beside it (.png):
    argmax-alpha accuracy against the largest cluster's share, and the NMI: per split the mean and
    its interval, and each run's test line (a run: the checkpoints of one folder)."""
    rows = {split: curve(records, split) for split in ("test", "train")}
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text("\n\n".join(f"{split} scenes:\n\n{curve_markdown(r, split)}" for split, r in rows.items()) + "\n")
    fig, axes = subplots(1, 2, figsize=(9, 3.2))
    for ax, measure, label in [(axes[0], "accuracy", "argmax-α accuracy"), (axes[1], "nmi", "NMI")]:
        for split, r in rows.items():
            x = [row["env_steps"] for row in r]
            mean, low, high = (np.array([row[measure][i] for row in r]) for i in range(3))
            ax.plot(x, mean, marker="o", label=split)
            ax.fill_between(x, low, high, alpha=0.2)
        runs = {}
        for rec in records:  # each run's own test line (a run: the checkpoints of one folder)
            runs.setdefault(str(Path(rec["checkpoint"]).parent), []).append((rec["env_steps"], rec["test"][measure]))
        for i, line in enumerate(runs.values()):
            ax.plot(*zip(*sorted(line)), color="grey", lw=0.8, alpha=0.6, label="each run (test)" if i == 0 else None)
        if measure == "accuracy":
            ax.plot(x, [row["largest_share"][0] for row in rows["test"]], "k--", lw=1, label="largest share")
        ax.set(xlabel="env steps", ylabel=label)
        ax.legend(fontsize=8)
    save_figure(fig, path.with_suffix(".png"), dpi=110)
