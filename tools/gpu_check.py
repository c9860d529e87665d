"""The prepared GPU check: what the CPU suite cannot test, on the first machine with a CUDA device.

    python -m tools.gpu_check [--device cuda] [--out DIR] [--skip-benchmarks]
    python -m tools.gpu_check --device cpu        # a dry check of this script's own wiring

It runs, each on --device, each as a real `python -m src.train` process with its own MLflow store:
  1. the agent's forward on the device against the CPU's (the same weights and inputs): fp32 within
     FP32_TOL, and under bf16 autocast within BF16_TOL where the device has native bf16;
  2. a short CoinRun PPO run per critic (baseline, dynamic, control; trainer.precision auto, so bf16
     where native), and the same runs on the CPU;
  3. a multi-scene run with the Monte Carlo true values (diagnostics.true_values=true);
  4. a navigation A2C run on three generated kitchens (dropout on, the fixed val/test lists);
  5. unless --skip-benchmarks: tools/benchmark.py's training-loop benchmark of the feed-forward agent
     (coinrun_baseline, model.recurrent=false) and of the paper's LSTM + dynamic critic
     (coinrun_dynamic) on the device, printed beside the CPU figures in docs/speed/.
After each run: the MLflow run is FINISHED, every logged metric is finite, and the device run's
metrics are like the CPU run's: the policy entropy within ENTROPY_TOL nats, the mean KL between
successive policies below KL_MAX on both, the value loss within a factor VALUE_RATIO. (The runs
sample different actions on the two devices, so only statistics that a 2-update run cannot move
far are compared.) Prints one PASS/FAIL line per check and exits 1 on any failure, 2 on bad
arguments. It is sized to take well under 8 minutes on one GPU (not yet measured there).
"""
from __future__ import annotations

import json
import math
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import mlflow
import torch

from src.cli import ArgumentParser
from src.config import load_config
from src.models.build import build_agent
from tools.cli import one_line_errors

ROOT = Path(__file__).resolve().parent.parent
FP32_TOL, BF16_TOL = 1e-3, 5e-2        # max |device - cpu| of the values and logits (fp32; bf16 autocast)
ENTROPY_TOL, KL_MAX, VALUE_RATIO = 0.05, 0.05, 3.0
PPO = ["env.num_envs=16", "algo.num_steps=64", "algo.num_minibatches=2", "algo.update_epochs=2",
       "trainer.total_steps=2048", "eval.every_n_updates=1", "eval.num_episodes=8", "eval.num_envs=8",
       "eval.max_steps=2000", "trainer.checkpoint_every_n_updates=1"]
MULTISCENE = ["trainer.total_steps=2048", "eval.every_n_updates=1", "eval.num_episodes=16",
              "diagnostics.true_values=true", "diagnostics.true_values_states=16", "diagnostics.true_values_rollouts=2"]
NAVIGATION = ["env.navigation.room_types=[kitchen]", "env.navigation.train_scenes=1", "env.navigation.val_scenes=1",
              "env.navigation.test_scenes=1", "env.navigation.eval_episodes_per_room=20", "algo.num_workers=4",
              "algo.num_steps=20", "trainer.total_steps=240", "eval.every_n_updates=1", "eval.num_episodes=8",
              "eval.num_envs=4", "diagnostics.kl_envs=4"]
CPU_FIGURES = {"feed-forward": ROOT / "docs/speed/ff_fp32.json", "LSTM + dynamic": ROOT / "docs/speed/lstm_bf16.json"}


class Checks:
    def __init__(self):
        self.failed = []

    def __call__(self, ok: bool, what: str) -> bool:
        print(f"{'PASS' if ok else 'FAIL'} {what}", flush=True)
        if not ok:
            self.failed.append(what)
        return ok


def accelerator(device: str) -> str:
    return "gpu" if device.startswith("cuda") else "cpu"


