"""The supervised check of the critic heads (the paper's §6.1 protocol, in small): does anything in
Eq. 8-9 reward an informative alpha when the features are fixed?

From a trained agent's checkpoint on the multi-scene benchmark: on-policy states s_t of the train
scenes (t uniform over the episode), the LSTM output h_t the critic reads, the scene's designed
cluster k(M), and the Monte Carlo true value V(s_t, M) of the agent's policy (src/diagnostics/
true_values.py: every first action, `rollouts` rollouts each). Then only a head is fitted, on the
frozen h, to V by mean squared error (Adam, full batch), with `restarts` initialisations each:

  linear         the baseline's FC(h -> 1)
  dynamic        Eq. 8-9 with this project's init (alpha layer gain 0.01, mu biases 0)
  dynamic_spread alpha layer gain 1, mu biases spread over [-sd(V), +sd(V)]
  control        the parameter-matched FC(h -> 2 N_b) -> ReLU -> FC(-> 1)
  mlp            a flexible head, FC(h -> 128) -> ReLU -> FC(-> 128) -> ReLU -> FC(-> 1): the ceiling of
                 what the frozen h allows any head
  oracle         Eq. 8-9 with alpha the true one-hot cluster from the cue's step on, uniform before it
                 (what the agent could know; the oracle_after_cue critic, src/models/critics.py; only
                 mu is fitted)

and on a positive control target, y = a_{k(M)} . h + c_{k(M)} with a random linear map per cluster:
not linear in h, exactly what a dynamic head whose alpha names the cluster can fit. The first half
of the states fits, the second half measures the prediction error E[(y - y_hat)^2] (over all of
them, and apart over the states before the cue and from it on) and, for the heads with an alpha, its separation of the clusters (src/analysis/trained_alpha.measures, over the
held-out states from the cue on). A linear probe (multinomial logistic regression of the cluster on
h, scikit-learn) says how well h encodes the cluster at all: where the probe names the cluster and
the dynamic head's alpha does not, the head's fit is what fails; where the probe fails too, the
features do.
"""
from __future__ import annotations

import numpy as np
import torch
from torch import nn

from src.analysis.trained_alpha import cluster_probe, measures
from src.diagnostics.true_values import monte_carlo_q, sample_on_policy, snapshot_carry
from src.envs import make_env
from src.models.critics import BaselineCritic, ControlCritic, DynamicCritic, OracleCritic
from src.rollout.evaluation import acting
from src.rollout.runner import policy_step

HEADS = ("linear", "dynamic", "dynamic_spread", "control", "mlp", "oracle")
SEED_OFFSET = 104_729  # the check's env seeds, apart from training's and evaluation's


@torch.no_grad()
def record(agent, cfg, num_states: int, rollouts: int, seed: int = 0, chunk: int = 256) -> dict:
    """h [N, H], v [N] (Monte Carlo V(s, M)), v_hat [N] (the trained head's), cluster [N], t [N]."""
    parts = []
    with acting(agent) as policy:
        for i, start in enumerate(range(0, num_states, chunk)):
            n = min(chunk, num_states - start)
            generator = torch.Generator().manual_seed(SEED_OFFSET + seed * 1000 + i)
            env = make_env(cfg, "train", num_envs=n, seed_offset=SEED_OFFSET + seed * 1000 + i)
            stop_at = env.rng.integers(0, cfg.env.multiscene.horizon, n)
            snap = sample_on_policy(policy, env, stop_at, generator)
            seen = []
            hook = policy.critic.register_forward_pre_hook(lambda _, args: seen.append(args[0][0].clone()))
            try:
                policy_step(policy, snapshot_carry(snap), action=torch.zeros(n, dtype=torch.long))
            finally:
                hook.remove()
            mc_env = make_env(cfg, "train", num_envs=n * env.spec.num_actions * rollouts,
                              seed_offset=SEED_OFFSET + seed * 1000 + i + 500)
            est = monte_carlo_q(policy, snap, mc_env, rollouts, cfg.algo.gamma, generator)
            es = snap["env_state"]
            parts.append({"h": seen[0].float().numpy(), "v": est["v"].numpy(), "v_hat": est["v_hat"].numpy(),
                          "cluster": env.cluster[es["scene"]], "t": np.asarray(es["t"])})
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


class MLPHead(nn.Module):
    """The flexible ceiling: FC(h -> 128) -> ReLU -> FC(-> 128) -> ReLU -> FC(-> 1)."""

    def __init__(self, in_features: int, width: int = 128):
        super().__init__()
        self.net = nn.Sequential(nn.Linear(in_features, width), nn.ReLU(), nn.Linear(width, width), nn.ReLU(),
                                 nn.Linear(width, 1))

    def forward(self, h: torch.Tensor) -> dict:
        return {"value": self.net(h).squeeze(-1)}


