"""Each family's picture of its state: Procgen's large render, the multi-scene grid, the navigation map."""
import numpy as np
import torch

from src.config import load_config
from src.diagnostics import video
from src.diagnostics.pictures import compact, picture
from src.diagnostics.recording import record_episodes
from src.envs import make_env
from src.models.build import build_agent
from nav_tiny import tiny_overrides, write_tiny_data_dir


def test_procgen_renders_its_large_frame_without_changing_the_game():
    cfg = load_config("coinrun_baseline.yaml", ["env.num_threads=1"])
    plain, rendered = (make_env(cfg, "train", num_envs=2, seed_offset=1, render=r) for r in (False, True))
    try:
        actions = np.random.default_rng(0).integers(0, 15, (60, 2))
        for a in actions:
            p, r = plain.step(a), rendered.step(a)
            np.testing.assert_array_equal(p.obs, r.obs)
            np.testing.assert_array_equal(p.level_seed, r.level_seed)
        view = rendered.view(1)
        assert view["frame"].shape == (512, 512, 3) and view["level_seed"] == int(r.level_seed[1])
        assert plain.view(1)["frame"].shape == (64, 64, 3)
        small = compact("procgen", view, 96)
        assert picture("procgen", [small], 0, 96).size == (96, 96)
    finally:
        plain.close()
        rendered.close()


def test_multiscene_picture_shows_the_cue_only_where_the_env_shows_it():
    cfg = load_config("multiscene_baseline.yaml", ["env.multiscene.cue=delayed", "env.multiscene.cue_delay=2"])
    env = make_env(cfg, "train", num_envs=1)
    views = []
    for _ in range(4):
        views.append(env.view(0))
        env.step(np.array([0]))
    assert [v["cue"] is not None for v in views] == [False, False, True, False]
    assert views[2]["cue"] == views[2]["cluster"]
    tops = [np.asarray(picture("multiscene", views, t, 128))[2:12].mean() for t in range(4)]
    assert tops[2] > 150 > max(tops[0], tops[1], tops[3])  # the light cue banner


class DoneInView(torch.nn.Module):
    """The real agent, but it says Done exactly when the target is in view (the tiny scene's
    features name their state) and never otherwise: its episodes end in view or at the cap."""

    def __init__(self, agent, scenes):
        super().__init__()
        self.agent, self.visible, self.embeddings = agent, torch.from_numpy(scenes.visible), torch.from_numpy(scenes.embeddings)

    def initial_state(self, *args, **kwargs):
        return self.agent.initial_state(*args, **kwargs)

    def forward(self, obs, *args):
        out = dict(self.agent(obs, *args))
        state = obs["features"][..., 0, 0, 0].long()                              # [1, B]
        target = (obs["target"] @ self.embeddings.T).argmax(-1)                   # [1, B]
        logits = out["logits"].clone()
        logits[..., 5] = torch.where(self.visible[state, target], 50.0, -50.0)
        return {**out, "logits": logits}


def test_navigation_successes_end_in_view_of_the_target(tmp_path):
    write_tiny_data_dir(tmp_path / "nav")
    cfg = load_config("navigation_a3c.yaml", tiny_overrides(tmp_path / "nav") + ["model.critic=dynamic"])
    torch.manual_seed(0)
    env = make_env(cfg, "val", num_envs=1)
    agent = DoneInView(build_agent(cfg), env.set)
    episodes = list(record_episodes(agent, cfg, "val", 40, seed_offset=0, size=128))
    assert len(episodes) == 40
    successes = [e for e in episodes if e.record["success"]]
    assert successes and len(successes) < len(episodes)
    for ep in episodes:
        last = ep.views[-1]
        assert last["visible"] == ep.record["success"] == (ep.action[-1] == 5)
        assert ep.record["success"] or ep.length == last["cap"]
        if ep.record["success"]:
            assert ep.action[-1] == 5 and ep.outcome().startswith("success, SPL")
            assert (last["x"], last["z"]) in {tuple(p) for p in last["layout"]["seen_from"]}
        assert [v["t"] for v in ep.views] == list(range(ep.length))
    ep = successes[0]
    frames = video.frames(ep, "navigation", 128)
    assert len(frames) == ep.length
    last = np.asarray(frames[-1].convert("RGB"))[:128]
    assert ((last == (220, 0, 0)).all(-1)).sum() > 5  # the agent, drawn on the map


def test_savn_records_through_its_episode_policy_and_is_left_as_it_was(tmp_path):
    write_tiny_data_dir(tmp_path / "nav")
    cfg = load_config("navigation_dynamic_savn.yaml", tiny_overrides(tmp_path / "nav"))
    torch.manual_seed(0)
    agent = build_agent(cfg)
    before = {k: v.clone() for k, v in agent.state_dict().items()}
    episodes = list(record_episodes(agent, cfg, "val", 3, seed_offset=0, size=64))
    assert len(episodes) == 3 and all(e.alpha.shape == (e.length, cfg.model.num_basis) for e in episodes)
    assert all(torch.equal(before[k], v) for k, v in agent.state_dict().items())
    assert agent.training
