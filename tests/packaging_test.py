"""qdray's own packaging installs without setuptools' warnings (license as an SPDX string)."""

import warnings
from pathlib import Path

from setuptools.config.pyprojecttoml import apply_configuration
from setuptools.dist import Distribution

ROOT = Path(__file__).resolve().parent.parent


def test_the_project_table_reads_without_a_setuptools_warning(monkeypatch):
    monkeypatch.chdir(ROOT)  # license-files and readme are relative to the project root
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        dist = apply_configuration(Distribution(), ROOT / "pyproject.toml")
    messages = [f"{w.category.__name__}: {str(w.message).splitlines()[0]}" for w in caught]
    assert messages == []
    assert dist.metadata.license_expression == "MIT"
    assert (ROOT / "LICENSE").is_file()
