"""Value checks on a merged run config, for what the schema's types alone cannot express:
allowed choices, positive sizes, ranges, Procgen's level limits, tag names, the navigation scenes.

`validate(cfg)` raises src.errors.ConfigError with a one-line message; src.config.load_config
calls it after every merge, and checkpoints and resume call it on the configs they rebuild.
"""
from __future__ import annotations

import re

from omegaconf import DictConfig, OmegaConf

from src.config.algorithms import ALGORITHMS, algo_spec
from src.config.critics import CRITICS, critic_spec
from src.config.families import FAMILIES, family_spec
from src.errors import ConfigError
from src.config.schema import (ADAM_EPS_PLACEMENTS, ALL_PROCGEN_GAMES, DISTRIBUTION_MODES, INT32_MAX, MAX_SEED, NAV_ROOM_TYPES, PROCGEN_MODE_GAMES, TRACKING_SCHEMES, flat_tags, rollout_envs)

_CHOICES = {
    "env.name": FAMILIES,  # the live table: a family added to it is allowed
    "env.game": ALL_PROCGEN_GAMES,
    "env.distribution_mode": DISTRIBUTION_MODES,
    "model.critic": tuple(CRITICS),
    "algo.name": tuple(ALGORITHMS),
    "trainer.accelerator": ("cpu", "gpu", "cuda", "auto"),
    "trainer.precision": ("auto", "32-true", "bf16-mixed", "16-mixed"),
    "env.multiscene.cue": ("start", "always", "delayed", "none"),
    "env.multiscene.goal_layout": ("per_cluster", "shared"),
    "algo.adam_eps_placement": ADAM_EPS_PLACEMENTS,
}
_POSITIVE = ("env.num_envs", "model.num_basis", "model.hidden_size",
             "algo.num_steps", "algo.update_epochs", "algo.num_minibatches", "algo.lr",
             "algo.clip_coef", "algo.adam_eps", "env.test_num_levels", "algo.num_workers", "algo.worker_threads",
             "trainer.total_steps", "trainer.devices", "trainer.num_nodes", "trainer.collective_timeout_s", "trainer.checkpoint_every_n_updates",
             "trainer.log_every_s",
             "eval.num_episodes", "eval.num_envs", "eval.max_steps",
             "eval.video_fps", "diagnostics.frame_levels", "diagnostics.frame_k",
             "diagnostics.kl_envs", "diagnostics.sample_episodes", "diagnostics.true_values_states",
             "diagnostics.true_values_final_states", "diagnostics.true_values_rollouts", "diagnostics.true_values_max_start",
             "env.multiscene.num_scenes", "env.multiscene.test_num_scenes", "env.multiscene.num_clusters",
             "env.multiscene.horizon", "env.navigation.train_scenes", "env.navigation.val_scenes",
             "env.navigation.test_scenes", "env.navigation.train_max_steps", "env.navigation.eval_max_steps",
             "env.navigation.feature_channels", "env.navigation.eval_episodes_per_room")

# Bounds where the paper gives a range: N_b is chosen by GMM/AIC over 1..10 clusters (Fig. 7), 6 by default.
_RANGES = {"model.num_basis": (1, 64, "the paper's N_b: a GMM/AIC choice over 1..10 clusters, 6 by default"),
           "eval.video_size": (64, 1024, "the video picture's side in pixels")}


INT64_MAX = 2**63 - 1  # env-step counters, MLflow steps and torch's long tensors count in int64


def _validate_int64(cfg, name: str = "") -> None:
    """Every integer of the config fits in int64: past it no counter of a run can count."""
    items = cfg.items() if isinstance(cfg, dict) else enumerate(cfg) if isinstance(cfg, list) else ()
    for key, value in items:
        _validate_int64(value, f"{name}.{key}".lstrip(".") if isinstance(cfg, dict) else f"{name}[{key}]")
    if isinstance(cfg, int) and not isinstance(cfg, bool) and not -INT64_MAX - 1 <= cfg <= INT64_MAX:
        raise ConfigError(f"{name}={cfg} is past what a run can count: at most {INT64_MAX} (int64)")


