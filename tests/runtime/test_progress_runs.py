"""Real runs' progress (src/runtime/progress.py): stdout off a terminal (redirected to a file) equals
the train.log artifact and a resume starts at its step; a line in every phase of a PPO run; a tiny
A3C run's train lines."""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import mlflow

from src.precision import cpu_native_bf16
from src.train import main
from tiny import CONFIG, STEPS_PER_UPDATE, tiny_overrides

ROOT = Path(__file__).resolve().parents[2]
LINE = re.compile(r"(train|rollout|evaluating|eval|done) \S+ \| "
                  r"(?:(?:video )?\S+ \d+/\d+ episodes \| |frame figures \d+/\d+ episodes \| )?step \d+/\d+ \(\d+\.\d%\) \| \S+ SPS \| ETA \S+ \| return \S+ \| "
                  r"test return \S+ \| loss policy \S+ value \S+ entropy \S+")


def _kinds(lines) -> list:
    return [line.split(" |")[0] for line in lines]


def _artifact(client, run_id: str, path: str, folder: Path) -> str:
    return Path(client.download_artifacts(run_id, path, str(folder))).read_text()


NOISE = ("Gym has been unmaintained", "GPU available", "TPU available", "Tip:", "LeafSpec", "weights_only",
         "Trainer.fit", "Creating initial MLflow", "Updating database tables", "not found. Creating it")


