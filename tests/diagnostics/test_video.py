"""Episode videos: one frame per step, and the strip draws the numbers the agent computed."""
import json

import numpy as np
import pytest
import torch
from PIL import Image

from src.config import load_config
from src.diagnostics import video
from src.diagnostics.recording import record_episodes
from src.envs import env_seed, make_env
from src.runtime.progress import RunHooks
from src.models.build import build_agent
from src.rollout.evaluation import EvaluationStopped
from src.envs.obs import obs_from_numpy

OVERRIDES = ["model.num_basis=3", "eval.video_size=96"]


def _agent(critic: str, sharpen: bool = True):
    cfg = load_config(f"multiscene_{critic}.yaml", OVERRIDES)
    torch.manual_seed(0)
    agent = build_agent(cfg)
    if critic == "dynamic" and sharpen:  # alpha far from uniform and changing along the episode
        with torch.no_grad():
            agent.critic.alpha_logits.weight.normal_(0.0, 20.0)
    return cfg, agent


def _read(path):
    """The GIF's frames as RGB arrays."""
    im = Image.open(path)
    frames = []
    for i in range(im.n_frames):
        im.seek(i)
        frames.append(np.asarray(im.convert("RGB")))
    return frames


def _colour_rows(strip: np.ndarray, rgb) -> tuple[np.ndarray, np.ndarray]:
    return np.nonzero((strip == np.array(rgb, dtype=np.uint8)).all(-1))