def validate(cfg: DictConfig) -> None:
    """Value checks that the types alone cannot express."""
    _validate_int64(OmegaConf.to_container(cfg, resolve=True))
    for key, choices in _CHOICES.items():
        if key == "env.game" and not family_spec(cfg).procgen_game:
            continue  # other env families name their own task
        value = OmegaConf.select(cfg, key)
        if value not in choices:
            raise ConfigError(f"{key}={value!r} is not allowed; choose one of: {', '.join(choices)}")
    if cfg.trainer.compile not in (True, False, "auto"):
        raise ConfigError(f"trainer.compile={cfg.trainer.compile!r} is not allowed; choose one of: true, false, auto")
    if cfg.trainer.compile == "auto" and cfg.trainer.devices * cfg.trainer.num_nodes > 1:
        raise ConfigError("trainer.compile=auto times one process, and DDP ranks could choose differently: "
                          "with trainer.devices x trainer.num_nodes > 1 give trainer.compile=true or false")
    for key in _POSITIVE:
        value = OmegaConf.select(cfg, key)
        if not value > 0:
            raise ConfigError(f"{key}={value!r} must be > 0")
    for key, (low, high, why) in _RANGES.items():
        value = OmegaConf.select(cfg, key)
        if not low <= value <= high:
            raise ConfigError(f"{key}={value!r} must lie in {low}..{high} ({why})")
    spec = algo_spec(cfg)
    if spec.single_pass and cfg.algo.update_epochs != 1:
        raise ConfigError(f"algo.name={cfg.algo.name} uses each rollout once: algo.update_epochs must be 1, got "
                          f"{cfg.algo.update_epochs} (algo.num_minibatches splits it into per-worker steps)")
    if spec.asynchronous:
        _validate_a3c(cfg)
    if spec.adapts:
        _validate_savn(cfg)
    envs = rollout_envs(cfg)
    if not spec.asynchronous and envs % cfg.algo.num_minibatches:  # A3C's workers take no minibatches
        divisors = [d for d in range(1, envs + 1) if envs % d == 0][:12]
        raise ConfigError(f"{spec.env_batch}={envs} must be divisible by "
                          f"algo.num_minibatches={cfg.algo.num_minibatches} (minibatches are whole env sequences); "
                          f"allowed algo.num_minibatches: {', '.join(map(str, divisors))}")
    if not 0.0 < cfg.algo.gamma <= 1.0:
        raise ConfigError(f"algo.gamma={cfg.algo.gamma!r} must lie in (0, 1]")
    if not 0.0 < cfg.algo.reward_norm_gamma <= 1.0:
        raise ConfigError(f"algo.reward_norm_gamma={cfg.algo.reward_norm_gamma!r} must lie in (0, 1]")
    if not 0.0 <= cfg.algo.gae_lambda <= 1.0:
        raise ConfigError(f"algo.gae_lambda={cfg.algo.gae_lambda!r} must lie in [0, 1]")
    if cfg.diagnostics.true_values and cfg.algo.norm_reward:
        raise ConfigError("diagnostics.true_values=true compares V-hat with Monte Carlo values of the raw rewards, "
                          "but algo.norm_reward=true trains V-hat on normalised ones: set algo.norm_reward=false")
    for key in ("algo.ent_coef", "algo.vf_coef", "algo.max_grad_norm", "trainer.torch_threads", "env.num_threads"):
        if not OmegaConf.select(cfg, key) >= 0:  # also rejects nan
            raise ConfigError(f"{key}={OmegaConf.select(cfg, key)!r} must be >= 0")
    channels = list(cfg.model.channels)
    if len(channels) != 3 or not all(type(c) is int and c > 0 for c in channels):
        raise ConfigError(f"model.channels={channels} must be three positive ints, e.g. [16, 32, 32]")
    _validate_run_limits(cfg)
    for i, item in enumerate(cfg.trainer.callbacks):
        target = item.get("_target_") if OmegaConf.is_dict(item) else None
        if not isinstance(target, str) or "." not in target:
            raise ConfigError(f"trainer.callbacks[{i}]={item!r} must be a mapping with _target_: package.module.Class "
                              "and the class's keyword arguments")
    m = cfg.env.multiscene
    if not (m.num_clusters <= 16 and m.num_clusters <= m.num_scenes and m.horizon >= 2 and m.obs_noise >= 0):
        raise ConfigError(f"env.multiscene: need num_clusters <= min(16, num_scenes), horizon >= 2, "
                          f"obs_noise >= 0; got {m.num_clusters}, {m.num_scenes}, {m.horizon}, {m.obs_noise}")
    if not 0 <= m.cue_delay < m.horizon:
        raise ConfigError(f"env.multiscene.cue_delay={m.cue_delay} must lie in 0..horizon-1={m.horizon - 1}")
    if not 0.0 <= m.cue_noise <= 1.0:
        raise ConfigError(f"env.multiscene.cue_noise={m.cue_noise!r} must lie in [0, 1] (a probability)")
    if not m.reward_noise >= 0.0:
        raise ConfigError(f"env.multiscene.reward_noise={m.reward_noise!r} must be >= 0 (a standard deviation)")
    _validate_navigation(cfg.env.navigation)
    _validate_eval(cfg)
    _validate_critic_choices(cfg)
    _validate_eps_placement(cfg)
    for key in ("env.start_level", "eval.every_n_updates", "diagnostics.figures_every_n_updates",
                "diagnostics.contribution_window_updates",
                "diagnostics.true_values_every_n_updates", "eval.video_episodes", "eval.video_every_n_evals",
                "logger.system_metrics_every_s"):
        if OmegaConf.select(cfg, key) < 0:
            raise ConfigError(f"{key}={OmegaConf.select(cfg, key)} must be >= 0")


