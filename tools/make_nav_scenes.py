"""Generate synthetic AI2-THOR-like navigation scenes in the offline format (docs/navigation.md).

    python tools/make_nav_scenes.py --out DIR [--scenes-per-split 20 5 5] [--room-types kitchen ...]
        [--feature-channels 32] [--seed 0] [--workers 2]

Writes DIR/FloorPlan{n}/ for scenes 1..train+val+test of each room type (kitchen 1-, living_room
201-, bedroom 301-, bathroom 401-) and DIR/embeddings.hdf5, through src.envs.nav_scenes.write_scene;
scenes already there are kept (re-running completes an interrupted run). The generator itself is
src/envs/nav_generator.py (the env calls it too, when env.navigation.generate and data is missing).
--feature-channels 512 gives the ResNet-18 shape 512 x 7 x 7 (about 16x the default's disk size).
Bad arguments: one 'error:' line, exit 2.
"""
from __future__ import annotations

import sys
import time
from pathlib import Path
from types import SimpleNamespace

from src.cli import ArgumentParser
from src.config.schema import NAV_ROOM_TYPES
from src.envs.nav_generator import ensure_scenes
from tools.cli import one_line_errors


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.make_nav_scenes", description=__doc__.split("\n")[0])
    p.add_argument("--out", required=True, help="data dir to write (env.navigation.data_dir)")
    p.add_argument("--scenes-per-split", type=int, nargs=3, default=[20, 5, 5], metavar=("TRAIN", "VAL", "TEST"),
                   help="scenes per room type in each split (SAVN: 20 5 5)")
    p.add_argument("--room-types", nargs="+", default=list(NAV_ROOM_TYPES), choices=NAV_ROOM_TYPES, help="room types to generate")
    p.add_argument("--feature-channels", type=int, default=32, help="C of the C x 7 x 7 feature maps")
    p.add_argument("--seed", type=int, default=0, help="generator seed (rooms, colours, extractor, embeddings)")
    p.add_argument("--workers", type=int, default=2, help="parallel processes")
    args = p.parse_args(argv)
    if min(args.scenes_per_split) < 1 or sum(args.scenes_per_split) > 100:
        p.error(f"--scenes-per-split {' '.join(map(str, args.scenes_per_split))}: each >= 1, sum <= 100")
    if not 1 <= args.feature_channels <= 4096:
        p.error(f"--feature-channels {args.feature_channels}: must lie in [1, 4096]")
    if args.seed < 0 or args.workers < 1:
        p.error("--seed must be >= 0 and --workers >= 1")
    return args


@one_line_errors
def main(argv=None) -> int:
    args = parse_args(argv)
    train, val, test = args.scenes_per_split
    nav = SimpleNamespace(room_types=args.room_types, train_scenes=train, val_scenes=val, test_scenes=test,
                          generate=True, generator_seed=args.seed, feature_channels=args.feature_channels)
    start = time.perf_counter()

    def progress(done, total):
        print(f"\r{done}/{total} scenes", end="" if done < total else "\n", file=sys.stderr, flush=True)

    # a NavSceneError (e.g. the folder holds scenes of other settings) is one line, exit 2
    folders = ensure_scenes(nav, Path(args.out), workers=args.workers, progress=progress)
    size = sum(f.stat().st_size for f in Path(args.out).rglob("*") if f.is_file())
    print(f"{len(folders)} scenes in {args.out}: {size / 2**20:.1f} MiB, {time.perf_counter() - start:.1f} s",
          file=sys.stderr)
    return 0


if __name__ == "__main__":
    sys.exit(main())
