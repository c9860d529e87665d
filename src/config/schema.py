"""The typed run configuration: the schema of every key (dataclasses, read by OmegaConf's structured
merge), the allowed choices it refers to, and small derived quantities of a config. Loading and
overrides are in src/config/__init__.py; the value checks that types cannot express in validation.py.

The defaults are the paper's Procgen setup (§4.1): CoinRun, 500 training levels, hard mode, the
RL² LSTM agent with the dynamic critic (N_b = 6), 50M env steps per worker, and Cobbe et al.
2019's PPO hyper-parameters; a config file names only what differs from them."""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Optional, Union

from omegaconf import DictConfig, OmegaConf

from src.config.algorithms import algo_spec
from src.config.families import family_spec

CONFIG_DIR = Path(__file__).resolve().parents[2] / "configs"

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


@dataclass
class MultiSceneConfig:
    """The multi-scene benchmark (src/envs/multiscene.py): env.multiscene, read when env.name is multiscene."""
    num_scenes: int = 64             # training scenes [0, num_scenes)
    test_num_scenes: int = 256       # test scenes [num_scenes, num_scenes + test_num_scenes)
    num_clusters: int = 3            # K designed value clusters (scene M is in cluster M mod K), <= 16
    horizon: int = 16                # fixed episode length
    obs_noise: float = 0.1           # std of the Gaussian pixel noise, as a fraction of 255
    cluster_gap: float = 0.1         # background reward step between clusters
    cluster_std: float = 0.015       # background reward std inside a cluster
    goal_reward: float = 0.5         # per step on the cluster's goal cell
    design_seed: int = 0             # fixes the scenes (not the run seed)
    # How hard the scene is to infer, and whether the policy depends on it (docs/multiscene.md):
    cue: str = "start"               # when the image names the episode's cluster: start (t = 0), always,
                                     # delayed (t = cue_delay only), none (rewards alone tell the scene)
    cue_delay: int = 0               # cue: delayed: the step that shows it, 0..horizon-1
    cue_noise: float = 0.0           # probability an episode's cue names a uniformly drawn cluster instead
    reward_noise: float = 0.0        # std of zero-mean Gaussian noise on every reward (V unchanged)
    goal_layout: str = "per_cluster"  # per_cluster: a goal cell per cluster; shared: one for all (only V differs)


ADAM_EPS_PLACEMENTS = ("before_correction", "after_correction")  # where the shared Adam adds eps (src/algos/shared_adam.py)
NAV_ROOM_TYPES = ("kitchen", "living_room", "bedroom", "bathroom")
NAV_TARGETS = {  # SAVN's effective target classes per room type: those its episodes ever ask for
    "kitchen": ["Toaster", "Microwave", "Fridge", "GarbageCan", "Bowl"],
    "living_room": ["Pillow", "Laptop", "Television", "GarbageCan", "Bowl"],
    "bedroom": ["HousePlant", "Lamp", "Book", "AlarmClock"],
    "bathroom": ["Sink", "ToiletPaper", "SoapBottle"],
}
# SAVN's lists also name kitchen's "CoffeeMaker" (THOR's class is CoffeeMachine, so its exact-name
# match never finds one) and bathroom's "LightSwitch" (none of its 2,000 bathroom episodes asks for
# it); the generated rooms have both, and env.navigation.targets can add them back (docs/navigation.md).


@dataclass
class NavigationConfig:
    """AI2-THOR-style visual navigation from offline scenes (src/envs/navigation.py, docs/navigation.md)."""
    data_dir: str = "data/nav_scenes"  # relative paths resolve against the repository root
    generate: bool = True            # generate synthetic scenes (src/envs/nav_generator.py) when missing
    room_types: list = field(default_factory=lambda: list(NAV_ROOM_TYPES))
    train_scenes: int = 20           # per room type: scenes 1-20 train; then val and test alternate,
    val_scenes: int = 5              # val first (SAVN's lists: val 21, 23, ..., 29, test 22, ..., 30)
    test_scenes: int = 5
    train_max_steps: int = 30
    eval_max_steps: int = 100        # the episode cap at evaluation, unless eval_max_steps_by_room names the room type
    eval_max_steps_by_room: dict = field(default_factory=lambda: {"living_room": 200})  # SAVN's savn_val.py
    eval_episodes_per_room: int = 250  # the fixed val/test lists (SAVN's test_val_split): per room type and split
    episode_seed: int = 0            # draws those lists (src/envs/nav_episodes.py)
    step_reward: float = -0.01
    success_reward: float = 5.0      # paid, instead of step_reward, by a successful Done (SAVN)
    targets: dict = field(default_factory=lambda: {k: list(v) for k, v in NAV_TARGETS.items()})
    generator_seed: int = 0          # synthetic rooms, colours, extractor and embeddings
    feature_channels: int = 32       # synthetic feature maps C x 7 x 7 (512: the ResNet-18 shape)
    max_shortest_path: int = 0       # start states only with shortest path L <= this (0: any, as SAVN)