def _validate_critic_choices(cfg: DictConfig) -> None:
    """The dynamic critic's open choices (model.alpha_*, mu_bias_spread, algo.balance_coef) and the
    critic head's learning-rate scale: their ranges and where they apply; the oracle critics'
    family and number of bases."""
    m, a = cfg.model, cfg.algo
    if critic_spec(cfg).oracle:
        oracle = family_spec(cfg).oracle_alpha
        if oracle is None:
            raise ConfigError(f"model.critic={m.critic} needs scenes in known clusters (env.name=multiscene); "
                              f"env.name={cfg.env.name} has none")
        if m.num_basis != oracle(cfg.env)[0]:
            raise ConfigError(f"model.critic={m.critic} has one basis per designed cluster: model.num_basis="
                              f"{m.num_basis} must equal env.multiscene.num_clusters={oracle(cfg.env)[0]}")
    for key, ok, allowed in (("model.alpha_init_gain", m.alpha_init_gain >= 0, ">= 0"),
                             ("model.mu_bias_spread", m.mu_bias_spread >= 0, ">= 0"),
                             ("model.alpha_temperature", m.alpha_temperature > 0, "> 0"),
                             ("algo.critic_lr_scale", a.critic_lr_scale > 0, "> 0"),
                             ("algo.balance_coef", a.balance_coef >= 0, ">= 0")):
        if not ok:  # also rejects nan
            raise ConfigError(f"{key}={OmegaConf.select(cfg, key)!r} must be {allowed}")
    defaults = {"model.alpha_init_gain": 0.01, "model.mu_bias_spread": 0.0, "model.alpha_temperature": 1.0,
                "algo.balance_coef": 0.0}
    changed = [k for k, v in defaults.items() if OmegaConf.select(cfg, k) != v]
    if changed and not critic_spec(cfg).open_choices:
        raise ConfigError(f"{changed[0]}={OmegaConf.select(cfg, changed[0])!r} applies to the dynamic critic only; "
                          f"model.critic is {m.critic!r}")
    if not family_spec(cfg).impala_agent and {"model.alpha_init_gain", "model.mu_bias_spread"} & set(changed):
        raise ConfigError("model.alpha_init_gain and model.mu_bias_spread do not apply to the navigation agent, "
                          "whose critic SAVN's initialisation sets (model.alpha_temperature does)")
    if algo_spec(cfg).asynchronous and (a.balance_coef or a.critic_lr_scale != 1.0):
        raise ConfigError(f"algo.balance_coef and algo.critic_lr_scale apply to PPO and A2C; "
                          f"algo.name={a.name} takes neither (set 0 and 1)")


