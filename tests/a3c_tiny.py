"""Tiny A3C and SAVN runs on the tiny navigation scenes, and the process table of the tests that
check that no worker outlives its run."""
from __future__ import annotations

from pathlib import Path

from nav_tiny import tiny_overrides

WORKERS, STEPS = 4, 10  # an update (Lightning epoch) = 4 x 10 reported env steps


def a3c_overrides(data: Path, tmp_path: Path, uri: str, total: int, workers: int = WORKERS, algo: str = "a3c") -> list:
    # SAVN: whole episodes of at most STEPS steps, an inner step after every 3
    savn = ["env.navigation.train_max_steps=10", "algo.update_steps=0", "algo.savn.adapt_every=3"] if algo == "savn" else []
    return [*tiny_overrides(data), *savn, f"algo.num_workers={workers}", f"algo.num_steps={STEPS}",
            f"trainer.total_steps={total}", "model.hidden_size=32", "model.num_basis=3",
            "eval.every_n_updates=3", "eval.num_episodes=4", "eval.num_envs=2", "diagnostics.kl_envs=2",
            "diagnostics.figures_every_n_updates=0", "trainer.checkpoint_every_n_updates=1",
            "trainer.progress_bar=false", "trainer.torch_threads=1", f"logger.tracking_uri={uri}",
            f"output_dir={tmp_path}/out"]


def stat(pid: int):
    """(state, parent pid) of a process, None once it is gone."""
    try:
        fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
    except OSError:
        return None
    return fields[0], int(fields[1])


def children(pid: int) -> set:
    """Live processes whose parent is `pid`, but multiprocessing's resource tracker (one per
    process that ever spawned, alive as long as that process)."""
    found = set()
    for entry in Path("/proc").iterdir():
        st = stat(int(entry.name)) if entry.name.isdigit() else None
        if st and st[1] == pid and st[0] != "Z":
            try:
                if b"resource_tracker" not in (entry / "cmdline").read_bytes():
                    found.add(int(entry.name))
            except OSError:
                pass
    return found


def alive(pids) -> set:
    return {p for p in pids if (stat(p) or ("Z",))[0] != "Z"}

