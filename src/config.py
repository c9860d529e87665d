"""Typed run configuration: a structured OmegaConf schema, YAML files with `_base_`, CLI overrides.

Unknown keys and wrong types are rejected by OmegaConf's structured merge before any run
directory, MLflow run or checkpoint is created; `ConfigError` carries a one-line message.
"""
from __future__ import annotations

import dataclasses
import re
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Optional

from omegaconf import DictConfig, OmegaConf
from omegaconf.errors import ConfigKeyError, OmegaConfBaseException

CONFIG_DIR = Path(__file__).resolve().parent.parent / "configs"

GAMES = ("coinrun", "caveflyer", "plunder", "bigfish", "jumper",
         "chaser", "climber", "dodgeball", "fruitbot", "bossfight")
VARIANTS = ("baseline", "dynamic", "control")
ALL_PROCGEN_GAMES = GAMES + ("heist", "leaper", "maze", "miner", "ninja", "starpilot")
DISTRIBUTION_MODES = ("easy", "hard", "extreme", "memory", "exploration")
# Procgen asserts (and aborts the process) on a mode a game lacks; 'exploration' fixes the levels
# itself, which our level-range settings would contradict, so it is not offered.
PROCGEN_MODE_GAMES = {"easy": ALL_PROCGEN_GAMES, "hard": ALL_PROCGEN_GAMES,
                      "extreme": ("chaser", "dodgeball", "leaper", "starpilot"),
                      "memory": ("caveflyer", "dodgeball", "heist", "jumper", "maze", "miner"),
                      "exploration": ()}
INT32_MAX = 2**31 - 1
MAX_SEED = 2_000_000                 # Procgen's int32 rand_seed is seed * 1000 + offsets
TRACKING_SCHEMES = ("sqlite", "file", "http", "https", "postgresql", "mysql", "mssql", "databricks")


class ConfigError(ValueError):
    """A bad config key, value or file; the message is one line naming it."""

    def __init__(self, message: str):
        super().__init__(" ".join(str(message).split()))  # one line, whatever the offending value holds


@dataclass
class MultiSceneConfig:
    """The multi-scene benchmark (src/envs/multiscene.py); used when env.name == multiscene."""
    num_scenes: int = 64             # training scenes [0, num_scenes)
    test_num_scenes: int = 256       # test scenes [num_scenes, num_scenes + test_num_scenes)
    num_clusters: int = 3            # K designed value clusters (scene M is in cluster M mod K), <= 16
    horizon: int = 16                # fixed episode length
    obs_noise: float = 0.1           # std of the Gaussian pixel noise, as a fraction of 255
    cluster_gap: float = 0.1         # background reward step between clusters
    cluster_std: float = 0.015       # background reward std inside a cluster
    goal_reward: float = 0.5         # per step on the cluster's goal cell
    design_seed: int = 0             # fixes the scenes (not the run seed)


NAV_ROOM_TYPES = ("kitchen", "living_room", "bedroom", "bathroom")
NAV_TARGETS = {  # SAVN's target classes per room type (Wortsman et al. 2019)
    "kitchen": ["Toaster", "Microwave", "Fridge", "CoffeeMachine", "GarbageCan", "Bowl"],
    "living_room": ["Pillow", "Laptop", "Television", "GarbageCan", "Bowl"],
    "bedroom": ["HousePlant", "Lamp", "Book", "AlarmClock"],
    "bathroom": ["Sink", "ToiletPaper", "SoapBottle", "LightSwitch"],
}


@dataclass
class NavigationConfig:
    """AI2-THOR-style visual navigation from offline scenes (src/envs/navigation.py, docs/navigation.md)."""
    data_dir: str = "data/nav_scenes"  # relative paths resolve against the repository root
    generate: bool = True            # generate synthetic scenes (src/envs/nav_generator.py) when missing
    room_types: list = field(default_factory=lambda: list(NAV_ROOM_TYPES))
    train_scenes: int = 20           # per room type: scenes 1-20 train, 21-25 val, 26-30 test (SAVN)
    val_scenes: int = 5
    test_scenes: int = 5
    train_max_steps: int = 30
    eval_max_steps: int = 100
    step_reward: float = -0.01
    success_reward: float = 5.0      # paid, instead of step_reward, by a successful Done (SAVN)
    targets: dict = field(default_factory=lambda: {k: list(v) for k, v in NAV_TARGETS.items()})
    generator_seed: int = 0          # synthetic rooms, colours, extractor and embeddings
    feature_channels: int = 32       # synthetic feature maps C x 7 x 7 (512: the ResNet-18 shape)