@dataclass
class EnvConfig:
    name: str = "procgen"
    game: str = "coinrun"
    num_levels: int = 500            # 0: Procgen's unlimited levels (cleanrl's ppo_procgen); the test split is then not held out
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
    critic: str = "dynamic"          # baseline | dynamic | control | oracle | oracle_after_cue (src/config/critics.py)
    num_basis: int = 6               # N_b (Eq. 8-9); control uses a 2*N_b hidden layer
    recurrent: bool = True           # IMPALA-CNN + LSTM (RL^2); False: feed-forward IMPALA-CNN
    rl2_inputs: bool = True          # feed previous action and reward to the LSTM
    channels: list = field(default_factory=lambda: [16, 32, 32])
    hidden_size: int = 256
    dropout: float = 0.0             # navigation agent: dropout after both 1x1 convs (SAVN's --dropout_rate 0.25)
    # The dynamic critic's choices the paper leaves open (docs/multiscene.md#the-dynamic-critics-open-choices):
    alpha_init_gain: float = 0.01    # orthogonal-init gain of the alpha logits layer (0.01: alpha starts uniform)
    mu_bias_spread: float = 0.0      # the mu biases start evenly spaced over [-spread, +spread] (0: all zero)
    alpha_temperature: float = 1.0   # alpha = softmax(logits / temperature)


@dataclass
class SAVNConfig:
    """SAVN's inner loop (algo.name=savn; Wortsman et al. 2019, allenai/savn)."""
    adapt_every: int = 6             # k: an inner step after every k steps; the learned loss reads their rows
                                     # (SAVN's main.py sets args.num_steps = 6 for its SAVN model)
    gradient_limit: int = 4          # at most this many inner steps per episode (SAVN's --gradient_limit)
    inner_lr: float = 1e-4           # the inner SGD step size (SAVN's --inner_lr)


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
    reward_norm_gamma: float = 0.99  # the normalizer's return discount: VecNormalize's default, as Cobbe et al.
    num_workers: int = 12            # a3c: worker processes (SAVN's 12); a2c: the synchronous env batch
    worker_threads: int = 1          # a3c: torch threads per worker process
    update_steps: int = 0            # a3c: env steps (all workers) per update, i.e. per Lightning epoch of
                                     # logging, diagnostics and eval/checkpoint cadence; 0: num_workers x num_steps
    amsgrad: bool = False            # Adam's AMSGrad variant (SAVN's A3C optimizer uses it)
    adam_eps_placement: str = "after_correction"  # a3c, savn (the shared Adam): before_correction adds eps to
                                     # sqrt(v) before the bias correction, as SAVN's shared_adam.py; after_correction
                                     # as torch's Adam (src/algos/shared_adam.py)
    critic_lr_scale: float = 1.0     # PPO, A2C: the critic head learns at lr x this (the rest of the agent at lr)
    balance_coef: float = 0.0        # PPO, A2C, dynamic critic: + coef x KL(mean alpha || uniform), a load-balancing
                                     # term that keeps every basis in use (beyond the paper; 0: off)
    savn: SAVNConfig = field(default_factory=SAVNConfig)


@dataclass
class TrainerConfig:
    total_steps: int = 50_000_000   # per worker, as in the paper (4 workers x 50M)
    accelerator: str = "cpu"
    devices: int = 1                 # > 1: Lightning DDP, one rank per device (src/runtime/distributed.py)
    collective_timeout_s: int = 300  # DDP: a collective that waits longer fails the run (gloo/nccl timeout)
    num_nodes: int = 1               # multi-node DDP (torchrun / SLURM launch every rank)
    precision: str = "32-true"  # auto: bf16-mixed (conv trunk only) where bf16 is native, else 32-true (src/precision.py)
    channels_last: bool = True
    checkpoint_every_n_updates: int = 50
    progress_bar: bool = True        # a whole-run bar on a terminal; plain lines off one (src/runtime/progress.py)
    log_every_s: float = 60.0        # off a terminal: one progress line this often (and one at each evaluation)
    torch_threads: int = 0           # 0: leave torch's default
    compile: Union[bool, str] = False  # torch.compile the conv trunk (Module.compile: checkpoint keys unchanged);
                                     # auto: where a timing at the run's start measures it faster (src/run/compile_choice.py)
    # Extra Lightning callbacks, each {_target_: package.module.Class, **kwargs} (src/run/trainer.py)
    callbacks: list = field(default_factory=list)


