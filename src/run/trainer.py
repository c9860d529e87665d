"""The Lightning wiring of a run, shared by a fresh run and a resumed one (src/run/fit.py): the
machine checks, threads and seeds, the algorithm module with its rollout DataModule, the
callbacks a config names, and the Trainer with checkpoints, diagnostics, evaluation and DDP."""
from __future__ import annotations

import importlib
import sys
import warnings
from pathlib import Path
from typing import NamedTuple

import lightning as L
import torch
from lightning.pytorch import Callback
from lightning.pytorch.callbacks import ModelCheckpoint
from lightning.pytorch.utilities.rank_zero import rank_zero_only
from omegaconf import DictConfig, OmegaConf

from src.algos import build_module
from src.config.algorithms import algo_spec
from src.config.schema import updates_for
from src.diagnostics import make_diagnostics
from src.diagnostics.evaluation import EvaluationCallback
from src.diagnostics.media import MediaCallback, media_enabled
from src.errors import ConfigError
from src.machine import on_cuda
from src.run import bf16_note, compile_choice, memory
from src.runtime.distributed import ParameterSyncCheck, PhaseProfiler, RankZeroReportsFailures, ddp_strategy
from src.runtime.progress import RunProgressBar
from src.runtime.system_metrics import SystemMetricsCallback
from src.runtime.tracking import check_tracking_uri


def build_trainer(cfg: DictConfig, logger, checkpoint_dir: Path, extra_callbacks=(), console=None):
    """`console`: the run's RunConsole (stdout and train.log) for the progress bar's lines."""
    t = cfg.trainer
    every = t.checkpoint_every_n_updates
    # Periodic checkpoints update{N}.ckpt every `every` updates, and last.ckpt after every update.
    # No "-v1" versions: last.ckpt (first written before update 0) is rewritten in place, and a
    # resume goes on writing into the same folder.
    callbacks = [ModelCheckpoint(dirpath=checkpoint_dir, filename="update{epoch:05d}", every_n_epochs=every,
                                 save_top_k=-1, save_last=every == 1, save_on_train_epoch_end=True,
                                 auto_insert_metric_name=False, enable_version_counter=False)]
    if every > 1:  # Lightning >= 2.5 writes save_last only with a top-k save, so last.ckpt is a top-1 file
        callbacks.append(ModelCheckpoint(dirpath=checkpoint_dir, filename="last", every_n_epochs=1, save_top_k=1,
                                         save_on_train_epoch_end=True, enable_version_counter=False))
    callbacks.extend(make_diagnostics(cfg))
    callbacks.extend(extra_callbacks)
    parallel = t.devices * t.num_nodes > 1
    if parallel:
        callbacks.extend([ParameterSyncCheck(), RankZeroReportsFailures(t.collective_timeout_s)])
        # Diagnostics are rank zero's measurements by design (src/runtime/distributed.py); losses and
        # episode metrics are synced explicitly, so Lightning's generic sync_dist hint is noise.
        warnings.filterwarnings("ignore", message=r"It is recommended to use `self.log\(.*sync_dist=True")
    if cfg.eval.every_n_updates:
        callbacks.append(EvaluationCallback(cfg))
    if media_enabled(cfg):  # after evaluation: videos and frame figures follow its episodes
        callbacks.append(MediaCallback(cfg))
    if cfg.logger.system_metrics_every_s:
        callbacks.append(SystemMetricsCallback(cfg.logger.system_metrics_every_s))
    if t.progress_bar:
        callbacks.append(RunProgressBar.for_config(cfg, console))  # after evaluation: its lines follow it
    return L.Trainer(max_epochs=updates_for(cfg), accelerator=t.accelerator, devices=t.devices,
                     num_nodes=t.num_nodes, strategy=ddp_strategy(t.collective_timeout_s, t.accelerator) if parallel else "auto",
                     precision=t.precision, profiler=PhaseProfiler(),
                     logger=logger if hasattr(logger, "experiment") else False, callbacks=callbacks,
                     # A3C's workers clip their own gradients (manual optimization)
                     gradient_clip_val=None if algo_spec(cfg).asynchronous else cfg.algo.max_grad_norm,
                     gradient_clip_algorithm="norm",
                     log_every_n_steps=1, num_sanity_val_steps=0, limit_val_batches=0,
                     enable_progress_bar=t.progress_bar, enable_model_summary=False,
                     default_root_dir=cfg.output_dir)


