"""docs/metrics.md lists exactly the metrics the runs log: no logged metric is missing from the
page, and no metric on the page is one that no run logs.

Real tiny runs through `src.train.train` (the Lightning trainer, MLflow on sqlite in a tmp dir),
one store for all of them: every env family and algorithm, with each of the three critics, the
diagnostics (KL, advantage variance, clusters, true values, the balance loss), evaluations with a
video, and SAVN's model selection (`src.evaluate.select_best`). The page's names are read from its
tables: the first backticked token of every row of a table whose header's first cell is `metric`;
its placeholders (`<split>`, `<i>`, ...) from the table whose header's first cell is `placeholder`,
whose second cell lists the values as backticked tokens (`""` is the empty string; digits only,
as in `0`, `1`, …: any integer).

Two kinds of metric are checked against the code that produces them instead, each for the reason
given where it is listed: MLflow's `system/*` metrics (sampled by a background thread) and the four
metrics only a multi-rank DDP run logs.
"""
from __future__ import annotations

import itertools
import re
import sqlite3
from pathlib import Path

import pytest

from nav_tiny import tiny_overrides as nav_scene_overrides, write_tiny_data_dir
from src.config import load_config
from tiny import db_path, fresh_store

ROOT = Path(__file__).resolve().parent.parent
PAGE = ROOT / "docs" / "metrics.md"

# Logged only by a run of two or more DDP ranks (trainer.devices x trainer.num_nodes > 1): a
# second process group, tens of seconds of start-up on this suite's 2 cores. Checked here against
# the source file that logs each name; tests/runtime/test_distributed.py runs a real two-rank run
# and checks their values.
DDP_ONLY = {"charts/env_steps_all_workers": "src/algos/base.py",
            "charts/episodes_rank_min": "src/runtime/distributed.py",
            "charts/episodes_rank_max": "src/runtime/distributed.py",
            "ddp/param_max_abs_diff": "src/runtime/distributed.py"}


# ---- the page ------------------------------------------------------------------------------
def _cells(line: str) -> list:
    return [c.strip() for c in re.split(r"(?<!\\)\|", line.strip())[1:-1]]


def page_tables(text: str) -> tuple[dict, list]:
    """(placeholder -> tuple of values, or None for "any integer"; the metric rows' names in page order)."""
    placeholders, names, kind, previous = {}, [], None, ""
    for line in text.splitlines():
        if not line.startswith("|"):
            kind, previous = None, line
            continue
        cells = _cells(line)
        if not previous.startswith("|"):  # a table's header
            kind = cells[0] if cells[0] in ("metric", "placeholder") else None
        elif kind and not set(line) <= set("|-: "):
            first = re.search(r"`([^`]+)`", cells[0])
            assert first, f"a {kind} row without a backticked name: {line}"
            if kind == "metric":
                names.append(first.group(1))
            else:
                values = re.findall(r"`([^`]+)`", cells[1])
                values = ["" if v == '""' else v for v in values]
                placeholders[first.group(1)] = None if all(v.isdigit() for v in values) else tuple(values)
        previous = line
    return placeholders, names


def pattern_regex(name: str, placeholders: dict, fixed: dict | None = None) -> str:
    """The full-match regex of a page name; `fixed` pins some placeholders to one value."""
    out = []
    for part in re.split(r"(<[A-Za-z0-9_]+>)", name):
        if part.startswith("<"):
            assert part in placeholders, f"{name}: the placeholder {part} is not in the page's placeholder table"
            values = placeholders[part]
            if fixed and part in fixed:
                out.append(re.escape(fixed[part]))
            elif values is None:
                out.append(r"\d+")
            else:
                out.append("(?:" + "|".join(re.escape(v) for v in values) + ")")
        else:
            out.append(re.escape(part))
    return "".join(out)


def expansions(name: str, placeholders: dict) -> list:
    """(label, regex) for each concrete name a page row stands for; integer placeholders stay open
    (at least one index is logged), every listed value of the others must be."""
    listed = [p for p in dict.fromkeys(re.findall(r"<[A-Za-z0-9_]+>", name)) if placeholders.get(p) is not None]
    out = []
    for combo in itertools.product(*(placeholders[p] for p in listed)):
        fixed = dict(zip(listed, combo))
        label = name
        for p, v in fixed.items():
            label = label.replace(p, v)
        out.append((label, pattern_regex(name, placeholders, fixed)))
    return out


@pytest.fixture(scope="module")
def page():
    placeholders, names = page_tables(PAGE.read_text())
    return placeholders, names


# ---- the runs -------------------------------------------------------------------------------
COMMON = ["trainer.progress_bar=false", "trainer.torch_threads=1", "logger.system_metrics_every_s=0"]
PPO_TINY = ["env.num_envs=4", "algo.num_minibatches=2", "algo.update_epochs=1", "diagnostics.kl_envs=2",
            "diagnostics.figures_every_n_updates=0", "trainer.checkpoint_every_n_updates=1000"]