@dataclass
class EnvConfig:
    name: str = "procgen"
    game: str = "coinrun"
    num_levels: int = 500
    start_level: int = 0
    distribution_mode: str = "hard"
    num_envs: int = 64
    num_threads: int = 0             # Procgen stepping threads; 0: this rank's share of the cores
    # Unseen evaluation levels: [test_start_level, test_start_level + test_num_levels);
    # test_start_level defaults to start_level + num_levels, outside the training range.
    test_start_level: Optional[int] = None
    test_num_levels: int = 100_000
    multiscene: MultiSceneConfig = field(default_factory=MultiSceneConfig)
    navigation: NavigationConfig = field(default_factory=NavigationConfig)


@dataclass
class ModelConfig:
    critic: str = "dynamic"          # baseline | dynamic | control
    num_basis: int = 6               # N_b (Eq. 8-9); control uses a 2*N_b hidden layer
    recurrent: bool = True           # IMPALA-CNN + LSTM (RL^2); False: feed-forward IMPALA-CNN
    rl2_inputs: bool = True          # feed previous action and reward to the LSTM
    channels: list = field(default_factory=lambda: [16, 32, 32])
    hidden_size: int = 256


@dataclass
class AlgoConfig:
    name: str = "ppo"
    num_steps: int = 256
    update_epochs: int = 3
    num_minibatches: int = 8
    lr: float = 5e-4
    gamma: float = 0.999
    gae_lambda: float = 0.95
    clip_coef: float = 0.2
    clip_vloss: bool = True
    ent_coef: float = 0.01
    vf_coef: float = 0.5
    max_grad_norm: float = 0.5
    adam_eps: float = 1e-5
    norm_adv: bool = True
    norm_reward: bool = True
    num_workers: int = 12            # a2c: parallel env workers (= the rollout's env batch), as A3C's 12
    amsgrad: bool = False            # Adam's AMSGrad variant (SAVN's A3C optimizer uses it)


@dataclass
class TrainerConfig:
    total_steps: int = 25_000_000
    accelerator: str = "cpu"
    devices: int = 1                 # > 1: Lightning DDP, one rank per device (src/distributed.py)
    num_nodes: int = 1               # multi-node DDP (torchrun / SLURM launch every rank)
    precision: str = "bf16-mixed"   # conv trunk in bf16 autocast (AMX); LSTM and heads stay fp32
    channels_last: bool = True
    checkpoint_every_n_updates: int = 50
    progress_bar: bool = True
    torch_threads: int = 0           # 0: leave torch's default
    compile: bool = False            # torch.compile the conv trunk (Module.compile: checkpoint keys unchanged)


@dataclass
class EvalConfig:
    every_n_updates: int = 50        # 0 disables evaluation during training
    num_episodes: int = 64
    num_envs: int = 32
    max_steps: int = 20_000          # per evaluation, a safety bound on env steps


@dataclass
class DiagnosticsConfig:
    """The paper's analysis quantities, logged by Lightning callbacks (src/diagnostics/)."""
    kl: bool = True                  # diagnostics/kl_old_new after each update
    kl_envs: int = 8                 # env sequences the KL is measured on (a random subset)
    advantage_variance: bool = True  # diagnostics/advantage_variance, value_error, per-level table
    clusters: bool = True            # alpha, confusion, contribution (dynamic critic only)
    figures_every_n_updates: int = 50  # figures and per-level tables; 0: only at the end
    sample_episodes: int = 4         # recent complete episodes kept for the alpha/confusion plots
    true_values: bool = True         # variance/* (Eq. 5) from Monte Carlo true values (cloning envs only)
    true_values_every_n_updates: int = 5  # and at the last update; 0: only the last
    true_values_states: int = 64     # sampled (s_t, M) per measurement
    true_values_final_states: int = 256  # at the last update
    true_values_rollouts: int = 8    # Monte Carlo rollouts per (state, first action)


