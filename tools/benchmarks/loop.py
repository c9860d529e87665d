"""The training-loop benchmark behind `tools/benchmark.py --config`: time the real Trainer loop.

Each variant runs in its own subprocess (`python tools/benchmarks/loop.py --worker ...`), which
writes one JSON record; the parent collects them, computes the overheads and the targets.
"""
from __future__ import annotations

import json
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from src.cli import ArgumentParser

ROOT = Path(__file__).resolve().parents[2]  # tools/<package>/this file

# The targets for the full loop (64 envs x 256 steps, 3 epochs, 8 minibatches).
LOOP_TARGETS = {
    "cpu": {"feedforward_bf16_sps_min": 200.0, "feedforward_fp32_sps_min": 140.0, "lstm_bf16_sps_min": 150.0},
    "gpu": {"feedforward_sps_min": 15_000.0, "lstm_sps_min": 8_000.0},
    "dynamic_overhead_max": 0.03,
    "non_network_fraction_max": 0.10,
}
REFERENCE_SHAPE = {"num_envs": 64, "num_steps": 256, "update_epochs": 3, "num_minibatches": 8}
PARTS = ("env", "inference", "update", "other")


def make_timer():
    import lightning as L  # lazy: in the worker process only; the parent launches and times workers

    class LoopTimer(L.Callback):
        """Wall time of each update (epoch start to the next epoch start, or to the end of
        training), split into env stepping, inference, the update's minibatch steps and the rest."""

        def __init__(self):
            self.updates: list = []
            self._start = None
            self._batch_start = 0.0
            self._update = 0.0

        def setup(self, trainer, pl_module, stage) -> None:
            # First in line, so that the last update is closed before the other callbacks'
            # on_train_end (final figures and tables), which are not part of an iteration.
            trainer.callbacks.remove(self)
            trainer.callbacks.insert(0, self)

        def on_train_epoch_start(self, trainer, pl_module) -> None:
            now = time.perf_counter()
            if self._start is not None:
                self._close(trainer, now)
            self._start, self._update = now, 0.0

        def on_train_batch_start(self, trainer, pl_module, batch, batch_idx) -> None:
            self._batch_start = time.perf_counter()

        def on_train_batch_end(self, trainer, pl_module, outputs, batch, batch_idx) -> None:
            self._update += time.perf_counter() - self._batch_start

        def on_train_end(self, trainer, pl_module) -> None:
            self._close(trainer, time.perf_counter())

        def _close(self, trainer, now: float) -> None:
            rollout = trainer.lightning_module.rollout
            wall = now - self._start
            self.updates.append({"wall": wall, "env": rollout.env_seconds,
                                 "inference": rollout.seconds - rollout.env_seconds,
                                 "update": self._update, "other": wall - rollout.seconds - self._update,
                                 "env_steps": rollout.num_transitions})

    return LoopTimer()


def worker(config: str, variant: str, overrides: list, updates: int, out: Path) -> None:
    # lazy: in the worker process only (as make_timer)
    import torch

    from src.config import load_config
    from src.config.schema import rollout_envs
    from src.train import train

    with tempfile.TemporaryDirectory(prefix="dve-bench-") as tmp:
        probe = load_config(config, overrides)
        steps = updates * rollout_envs(probe) * probe.algo.num_steps
        cfg = load_config(config, [*overrides, f"model.critic={variant}", f"trainer.total_steps={steps}",
                                   "eval.every_n_updates=0", "trainer.progress_bar=false",
                                   f"trainer.checkpoint_every_n_updates={updates + 1}",
                                   f"logger.tracking_uri=sqlite:///{tmp}/mlflow.db", f"output_dir={tmp}/out"])
        timer = make_timer()
        cuda = cfg.trainer.accelerator in ("gpu", "cuda") or (cfg.trainer.accelerator == "auto"
                                                               and torch.cuda.is_available())
        start = time.perf_counter()
        train(cfg, callbacks=[timer])
        record = {"variant": variant, "total_seconds": time.perf_counter() - start, "updates": timer.updates,
                  "peak_rss_mib": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                  "torch_threads": torch.get_num_threads(), "recurrent": bool(cfg.model.recurrent),
                  "precision": cfg.trainer.precision, "channels_last": bool(cfg.trainer.channels_last),
                  "compile": bool(cfg.trainer.compile), "device": "cuda" if cuda else "cpu",
                  "num_envs": rollout_envs(cfg), "num_steps": cfg.algo.num_steps,
                  "update_epochs": cfg.algo.update_epochs, "num_minibatches": cfg.algo.num_minibatches}
        if cuda:
            record["peak_cuda_mib"] = torch.cuda.max_memory_allocated() / 2**20
            record["gpu"] = torch.cuda.get_device_name()
    out.write_text(json.dumps(record))


def summarize(record: dict) -> dict:
    """Mean over the timed updates (all but the warm-up) of each part, SPS and fractions."""
    timed = record["updates"][1:] or record["updates"]
    seconds = {k: sum(u[k] for u in timed) / len(timed) for k in ("wall", *PARTS)}
    steps = sum(u["env_steps"] for u in timed) / len(timed)
    out = {"sps": steps / seconds["wall"], "iteration_seconds": seconds["wall"], "timed_updates": len(timed),
           "fraction": {k: seconds[k] / seconds["wall"] for k in PARTS}}
    out["non_network_fraction"] = out["fraction"]["env"] + out["fraction"]["other"]
    return out