def _validate_a3c(cfg: DictConfig) -> None:
    """A3C's Hogwild workers share CPU memory with the main process, one env each."""
    t, a, name = cfg.trainer, cfg.algo, cfg.algo.name
    if t.devices * t.num_nodes != 1 or t.accelerator not in ("cpu", "auto"):
        raise ConfigError(f"algo.name={name} runs its workers on this machine's CPU: trainer.devices and num_nodes "
                          f"must be 1 and trainer.accelerator cpu; got devices={t.devices}, num_nodes={t.num_nodes}, "
                          f"accelerator={t.accelerator!r}")
    if a.norm_reward:
        raise ConfigError(f"algo.name={name} trains on raw rewards (as SAVN): set algo.norm_reward=false")
    if a.update_steps < 0:
        raise ConfigError(f"algo.update_steps={a.update_steps} must be >= 0 (0: algo.num_workers x algo.num_steps)")


def _validate_eps_placement(cfg: DictConfig) -> None:
    """SAVN's eps placement is the shared Adam's (asynchronous algorithms); the others use torch's Adam."""
    if cfg.algo.adam_eps_placement == "before_correction" and not algo_spec(cfg).asynchronous:
        raise ConfigError(f"algo.adam_eps_placement=before_correction applies to the shared Adam of "
                          f"{', '.join(n for n, s in ALGORITHMS.items() if s.asynchronous)}; algo.name={cfg.algo.name} "
                          "uses torch's Adam: set algo.adam_eps_placement=after_correction")


def _validate_savn(cfg: DictConfig) -> None:
    """SAVN adapts within navigation episodes, and its meta-update spans a whole training episode."""
    s, nav = cfg.algo.savn, cfg.env.navigation
    if family_spec(cfg).impala_agent:
        names = [n for n, f in FAMILIES.items() if not f.impala_agent]
        raise ConfigError(f"algo.name=savn is SAVN's navigation agent: env.name must be {' or '.join(names)}, "
                          f"got {cfg.env.name!r}")
    if cfg.algo.num_steps < nav.train_max_steps:
        raise ConfigError(f"algo.name=savn meta-updates on whole episodes: algo.num_steps={cfg.algo.num_steps} must be "
                          f">= env.navigation.train_max_steps={nav.train_max_steps}")
    if not 1 <= s.adapt_every <= nav.train_max_steps:
        raise ConfigError(f"algo.savn.adapt_every={s.adapt_every} must lie in 1..env.navigation.train_max_steps="
                          f"{nav.train_max_steps} (steps between inner steps; SAVN: 6)")
    if s.gradient_limit < 0:
        raise ConfigError(f"algo.savn.gradient_limit={s.gradient_limit} must be >= 0 (inner steps per episode; SAVN: 4)")
    if not s.inner_lr >= 0:
        raise ConfigError(f"algo.savn.inner_lr={s.inner_lr!r} must be >= 0 (SAVN: 1e-4)")


def _validate_navigation(nav) -> None:
    bad = [r for r in nav.room_types if r not in NAV_ROOM_TYPES]
    if bad or not nav.room_types or len(set(nav.room_types)) != len(nav.room_types):
        raise ConfigError(f"env.navigation.room_types={list(nav.room_types)}: distinct values from "
                          f"{', '.join(NAV_ROOM_TYPES)}")
    if nav.train_scenes + nav.val_scenes + nav.test_scenes > 100:
        raise ConfigError("env.navigation: train_scenes + val_scenes + test_scenes must be <= 100 per room type")
    for room, classes in nav.targets.items():
        if room not in NAV_ROOM_TYPES or not classes:
            raise ConfigError(f"env.navigation.targets.{room}: keys are room types ({', '.join(NAV_ROOM_TYPES)}), "
                              "values non-empty lists of object classes")
    for room, cap in nav.eval_max_steps_by_room.items():
        if room not in NAV_ROOM_TYPES or not (isinstance(cap, int) and cap > 0):
            raise ConfigError(f"env.navigation.eval_max_steps_by_room.{room}={cap!r}: keys are room types "
                              f"({', '.join(NAV_ROOM_TYPES)}), values episode caps > 0")
    if nav.episode_seed < 0:
        raise ConfigError(f"env.navigation.episode_seed={nav.episode_seed} must be >= 0")
    if nav.max_shortest_path < 0:
        raise ConfigError(f"env.navigation.max_shortest_path={nav.max_shortest_path} must be >= 0 (0: no limit)")
    if not str(nav.data_dir).strip():
        raise ConfigError("env.navigation.data_dir must be a non-empty path")


