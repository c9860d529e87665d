"""The whole-run progress bar and its plain lines (src/runtime/progress.py): the off-terminal
format and cadence with a fake clock, lines through a real rollout and a real evaluation (ticks),
the progress and ETA of an update's optimisation, ticks that do nothing without a bar, the
terminal bar over env steps from a resumed step, rank zero only; the real runs' lines are
test_progress_runs.py's."""
from __future__ import annotations

import io
import re
from pathlib import Path
from types import SimpleNamespace

import pytest
from lightning.pytorch.callbacks import TQDMProgressBar
from lightning.pytorch.profilers import PassThroughProfiler
from lightning.pytorch.utilities.exceptions import SIGTERMException

import src.rollout.evaluation
from coded_envs import CodedFrameEnv, make_rl2_datamodule
from src.algos import build_module
from src.errors import ConfigError
from src.config import load_config
from src.diagnostics.evaluation import EvaluationCallback
from src.diagnostics.recording import record_episodes
from src.rollout.evaluation import EvaluationStopped, split_episodes
from src.runtime.progress import RunConsole, RunHooks, RunProgressBar, duration, eta_text, ticker
from tiny import CONFIG

ROOT = Path(__file__).resolve().parents[2]
LINE = re.compile(r"(train|rollout|evaluating|eval|done) \S+ \| "
                  r"(?:(?:video )?\S+ \d+/\d+ episodes \| |frame figures \d+/\d+ levels \| )?step \d+/\d+ \(\d+\.\d%\) \| \S+ SPS \| ETA \S+ \| return \S+ \| "
                  r"test return \S+ \| loss policy \S+ value \S+ entropy \S+")


class FakeClock:
    """`now`; with `step` set, each read first moves it on by `step` (an env step that takes `step` s)."""

    def __init__(self):
        self.now, self.step = 1000.0, 0.0

    def __call__(self) -> float:
        self.now += self.step
        return self.now


class Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


class FakeLogger:
    """What the bar needs of a RunLogger: listeners that see every logged batch of metrics."""

    def __init__(self):
        self.listeners = []

    def log_metrics(self, metrics: dict, step=None) -> None:
        for listener in list(self.listeners):
            listener(metrics, step)


def _bar(tmp_path, stream, steps=0, total=4096, every=60.0, zero=True, family="procgen", **trainer_fields):
    """A bar on a stand-in trainer; `trainer_fields` (max_epochs, num_training_batches, current_epoch)
    make it count updates and minibatches as a PPO run's does."""
    clock = FakeClock()
    trainer = SimpleNamespace(is_global_zero=zero, logger=FakeLogger(), datamodule=SimpleNamespace(env_steps=steps),
                              callback_metrics={}, **trainer_fields)
    bar = RunProgressBar(total, every, family, RunConsole(tmp_path / "train.log", stream), clock)
    bar.setup(trainer, None, "fit")
    return bar, trainer, clock


def _update(trainer, steps, ret, policy=-0.01, value=0.5, entropy=2.7):
    trainer.datamodule.env_steps = steps
    trainer.logger.log_metrics({"charts/env_steps": float(steps), "charts/episode_return": ret,
                                "losses/policy": policy, "losses/value": value, "losses/entropy": entropy}, steps)


