"""tools/cli.py: the checks every tool's command line shares, and each sweep tool using them."""
import argparse

import pytest

from src.errors import ConfigError
from tools import cli, multiscene_table, precision_check, regime_map, variance_saturation


def test_require_positive_names_the_first_option_that_is_not_positive_as_it_is_typed():
    args = argparse.Namespace(seeds=3, finetune_steps=0, lr=-1e-3)
    cli.require_positive(args, "seeds")
    with pytest.raises(ConfigError, match=r"^--finetune-steps must be > 0, got 0$"):
        cli.require_positive(args, "seeds", "finetune_steps", "lr")
    with pytest.raises(ConfigError, match=r"^--lr must be > 0, got -0.001$"):
        cli.require_positive(args, "lr")
    with pytest.raises(ConfigError, match="--lr must be > 0, got nan"):
        cli.require_positive(argparse.Namespace(lr=float("nan")), "lr")


def test_sweep_cells_checks_cell_against_the_cells_it_returns():
    cells = [("a", 0), ("a", 1), ("b", 0)]
    assert cli.sweep_cells(argparse.Namespace(cell=None), cells) is cells
    assert cli.sweep_cells(argparse.Namespace(cell=2), cells) is cells
    for bad in (3, -1):
        with pytest.raises(ConfigError, match=rf"^--cell {bad}: this sweep has cells 0..2$"):
            cli.sweep_cells(argparse.Namespace(cell=bad), cells)


@pytest.mark.parametrize("tool, argv, cells", [
    (multiscene_table, ["--seeds", "2"], 2 * len(multiscene_table.VARIANTS)),
    (precision_check, ["--seeds", "2"], 2 * len(precision_check.PRECISIONS)),
    (regime_map, ["--settings", "default,no_cue", "--seeds", "2"], 2 * 2 * 2),
    (variance_saturation, ["--config", "multiscene_baseline.yaml", "--steps", "64", "--levels", "4,8", "--seeds", "3"],
     2 * 3),
])
def test_each_sweep_tool_takes_its_last_cell_and_refuses_the_next_and_a_zero_job_count(tool, argv, cells):
    assert len(tool.parse_args([*argv, "--cell", str(cells - 1)]).cells) == cells
    with pytest.raises(ConfigError, match=rf"--cell {cells}: this sweep has cells 0..{cells - 1}"):
        tool.parse_args([*argv, "--cell", str(cells)])
    with pytest.raises(ConfigError, match="--jobs must be > 0, got 0"):
        tool.parse_args([*argv, "--jobs", "0"])