@dataclass
class LoggerConfig:
    tracking_uri: Optional[str] = None   # None: $MLFLOW_TRACKING_URI or sqlite:///mlruns/mlflow.db
    artifact_location: Optional[str] = None  # None: mlruns/artifacts for the default sqlite store
    experiment: Optional[str] = None     # None: the game's name
    run_name: Optional[str] = None
    tags: dict = field(default_factory=dict)


@dataclass
class DebugConfig:
    """Test hooks; leave them unset for real runs."""
    inject_nan_at_update: Optional[int] = None  # 0-based update whose loss (or gradient) is made NaN
    inject_nan_into: str = "loss"               # loss | grad


@dataclass
class RunConfig:
    seed: int = 0
    output_dir: str = "outputs"
    env: EnvConfig = field(default_factory=EnvConfig)
    model: ModelConfig = field(default_factory=ModelConfig)
    algo: AlgoConfig = field(default_factory=AlgoConfig)
    trainer: TrainerConfig = field(default_factory=TrainerConfig)
    eval: EvalConfig = field(default_factory=EvalConfig)
    diagnostics: DiagnosticsConfig = field(default_factory=DiagnosticsConfig)
    logger: LoggerConfig = field(default_factory=LoggerConfig)
    debug: DebugConfig = field(default_factory=DebugConfig)


_CHOICES = {
    "env.name": ("procgen", "multiscene", "navigation"),
    "env.game": ALL_PROCGEN_GAMES,
    "env.distribution_mode": DISTRIBUTION_MODES,
    "model.critic": VARIANTS,
    "algo.name": ("ppo", "a2c"),
    "trainer.accelerator": ("cpu", "gpu", "cuda", "auto"),
    "trainer.precision": ("32-true", "bf16-mixed", "16-mixed"),
    "debug.inject_nan_into": ("loss", "grad"),
}
_POSITIVE = ("env.num_levels", "env.num_envs", "model.num_basis", "model.hidden_size",
             "algo.num_steps", "algo.update_epochs", "algo.num_minibatches", "algo.lr",
             "algo.clip_coef", "algo.adam_eps", "env.test_num_levels", "algo.num_workers",
             "trainer.total_steps", "trainer.devices", "trainer.num_nodes", "trainer.checkpoint_every_n_updates",
             "eval.num_episodes", "eval.num_envs", "eval.max_steps",
             "diagnostics.kl_envs", "diagnostics.sample_episodes", "diagnostics.true_values_states",
             "diagnostics.true_values_final_states", "diagnostics.true_values_rollouts",
             "env.multiscene.num_scenes", "env.multiscene.test_num_scenes", "env.multiscene.num_clusters",
             "env.multiscene.horizon", "env.navigation.train_scenes", "env.navigation.val_scenes",
             "env.navigation.test_scenes", "env.navigation.train_max_steps", "env.navigation.eval_max_steps",
             "env.navigation.feature_channels")


def _one_line(exc: Exception) -> str:
    text = str(exc).strip().splitlines()
    return text[0] if text else type(exc).__name__


def resolve_config_path(name: str) -> Path:
    """`--config NAME`: a file in configs/ (with or without .yaml), else a path."""
    for candidate in (CONFIG_DIR / name, CONFIG_DIR / f"{name}.yaml", Path(name)):
        if candidate.is_file():
            return candidate
    available = sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))
    raise ConfigError(f"config '{name}' not found in {CONFIG_DIR} or as a path; "
                      f"available: {', '.join(available[:6])}, ... ({len(available)} files)")


def _load_yaml(path: Path, seen: tuple = ()) -> DictConfig:
    if path in seen:
        raise ConfigError(f"config '{path}' includes itself through _base_")
    try:
        raw = OmegaConf.load(path)
    except Exception as exc:  # yaml errors are multi-line
        raise ConfigError(f"cannot parse config '{path}': {_one_line(exc)}") from None
    if not isinstance(raw, DictConfig):
        raise ConfigError(f"config '{path}' must be a mapping of keys, got {type(raw).__name__}")
    base = raw.pop("_base_", None)
    if base is None:
        return raw
    parent = _load_yaml((path.parent / str(base)).resolve(), seen + (path,))
    return OmegaConf.merge(parent, raw)


