"""The user docs as a product: no history, no dead paths, and figures equal to the files they quote.

The pages are the README, docs/*.md and docs/first_hour/README.md. The Markdown files under
docs/<folder>/ (tables a tool wrote, the pre-registered plan, mutation records) are records, each
with the run or commit it was made on, and are not checked for history.
"""
from __future__ import annotations

import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PAGES = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")), ROOT / "docs" / "first_hour" / "README.md"]

# What tells history rather than the current state, in prose (code, inline code and link targets removed).
HISTORY = {
    "a work period": r"\b(sittings?|work periods?)\b",
    "an issue number": r"\bissues? #?\d+",
    "a commit named as 'this commit'": r"\b(this|that|the last|an earlier|a later) commit\b",
    "a change narrated": r"\bnow (also )?(is |are )?[a-z]+(s|ed)\b|\bno longer\b|\bwas fixed\b|\bused to\b"
                         r"|\bpreviously\b|\bnot (yet|anymore)\b|\byet\b(?=[.,;:)])|\bnobody has\b|\bas before\b",
    "a bare commit hash": r"(?<![\w/.#-])(?=[0-9a-f]*\d)(?=[0-9a-f]*[a-f])[0-9a-f]{7,40}(?![\w/.-])",
    "a date": r"\b20\d\d-\d\d-\d\d\b",
}


def prose(text: str) -> str:
    text = re.sub(r"```.*?```", "", text, flags=re.S)
    text = re.sub(r"<!--.*?-->", "", text, flags=re.S)
    text = re.sub(r"`[^`\n]*`", "", text)
    return re.sub(r"\]\([^)]*\)", "]", text)


def history_hits(text: str) -> list:
    p = prose(text)
    return [f"{name}: ...{p[max(0, m.start() - 40):m.end() + 20]}...".replace("\n", " ")
            for name, pattern in HISTORY.items() for m in re.finditer(pattern, p)]


def test_the_history_check_catches_each_kind_and_passes_the_present_tense():
    for text in ["Measured in the third sitting.", "as issue 30 moved it", "passed at this commit",
                 "the tool now reports it", "which now works", "it is no longer a lead", "Before this was fixed",
                 "the code without it (a76faf9) was slower", "on 2026-12-22 at noon", "Nobody has run it yet.",
                 "those rows are not rerun yet.", "(the same flags: as before)"]:
        assert history_hits(text), text
    for text in ["the record `behaviour_b7ce7ff.json`", "see [a](speed/gpu_ab_1.json)", "fits in the memory free now",
                 "Yet the fitted head names it", "sweep `bd0458c289086b8d`", "256 episodes", "```\nabc1234f\n```"]:
        assert not history_hits(text), text


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_user_docs_tell_the_current_state_not_its_history(page):
    hits = history_hits(page.read_text())
    assert not hits, f"{page.relative_to(ROOT)}: " + " | ".join(hits)


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_repository_path_a_page_names_exists(page):
    named = re.findall(r"`((?:src|tests|tools|configs|docs)/[\w./-]+)`", page.read_text())
    named += [m for m in re.findall(r"\]\(([\w./-]+\.\w+)(?:#[\w-]*)?\)", page.read_text()) if "://" not in m]
    base = ROOT if page.name == "README.md" and page.parent == ROOT else page.parent
    missing = [p for p in named if not (ROOT / p).exists() and not (base / p).exists() and not p.isupper()
               and not re.search(r"[A-Z]{3,}", p)]
    assert not missing, f"{page.relative_to(ROOT)} names paths that do not exist: {missing}"


def test_the_planted_bugs_table_is_the_tools_own_list():
    from tools.quality.planted_bugs import table

    assert table() in (ROOT / "docs" / "testing.md").read_text(), \
        "docs/testing.md's planted-bug table differs from `python -m tools.quality.planted_bugs --table`"


def test_the_suite_sentence_counts_what_pytest_collects():
    from tools.quality.suite_record import BEGIN, END

    page = (ROOT / "docs" / "testing.md").read_text()
    stated = page.split(BEGIN)[1].split(END)[0]
    m = re.search(r"(\d+) tests, passed in .*; (\d+) more tests are marked `slow`", stated)
    assert m, f"docs/testing.md's suite sentence is not tools.quality.suite_record's: {stated!r}"
    out = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider"],
                         cwd=ROOT, capture_output=True, text=True, timeout=600).stdout  # the default -m 'not slow'
    found = re.search(r"(\d+)/(\d+) tests collected \((\d+) deselected\)", out)
    assert found, out[-500:]
    counts = {"not slow": int(found[1]), "slow": int(found[3])}
    assert (int(m[1]), int(m[2])) == (counts["not slow"], counts["slow"]), (
        f"docs/testing.md states {m[1]} tests and {m[2]} slow; pytest collects {counts['not slow']} and "
        f"{counts['slow']}: run `python -m tools.quality.suite_record` to measure and restate them")
    assert "tests in" not in prose((ROOT / "README.md").read_text()), "the README restates the suite's size"


