"""build_agent: the network for a run config (its env family decides which one)."""
from __future__ import annotations

from omegaconf import DictConfig, OmegaConf

from src.config.algorithms import algo_spec
from src.config.critics import critic_spec
from src.config.families import family_spec
from src.envs import env_spec
from src.models.agent import ActorCritic
from src.models.nav_agent import NavigationAgent
from src.models.savn import SAVNAgent


def build_agent(cfg: DictConfig):
    """The agent for cfg's env family: SAVN's navigation model, else the IMPALA-LSTM ActorCritic."""
    spec = env_spec(cfg.env)
    m = cfg.model
    if not family_spec(cfg).impala_agent:
        shape = (spec.num_actions, tuple(spec.obs_shape["features"]), spec.obs_shape["target"][0])
        if algo_spec(cfg).adapts:
            s = cfg.algo.savn
            return SAVNAgent(*shape, critic=m.critic, num_basis=m.num_basis, hidden_size=m.hidden_size,
                             dropout=m.dropout, adapt_every=s.adapt_every, gradient_limit=s.gradient_limit,
                             inner_lr=s.inner_lr, alpha_temperature=m.alpha_temperature)
        return NavigationAgent(*shape, critic=m.critic, num_basis=m.num_basis, hidden_size=m.hidden_size,
                               dropout=m.dropout, alpha_temperature=m.alpha_temperature)
    options = {"alpha_init_gain": m.alpha_init_gain, "mu_bias_spread": m.mu_bias_spread,
               "alpha_temperature": m.alpha_temperature}  # the dynamic critic's
    if critic_spec(cfg).oracle:  # the family's designed clusters (config checks refuse other families)
        options = {"cue_step": family_spec(cfg).oracle_alpha(cfg.env)[1]}
    agent = ActorCritic(spec.num_actions, spec.obs_shape, critic=m.critic, num_basis=m.num_basis,
                        recurrent=m.recurrent, rl2_inputs=m.rl2_inputs, channels=tuple(m.channels),
                        hidden_size=m.hidden_size, critic_options=options)
    agent.trunk.use_channels_last(cfg.trainer.channels_last)
    if OmegaConf.select(cfg, "trainer.compile", default=False) is True:  # `auto` is resolved by a run (src/run/compile_choice.py)
        agent.trunk.compile()  # in place: state_dict keys stay those of the eager module
    return agent
