"""The pre-registered replication's test (docs/multiscene/replication_plan.md), on the recorded maps.

    python -m tools.replication --new small_net=RECORD.json --new delayed_cue=RECORD.json
        [--original docs/regime_map/regime_map.json] [--out outputs/replication]
    python -m tools.replication --hypothesis no_cue:pred_error_final --new no_cue=RECORD.json ...

Each --new is the regime_map.json of one replication sweep (tools.regime_map --first-seed 100 ...);
--original the map whose leads are tested. The analysis is the plan's (src/analysis/replication.py):
a paired t-test per hypothesis, Holm over the two, beside the t-interval, the sign-flip p, the
median, the pairs left out and the pooled estimate. Writes <out>/replication.{md,json} and prints
the table. Exit 0; 2 on bad arguments or records that lack a hypothesis' setting.
"""
from __future__ import annotations

import json
import sys
from pathlib import Path

from src.analysis import regime, replication
from src.cli import ArgumentParser
from src.errors import ConfigError
from tools.cli import one_line_errors


def _record(path: Path) -> dict:
    try:
        return json.loads(path.read_text())
    except (OSError, ValueError) as e:
        raise ConfigError(f"{path}: not a readable regime_map.json ({type(e).__name__}: {e})") from None


def parse_args(argv):
    p = ArgumentParser(prog="python -m tools.replication", description=__doc__.split("\n")[0])
    p.add_argument("--new", action="append", default=[], metavar="SETTING=FILE",
                   help="a replication sweep's regime_map.json, per hypothesis' setting")
    p.add_argument("--original", type=Path, default=Path("docs/regime_map/regime_map.json"),
                   help="the regime map whose leads are tested")
    p.add_argument("--out", type=Path, default=Path("outputs/replication"), help="where replication.{md,json} go")
    p.add_argument("--hypothesis", action="append", default=[], metavar="SETTING:MEASURE",
                   help="a plan's hypothesis, dynamic - baseline on SETTING's MEASURE (repeatable; default the "
                        "first plan's: " + ", ".join(f"{g}:{m}" for g, m in replication.HYPOTHESES) + ")")
    args = p.parse_args(argv)
    args.records = {}
    for item in args.new:
        setting, sep, path = item.partition("=")
        if not sep or not path:
            raise ConfigError(f"--new {item!r}: expected SETTING=FILE")
        args.records[setting] = _record(Path(path))
    args.hypotheses = []
    for item in args.hypothesis:
        setting, sep, measure = item.partition(":")
        if not sep or measure not in regime.MEASURES or setting not in regime.SETTINGS:
            raise ConfigError(f"--hypothesis {item!r}: SETTING:MEASURE, a setting of tools.regime_map --list and one of "
                              f"{', '.join(regime.MEASURES)}")
        args.hypotheses.append((setting, measure))
    args.hypotheses = tuple(args.hypotheses) or replication.HYPOTHESES
    wanted = [g for g, _ in args.hypotheses]
    if sorted(args.records) != sorted(wanted):
        raise ConfigError(f"--new: one record for each of {', '.join(wanted)}; got {', '.join(args.records) or 'none'}")
    for g, rec in args.records.items():
        if not any(r.get("setting") == g for r in rec.get("runs", [])):
            raise ConfigError(f"--new {g}=...: the record has no runs of {g}")
    args.original_record = _record(args.original)
    return args


@one_line_errors
def main(argv=None) -> int:
    args = parse_args(argv)
    rows = replication.analyse(args.original_record, args.records, args.hypotheses)
    md = replication.markdown(rows)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "replication.json").write_text(json.dumps(rows, indent=1))
    (args.out / "replication.md").write_text(md)
    print(md, end="")
    return 0


if __name__ == "__main__":
    sys.exit(main())
