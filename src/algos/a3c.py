"""Asynchronous A3C (Mnih et al. 2016) as in SAVN (Wortsman et al. 2019): Hogwild workers, one
shared agent and one shared optimizer, driven by Lightning.

The `algo.num_workers` worker processes (src/algos/worker_pool.py) each step their own env with a
local copy of the agent. Per rollout a worker (`WorkerRollouts`): copies the shared weights; runs
the recurrent runner for up to `algo.num_steps` steps, or to the episode's end; computes the A3C
loss of src.algos.losses.a2c_loss on that segment (bootstrapped from V_hat unless the episode
ended; gamma 0.99, SAVN's tau = gae_lambda 1.0, entropy 0.01, value coefficient 0.5); clips its
gradient to `algo.max_grad_norm` (100); copies it onto the shared parameters and steps the shared
optimizer (SharedAdam: lr 1e-4, AMSGrad, eps 1e-3 added before the bias correction, as SAVN's).
The LSTM state is carried across rollouts of an episode and detached between them. So each
worker makes one optimizer step per rollout of at most 50 steps: many more steps per env step
than A2C's one per num_workers x num_steps.

`A3CModule` lives in the main process: it holds the shared agent and optimizer (which Lightning
checkpoints and restores) and drives each update (`update_batches`): it resumes the workers, consumes
their reports in `training_step` (manual optimization: the workers optimize) up to the update's
quota of env steps, pauses them, keeps the update's segments as `self.rollout`, and stops the run
at its budget; it logs, evaluates and checkpoints like any module.
"""
from __future__ import annotations

import time
from typing import Iterator

import torch
from omegaconf import DictConfig
from torch.distributions import Categorical

from src.algos.base import ActorCriticModule
from src.algos.losses import a2c_loss
from src.algos.shared_adam import SharedAdam
from src.algos.worker_pool import WorkerDataModule
from src.config.schema import steps_per_update
from src.envs import env_seed, make_env
from src.models.build import build_agent
from src.rollout.collector import collect_segment
from src.rollout.rollout import Rollout, Segment, WorkerReport
from src.rollout.runner import RecurrentRunner
from src.rollout.storage import RolloutStorage, replay_inputs
from src.runtime.faults import NonFiniteError
from src.runtime.progress import RunHooks


class A3CModule(ActorCriticModule):
    LOSS_TERMS = ("policy", "value", "entropy")

    def __init__(self, cfg: DictConfig):
        super().__init__(cfg)
        self.automatic_optimization = False  # the workers step the shared optimizer
        self.agent.share_memory()
        self._optimizer_steps = 0

    def configure_optimizers(self):
        a = self.cfg.algo
        return SharedAdam(self.agent.parameters(), lr=a.lr, eps=a.adam_eps, amsgrad=a.amsgrad,
                          eps_placement=a.adam_eps_placement)

    @property
    def shared_optimizer(self) -> SharedAdam:
        return self.trainer.optimizers[0]

    def make_datamodule(self):
        return WorkerDataModule(self.cfg, WorkerRollouts)

    def update_batches(self) -> Iterator[WorkerReport]:
        """One update: resume the workers (started once per fit); yield their reports (each one
        worker's rollout and the update it made) until the update's quota of env steps (summed over
        workers) is in; pause them and yield what came meanwhile. The reports' segments are then
        the update's rollout, and at the run's budget this update is the last."""
        dm = self.trainer.datamodule
        dm.start(self.agent, self.shared_optimizer)
        quota, start = steps_per_update(self.cfg), time.perf_counter()
        hooks = RunHooks.of(self.trainer, "train")  # a wait for a report (asked every POLL_S) writes lines too
        taken = []
        dm.resume()
        with self.trainer.profiler.profile("rollout"):
            while sum(r.num_transitions for r in taken) < quota:
                taken.append(dm.next_report(hooks))
                yield taken[-1]
            pending = dm.pause()
        for report in pending:
            taken.append(report)
            yield report
        self.rollout = Rollout([Segment.from_report(r) for r in taken], time.perf_counter() - start, dm.env_steps)
        if dm.env_steps >= self.cfg.trainer.total_steps:
            # The budget is reached: this update is the last (Lightning's max_epochs assumes exactly
            # algo.update_steps per update, but the workers' segments in flight at a pause add more).
            # Set before the epoch-end hooks, so the final evaluation is not preceded by a periodic one.
            self.trainer.should_stop = True

    def training_step(self, report: WorkerReport, batch_idx: int):
        """One worker's report: its loss terms (weighted by its env steps) and its step count."""
        self.track_losses({k: torch.tensor(v) for k, v in report.losses.items()}, report.num_transitions)
        self._optimizer_steps = max(self._optimizer_steps, report.optimizer_steps)
        count_optimizer_step(self.trainer)  # each report is one step of the shared optimizer, taken in a worker
        return None

    def on_train_epoch_end(self) -> None:
        super().on_train_epoch_end()
        steps = float(self._optimizer_steps)
        self.log("charts/optimizer_steps", torch.tensor(steps), on_step=False, on_epoch=True)
        self.log("charts/optimizer_steps_per_env_step", torch.tensor(steps / max(1, self.rollout.env_steps)),
                 on_step=False, on_epoch=True)