NAV_TINY = ["model.hidden_size=16", "diagnostics.kl_envs=1", "diagnostics.figures_every_n_updates=0",
            "eval.video_episodes=0", "diagnostics.frame_figures=false"]


def _runs(tmp: Path, uri: str) -> list:
    """(name, config, overrides) of every run; `select_best` follows the navigation A2C run."""
    data = tmp / "scenes"
    write_tiny_data_dir(data)
    nav = nav_scene_overrides(data)
    return [
        # Procgen PPO, dynamic critic: KL, advantage variance, clusters, the balance loss; 1 update,
        # no evaluation. MLflow's system metrics on, sampled every second
        # (see test_the_system_metrics_are_those_mlflows_monitor_logs).
        ("procgen_ppo_dynamic", "bossfight_dynamic.yaml",
         [*PPO_TINY, "algo.num_steps=32", "trainer.total_steps=128", "model.hidden_size=32",
          "eval.every_n_updates=0", "algo.balance_coef=0.01", "logger.system_metrics_every_s=1"]),
        # Multi-scene PPO, dynamic critic, with true values (variance/*) at the last update, one
        # evaluation (train and test levels) and one video per split.
        ("multiscene_ppo_dynamic", "multiscene_dynamic.yaml",
         [*PPO_TINY, "algo.num_steps=16", "trainer.total_steps=128", "eval.every_n_updates=1",
          "eval.num_episodes=4", "eval.num_envs=4", "eval.video_episodes=1", "diagnostics.frame_figures=false",
          "diagnostics.true_values_every_n_updates=0", "diagnostics.true_values_final_states=4",
          "diagnostics.true_values_rollouts=2"]),
        # Multi-scene A2C with the control critic.
        ("multiscene_a2c_control", "multiscene_control.yaml",
         ["algo.name=a2c", "env.num_envs=4", "algo.num_steps=16", "algo.num_minibatches=1", "algo.update_epochs=1",
          "trainer.total_steps=64", "eval.every_n_updates=0", "diagnostics.true_values=false",
          "trainer.checkpoint_every_n_updates=1000"]),
        # Navigation A2C, dynamic critic: evaluations on val and test (with the _L5 bucket), a
        # checkpoint per update for SAVN's model selection.
        ("navigation_a2c_dynamic", "navigation_a2c.yaml",
         [*nav, *NAV_TINY, "algo.num_workers=2", "algo.num_steps=8", "trainer.total_steps=32", "model.num_basis=2",
          "eval.every_n_updates=1", "eval.num_episodes=4", "eval.num_envs=2", "env.navigation.eval_episodes_per_room=4",
          "trainer.checkpoint_every_n_updates=1"]),
        # Navigation A3C (one worker process), baseline critic, no evaluation.
        ("navigation_a3c_baseline", "navigation_a3c.yaml",
         [*nav, *NAV_TINY, "algo.num_workers=1", "algo.num_steps=10", "trainer.total_steps=10",
          "eval.every_n_updates=0", "trainer.checkpoint_every_n_updates=1000"]),
        # Navigation SAVN (one worker process): one 10-step episode with inner steps every 3 steps.
        ("navigation_savn_baseline", "navigation_savn.yaml",
         [*nav, *NAV_TINY, "env.navigation.train_max_steps=10", "algo.num_steps=10", "algo.num_workers=1",
          "algo.update_steps=0", "algo.savn.adapt_every=3", "trainer.total_steps=10", "eval.every_n_updates=0",
          "trainer.checkpoint_every_n_updates=1000"]),
    ]


@pytest.fixture(scope="module")
def logged(tmp_path_factory) -> dict:
    """metric key -> the names of the runs that logged it, from the sqlite store."""
    import src.evaluate as evaluate
    from src.train import train

    tmp = tmp_path_factory.mktemp("docs_metrics")
    uri = fresh_store(tmp / "store")
    runs = {}
    for name, config, overrides in _runs(tmp, uri):
        result = train(load_config(config, [*COMMON, *overrides, f"logger.tracking_uri={uri}",
                                             f"output_dir={tmp}/out", f"logger.run_name={name}"]))
        runs[result["run_id"]] = name
        if name == "navigation_a2c_dynamic":  # select/val/*, best/val/*, best/test/* into this run
            evaluate.select_best(result["checkpoint_dir"], 4, 2, 1000, uri=uri)
    with sqlite3.connect(db_path(uri)) as con:
        status = dict(con.execute("SELECT run_uuid, status FROM runs"))
        rows = con.execute("SELECT DISTINCT key, run_uuid FROM metrics").fetchall()
    assert {runs[r]: s for r, s in status.items()} == {n: "FINISHED" for n in runs.values()}
    out: dict = {}
    for key, run in rows:
        out.setdefault(key, set()).add(runs[run])
    return out