def test_the_suite_record_parses_pytests_closing_line_and_rewrites_only_its_sentence(tmp_path):
    from tools.quality.suite_record import BEGIN, END, SUMMARY, sentence, write

    m = SUMMARY.search("691 passed, 30 deselected, 3 warnings in 825.31s (0:13:45)")
    assert (m["passed"], m["deselected"], m["seconds"], m["failed"]) == ("691", "30", "825.31", None)
    assert SUMMARY.search("2 failed, 689 passed, 30 deselected in 800.00s")["failed"] == "2"
    text = sentence(691, 30, 825.31, "2-core AMD EPYC (family 25)", "on a fresh clone")
    assert text.startswith("**The default suite:** 691 tests, passed in 825 s (13 min 45 s) on a 2-core AMD EPYC")
    page = tmp_path / "t.md"
    page.write_text(f"before\n{BEGIN}\nold\n{END}\nafter\n")
    write(page, text)
    assert page.read_text() == f"before\n{BEGIN}\n{text}\n{END}\nafter\n"


# --- the regime map: the figures the README and docs/multiscene.md quote are the record's ------------------

def _family(path: str) -> tuple:
    from src.analysis.regime import family_summary

    tests, line = family_summary(json.loads((ROOT / path).read_text()))
    return tests, line


def _numbers(fragment: str) -> list:
    return [float(x.replace("−", "-")) for x in re.findall(r"[−+-]?\d+\.\d+|[−+-]?\d+", fragment)]


def _matches(value: float, printed: str) -> bool:
    """`printed` is `value` rounded to the printed decimals (or, for 2 significant digits, within them)."""
    x = float(printed.replace("−", "-"))
    decimals = len(printed.split(".")[1]) if "." in printed else 0
    return abs(value - x) <= 0.5 * 10 ** -decimals + 1e-12


def test_the_regime_maps_family_figures_are_the_records():
    page = (ROOT / "docs" / "multiscene.md").read_text()
    readme = (ROOT / "README.md").read_text()
    for path, anchor in [("docs/regime_map/regime_map.json", "What the map says"),
                         ("docs/regime_map/control/regime_map_control.json", "**Control runs**")]:
        tests, _ = _family(path)
        section = page[page.index(anchor):][:2500]
        n = len(tests)
        raw_t = sum(t[3]["p_t"] < 0.05 for t in tests)
        raw_sf = sum(t[3]["p_signflip"] < 0.05 for t in tests)
        holm = sum(t[3].get("p_holm", 1.0) < 0.05 for t in tests)
        q = min(t[3]["q_bh"] for t in tests)
        assert f"{n} tests" in section, (path, n)
        assert re.search(rf"\b{raw_t} have a raw t-test p below 0\.05", section), (path, raw_t)
        assert re.search(rf"\b{raw_sf}\b[^.]*sign[- ]flip", section), (path, raw_sf)
        assert holm == 0 and re.search(r"none survives\s+\**Holm", section), (path, holm)
        printed_q = re.search(r"smallest (?:Benjamini-Hochberg )?q is (\d\.\d+)", section)[1]
        assert _matches(q, printed_q), (path, q, printed_q)
        assert f"0 of {n}" in readme, (path, n)


def test_the_regime_maps_leads_quote_a_recorded_difference_and_interval():
    """Every 'd [lo, hi]' in the regime map's section of docs/multiscene.md is some recorded comparison."""
    records = [t[3] for path in ("docs/regime_map/regime_map.json", "docs/regime_map/control/regime_map_control.json")
               for t in _family(path)[0]]
    page = (ROOT / "docs" / "multiscene.md").read_text()
    section = page[page.index("## The regime map"):page.index("## Is it the paper's mechanism")]
    quoted = re.findall(r"([−+]?\d+\.\d+) \[([−+]?\d+\.\d+), ([−+]?\d+\.\d+)\]", section)
    assert len(quoted) >= 8, quoted
    for d, lo, hi in quoted:
        assert any(_matches(c["diff"], d) and _matches(c["ci_low"], lo) and _matches(c["ci_high"], hi)
                   for c in records), f"docs/multiscene.md quotes {d} [{lo}, {hi}], which no comparison of the map has"


def test_the_dry_run_shown_in_running_md_is_the_recorded_output():
    """docs/running.md shows the quick look's --dry-run as an excerpt of the file it links, line for line."""
    page = (ROOT / "docs" / "running.md").read_text()
    shown = page[page.index("```\n# parameters:") + 4:]
    shown = shown[:shown.index("```")].strip("\n").splitlines()
    recorded = (ROOT / "docs" / "first_hour" / "quick_look_dry_run.txt").read_text().splitlines()
    start = recorded.index(shown[0])
    assert recorded[start:start + len(shown)] == shown
    assert any(line.strip().startswith("recording") for line in shown), "the quick look records videos: its line is missing"


