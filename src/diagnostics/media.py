"""Episode videos and the paper's frame figures, logged to the run at its evaluations.

  videos   at the final evaluation, and at every eval.video_every_n_evals-th periodic one:
           eval.video_episodes episodes per split as GIFs (src/diagnostics/video.py) under
           videos/<updateNNNNN|final>/, and eval/video_seconds_per_episode (what recording cost)
  frames   at the end, for the dynamic critic (diagnostics.frame_figures): the confusion and
           contribution figures (src/diagnostics/frames.py) on diagnostics.frame_levels training levels
Rank zero records; a signal stops it at the next env step (nothing half-logged: a video is logged
whole or not at all), and the run ends KILLED as after any diagnostic.
"""
from __future__ import annotations

from src.config.critics import critic_spec
from src.diagnostics.base import DiagnosticCallback
from src.diagnostics.frames import confusion_frames, contribution_frames, sample_levels
from src.diagnostics.video import log_videos
from src.rollout.evaluation import EvaluationStopped
from src.runtime.progress import RunHooks


def media_enabled(cfg) -> bool:
    """Whether a run records anything: evaluation on, and videos or (dynamic critic) frame figures."""
    return bool(cfg.eval.every_n_updates) and (cfg.eval.video_episodes > 0 or frame_figures_enabled(cfg))


def frame_figures_enabled(cfg) -> bool:
    return bool(cfg.diagnostics.frame_figures) and critic_spec(cfg).mixture


class MediaCallback(DiagnosticCallback):
    def __init__(self, cfg):
        super().__init__(0)
        self.cfg = cfg

    def measure(self, trainer, pl_module) -> None:
        e, epoch = self.cfg.eval, trainer.current_epoch + 1
        if e.video_episodes and e.video_every_n_evals and epoch % e.every_n_updates == 0 and \
                epoch < trainer.max_epochs and (epoch // e.every_n_updates) % e.video_every_n_evals == 0:
            self.videos(trainer, pl_module, self.tag(trainer))

    def finish(self, trainer, pl_module) -> None:
        if self.cfg.eval.video_episodes:
            self.videos(trainer, pl_module, "final")
        if frame_figures_enabled(self.cfg):
            self.frame_figures(trainer, pl_module)

    def videos(self, trainer, pl_module, tag: str) -> None:
        client, run_id = self._mlflow(trainer)
        hooks = RunHooks.of(trainer, "evaluating")
        if client is None or hooks.stopping():
            return
        try:
            done = log_videos(client, run_id, pl_module.agent, self.cfg, tag, self.cfg.eval.video_episodes, hooks)
        except EvaluationStopped:
            return
        if done["episodes"]:
            trainer.logger.log_metrics({"eval/video_seconds_per_episode": done["seconds"] / done["episodes"],
                                        "eval/video_frames": done["frames"]}, step=pl_module.rollout.env_steps)

    def frame_figures(self, trainer, pl_module) -> None:
        client, _ = self._mlflow(trainer)
        hooks = RunHooks.of(trainer, "evaluating")
        if client is None or hooks.stopping():
            return
        d = self.cfg.diagnostics
        try:
            samples = sample_levels(pl_module.agent, self.cfg, d.frame_levels, d.frame_k, hooks=hooks)
        except EvaluationStopped:
            return
        if samples:
            self.log_figures(trainer, [("figures/confusion_frames_final.png", lambda: confusion_frames(samples)),
                                       ("figures/contribution_frames_final.png", lambda: contribution_frames(samples))])
