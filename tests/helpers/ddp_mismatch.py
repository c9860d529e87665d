"""`python tests/helpers/ddp_mismatch.py MARKER_FILE [src.train arguments]`: the CLI with a planted bug.

At the end of update 1, rank zero alone enters one extra all_reduce (a rank-zero-only collective,
as a progress bar reading a `sync_dist` metric was) and writes the time it did so to MARKER_FILE.
Lightning's launcher re-runs this script for rank 1, so both ranks carry the callback.
"""
import sys
import time
from pathlib import Path

import lightning as L
import torch

ROOT = Path(__file__).resolve().parents[2]
sys.path.insert(0, str(ROOT))

from src.train import main  # noqa: E402


class RankZeroOnlyCollective(L.Callback):
    def __init__(self, marker: Path):
        self.marker = marker

    def on_train_epoch_end(self, trainer, pl_module):
        if trainer.current_epoch == 1 and trainer.global_rank == 0:
            self.marker.write_text(str(time.time()))
            torch.distributed.all_reduce(torch.ones(3))


if __name__ == "__main__":
    sys.exit(main(sys.argv[2:], callbacks=[RankZeroOnlyCollective(Path(sys.argv[1]))]))