def preflight(cfg: DictConfig, uri: str) -> None:
    """Checks that need the machine rather than the config alone (devices, memory, the tracking
    store); nothing is created."""
    t = cfg.trainer
    if t.accelerator in ("gpu", "cuda") and torch.cuda.device_count() < t.devices:
        raise ConfigError(f"trainer.accelerator={t.accelerator!r} with trainer.devices={t.devices}, but this "
                          f"machine has {torch.cuda.device_count()} CUDA devices; allowed here: cpu, auto")
    if rank_zero_only.rank == 0:  # the other DDP ranks never touch the store (a fresh sqlite db would race)
        memory.check(cfg)
        check_tracking_uri(uri)


def config_callbacks(cfg: DictConfig) -> list:
    """The Lightning callbacks of `trainer.callbacks`: items {_target_: "package.module.Class", **kwargs}."""
    callbacks = []
    for i, item in enumerate(cfg.trainer.callbacks):
        where = f"trainer.callbacks[{i}]"
        spec = OmegaConf.to_container(item, resolve=True) if OmegaConf.is_config(item) else item
        if not isinstance(spec, dict) or not isinstance(spec.get("_target_"), str) or "." not in spec["_target_"]:
            raise ConfigError(f"{where} must be a mapping with _target_: package.module.Class and its keyword arguments")
        target = spec.pop("_target_")
        path, name = target.rsplit(".", 1)
        try:
            cls = getattr(importlib.import_module(path), name)
        except (ImportError, AttributeError) as exc:
            raise ConfigError(f"{where}: cannot import {target} ({type(exc).__name__}: {exc})") from None
        if not (isinstance(cls, type) and issubclass(cls, Callback)):
            raise ConfigError(f"{where}: {target} is not a lightning.pytorch.Callback class")
        try:
            callbacks.append(cls(**spec))
        except TypeError as exc:
            raise ConfigError(f"{where}: {target}({', '.join(spec)}): {exc}") from None
    return callbacks


def configure_cuda(accelerator: str) -> bool:
    """On a CUDA run: cuDNN's autotuner (the batch shapes repeat: the rollout's, the minibatch's,
    evaluation's) and TF32 matmuls for the fp32 parts (the LSTM and the heads). Nothing on the CPU,
    so CPU runs stay bit-identical. Returns whether it applied."""
    if not on_cuda(accelerator):
        return False

    torch.backends.cudnn.benchmark = True
    torch.set_float32_matmul_precision("high")
    return True


class PreparedRun(NamedTuple):
    cfg: DictConfig        # the run's config, trainer.compile resolved (auto -> true or false)
    module: L.LightningModule
    datamodule: L.LightningDataModule
    callbacks: list        # those the config names
    params: dict           # extra MLflow params for a fresh run (the timings of compile `auto` and the bf16 probe)


def prepare_run(cfg: DictConfig, uri: str) -> PreparedRun:
    """The objects of `cfg`, set up alike for a fresh and a resumed run: the machine checks
    (preflight), torch's thread count, `trainer.compile: auto` timed, the bf16 note where bf16 is
    native, the seeds, then the objects."""
    preflight(cfg, uri)

    if cfg.trainer.torch_threads:
        torch.set_num_threads(cfg.trainer.torch_threads)
    configure_cuda(cfg.trainer.accelerator)
    cfg, choice = compile_choice.resolve(cfg)
    note = bf16_note.probe(cfg)
    notes = [n for n in (choice, note) if n is not None]
    if rank_zero_only.rank == 0:
        if choice is not None:
            print(choice.line(), flush=True)
        if note is not None:  # advice, not progress: beside the warnings, off the run's log
            print(note.line(), file=sys.stderr, flush=True)
    L.seed_everything(cfg.seed, workers=True, verbose=False)  # a resume's checkpoint RNG states win later
    module = build_module(cfg)
    return PreparedRun(cfg, module, module.make_datamodule(), config_callbacks(cfg),
                       {k: v for n in notes for k, v in n.params().items()})
