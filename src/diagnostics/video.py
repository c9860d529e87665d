"""Episode videos: each step's picture with a strip of what the agent computed there, as GIFs in MLflow.

A frame t (one per step, so a video has as many frames as its episode has steps) is the picture of
s_t (src/diagnostics/pictures.py) above a strip drawn from the recorded numbers
(src/diagnostics/recording.py), nothing recomputed:
  left   V_hat(s_0..s_t) over the episode's time axis, s_t's value as a red square; under it the
         rewards r_0..r_t as ticks (green > 0, white < 0); the numbers V_hat(s_t) and r_t on top
  right  (dynamic critic) the bars alpha_{i,t} (Eq. 9) in the basis colours, and the confusion
         delta_t as a white bar and a number
The strip's geometry (STRIP_*, `value_row`) is public so a test can read the drawn numbers back.
GIF, so that MLflow's artifact view plays it inline; per video a JSON with the same numbers.
"""
from __future__ import annotations

import json
import tempfile
import time
from pathlib import Path

import numpy as np
from PIL import Image, ImageDraw

from src.diagnostics.pictures import CLUSTER_COLOURS, FONT, picture
from src.diagnostics.recording import record_episodes
from src.envs import eval_splits
from src.runtime.progress import RunHooks

STRIP_HEIGHT = 88
STRIP_TOP = 16          # first row of the value plot and of the alpha bars
STRIP_PLOT = 50         # their height in pixels
STRIP_TICKS = (70, 84)  # the reward ticks' rows
STRIP_LEFT = 4
STRIP_SPLIT = 0.62      # the value plot's share of the width when alpha is drawn
BLACK, WHITE, GREY, DARK, RED, GREEN = range(6)
BASIS = 6               # palette index of basis colour 0
STRIP_PALETTE = [(0, 0, 0), (255, 255, 255), (128, 128, 128), (60, 60, 60), (255, 0, 0), (0, 200, 0),
                 *CLUSTER_COLOURS]
PICTURE_COLOURS = 256 - len(STRIP_PALETTE)
VIDEO_SEED_OFFSET = 30_000  # the recorded episodes' env seeds: apart from evaluation's (10_000 + round) and
                            # src.evaluate's (20_000)


def value_range(value: np.ndarray) -> tuple[float, float]:
    """The plot's (low, high): the episode's V_hat range, widened to 1 where V_hat is constant."""
    lo, hi = float(np.min(value)), float(np.max(value))
    return (lo - 0.5, hi + 0.5) if hi - lo < 1e-6 else (lo, hi)


def value_row(v: float, lo: float, hi: float) -> int:
    """The strip row V_hat = v is drawn at."""
    return STRIP_TOP + int(round((1.0 - (v - lo) / (hi - lo)) * (STRIP_PLOT - 1)))


def plot_columns(width: int, with_alpha: bool) -> tuple[int, int]:
    """(first, last) column of the value plot."""
    return STRIP_LEFT, (int(width * STRIP_SPLIT) if with_alpha else width - STRIP_LEFT) - 1


def step_column(t: int, length: int, first: int, last: int) -> int:
    return first + int(round(t * (last - first) / max(length - 1, 1)))