SPEED_FILES = [("feed-forward, bf16", "ff_bf16.json"), ("feed-forward, fp32 NCHW", "ff_fp32_nchw.json"),
               ("feed-forward, fp32", "ff_fp32.json"), ("LSTM", "lstm_bf16.json")]


def test_the_speed_table_is_the_benchmarks_record():
    """docs/speed.md's loop table quotes tools.benchmark's JSON files in docs/speed/, cell by cell."""
    page = (ROOT / "docs" / "speed.md").read_text()
    table = page[page.index("| agent, precision | critic | env steps/s |"):].split("\n\n")[0].splitlines()[2:]
    agent, checked = "", 0
    for row in table:
        cells = [c.strip().strip("*") for c in row.strip("|").split("|")]
        agent = cells[0] or agent
        name = next(f for label, f in SPEED_FILES if agent.startswith(label))
        rec = json.loads((ROOT / "docs" / "speed" / name).read_text())["variants"][cells[1]]
        s = rec["summary"]
        assert _matches(s["sps"], cells[2]) and _matches(s["iteration_seconds"], cells[3]), (row, name)
        for k, cell in zip(("env", "inference", "update", "other"), cells[4:8]):
            assert _matches(100 * s["fraction"][k], cell.rstrip("%")), (row, k)
        assert _matches(rec["record"]["peak_rss_mib"] / 1024, cells[8]), (row, "peak RSS in GiB")
        checked += 1
    assert checked == 7


def test_the_cpu_kind_tables_are_the_tools_records():
    """Each docs/speed/cpu_<kind>.md is what tools.benchmarks.cpu_kinds writes from its .json, and
    docs/speed.md quotes its table row for row and its trunk line."""
    from tools.benchmarks.cpu_kinds import markdown

    page = (ROOT / "docs" / "speed.md").read_text()
    records = sorted((ROOT / "docs" / "speed").glob("cpu_*.json"))
    assert records
    for path in records:
        md = path.with_suffix(".md").read_text()
        assert markdown(json.loads(path.read_text())) == md, path.name
        quoted = [line for line in md.splitlines() if line.startswith("| ") or line.startswith("The conv trunk alone")]
        missing = [line for line in quoted if line not in page]
        assert len(quoted) > 3 and not missing, (path.name, missing)


def _triples(cells: list) -> list:
    return [re.match(r"([\d.]+) \[([\d.]+), ([\d.]+)\]", c.strip()).groups() for c in cells]


def test_navigations_table_2_is_the_paper_tables_record():
    """docs/navigation.md's Table 2 rows quote tools.paper_table's table2.md, every mean and interval."""
    def rows(text, header):
        block = text[text.index(header):].split("\n\n")[0].splitlines()[2:]
        return {r.strip("|").split("|")[0].strip(): [c.strip() for c in r.strip("|").split("|")[1:]] for r in block}

    record = rows((ROOT / "docs" / "navigation_results" / "table2.md").read_text(), "| system | val spl |")
    page = rows((ROOT / "docs" / "navigation.md").read_text(), "| system | chosen checkpoint")
    assert set(record) <= set(page), set(record) - set(page)
    for system, cells in record.items():
        for got, want in zip(_triples(page[system][1:7]), _triples(cells[:6])):
            assert all(_matches(float(w), g) for g, w in zip(got, want)), (system, got, want)


TRAINED_ALPHA_LABELS = {"2 clusters": "clusters_2", "8 clusters": "clusters_8", "wide gap": "wide_gap",
                        "no cue": "no_cue", "cue delayed": "delayed_cue", "shared goal": "shared_goal",
                        "32 units": "small_net", "16 scenes": "scenes_16", "512 scenes": "scenes_512"}


def test_the_grids_trained_alpha_table_is_the_tools_record():
    """docs/multiscene.md's table of the grid's trained α quotes regime_mechanism's mechanism_alpha.md, every
    setting and cell, and each setting's per-run JSON (docs/regime_map/trained_alpha/) has its 10 measured runs."""
    def rows(text, header):
        block = text[text.index(header):].split("\n\n")[0].splitlines()[2:]
        return {r.strip("|").split("|")[0].strip(): [c.strip() for c in r.strip("|").split("|")[1:]] for r in block}

    folder = ROOT / "docs" / "regime_map" / "trained_alpha"
    record = rows((folder / "mechanism_alpha.md").read_text(), "| setting | runs measured |")
    page = rows((ROOT / "docs" / "multiscene.md").read_text(), "runs by clusters with their own basis (0 / 1 / … / K) |")
    assert [TRAINED_ALPHA_LABELS.get(k, k) for k in page] == list(record)
    for label, cells in page.items():
        want = record[TRAINED_ALPHA_LABELS.get(label, label)]
        assert want[0] == f"{cells[0]} of 10", label
        assert cells[1:4] == want[1:4] and cells[5] == want[5], label  # accuracy, share, NMI; the counts
        train, test = want[4].split(" of ")[0].split(" / "), want[4].split(" of ")[1]
        assert cells[4] in (f"{train[0]} of {test}" if train[0] == train[1] else f"{want[4]}",), label
        runs = json.loads((folder / f"mechanism_{TRAINED_ALPHA_LABELS.get(label, label)}.json").read_text())["dynamic_runs"]
        assert len(runs) == 10 and all(r["alpha"] for r in runs), label