@dataclass
class EvalConfig:
    every_n_updates: int = 50        # 0 disables evaluation during training
    num_episodes: int = 64           # per split (navigation: the first of the fixed val/test lists)
    final_num_episodes: int = 0      # the final evaluation's; 0: num_episodes (navigation: the whole fixed lists)
    num_envs: int = 32
    max_steps: int = 20_000          # per evaluation, a safety bound on env steps
    video_episodes: int = 2          # GIFs per split at the final evaluation (src/diagnostics/media.py); 0: none
    video_every_n_evals: int = 0     # also at every N-th periodic evaluation; 0: the final one only
    video_size: int = 256            # the picture's side in pixels (Procgen: its 512x512 render, resized)
    video_fps: float = 10.0


@dataclass
class DiagnosticsConfig:
    """The paper's analysis quantities, logged by Lightning callbacks (src/diagnostics/)."""
    kl: bool = True                  # diagnostics/kl_old_new after each update
    kl_envs: int = 8                 # env sequences the KL is measured on (a random subset)
    advantage_variance: bool = True  # diagnostics/advantage_variance, value_error, per-level table
    clusters: bool = True            # alpha, confusion, contribution (dynamic critic only)
    figures_every_n_updates: int = 50  # figures and per-level tables; 0: only at the end
    contribution_window_updates: int = 10  # the contribution table and confusion histogram: the last N updates
                                           # (0: all since the last table)
    sample_episodes: int = 4         # recent complete episodes kept for the alpha/confusion plots
    true_values: bool = False        # variance/* (Eq. 5) from Monte Carlo true values (on in the multiscene configs)
    true_values_every_n_updates: int = 5  # and at the last update; 0: only the last
    true_values_states: int = 64     # sampled (s_t, M) per measurement
    true_values_final_states: int = 256  # at the last update
    true_values_rollouts: int = 8    # Monte Carlo rollouts per (state, first action)
    true_values_max_start: int = 100  # Procgen: states drawn at steps [0, this); the others use their horizon
    frame_figures: bool = True       # dynamic critic: the paper's confusion and contribution frames at the end
    frame_levels: int = 6            # training levels they show
    frame_k: int = 3                 # the confusion figure's most and least confused frames per level


@dataclass
class LoggerConfig:
    tracking_uri: Optional[str] = None   # None: $MLFLOW_TRACKING_URI or sqlite:///mlruns/mlflow.db
    artifact_location: Optional[str] = None  # None: mlruns/artifacts for the default sqlite store
    experiment: Optional[str] = None     # None: the game's name
    run_name: Optional[str] = None
    tags: dict = field(default_factory=dict)
    system_metrics_every_s: float = 10.0  # MLflow's system/* metrics (CPU, memory, GPU) this often; 0: off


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


def rollout_envs(cfg: DictConfig) -> int:
    """The env batch of one rollout, sized by the algorithm's setting (src/algos: algo.num_workers for
    A2C, A3C and SAVN, one env per A3C worker; env.num_envs for PPO); an update (Lightning epoch) covers this many envs x algo.num_steps env steps."""
    return OmegaConf.select(cfg, algo_spec(cfg).env_batch)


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


def steps_per_update(cfg: DictConfig) -> int:
    """Env steps (per DDP worker) of one update, i.e. one Lightning epoch: one rollout of the env
    batch; for a3c the workers' reported steps summed, algo.update_steps when set."""
    if algo_spec(cfg).asynchronous and cfg.algo.update_steps:
        return cfg.algo.update_steps
    return rollout_envs(cfg) * cfg.algo.num_steps


def updates_for(cfg: DictConfig) -> int:
    """Number of updates (Lightning epochs) that covers `trainer.total_steps` env steps (per worker)."""
    return max(1, -(-cfg.trainer.total_steps // steps_per_update(cfg)))


def final_episodes(cfg: DictConfig) -> int:
    """Episodes per split of the final evaluation (and of src.evaluate by default):
    eval.final_num_episodes; when 0, the whole fixed val/test lists for navigation (room types x
    env.navigation.eval_episodes_per_room), else eval.num_episodes."""
    if cfg.eval.final_num_episodes:
        return cfg.eval.final_num_episodes
    fixed = family_spec(cfg).fixed_eval_episodes
    return fixed(cfg.env) if fixed is not None else cfg.eval.num_episodes