# ---- the checks -----------------------------------------------------------------------------
def test_the_page_parses_into_metric_rows_and_placeholders(page):
    placeholders, names = page
    assert {"<i>", "<split>", "<nav_split>", "<L5>", "<ci>", "<gpu>"} <= set(placeholders)
    assert placeholders["<split>"] == ("train", "test") and placeholders["<nav_split>"] == ("val", "test")
    assert placeholders["<i>"] is None and placeholders["<L5>"] == ("", "_L5")
    duplicated = sorted({n for n in names if names.count(n) > 1})
    assert not duplicated, f"listed twice on docs/metrics.md: {duplicated}"
    for name in names:
        pattern_regex(name, placeholders)  # every placeholder is defined
    assert len(names) > 60 and all("/" in n for n in names), names


def test_every_logged_metric_is_on_the_page(page, logged):
    placeholders, names = page
    regexes = [re.compile(pattern_regex(n, placeholders)) for n in names]
    missing = sorted(f"{key} (logged by {', '.join(sorted(logged[key]))})" for key in logged
                     if not any(r.fullmatch(key) for r in regexes))
    assert not missing, "logged but not on docs/metrics.md: " + "; ".join(missing)


def test_every_metric_on_the_page_is_logged_by_some_run(page, logged):
    placeholders, names = page
    unchecked = [n for n in names if n.startswith("system/") or n in DDP_ONLY]  # the tests below
    never = [label for n in names if n not in unchecked for label, regex in expansions(n, placeholders)
             if not any(re.fullmatch(regex, key) for key in logged)]
    assert not never, "on docs/metrics.md but logged by no run: " + ", ".join(never)


def test_the_ddp_only_metrics_are_logged_by_the_code_the_page_names(page):
    """Checked against the code (a DDP run is too slow for this test; see DDP_ONLY)."""
    _, names = page
    assert set(DDP_ONLY) <= set(names), sorted(set(DDP_ONLY) - set(names))
    absent = [f"{k} in {f}" for k, f in DDP_ONLY.items() if f'"{k}"' not in (ROOT / f).read_text()]
    assert not absent, f"no longer logged where DDP_ONLY says: {absent}"


def mlflow_system_metrics() -> set:
    """The `system/*` names MLflow's monitor logs, with `<gpu>` for a GPU index.

    They are sampled by a background thread every logger.system_metrics_every_s seconds, so a tiny
    run may log some, all or none of them, and a CPU machine never logs the GPU ones. So: the CPU,
    disk and network names from MLflow's own monitors, sampled here once; the GPU names (NVIDIA's
    and AMD's monitors, which need a GPU to start) from those monitors' source."""
    import mlflow.system_metrics.metrics as metrics_pkg
    from mlflow.system_metrics.metrics.cpu_monitor import CPUMonitor
    from mlflow.system_metrics.metrics.disk_monitor import DiskMonitor
    from mlflow.system_metrics.metrics.network_monitor import NetworkMonitor

    names = set()
    for monitor in (CPUMonitor(), DiskMonitor(), NetworkMonitor()):
        monitor.collect_metrics()
        names |= {f"system/{k}" for k in monitor.aggregate_metrics()}
    folder = Path(metrics_pkg.__file__).parent
    for source in ("gpu_monitor.py", "rocm_monitor.py"):
        text = "\n".join(line for line in (folder / source).read_text().splitlines()
                         if not line.lstrip().startswith("#"))
        names |= {f"system/gpu_<gpu>_{k}" for k in re.findall(r'f"gpu_\{i\}_(\w+)"', text)}
    return names


def test_the_system_metrics_are_those_mlflows_monitor_logs(page, logged):
    """The page's system/* rows are exactly the names MLflow's monitor produces (the CPU ones
    sampled, the GPU ones read from MLflow's source), and every system/* name a run logged
    (the procgen run samples every second) is on the page."""
    placeholders, names = page
    listed = {n for n in names if n.startswith("system/")}
    expected = mlflow_system_metrics()
    assert listed == expected, (f"system/* on the page but not MLflow's: {sorted(listed - expected)}; "
                                f"MLflow's but not on the page: {sorted(expected - listed)}")
    sampled = {k for k in logged if k.startswith("system/")}
    assert sampled, "the procgen run (system metrics every second, for several seconds) logged no system/* metric"
    regexes = [re.compile(pattern_regex(n, placeholders)) for n in listed]
    stray = sorted(k for k in sampled if not any(r.fullmatch(k) for r in regexes))
    assert not stray, f"system metrics logged but not on the page: {stray}"
