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

from src.analysis import value_clusters as vc
from src.analysis.outputs import publish
from src.cli import ArgumentParser
from src.errors import ConfigError
from src.runtime.tracking import tool_run, tracking_uri
from tools.cli import one_line_errors, require_positive

EXPERIMENT = "analysis"


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.cluster_values", description=__doc__.split("\n")[0])
    p.add_argument("--values", nargs="+", required=True, type=Path, help="npz file(s) from estimate_true_values")
    p.add_argument("--key", default="values", help="the npz array to cluster (e.g. rollout_values)")
    p.add_argument("--max-components", type=int, default=10, help="fit GMMs of 1..K components")
    p.add_argument("--pca-variance", type=float, default=0.9, help="share of the variance the PCs keep")
    p.add_argument("--pca-max", type=int, default=10, help="at most this many PCs (and N-1)")
    p.add_argument("--covariance", choices=vc.COVARIANCES, default="tied", help="GMM covariance type (scikit-learn)")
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


def log_run(uri: str, files: list, results: list) -> str:
    """The analysis run (experiment 'analysis', kind=clusters): the best C, the AIC curve, the files."""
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
    target = vc.config_path(args.write_config) if args.write_config else None
    if target is not None and target.exists() and not args.force:
        raise ConfigError(f"--write-config {target} exists; pass --force to overwrite")
    fit = vc.FitOptions(args.max_components, args.pca_variance, args.pca_max, args.covariance, args.n_init, args.seed)
    results = vc.analyse(args.values, args.key, fit, args.plot_states, args.per_state)
    first = results[0]
    out = args.out or Path("outputs/clusters") / Path(first["file"]).stem
    out.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(dir=out, prefix=".tmp."))
    try:
        vc.plot_aic(results, tmp / "aic.png")
        vc.plot_states(first["values"], first["fits"], first["plotted"], first["label"], tmp / "states_gmm.png")
        summary = [{"file": r["file"], "label": r["label"], "source_run_id": r["meta"].get("source_run_id"),
                    "covariance": args.covariance, "n_init": args.n_init, **r["multivariate"],
                    "per_state_components": r["per_state_components"],
                    "designed_clusters": r["meta"].get("designed_clusters")} for r in results]
        summary[0]["plotted_states"] = first["plotted"]
        (tmp / "clusters.json").write_text(json.dumps(summary, indent=2))
        files = [tmp / n for n in ("aic.png", "states_gmm.png", "clusters.json")]
        rid = None
        if not args.no_log:
            rid = log_run(args.tracking_uri or first["meta"].get("source_tracking_uri") or tracking_uri(),
                          files, results)
        if target is not None:
            base = args.base or f"{first['meta'].get('game', 'coinrun')}_dynamic.yaml"
            vc.write_config(target, base, first["multivariate"]["best"], first["file"], args.force)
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
