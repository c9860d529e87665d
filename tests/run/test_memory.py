"""The memory preflight (src/run/memory.py): its estimate against what a run really allocates,
and the CLI's refusals (one line, exit 2, no MLflow run, no outputs)."""
import math
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from src.algos import build_module
from src.config import load_config
from src.errors import ConfigError
from src.envs import env_spec
from src.models.critics import DynamicCritic
from src.rollout.storage import RolloutStorage
from src.run import memory
from nav_tiny import tiny_overrides as nav_overrides, write_tiny_data_dir

ROOT = Path(__file__).resolve().parents[2]


@pytest.mark.parametrize("name", ["multiscene_dynamic.yaml", "multiscene_control.yaml", "navigation_a2c.yaml"])
def test_storage_and_parameters_match_what_a_run_allocates(name, tmp_path):
    """The estimate's storage is the run's own: a real DataModule's RolloutStorage after a real
    collection (its logits, the dynamic critic's alpha and mu, the navigation model's dropout masks
    stored by the collector), buffer for buffer."""
    extra = []
    if name.startswith("navigation"):
        write_tiny_data_dir(tmp_path / "scenes")
        extra = nav_overrides(tmp_path / "scenes")
    cfg = load_config(name, [*extra, "env.num_envs=12", "algo.num_steps=16", "model.num_basis=5"])
    est = memory.estimate(cfg)
    module = build_module(cfg)
    assert est["parameters"] == module.agent.num_parameters()
    dm = module.make_datamodule()
    dm.setup()
    try:
        dm.collect()
        real = dm.storage.buffer_bytes()
    finally:
        dm.teardown()
    spec = env_spec(cfg.env)
    assert memory.storage_buffers(cfg, spec, memory._forward_probe(cfg, spec, est["parameters"])[1]) == real
    storage, why = est["parts"]["rollout storage"]
    assert storage == sum(real.values())  # every buffer, exactly
    B, T = (cfg.algo.num_workers if cfg.algo.name == "a2c" else cfg.env.num_envs), cfg.algo.num_steps
    assert f"algo.num_steps={T}" in why and f"{'algo.num_workers' if cfg.algo.name == 'a2c' else 'env.num_envs'}={B}" in why
    assert ("alpha" in real) is (cfg.model.critic == "dynamic") and ("dropout_masks" in real) is bool(cfg.model.dropout)
    model, _ = est["parts"]["model"]
    assert model == 4 * 4 * module.agent.num_parameters()  # params, grads, Adam's two moments (fp32)


def test_a_new_storage_field_or_critic_output_is_counted(monkeypatch):
    """The preflight sizes the real storage: a buffer added to RolloutStorage, or an output added
    to the dynamic critic (which the collector then stores), grows its estimate by exactly its bytes."""
    cfg = load_config("multiscene_dynamic.yaml", ["env.num_envs=12", "algo.num_steps=16"])
    T, B = 16, 12
    before = memory.estimate(cfg)["parts"]["rollout storage"][0]
    init = RolloutStorage.__init__

    def with_field(self, num_steps, num_envs, *args, **kwargs):
        init(self, num_steps, num_envs, *args, **kwargs)
        self.novel = torch.zeros((num_steps, num_envs, 3))

    monkeypatch.setattr(RolloutStorage, "__init__", with_field)
    assert memory.estimate(cfg)["parts"]["rollout storage"][0] == before + T * B * 3 * 4
    monkeypatch.setattr(RolloutStorage, "__init__", init)
    forward = DynamicCritic.forward
    monkeypatch.setattr(DynamicCritic, "forward", lambda self, h: {**forward(self, h), "beta": h[..., :7]})
    assert memory.estimate(cfg)["parts"]["rollout storage"][0] == before + T * B * 7 * 4


