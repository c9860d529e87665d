"""Pictures of an env's state, one per env family, for episode videos and the paper's frame figures.

Each family's VecEnv has `view(i)`: the facts a picture of env i's state is drawn from
(src/envs/*.py). `compact` keeps of a view what the picture needs (Procgen: the frame, resized
once at capture time); `picture(family, views, t, size)` draws step t of an episode from its
views 0..t (navigation draws the path so far). Every picture is a square RGB PIL image.
  procgen     the game's frame (Procgen's 512x512 render, resized)
  multiscene  the 5x5 grid: every cluster's goal cell (dim green), this scene's goal (bright), the
              agent, the time bar, the scene and its cluster k, and the cue (the cluster it names)
              at the steps it is shown
  navigation  a top-down map: reachable positions (grey), positions that see the target (green),
              the target's instances (yellow), the start (blue), the path so far (orange), the agent
              and its heading (red), and at the last step the outcome
"""
from __future__ import annotations

import numpy as np
from PIL import Image, ImageDraw, ImageFont

from src.config.families import family_spec

FONT = ImageFont.load_default()
CLUSTER_COLOURS = [(31, 119, 180), (255, 127, 14), (44, 160, 44), (148, 103, 189), (140, 86, 75),
                   (227, 119, 194), (127, 127, 127), (188, 189, 34), (23, 190, 207), (174, 199, 232),
                   (255, 187, 120), (152, 223, 138), (197, 176, 213), (196, 156, 148), (247, 182, 210),
                   (219, 219, 141)]  # tab20-like, no pure red: red marks the agent and the value trace


def compact(family: str, view: dict, size: int) -> dict:
    """What of `view` a picture needs; a frame (Procgen's) resized to size x size here, once."""
    if family_spec(family).frames:
        frame = Image.fromarray(view["frame"])
        return {**view, "frame": frame.resize((size, size), Image.NEAREST if frame.width < size else Image.BILINEAR)}
    return view


def picture(family: str, views: list, t: int, size: int, outcome: str | None = None) -> Image.Image:
    """Step t of an episode (views[0..t]) as a size x size RGB image; `outcome` is written on it."""
    img = PAINTERS[family](views, t, size)
    if outcome:
        draw = ImageDraw.Draw(img)
        draw.rectangle((0, size - 14, size, size), fill=(0, 0, 0))
        draw.text((3, size - 13), outcome, fill=(255, 255, 255), font=FONT)
    return img


def _procgen(views: list, t: int, size: int) -> Image.Image:
    frame = views[t]["frame"]
    frame = frame if isinstance(frame, Image.Image) else Image.fromarray(np.asarray(frame))
    return frame.convert("RGB").resize((size, size), Image.BILINEAR) if frame.size != (size, size) else frame.copy()


def _multiscene(views: list, t: int, size: int) -> Image.Image:
    v = views[t]
    img = Image.new("RGB", (size, size), (24, 24, 24))
    draw = ImageDraw.Draw(img)
    grid, top = 5, 16
    cell = (size - top - 8) // grid
    left = (size - cell * grid) // 2
    box = lambda r, c: (left + c * cell, top + r * cell, left + (c + 1) * cell - 2, top + (r + 1) * cell - 2)  # noqa: E731
    for r in range(grid):
        for c in range(grid):
            draw.rectangle(box(r, c), fill=(48, 48, 48))
    for r, c in v["goals"]:
        draw.rectangle(box(r, c), fill=(30, 80, 30))
    r, c = v["goal"]
    draw.rectangle(box(r, c), fill=(60, 200, 60), outline=(255, 255, 255))
    r, c = v["pos"]
    x0, y0, x1, y1 = box(r, c)
    pad = cell // 4
    draw.ellipse((x0 + pad, y0 + pad, x1 - pad, y1 - pad), fill=(255, 255, 255))
    draw.rectangle((0, size - 4, int(size * v["t"] / v["horizon"]), size), fill=(90, 90, 255))
    text = f"t={v['t']} scene {v['level_seed']} k={v['cluster']}"
    if v["cue"] is not None:
        draw.rectangle((0, 0, size, top - 2), fill=(220, 220, 220))
        text = f"CUE k={v['cue']} | " + text
    draw.text((3, 2), text, fill=(0, 0, 0) if v["cue"] is not None else (255, 255, 255), font=FONT)
    return img


def _navigation(views: list, t: int, size: int) -> Image.Image:
    v, lay = views[t], views[t]["layout"]
    img = Image.new("RGB", (size, size), (250, 250, 250))
    draw = ImageDraw.Draw(img)
    pts = lay["points"]
    lo, hi = pts.min(0) - 0.25, pts.max(0) + 0.25
    scale = (size - 30) / max(float((hi - lo).max()), 1e-6)

    def at(x, z):  # x to the right, z up
        return 15 + (x - lo[0]) * scale, size - 15 - (z - lo[1]) * scale

    dot = max(1, int(0.25 * scale / 5))
    for group, colour in ((pts, (190, 190, 190)), (lay["seen_from"], (140, 210, 140))):
        for x, z in group:
            px, pz = at(x, z)
            draw.rectangle((px - dot, pz - dot, px + dot, pz + dot), fill=colour)
    for x, z in lay["targets"]:
        px, pz = at(x, z)
        draw.polygon([(px, pz - 7), (px + 7, pz), (px, pz + 7), (px - 7, pz)], fill=(240, 200, 0), outline=(0, 0, 0))
    path = [at(u["x"], u["z"]) for u in views[:t + 1]]
    sx, sz = path[0]
    draw.rectangle((sx - 5, sz - 5, sx + 5, sz + 5), outline=(30, 80, 220), width=2)
    if len(path) > 1:
        draw.line(path, fill=(255, 140, 0), width=2)
    px, pz = path[-1]
    a = np.deg2rad(v["rotation"])  # 0 faces +z (up on the map), 90 faces +x (right)
    tip = (px + 9 * np.sin(a), pz - 9 * np.cos(a))
    back = [(px + 5 * np.sin(a + s), pz - 5 * np.cos(a + s)) for s in (2.4, -2.4)]
    draw.polygon([tip, back[0], back[1]], fill=(220, 0, 0))
    seen = "in view" if v["visible"] else "not in view"
    draw.text((3, 2), f"{v['scene']}  target {v['target']} ({seen})  step {v['t']}  L={v['shortest_path']}",
              fill=(0, 0, 0), font=FONT)
    return img


PAINTERS = {"procgen": _procgen, "multiscene": _multiscene, "navigation": _navigation}
