"""The README's and the docs' links to a line of the code point at what they name."""

import json
import re
from pathlib import Path

import pytest
from conftest import load_script

ROOT = Path(__file__).resolve().parents[1]
# [`Name`](qdray/x.py#L12) or [`Class.method`](qdray/x.py#L12)
LINK = re.compile(r"\[`([A-Za-z_][\w.]*)`\]\((qdray/[\w/]+\.py)#L(\d+)\)")
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
LINKS = [(doc.name, *match.groups()) for doc in DOCS for match in LINK.finditer(doc.read_text())]


def test_the_docs_have_line_links_to_check():
    assert len(LINKS) >= 5


@pytest.mark.parametrize(("doc", "name", "path", "line"), LINKS)
def test_a_line_link_points_at_the_definition_it_names(doc, name, path, line):
    lines = (ROOT / path).read_text().splitlines()
    target = lines[int(line) - 1] if int(line) <= len(lines) else ""
    last = name.split(".")[-1]
    assert re.match(rf"\s*(async\s+)?(def|class)\s+{re.escape(last)}\b", target), (
        f"{doc}: [{name}]({path}#L{line}) points at {target.strip()!r}"
    )


def test_the_ant_es_sections_table_is_budget_mds_at_4e6():
    """docs/results.md's ES-family table on ANT-MAZE is the committed budget.md's
    (analysis/ant_budget.py --write-docs)."""
    budget = load_script("ant_budget")
    written = budget.docs_embedded((ROOT / "docs" / "results.md").read_text())
    assert written, "docs/results.md has no ANT-ES-TABLE table"
    committed = (ROOT / "results" / "ant_maze" / "qdray-ant-es" / "budget.md").read_text()
    assert written == budget.docs_table(committed), (
        "docs/results.md's ANT-ES table differs from budget.md: "
        ".venv/bin/python analysis/ant_budget.py --write-docs"
    )


def _results_table():
    return load_script("results_table")


@pytest.mark.parametrize("doc", ["README.md", "docs/results.md"])
def test_a_docs_results_table_is_the_one_the_committed_summaries_give(doc):
    table = _results_table()
    written = table.embedded((ROOT / doc).read_text())
    assert written is not None, f"{doc} has no results table markers"
    assert written == table.tables()[doc], (
        f"{doc}'s results table differs from results/: python analysis/results_table.py --write"
    )


def test_a_results_cell_follows_its_summaries(tmp_path):
    table = _results_table()
    for seed, best, goal in ((0, -26.44, 1000), (1, -125.91, None)):
        summary = {
            "best_return": best,
            "goal_reached_at": goal,
            "exploration_goal_reached_at": None,
        }
        (tmp_path / f"qd-td3-seed{seed}.json").write_text(json.dumps(summary))
    row = table.Row("Table 1", "POINT-MAZE", "qd-td3", "2e5", None, None, "s", "make run")
    assert (
        table.cell(row, table.Seeds(str(tmp_path), (0, 1))) == "-26.4, -125.9 (1 of 2 at the goal)"
    )
    # an older summary, from before the archive's own goal count, says nothing of the goal
    (tmp_path / "qd-td3-seed1.json").write_text(
        json.dumps({"best_return": -30.0, "goal_reached_at": 5})
    )
    assert table.cell(row, table.Seeds(str(tmp_path), (1,))) == "-30.0"
    with pytest.raises(SystemExit, match="missing"):
        table.cell(row, table.Seeds(str(tmp_path), (7,)))


def _slug(heading: str) -> str:
    """GitHub's anchor of a markdown heading."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def _anchors(path: Path) -> set[str]:
    text = re.sub(r"```.*?```", "", path.read_text(), flags=re.S)
    headings = {_slug(m.group(1)) for m in re.finditer(r"^#+\s+(.+)$", text, flags=re.M)}
    return headings | set(re.findall(r'<a id="([\w-]+)"></a>', text))


MD_LINK = re.compile(r"\]\(((?:[\w./-]+\.md)?)#([\w-]+)\)")


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: p.name)
def test_a_link_to_a_section_finds_its_heading(doc):
    broken = []
    for match in MD_LINK.finditer(doc.read_text()):
        target = (doc.parent / match.group(1)) if match.group(1) else doc
        if not target.is_file() or match.group(2) not in _anchors(target):
            broken.append(f"{match.group(1) or doc.name}#{match.group(2)}")
    assert broken == []


def test_the_readme_stays_a_front_page():
    lines = (ROOT / "README.md").read_text().splitlines()
    assert len(lines) <= 160, f"README.md has {len(lines)} lines: the details go to docs/"
