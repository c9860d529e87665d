"""Config loading: base defaults, the 30 run files, overrides and one-line errors."""
import os
import re
import subprocess
import sys
from pathlib import Path

import pytest

from src.config.schema import CONFIG_DIR, GAMES, VARIANTS
from src.errors import ConfigError
from src.config import load_config

ROOT = Path(__file__).resolve().parent.parent


def test_coinrun_dynamic_has_base_defaults():
    cfg = load_config("coinrun_dynamic.yaml")
    assert cfg.env.game == "coinrun" and cfg.model.critic == "dynamic"
    assert cfg.env.name == "procgen"
    assert cfg.env.num_levels == 500
    assert cfg.env.start_level == 0
    assert cfg.env.distribution_mode == "hard"
    assert cfg.env.num_envs == 64
    assert cfg.model.num_basis == 6
    assert cfg.model.recurrent is True and cfg.model.rl2_inputs is True
    assert cfg.algo.num_steps == 256
    assert cfg.algo.update_epochs == 3
    assert cfg.algo.num_minibatches == 8
    assert cfg.algo.lr == pytest.approx(5e-4)
    assert cfg.algo.gamma == pytest.approx(0.999)
    assert cfg.algo.gae_lambda == pytest.approx(0.95)
    assert cfg.algo.clip_coef == pytest.approx(0.2)
    assert cfg.algo.ent_coef == pytest.approx(0.01)
    assert cfg.algo.vf_coef == pytest.approx(0.5)
    assert cfg.algo.max_grad_norm == pytest.approx(0.5)
    assert cfg.algo.adam_eps == pytest.approx(1e-5)
    assert cfg.seed == 0


def test_name_without_extension_resolves():
    assert load_config("caveflyer_control").env.game == "caveflyer"


@pytest.mark.parametrize("game", GAMES)
def test_all_run_configs_load(game):
    assert set(GAMES) == {"coinrun", "caveflyer", "plunder", "bigfish", "jumper", "chaser",
                          "climber", "dodgeball", "fruitbot", "bossfight"}
    assert VARIANTS == ("baseline", "dynamic", "control")
    for variant in VARIANTS:
        name = f"{game}_{variant}.yaml"
        assert (CONFIG_DIR / name).is_file(), name
        cfg = load_config(name)
        assert cfg.env.game == game, name
        assert cfg.model.critic == variant, name
        assert cfg.env.num_levels == 500 and cfg.env.num_envs == 64, name


def test_overrides_apply():
    cfg = load_config("coinrun_dynamic.yaml", ["trainer.total_steps=20000", "env.num_envs=8",
                                               "algo.num_steps=32", "model.num_basis=6", "seed=3"])
    assert cfg.trainer.total_steps == 20000
    assert cfg.env.num_envs == 8
    assert cfg.algo.num_steps == 32
    assert cfg.model.num_basis == 6
    assert cfg.seed == 3
    assert cfg.env.game == "coinrun"  # the rest is untouched


@pytest.mark.parametrize("override, key", [("env.bogus=1", "env.bogus"),
                                           ("algo.lrr=1", "algo.lrr"),
                                           ("bogus=1", "bogus")])
def test_unknown_key_is_a_one_line_error_naming_it(override, key):
    with pytest.raises(ConfigError) as info:
        load_config("coinrun_dynamic.yaml", [override])
    msg = str(info.value)
    assert "\n" not in msg.strip()
    assert key in msg


def test_wrong_type_names_the_key():
    with pytest.raises(ConfigError) as info:
        load_config("coinrun_dynamic.yaml", ["env.num_envs=abc"])
    msg = str(info.value)
    assert "\n" not in msg.strip()
    assert "env.num_envs" in msg


def test_bad_choice_names_allowed_values():
    with pytest.raises(ConfigError) as info:
        load_config("coinrun_dynamic.yaml", ["model.critic=foo"])
    msg = str(info.value)
    assert "\n" not in msg.strip()
    assert "model.critic" in msg and "foo" in msg
    for allowed in ("baseline", "dynamic", "control"):
        assert allowed in msg


def test_num_envs_must_divide_into_minibatches():
    with pytest.raises(ConfigError, match="num_minibatches"):
        load_config("coinrun_dynamic.yaml", ["env.num_envs=12"])
    assert load_config("coinrun_dynamic.yaml",
                       ["env.num_envs=12", "algo.num_minibatches=4"]).env.num_envs == 12
    with pytest.raises(ConfigError, match="algo.num_workers=6 must be divisible by algo.num_minibatches=4"):
        load_config("navigation_a2c.yaml", ["algo.num_workers=6", "algo.num_minibatches=4"])
    # A3C's and SAVN's workers take no minibatches: any worker count
    for config in ("navigation_a3c.yaml", "navigation_savn.yaml"):
        assert load_config(config, ["algo.num_workers=5", "algo.num_minibatches=4"]).algo.num_workers == 5