def alpha_columns(width: int, num_basis: int) -> list[tuple[int, int]]:
    """(first, last) column of each alpha bar."""
    x0, x1 = int(width * STRIP_SPLIT) + 8, width - STRIP_LEFT
    step = max(3, (x1 - x0) // num_basis)
    return [(x0 + i * step, x0 + i * step + max(1, step - 3)) for i in range(num_basis)]


def strip(ep, t: int, width: int) -> Image.Image:
    """The strip of step t of a RecordedEpisode, a palette image (STRIP_PALETTE's indices)."""
    img = Image.new("P", (width, STRIP_HEIGHT), BLACK)
    draw = ImageDraw.Draw(img)
    with_alpha = ep.alpha is not None
    first, last = plot_columns(width, with_alpha)
    lo, hi = value_range(ep.value)
    draw.rectangle((first, STRIP_TOP, last, STRIP_TOP + STRIP_PLOT - 1), outline=DARK)
    T = ep.length
    xs = [step_column(u, T, first, last) for u in range(t + 1)]
    ys = [value_row(ep.value[u], lo, hi) for u in range(t + 1)]
    if t:
        draw.line(list(zip(xs, ys)), fill=GREY)
    scale = max(float(np.abs(ep.reward).max()), 1e-9)
    base = STRIP_TICKS[1]
    for u in range(t + 1):
        r = ep.reward[u]
        if r:
            h = max(1, int(round(abs(r) / scale * (STRIP_TICKS[1] - STRIP_TICKS[0]))))
            draw.line((xs[u], base, xs[u], base - h), fill=GREEN if r > 0 else WHITE)
    draw.rectangle((xs[t] - 2, ys[t] - 2, xs[t] + 2, ys[t] + 2), fill=RED)
    draw.text((first, 2), f"V {ep.value[t]:+.3f}  r {ep.reward[t]:+.2f}", fill=WHITE, font=FONT)
    if with_alpha:
        bars = alpha_columns(width, ep.alpha.shape[1])
        bottom = STRIP_TOP + STRIP_PLOT
        for i, (x0, x1) in enumerate(bars):
            h = int(round(ep.alpha[t, i] * STRIP_PLOT))
            draw.rectangle((x0, bottom - STRIP_PLOT, x1, bottom - 1), outline=DARK)
            if h:
                draw.rectangle((x0, bottom - h, x1, bottom - 1), fill=BASIS + i % len(CLUSTER_COLOURS))
        x0, x1 = bars[0][0], bars[-1][1]
        d = float(ep.delta[t])
        draw.rectangle((x0, STRIP_TICKS[0] + 4, x0 + int(round(d * (x1 - x0))), STRIP_TICKS[1]), fill=WHITE)
        draw.text((x0, 2), f"delta {d:.2f}", fill=WHITE, font=FONT)
    return img


def frames(ep, family: str, size: int) -> list:
    """The video's frames (palette images): picture over strip, one per step; the last one names the outcome."""
    palette = [c for rgb in STRIP_PALETTE for c in rgb]
    out = []
    for t in range(ep.length):
        pic = picture(family, ep.views, t, size, outcome=ep.outcome() if t == ep.length - 1 else None)
        pic = pic.quantize(colors=PICTURE_COLOURS, method=Image.Quantize.FASTOCTREE)  # 4x faster than median cut, smaller files
        pal = pic.getpalette()[:3 * PICTURE_COLOURS]
        pal += [0] * (3 * PICTURE_COLOURS - len(pal))
        index = np.concatenate([np.asarray(pic, dtype=np.uint8) + len(STRIP_PALETTE),
                                np.asarray(strip(ep, t, size), dtype=np.uint8)])
        frame = Image.frombytes("P", (size, size + STRIP_HEIGHT), index.tobytes())
        frame.putpalette(palette + pal)  # the strip's colours first: its indices stay as drawn
        out.append(frame)
    return out


def write_gif(ep, family: str, path: Path, size: int, fps: float) -> int:
    """Writes the episode's video; returns its frame count."""
    video = frames(ep, family, size)
    video[0].save(path, save_all=True, append_images=video[1:], duration=int(round(1000 / fps)), loop=0,
                  optimize=False)
    return len(video)


def log_videos(client, run_id: str, agent, cfg, tag: str, episodes: int, hooks: RunHooks = RunHooks()) -> dict:
    """Records `episodes` episodes per evaluation split and logs each as
    videos/<tag>/<split>_episode<k>_level<L>.gif with its .json. The same episodes each time (the
    envs' seed is fixed), so videos of one run compare the agent on the same levels as it learns.
    `hooks`: the run's progress lines and stop. Returns {"episodes", "frames", "seconds"}."""
    e, family = cfg.eval, cfg.env.name
    done = {"episodes": 0, "frames": 0, "seconds": 0.0}
    with tempfile.TemporaryDirectory() as tmp:
        for split in eval_splits(cfg):
            start = time.perf_counter()
            for k, ep in enumerate(record_episodes(agent, cfg, split, episodes, VIDEO_SEED_OFFSET, e.video_size,
                                                   hooks=hooks.labelled(f"video {split}"))):
                name = f"{split}_episode{k}_level{ep.level_seed}"
                path = Path(tmp) / f"{name}.gif"
                done["frames"] += write_gif(ep, family, path, e.video_size, e.video_fps)
                if client is not None:
                    client.log_artifact(run_id, str(path), f"videos/{tag}")
                    client.log_text(run_id, json.dumps(ep.summary()), f"videos/{tag}/{name}.json")
                done["episodes"] += 1
                done["seconds"] += time.perf_counter() - start
                start = time.perf_counter()
    return done

