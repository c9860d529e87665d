"""Procgen state cloning (get_state / set_state through gym3's callmethod): bit-identical replay."""
import numpy as np
import pytest

from src.envs.procgen import PROCGEN_SPEC, ProcgenVecEnv


def _play(env, actions):
    out = []
    for a in actions:
        res = env.step(a)
        out.append((res.obs.copy(), res.reward.copy(), res.first.copy(), res.level_seed.copy()))
    return out


def test_restore_replays_bit_identically_in_another_env():
    env = ProcgenVecEnv("bossfight", num_envs=3, num_levels=5, start_level=10, distribution_mode="hard", seed=1)
    rng = np.random.default_rng(0)
    _play(env, rng.integers(0, 15, (7, 3)))
    snap = env.get_state()
    assert snap["game"].shape == (3,) and snap["obs"].shape == (3, 64, 64, 3)
    assert set(snap["level_seed"]) <= set(range(10, 15))
    actions = rng.integers(0, 15, (60, 3))
    first_pass = _play(env, actions)

    # a fresh env with other levels and another seed, each snapshot tiled twice
    other = ProcgenVecEnv("bossfight", num_envs=6, num_levels=3, start_level=500, distribution_mode="hard", seed=9)
    other.set_state_tiled(snap, 2)
    assert (other.observe().level_seed == np.repeat(snap["level_seed"], 2)).all()
    second_pass = _play(other, np.repeat(actions, 2, axis=1))
    for (o1, r1, f1, l1), (o2, r2, f2, l2) in zip(first_pass, second_pass):
        for copy in (0, 1):
            assert (o2[copy::2] == o1).all() and (r2[copy::2] == r1).all() and (f2[copy::2] == f1).all()
            assert (l2[copy::2] == l1).all()
    assert sum(r.sum() for _, r, _, _ in first_pass) != 0 or any(f.any() for _, _, f, _ in first_pass)

    # without the restore the same actions give other frames
    fresh = ProcgenVecEnv("bossfight", num_envs=3, num_levels=5, start_level=10, distribution_mode="hard", seed=2)
    assert any((o != f[0]).any() for (o, *_), f in zip(_play(fresh, actions), first_pass))
    with pytest.raises(ValueError, match="3 envs, this env 6"):
        other.set_state(snap)


def test_procgen_can_clone_and_its_runs_ask_for_monte_carlo_values_only_explicitly():
    from src.config import load_config
    from src.diagnostics import make_diagnostics
    from src.diagnostics.true_values import TrueValueCallback

    assert PROCGEN_SPEC.supports_cloning is True  # an honest capability, as multiscene's and navigation's
    cfg = load_config("coinrun_dynamic.yaml")
    assert not cfg.diagnostics.true_values and not any(isinstance(c, TrueValueCallback) for c in make_diagnostics(cfg))
    on = load_config("coinrun_dynamic.yaml", ["diagnostics.true_values=true", "algo.norm_reward=false"])
    assert any(isinstance(c, TrueValueCallback) for c in make_diagnostics(on))