def test_run_log_off_a_terminal_equals_train_log_and_a_resume_starts_at_its_step(tmp_path, mlflow_uri, capsys):
    """`python -m src.train ... > run.log`: plain lines only, the same text as the run's train.log
    artifact; `--resume` then starts its lines at the checkpoint's env step and appends to it. The
    terminal holds none of the known third-party lines (src/runtime/quiet.py: Procgen imports gym,
    a checkpoint is read back at the end), stderr nothing but the bf16 note where it applies; the run is named after game,
    critic, seed and start time, and its experiment has the headline runs view."""
    overrides = tiny_overrides(tmp_path, mlflow_uri, 2, "trainer.progress_bar=true", "trainer.log_every_s=3600", "eval.every_n_updates=1",
                               "eval.num_episodes=4", "eval.num_envs=4", "eval.max_steps=64")
    with open(tmp_path / "run.log", "w") as stdout:
        proc = subprocess.run([sys.executable, "-m", "src.train", "--config", CONFIG, *overrides], cwd=ROOT,
                              stdout=stdout, stderr=subprocess.PIPE, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr[-3000:]
    text = (tmp_path / "run.log").read_text()
    lines = text.splitlines()
    # stderr holds nothing, or on a CPU with native bf16 the one line of what bf16 would give (src/run/bf16_note.py)
    note = r"precision 32-true: bf16-mixed would be \S+x as fast here \((amx|avx512)_bf16; .*\n" if cpu_native_bf16() else ""
    assert not [n for n in NOISE if n in proc.stderr + text] and re.fullmatch(note, proc.stderr), proc.stderr
    assert "\r" not in text and "\x1b" not in text
    assert [line.split(" ")[0] for line in lines] == ["train", "eval", "eval", "run"], lines
    assert all(LINE.fullmatch(line) for line in lines[:-1]), lines
    assert " | step 256/256 (100.0%) | " in lines[2] and lines[3].startswith("run ") and "finished after 256" in lines[3]

    client = mlflow.MlflowClient(mlflow_uri)
    (run,) = client.search_runs([client.get_experiment_by_name("bossfight").experiment_id])
    assert _artifact(client, run.info.run_id, "train.log", tmp_path / "a") == text
    assert re.fullmatch(r"bossfight_dynamic_s0_\d{4}-\d{6}", run.info.run_name), run.info.run_name
    view = json.loads(client.get_experiment(run.info.experiment_id).tags["mlflow.sharedViewState.headline"])
    assert "tags.`variant`" in view["selectedColumns"] and "metrics.`eval/test_levels/episode_return`" in \
        view["selectedColumns"] and view["groupBy"]["groupByKeys"] == [{"mode": "tag", "groupByData": "variant"}]

    last = Path(run.data.tags["checkpoint_dir"]) / "last.ckpt"
    capsys.readouterr()
    assert main(["--resume", str(last), f"trainer.total_steps={3 * STEPS_PER_UPDATE}"]) == 0
    resumed = capsys.readouterr().out
    assert resumed.splitlines()[0].startswith("train 0s | step 256/384 (66.7%) | - SPS")
    assert _artifact(client, run.info.run_id, "train.log", tmp_path / "b") == text + resumed



def test_a_real_run_writes_lines_in_its_rollouts_and_evaluations(tmp_path, mlflow_uri, capsys):
    """A real two-update run with trainer.log_every_s=1e-6: every tick and hook writes a line, so
    the lines show each phase in turn (rollout, minibatches, evaluation) as Lightning runs them, and
    the percentage follows the updates: the last update's rollout reads 50%, its two minibatches
    75% and 100%; no line claims `ETA 0s` but the last; the final evaluation's ETA is unknown."""
    overrides = tiny_overrides(tmp_path, mlflow_uri, 2, "trainer.progress_bar=true", "trainer.log_every_s=1e-6",
                               "eval.every_n_updates=1", "eval.num_episodes=4", "eval.num_envs=4", "eval.max_steps=8")
    assert main(["--config", CONFIG, *overrides]) == 0
    lines = capsys.readouterr().out.splitlines()
    kinds = [line.split(" ")[0] for line in lines]
    runs = [kind for i, kind in enumerate(kinds) if i == 0 or kinds[i - 1] != kind]
    assert runs == ["train", "rollout", "train", "evaluating", "eval", "rollout", "train", "evaluating", "eval", "run"], lines
    # a line per env step: 32 per rollout, at most eval.max_steps per split and evaluation, and after
    # the final one the recording's, at most eval.max_steps per split (videos) and once (frame figures)
    assert kinds.count("rollout") == 2 * 32 and kinds.count("evaluating") <= 2 * 2 * 8 + 2 * 8 + 8
    assert any(" | video test 0/2 episodes | " in line for line in lines)  # no bossfight episode ends in 8 steps
    assert any(" | frame figures 0/6 episodes | " in line for line in lines)  # episodes on distinct levels
    assert all(LINE.fullmatch(line) for line in lines[:-1]), lines
    first, second = kinds.index("rollout"), kinds.index("rollout", kinds.index("eval"))
    shown = [re.search(r"\| step (\d+)/256 \((\S+)%\) \| \S+ SPS \| ETA (\S+) ", line).groups() for line in lines[:-1]]
    assert {s[:2] for s in shown[first:first + 32]} == {("0", "0.0")}
    assert {s[:2] for s in shown[second:second + 32]} == {("128", "50.0")}
    assert [s[:2] for s, kind in zip(shown[second + 32:], kinds[second + 32:]) if kind == "train"] == \
        [("256", "75.0"), ("256", "100.0"), ("256", "100.0")]  # two minibatches, then the update's metrics
    assert [s[2] for s in shown].count("0s") == 1 and shown[-1][2] == "0s"
    assert {s for s, kind in zip(shown[second:], kinds[second:]) if kind == "evaluating"} == {("256", "100.0", "-")}


def test_a_tiny_a3c_run_writes_its_train_lines(tmp_path, mlflow_uri, capsys):
    """Two real A3C workers, the bar on with a line at every report: train lines with the env
    steps growing to the budget, and the run's last line."""
    from nav_tiny import tiny_overrides as nav_overrides, write_tiny_data_dir

    write_tiny_data_dir(tmp_path / "scenes")
    assert main(["--config", "navigation_dynamic_a3c.yaml", *nav_overrides(tmp_path / "scenes"), "algo.num_workers=2",
                 "algo.num_steps=5", "trainer.total_steps=40", "model.hidden_size=16", "eval.every_n_updates=0",
                 "trainer.progress_bar=true", "trainer.log_every_s=1e-6", "trainer.torch_threads=1",
                 "diagnostics.figures_every_n_updates=0", f"logger.tracking_uri={mlflow_uri}",
                 f"output_dir={tmp_path}/out"]) == 0
    lines = capsys.readouterr().out.splitlines()
    train = [line for line in lines if line.startswith("train ")]
    steps = [int(re.search(r"\| step (\d+)/40 ", line).group(1)) for line in train]
    assert len(train) >= 4 and steps == sorted(steps) and steps[-1] >= 40
    pct = [float(re.search(r"\((\S+)%\)", line).group(1)) for line in train]
    assert pct[-1] == 100.0 and all(p == min(100.0, round(100 * s / 40, 1)) for p, s in zip(pct, steps))
    assert lines[-1].startswith("run ") and "finished" in lines[-1]