def forward_parity(device: str, check: Checks) -> None:
    """The same agent and inputs on the CPU and on `device`."""
    torch.manual_seed(0)
    cfg = load_config("coinrun_dynamic.yaml", ["trainer.precision=32-true"])
    cpu = build_agent(cfg).eval()
    dev = build_agent(cfg).eval()
    dev.load_state_dict(cpu.state_dict())
    dev.to(device)
    g = torch.Generator().manual_seed(1)
    T, B = 4, 8
    inputs = (torch.randint(0, 256, (T, B, 64, 64, 3), dtype=torch.uint8, generator=g),
              torch.randint(0, 15, (T, B), generator=g), torch.rand(T, B, generator=g), torch.rand(T, B, generator=g) < 0.2)
    with torch.no_grad():
        ref = cpu(*inputs, cpu.initial_state(B))
        on = lambda x: x.to(device)  # noqa: E731
        modes = [("fp32", False, FP32_TOL)]
        if device == "cpu" or torch.cuda.is_bf16_supported(including_emulation=False):
            modes.append(("bf16 autocast", True, BF16_TOL))
        for name, bf16, tol in modes:
            with torch.autocast(torch.device(device).type, dtype=torch.bfloat16, enabled=bf16):
                out = dev(*map(on, inputs), dev.initial_state(B, device))
            err = max(float((out[k].float().cpu() - ref[k]).abs().max()) for k in ("value", "logits", "alpha"))
            check(err <= tol, f"forward on {device} ({name}) against the CPU: max |difference| {err:.2e} <= {tol:g}")


def train_run(config: str, overrides: list, device: str, tmp: Path, name: str) -> dict:
    """A real `python -m src.train` run; returns its MLflow run (status, metrics) and wall time."""
    uri = f"sqlite:///{tmp}/{name}.db"
    cmd = [sys.executable, "-m", "src.train", "--config", config, *overrides, f"trainer.accelerator={accelerator(device)}",
           "trainer.progress_bar=false", f"logger.tracking_uri={uri}", f"output_dir={tmp}/{name}"]
    start = time.perf_counter()
    proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
    seconds = time.perf_counter() - start
    client = mlflow.MlflowClient(uri)
    runs = [r for e in client.search_experiments() for r in client.search_runs([e.experiment_id])]
    tail = (proc.stderr.strip().splitlines() or [""])[-1]
    if proc.returncode != 0 or len(runs) != 1:
        return {"status": f"exit {proc.returncode}: {tail}", "metrics": {}, "seconds": seconds}
    return {"status": runs[0].info.status, "metrics": runs[0].data.metrics, "seconds": seconds}


def check_run(run: dict, what: str, check: Checks, required=()) -> bool:
    ok = check(run["status"] == "FINISHED", f"{what}: FINISHED ({run['status']}, {run['seconds']:.0f} s)")
    bad = [k for k, v in run["metrics"].items() if not math.isfinite(v)]
    ok &= check(not bad, f"{what}: every metric finite" + (f" (not: {', '.join(bad[:4])})" if bad else ""))
    missing = [k for k in required if k not in run["metrics"]]
    return ok & check(not missing, f"{what}: logs {', '.join(required)}" + (f" (missing {missing})" if missing else ""))


def compare(run: dict, ref: dict, what: str, check: Checks) -> None:
    m, r = run["metrics"], ref["metrics"]
    if not (m and r):
        return
    de = abs(m["losses/entropy"] - r["losses/entropy"])
    check(de <= ENTROPY_TOL, f"{what}: entropy {m['losses/entropy']:.3f} against the CPU's {r['losses/entropy']:.3f} "
                             f"(within {ENTROPY_TOL})")
    kl = (m.get("diagnostics/kl_old_new", 0.0), r.get("diagnostics/kl_old_new", 0.0))
    check(max(kl) < KL_MAX, f"{what}: KL between successive policies {kl[0]:.4f} and the CPU's {kl[1]:.4f} (< {KL_MAX})")
    v, rv = m["losses/value"], r["losses/value"]
    ratio = max(v, rv) / max(min(v, rv), 1e-12)
    check(ratio <= VALUE_RATIO, f"{what}: value loss {v:.4g} against the CPU's {rv:.4g} (within x{VALUE_RATIO})")


