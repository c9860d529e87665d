"""Recorded evaluation episodes: what the agent saw and computed at every step, for videos and figures.

`record_episodes` plays whole episodes on a few envs of a split, as evaluation acts (eval mode, the
episode policy, actions from a generator seeded like the split's envs; src/rollout/evaluation.py),
and keeps per step t: the env's view of s_t (src/envs/*.py `view`, compacted for its picture),
the action, the reward r_t it earned, and the agent's own outputs on s_t: V_hat(s_t) and, for the
dynamic critic, alpha_t (Eq. 8-9). Nothing is recomputed afterwards: a video draws these numbers.
The env is built with `render` (Procgen's 512x512 frames) only here, for the recorded episodes.
On navigation's val and test splits the episodes are the first of the fixed lists, in order.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch

from src.diagnostics.clusters import confusion
from src.diagnostics.pictures import compact
from src.envs import env_seed, make_env
from src.envs.nav_metrics import spl_terms
from src.rollout.evaluation import EvaluationStopped, acting
from src.rollout.runner import RecurrentRunner
from src.runtime.progress import RunHooks


MAX_ENVS = 8  # envs recorded side by side: a batched forward a step, and at most this many episodes' pictures held


@dataclass
class RecordedEpisode:
    """One finished episode, step by step (T = its length)."""
    split: str
    level_seed: int
    views: list                 # [T] the env's view of s_t (src/diagnostics/pictures.py draws it)
    action: np.ndarray          # [T] a_t
    reward: np.ndarray          # [T] r_t, the reward of a_t
    value: np.ndarray           # [T] V_hat(s_t) as the agent computed it
    alpha: np.ndarray | None    # [T, N_b] alpha_t (dynamic critic), else None
    record: dict                # the env's episode record: return, length (navigation: success, L, ...)

    @property
    def length(self) -> int:
        return len(self.action)

    @property
    def delta(self) -> np.ndarray | None:
        """Confusion delta_t = 1 / (N_b sum_i alpha_i^2) (src/diagnostics/clusters.py)."""
        return None if self.alpha is None else confusion(torch.from_numpy(self.alpha)).numpy()

    def outcome(self) -> str:
        """One line: navigation's success, SPL (SAVN's count, src/envs/nav_metrics.py) and steps;
        else the return and the length."""
        r = self.record
        if "success" in r:
            spl = float(spl_terms([r["success"]], [r["shortest_path"]], [r["length"]])[0])
            return f"{'success' if r['success'] else 'failure'}, SPL {spl:.2f}, {r['length']} steps"
        return f"return {r['return']:.2f}, {r['length']} steps"

    def summary(self) -> dict:
        """The numbers a video draws, as JSON (logged beside it)."""
        out = {"split": self.split, "level_seed": self.level_seed, "length": self.length,
               "record": {k: (v if isinstance(v, (str, bool, int, float)) else float(v)) for k, v in self.record.items()},
               "outcome": self.outcome(), "action": self.action.tolist(), "reward": self.reward.tolist(),
               "value": self.value.tolist(), "states": [_facts(v) for v in self.views]}
        if self.alpha is not None:
            out.update(alpha=self.alpha.tolist(), delta=self.delta.tolist())
        return out


def _facts(view: dict) -> dict:
    """A view's plain numbers and names (the agent's position, heading, step, cue, ...), no pictures or maps."""
    return {k: (list(v) if isinstance(v, tuple) else v) for k, v in view.items()
            if isinstance(v, (bool, int, float, str, tuple)) or v is None}


@torch.no_grad()
def record_episodes(agent, cfg, split: str, count: int, seed_offset: int, size: int = 256,
                    hooks: RunHooks = RunHooks(), max_steps: int | None = None, keep=None, num_envs: int = MAX_ENVS,
                    render: bool = True):
    """Yields `count` RecordedEpisodes of `split`, each as soon as it ends. min(count, num_envs)
    envs play side by side (one batched forward a step), each its first episodes up to an equal
    share, as evaluation counts (src/rollout/evaluation.py: no bias towards short episodes); on a
    fixed list (navigation's val and test), env i plays the first `count` episodes' share i, and
    they are played to their end. Before every step `hooks` tick (`3/8 episodes`) and are asked
    whether to stop: when a signal asks it, EvaluationStopped is raised. `max_steps` bounds the env steps (default eval.max_steps);
    `keep(level_seed)` may refuse an ended episode (a level already shown): it does not count.
    `render=False`: Procgen's pictures are its 64x64 observations (no 512x512 render: cheaper)."""
    envs = max(1, min(count, num_envs))
    env = make_env(cfg, split, num_envs=envs, seed_offset=seed_offset, render=render)
    family = cfg.env.name
    try:
        bound = max_steps or cfg.eval.max_steps
        if getattr(env, "fixed", None) is not None:
            quota = env.assign(count)
            bound = max(bound, int(quota.max()) * env.max_steps)
        else:
            quota = np.full(envs, -(-count // envs))
        generator = torch.Generator().manual_seed(env_seed(cfg, split, seed_offset))
        with acting(agent) as policy:
            runner = RecurrentRunner(env, policy, generator=generator)
            steps, got, done = [[] for _ in range(envs)], np.zeros(envs, dtype=np.int64), 0
            for _ in range(bound):
                if done >= count or (got >= quota).all():
                    return
                hooks.tick(f"{done}/{count} episodes")
                if hooks.stopping():
                    raise EvaluationStopped
                views = [compact(family, env.view(i), size) for i in range(envs)]
                out = runner.act()
                res = runner.step(out)
                alpha = out.extras["alpha"].numpy().astype(np.float64) if "alpha" in out.extras else None
                for i in range(envs):
                    steps[i].append((views[i], int(out.action[i]), float(res.reward[i]), float(out.value[i]),
                                     None if alpha is None else alpha[i]))
                for ep in res.episodes:
                    i = ep["env"]
                    recorded, steps[i] = steps[i], []
                    if got[i] >= quota[i] or done >= count or (keep is not None and not keep(int(ep["level_seed"]))):
                        continue
                    got[i] += 1
                    done += 1
                    view, action, reward, value, a = zip(*recorded)
                    yield RecordedEpisode(split, int(ep["level_seed"]), list(view), np.array(action), np.array(reward),
                                          np.array(value), None if a[0] is None else np.stack(a), ep)
    finally:
        env.close()