def make_head(kind: str, in_features: int, num_basis: int, target_sd: float, cue_from: int = 0) -> nn.Module:
    if kind == "linear":
        return BaselineCritic(in_features)
    if kind == "dynamic":
        return DynamicCritic(in_features, num_basis)
    if kind == "dynamic_spread":
        return DynamicCritic(in_features, num_basis, alpha_init_gain=1.0, mu_bias_spread=target_sd)
    if kind == "control":
        return ControlCritic(in_features, num_basis)
    if kind == "mlp":
        return MLPHead(in_features)
    if kind == "oracle":  # the cluster's index is its scene number mod N_b when N_b = K (the callers' clusters)
        return OracleCritic(in_features, num_basis, cue_step=cue_from)
    raise ValueError(f"head {kind!r}: one of {', '.join(HEADS)}")


def _inputs(kind: str, h, cluster, t) -> tuple:
    """A head's forward arguments: the oracle reads each state's cluster and step too."""
    return (h, (cluster, t)) if kind == "oracle" else (h,)


def fit(kind: str, h, y, cluster, num_basis: int, seed: int, steps: int = 2000, lr: float = 1e-2,
        t=None, cue_from: int = 0):
    """The head fitted to y on h (Adam, full batch, MSE) from seed's initialisation; `t`, `cue_from`:
    the states' steps and the cue's, for the oracle."""
    torch.manual_seed(seed)
    head = make_head(kind, h.shape[1], num_basis, float(y.std()), cue_from)
    opt = torch.optim.Adam(head.parameters(), lr=lr)
    args = _inputs(kind, h, cluster, torch.zeros_like(cluster) + cue_from if t is None else t)
    for _ in range(steps):
        opt.zero_grad()
        loss = ((head(*args)["value"] - y) ** 2).mean()
        loss.backward()
        opt.step()
    return head


def positive_target(h: np.ndarray, cluster: np.ndarray, num_clusters: int, scale: float, seed: int = 0) -> np.ndarray:
    """y = a_k . h + c_k for the state's cluster k: a random linear map per cluster, at `scale`."""
    rng = np.random.default_rng(seed)
    a = rng.normal(size=(num_clusters, h.shape[1])) / np.sqrt(h.shape[1])
    c = rng.normal(size=num_clusters)
    y = (a[cluster] * h).sum(1) + c[cluster]
    return y * scale / (y.std() + 1e-12)


def check(data: dict, num_clusters: int, num_basis: int, cue_from: int, restarts: int = 5,
          steps: int = 2000, heads=HEADS) -> dict:
    """{target: {head: [per restart {pred_error, (alpha measures)}]}} for the true value and the
    positive control, fitted on the first half of the states and measured on the second."""
    n = len(data["v"])
    fit_idx, test_idx = np.arange(n // 2), np.arange(n // 2, n)
    h = torch.as_tensor(data["h"], dtype=torch.float32)
    cluster = torch.as_tensor(data["cluster"], dtype=torch.long)
    t = torch.as_tensor(data["t"], dtype=torch.long)
    before = torch.as_tensor(data["t"][test_idx] < cue_from)
    targets = {"true_value": data["v"],
               "positive_control": positive_target(data["h"], data["cluster"], num_clusters, float(data["v"].std()))}
    after_cue = test_idx[data["t"][test_idx] >= cue_from]
    out = {}
    for name, y in targets.items():
        y = torch.as_tensor(y, dtype=torch.float32)
        out[name] = {"target_var": float(y[test_idx].var()), "heads": {}}
        for kind in heads:
            results = []
            for r in range(restarts):
                head = fit(kind, h[fit_idx], y[fit_idx], cluster[fit_idx], num_basis, seed=r, steps=steps,
                           t=t[fit_idx], cue_from=cue_from)
                with torch.no_grad():
                    pred = head(*_inputs(kind, h, cluster, t))
                err = (pred["value"][test_idx] - y[test_idx]) ** 2
                rec = {"pred_error": float(err.mean()),  # all held-out states, then before the cue and from it
                       "pred_error_before_cue": float(err[before].mean()) if before.any() else float("nan"),
                       "pred_error_after_cue": float(err[~before].mean()) if (~before).any() else float("nan")}
                if "alpha" in pred and kind != "oracle":
                    rec.update(measures(pred["alpha"][after_cue].numpy(), data["cluster"][after_cue], num_clusters))
                results.append(rec)
            out[name]["heads"][kind] = results
    out["trained_head_error"] = float(((data["v_hat"][test_idx] - data["v"][test_idx]) ** 2).mean())
    out["probe_accuracy"] = probe_accuracy(data["h"], data["cluster"], fit_idx[data["t"][fit_idx] >= cue_from], after_cue)
    return out


def probe_accuracy(h: np.ndarray, cluster: np.ndarray, fit_idx: np.ndarray, test_idx: np.ndarray) -> float:
    """Held-out accuracy of a linear probe of the cluster on h (standardised; logistic regression)."""
    if len(set(cluster[fit_idx])) < 2:
        return float(np.mean(cluster[test_idx] == cluster[fit_idx][0])) if len(fit_idx) else float("nan")
    probe = cluster_probe()
    probe.fit(h[fit_idx], cluster[fit_idx])
    return float(probe.score(h[test_idx], cluster[test_idx]))
