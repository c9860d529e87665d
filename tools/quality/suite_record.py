"""Run the default test suite and write its size and time into docs/testing.md, the one place they are stated.

    python -m tools.quality.suite_record [--label TEXT] [--dry]

Runs `python -m pytest -q` (the README's test command after its install step) from the repository
root, reads pytest's closing line ("691 passed, 30 deselected in 825.31s"), and replaces the
sentence between the `<!-- suite:begin -->` and `<!-- suite:end -->` markers of docs/testing.md
with the counts, the time and the machine (its CPU model, family and usable cores). The test that
checks the sentence fails while it is stale; if it is the only failure, the rewrite fixes it, and
the tool runs it again to confirm (else the page is restored). `--label` adds
how it ran, e.g. "on a fresh clone, the SLURM tests beside it". `--dry` prints the sentence and
writes nothing. Exit 0 when the suite passed and the page was written, 1 when a test failed or
errored (the page is left as it was), 2 on bad arguments or a page without the markers.
tests/test_docs.py checks that the page's counts equal what pytest collects.
"""
from __future__ import annotations

import argparse
import re
import subprocess
import sys
from pathlib import Path

from src.machine import usable_cores

ROOT = Path(__file__).resolve().parents[2]
PAGE = ROOT / "docs" / "testing.md"
BEGIN, END = "<!-- suite:begin -->", "<!-- suite:end -->"
SENTENCE_TEST = "tests/test_docs.py::test_the_suite_sentence_counts_what_pytest_collects"
SUMMARY = re.compile(r"(?:(?P<failed>\d+) failed, )?(?P<passed>\d+) passed(?:, (?P<skipped>\d+) skipped)?"
                     r"(?:, (?P<deselected>\d+) deselected)?.* in (?P<seconds>[\d.]+)s")


def machine() -> str:
    """'2-core AMD EPYC (family 25)': the CPU's model name and family, and the usable cores."""
    info = Path("/proc/cpuinfo").read_text() if Path("/proc/cpuinfo").exists() else ""
    field = lambda key: next((l.split(":", 1)[1].strip() for l in info.splitlines() if l.startswith(key)), "")  # noqa: E731
    return f"{usable_cores()}-core {field('model name') or 'CPU'}" + (f" (family {field('cpu family')})" if field("cpu family") else "")


def sentence(passed: int, deselected: int, seconds: float, where: str, label: str) -> str:
    minutes, secs = divmod(round(seconds), 60)
    return (f"**The default suite:** {passed} tests, passed in {seconds:.0f} s ({minutes} min {secs} s) on a {where}"
            + (f", {label}" if label else "") + f"; {deselected} more tests are marked `slow` and deselected by default.")


def write(page: Path, text: str) -> None:
    body = page.read_text()
    if body.count(BEGIN) != 1 or body.count(END) != 1:
        raise ValueError(f"{page} needs one {BEGIN} and one {END} marker")
    head, rest = body.split(BEGIN)
    page.write_text(head + BEGIN + "\n" + text + "\n" + END + rest.split(END, 1)[1])


def main(argv=None) -> int:
    p = argparse.ArgumentParser(prog="python -m tools.quality.suite_record", description=__doc__.split("\n")[0])
    p.add_argument("--label", default="", help="how the suite ran, added to the sentence")
    p.add_argument("--dry", action="store_true", help="print the sentence, write nothing")
    args = p.parse_args(argv)
    if not args.dry and (PAGE.read_text().count(BEGIN), PAGE.read_text().count(END)) != (1, 1):
        p.error(f"{PAGE} needs one {BEGIN} and one {END} marker")
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-rf", "--durations=20"], cwd=ROOT, capture_output=True,
                          text=True)
    sys.stdout.write(proc.stdout[-6000:])  # the slowest tests and the closing line
    tail = [l for l in proc.stdout.splitlines() if SUMMARY.search(l)]
    m = SUMMARY.search(tail[-1]) if tail else None
    failed = {l.split()[1] for l in proc.stdout.splitlines() if l.startswith("FAILED ")}
    # the one test that checks this sentence fails while the sentence is stale: the rewrite is its fix
    only_stale = m is not None and failed == {SENTENCE_TEST} and int(m["failed"] or 0) == 1
    if m is None or (proc.returncode != 0 or m["failed"]) and not only_stale:
        print(f"suite_record: the suite did not pass (pytest exit {proc.returncode}); {PAGE.name} left as it was",
              file=sys.stderr)
        return 1
    text = sentence(int(m["passed"]) + only_stale, int(m["deselected"] or 0), float(m["seconds"]), machine(), args.label)
    print(text)
    if args.dry:
        return 0
    before = PAGE.read_text()
    write(PAGE, text)
    check = subprocess.run([sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", SENTENCE_TEST], cwd=ROOT,
                           capture_output=True, text=True)
    if check.returncode != 0:
        PAGE.write_text(before)
        print(f"suite_record: {SENTENCE_TEST} fails with the new sentence; {PAGE.name} left as it was", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
