"""Property-based (hypothesis): random config overrides never give a traceback or a half-written run.

In-process, `load_config` on a random dotlist over real and unknown keys with valid and invalid
values either returns a valid config or raises `ConfigError` with one line. Through the CLI, a
random bad override exits 2 with one line and leaves no MLflow store, output folder or file.
"""
from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from pathlib import Path

from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from src.errors import ConfigError
from src.config import load_config
from src.config.validation import validate
from src.runtime.tracking import flat_params

ROOT = Path(__file__).resolve().parent.parent
KEYS = sorted(flat_params(load_config("bossfight_dynamic.yaml")))
UNKNOWN = ["bogus", "env.bogus", "model.num_basis.deeper", "algo", "env.multiscene.nope", "Env.game", "a..b", ""]
SPECIAL = ["null", "[]", "[1,2,3]", "[16,32,32]", "{}", "{a: 1}", "${seed}", "${nope}", "${oc.env:HOME}",
           "coinrun", "memory", "extreme", "easy", "bf16-mixed", "gpu", "loss", "grad", "]", "{", "'", '"',
           "1e400", "-0", "0x10", "true", "sqlite:///x.db", "ftp://x", "http://127.0.0.1:1", " ", "a\nb"]
NUMBERS = st.one_of(st.integers(-10**12, 10**12), st.integers(0, 600),
                    st.floats(allow_nan=True, allow_infinity=True), st.floats(0, 1.5))
VALUES = st.one_of(NUMBERS.map(str), st.booleans().map(str), st.sampled_from(SPECIAL),
                   st.text(st.characters(codec="utf-8", exclude_categories=("Cs",)), max_size=12))
ITEMS = st.one_of(st.tuples(st.sampled_from(KEYS), VALUES).map("=".join),
                  st.tuples(st.sampled_from(UNKNOWN), VALUES).map("=".join),
                  st.sampled_from(KEYS))  # no '=' at all


@settings(max_examples=30, deadline=None, database=None, suppress_health_check=[HealthCheck.too_slow])
@given(st.lists(ITEMS, min_size=1, max_size=4))
def test_random_overrides_give_a_config_or_a_one_line_config_error(overrides):
    try:
        cfg = load_config("bossfight_dynamic.yaml", overrides)
    except ConfigError as exc:
        msg = str(exc)
        assert msg and "\n" not in msg
        return
    validate(cfg)  # a config that loads is valid through and through
    assert 0 < cfg.algo.gamma <= 1 and cfg.env.num_envs % cfg.algo.num_minibatches == 0


# Overrides that are certainly wrong: unknown keys, wrong types, out-of-range numbers, bad choices.
BAD = st.one_of(
    st.tuples(st.sampled_from(UNKNOWN[:5]), VALUES).map("=".join),
    st.tuples(st.sampled_from(["env.num_envs", "algo.num_steps", "model.hidden_size", "seed"]),
              st.text(st.sampled_from("xyz!@#"), min_size=1, max_size=6)).map("=".join),
    st.integers(-10**6, 0).map(lambda v: f"model.num_basis={v}"),
    st.one_of(st.floats(max_value=0.0), st.floats(min_value=1.0001)).map(lambda v: f"algo.gamma={v}"),
    st.text(st.sampled_from("qwxz"), min_size=1, max_size=8).map(lambda v: f"env.game={v}"))


@settings(max_examples=3, deadline=None, database=None)
@given(BAD)
def test_cli_random_bad_override_exits_2_and_creates_nothing(bad):
    with tempfile.TemporaryDirectory() as tmp:
        tmp = Path(tmp)
        env = dict(os.environ, PYTHONPATH=str(ROOT))
        proc = subprocess.run([sys.executable, "-m", "src.train", "--config", "bossfight_dynamic.yaml",
                               f"logger.tracking_uri=sqlite:///{tmp}/mlflow.db", f"output_dir={tmp}/out", bad],
                              cwd=tmp, env=env, capture_output=True, text=True, timeout=120)
        assert proc.returncode == 2, (bad, proc.stderr[-2000:])
        lines = [line for line in proc.stderr.splitlines() if line.strip()]
        assert len(lines) == 1 and lines[0].startswith("error:"), (bad, proc.stderr[-2000:])
        assert list(tmp.iterdir()) == [], bad  # no db, no outputs, nothing in the working folder
