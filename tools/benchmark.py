"""Speed benchmarks on this machine's CPU (or a GPU with --device cuda): the training loop, the hot paths.

    python -m tools.benchmark --config coinrun_baseline.yaml [key=value ...]
        [--variants baseline,dynamic,control] [--updates 2] [--out bench.json]
    python -m tools.benchmark --micro [--quick] [--device cpu] [--modes fp32,channels_last,bf16]

The training loop is benchmarks/loop.py's; the hot paths are timed here.

--config (the training loop): for each critic variant, in a fresh subprocess (so that peak
memory is its own), the real `src.train.train` on the config with the overrides, evaluation off
and a throw-away MLflow store, for --updates PPO iterations. The first is a warm-up; the others
are timed and split into env stepping, policy inference (the rest of the rollout), the update
(forward, backward, Adam over every minibatch) and everything else (GAE, diagnostics, logging,
checkpoints, Lightning). Reported: env steps/s, the split, peak memory (max RSS; CUDA peak on a
GPU), the dynamic and control overhead over the baseline, and the targets below. Prints a table,
writes JSON.

--micro: one PPO minibatch (8 env sequences x 256 steps) forward+backward+Adam in fp32 NCHW,
fp32 channels_last and bf16 channels_last, and real Procgen rollout steps/s with inference;
with --critic-rounds R (and --modes none to skip the rest), the minibatch update of the three
critics interleaved round by round, feed-forward and LSTM, for their relative overhead.
Targets are stated here, not in tests: see TARGETS and LOOP_TARGETS.
"""
from __future__ import annotations

import json
import sys
import time
from pathlib import Path

import torch
from torch.distributions import Categorical

from src.cli import ArgumentParser
from src.config import load_config
from src.config.schema import VARIANTS
from src.envs import make_env
from src.errors import ConfigError
from src.models.build import build_agent
from src.rollout.runner import RecurrentRunner
from tools.benchmarks.loop import run, table

# A CPU-only 2-core machine is the floor this project must stay usable on.
TARGETS = {"update_frames_per_s_min": 600.0, "rollout_sps_min": 300.0}


def _batch(T: int, B: int, device):
    return {"obs": torch.randint(0, 256, (T, B, 64, 64, 3), dtype=torch.uint8, device=device),
            "prev_action": torch.randint(0, 15, (T, B), device=device),
            "prev_reward": torch.zeros(T, B, device=device),
            "first": (torch.rand(T, B, device=device) < 0.005),
            "action": torch.randint(0, 15, (T, B), device=device),
            "returns": torch.randn(T, B, device=device)}


def _update_step(agent, mode: str, device: str, T: int, B: int):
    """One minibatch's forward, backward and Adam step, as a closure over a fixed random batch."""
    agent.trunk.use_channels_last(mode != "fp32")
    opt = torch.optim.Adam(agent.parameters(), lr=5e-4, eps=1e-5)
    batch = _batch(T, B, device)
    state = agent.initial_state(B, device)
    dtype = torch.bfloat16 if mode == "bf16" else torch.float32

    def step():
        with torch.autocast(device_type=torch.device(device).type, dtype=dtype, enabled=mode == "bf16"):
            out = agent(batch["obs"], batch["prev_action"], batch["prev_reward"], batch["first"], state)
            dist = Categorical(logits=out["logits"].float())
            loss = -dist.log_prob(batch["action"]).mean() + ((out["value"].float() - batch["returns"]) ** 2).mean()
        opt.zero_grad(set_to_none=True)
        loss.backward()
        torch.nn.utils.clip_grad_norm_(agent.parameters(), 0.5)
        opt.step()

    return step


def synchronize(device: str) -> None:
    """Wait for the device's queued work: CUDA kernels run asynchronously, so a clock read without
    this times the launches, not the work."""
    if torch.device(device).type == "cuda":
        torch.cuda.synchronize()


def bench_update(cfg, mode: str, device: str, T: int, B: int, repeats: int) -> float:
    """Frames per second through one minibatch's forward, backward and Adam step."""
    step = _update_step(build_agent(cfg).to(device), mode, device, T, B)
    step()  # warm-up
    synchronize(device)
    start = time.perf_counter()
    for _ in range(repeats):
        step()
    synchronize(device)
    return T * B * repeats / (time.perf_counter() - start)


def bench_critic_overhead(cfg, device: str, T: int, B: int, rounds: int) -> dict:
    """Seconds per minibatch update of each critic, the variants interleaved round by round, so
    that a drift in machine speed (a shared host, turbo, thermals) hits all of them alike; the
    overhead is the ratio of medians. bf16 + channels_last, the default."""
    steps = {}
    for variant in VARIANTS:
        torch.manual_seed(0)
        steps[variant] = _update_step(build_agent(load_config(None, [f"model.critic={variant}",
                                                                     f"model.recurrent={cfg.model.recurrent}"])
                                                  ).to(device), "bf16", device, T, B)
        steps[variant]()  # warm-up
    times = {v: [] for v in VARIANTS}
    for _ in range(rounds):
        for variant, step in steps.items():
            synchronize(device)
            start = time.perf_counter()
            step()
            synchronize(device)
            times[variant].append(time.perf_counter() - start)
    median = {v: float(torch.tensor(t).median()) for v, t in times.items()}
    return {"seconds": times, "median_seconds": median,
            "overhead": {v: median[v] / median["baseline"] - 1.0 for v in VARIANTS if v != "baseline"}}