def test_off_a_terminal_one_line_every_log_every_s_and_one_at_each_evaluation(tmp_path):
    out = io.StringIO()
    bar, trainer, clock = _bar(tmp_path, out)
    bar.on_train_start(trainer, None)                       # t=0: a line
    for t in (30, 60, 90, 120):                             # minibatches: lines at 60 and 120 only
        clock.now = 1000 + t
        bar.on_train_batch_end(trainer, None, None, None, 0)
    clock.now = 1125
    _update(trainer, 1024, 5.25)                            # an update's metrics, 5 s after a line: none
    clock.now = 1130
    trainer.logger.log_metrics({"eval/test_levels/episode_return": 4.5, "eval/train_levels/episode_return": 6.0}, 1024)
    clock.now = 1131
    _update(trainer, 2048, 5.5, policy=-0.02)               # the evaluated update's metrics: the eval line
    clock.now = 1150
    bar.on_train_batch_end(trainer, None, None, None, 0)    # 19 s after the eval line: none
    clock.now = 1200
    bar.on_train_end(trainer, None)                         # the end without an evaluation: "done"

    lines = out.getvalue().splitlines()
    assert "\r" not in out.getvalue() and "\x1b" not in out.getvalue()
    assert [line.split(" |")[0] for line in lines] == ["train 0s", "train 1m00s", "train 2m00s", "eval 2m11s", "done 3m20s"]
    assert all(LINE.fullmatch(line) for line in lines), lines
    assert lines[0] == ("train 0s | step 0/4096 (0.0%) | - SPS | ETA - | return - | test return - | "
                        "loss policy - value - entropy -")
    # 2048 steps in 131 s: 15.6 SPS, 2048 left: 131 s
    assert lines[3] == ("eval 2m11s | step 2048/4096 (50.0%) | 15.6 SPS | ETA 2m11s | return 5.50 | test return 4.50 | "
                        "loss policy -0.02 value 0.5 entropy 2.7")
    assert (tmp_path / "train.log").read_text() == out.getvalue()


def _kinds(lines) -> list:
    return [line.split(" |")[0] for line in lines]


def test_ticks_write_lines_through_a_long_rollout_and_an_evaluation(tmp_path, monkeypatch):
    """The real rollout loop (150 s: 75 env steps of 2 s) and the real evaluation loop (80 s: 16 env
    steps of 5 s) have no training hook; their ticks write a line every log_every_s (60 s) all the
    same: `rollout` at 60 and 120 s, `evaluating` at 240 s, between a minibatch's `train` line at
    180 s and the evaluation's `eval` line."""
    out = io.StringIO()
    bar, trainer, clock = _bar(tmp_path, out, total=300, max_epochs=2, num_training_batches=4, current_epoch=0,
                               world_size=1, global_rank=0, received_sigterm=False, should_stop=False,
                               profiler=PassThroughProfiler())
    dm, agent, env, cfg = make_rl2_datamodule(monkeypatch, B=2, T=75)
    trainer.datamodule, trainer.progress_bar_callback = dm, bar
    dm.trainer.progress_bar_callback = bar
    bar.on_train_start(trainer, None)                       # t=0
    bar.on_train_epoch_start(trainer, None)
    clock.step = 2.0
    rollout = dm.collect()                                  # t=2..150: a tick per env step
    clock.step = 0.0
    assert dm.env_steps == 150 and clock.now == 1150
    for i in range(4):                                      # minibatches at 160..190: a line at 180
        clock.now = 1160 + 10 * i
        bar.on_train_batch_end(trainer, None, None, None, i)
    monkeypatch.setattr(src.rollout.evaluation, "make_env",
                        lambda cfg, split, num_envs=None, seed_offset=0: CodedFrameEnv(num_envs))
    eval_cfg = load_config("coinrun_dynamic.yaml", ["env.num_envs=2", "algo.num_steps=75", "algo.num_minibatches=1",
                                                    "model.hidden_size=16", "model.num_basis=3", "eval.every_n_updates=1",
                                                    "eval.num_episodes=4", "eval.num_envs=2"])
    clock.step = 5.0                                        # 2 splits x 8 env steps (env 1: 2 episodes of 4 steps)
    EvaluationCallback(eval_cfg).on_train_epoch_end(trainer, SimpleNamespace(agent=agent, rollout=rollout))
    clock.step = 0.0
    assert clock.now == 1270
    _update(trainer, 150, 2.0)                              # the update's metrics: the eval line

    lines = out.getvalue().splitlines()
    assert _kinds(lines) == ["train 0s", "rollout 1m00s", "rollout 2m00s", "train 3m00s", "evaluating 4m00s",
                             "eval 4m30s"], lines
    assert all(LINE.fullmatch(line) for line in lines), lines
    assert lines[2] == ("rollout 2m00s | step 0/300 (0.0%) | - SPS | ETA - | return - | test return - | "
                        "loss policy - value - entropy -")
    # 3 of the update's 4 minibatches: 3/8 of the run in 180 s, 5/8 left: 300 s
    assert lines[3].startswith("train 3m00s | step 150/300 (37.5%) | 0.8 SPS | ETA 5m00s | ")
    # the update's last minibatch at 190 s: half the run, ETA 190 s, counted down while it evaluates;
    # at 240 s the test split (from 230 s) has 2 of its 8 env steps done and no episode yet
    assert lines[4].startswith("evaluating 4m00s | test 0/4 episodes | step 150/300 (50.0%) | 0.6 SPS | ETA 2m20s | "
                               "return - | test return - |")
    # the coded env's test episodes return 1.5 (env 0) and 5.0 (env 1), two each
    assert lines[5].startswith("eval 4m30s | step 150/300 (50.0%) | 0.6 SPS | ETA 1m50s | return 2.00 | test return 3.25 |")
    assert (tmp_path / "train.log").read_text() == out.getvalue()