def check_targets(results: dict) -> dict:
    """The targets that apply to this run's settings, each {target, measured, met}."""
    checks = {}
    base = results["variants"].get("baseline")
    reference = base is not None and all(base["record"][k] == v for k, v in REFERENCE_SHAPE.items())
    if reference:  # the SPS targets are stated for the reference shape only
        r, s = base["record"], base["summary"]["sps"]
        kind = "lstm" if r["recurrent"] else "feedforward"
        if r["device"] == "cpu":
            prec = "bf16" if r["precision"] == "bf16-mixed" else "fp32" if r["precision"] == "32-true" else None
            key = f"{kind}_{prec}_sps_min"
            if key in LOOP_TARGETS["cpu"] and (prec == "fp32" or r["channels_last"]):
                checks[key] = {"target": LOOP_TARGETS["cpu"][key], "measured": s, "met": s >= LOOP_TARGETS["cpu"][key]}
        else:
            key = f"{kind}_sps_min"
            checks[f"gpu_{key}"] = {"target": LOOP_TARGETS["gpu"][key], "measured": s,
                                    "met": s >= LOOP_TARGETS["gpu"][key]}
    if "dynamic" in results.get("overhead", {}):
        o = results["overhead"]["dynamic"]
        checks["dynamic_overhead_max"] = {"target": LOOP_TARGETS["dynamic_overhead_max"], "measured": o,
                                          "met": o <= LOOP_TARGETS["dynamic_overhead_max"]}
    for name, v in results["variants"].items():
        f = v["summary"]["non_network_fraction"]
        checks[f"non_network_fraction_max/{name}"] = {"target": LOOP_TARGETS["non_network_fraction_max"],
                                                      "measured": f, "met": f <= LOOP_TARGETS["non_network_fraction_max"]}
    return checks


def run(config: str, overrides: list, variants: list, updates: int) -> dict:
    results = {"config": config, "overrides": overrides, "updates": updates, "variants": {}}
    with tempfile.TemporaryDirectory(prefix="dve-bench-") as tmp:
        for variant in variants:
            out = Path(tmp) / f"{variant}.json"
            cmd = [sys.executable, "-m", "tools.benchmarks.loop", "--worker", "--config", config, "--variant", variant,
                   "--updates", str(updates), "--record", str(out), *overrides]
            proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
            if proc.returncode != 0 or not out.is_file():
                tail = (proc.stderr.strip().splitlines() or ["no output"])[-1]
                raise RuntimeError(f"benchmark of variant {variant} failed (exit {proc.returncode}): {tail}")
            record = json.loads(out.read_text())
            results["variants"][variant] = {"record": record, "summary": summarize(record)}
            print(f"{variant}: {results['variants'][variant]['summary']['sps']:.1f} env steps/s", flush=True)
    base = results["variants"].get("baseline")
    if base is not None:
        results["overhead"] = {name: v["summary"]["iteration_seconds"] / base["summary"]["iteration_seconds"] - 1.0
                               for name, v in results["variants"].items() if name != "baseline"}
    results["targets"] = check_targets(results)
    return results


def table(results: dict) -> str:
    rows = ["| variant | env steps/s | iteration s | env | inference | update | other | outside network | peak MiB |",
            "|---|---|---|---|---|---|---|---|---|"]
    for name, v in results["variants"].items():
        s, r = v["summary"], v["record"]
        f = s["fraction"]
        peak = r.get("peak_cuda_mib", r["peak_rss_mib"])
        rows.append(f"| {name} | {s['sps']:.1f} | {s['iteration_seconds']:.1f} | {f['env']:.1%} | "
                    f"{f['inference']:.1%} | {f['update']:.1%} | {f['other']:.1%} | "
                    f"{s['non_network_fraction']:.1%} | {peak:.0f} |")
    rows.append("")
    for name, o in results.get("overhead", {}).items():
        rows.append(f"{name} overhead over baseline (iteration time): {o:+.1%}")
    for name, c in results["targets"].items():
        rows.append(f"target {name}: {c['target']:g}, measured {c['measured']:.3g}: {'met' if c['met'] else 'NOT met'}")
    return "\n".join(rows)


def main(argv=None) -> int:
    p = ArgumentParser(prog="python -m tools.benchmarks.loop",
                       description="one variant of the training-loop benchmark (internal)")
    p.add_argument("--worker", action="store_true", help="run one variant here (tools.benchmark starts these)")
    p.add_argument("--config", required=True, help="config to time")
    p.add_argument("--variant", required=True, help="critic: baseline, dynamic or control")
    p.add_argument("--updates", type=int, required=True, help="PPO iterations; the first is a warm-up")
    p.add_argument("--record", type=Path, required=True, help="JSON file the timings are written to")
    p.add_argument("overrides", nargs="*", help="key=value config overrides")
    args = p.parse_args(argv)
    worker(args.config, args.variant, args.overrides, args.updates, args.record)
    return 0


if __name__ == "__main__":
    sys.exit(main())
