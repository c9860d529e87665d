"""Every planted bug (tools/quality/planted_bugs.py) still applies: its text occurs exactly once in its file,
and the test meant to catch it exists. (Running them all is `python -m tools.quality.planted_bugs`.)"""
from __future__ import annotations

from pathlib import Path

import pytest

from tools.quality.planted_bugs import BUGS

ROOT = Path(__file__).resolve().parents[3]


@pytest.mark.parametrize("bug", BUGS, ids=[b[0] for b in BUGS])
def test_the_bug_applies_to_its_file_and_its_test_exists(bug):
    name, path, old, new, tests = bug
    assert (ROOT / path).read_text().count(old) == 1, f"{name}: the text to replace is not once in {path}"
    assert old != new
    for test in tests.split():
        file, _, function = test.partition("::")
        assert (ROOT / file).is_file(), f"{name}: no test file {file}"
        if function:
            assert f"def {function.split('[')[0]}(" in (ROOT / file).read_text(), f"{name}: no {test}"
