"""GMM clustering of scene-specific values V(s, M) and an AIC choice of N_b (paper §3.1 Fig. 2, §7.2 Fig. 7).

    python tools/cluster_values.py --values FILE.npz [FILE.npz ...] [--max-components 10]
        [--key values] [--pca-variance 0.9] [--pca-max 10] [--covariance tied] [--n-init 5] [--seed 0] [--plot-states 4] [--per-state 50] [--out DIR]
        [--write-config NAME [--base CONFIG] [--force]] [--tracking-uri URI] [--no-log]

FILE is the npz of tools/estimate_true_values.py: `values` [N levels x K states] (rows: levels;
--key rollout_values clusters the Monte Carlo matrix of a multiscene `--method both` file instead).
  * Per state (Fig. 2): a 1-D GaussianMixture over the N values {V(s_k, M_i)}, with 1..min(5, N-1)
    components chosen by AIC (one k-means init each); states_gmm.png shows the --plot-states states
    whose values spread most across levels: histogram, fitted mixture density and its components;
    clusters.json counts the chosen components over --per-state random states.
  * Over states (Fig. 7): the N levels are the samples, each a K-dim vector V(., M_i). K is often
    larger than N (the paper: N=50 or 500, K=1000), where a K-dim Gaussian per component has more
    parameters than data; so the rows are first projected on the fewest principal components that
    keep --pca-variance of the variance across levels (at most --pca-max and N-1), then
    GaussianMixture(C, covariance_type=--covariance) is fitted for C = 1..--max-components (C <= N)
    with --n-init restarts. Default 'tied' (one covariance shared by the components): with 'full' or
    'diag' a component can collapse onto one or two levels, its likelihood grows without bound and
    the AIC keeps falling with C (measured: C=10 chosen on one-cluster data with N=64).
    aic.png plots AIC / N against C (one curve per file); the best C is the AIC minimum (the BIC
    minimum is reported too: AIC over-estimates C when the clusters hold few levels each).
Writes aic.png, states_gmm.png and clusters.json to --out (default outputs/clusters/<file stem>),
prints a table and the best C, and logs the three files and the AIC curve to a run in MLflow
experiment 'analysis' (tags kind=clusters, source_run_id = the values' source run).
--write-config NAME: configs/NAME.yaml (or NAME as a path if it has a '/' or ends in .yaml) with
`_base_` the dynamic config of the values' game (--base to choose another) and model.num_basis = C;
refuses to overwrite without --force. Bad arguments or files: one 'error:' line, exit 2, nothing written.
"""
from __future__ import annotations

import json
import os
import shutil
import sys
import tempfile
from pathlib import Path

import numpy as np

from src.analysis.mixtures import information_criteria, mixture_fits
from src.analysis.outputs import publish, save_figure
from src.config.schema import CONFIG_DIR
from src.errors import ConfigError
from tools.cli import ArgumentParser, one_line_errors, require_positive