def test_the_last_update_neither_reads_100_percent_nor_eta_0s_before_its_optimisation_ends(tmp_path):
    """Two updates of 4 minibatches, 150 env steps each: after the last rollout the step count is
    300/300, but the percentage and ETA follow the minibatches done (5/8, 6/8, 7/8 of the run);
    100% only once its last minibatch is done, with ETA unknown until the run's end line."""
    out = io.StringIO()
    bar, trainer, clock = _bar(tmp_path, out, total=300, max_epochs=2, num_training_batches=4, current_epoch=0)
    bar.on_train_start(trainer, None)
    bar.on_train_epoch_start(trainer, None)
    trainer.datamodule.env_steps = 150                      # the rollout took 100 s
    for i in range(4):                                      # minibatches of 100 s each, a line after each
        clock.now = 1200 + 100 * i
        bar.on_train_batch_end(trainer, None, None, None, i)
    _update(trainer, 150, 1.0)                              # t=500, 0 s after a line: none
    trainer.current_epoch = 1
    bar.on_train_epoch_start(trainer, None)
    trainer.progress_bar_callback = bar
    tick = ticker(trainer, "rollout")
    for t in range(501, 600):                               # the last rollout, ticked each second
        clock.now = 1000 + t
        tick()
    trainer.datamodule.env_steps = 300
    for i in range(4):
        clock.now = 1700 + 100 * i
        bar.on_train_batch_end(trainer, None, None, None, i)
    clock.now = 2010
    _update(trainer, 300, 1.5)                              # 10 s after a line: none
    bar.on_train_end(trainer, None)

    lines = out.getvalue().splitlines()
    shown = [re.search(r"^(\w+) \S+ \| step (\d+)/300 \((\S+)%\) \| \S+ SPS \| ETA (\S+) ", line).groups()
             for line in lines]
    assert shown == [("train", "0", "0.0", "-"),
                     ("train", "150", "12.5", "23m20s"),  # 200 s for 1/8: 7/8 left in 1400 s
                     ("train", "150", "25.0", "15m00s"),
                     ("train", "150", "37.5", "11m07s"),
                     ("train", "150", "50.0", "8m20s"),
                     ("rollout", "150", "50.0", "7m20s"),  # t=560: no progress, the ETA counts down
                     ("train", "300", "62.5", "7m00s"),    # 700 s for 5/8: 3/8 left in 420 s
                     ("train", "300", "75.0", "4m27s"),
                     ("train", "300", "87.5", "2m09s"),
                     ("train", "300", "100.0", "-"),       # optimisation done, the run not yet
                     ("done", "300", "100.0", "0s")], lines


def test_no_line_with_work_left_reads_eta_0s_however_fast_the_end_comes(tmp_path):
    """One update of 4,000 minibatches of 1 ms each, a line after every one: the ETA falls to
    (4000 - i) ms, so the last 500 lines with work left would round to `0s`; they read `<1s`. Only
    the run's last line reads `ETA 0s`."""
    out = io.StringIO()
    bar, trainer, clock = _bar(tmp_path, out, total=256, every=1e-9, max_epochs=1, num_training_batches=4000,
                               current_epoch=0)
    bar.on_train_start(trainer, None)
    bar.on_train_epoch_start(trainer, None)
    trainer.datamodule.env_steps = 256
    for i in range(4000):
        clock.now += 0.001
        bar.on_train_batch_end(trainer, None, None, None, i)
    bar.on_train_end(trainer, None)
    etas = [re.search(r"\| ETA (\S+) \|", line).group(1) for line in out.getvalue().splitlines()]
    assert len(etas) == 4002 and etas[0] == "-" and etas[-1] == "0s"
    assert "0s" not in etas[:-1]
    assert etas[3500:3999] == ["<1s"] * 499 and etas[3499] == "1s" and etas[4000] == "-"  # all done, the run not yet


