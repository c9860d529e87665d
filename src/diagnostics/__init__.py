"""The paper's diagnostics as Lightning callbacks: KL, advantage variance, cluster probabilities,
and the true-value variance decomposition (Eq. 5) on env families that can clone their state. The
evaluations' videos and frame figures (media.py) are registered after the evaluation callback
(src/run/trainer.py), so that they follow the final evaluation."""
from __future__ import annotations

from omegaconf import DictConfig

from src.config.critics import critic_spec
from src.diagnostics.base import DiagnosticsOverhead
from src.diagnostics.clusters import ClusterCallback
from src.diagnostics.kl import KLCallback
from src.diagnostics.true_values import TrueValueCallback
from src.diagnostics.variance import AdvantageVarianceCallback
from src.envs import env_spec
from src.errors import ConfigError


def make_diagnostics(cfg: DictConfig) -> list:
    """The callbacks switched on in `cfg.diagnostics`, plus their own cost meter (last)."""
    d = cfg.diagnostics
    callbacks = []
    if d.kl:
        callbacks.append(KLCallback(d.kl_envs))
    if d.advantage_variance:
        callbacks.append(AdvantageVarianceCallback(d.figures_every_n_updates))
    if d.clusters and critic_spec(cfg).mixture:
        callbacks.append(ClusterCallback(cfg.model.num_basis, d.figures_every_n_updates, d.sample_episodes,
                                         d.contribution_window_updates))
    if d.true_values:
        if not env_spec(cfg.env).supports_cloning:
            raise ConfigError(f"diagnostics.true_values=true needs an env family that can clone its state; "
                              f"env.name={cfg.env.name} cannot")
        callbacks.append(TrueValueCallback(cfg, d.true_values_every_n_updates, d.true_values_states,
                                           d.true_values_rollouts, d.true_values_final_states))
    if callbacks:
        callbacks.append(DiagnosticsOverhead(list(callbacks)))
    return callbacks