EXPERIMENT = "analysis"
COVARIANCES = ("diag", "full", "spherical", "tied")


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.cluster_values", description=__doc__.split("\n")[0])
    p.add_argument("--values", nargs="+", required=True, type=Path, help="npz file(s) from estimate_true_values")
    p.add_argument("--key", default="values", help="the npz array to cluster (e.g. rollout_values)")
    p.add_argument("--max-components", type=int, default=10, help="fit GMMs of 1..K components")
    p.add_argument("--pca-variance", type=float, default=0.9, help="share of the variance the PCs keep")
    p.add_argument("--pca-max", type=int, default=10, help="at most this many PCs (and N-1)")
    p.add_argument("--covariance", choices=COVARIANCES, default="tied", help="GMM covariance type (scikit-learn)")
    p.add_argument("--n-init", type=int, default=5, help="EM restarts per GMM")
    p.add_argument("--seed", type=int, default=0, help="GMM and state-sampling seed")
    p.add_argument("--plot-states", type=int, default=4, help="states drawn in the value-histogram figure")
    p.add_argument("--per-state", type=int, default=50, help="states (random) in the per-state 1-D summary")
    p.add_argument("--out", type=Path, default=None, help="output folder (default outputs/clusters/<first values file>)")
    p.add_argument("--write-config", default=None, metavar="NAME", help="write configs/NAME with model.num_bases = the AIC choice")
    p.add_argument("--base", default=None, help="_base_ of --write-config (default <game>_dynamic.yaml)")
    p.add_argument("--force", action="store_true", help="overwrite the --write-config file")
    p.add_argument("--tracking-uri", default=None, help="MLflow store (default: the values' run's)")
    p.add_argument("--no-log", action="store_true", help="print and write files only; log nothing to MLflow")
    args = p.parse_args(argv)
    if not 0 < args.pca_variance <= 1:
        raise ConfigError(f"--pca-variance must lie in (0, 1], got {args.pca_variance}")
    require_positive(args, "max_components", "pca_max", "n_init", "plot_states", "per_state")
    if args.write_config is not None and len(args.values) != 1:
        raise ConfigError("--write-config takes one --values file (the best C differs per file)")
    return args


def load_values(path: Path, key: str = "values") -> tuple[np.ndarray, dict]:
    """(values [N, K], meta) of an estimate_true_values npz, checked."""
    if not path.is_file():
        raise ConfigError(f"--values {path} does not exist")
    try:
        with np.load(path, allow_pickle=False) as data:
            values = np.asarray(data[key], dtype=float)
            meta = json.loads(str(data["meta"])) if "meta" in data.files else {}
    except KeyError:
        raise ConfigError(f"--values {path} has no '{key}' array (not written by estimate_true_values?)") from None
    except Exception as exc:
        raise ConfigError(f"--values {path} cannot be read as an npz file: {type(exc).__name__}") from None
    if values.ndim != 2 or min(values.shape) < 2:
        raise ConfigError(f"--values {path}: 'values' must be [N levels x K states] with N, K >= 2, "
                          f"got shape {values.shape}")
    if not np.isfinite(values).all():
        raise ConfigError(f"--values {path}: 'values' has non-finite entries (a Procgen rollout matrix has "
                          "only own-level entries; cluster the fine-tuned matrix)")
    return values, meta


def per_state_fits(values: np.ndarray, states, seed: int, max_c: int = 5) -> dict:
    """For each state k in `states`, the AIC-best 1-D GMM over the levels' values (one k-means init)."""
    best = {}
    for k in states:
        x = values[:, k:k + 1]
        fits = mixture_fits(x, range(1, min(max_c, len(x) - 1) + 1), seed=seed)
        best[int(k)] = fits[int(np.argmin([g.aic(x) for g in fits]))]
    return best


def spread_states(values: np.ndarray, count: int) -> list:
    """The `count` states whose values spread most across levels (the ones plotted)."""
    return [int(k) for k in np.argsort(-values.std(axis=0), kind="stable")[:count]]


def multivariate_aic(values: np.ndarray, args) -> dict:
    """AIC (and BIC) of GMMs with C = 1..max on the levels' value vectors, after PCA (module docstring)."""
    from sklearn.decomposition import PCA

    N, K = values.shape
    pca = PCA(min(args.pca_max, N - 1, K), svd_solver="full").fit(values)
    cum = np.cumsum(pca.explained_variance_ratio_)
    dims = min(int(np.searchsorted(cum, args.pca_variance)) + 1, len(cum))
    x = pca.transform(values)[:, :dims]
    cs = list(range(1, min(args.max_components, N) + 1))
    aic, bic = information_criteria(x, mixture_fits(x, cs, args.covariance, args.n_init, args.seed))
    return {"components": cs, "aic": aic, "aic_per_level": [a / N for a in aic], "best": cs[int(np.argmin(aic))],
            "bic": bic, "best_bic": cs[int(np.argmin(bic))], "pca_dims": dims,
            "pca_explained_variance": float(cum[dims - 1])}


