"""The speed table of this machine's CPU kind: the project's loop in every precision and compile
setting, beside cleanrl's ppo_procgen, one after the other on the same machine.

    python -m tools.benchmarks.cpu_kinds [--out docs/speed] [--agents feedforward,lstm_dynamic]
        [--modes default,eager_fp32,compiled_fp32,bf16,compiled_bf16] [--updates 2] [--no-reference]
        [--venv outputs/learning_check/venv] [overrides ...]

CoinRun at the paper's shape (64 envs x 256 steps, 3 epochs x 8 minibatches) unless overrides
change it. In order: cleanrl's `ppo_procgen` for 3 iterations (its own `charts/SPS`; the reference
venv of `tools.benchmarks.learning_check setup`), then `tools.benchmark`'s training loop (a warm-up
update, then timed ones) for the feed-forward baseline (coinrun_baseline.yaml model.recurrent=false)
and the paper's LSTM + dynamic agent (coinrun_dynamic.yaml) in each mode, then cleanrl again: the
machine drifts, and the two reference figures bound the drift. `default` is the config as it
stands (`precision: auto`, `compile: false`), named by what it resolves to here. The CPU kind
(amx, avx512_bf16, avx512, avx2) is read from /proc/cpuinfo (src/precision.py). The conv trunk
alone is timed too, in both precisions, as a 32-true run's bf16 note times it (src/run/bf16_note.py):
a cheap figure of bf16's speed where the loop's bf16 modes are not run. Writes
<out>/cpu_<kind>.json and .md: env steps/s, x cleanrl (against the mean of its two figures) and
peak RSS. Exit 0; 2 on bad arguments; 1 when a run fails.
"""
from __future__ import annotations

import json
import platform
import subprocess
import sys
from pathlib import Path

from src.cli import ArgumentParser
from src.config import load_config
from src.errors import ConfigError
from src.precision import CPUINFO, cpu_kind
from tools.benchmarks import loop
from tools.benchmarks.learning_check import OUT as LEARNING_CHECK
from tools.cli import one_line_errors

AGENTS = {"feedforward": ("feed-forward", "coinrun_baseline.yaml", "baseline", ["model.recurrent=false"]),
          "lstm_dynamic": ("LSTM + dynamic (the paper's agent)", "coinrun_dynamic.yaml", "dynamic", [])}
MODES = {"default": [],
         "eager_fp32": ["trainer.precision=32-true", "trainer.compile=false"],
         "compiled_fp32": ["trainer.precision=32-true", "trainer.compile=true"],
         "bf16": ["trainer.precision=bf16-mixed", "trainer.compile=false"],
         "compiled_bf16": ["trainer.precision=bf16-mixed", "trainer.compile=true"]}
REFERENCE_ITERATIONS = 3
# cleanrl's last charts/SPS, and the peak RSS of the process tree it ran in (a launcher of its own)
SPS = """import glob, sys
from tensorboard.backend.event_processing.event_accumulator import EventAccumulator
acc = EventAccumulator(glob.glob(sys.argv[1] + "/runs/*")[0], size_guidance={"scalars": 0}); acc.Reload()
print(acc.Scalars("charts/SPS")[-1].value)
"""
LAUNCH = "import resource, subprocess, sys; rc = subprocess.run(sys.argv[1:]).returncode; " \
         "print(resource.getrusage(resource.RUSAGE_CHILDREN).ru_maxrss); sys.exit(rc)"


def cpu_model() -> str:
    try:
        for line in CPUINFO.read_text().splitlines():
            if line.startswith("model name"):
                return line.split(":", 1)[1].strip()
    except OSError:
        pass
    return platform.processor() or "unknown"


def reference(venv: Path, folder: Path) -> dict:
    """cleanrl's ppo_procgen for REFERENCE_ITERATIONS iterations in `folder`: its SPS and peak RSS."""
    python = venv / "bin" / "python"
    folder.mkdir(parents=True, exist_ok=True)
    steps = REFERENCE_ITERATIONS * 64 * 256
    with open(folder / "run.log", "w") as log:
        proc = subprocess.run([sys.executable, "-c", LAUNCH, str(python), "-m", "cleanrl.ppo_procgen", "--seed", "0",
                               "--total-timesteps", str(steps), "--cuda", "False", "--env-id", "coinrun"],
                              cwd=folder, stdout=subprocess.PIPE, stderr=log, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"cleanrl ppo_procgen failed (exit {proc.returncode}), log {folder / 'run.log'}")
    peak_kib = int(proc.stdout.strip().splitlines()[-1])
    sps = float(subprocess.run([str(python), "-c", SPS, str(folder)], capture_output=True, text=True,
                               check=True).stdout.strip())
    return {"sps": sps, "peak_rss_gib": peak_kib / 2**20, "env_steps": steps}


def project(agent: str, mode: str, overrides: list, updates: int) -> dict:
    label, config, variant, agent_overrides = AGENTS[agent]
    results = loop.run(config, [*agent_overrides, *MODES[mode], *overrides], [variant], updates)
    v = results["variants"][variant]
    return {"agent": agent, "mode": mode, "precision": v["record"]["precision"], "compile": v["record"]["compile"],
            "sps": v["summary"]["sps"], "iteration_seconds": v["summary"]["iteration_seconds"],
            "peak_rss_gib": v["record"]["peak_rss_mib"] / 1024, "record": v["record"]}


