"""The Learning section of docs/benchmarks.md is what the committed CSVs give: its tables,
claims and class-spread lines are rebuilt from docs/learning-*.csv and must be the same."""

from __future__ import annotations

import shutil
from pathlib import Path

from benchmarks.learning import cli, report

DOCS = Path(__file__).resolve().parents[2] / "docs"


def _section(text: str) -> str:
    return text[text.index(report.SECTION_START): text.index(report.SECTION_END)]


def test_the_learning_section_is_rebuilt_unchanged_from_the_committed_csvs(tmp_path: Path) -> None:
    for name in ("learning-runs.csv", "learning-rounds.csv", "benchmarks.md"):
        shutil.copy(DOCS / name, tmp_path / name)
    assert cli.main(["--replot", "--out", str(tmp_path), "--markdown", str(tmp_path / "benchmarks.md")]) == 0
    rebuilt = _section((tmp_path / "benchmarks.md").read_text())
    committed = _section((DOCS / "benchmarks.md").read_text())
    assert rebuilt == committed, "docs/benchmarks.md's Learning section differs from its CSVs: run --replot"


def test_the_default_paths_are_the_repositorys() -> None:
    assert cli.ROOT == DOCS.parent
    assert (cli.ROOT / "docs" / "benchmarks.md").is_file()
