"""The multi-scene benchmark env: interface, horizon, designed value clusters, hidden scene, cloning."""
import numpy as np
import pytest
from omegaconf import OmegaConf

from src.errors import ConfigError
from src.config import load_config
from src.envs import env_seed, env_spec, make_env
from src.envs.multiscene import CENTER, MultiSceneVecEnv, index_state, tile_state

CFG = load_config("multiscene_dynamic.yaml")


def test_spec_shapes_and_level_seeds():
    spec = env_spec(CFG.env)
    assert spec.num_actions == 4 and spec.obs_shape == (16, 16, 3) and spec.supports_cloning
    env = make_env(CFG, "train", num_envs=64)
    obs = env.observe()
    assert obs.obs.shape == (64, 16, 16, 3) and obs.obs.dtype == np.uint8
    assert obs.first.all() and obs.reward.dtype == np.float32
    res = env.step(np.random.default_rng(0).integers(0, 4, 64))
    assert res.obs.shape == (64, 16, 16, 3) and res.obs.dtype == np.uint8 and res.reward.shape == (64,)
    m = CFG.env.multiscene
    assert ((0 <= res.level_seed) & (res.level_seed < m.num_scenes)).all()
    test_env = make_env(CFG, "test", num_envs=64)
    test = test_env.observe().level_seed
    assert ((m.num_scenes <= test) & (test < m.num_scenes + m.test_num_scenes)).all()
    # a scene is the same MDP in every env instance, whatever its split or seed
    assert (test_env.background[:m.num_scenes] == env.background).all()
    assert (test_env.cluster[:m.num_scenes] == env.cluster).all()


def test_episodes_end_exactly_at_the_horizon():
    env = make_env(CFG, "train", num_envs=8)
    H = CFG.env.multiscene.horizon
    scenes = env.observe().level_seed
    for t in range(1, 2 * H + 1):
        res = env.step(np.zeros(8, dtype=np.int64))
        assert res.first.all() == (t % H == 0) and res.first.any() == (t % H == 0)
        if t % H == 0:
            assert len(res.episodes) == 8 and all(e["length"] == H for e in res.episodes)
            assert [e["level_seed"] for e in res.episodes] == scenes.tolist()
            assert (env.t == 0).all() and (env.pos == CENTER).all()
            scenes = res.level_seed
        else:
            assert res.episodes == []


def test_true_values_form_the_designed_clusters_with_spread_inside():
    """Exact V(s_0, M) of the uniform policy: K well separated clusters, each with spread."""
    m = CFG.env.multiscene
    env = MultiSceneVecEnv(1, (0, m.num_scenes), m.num_clusters, m.horizon, m.obs_noise, m.cluster_gap,
                           m.cluster_std, m.goal_reward)
    v0 = np.array([env.scene_values_exact(s, CFG.algo.gamma)[0, CENTER, CENTER] for s in range(m.num_scenes)])
    clusters = [v0[env.cluster == k] for k in range(m.num_clusters)]
    assert len(clusters) == 3 and all(len(c) >= 20 for c in clusters)
    spreads = [c.std() for c in clusters]
    assert min(spreads) > 0.05  # variation inside each cluster
    means = np.sort([c.mean() for c in clusters])
    assert np.diff(means).min() > 4 * max(spreads)  # and clusters far apart
    assert all(c.max() - c.min() < np.diff(means).min() for c in clusters)


