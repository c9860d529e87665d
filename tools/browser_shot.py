"""Screenshots of a web page (the MLflow UI) in headless Chromium, after real seconds of waiting.

    python -m tools.browser_shot URL OUT.png [--wait 12] [--shots 2] [--every 2.5] [--size 1400x900]
        [--crop X0,Y0,X1,Y1] [--browser chromium-headless-shell]

Chromium's own `--screenshot` fires on virtual time, before MLflow's artifact view has drawn an
image it fetched; this drives the browser over the DevTools protocol instead (aiohttp, which MLflow
installs): it opens URL, waits --wait seconds, and takes --shots screenshots --every seconds apart,
stacked top to bottom into OUT (two of a GIF artifact show it playing: the frames differ). The
browser comes from apt (`apt-get install chromium-headless-shell`). Exit 0; 2 on bad arguments or
a browser that cannot be started.
"""
from __future__ import annotations

import asyncio
import base64
import io
import json
import shutil
import subprocess
import sys
import time
import urllib.request
from pathlib import Path

from src.cli import ArgumentParser
from src.errors import ConfigError
from tools.cli import one_line_errors

PORT = 9333


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.browser_shot", description=__doc__.split("\n")[0])
    p.add_argument("url", help="the page, e.g. an MLflow artifact view")
    p.add_argument("out", type=Path, help="the PNG to write")
    p.add_argument("--wait", type=float, default=12.0, help="seconds before the first screenshot")
    p.add_argument("--shots", type=int, default=2, help="screenshots, stacked top to bottom")
    p.add_argument("--every", type=float, default=2.5, help="seconds between screenshots")
    p.add_argument("--size", default="1400x900", help="window WIDTHxHEIGHT in pixels")
    p.add_argument("--crop", default=None, help="X0,Y0,X1,Y1: keep this box of each screenshot")
    p.add_argument("--browser", default="chromium-headless-shell", help="the headless Chromium binary")
    args = p.parse_args(argv)
    try:
        args.width, args.height = (int(v) for v in args.size.lower().split("x"))
        args.box = tuple(int(v) for v in args.crop.split(",")) if args.crop else None
    except ValueError:
        raise ConfigError(f"--size {args.size} / --crop {args.crop}: give WIDTHxHEIGHT and X0,Y0,X1,Y1") from None
    if args.shots < 1 or args.wait < 0 or args.every < 0 or (args.box and len(args.box) != 4):
        raise ConfigError("--shots must be >= 1, --wait and --every >= 0, --crop four numbers")
    return args


async def _capture(ws_url: str, args) -> list:
    import aiohttp  # lazy and optional: only this tool needs it

    async with aiohttp.ClientSession() as session, session.ws_connect(ws_url, max_msg_size=0) as ws:
        ids = iter(range(1, 10 ** 6))

        async def call(method: str, **params) -> dict:
            n = next(ids)
            await ws.send_json({"id": n, "method": method, "params": params})
            while True:
                msg = await ws.receive_json()
                if msg.get("id") == n:
                    return msg.get("result", {})

        await call("Emulation.setDeviceMetricsOverride", width=args.width, height=args.height,
                   deviceScaleFactor=1, mobile=False)
        await call("Page.navigate", url=args.url)
        await asyncio.sleep(args.wait)
        shots = []
        for k in range(args.shots):
            if k:
                await asyncio.sleep(args.every)
            shots.append(base64.b64decode((await call("Page.captureScreenshot", format="png"))["data"]))
        return shots


def screenshots(args) -> list:
    """The PNG bytes of each screenshot."""
    if shutil.which(args.browser) is None:
        raise ConfigError(f"--browser {args.browser}: not found (apt-get install chromium-headless-shell)")
    proc = subprocess.Popen([args.browser, "--no-sandbox", "--disable-gpu", "--hide-scrollbars",
                             f"--window-size={args.width},{args.height}", f"--remote-debugging-port={PORT}",
                             "about:blank"], stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    try:
        deadline = time.monotonic() + 20
        while True:
            try:
                targets = json.load(urllib.request.urlopen(f"http://127.0.0.1:{PORT}/json", timeout=2))
                break
            except OSError:
                if time.monotonic() > deadline or proc.poll() is not None:
                    raise ConfigError(f"--browser {args.browser}: no DevTools endpoint on port {PORT}") from None
                time.sleep(0.2)
        page = next(t for t in targets if t.get("type") == "page")
        return asyncio.run(_capture(page["webSocketDebuggerUrl"], args))
    finally:
        proc.terminate()
        proc.wait(timeout=10)


@one_line_errors
def main(argv=None) -> int:
    from PIL import Image  # lazy and optional, as aiohttp

    args = parse_args(argv)
    images = [Image.open(io.BytesIO(png)).convert("RGB") for png in screenshots(args)]
    if args.box:
        images = [im.crop(args.box) for im in images]
    width, gap = max(im.width for im in images), 10
    sheet = Image.new("RGB", (width, sum(im.height for im in images) + gap * (len(images) - 1)), (255, 255, 255))
    y = 0
    for im in images:
        sheet.paste(im, (0, y))
        y += im.height + gap
    args.out.parent.mkdir(parents=True, exist_ok=True)
    sheet.save(args.out, optimize=True)
    print(f"{args.out}: {len(images)} screenshot(s) of {args.url}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