def test_eta_text():
    assert [eta_text(s, last=False) for s in (None, 0.0, 0.49, 0.5, 0.51, 59.4, 61)] == \
        ["-", "<1s", "<1s", "<1s", "1s", "59s", "1m01s"]
    assert [eta_text(s, last=True) for s in (None, 0.0, 3.0)] == ["-", "0s", "0s"]


def test_ticks_without_a_running_bar_do_nothing(tmp_path, monkeypatch):
    """No bar, Lightning's own bar, a bar on a DDP rank other than zero, a bar not yet started or
    already ended: ticks write nothing and raise nothing; an evaluation without a bar logs as before."""
    for trainer in (None, SimpleNamespace(), SimpleNamespace(progress_bar_callback=None),
                    SimpleNamespace(progress_bar_callback=TQDMProgressBar())):
        tick = ticker(trainer, "rollout")
        for _ in range(3):
            assert tick() is None
    out = io.StringIO()
    bar, trainer, clock = _bar(tmp_path, out, zero=False, progress_bar_callback=None)
    trainer.progress_bar_callback = bar
    assert bar.is_disabled
    tick = ticker(trainer, "evaluating")
    bar.on_train_start(trainer, None)
    for _ in range(5):
        clock.now += 100
        tick()
        bar.tick("evaluating")
    assert out.getvalue() == "" and not (tmp_path / "train.log").exists()

    bar, trainer, clock = _bar(tmp_path, out, progress_bar_callback=None)
    trainer.progress_bar_callback = bar
    bar.tick("rollout")                                     # not started: nothing
    assert out.getvalue() == ""
    bar.on_train_start(trainer, None)
    clock.now += 100
    bar.on_train_end(trainer, None)
    clock.now += 100
    ticker(trainer, "evaluating")()                         # ended: nothing after its last line
    assert _kinds(out.getvalue().splitlines()) == ["train 0s", "done 1m40s"]

    monkeypatch.setattr(src.rollout.evaluation, "make_env",
                        lambda cfg, split, num_envs=None, seed_offset=0: CodedFrameEnv(num_envs))
    dm, agent, env, cfg = make_rl2_datamodule(monkeypatch, B=2, T=4)
    rollout = dm.collect()                                  # a trainer without a bar: it collects
    assert dm.env_steps == 8
    logger = FakeLogger()
    logged = []
    logger.listeners.append(lambda metrics, step: logged.append((metrics, step)))
    trainer = SimpleNamespace(world_size=1, global_rank=0, current_epoch=0, received_sigterm=False, is_global_zero=True,
                              profiler=PassThroughProfiler(), logger=logger, progress_bar_callback=None)
    eval_cfg = load_config("coinrun_dynamic.yaml", ["model.hidden_size=16", "model.num_basis=3", "eval.num_episodes=4",
                                                    "eval.num_envs=2"])
    assert EvaluationCallback(eval_cfg)._evaluate(trainer, SimpleNamespace(agent=agent, rollout=rollout)) is True
    ((metrics, step),) = logged
    assert step == 8 and metrics["eval/test_levels/episode_return"] == 3.25 and metrics["eval/test_levels/episodes"] == 4


