"""The README's and the docs' links to a line of the code point at what they name."""

import re
from pathlib import Path

import pytest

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