def load_config(name: Optional[str] = None, overrides: Optional[list] = None) -> DictConfig:
    """Schema defaults <- YAML file (with `_base_` chain) <- `key=value` overrides, then validate."""
    cfg = OmegaConf.structured(RunConfig)
    if name is not None:
        layer = _load_yaml(resolve_config_path(name).resolve())
        try:
            cfg = OmegaConf.merge(cfg, layer)
        except OmegaConfBaseException as exc:
            raise ConfigError(_merge_message(exc, None)) from None
    cfg = merge_overrides(cfg, overrides)
    validate(cfg)
    OmegaConf.set_readonly(cfg, True)
    return cfg


def merge_overrides(cfg: DictConfig, overrides: Optional[list]) -> DictConfig:
    """`key=value` items merged one at a time (an error names the item's key); ${...} resolved."""
    for item in overrides or []:
        if "=" not in item:
            raise ConfigError(f"override '{item}' is not of the form key=value "
                              f"(e.g. trainer.total_steps=20000)")
    for item in overrides or []:
        try:
            layer = OmegaConf.from_dotlist([item])
        except Exception as exc:  # OmegaConf grammar and yaml parser errors
            raise ConfigError(f"bad override '{item}': {_one_line(exc)}") from None
        try:
            cfg = OmegaConf.merge(cfg, layer)
        except OmegaConfBaseException as exc:
            raise ConfigError(_merge_message(exc, item.split("=", 1)[0].strip())) from None
    try:  # interpolations (${...}) are type-checked only when resolved
        OmegaConf.resolve(cfg)
    except OmegaConfBaseException as exc:
        raise ConfigError(_merge_message(exc, None)) from None
    return cfg


def _merge_message(exc: OmegaConfBaseException, origin: Optional[str]) -> str:
    key = getattr(exc, "full_key", None) or origin
    if isinstance(exc, ConfigKeyError):
        allowed = _allowed_keys(key)
        return f"bad config key '{key}': {_one_line(exc)}" + (f"; allowed keys here: {allowed}" if allowed else "")
    expected = _field_type(key)
    return f"bad config value for '{key}': {_one_line(exc)}" + (f"; expected {expected}" if expected else "")


def _field_type(full_key: Optional[str]) -> str:
    """The schema type of a dotted key, e.g. 'int' for env.num_envs ('' if unknown)."""
    node: Any = RunConfig
    for part in (full_key or "").split("."):
        fields = {f.name: f for f in dataclasses.fields(node)} if dataclasses.is_dataclass(node) else {}
        if part not in fields:
            return ""
        node = fields[part].type
        node = globals().get(node, node) if isinstance(node, str) else node
    if dataclasses.is_dataclass(node):
        return f"a mapping with keys: {', '.join(f.name for f in dataclasses.fields(node))}"
    return str(node).replace("typing.", "").replace("Optional[", "null or ").rstrip("]")


def _allowed_keys(full_key: Optional[str]) -> str:
    if not full_key:
        return ""
    parent = full_key.rsplit(".", 1)[0] if "." in full_key else ""
    node: Any = RunConfig
    for part in filter(None, parent.split(".")):
        fields = {f.name: f for f in dataclasses.fields(node)} if dataclasses.is_dataclass(node) else {}
        if part not in fields:
            return ""
        node = fields[part].default_factory() if fields[part].default_factory is not dataclasses.MISSING else None
        node = type(node) if dataclasses.is_dataclass(node) else None
        if node is None:
            return ""
    return ", ".join(f.name for f in dataclasses.fields(node)) if dataclasses.is_dataclass(node) else ""


