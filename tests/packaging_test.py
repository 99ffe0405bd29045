"""qdray's own packaging installs without setuptools' warnings (license as an SPDX string)."""

import warnings
from pathlib import Path

from setuptools.config.pyprojecttoml import apply_configuration
from setuptools.dist import Distribution
from setuptools.warnings import SetuptoolsWarning

ROOT = Path(__file__).resolve().parent.parent


def _setuptools_warnings(project_dir: Path) -> tuple[list[str], Distribution]:
    """The setuptools warnings that reading `project_dir`'s pyproject.toml raises.

    Only setuptools' own warnings count: the standard library's distutils deprecation is raised
    by whichever test of the worker first imports distutils, so it says nothing about qdray.
    """
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        dist = apply_configuration(Distribution(), project_dir / "pyproject.toml")
    messages = [
        f"{w.category.__name__}: {str(w.message).splitlines()[0]}"
        for w in caught
        if issubclass(w.category, SetuptoolsWarning)
    ]
    return messages, dist


def test_the_project_table_reads_without_a_setuptools_warning(monkeypatch):
    monkeypatch.chdir(ROOT)  # license-files and readme are relative to the project root
    messages, dist = _setuptools_warnings(ROOT)
    assert messages == []
    assert dist.metadata.license_expression == "MIT"
    assert (ROOT / "LICENSE").is_file()


def test_a_license_table_is_caught_by_the_same_check(tmp_path, monkeypatch):
    """The check above can fail: the old `license = {text = ...}` table warns through it."""
    (tmp_path / "pyproject.toml").write_text(
        '[project]\nname = "x"\nversion = "0"\nlicense = {text = "MIT"}\n'
    )
    monkeypatch.chdir(tmp_path)
    messages, _ = _setuptools_warnings(tmp_path)
    assert any("license" in m.lower() for m in messages), messages