def benchmarks(device: str, tmp: Path, check: Checks) -> None:
    """The training-loop benchmark on the device, beside the recorded CPU figures."""
    jobs = {"feed-forward": ("coinrun_baseline.yaml", ["model.recurrent=false"]), "LSTM + dynamic": ("coinrun_dynamic.yaml", [])}
    small = [] if device != "cpu" else ["env.num_envs=8", "algo.num_steps=32", "algo.num_minibatches=2"]
    for name, (config, overrides) in jobs.items():
        variant = "dynamic" if "dynamic" in config else "baseline"
        out = tmp / f"bench_{variant}.json"
        cmd = [sys.executable, "-m", "tools.benchmark", "--config", config, "--variants", variant, "--updates", "2",
               "--out", str(out), *overrides, *small, f"trainer.accelerator={accelerator(device)}"]
        proc = subprocess.run(cmd, cwd=ROOT, capture_output=True, text=True)
        if not check(proc.returncode == 0 and out.is_file(), f"benchmark {name} on {device} ran"
                     + ("" if proc.returncode == 0 else f" (exit {proc.returncode}: {proc.stderr.strip()[-200:]})")):
            continue
        sps = json.loads(out.read_text())["variants"][variant]["summary"]["sps"]
        cpu = json.loads(CPU_FIGURES[name].read_text())["variants"][variant]["summary"]["sps"]
        print(f"     {name}: {sps:,.0f} env steps/s on {device} against {cpu:,.0f} on the 2-core CPU of "
              f"{CPU_FIGURES[name].relative_to(ROOT)}{' (a smaller loop here)' if small else ''}", flush=True)


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.gpu_check", description=__doc__.split("\n")[0])
    p.add_argument("--device", default="cuda", help="cuda (cuda:N), or cpu for a dry check of the wiring")
    p.add_argument("--out", type=Path, default=None, help="keep the runs' stores and logs here (default: a temp folder)")
    p.add_argument("--skip-benchmarks", action="store_true", help="leave out the training-loop benchmarks")
    args = p.parse_args(argv)
    if not (args.device == "cpu" or args.device == "cuda" or args.device.startswith("cuda:")):
        p.error(f"--device {args.device!r}: cuda, cuda:N or cpu")
    return args


@one_line_errors
def main(argv=None) -> int:
    args = parse_args(argv)
    if args.device != "cpu" and not torch.cuda.is_available():
        print(f"error: --device {args.device}: this machine has no CUDA device (use --device cpu for a dry check)",
              file=sys.stderr)
        return 2
    check = Checks()
    where = torch.cuda.get_device_name(torch.device(args.device)) if args.device != "cpu" else "the CPU"
    print(f"torch {torch.__version__} on {where}", flush=True)
    with tempfile.TemporaryDirectory(prefix="dve-gpu-check-") as scratch:
        tmp = args.out or Path(scratch)
        tmp.mkdir(parents=True, exist_ok=True)
        forward_parity(args.device, check)
        for critic in ("baseline", "dynamic", "control"):
            run = train_run(f"coinrun_{critic}.yaml", PPO, args.device, tmp, f"coinrun_{critic}")
            if check_run(run, f"CoinRun PPO, {critic} critic, on {args.device}", check,
                         ("losses/entropy", "losses/value", "eval/test_levels/episode_return")) and args.device != "cpu":
                ref = train_run(f"coinrun_{critic}.yaml", PPO, "cpu", tmp, f"coinrun_{critic}_cpu")
                check_run(ref, f"CoinRun PPO, {critic} critic, on the CPU", check)
                compare(run, ref, f"CoinRun PPO, {critic} critic", check)
        run = train_run("multiscene_dynamic.yaml", MULTISCENE, args.device, tmp, "multiscene")
        check_run(run, f"multi-scene with true values on {args.device}", check,
                  ("variance/prediction_error", "eval/test_levels/episode_return"))
        nav = [*NAVIGATION, f"env.navigation.data_dir={tmp}/scenes"]
        run = train_run("navigation_a2c.yaml", nav, args.device, tmp, "navigation")
        check_run(run, f"navigation A2C on {args.device}", check, ("eval/val/spl", "eval/test/success_ci_high"))
        if not args.skip_benchmarks:
            benchmarks(args.device, tmp, check)
    print(f"{len(check.failed)} check(s) failed" if check.failed else "all checks passed", flush=True)
    return 1 if check.failed else 0


if __name__ == "__main__":
    sys.exit(main())