def validate(cfg: DictConfig) -> None:
    """Value checks that the types alone cannot express."""
    for key, choices in _CHOICES.items():
        if key == "env.game" and cfg.env.name != "procgen":
            continue  # other env families name their own task
        value = OmegaConf.select(cfg, key)
        if value not in choices:
            raise ConfigError(f"{key}={value!r} is not allowed; choose one of: {', '.join(choices)}")
    for key in _POSITIVE:
        value = OmegaConf.select(cfg, key)
        if not value > 0:
            raise ConfigError(f"{key}={value!r} must be > 0")
    if cfg.algo.name == "a2c" and cfg.algo.update_epochs != 1:
        raise ConfigError(f"algo.name=a2c uses each rollout once: algo.update_epochs must be 1, got "
                          f"{cfg.algo.update_epochs} (algo.num_minibatches splits it into per-worker steps)")
    envs = rollout_envs(cfg)
    if envs % cfg.algo.num_minibatches:
        divisors = [d for d in range(1, envs + 1) if envs % d == 0][:12]
        batch = "algo.num_workers" if cfg.algo.name == "a2c" else "env.num_envs"
        raise ConfigError(f"{batch}={envs} must be divisible by "
                          f"algo.num_minibatches={cfg.algo.num_minibatches} (minibatches are whole env sequences); "
                          f"allowed algo.num_minibatches: {', '.join(map(str, divisors))}")
    if not 0.0 < cfg.algo.gamma <= 1.0:
        raise ConfigError(f"algo.gamma={cfg.algo.gamma!r} must lie in (0, 1]")
    if not 0.0 <= cfg.algo.gae_lambda <= 1.0:
        raise ConfigError(f"algo.gae_lambda={cfg.algo.gae_lambda!r} must lie in [0, 1]")
    for key in ("algo.ent_coef", "algo.vf_coef", "algo.max_grad_norm", "trainer.torch_threads", "env.num_threads"):
        if not OmegaConf.select(cfg, key) >= 0:  # also rejects nan
            raise ConfigError(f"{key}={OmegaConf.select(cfg, key)!r} must be >= 0")
    channels = list(cfg.model.channels)
    if len(channels) != 3 or not all(type(c) is int and c > 0 for c in channels):
        raise ConfigError(f"model.channels={channels} must be three positive ints, e.g. [16, 32, 32]")
    _validate_run_limits(cfg)
    m = cfg.env.multiscene
    if not (m.num_clusters <= 16 and m.num_clusters <= m.num_scenes and m.horizon >= 2 and m.obs_noise >= 0):
        raise ConfigError(f"env.multiscene: need num_clusters <= min(16, num_scenes), horizon >= 2, "
                          f"obs_noise >= 0; got {m.num_clusters}, {m.num_scenes}, {m.horizon}, {m.obs_noise}")
    _validate_navigation(cfg.env.navigation)
    for key in ("env.start_level", "eval.every_n_updates", "diagnostics.figures_every_n_updates",
                "diagnostics.true_values_every_n_updates"):
        if OmegaConf.select(cfg, key) < 0:
            raise ConfigError(f"{key}={OmegaConf.select(cfg, key)} must be >= 0")


def rollout_envs(cfg: DictConfig) -> int:
    """The env batch of one rollout: algo.num_workers for a2c (A3C's workers), else env.num_envs."""
    return cfg.algo.num_workers if cfg.algo.name == "a2c" else cfg.env.num_envs


def flat_tags(tags) -> dict:
    """logger.tags as MLflow tag names: a dotted override (logger.tags.mlflow.parentRunId=ID)
    nests in OmegaConf, and is flattened back to 'mlflow.parentRunId' here."""
    out = {}
    for key, value in (tags or {}).items():
        if isinstance(value, (dict, DictConfig)):
            out.update({f"{key}.{k}": v for k, v in flat_tags(value).items()})
        else:
            out[str(key)] = value
    return out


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
    if not str(nav.data_dir).strip():
        raise ConfigError("env.navigation.data_dir must be a non-empty path")


def updates_for(cfg: DictConfig) -> int:
    """Number of rollout+update epochs that covers `trainer.total_steps` env steps (per worker)."""
    per_update = rollout_envs(cfg) * cfg.algo.num_steps
    return max(1, -(-cfg.trainer.total_steps // per_update))


def _validate_run_limits(cfg: DictConfig) -> None:
    """Seeds, Procgen's level ranges and modes, paths and test hooks."""
    if not 0 <= cfg.seed <= MAX_SEED:
        raise ConfigError(f"seed={cfg.seed} must lie in [0, {MAX_SEED}]")
    if cfg.env.name == "procgen":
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
    at = cfg.debug.inject_nan_at_update
    if at is not None and at < 0:
        raise ConfigError(f"debug.inject_nan_at_update={at} must be >= 0 or null")
