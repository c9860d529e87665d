"""src.run.trainer: a resumed run is wired as a fresh one (threads, checks, callbacks), and the
callbacks a config names are built, or refused with one line before anything is created."""
from __future__ import annotations

from pathlib import Path

import lightning as L
import pytest
import torch

import src.run.trainer as wiring
from src.errors import ConfigError
from src.train import resume, train
from tiny import STEPS_PER_UPDATE, count_runs, tiny_cfg


class Seen(L.Callback):
    """torch's thread count when training starts, and the config callbacks the run got."""

    def __init__(self):
        self.threads, self.callbacks = [], []

    def on_train_start(self, trainer, pl_module):
        self.threads.append(torch.get_num_threads())
        self.callbacks.append(sorted(type(c).__name__ for c in trainer.callbacks if type(c).__name__ in ("InjectNaN", "Seen")))


def test_a_resumed_run_gets_the_same_threads_checks_and_callbacks_as_a_fresh_one(tmp_path, mlflow_uri, monkeypatch):
    checked = []
    preflight = wiring.preflight
    monkeypatch.setattr(wiring, "preflight", lambda cfg, uri: (checked.append((cfg.trainer.torch_threads, uri)),
                                                               preflight(cfg, uri))[1])
    named = "trainer.callbacks=[{_target_: tests.helpers.faults.InjectNaN, at_update: 99}]"
    seen = Seen()
    torch.set_num_threads(2)
    result = train(tiny_cfg(tmp_path, mlflow_uri, 1, named), callbacks=[seen])  # tiny: trainer.torch_threads=1
    torch.set_num_threads(2)  # as a new process would start
    resume(str(Path(result["checkpoint_dir"]) / "last.ckpt"), overrides=[f"trainer.total_steps={2 * STEPS_PER_UPDATE}"],
           callbacks=[seen])
    assert seen.threads == [1, 1]
    assert checked == [(1, mlflow_uri), (1, mlflow_uri)]  # the machine checks ran both times
    assert seen.callbacks == [["InjectNaN", "Seen"], ["InjectNaN", "Seen"]]


@pytest.mark.parametrize("item,fragment", [
    ("{_target_: tests.helpers.no_such_module.Callback}", "cannot import tests.helpers.no_such_module.Callback"),
    ("{_target_: src.config.schema.RunConfig}", "is not a lightning.pytorch.Callback class"),
    ("{_target_: tests.helpers.faults.InjectNaN, bogus: 1}", "unexpected keyword argument 'bogus'"),
])
def test_a_bad_config_callback_is_one_line_before_any_run(tmp_path, mlflow_uri, item, fragment):
    with pytest.raises(ConfigError) as info:
        train(tiny_cfg(tmp_path, mlflow_uri, 1, f"trainer.callbacks=[{item}]"))
    message = str(info.value)
    assert message.startswith("trainer.callbacks[0]") and fragment in message and "\n" not in message
    assert count_runs(mlflow_uri) == 0 and not (tmp_path / "out").exists()


def test_cuda_runs_turn_on_cudnn_autotuning_and_tf32_and_cpu_runs_do_not(monkeypatch):
    import torch

    from src.run.trainer import configure_cuda

    set_to = []
    monkeypatch.setattr(torch, "set_float32_matmul_precision", lambda p: set_to.append(p))
    monkeypatch.setattr(torch.backends.cudnn, "benchmark", False)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: False)
    assert configure_cuda("cpu") is False and configure_cuda("auto") is False
    assert set_to == [] and torch.backends.cudnn.benchmark is False
    assert configure_cuda("gpu") is True
    assert set_to == ["high"] and torch.backends.cudnn.benchmark is True
    monkeypatch.setattr(torch.backends.cudnn, "benchmark", False)
    monkeypatch.setattr(torch.cuda, "is_available", lambda: True)
    assert configure_cuda("auto") is True and torch.backends.cudnn.benchmark is True