def test_observation_after_t0_does_not_depend_on_the_scene():
    env = make_env(CFG, "train", num_envs=2)
    a, b = 0, 1  # clusters 0 and 1
    assert env.cluster[a] != env.cluster[b] and env.background[a] != env.background[b]
    rng = np.random.default_rng(0)
    for _ in range(20):
        pos = rng.integers(0, 5, (1, 2))
        t = rng.integers(1, CFG.env.multiscene.horizon, 1)
        img_a = env.render(pos, t, np.array([a]), noise=False)
        img_b = env.render(pos, t, np.array([b]), noise=False)
        assert (img_a == img_b).all()
    # the t=0 cue names the cluster, not the scene
    start = np.full((1, 2), CENTER), np.zeros(1, dtype=np.int64)
    same_cluster = a + CFG.env.multiscene.num_clusters
    assert (env.render(*start, np.array([a]), noise=False) != env.render(*start, np.array([b]), noise=False)).any()
    assert (env.render(*start, np.array([a]), noise=False)
            == env.render(*start, np.array([same_cluster]), noise=False)).all()
    # with noise: the same RNG state gives the same observation whatever the scene
    state = env.rng.bit_generator.state
    noisy_a = env.render(pos, t, np.array([a]))
    env.rng.bit_generator.state = state
    assert (noisy_a == env.render(pos, t, np.array([b]))).all()
    assert (noisy_a != img_a).any()


def test_clone_restore_reproduces_the_future():
    a = make_env(CFG, "train", num_envs=6, seed_offset=1)
    rng = np.random.default_rng(3)
    for _ in range(11):
        a.step(rng.integers(0, 4, 6))
    state = a.get_state()
    b = make_env(CFG, "train", num_envs=6, seed_offset=2)
    b.set_state(state)
    assert (b.observe().obs == a.observe().obs).all()
    for _ in range(25):  # crosses an episode boundary: new scenes come from the cloned RNG, and the
        # finished episodes' returns include the steps before the clone
        actions = rng.integers(0, 4, 6)
        ra, rb = a.step(actions), b.step(actions)
        assert (ra.obs == rb.obs).all() and (ra.reward == rb.reward).all()
        assert (ra.first == rb.first).all() and (ra.level_seed == rb.level_seed).all()
        assert ra.episodes == rb.episodes
    with pytest.raises(ValueError):
        make_env(CFG, "train", num_envs=5).set_state(state)


def test_tile_and_index_state():
    env = make_env(CFG, "train", num_envs=3)
    env.step(np.array([0, 1, 2]))
    state = env.get_state()
    tiled = tile_state(state, 4)
    assert "rng" not in tiled and tiled["pos"].shape == (12, 2) and tiled["obs"].shape == (12, 16, 16, 3)
    assert (tiled["scene"] == np.repeat(state["scene"], 4)).all()
    assert (index_state(state, [2])["pos"] == state["pos"][2:]).all()


def test_config_accepts_multiscene_and_still_checks_procgen_games():
    assert CFG.env.name == "multiscene" and CFG.logger.experiment == "multiscene"
    assert not CFG.algo.norm_reward and CFG.algo.gamma <= 0.99
    for v in ("baseline", "dynamic", "control"):
        assert load_config(f"multiscene_{v}.yaml").model.critic == v
    with pytest.raises(ConfigError, match="env.game"):
        load_config("coinrun_dynamic.yaml", ["env.game=multiscene"])
    with pytest.raises(ConfigError, match="num_clusters"):
        load_config("multiscene_dynamic.yaml", ["env.multiscene.num_clusters=17"])
    with pytest.raises(ConfigError, match="env.multiscene.bogus"):
        load_config("multiscene_dynamic.yaml", ["env.multiscene.bogus=1"])


# ---- the regime knobs (docs/multiscene.md) ---------------------------------------------------------

def _knob_env(num_envs: int, scenes=(0, 64), **knobs) -> MultiSceneVecEnv:
    m = CFG.env.multiscene
    return MultiSceneVecEnv(num_envs, scenes, m.num_clusters, m.horizon, 0.0, m.cluster_gap, m.cluster_std,
                            m.goal_reward, seed=5, **knobs)