def test_missing_config_name():
    with pytest.raises(ConfigError) as info:
        load_config("no_such_config.yaml")
    assert "no_such_config" in str(info.value)
    assert "\n" not in str(info.value).strip()


def test_override_without_equals_sign():
    with pytest.raises(ConfigError, match="key=value"):
        load_config("coinrun_dynamic.yaml", ["env.num_envs"])


def test_yaml_path_outside_configs(tmp_path):
    path = tmp_path / "my_run.yaml"
    path.write_text("env:\n  game: jumper\n  num_envs: 4\nmodel:\n  critic: control\n"
                    "algo:\n  num_minibatches: 2\n")
    cfg = load_config(str(path))
    assert cfg.env.game == "jumper" and cfg.model.critic == "control"
    assert cfg.env.num_envs == 4 and cfg.algo.num_minibatches == 2
    assert cfg.algo.gamma == pytest.approx(0.999)  # schema default for the rest


def test_yaml_outside_configs_with_unknown_key(tmp_path):
    path = tmp_path / "bad.yaml"
    path.write_text("env:\n  colour: red\n")
    with pytest.raises(ConfigError, match="env.colour"):
        load_config(str(path))


@pytest.mark.parametrize("where", ["repo", "empty_dir"])
def test_cli_bad_key_exits_2_with_one_line_and_creates_nothing(tmp_path, where):
    """Rejected before any MLflow store, run directory or checkpoint is made.

    "repo" runs from the repository root as a user would; "empty_dir" runs from an empty
    folder (src importable through PYTHONPATH), so that any file written to a relative default
    location (mlruns/, outputs/, lightning_logs/) would show up there.
    """
    db, out = tmp_path / "x.db", tmp_path / "out"
    cwd = ROOT
    env = dict(os.environ)
    if where == "empty_dir":
        cwd = tmp_path / "cwd"
        cwd.mkdir()
        env["PYTHONPATH"] = os.pathsep.join(filter(None, [str(ROOT), env.get("PYTHONPATH")]))
    proc = subprocess.run(
        [sys.executable, "-m", "src.train", "--config", "coinrun_dynamic.yaml",
         f"logger.tracking_uri=sqlite:///{db}", f"output_dir={out}", "env.bogus=1"],
        cwd=cwd, env=env, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("error:")
    assert "env.bogus" in lines[0]
    assert not db.exists() and not out.exists()
    assert [p.name for p in tmp_path.iterdir()] == ([] if where == "repo" else ["cwd"])
    if where == "empty_dir":
        assert list(cwd.iterdir()) == []


# ---- ranges and messages (reliability) -------------------------------------------------------
@pytest.mark.parametrize("override, fragments", [
    ("model.num_basis=0", ["model.num_basis=0", "must be > 0"]),
    ("algo.gamma=0", ["algo.gamma=0", "(0, 1]"]),
    ("algo.gamma=1.5", ["algo.gamma=1.5", "(0, 1]"]),
    ("algo.gamma=nan", ["algo.gamma=nan", "(0, 1]"]),
    ("algo.gae_lambda=-0.1", ["algo.gae_lambda", "[0, 1]"]),
    ("env.num_envs=6", ["env.num_envs=6", "algo.num_minibatches=8", "allowed algo.num_minibatches: 1, 2, 3, 6"]),
    ("env.game=pong", ["env.game='pong'", "coinrun", "bossfight", "starpilot"]),
    ("env.distribution_mode=memory", ["env.distribution_mode='memory'", "env.game='coinrun'", "caveflyer", "maze"]),
    ("env.distribution_mode=exploration", ["exploration", "not supported"]),
    ("env.num_levels=2147483647", ["2**31"]),
    ("seed=-1", ["seed=-1", "[0, 2000000]"]),
    ("algo.clip_coef=0", ["algo.clip_coef=0", "> 0"]),
    ("algo.ent_coef=-1", ["algo.ent_coef=-1", ">= 0"]),
    ("env.num_envs=abc", ["env.num_envs", "expected int"]),
    ("model.recurrent=maybe", ["model.recurrent", "expected bool"]),
    ("env.test_start_level=x", ["env.test_start_level", "expected null or int"]),
    ("model.channels=[a,b,c]", ["model.channels", "three positive ints"]),
    ("env.num_envs=${nope}", ["env.num_envs", "nope"]),
    ("seed=${oc.env:HOME}", ["seed", "expected int"]),
    ("env.game={", ["env.game={"]),
    ("output_dir=' '", ["output_dir", "non-empty"]),
    ("logger.tracking_uri=ftp://host/x", ["logger.tracking_uri", "sqlite://", "http://"]),
    ("trainer.callbacks=[3]", ["trainer.callbacks[0]", "_target_: package.module.Class"]),
    ("trainer.callbacks=[{at: 1}]", ["trainer.callbacks[0]", "_target_"]),
])
def test_out_of_range_values_are_one_line_errors_naming_key_and_allowed(override, fragments):
    with pytest.raises(ConfigError) as info:
        load_config("coinrun_dynamic.yaml", [override])
    msg = str(info.value)
    assert "\n" not in msg
    for fragment in fragments:
        assert fragment in msg, (override, msg)


def test_boundary_values_are_accepted():
    cfg = load_config("coinrun_dynamic.yaml", ["algo.gamma=1.0", "algo.gae_lambda=0", "model.num_basis=1",
                                               "env.num_envs=6", "algo.num_minibatches=3", "seed=2000000"])
    assert cfg.algo.gamma == 1.0 and cfg.model.num_basis == 1
    assert load_config("dodgeball_dynamic.yaml", ["env.distribution_mode=memory"]).env.distribution_mode == "memory"
    cfg = load_config("coinrun_dynamic.yaml", ["trainer.callbacks=[{_target_: tests.helpers.faults.InjectNaN, at_update: 3}]"])
    assert cfg.trainer.callbacks[0].at_update == 3


def test_dotted_tag_overrides_become_mlflow_tag_names():
    from src.runtime.tracking import run_tags

    cfg = load_config("coinrun_baseline.yaml", ["logger.tags.mlflow.parentRunId=abc123", "logger.tags.sweep_cell=2"])
    tags = run_tags(cfg)
    assert tags["mlflow.parentRunId"] == "abc123" and tags["sweep_cell"] == "2" and "mlflow" not in tags
    with pytest.raises(ConfigError, match="logger.tags.a.b c!"):
        load_config("coinrun_baseline.yaml", ["logger.tags.a.b c!=1"])


@pytest.mark.parametrize("override, fragments", [
    ("algo.update_steps=-1", ["algo.update_steps=-1", ">= 0"]),
    ("algo.norm_reward=true", ["a3c", "algo.norm_reward=false"]),
    ("trainer.devices=2", ["algo.name=a3c", "devices", "must be 1"]),
    ("algo.worker_threads=0", ["algo.worker_threads=0", "> 0"]),
])
def test_a3c_settings_are_checked_in_one_line(override, fragments):
    with pytest.raises(ConfigError) as info:
        load_config("navigation_small.yaml", [override])
    assert "\n" not in str(info.value) and all(f in str(info.value) for f in fragments), str(info.value)


@pytest.mark.parametrize("override, fragments", [
    ("env.name=multiscene", ["algo.name=savn", "env.name must be navigation"]),
    ("algo.num_steps=10", ["algo.num_steps=10", "env.navigation.train_max_steps=30", "whole episodes"]),
    ("algo.savn.adapt_every=0", ["algo.savn.adapt_every=0", "1..", "SAVN: 6"]),
    ("algo.savn.gradient_limit=-1", ["algo.savn.gradient_limit=-1", ">= 0"]),
    ("algo.savn.inner_lr=-0.1", ["algo.savn.inner_lr=-0.1", ">= 0"]),
    ("algo.savn.bogus=1", ["algo.savn.bogus", "allowed keys here", "adapt_every"]),
    ("trainer.devices=2", ["algo.name=savn", "devices", "must be 1"]),
])
def test_savn_settings_are_checked_in_one_line(override, fragments):
    with pytest.raises(ConfigError) as info:
        load_config("navigation_dynamic_savn.yaml", [override])
    assert "\n" not in str(info.value) and all(f in str(info.value) for f in fragments), str(info.value)


def test_a3c_update_length_sets_the_number_of_updates():
    from src.config.schema import steps_per_update, updates_for

    cfg = load_config("navigation_small.yaml", ["trainer.total_steps=5001"])
    assert (steps_per_update(cfg), updates_for(cfg)) == (2000, 3)
    cfg = load_config("navigation_small.yaml", ["algo.update_steps=0", "trainer.total_steps=400"])
    assert (steps_per_update(cfg), updates_for(cfg)) == (40, 10)  # num_workers x num_steps


def test_a_bad_command_line_fails_before_torch_lightning_or_mlflow_are_imported():
    code = ("import sys; from src.train import main; rc = main(['--config', 'coinrun_dynamic.yaml', 'env.bogus=1']); "
            "print(rc, sorted(m for m in ('torch', 'lightning', 'mlflow') if m in sys.modules))")
    proc = subprocess.run([sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert proc.stdout.split("\n")[0] == "2 []", (proc.stdout, proc.stderr[-2000:])


@pytest.mark.parametrize("config,override,says", [
    ("multiscene_dynamic.yaml", "model.alpha_temperature=0", "model.alpha_temperature=0.0 must be > 0"),
    ("multiscene_dynamic.yaml", "model.alpha_init_gain=-1", "model.alpha_init_gain=-1.0 must be >= 0"),
    ("multiscene_dynamic.yaml", "model.mu_bias_spread=nan", "model.mu_bias_spread=nan must be >= 0"),
    ("multiscene_dynamic.yaml", "algo.critic_lr_scale=0", "algo.critic_lr_scale=0.0 must be > 0"),
    ("multiscene_dynamic.yaml", "algo.balance_coef=-0.1", "algo.balance_coef=-0.1 must be >= 0"),
    ("multiscene_baseline.yaml", "algo.balance_coef=0.1", "applies to the dynamic critic only; model.critic is 'baseline'"),
    ("multiscene_control.yaml", "model.mu_bias_spread=1", "applies to the dynamic critic only"),
    ("navigation_dynamic_a3c.yaml", "model.alpha_init_gain=1", "do not apply to the navigation agent"),
    ("navigation_dynamic_a3c.yaml", "algo.critic_lr_scale=2", "algo.name=a3c takes neither"),
])
def test_the_dynamic_critics_open_choices_are_checked_where_they_apply(config, override, says):
    with pytest.raises(ConfigError, match=re.escape(says)):
        load_config(config, [override])
    load_config("multiscene_dynamic.yaml", ["model.alpha_init_gain=1", "model.mu_bias_spread=0.5",
                                            "model.alpha_temperature=2", "algo.critic_lr_scale=3", "algo.balance_coef=0.1"])
    load_config("multiscene_baseline.yaml", ["algo.critic_lr_scale=3"])  # every critic head has its rate


def test_true_values_with_a_normalised_reward_are_refused_in_one_line():
    # V-hat trained on r/sigma against Monte Carlo values of r would mix units in every variance/* metric
    with pytest.raises(ConfigError, match="diagnostics.true_values=true .* set algo.norm_reward=false") as err:
        load_config("coinrun_dynamic.yaml", ["diagnostics.true_values=true"])
    assert "\n" not in str(err.value)
    assert load_config("coinrun_dynamic.yaml", ["diagnostics.true_values=true", "algo.norm_reward=false"]).diagnostics.true_values
    assert load_config("multiscene_dynamic.yaml").diagnostics.true_values  # multiscene trains on raw rewards


def test_the_cleanrl_config_is_ppo_procgens_defaults():
    # cleanrl 1.2.0's cleanrl/ppo_procgen.py: its argparse defaults, its ProcgenEnv(num_levels=0, start_level=0,
    # distribution_mode="easy"), NormalizeReward(gamma=args.gamma), reward clip 10, Adam eps 1e-5, no lr annealing
    cfg = load_config("starpilot_cleanrl.yaml")
    e, a = cfg.env, cfg.algo
    assert (e.game, e.distribution_mode, e.num_levels, e.start_level, e.num_envs) == ("starpilot", "easy", 0, 0, 64)
    assert (cfg.model.recurrent, cfg.model.critic, cfg.model.channels) == (False, "baseline", [16, 32, 32])
    assert (a.name, a.num_steps, a.update_epochs, a.num_minibatches, a.lr, a.adam_eps) == ("ppo", 256, 3, 8, 5e-4, 1e-5)
    assert (a.gamma, a.gae_lambda, a.clip_coef, a.clip_vloss, a.ent_coef, a.vf_coef, a.max_grad_norm, a.norm_adv) == \
        (0.999, 0.95, 0.2, True, 0.01, 0.5, 0.5, True)
    assert (a.norm_reward, a.reward_norm_gamma) == (True, 0.999)
    assert load_config("starpilot_cleanrl.yaml", ["model.recurrent=true", "model.critic=dynamic"]).model.rl2_inputs


def test_zero_levels_is_procgens_unlimited_and_a_negative_count_is_refused():
    assert load_config("coinrun_baseline.yaml", ["env.num_levels=0"]).env.num_levels == 0
    with pytest.raises(ConfigError, match=r"env.num_levels=-1 must be >= 0 \(0: Procgen's unlimited levels\)"):
        load_config("coinrun_baseline.yaml", ["env.num_levels=-1"])


def test_an_integer_past_int64_is_refused_in_one_line():
    with pytest.raises(ConfigError, match=r"trainer.total_steps=99999999999999999999 is past what a run can count"):
        load_config("multiscene_dynamic.yaml", ["trainer.total_steps=99999999999999999999"])
    with pytest.raises(ConfigError, match=r"model.channels\[1\]=.* is past what a run can count"):
        load_config("multiscene_dynamic.yaml", ["model.channels=[8,99999999999999999999,16]"])
    assert load_config("multiscene_dynamic.yaml", [f"trainer.total_steps={2**63 - 1}"]).trainer.total_steps == 2**63 - 1
