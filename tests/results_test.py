"""The committed results (``git ls-files results/``) hold no path of the machine that made them
and no link into its MLflow store, neither of which travels with a clone: a summary names the
run's files from its own folder (qdray.summary), and its MLflow run by id alone."""

from __future__ import annotations

import json
import re
import subprocess

import pytest
from conftest import ROOT

#: The committed files that are text (the figures are not read).
TEXT = (".json", ".csv", ".md", ".txt", ".toml", ".tsv")
#: A JSON string that is an absolute path: POSIX (``/work/...``) or Windows (``C:\\...``).
ABSOLUTE = re.compile(r"^(?:/[^\s/]|[A-Za-z]:[\\/])")
#: An absolute path in any text: one under a machine's usual top folders.
MACHINE = re.compile(
    r"(?<![\w.~-])/(?:work|home|check|tmp|root|mnt|Users|var|private|opt|scratch|data)/"
)
#: A page of the MLflow UI: ``http://127.0.0.1:5000/#/experiments/3/runs/<id>``.
UI_PAGE = re.compile(r"https?://\S*#/experiments/")
#: The summary key that held such a page until summaries left it out.
STORE_KEY = "mlflow_run_url"


def tracked_results() -> list[str]:
    """The text files under results/ that git tracks (the test skips outside a checkout)."""
    try:
        out = subprocess.run(
            ["git", "ls-files", "-z", "results/"],
            cwd=ROOT,
            capture_output=True,
            text=True,
            timeout=30,
        )
    except (OSError, subprocess.SubprocessError) as err:
        pytest.skip(f"no git here to list the committed results: {err}")
    if out.returncode != 0:
        pytest.skip(f"not a git checkout: {out.stderr.strip()}")
    return [f for f in out.stdout.split("\0") if f.endswith(TEXT)]


def _strings(value, where: str = ""):
    """(where, string) of every string value in a JSON document, nested ones too."""
    if isinstance(value, dict):
        for k, v in value.items():
            yield from _strings(v, f"{where}.{k}")
    elif isinstance(value, list):
        for i, v in enumerate(value):
            yield from _strings(v, f"{where}[{i}]")
    elif isinstance(value, str):
        yield where, value


def machine_paths(name: str, text: str) -> list[str]:
    """Where the committed file ``name`` (its ``text``) names a path of this machine."""
    found = [
        f"{name}: {m.group(0)}... in {line.strip()[:120]!r}"
        for line in text.splitlines()
        for m in [MACHINE.search(line)]
        if m
    ]
    if name.endswith(".json"):
        for where, value in _strings(json.loads(text)):
            if ABSOLUTE.match(value):
                found.append(f"{name}: {where} = {value!r}")
    return found


def store_links(name: str, text: str) -> list[str]:
    """Where the committed file ``name`` points into an MLflow store: a run's UI page, or the
    summary key that held one."""
    found = [f"{name}: {m.group(0)}" for m in UI_PAGE.finditer(text)]
    if STORE_KEY in text:
        found.append(f"{name}: {STORE_KEY}")
    return found


def test_the_committed_results_name_no_path_of_this_machine():
    files = tracked_results()
    assert files, "no committed results found"
    found = [p for f in files for p in machine_paths(f, (ROOT / f).read_text())]
    assert not found, f"{len(found)} machine paths:\n" + "\n".join(found[:40])


def test_the_committed_results_link_no_mlflow_store():
    found = {f: store_links(f, (ROOT / f).read_text()) for f in tracked_results()}
    wrong = [link for links in found.values() for link in links]
    assert not wrong, f"{len(wrong)} links into an MLflow store:\n" + "\n".join(wrong[:40])


@pytest.mark.parametrize(
    ("text", "name", "caught"),
    [
        ('{"checkpoint": "/work/main/checkpoints/a/checkpoint.pt"}', "s.json", True),
        ('{"checkpoint": "run/checkpoints/a/checkpoint.pt"}', "s.json", False),
        ('{"checkpoint": "../../checkpoints/a/checkpoint.pt"}', "s.json", False),
        ('{"runs": [{"coverage_map": "/srv/x/coverage.png"}]}', "s.json", True),
        ('{"env": "qdray/PointMaze-v0", "note": "10 / 20 ratio"}', "s.json", False),
        ("| run | /tmp/e2e/coverage.png |", "results.md", True),
        ("seed,path\n0,/home/me/run\n", "curves.csv", True),
        ("the ratio 1/2 and and/or", "results.md", False),
    ],
)
def test_a_machine_path_is_caught_where_it_is(text, name, caught):
    assert bool(machine_paths(name, text)) == caught


def test_a_link_into_a_store_is_caught():
    assert store_links("s.json", '{"mlflow_run_url": null}')
    assert store_links("r.md", "[run](http://127.0.0.1:5000/#/experiments/3/runs/abc)")
    assert not store_links("s.json", '{"mlflow_run_id": "abc"}')
