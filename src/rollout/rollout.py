"""The records of collected experience, one per role: a `Segment` is what one collection produced
(src/rollout/collector.py), a `Rollout` is one update's segments, what the learner and the
callbacks read (as `pl_module.rollout`), and a `WorkerReport` carries a segment from an
asynchronous worker's process to the main one. The buffers themselves are a RolloutStorage
(src/rollout/storage.py). Counts: `num_transitions` is a record's own T x B; `env_steps` is only
ever the run's cumulative count."""
from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import torch

from src.rollout.storage import RolloutStorage


@dataclass
class Segment:
    """What one collection produced: T x B consecutive transitions of B env lanes. `source`: their
    storage (with its GAE advantages and returns and the critic's extras: logits, alpha, mu);
    `next_value` = V_hat of the observation after its last step; `lanes` [B], the lane (env or
    worker) each column continues; the `episodes` that ended in it (dicts: return, length,
    level_seed, env = the lane, and what the env family adds, e.g. navigation's success); the
    seconds spent inside env.step; and, collected with keep_graph (SAVN), the runner's StepOutputs
    with their graphs. A lane's segments follow each other in time, so per-lane state (e.g. an
    episode's contribution) carries over. The storage the learner fills may live on its GPU;
    `storage` is always on the CPU, where the diagnostics read it: `source` itself, or a copy made
    once, when a reader first asks."""
    source: RolloutStorage
    next_value: torch.Tensor
    lanes: torch.Tensor
    episodes: list = field(default_factory=list)
    env_seconds: float = 0.0
    outputs: list = field(default_factory=list)

    @cached_property
    def storage(self) -> RolloutStorage:
        return self.source if self.source.device.type == "cpu" else self.source.to("cpu")

    @property
    def num_transitions(self) -> int:
        """T x B: its steps times its lanes."""
        return self.source.num_steps * self.source.num_envs

    @classmethod
    def from_report(cls, report: "WorkerReport") -> "Segment":
        """An asynchronous worker's reported segment (numpy arrays; see RolloutStorage.to_arrays)."""
        return cls(RolloutStorage.from_arrays(report.storage), torch.as_tensor(report.next_value),
                   torch.tensor([report.worker]), report.episodes, report.env_seconds)


@dataclass
class WorkerReport:
    """What an asynchronous worker (A3C, SAVN) reports after each rollout and update, through its
    process's queue: its segment as numpy arrays (`storage`: RolloutStorage.to_arrays, `next_value`),
    the episodes that ended in it, its loss terms, the shared optimizer's step count after its
    step, its seconds inside env.step, and what the algorithm adds (SAVN: inner steps, learned losses)."""
    worker: int
    num_transitions: int        # its segment's steps (one lane)
    episodes: list
    losses: dict
    optimizer_steps: int
    env_seconds: float
    storage: dict
    next_value: object          # numpy [1]
    extra: dict = field(default_factory=dict)


@dataclass
class WorkerIdle:
    """A worker paused (between rollouts) as the main process asked."""
    worker: int


@dataclass
class WorkerError:
    """A worker's error, after which it ends: the exception's class name and its one-line text."""
    worker: int
    kind: str
    error: str


@dataclass
class Rollout:
    """One update's experience on one rank, as segments: PPO and A2C collect one T x B segment of
    all their envs; A3C's workers report one segment each per rollout (1 lane, up to num_steps
    steps). `env_steps` counts this worker's (or for A3C: all workers') env steps since the run
    began, once the rollout is done; `num_transitions` those of this rollout. Valid until the next
    rollout."""
    segments: list
    seconds: float          # wall time of the collection (env stepping included)
    env_steps: int

    @property
    def episodes(self) -> list:
        """The episodes that finished during it, segment by segment."""
        return [e for seg in self.segments for e in seg.episodes]

    @property
    def env_seconds(self) -> float:
        """Of `seconds`, those inside env.step."""
        return sum(seg.env_seconds for seg in self.segments)

    @property
    def num_transitions(self) -> int:
        """Env steps in this rollout (its segments' transitions)."""
        return sum(seg.num_transitions for seg in self.segments)

    @property
    def num_lanes(self) -> int:
        return 1 + max(int(seg.lanes.max()) for seg in self.segments)

    @property
    def storage(self) -> RolloutStorage:
        """The storage of a one-segment rollout (PPO, A2C)."""
        if len(self.segments) != 1:
            raise ValueError(f"this rollout has {len(self.segments)} segments; iterate rollout.segments")
        return self.segments[0].storage

    @property
    def next_value(self) -> torch.Tensor:
        return self.segments[0].next_value if len(self.segments) == 1 else None

    def cat(self, name: str) -> torch.Tensor:
        """A storage field of every segment, flattened and concatenated (e.g. "value", "returns")."""
        return torch.cat([getattr(seg.storage, name).flatten() for seg in self.segments])