def _named_cluster(img: np.ndarray, num_clusters: int):
    """The cluster the cue band in row 0 names, or None where the row is dark."""
    lit = np.flatnonzero(img[0, :, 0] == 255)
    return None if not len(lit) else int(lit[0] // (16 // num_clusters))


@pytest.mark.parametrize("cue, delay, shown", [("start", 0, {0}), ("always", 0, set(range(16))),
                                                ("delayed", 3, {3}), ("none", 0, set())])
def test_the_cue_names_the_episodes_cluster_at_the_steps_its_mode_picks(cue, delay, shown):
    env = _knob_env(12, cue=cue, cue_delay=delay)
    obs = env.observe().obs
    for t in range(16):
        named = [_named_cluster(img, env.num_clusters) for img in obs]
        if t in shown:
            assert named == env.cluster[env.scene].tolist()
        else:
            assert named == [None] * 12
        obs = env.step(np.zeros(12, dtype=np.int64)).obs
    assert [_named_cluster(img, env.num_clusters) is not None for img in obs] == [0 in shown] * 12  # the next episode


def test_a_noisy_cue_names_a_uniform_cluster_with_its_probability_and_is_kept_for_the_episode():
    K = CFG.env.multiscene.num_clusters
    for p in (0.0, 0.6):
        env = _knob_env(4000, cue="always", cue_noise=p)
        own = env.cluster[env.scene]
        named = np.array([_named_cluster(img, K) for img in env.observe().obs])
        assert (named == env.cue).all()
        wrong = (named != own).mean()  # a uniform draw names the own cluster 1/K of the time
        assert abs(wrong - p * (K - 1) / K) < 4 * np.sqrt(p * (1 - p) / 4000) + 1e-9
        later = np.array([_named_cluster(img, K) for img in env.step(np.zeros(4000, dtype=np.int64)).obs])
        assert (later == named).all()  # one draw per episode, not per step


@pytest.mark.parametrize("knobs", [{}, {"reward_noise": 0.3}, {"goal_layout": "shared"},
                                   {"cue": "none", "cue_noise": 0.5}, {"cue": "delayed", "cue_delay": 5}])
def test_true_values_stay_exact_under_every_knob(knobs):
    """The uniform policy's mean discounted return from s_0 of a scene, over 4,000 episodes, agrees
    with scene_values_exact within 4 standard errors: the knobs change what the agent sees, or add
    zero-mean noise, but not the expected reward of a (scene, cell)."""
    gamma, n = CFG.algo.gamma, 4000
    for scene in (0, 1, 5):
        env = _knob_env(n, scenes=(scene, scene + 1), **knobs)
        rng, ret, discount = np.random.default_rng(scene), np.zeros(n), 1.0
        for _ in range(env.horizon):
            ret += discount * env.step(rng.integers(0, 4, n)).reward
            discount *= gamma
        exact = env.scene_values_exact(scene, gamma)[0, CENTER, CENTER]
        assert abs(ret.mean() - exact) < 4 * ret.std() / np.sqrt(n), (knobs, scene, ret.mean(), exact)


def test_reward_noise_is_zero_mean_with_its_std_and_a_shared_goal_is_one_cell_for_every_cluster():
    env = _knob_env(5000, reward_noise=0.2)
    res = env.step(np.zeros(5000, dtype=np.int64))
    noise = res.reward - env.reward(env.scene, env.pos)  # pos after the step; no episode ended
    assert abs(noise.mean()) < 0.02 and abs(noise.std() - 0.2) < 0.01
    shared = _knob_env(1, goal_layout="shared")
    assert (shared.goals == shared.goals[0]).all()
    per_cluster = _knob_env(1)
    assert len(np.unique(per_cluster.goals, axis=0)) == per_cluster.num_clusters
    goal = shared.goals[0][None]
    assert np.allclose([shared.reward(np.array([s]), goal)[0] - shared.background[s] for s in range(6)], shared.goal_reward)
    lit = shared._static_image()[..., 1] > 0
    assert lit.sum() == 4  # one 2x2 goal cell drawn


def test_a_cloned_state_keeps_the_episodes_cue():
    env = _knob_env(3, cue="delayed", cue_delay=4, cue_noise=1.0)
    env.step(np.zeros(3, dtype=np.int64))
    state = env.get_state()
    other = _knob_env(3, cue="delayed", cue_delay=4, cue_noise=1.0)
    other.set_state(state)
    assert (other.cue == env.cue).all() and (tile_state(state, 2)["cue"] == np.repeat(env.cue, 2)).all()
    for _ in range(4):
        a, b = env.step(np.ones(3, dtype=np.int64)), other.step(np.ones(3, dtype=np.int64))
        assert (a.obs == b.obs).all()
    fresh = _knob_env(2, cue_noise=1.0)
    fresh.set_state({k: state[k][:2] for k in ("pos", "scene", "t", "obs")})  # no cue given: the scenes' own
    assert (fresh.cue == fresh.cluster[state["scene"][:2]]).all()


@pytest.mark.parametrize("override, says", [
    ("env.multiscene.cue=sometimes", "env.multiscene.cue='sometimes' is not allowed; choose one of: start, always, delayed, none"),
    ("env.multiscene.cue_delay=16", "env.multiscene.cue_delay=16 must lie in 0..horizon-1=15"),
    ("env.multiscene.cue_noise=1.5", "env.multiscene.cue_noise=1.5 must lie in [0, 1]"),
    ("env.multiscene.reward_noise=-0.1", "env.multiscene.reward_noise=-0.1 must be >= 0"),
    ("env.multiscene.goal_layout=mixed", "env.multiscene.goal_layout='mixed' is not allowed; choose one of: per_cluster, shared"),
])
def test_bad_knob_values_are_refused_in_one_line(override, says):
    with pytest.raises(ConfigError) as info:
        load_config("multiscene_dynamic.yaml", [override])
    assert says in str(info.value) and "\n" not in str(info.value)


def test_the_family_is_built_from_the_env_section_alone():
    """from_config sees only the run's env section (here detached from the rest of the config):
    the same envs as make_env's, given make_env's seed."""
    alone = OmegaConf.create(OmegaConf.to_container(CFG.env, resolve=True))
    env = MultiSceneVecEnv.from_config(alone, "test", 6, seed=env_seed(CFG, "test"))
    ref = make_env(CFG, "test", num_envs=6)
    actions = np.random.default_rng(3).integers(0, 4, (20, 6))
    for a in actions:
        got, want = env.step(a), ref.step(a)
        assert (got.obs == want.obs).all() and (got.reward == want.reward).all()
        assert (got.level_seed == want.level_seed).all()


def test_one_levels_env_has_every_setting_of_the_run():
    """The true-value analyses play one scene at a time (`of_level`): with the run's cue, noise and
    goal layout, not the constructor's defaults, so that they measure the env that was trained on."""
    cfg = load_config("multiscene_dynamic.yaml", ["env.multiscene.cue=delayed", "env.multiscene.cue_delay=3",
                                                  "env.multiscene.cue_noise=0.25", "env.multiscene.reward_noise=0.5",
                                                  "env.multiscene.goal_layout=shared"])
    env = MultiSceneVecEnv.of_level(cfg.env, 5, num_envs=4, seed=1)
    assert env.scenes == (5, 6) and set(env.scene) == {5}
    assert (env.cue_mode, env.cue_delay, env.cue_noise, env.reward_noise) == ("delayed", 3, 0.25, 0.5)
    assert (env.goals == env.goals[0]).all()  # one goal for every cluster
    train = MultiSceneVecEnv.from_config(cfg.env, "train", 4, seed=1)
    assert (train.cue_mode, train.cue_delay, train.cue_noise, train.reward_noise) == \
        (env.cue_mode, env.cue_delay, env.cue_noise, env.reward_noise) and (train.goals == env.goals).all()