def test_a3c_counts_every_worker_copy_and_ddp_every_rank():
    a3c = memory.estimate(load_config("navigation_dynamic_a3c.yaml", ["algo.num_workers=3", "env.num_envs=3"]))
    assert a3c["parts"]["model"][0] == 4 * a3c["parameters"] * (4 + 2 * 3)
    # SAVN's workers also hold each inner step's fast weights and graph-carrying gradient
    savn = memory.estimate(load_config("navigation_dynamic_savn.yaml", ["algo.num_workers=3", "algo.savn.gradient_limit=2"]))
    assert savn["parts"]["model"][0] == 4 * savn["parameters"] * (4 + (2 + 2 * 6 * 2) * 3)  # 2k copies per inner step
    assert savn["parts"]["worker processes"][0] == a3c["parts"]["worker processes"][0] == 3 * memory.WORKER_PROCESS_BYTES
    assert savn["parameters"] == a3c["parameters"] + 151  # the learned loss: 6x10x2 + 10, then 10x1x2 + 1
    one = memory.estimate(load_config("multiscene_baseline.yaml"))
    two = memory.estimate(load_config("multiscene_baseline.yaml", ["trainer.devices=2"]))
    assert two["ranks"] == 2 and all(two["parts"][k][0] == 2 * one["parts"][k][0] for k in one["parts"])


def test_check_names_the_dominant_part_and_setting():
    cfg = load_config("multiscene_dynamic.yaml", ["model.num_basis=64"])
    est = memory.check(cfg, available=10**12)
    total = sum(b for b, _ in est["parts"].values())
    with pytest.raises(ConfigError) as exc:
        memory.check(cfg, available=int(total) - 1)
    msg = str(exc.value)
    assert "\n" not in msg and msg.endswith(f"{(total - 1) / 1e9:.1f} GB is available")
    part = max(est["parts"], key=lambda k: est["parts"][k][0])
    assert msg.startswith(f"{part} needs ")


def _rows(parts: dict, where: str, ranks: int) -> list:
    total = sum(b for b, _ in parts.values())
    return [f"  {part}: {b / 1e9:.3f} GB ({why})" for part, (b, why) in parts.items()] + \
        [f"  total{where}: {total / 1e9:.3f} GB" + (f" ({ranks} ranks)" if ranks > 1 else "")]


@pytest.mark.parametrize("devices", [1, 2])
def test_a_run_that_fits_exactly_passes_and_the_refusal_says_part_setting_total_and_what_is_free(devices):
    """One byte short is refused, the exact fit is not; the line names the largest part, its
    setting, the ranks (DDP on the CPU: every rank in one machine's RAM), the total and the RAM
    available; --dry-run's table lists every part and the total."""
    cfg = load_config("multiscene_dynamic.yaml", ["model.num_basis=64", f"trainer.devices={devices}"])
    est = memory.estimate(cfg)
    total = sum(b for b, _ in est["parts"].values())
    memory.check(cfg, available=math.ceil(total))
    with pytest.raises(ConfigError) as info:
        memory.check(cfg, available=math.ceil(total) - 1)
    part, (size, why) = max(est["parts"].items(), key=lambda kv: kv[1][0])
    per = ", 2 ranks" if devices == 2 else ""
    assert str(info.value) == (f"{part} needs {size / 1e9:.1f} GB ({why}{per}); the run needs {total / 1e9:.1f} GB of "
                               f"RAM in all and {(math.ceil(total) - 1) / 1e9:.1f} GB is available")
    assert memory.describe(est).split("\n") == _rows(est["parts"], "", devices)


def test_a_gpu_run_on_a_machine_without_cuda_checks_the_ram_only(monkeypatch):
    """No CUDA here (patched, with a device count that a check ignoring it would use): no device is
    asked for its free memory, and the host's share is still checked."""
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "mem_get_info", lambda i=0: pytest.fail("asked a device for its free memory"))
    cfg = load_config("coinrun_dynamic.yaml", ["trainer.accelerator=gpu"])
    est = memory.check(cfg, available=10**12)
    assert est["gpu"] and est["host"]
    host = sum(b for b, _ in est["host"].values())
    with pytest.raises(ConfigError, match=r"of RAM in all and .* is available$"):
        memory.check(cfg, available=math.ceil(host) - 1)
    monkeypatch.setattr(memory, "available_bytes", lambda: math.ceil(host) - 1)  # what the run itself asks
    with pytest.raises(ConfigError, match=r"of RAM in all and .* is available$"):
        memory.check(cfg)