@torch.no_grad()
def bench_rollout(cfg, mode: str, device: str, steps: int) -> dict:
    """Env steps per second: real Procgen plus batched policy inference, as in collect()."""
    agent = build_agent(cfg).to(device)
    agent.trunk.use_channels_last(mode != "fp32")
    env = make_env(cfg, "train")
    B = env.num_envs
    runner = RecurrentRunner(env, agent)
    synchronize(device)
    start = time.perf_counter()
    for _ in range(steps):
        with torch.autocast(device_type=torch.device(device).type, dtype=torch.bfloat16, enabled=mode == "bf16"):
            out = runner.act()
        runner.step(out)
    synchronize(device)
    env_time = runner.env_seconds
    total = time.perf_counter() - start
    env.close()
    return {"sps": steps * B / total, "env_only_sps": steps * B / env_time}


def main(argv=None) -> int:
    parser = ArgumentParser(prog="python -m tools.benchmark", description=__doc__.splitlines()[0])
    parser.add_argument("--config", help="benchmark the training loop of this config (e.g. coinrun_baseline.yaml)")
    parser.add_argument("--variants", default="baseline,dynamic,control", help="critics to run, comma-separated")
    parser.add_argument("--updates", type=int, default=2, help="PPO iterations per variant; the first is a warm-up")
    parser.add_argument("--micro", action="store_true", help="the hot-path micro benchmarks (the default without --config)")
    parser.add_argument("--quick", action="store_true", help="fewer repeats, for a smoke check")
    parser.add_argument("--device", default="cpu", help="torch device of the micro benchmarks (cpu, cuda)")
    parser.add_argument("--modes", default="fp32,channels_last,bf16", help="IMPALA-CNN modes to time, comma-separated")
    parser.add_argument("--critic-rounds", type=int, default=0,
                        help="with --micro: interleaved rounds of the critic-overhead update benchmark")
    parser.add_argument("--out", type=Path, default=None, help="write the results as JSON here")
    parser.add_argument("overrides", nargs="*", help="key=value config overrides (with --config)")
    args = parser.parse_args(argv)
    if args.config is not None and not args.micro:
        return loop_main(args)
    if args.overrides:
        parser.error("key=value overrides need --config")
    modes = args.modes.split(",")
    if args.modes != "none" and not set(modes) <= {"fp32", "channels_last", "bf16"}:
        parser.error(f"--modes takes 'none' or a comma-separated subset of fp32, channels_last, bf16; got {args.modes!r}")
    repeats, steps = (2, 16) if args.quick else (5, 64)
    cfg = load_config("coinrun_dynamic.yaml")
    T, B = cfg.algo.num_steps, cfg.env.num_envs // cfg.algo.num_minibatches
    results = {"device": args.device, "torch_threads": torch.get_num_threads(), "minibatch": [T, B],
               "update_frames_per_s": {}, "rollout": {}}
    if args.critic_rounds:
        for recurrent in (False, True):
            c = load_config("coinrun_dynamic.yaml", [f"model.recurrent={recurrent}"])
            res = bench_critic_overhead(c, args.device, T, B, args.critic_rounds)
            results.setdefault("critic_overhead", {})["lstm" if recurrent else "feedforward"] = res
            print("critic overhead", "lstm" if recurrent else "feedforward",
                  {k: f"{v:+.2%}" for k, v in res["overhead"].items()}, res["median_seconds"], flush=True)
    if args.modes == "none":
        print(json.dumps(results, indent=2))
        if args.out:
            args.out.write_text(json.dumps(results, indent=2))
        return 0
    for mode in args.modes.split(","):
        results["update_frames_per_s"][mode] = round(bench_update(cfg, mode, args.device, T, B, repeats), 1)
        results["rollout"][mode] = {k: round(v, 1) for k, v in bench_rollout(cfg, mode, args.device, steps).items()}
        print(mode, results["update_frames_per_s"][mode], results["rollout"][mode], flush=True)
    best = max(results["update_frames_per_s"], key=results["update_frames_per_s"].get)
    frames = cfg.env.num_envs * cfg.algo.num_steps
    iteration_s = frames / results["rollout"][best]["sps"] + \
        cfg.algo.update_epochs * frames / results["update_frames_per_s"][best]
    results["best_mode"] = best
    results["iteration_seconds"] = round(iteration_s, 1)
    results["env_steps_per_s_training"] = round(frames / iteration_s, 1)
    results["paper_budget_days_one_worker_50M"] = round(50e6 / (frames / iteration_s) / 86400, 1)
    results["paper_budget_days_4x50M_sequential"] = round(4 * 50e6 / (frames / iteration_s) / 86400, 1)
    results["targets"] = TARGETS
    results["meets_targets"] = (results["update_frames_per_s"][best] >= TARGETS["update_frames_per_s_min"]
                                and results["rollout"][best]["sps"] >= TARGETS["rollout_sps_min"])
    print(json.dumps(results, indent=2))
    if args.out:
        args.out.write_text(json.dumps(results, indent=2))
    return 0


def loop_main(args) -> int:
    variants = [v for v in args.variants.split(",") if v]
    bad = [v for v in variants if v not in VARIANTS]
    if bad or not variants or args.updates < 1:
        print(f"error: --variants takes a comma-separated subset of {', '.join(VARIANTS)} (got {args.variants!r}) "
              f"and --updates must be >= 1 (got {args.updates})", file=sys.stderr)
        return 2
    try:
        load_config(args.config, args.overrides)  # a bad config fails here, before any subprocess
        results = run(args.config, args.overrides, variants, args.updates)
    except (ConfigError, RuntimeError) as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 2
    print(table(results))
    if args.out:
        args.out.write_text(json.dumps(results, indent=2))
    return 0


if __name__ == "__main__":
    sys.exit(main())