def _slug(heading: str) -> str:
    """GitHub's anchor for a heading: lower case, punctuation dropped (not - or _), spaces to hyphens."""
    text = re.sub(r"[`*]", "", heading.strip().lower())
    text = re.sub(r"\[([^\]]*)\]\([^)]*\)", r"\1", text)
    return re.sub(r"[^\w\- ]", "", text).replace(" ", "-")


def _anchors(page: Path) -> set:
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    seen, out = {}, set()
    for h in re.findall(r"^#+ (.+)$", text, flags=re.M):
        s = _slug(h)
        out.add(s if s not in seen else f"{s}-{seen[s]}")
        seen[s] = seen.get(s, 0) + 1
    return out


@pytest.mark.parametrize("page", PAGES, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_link_to_a_section_names_a_heading_that_exists(page):
    text = re.sub(r"```.*?```", "", page.read_text(), flags=re.S)
    broken = []
    for target, anchor in re.findall(r"\]\(([\w./-]*\.md)?#([^)\s]+)\)", text):
        linked = (page.parent / target) if target else page
        if linked.exists() and anchor not in _anchors(linked):
            broken.append(f"{target}#{anchor}")
    assert not broken, f"{page.relative_to(ROOT)} links to sections that do not exist: {broken}"


def test_the_slug_follows_githubs_rule():
    assert _slug("Before a long run: `--dry-run` and the memory preflight") == "before-a-long-run---dry-run-and-the-memory-preflight"
    assert _slug("Is it the paper's mechanism? The trained α") == "is-it-the-papers-mechanism-the-trained-α"
    assert _slug("Differences from allenai/savn and from the paper") == "differences-from-allenaisavn-and-from-the-paper"


def test_the_functional_tests_alpha_table_is_its_blocks_records():
    """multiscene.md's table of the functional test's runs (trained alpha beside its random-readout
    null, the probe of h) is final_summary of the committed block records; every block's
    checkpoints.md lists each checkpoint of its record as the tool prints it; each block ran the
    plan's arms, settings, seed and budget."""
    from src.analysis.trained_alpha import final_summary, load_blocks, table_row

    folder = ROOT / "docs" / "multiscene" / "functional"
    blocks = load_blocks(folder)
    assert blocks, "no block of the functional test is recorded"
    page = (ROOT / "docs" / "multiscene.md").read_text()
    table = re.search(r"<!-- functional-alpha:begin -->\n(.*?)<!-- functional-alpha:end -->", page, re.S).group(1)
    assert table == final_summary(blocks)
    for seed, (record, alpha) in blocks.items():
        assert record["critics"] == ["baseline", "dynamic", "oracle_after_cue"] and record["steps"] == 327680
        assert [r["setting"] for r in record["settings"]] == ["default", "delayed_cue", "shared_goal"]
        assert {r["seed"] for r in record["runs"]} == {int(seed)} and "trainer.checkpoint_every_n_updates=40" in record["overrides"]
        assert record["analysis"] == {"families": "measure", "p_key": "p_signflip",
                                      "log_ratio": ["pred_error_auc", "pred_error_final"]}
        listed = (folder / f"seed_{seed}" / "checkpoints.md").read_text()
        assert all(table_row(rec, split) in listed for rec in alpha for split in ("train", "test"))


def test_the_functional_plan_was_committed_before_its_first_record():
    """The plan's commit precedes every commit that touches a block's record (git log)."""
    def first_commit(path: str) -> int:
        out = subprocess.run(["git", "log", "--format=%ct", "--reverse", "--", path], cwd=ROOT, capture_output=True,
                             text=True).stdout.split()
        return int(out[0]) if out else None

    plan = first_commit("docs/multiscene/functional_plan.md")
    records = first_commit("docs/multiscene/functional")
    if plan is None or records is None:
        pytest.skip("no git history here (an exported tree)")
    assert plan <= records
    replication = first_commit("docs/multiscene/replication_no_cue")
    assert replication is None or first_commit("docs/multiscene/replication_no_cue_plan.md") <= replication
