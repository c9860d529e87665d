"""Typed run configuration: a structured OmegaConf schema, YAML files with `_base_`, CLI overrides.

Unknown keys and wrong types are rejected by OmegaConf's structured merge before any run
directory, MLflow run or checkpoint is created; `ConfigError` carries a one-line message. The
value checks that types cannot express live in src/validation.py.
"""
from __future__ import annotations

import dataclasses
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
    collective_timeout_s: int = 300  # DDP: a collective that waits longer fails the run (gloo/nccl timeout)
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
    from src.validation import validate  # value checks; imports this module's schema and errors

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


def updates_for(cfg: DictConfig) -> int:
    """Number of rollout+update epochs that covers `trainer.total_steps` env steps (per worker)."""
    per_update = rollout_envs(cfg) * cfg.algo.num_steps
    return max(1, -(-cfg.trainer.total_steps // per_update))