def markdown(result: dict) -> str:
    refs = result["reference"]
    base = sum(r["sps"] for r in refs) / len(refs) if refs else None
    lines = [f"# Speed on {result['cpu_model']} ({result['kind']}, {result['cores']} cores, torch {result['torch']})", "",
             "CoinRun, " + result["shape"] + "; one after the other, in this order.", "",
             "| system | env steps/s | × cleanrl | peak RSS (GiB) |", "|---|---|---|---|"]
    if refs:
        lines.append(f"| cleanrl `ppo_procgen`, fp32 (before, after) | {refs[0]['sps']:.0f}, {refs[-1]['sps']:.0f} | 1.00 | "
                     f"{max(r['peak_rss_gib'] for r in refs):.1f} |")
    for r in result["runs"]:
        name = f"{AGENTS[r['agent']][0]}, {r['mode'].replace('_', ' ')}"
        if r["mode"] == "default":
            name += f" (→ {r['precision']}{', compiled' if r['compile'] else ''})"
        ratio = f"{r['sps'] / base:.2f}" if base else "—"
        lines.append(f"| project, {name} | {r['sps']:.0f} | {ratio} | {r['peak_rss_gib']:.1f} |")
    probe = result.get("trunk_probe")
    if probe:
        lines += ["", f"The conv trunk alone (`src/run/bf16_note.py`: forward and backward at {probe['frames']} frames, "
                      f"the median of 3 calls after a warm-up): {probe['fp32_s']:.3f} s in 32-true, {probe['bf16_s']:.3f} s "
                      f"under bf16 autocast, bf16 {probe['fp32_s'] / probe['bf16_s']:.2f}x as fast."]
    return "\n".join(lines) + "\n"


def trunk_probe(overrides: list) -> dict:
    """The bf16 note's timing of the paper's agent's trunk, in both precisions, whatever the CPU does natively."""
    from src.run.bf16_note import time_trunk  # here: it loads torch and the models, after the arguments are checked

    note = time_trunk(load_config(AGENTS["lstm_dynamic"][1], overrides))
    return {"frames": note.frames, "fp32_s": note.fp32_s, "bf16_s": note.bf16_s}


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.benchmarks.cpu_kinds", description=__doc__.split("\n")[0])
    p.add_argument("--out", type=Path, default=Path("outputs/speed"), help="where cpu_<kind>.{json,md} go")
    p.add_argument("--agents", default=",".join(AGENTS), help=f"comma-separated, of: {', '.join(AGENTS)}")
    p.add_argument("--modes", default=",".join(MODES), help=f"comma-separated, of: {', '.join(MODES)}")
    p.add_argument("--updates", type=int, default=2, help="loop iterations per run; the first is a warm-up")
    p.add_argument("--venv", type=Path, default=LEARNING_CHECK / "venv", help="cleanrl's venv (learning_check setup)")
    p.add_argument("--no-reference", action="store_true", help="skip cleanrl (no × cleanrl column)")
    p.add_argument("overrides", nargs="*", help="key=value overrides for every project run (e.g. a smaller shape)")
    args = p.parse_args(argv)
    args.agent_list, args.mode_list = args.agents.split(","), args.modes.split(",")
    for given, allowed, flag in ((args.agent_list, AGENTS, "--agents"), (args.mode_list, MODES, "--modes")):
        bad = [x for x in given if x not in allowed]
        if bad or not given:
            raise ConfigError(f"{flag} {','.join(given)!r}: choose from {', '.join(allowed)}")
    if args.updates < 2:
        raise ConfigError(f"--updates {args.updates}: at least 2 (a warm-up, then a timed update)")
    if not args.no_reference and not (args.venv / "bin" / "python").exists():
        raise ConfigError(f"no reference venv at {args.venv}: run `python -m tools.benchmarks.learning_check setup` "
                          "first, or give --no-reference")
    load_config(AGENTS[args.agent_list[0]][1], list(args.overrides))  # bad overrides fail here, in one line
    return args


@one_line_errors
def main(argv=None) -> int:
    import torch  # here: a bad command line fails before torch loads

    args = parse_args(argv)
    kind = cpu_kind()
    probe = load_config("coinrun_dynamic.yaml", list(args.overrides))
    a = probe.algo
    result = {"cpu_model": cpu_model(), "kind": kind, "cores": torch.get_num_threads(), "torch": torch.__version__,
              "shape": f"{probe.env.num_envs} envs × {a.num_steps} steps, {a.update_epochs} epochs × "
                       f"{a.num_minibatches} minibatches", "overrides": list(args.overrides), "reference": [], "runs": []}
    folder = args.out / f"cpu_{kind}"
    try:
        if not args.no_reference:
            result["reference"].append(reference(args.venv, folder / "cleanrl_before"))
        result["trunk_probe"] = trunk_probe(list(args.overrides))
        for agent in args.agent_list:
            for mode in args.mode_list:
                result["runs"].append(project(agent, mode, list(args.overrides), args.updates))
                print(f"{agent} {mode}: {result['runs'][-1]['sps']:.1f} env steps/s", flush=True)
        if not args.no_reference:
            result["reference"].append(reference(args.venv, folder / "cleanrl_after"))
    except RuntimeError as exc:
        print(f"error: {exc}", file=sys.stderr)
        return 1
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / f"cpu_{kind}.json").write_text(json.dumps(result, indent=1))
    text = markdown(result)
    (args.out / f"cpu_{kind}.md").write_text(text)
    print(text)
    return 0


if __name__ == "__main__":
    sys.exit(main())