def test_ticks_on_a_terminal_redraw_the_bar_at_most_every_half_second(tmp_path):
    term = Terminal()
    bar, trainer, clock = _bar(tmp_path, term, every=1.0, progress_bar_callback=None)
    trainer.progress_bar_callback = bar
    bar.on_train_start(trainer, None)
    draws = []
    postfix = bar.train_progress_bar.set_postfix
    bar.train_progress_bar.set_postfix = lambda *a, **k: draws.append(clock.now) or postfix(*a, **k)
    tick = ticker(trainer, "evaluating")
    for k in range(1, 17):                                  # ticks every 0.125 s for 2 s
        clock.now = 1000 + k * 0.125
        tick()
    assert draws == [1000.125, 1000.625, 1001.0, 1001.5, 1002.0]  # 0.5 s apart, and with each line (1 s)
    logged = (tmp_path / "train.log").read_text().splitlines()
    assert _kinds(logged) == ["train 0s", "evaluating 1s", "evaluating 2s"]
    assert "evaluating 1s" not in term.getvalue()           # periodic lines: in train.log, the bar shows them
    bar.on_train_end(trainer, None)                         # closes the bar (tqdm would place the next one below)


def test_navigation_lines_show_success_and_spl(tmp_path):
    out = io.StringIO()
    bar, trainer, clock = _bar(tmp_path, out, family="navigation")
    bar.on_train_start(trainer, None)
    trainer.logger.log_metrics({"eval/test/success": 0.25, "eval/test/spl": 0.125, "eval/val/success": 0.5}, 64)
    clock.now += 10
    trainer.datamodule.env_steps = 64
    trainer.logger.log_metrics({"charts/env_steps": 64.0, "charts/episode_return": -1.5, "charts/episode_success": 0.5}, 64)
    line = out.getvalue().splitlines()[-1]
    assert line.startswith("eval 10s | step 64/4096 (1.6%) | 6.4 SPS")
    assert "| return -1.50 | success 0.50 | test success 0.25 | test SPL 0.12 | loss" in line


def test_the_terminal_bar_covers_the_run_from_a_resumed_step(tmp_path):
    """A run resumed at env step 1000 of 4000: one bar over the run's progress (here env steps) that
    starts at 1000 (not 0), periodic lines only in train.log, an evaluation's line above the bar,
    and the ETA counting down through the evaluation."""
    term = Terminal()
    bar, trainer, clock = _bar(tmp_path, term, steps=1000, total=4000)
    bar.on_train_start(trainer, None)
    tqdm_bar = bar.train_progress_bar
    assert (tqdm_bar.initial, tqdm_bar.n, tqdm_bar.total) == (1000, 1000, 4000)
    bar.on_train_epoch_start(trainer, None)  # a new update does not restart the bar
    clock.now += 100
    _update(trainer, 2000, 3.0)
    assert tqdm_bar.n == 2000 and bar.train_progress_bar is tqdm_bar
    assert "progress  50%" in term.getvalue() and "step=2000/4000, SPS=10.0, ETA=3m20s, return=3.00" in term.getvalue()
    clock.now += 100  # an evaluation of 100 s
    trainer.logger.log_metrics({"eval/test_levels/episode_return": 2.0}, 2000)
    _update(trainer, 2000, 3.0)
    logged = (tmp_path / "train.log").read_text().splitlines()
    assert [line.split(" |")[:2] for line in logged] == [["train 0s", " step 1000/4000 (25.0%)"],
                                                        ["train 1m40s", " step 2000/4000 (50.0%)"],
                                                        ["eval 3m20s", " step 2000/4000 (50.0%)"]]
    assert "train 0s" not in term.getvalue() and logged[2] + "\n" in term.getvalue()
    assert term.getvalue().endswith("SPS=5.0, ETA=1m40s, return=3.00, test return=2.00")  # the bar, redrawn


def test_only_rank_zero_draws(tmp_path):
    out = io.StringIO()
    bar, trainer, clock = _bar(tmp_path, out, zero=False)
    assert bar.is_disabled and trainer.logger.listeners == []
    bar.on_train_start(trainer, None)
    clock.now += 120
    bar.on_train_batch_end(trainer, None, None, None, 0)
    _update(trainer, 1024, 1.0)
    bar.on_train_end(trainer, None)
    assert out.getvalue() == "" and not (tmp_path / "train.log").exists()