def count_optimizer_step(trainer) -> None:
    """Count one optimizer step that happened outside Lightning (in an A3C worker process).

    Lightning's trainer.global_step (checkpoint names, ModelCheckpoint's "anything new?" test)
    counts manual-optimization steps only when they go through its own optimizer wrapper, and no
    public API counts a step taken elsewhere (stepping the wrapper here would step Adam again). So
    this one function touches Lightning's internals: the manual-optimization loop's step progress.
    tests/algos/test_a3c_processes.py::test_count_optimizer_step_moves_global_step fails if Lightning moves it."""
    progress = trainer.fit_loop.epoch_loop.manual_optimization.optim_step_progress
    progress.increment_ready()
    progress.increment_completed()


class WorkerRollouts:
    """A worker's side of A3C: its env, its local agent, and one rollout plus update at a time."""

    def __init__(self, cfg, rank: int, shared_agent, optimizer: SharedAdam):
        torch.manual_seed(env_seed(cfg, "train", rank))  # this worker's own sampling stream
        self.cfg, self.rank, self.shared, self.optimizer = cfg, rank, shared_agent, optimizer
        self.env = make_env(cfg, "train", num_envs=1, seed_offset=rank)
        self.agent = build_agent(cfg)
        self.agent.load_state_dict(shared_agent.state_dict())
        self.runner = RecurrentRunner(self.env, self.agent)

    def collect(self, keep_graph: bool = False) -> Segment:
        """One segment of this worker's env through the one collector: up to algo.num_steps steps,
        cut at the episode's end, bootstrapped from V_hat unless the episode ended, with GAE."""
        a, spec = self.cfg.algo, self.env.spec
        storage = RolloutStorage(a.num_steps, 1, spec.obs_shape, obs_dtype=spec.obs_dtype,
                                 initial_state=self.runner.carry.state)
        return collect_segment(self.runner, storage, a.gamma, a.gae_lambda, cut_at_episode_end=True,
                               keep_graph=keep_graph, lanes=torch.tensor([self.rank]))

    def report(self, seg: Segment, terms: dict, **extra) -> WorkerReport:
        return WorkerReport(self.rank, seg.num_transitions, seg.episodes, {k: float(terms[k].detach()) for k in A3CModule.LOSS_TERMS},
                            self.optimizer.steps, seg.env_seconds, seg.storage.to_arrays(), seg.next_value.numpy(), extra)

    def rollout_and_update(self) -> WorkerReport:
        a = self.cfg.algo
        self.agent.load_state_dict(self.shared.state_dict())  # sync with the shared weights
        seg = self.collect()
        s = seg.storage
        # The segment's loss from one forward pass over its T steps, started from the state the
        # rollout started from: the same weights and inputs as the acting steps, so the same
        # values and log-probs, and the state carried into the next rollout stays detached
        # (truncated backpropagation). One pass lets the LSTM weight gradients be one matmul
        # each (src/models/stepwise_lstm.py) instead of T outer products.
        batch = s.minibatch(torch.arange(1))
        out = self.agent(batch["obs"], batch["prev_action"], batch["prev_reward"], batch["first"], batch.get("state"),
                         **replay_inputs(batch, self.agent))  # the dropout masks drawn while acting
        dist = Categorical(logits=out["logits"].float(), validate_args=False)
        terms = a2c_loss(dist.log_prob(batch["action"]), dist.entropy(), out["value"].float(),
                         batch["advantages"], batch["returns"], a.ent_coef, a.vf_coef)
        self._update(terms["loss"])
        return self.report(seg, terms)

    def _update(self, loss: torch.Tensor) -> None:
        """Backward, clip to algo.max_grad_norm (A3C: 100, as SAVN's nonadaptivea3c_train.py; SAVN's
        configs: inf, as its savn_train.py does not clip the meta-gradient), and a Hogwild step of
        the shared optimizer with this worker's gradient."""
        self.agent.zero_grad(set_to_none=True)
        loss.backward()
        norm = torch.nn.utils.clip_grad_norm_(self.agent.parameters(), self.cfg.algo.max_grad_norm)
        if not (torch.isfinite(loss) and torch.isfinite(norm)):
            raise NonFiniteError(f"non-finite {'loss' if not torch.isfinite(loss) else 'gradient'} "
                                 f"(loss {float(loss.detach())}, gradient norm {float(norm)}) after optimizer step "
                                 f"{self.optimizer.steps}; the shared weights were not updated")
        for local, shared in zip(self.agent.parameters(), self.shared.parameters()):
            # A parameter the loss did not reach gets a zero gradient, not None (SAVN's
            # transfer_gradient_*: zeros), so Adam still moves its moments and, with them, it.
            shared.grad = local.grad if local.grad is not None else torch.zeros_like(shared)
        self.optimizer.step()