def _validate_eval(cfg: DictConfig) -> None:
    """Evaluation sizes, and the navigation agent's dropout."""
    e = cfg.eval
    if e.final_num_episodes < 0:
        raise ConfigError(f"eval.final_num_episodes={e.final_num_episodes} must be >= 0 (0: eval.num_episodes)")
    if family_spec(cfg).fixed_eval_episodes is not None:
        nav = cfg.env.navigation
        fixed = family_spec(cfg).fixed_eval_episodes(cfg.env)
        for key in ("num_episodes", "final_num_episodes") if e.every_n_updates else ("final_num_episodes",):
            if e[key] > fixed:
                raise ConfigError(f"eval.{key}={e[key]} is more than the fixed val/test lists hold: "
                                  f"{fixed} = {len(nav.room_types)} room types x env.navigation.eval_episodes_per_room="
                                  f"{nav.eval_episodes_per_room}")
    p = cfg.model.dropout
    if not 0.0 <= p < 1.0:
        raise ConfigError(f"model.dropout={p!r} must lie in [0, 1) (SAVN's navigation model: 0.25)")
    if p and family_spec(cfg).impala_agent:
        raise ConfigError(f"model.dropout={p!r}: only the navigation agent (SAVN's model) has dropout; "
                          f"env.name={cfg.env.name} needs model.dropout=0")


def _validate_run_limits(cfg: DictConfig) -> None:
    """Seeds, Procgen's level ranges and modes, paths and test hooks."""
    if not 0 <= cfg.seed <= MAX_SEED:
        raise ConfigError(f"seed={cfg.seed} must lie in [0, {MAX_SEED}]")
    if not cfg.env.num_levels >= 0:
        raise ConfigError(f"env.num_levels={cfg.env.num_levels!r} must be >= 0 (0: Procgen's unlimited levels)")
    if family_spec(cfg).procgen_game:
        e = cfg.env
        games = PROCGEN_MODE_GAMES[e.distribution_mode]
        if e.game not in games:
            raise ConfigError(f"env.distribution_mode={e.distribution_mode!r} is not available for env.game={e.game!r}"
                              f"; games with it: {', '.join(games) or 'none (not supported here)'}")
        test_start = e.start_level + e.num_levels if e.test_start_level is None else e.test_start_level
        if test_start < 0:
            raise ConfigError(f"env.test_start_level={e.test_start_level} must be >= 0")
        if e.start_level + e.num_levels > INT32_MAX or test_start + e.test_num_levels > INT32_MAX:
            raise ConfigError(f"env level ranges must end below 2**31 (Procgen's int32 level seeds); got "
                              f"env.start_level+env.num_levels={e.start_level + e.num_levels}, "
                              f"test range end={test_start + e.test_num_levels}")
    if not str(cfg.output_dir).strip():
        raise ConfigError("output_dir must be a non-empty path")
    uri = cfg.logger.tracking_uri
    if uri and "://" in uri and uri.split("://", 1)[0].split("+", 1)[0] not in TRACKING_SCHEMES:
        raise ConfigError(f"logger.tracking_uri={uri!r} has an unsupported scheme; "
                          f"choose one of: {', '.join(s + '://' for s in TRACKING_SCHEMES)}")
    for key, value in flat_tags(cfg.logger.tags).items():  # MLflow's rules for tag names, before a run exists
        if not re.fullmatch(r"[\w\-. :/]{1,250}", key) or key.startswith("/") or ".." in key.split("/") \
                or len(str(value)) > 8000:
            raise ConfigError(f"logger.tags.{key}: tag names are 1-250 letters, digits, '_', '-', '.', ' ', ':' "
                              "or '/' (not starting with '/'), values at most 8000 characters")