def test_durations_and_the_log_every_s_check():
    assert [duration(s) for s in (None, 0, 59.4, 61, 3600 * 3 + 300, 86400 * 2 + 3600 * 4)] == \
        ["-", "0s", "59s", "1m01s", "3h05m", "2d04h"]
    for bad in ("0", "-1"):
        with pytest.raises(ConfigError, match=rf"^trainer.log_every_s={bad}.0 must be > 0$"):
            load_config(CONFIG, [f"trainer.log_every_s={bad}"])


def test_a3c_progress_counts_env_steps_when_lightning_sees_no_length(tmp_path):
    """A3C's report stream has no length (num_training_batches is inf): the percentage is env
    steps / total, and the ETA follows it (elapsed x left / done)."""
    out = io.StringIO()
    bar, trainer, clock = _bar(tmp_path, out, total=1000, every=60.0, max_epochs=10,
                               num_training_batches=float("inf"), current_epoch=0)
    bar.on_train_start(trainer, None)
    for i, steps in enumerate((100, 250, 400)):
        clock.now += 60
        trainer.datamodule.env_steps = steps
        bar.on_train_batch_end(trainer, None, None, None, i)
    lines = out.getvalue().splitlines()
    shown = [re.search(r"\| step (\d+)/1000 \((\S+)%\) \| (\S+) SPS \| ETA (\S+) ", line).groups() for line in lines]
    assert shown == [("0", "0.0", "-", "-"), ("100", "10.0", "1.7", "9m00s"), ("250", "25.0", "2.1", "6m00s"),
                     ("400", "40.0", "2.2", "4m30s")]


def test_the_bar_and_the_lines_show_one_progress_figure(tmp_path):
    """PPO: the last update's rollout has collected all 300 env steps, but 1 of its 4 minibatches
    is done: the bar stands at 5/8 of the run, as the lines do, with the env steps beside it."""
    term = Terminal()
    bar, trainer, clock = _bar(tmp_path, term, total=300, max_epochs=2, num_training_batches=4, current_epoch=1)
    bar.on_train_start(trainer, None)
    bar.on_train_epoch_start(trainer, None)
    trainer.datamodule.env_steps = 300
    clock.now += 100
    bar.on_train_batch_end(trainer, None, None, None, 0)
    assert bar.train_progress_bar.n == round(300 * 5 / 8)
    assert "progress  63%" in term.getvalue() and "step=300/300" in term.getvalue()  # 188 of 300
    assert bar.line("train", 300, clock.now).startswith("train 1m40s | step 300/300 (62.5%) | ")


def test_one_stop_hook_stops_the_rollout_an_evaluation_and_a_recording_with_nothing_half_done():
    """RunHooks is the one stop path: the same hooks, stopping after a few env steps, end a PPO
    rollout (Lightning's SIGTERMException; no env step counted), an evaluation and a recording
    (EvaluationStopped; nothing returned), each after ticking the steps it took. The worker pool's
    wait asks the same hooks (tests/algos/test_a3c_processes.py)."""
    cfg = load_config("multiscene_dynamic.yaml", ["env.num_envs=4", "algo.num_steps=8", "algo.num_minibatches=1",
                                                  "trainer.torch_threads=1"])
    module = build_module(cfg)

    def stopping_after(steps: int):
        ticks = []
        return ticks, RunHooks(tick=lambda detail=None: ticks.append(detail), stopping=lambda: len(ticks) > steps)

    dm = module.make_datamodule()
    dm.setup("fit")
    try:
        ticks, hooks = stopping_after(3)
        with pytest.raises(SIGTERMException):
            dm.collect(hooks)
        assert len(ticks) == 4 and dm.env_steps == 0
    finally:
        dm.teardown()
    ticks, hooks = stopping_after(5)
    with pytest.raises(EvaluationStopped):
        split_episodes(module.agent, cfg, "test", 4, 2, cfg.eval.max_steps, hooks=hooks.labelled("test"))
    assert len(ticks) == 6 and ticks[0] == "test 0/4 episodes"
    ticks, hooks = stopping_after(2)
    with pytest.raises(EvaluationStopped):
        list(record_episodes(module.agent, cfg, "train", 2, 0, 32, hooks=hooks.labelled("video train")))
    assert len(ticks) == 3 and ticks[0] == "video train 0/2 episodes"
