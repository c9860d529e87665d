"""The one table of critic-head facts: what each model.critic is (`CriticSpec`, as algorithms.py is
for algo.name and families.py for env.name). Config checks, the model builder and the diagnostics
ask a spec; the heads themselves are in src/models/critics.py."""
from __future__ import annotations

from dataclasses import dataclass


@dataclass(frozen=True)
class CriticSpec:
    mixture: bool                 # outputs alpha and mu, V_hat = sum_i alpha_i mu_i (Eq. 8-9): the
                                  # cluster diagnostics (alpha, confusion, contribution) and frame figures apply
    paper: bool = True            # one of the paper's three heads (Fig. 3); else beyond the paper
    open_choices: bool = False    # takes the dynamic critic's paper-silent choices (model.alpha_init_gain,
                                  # mu_bias_spread, alpha_temperature, algo.balance_coef)
    oracle: bool = False          # alpha* is the scene's true cluster: reads each step's scene and episode
                                  # step, so only a family with designed clusters takes it (FamilySpec.oracle_alpha)
    after_cue: bool = False       # oracle: uniform until the cue's step, then the true cluster

    @property
    def learns_alpha(self) -> bool:
        """Its alpha is learned (the dynamic critic's): what the trained-alpha measures are of."""
        return self.mixture and not self.oracle


CRITICS = {
    "baseline": CriticSpec(mixture=False),
    "dynamic": CriticSpec(mixture=True, open_choices=True),
    "control": CriticSpec(mixture=False),
    "oracle": CriticSpec(mixture=True, paper=False, oracle=True),
    "oracle_after_cue": CriticSpec(mixture=True, paper=False, oracle=True, after_cue=True),
}


def critic_spec(cfg_or_name) -> CriticSpec:
    """The spec of a config's model.critic (or of a name)."""
    return CRITICS[cfg_or_name if isinstance(cfg_or_name, str) else cfg_or_name.model.critic]
