"""The env-family table (src/config/families.py): each entry's facts hold for its env module and
configs, and a family added to the table alone is made, built, validated and sized like the others."""
from __future__ import annotations

import pytest

from src.config import load_config
from src.config.families import FAMILIES, PROCGEN_EPISODE_CAP, family_spec, reports_success
from src.config.schema import final_episodes
from src.envs import env_spec, eval_splits, family_class, make_env
from src.envs.base import VecEnv
from src.errors import ConfigError
from src.models.build import build_agent
from src.run import memory
from nav_tiny import tiny_overrides as nav_overrides, write_tiny_data_dir

CONFIGS = {"procgen": "coinrun_dynamic.yaml", "multiscene": "multiscene_dynamic.yaml",
           "navigation": "navigation_dynamic_a3c.yaml"}


def test_every_family_has_a_config_here_and_its_vec_env_class():
    assert set(CONFIGS) == set(FAMILIES)
    for name, spec in FAMILIES.items():
        cfg = load_config(CONFIGS[name])
        assert family_spec(cfg) is spec and family_spec(cfg.env) is spec and family_spec(name) is spec
        assert issubclass(family_class(cfg.env), VecEnv)
        assert spec.section is None or spec.section in cfg.env
        assert eval_splits(cfg) == (("val", "test") if "val" in spec.splits else ("train", "test"))


def test_the_facts_each_family_states():
    procgen, multiscene, nav = (load_config(CONFIGS[n]) for n in ("procgen", "multiscene", "navigation"))
    assert memory.eval_episode_cap(procgen) == PROCGEN_EPISODE_CAP == 1000
    assert memory.eval_episode_cap(multiscene) == multiscene.env.multiscene.horizon == 16
    assert memory.eval_episode_cap(nav) == max(nav.env.navigation.eval_max_steps,
                                               *nav.env.navigation.eval_max_steps_by_room.values())
    assert final_episodes(nav) == len(nav.env.navigation.room_types) * nav.env.navigation.eval_episodes_per_room
    assert final_episodes(procgen) == (procgen.eval.final_num_episodes or procgen.eval.num_episodes)
    assert [n for n, f in FAMILIES.items() if not f.impala_agent] == ["navigation"]
    assert [n for n, f in FAMILIES.items() if f.designed_scenes] == ["multiscene"]
    assert reports_success("navigation") and not reports_success("procgen") and not reports_success("no such family")
    assert family_spec(procgen).training_levels(procgen.env) == (0, 500)
    assert family_class(nav.env).missing_data(nav.env) in (None, "env.navigation.data_dir")
    assert family_class(procgen.env).missing_data(procgen.env) is None


def test_an_unknown_family_is_a_one_line_error_that_lists_the_table():
    with pytest.raises(ConfigError, match=r"env.name='atari' is not allowed; choose one of: procgen, multiscene, navigation"):
        load_config("coinrun_dynamic.yaml", ["env.name=atari"])
    with pytest.raises(ValueError, match="choose one of: procgen, multiscene, navigation"):
        family_spec("atari")


def test_a_family_added_to_the_table_alone_is_made_built_validated_and_sized(monkeypatch, tmp_path):
    """One table entry (here the multi-scene module under a new name) is all the other files need:
    the config allows it, the env registry makes it, the model builder builds its agent, evaluation
    picks its splits, the memory preflight sizes it, and no comparison of names stands in the way."""
    monkeypatch.setitem(FAMILIES, "toy", FAMILIES["multiscene"])
    cfg = load_config("multiscene_dynamic.yaml", ["env.name=toy", "env.num_envs=4"])
    env = make_env(cfg, "test", num_envs=2)
    assert env.observe().obs.shape == (2, *env_spec(cfg.env).obs_shape)
    assert build_agent(cfg).num_actions == env.spec.num_actions
    assert eval_splits(cfg) == ("train", "test") and memory.eval_episode_cap(cfg) == 16
    assert memory.estimate(cfg)["parts"]
    write_tiny_data_dir(tmp_path / "scenes")  # and navigation's facts under another name, with SAVN's model
    monkeypatch.setitem(FAMILIES, "rooms", FAMILIES["navigation"])
    nav = load_config("navigation_dynamic_savn.yaml", [*nav_overrides(tmp_path / "scenes"), "env.name=rooms"])
    assert eval_splits(nav) == ("val", "test") and not family_spec(nav).impala_agent