@pytest.mark.parametrize("override, says", [
    ("env.num_envs=100000", "env.num_envs=100000"),
    ("model.num_basis=1000000", "model.num_basis=1000000 must lie in 1..64"),
])
def test_the_cli_refuses_a_run_that_cannot_fit(tmp_path, override, says):
    uri = f"sqlite:///{tmp_path}/store/mlflow.db"
    proc = subprocess.run([sys.executable, "-m", "src.train", "--config", "coinrun_dynamic.yaml", override,
                           f"logger.tracking_uri={uri}", f"output_dir={tmp_path}/out"], cwd=ROOT,
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 2, proc.stderr[-2000:]
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("error: ") and says in lines[0], lines
    assert not (tmp_path / "store").exists() and not (tmp_path / "out").exists()


def test_a_gpu_run_is_sized_per_device_on_the_meta_device_and_refused_in_one_line(monkeypatch):
    """accelerator=auto on a (patched) CUDA host is a GPU run: the model, activations and rollout
    storage of one rank plus the CUDA context and cuDNN workspace must fit each device's free memory
    (mem_get_info, patched), the rank processes and the rollouts' CPU copies the RAM; nothing is
    built or run on the CPU for it (build_agent only under the meta device)."""
    import torch

    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    monkeypatch.setattr(torch.cuda, "device_count", lambda: 2)
    monkeypatch.setattr(torch.cuda, "is_bf16_supported", lambda including_emulation=True: True)
    free = {0: 40 * 10**9, 1: 30 * 10**9}
    monkeypatch.setattr(torch.cuda, "mem_get_info", lambda i=0: (free[i], 80 * 10**9))
    real_build, devices = memory.build_agent, []

    def recording(cfg):
        devices.append(torch.empty(0).device.type)  # the default device the agent is built on
        return real_build(cfg)

    monkeypatch.setattr(memory, "build_agent", recording)  # the builder the preflight calls
    cfg = load_config("coinrun_dynamic.yaml", ["trainer.accelerator=auto", "trainer.devices=2"])
    est = memory.check(cfg, available=10**12)
    assert devices and set(devices) == {"meta"}
    assert est["gpu"] and est["ranks"] == 2
    context = memory.CUDA_CONTEXT_BYTES + memory.CUDNN_WORKSPACE_BYTES
    assert est["parts"]["CUDA context and cuDNN workspace"][0] == 2 * context
    assert est["host"]["rank processes"][0] == 2 * memory.GPU_RANK_HOST_BYTES
    assert est["host"]["rollout copies"][0] == est["parts"]["rollout storage"][0]
    per_device = sum(b for b, _ in est["parts"].values()) / 2
    free[1] = math.ceil(per_device)  # one rank's share fits exactly
    memory.check(cfg, available=10**12)
    free[1] -= 1  # the second device is short
    with pytest.raises(ConfigError) as info:
        memory.check(cfg, available=10**12)
    part, (size, why) = max(est["parts"].items(), key=lambda kv: kv[1][0])
    assert str(info.value) == (f"{part} needs {size / 2 / 1e9:.1f} GB ({why}); the run needs {per_device / 1e9:.1f} GB "
                               f"of GPU memory on each device in all and {free[1] / 1e9:.1f} GB is available")
    host = sum(b for b, _ in est["host"].values())
    with pytest.raises(ConfigError, match=r"of RAM in all .* is available$"):
        memory.check(cfg, available=int(host) - 1, gpu_free=[10**12])
    assert memory.describe(est).split("\n") == _rows(est["parts"], " on the GPUs", 2) + _rows(est["host"], " in RAM", 2)
    from src.models.impala import ImpalaCNN

    monkeypatch.setattr(ImpalaCNN, "compile", lambda self, *a, **k: pytest.fail("the preflight compiled the trunk"))
    memory.check(load_config("coinrun_dynamic.yaml", ["trainer.accelerator=gpu", "trainer.compile=true"]),
                 available=10**12, gpu_free=[10**12])


def _saved_bytes(fn) -> int:
    """Bytes of the distinct storages autograd saves for backward while `fn` runs."""
    seen = {}

    def pack(t):
        storage = t.untyped_storage()
        seen[storage.data_ptr()] = max(seen.get(storage.data_ptr(), 0), storage.nbytes())
        return t

    with torch.autograd.graph.saved_tensors_hooks(pack, lambda t: t):
        fn()
    return sum(seen.values())


@pytest.mark.parametrize("name, extra", [
    ("multiscene_dynamic.yaml", []),
    ("coinrun_dynamic.yaml", ["env.num_envs=8", "algo.num_steps=64", "algo.num_minibatches=2", "trainer.precision=32-true"])])
def test_the_activation_estimate_is_within_3x_of_what_autograd_saves(name, extra):
    """One real minibatch through the module's training step: the bytes autograd saves for its
    backward against the preflight's activation estimate (which counts them twice: kept, and their
    gradients); within a factor of 3 either way."""
    from src.algos import build_module

    cfg = load_config(name, extra)
    est = memory.estimate(cfg)["parts"]["activations (estimate)"][0]
    module = build_module(cfg)
    dm = module.make_datamodule()
    dm.setup()
    dm.collect()
    batch = dm.storage.minibatch(next(iter(module.minibatch_schedule(dm.storage.num_envs))))
    measured = _saved_bytes(lambda: module.training_step(batch, 0))
    assert measured / 3 <= est <= 3 * measured, (est, measured)


def test_savns_inner_step_copies_are_within_3x_of_a_measured_peak(tmp_path):
    """What SAVN's worker adds to A3C's (its inner steps' fast weights and graphs, counted as
    2 k parameter copies per inner step), against the peak-RSS growth of a real SAVN update
    with 4 inner steps minus an A3C update's, each in a fresh process (tests/helpers/peak_rss.py).
    Autograd's saved tensors alone would miss most of it: the second-order backward's
    temporaries are not saved tensors."""
    import json

    from nav_tiny import write_tiny_data_dir

    write_tiny_data_dir(tmp_path / "scenes")
    runs = {}
    for algo in ("a3c", "savn"):
        proc = subprocess.run([sys.executable, str(ROOT / "tests" / "helpers" / "peak_rss.py"), algo,
                               str(tmp_path / "scenes")], cwd=ROOT, capture_output=True, text=True, timeout=300)
        assert proc.returncode == 0, proc.stderr[-2000:]
        runs[algo] = json.loads(proc.stdout.strip().splitlines()[-1])
    assert runs["savn"]["inner_steps"] == 4 and runs["savn"]["steps"] == runs["a3c"]["steps"] == 30
    from nav_tiny import tiny_overrides

    one = [*tiny_overrides(tmp_path / "scenes"), "algo.num_workers=1", "env.num_envs=1"]
    models = {a: memory.estimate(load_config(f"navigation_dynamic_{a}.yaml", one))["parts"]["model"][0]
              for a in ("a3c", "savn")}
    estimate = models["savn"] - models["a3c"]  # one worker's extra copies (and the learned loss's 151 parameters)
    measured = runs["savn"]["growth"] - runs["a3c"]["growth"]
    assert measured / 3 <= estimate <= 3 * measured, (estimate, measured, runs)


def test_the_recordings_frames_are_counted_on_procgen_only():
    from src.run.memory import PROCGEN_RENDER_BYTES, estimate, recording_bytes

    cfg = load_config("coinrun_dynamic.yaml", ["eval.video_episodes=3", "eval.video_size=128"])
    videos = PROCGEN_RENDER_BYTES + 3 * 1000 * 128 * 128 * 3 + 1000 * 128 * (128 + 88)
    assert recording_bytes(cfg)[0] == videos  # more than the frame figures' 6 x 1000 x 128 x 128 x 3
    assert estimate(cfg)["parts"]["recording (at the end)"][0] == videos
    figures_only = load_config("coinrun_dynamic.yaml", ["eval.video_episodes=0"])
    assert recording_bytes(figures_only) == (6 * 1000 * 128 * 128 * 3, "diagnostics.frame_levels=6 episodes side by "
                                                                      "side x 1000 steps")
    for off in (load_config("coinrun_baseline.yaml", ["eval.video_episodes=0"]),
                load_config("coinrun_dynamic.yaml", ["eval.every_n_updates=0"]), load_config("multiscene_dynamic.yaml")):
        assert recording_bytes(off) == (0, "") and "recording (at the end)" not in estimate(off)["parts"]
