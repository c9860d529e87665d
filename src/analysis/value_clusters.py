"""GMM clustering of scene-specific values V(s, M) and an AIC choice of N_b (paper §3.1 Fig. 2, §7.2
Fig. 7): the library of tools/cluster_values.py, whose docstring describes the two fits (1-D
mixtures per state; mixtures over levels after a PCA projection, AIC/BIC against C) and their
outputs. The config it writes for N_b: `_base_` a dynamic config and model.num_basis = C, checked
by load_config."""
from __future__ import annotations

import json
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from sklearn.decomposition import PCA
from threadpoolctl import threadpool_limits

from src.analysis.mixtures import information_criteria, mixture_fits
from src.analysis.outputs import save_figure
from src.config import load_config, resolve_config_path
from src.config.schema import CONFIG_DIR
from src.errors import ConfigError
from src.runtime.figures import subplots

COVARIANCES = ("diag", "full", "spherical", "tied")


@dataclass(frozen=True)
class FitOptions:
    """The multivariate fit: PCA keeping `pca_variance` (at most `pca_max` dims), then
    GaussianMixture(C, `covariance`) for C = 1..`max_components` with `n_init` restarts."""
    max_components: int = 10
    pca_variance: float = 0.9
    pca_max: int = 10
    covariance: str = "tied"
    n_init: int = 5
    seed: int = 0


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


def multivariate_aic(values: np.ndarray, fit: FitOptions) -> dict:
    """AIC (and BIC) of GMMs with C = 1..max on the levels' value vectors, after PCA (module docstring)."""
    N, K = values.shape
    pca = PCA(min(fit.pca_max, N - 1, K), svd_solver="full").fit(values)
    cum = np.cumsum(pca.explained_variance_ratio_)
    dims = min(int(np.searchsorted(cum, fit.pca_variance)) + 1, len(cum))
    x = pca.transform(values)[:, :dims]
    cs = list(range(1, min(fit.max_components, N) + 1))
    aic, bic = information_criteria(x, mixture_fits(x, cs, fit.covariance, fit.n_init, fit.seed))
    return {"components": cs, "aic": aic, "aic_per_level": [a / N for a in aic], "best": cs[int(np.argmin(aic))],
            "bic": bic, "best_bic": cs[int(np.argmin(bic))], "pca_dims": dims,
            "pca_explained_variance": float(cum[dims - 1])}


def plot_aic(results: list, path: Path) -> None:
    """AIC / N against C, one curve per values file, its minimum starred (paper Fig. 7)."""
    fig, ax = subplots(figsize=(5, 3.6))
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
    """Per chosen state, the histogram of its values across levels, the fitted mixture and its
    components (paper Fig. 2)."""
    fig, axes = subplots(1, len(chosen), figsize=(3.2 * len(chosen), 2.8), squeeze=False)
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
    """configs/NAME.yaml, or NAME itself when it has a '/' or ends in .yaml."""
    return Path(name) if "/" in name or name.endswith(".yaml") else CONFIG_DIR / f"{name}.yaml"


def write_config(path: Path, base: str, best: int, source: str, force: bool) -> None:
    """configs/NAME.yaml with _base_ and model.num_basis, checked by load_config, written atomically."""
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


def analyse(paths: list, key: str, fit: FitOptions, plot_states: int, per_state: int) -> list:
    """Per values file: its values and meta, the per-state 1-D fits of the `plot_states` most spread
    states and of `per_state` random ones, and the multivariate AIC curve."""
    results = []
    for path in paths:
        values, meta = load_values(path, key)
        N, K = values.shape
        plotted = spread_states(values, plot_states)
        rng = np.random.default_rng(fit.seed)
        summary_states = sorted(rng.choice(K, min(K, per_state), replace=False).tolist())
        with threadpool_limits(1):  # tiny fits: extra BLAS threads only contend for the cores
            fits = per_state_fits(values, sorted(set(plotted) | set(summary_states)), fit.seed)
            multi = multivariate_aic(values, fit)
        label = f"{meta.get('game', path.stem)}{'' if key == 'values' else ' ' + key}, N={N} levels, K={K} states"
        results.append({"file": str(path), "label": label, "meta": meta, "values": values, "fits": fits,
                        "plotted": plotted, "multivariate": multi,
                        "per_state_components": {k: fits[k].n_components for k in summary_states}})
    return results