def test_the_video_draws_the_recorded_value_and_alpha_at_every_step(tmp_path):
    cfg, agent = _agent("dynamic")
    size = cfg.eval.video_size
    ep = next(record_episodes(agent, cfg, "train", 1, seed_offset=7, size=size))
    assert ep.length == cfg.env.multiscene.horizon == len(ep.views) == len(ep.value) == len(ep.alpha)
    assert ep.alpha.std(0).max() > 0.05  # the sharpened alpha moves: the bars are worth reading
    path = tmp_path / "ep.gif"
    assert video.write_gif(ep, "multiscene", path, size, fps=10) == ep.length
    frames = _read(path)
    assert len(frames) == ep.length
    lo, hi = video.value_range(ep.value)
    first, last = video.plot_columns(size, with_alpha=True)
    bars = video.alpha_columns(size, 3)
    for t, frame in enumerate(frames):
        assert frame.shape == (size + video.STRIP_HEIGHT, size, 3)
        strip = frame[size:]
        rows, cols = _colour_rows(strip, video.STRIP_PALETTE[video.RED])  # the value marker, 5x5
        assert len(rows) == 25, t
        y, x = rows.mean(), cols.mean()
        assert x == pytest.approx(video.step_column(t, ep.length, first, last), abs=0.01)
        drawn = lo + (1 - (y - video.STRIP_TOP) / (video.STRIP_PLOT - 1)) * (hi - lo)
        assert drawn == pytest.approx(ep.value[t], abs=0.51 * (hi - lo) / (video.STRIP_PLOT - 1)), t
        for i, (x0, x1) in enumerate(bars):
            rgb = video.STRIP_PALETTE[video.BASIS + i]
            column = strip[video.STRIP_TOP:video.STRIP_TOP + video.STRIP_PLOT, (x0 + x1) // 2]
            height = int((column == np.array(rgb, dtype=np.uint8)).all(-1).sum())
            assert height / video.STRIP_PLOT == pytest.approx(ep.alpha[t, i], abs=0.51 / video.STRIP_PLOT), (t, i)


def test_the_recorded_values_are_the_agents_own_on_that_episode():
    """Replay the recorded actions in a fresh env with the same seed and run the agent over the
    whole episode as one sequence (not step by step, as recording did): same V_hat and alpha."""
    cfg, agent = _agent("dynamic")
    ep = next(record_episodes(agent, cfg, "train", 1, seed_offset=3, size=64))
    env = make_env(cfg, "train", num_envs=1, seed_offset=3)
    res, obs, firsts, rewards = env.observe(), [], [], [0.0]
    for a in ep.action:
        obs.append(res.obs)
        firsts.append(res.first)
        res = env.step(np.array([a]))
        rewards.append(float(res.reward[0]))
    assert res.episodes and res.episodes[0]["level_seed"] == ep.level_seed
    np.testing.assert_allclose(rewards[1:], ep.reward, rtol=0, atol=1e-6)
    T = ep.length
    prev_action = torch.tensor([0, *ep.action[:-1]]).view(T, 1)
    with torch.no_grad():
        agent.eval()
        out = agent(obs_from_numpy(np.concatenate(obs)).unsqueeze(1), prev_action,
                    torch.tensor(rewards[:T], dtype=torch.float32).view(T, 1),
                    torch.from_numpy(np.concatenate(firsts)).view(T, 1), agent.initial_state(1))
    np.testing.assert_allclose(out["value"][:, 0].numpy(), ep.value, rtol=0, atol=1e-5)
    np.testing.assert_allclose(out["alpha"][:, 0].numpy(), ep.alpha, rtol=0, atol=1e-5)


def test_a_baseline_video_has_no_alpha_and_its_json_holds_the_drawn_numbers(tmp_path):
    cfg, agent = _agent("baseline")
    ep = next(record_episodes(agent, cfg, "test", 1, seed_offset=0, size=64))
    summary = ep.summary()
    assert ep.alpha is None and "alpha" not in summary
    assert summary["length"] == len(summary["value"]) == len(summary["reward"]) == ep.length
    assert summary["record"]["return"] == pytest.approx(sum(summary["reward"]), abs=1e-4)
    assert json.loads(json.dumps(summary)) == summary
    assert video.write_gif(ep, "multiscene", tmp_path / "b.gif", 64, fps=5) == ep.length


def test_recording_plays_the_same_episodes_with_the_same_seed():
    cfg, agent = _agent("dynamic")
    a = [(e.level_seed, e.action.tolist()) for e in record_episodes(agent, cfg, "train", 2, seed_offset=5, size=64)]
    b = [(e.level_seed, e.action.tolist()) for e in record_episodes(agent, cfg, "train", 2, seed_offset=5, size=64)]
    assert a == b and len(a) == 2


class _Client:
    def __init__(self):
        self.logged = []

    def log_artifact(self, run_id, path, artifact_path):
        self.logged.append((artifact_path, path.rsplit("/", 1)[-1]))

    def log_text(self, run_id, text, path):
        self.logged.append((path.rsplit("/", 1)[0], path.rsplit("/", 1)[-1]))


def test_log_videos_logs_a_gif_and_its_json_per_episode_and_split():
    cfg, agent = _agent("dynamic")
    client = _Client()
    done = video.log_videos(client, "run", agent, cfg, "final", 2)
    assert done["episodes"] == 4 and done["frames"] == 4 * cfg.env.multiscene.horizon and done["seconds"] > 0
    names = sorted(name for _, name in client.logged)
    assert len(names) == 8 and {p for p, _ in client.logged} == {"videos/final"}
    assert [n.split("_level")[0] for n in names if n.endswith(".gif")] == \
        ["test_episode0", "test_episode1", "train_episode0", "train_episode1"]


def test_a_signal_stops_recording_before_the_episode_is_logged():
    cfg, agent = _agent("dynamic")
    client, calls, details = _Client(), [], []

    def stop():
        calls.append(1)
        return len(calls) > cfg.env.multiscene.horizon + 3  # in the test split's episodes (after train's 16 steps)

    with pytest.raises(EvaluationStopped):
        video.log_videos(client, "run", agent, cfg, "final", 2, RunHooks(tick=lambda detail=None: details.append(detail),
                                                                        stopping=stop))
    assert details[0] == "video train 0/2 episodes" and "video test 0/2 episodes" in details  # the progress lines' detail
    assert sorted(name.split("_level")[0] for _, name in client.logged) == ["train_episode0"] * 2 + ["train_episode1"] * 2


def test_the_video_env_seed_is_apart_from_evaluations():
    cfg = load_config("multiscene_dynamic.yaml", [])
    evaluation = {env_seed(cfg, s, 10_000 + k) for s in ("train", "test") for k in range(1000)}
    assert not evaluation & {env_seed(cfg, s, video.VIDEO_SEED_OFFSET) for s in ("train", "test")}


def test_envs_recorded_side_by_side_each_give_their_first_episodes():
    cfg, agent = _agent("dynamic")
    episodes = list(record_episodes(agent, cfg, "train", 4, seed_offset=2, size=64, num_envs=2))
    assert sorted(e.record["env"] for e in episodes) == [0, 0, 1, 1]
    alone = next(record_episodes(agent, cfg, "train", 1, seed_offset=2, size=64, num_envs=1))
    assert alone.length == episodes[0].length and len(episodes[0].views) == episodes[0].length