def plot_aic(results: list, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, ax = plt.subplots(figsize=(5, 3.6))
    for i, r in enumerate(results):
        a = r["multivariate"]
        ax.plot(a["components"], a["aic_per_level"], marker="o", ms=4, color=f"C{i}",
                label=f"{r['label']} (best C={a['best']})")
        ax.plot([a["best"]], [a["aic_per_level"][a["best"] - 1]], "*", ms=14, color=f"C{i}")
    ax.set(xlabel="GMM components C", ylabel="AIC / N", title="AIC of GMM fits to V(s, M) (paper Fig. 7)")
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7)
    save_figure(fig, path)


def plot_states(values: np.ndarray, fits: dict, chosen: list, label: str, path: Path) -> None:
    import matplotlib
    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(chosen), figsize=(3.2 * len(chosen), 2.8), squeeze=False)
    for ax, k in zip(axes[0], chosen):
        x, g = values[:, k], fits[k]
        pad = 0.1 * (x.max() - x.min() + 1e-9)
        grid = np.linspace(x.min() - pad, x.max() + pad, 300)
        ax.hist(x, bins=min(30, max(5, len(x) // 2)), density=True, color="lightgray", edgecolor="gray")
        ax.plot(grid, np.exp(g.score_samples(grid[:, None])), "k", lw=1.5, label=f"GMM, {g.n_components} comp.")
        for w, m, v in zip(g.weights_, g.means_[:, 0], g.covariances_.reshape(-1)):
            ax.plot(grid, w * np.exp(-(grid - m) ** 2 / (2 * v)) / np.sqrt(2 * np.pi * v), "--", lw=1)
        ax.set(title=f"state {k}", xlabel=f"V(s_{k}, M) over {len(x)} levels")
        ax.legend(fontsize=7)
    axes[0, 0].set_ylabel("density")
    fig.suptitle(f"Per-state value distributions across levels (paper Fig. 2): {label}", fontsize=9)
    save_figure(fig, path)


def config_path(name: str) -> Path:
    return Path(name) if "/" in name or name.endswith(".yaml") else CONFIG_DIR / f"{name}.yaml"


def write_config(path: Path, base: str, best: int, source: str, force: bool) -> None:
    """configs/NAME.yaml with _base_ and model.num_basis, checked by load_config, written atomically."""
    from src.config import load_config, resolve_config_path

    if path.exists() and not force:
        raise ConfigError(f"--write-config {path} exists; pass --force to overwrite")
    base_path = resolve_config_path(base).resolve()
    path.parent.mkdir(parents=True, exist_ok=True)
    rel = base_path.name if base_path.parent == path.parent.resolve() else str(base_path)
    text = (f"# N_b chosen by tools/cluster_values.py: the AIC-best number of GMM components on {source}\n"
            f"_base_: {rel}\nmodel:\n  critic: dynamic\n  num_basis: {best}\n")
    fd, tmp = tempfile.mkstemp(dir=path.parent, prefix=f".{path.stem}.", suffix=".yaml")
    try:
        with os.fdopen(fd, "w") as f:
            f.write(text)
        cfg = load_config(tmp)  # the new file must load as a valid run config
        if cfg.model.num_basis != best:
            raise ConfigError(f"--write-config: {path} does not set model.num_basis={best}")
        os.replace(tmp, path)
    finally:
        Path(tmp).unlink(missing_ok=True)


def analyse(args) -> list:
    from threadpoolctl import threadpool_limits

    results = []
    for path in args.values:
        values, meta = load_values(path, args.key)
        N, K = values.shape
        plotted = spread_states(values, args.plot_states)
        rng = np.random.default_rng(args.seed)
        summary_states = sorted(rng.choice(K, min(K, args.per_state), replace=False).tolist())
        with threadpool_limits(1):  # tiny fits: extra BLAS threads only contend for the cores
            fits = per_state_fits(values, sorted(set(plotted) | set(summary_states)), args.seed)
            multi = multivariate_aic(values, args)
        label = f"{meta.get('game', path.stem)}{'' if args.key == 'values' else ' ' + args.key}, N={N} levels, K={K} states"
        results.append({"file": str(path), "label": label, "meta": meta, "values": values, "fits": fits,
                        "plotted": plotted, "multivariate": multi,
                        "per_state_components": {k: fits[k].n_components for k in summary_states}})
    return results


def log_run(uri: str, files: list, results: list) -> str:
    from src.runtime.tracking import tool_run

    meta = results[0]["meta"]
    tags = {"kind": "clusters", "source_run_id": str(meta.get("source_run_id")),
            "values_files": ",".join(r["file"] for r in results)[:5000]}
    with tool_run(uri, EXPERIMENT, "cluster_values", tags) as (client, rid):
        a = results[0]["multivariate"]
        client.log_metric(rid, "best_num_components", a["best"])
        for c, value in zip(a["components"], a["aic_per_level"]):
            client.log_metric(rid, "aic_per_level", value, step=c)
        publish(files, client, rid)
    return rid


@one_line_errors
def main(argv=None) -> int:
    args = parse_args(argv)
    target = config_path(args.write_config) if args.write_config else None
    if target is not None and target.exists() and not args.force:
        raise ConfigError(f"--write-config {target} exists; pass --force to overwrite")
    results = analyse(args)
    first = results[0]
    out = args.out or Path("outputs/clusters") / Path(first["file"]).stem
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out, prefix=".tmp."))
    try:
        plot_aic(results, tmp / "aic.png")
        plot_states(first["values"], first["fits"], first["plotted"], first["label"], tmp / "states_gmm.png")
        summary = [{"file": r["file"], "label": r["label"], "source_run_id": r["meta"].get("source_run_id"),
                    "covariance": args.covariance, "n_init": args.n_init, **r["multivariate"],
                    "per_state_components": r["per_state_components"],
                    "designed_clusters": r["meta"].get("designed_clusters")} for r in results]
        summary[0]["plotted_states"] = first["plotted"]
        (tmp / "clusters.json").write_text(json.dumps(summary, indent=2))
        files = [tmp / n for n in ("aic.png", "states_gmm.png", "clusters.json")]
        rid = None
        if not args.no_log:
            from src.runtime.tracking import tracking_uri
            rid = log_run(args.tracking_uri or first["meta"].get("source_tracking_uri") or tracking_uri(),
                          files, results)
        if target is not None:
            base = args.base or f"{first['meta'].get('game', 'coinrun')}_dynamic.yaml"
            write_config(target, base, first["multivariate"]["best"], first["file"], args.force)
        for f in files:
            os.replace(f, out / f.name)
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    for r in results:
        a = r["multivariate"]
        counts = np.bincount(list(r["per_state_components"].values()), minlength=6)[1:]
        print(f"{r['label']}: PCA {a['pca_dims']} dims ({a['pca_explained_variance']:.1%} of the variance), "
              f"{args.covariance} covariance")
        print("  C      " + " ".join(f"{c:>8d}" for c in a["components"]))
        print("  AIC/N  " + " ".join(f"{v:8.3f}" for v in a["aic_per_level"]))
        print(f"  per-state 1-D GMMs ({len(r['per_state_components'])} states): with 1..5 components: "
              f"{counts.tolist()}")
        print(f"best C = {a['best']} (BIC: {a['best_bic']})" + (f" (designed: {r['meta']['designed_clusters']})"
                                         if r["meta"].get("designed_clusters") else ""))
    print(f"wrote {out}/aic.png, states_gmm.png, clusters.json" + (f"; MLflow run {rid}" if rid else "")
          + (f"; config {target}" if target is not None else ""))
    return 0


if __name__ == "__main__":
    sys.exit(main())
