"""The dataset export benchmark in --quick mode: both studies built, every export complete, the
figures there and well formed (no timing or memory assertions: the figures live in
docs/datasets.md)."""

from __future__ import annotations

import json
import math
from pathlib import Path

import pytest

from benchmarks import dataset
from tests.benchmarks.test_benchmarks_quick import assert_well_formed, section

pytest.importorskip("datasets")
pytest.importorskip("minari")
pytest.importorskip("h5py")


@pytest.mark.slow
def test_dataset_quick(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    docs, figures = tmp_path / "datasets.md", tmp_path / "dataset.json"
    docs.write_text("# A study as datasets\n\n## Loading it\n\nkept as it is\n")
    assert dataset.main(["--quick", "--tracemalloc", "--json", str(figures), "--write-docs", "--docs", str(docs),
                         "--note", "nothing"]) == 0  # fmt: skip
    printed = capsys.readouterr().out
    result = json.loads(figures.read_text())

    small, large = dataset.QUICK["small"], dataset.QUICK["labels"]
    studies = {s["labels"]: s for s in result["studies"]}
    assert sorted(studies) == [small, large]
    for n, study in studies.items():
        assert study["segments"] == n // 2 + 2 * (n - n // 2)  # half ratings (one segment), half pairs
        assert study["database_mib"] > 0 and study["build_s"] > 0
    runs = {(r["labels"], r["export"]): r for r in result["runs"]}
    assert sorted(runs) == sorted((n, e) for n in studies for e in dataset.EXPORTS)
    for (n, kind), run in runs.items():
        assert run["check"] == "ok", (n, kind, run["check"])  # every label a row, every segment an episode
        assert run["rows"] == n
        assert run["wall_s"] > 0 and run["cpu_s"] > 0
        assert run["peak_mib"] >= run["rss_before_mib"] > 0
        assert math.isfinite(run["growth_mib"]) and run["growth_mib"] >= 0
        if kind == "dataset":
            assert run["episodes"] == studies[n]["segments"]
            assert set(run["phases"]) == {"parquet", "minari"}
            assert all(p["wall_s"] > 0 for p in run["phases"].values())
            assert sum(p["wall_s"] for p in run["phases"].values()) <= run["wall_s"] * 1.01
    assert set(result["traced_peak_mib"]) == {str(small), str(large)}
    assert all(v > 0 for v in result["traced_peak_mib"].values())

    text = section(docs.read_text(), dataset.HEADING)
    assert "Command: `.venv/bin/python -m benchmarks.dataset --quick" in text
    assert "Load average" in text and "Beside it: nothing" in text
    assert f"{large} ÷ {small}" in text and "dataset wall ÷ CSV wall" in text and "tracemalloc" in text
    assert_well_formed(text)
    assert section(docs.read_text(), "Loading it").strip() == "kept as it is"
    assert "feedback dataset" in printed and "added by the export" in printed


def test_the_command_shown_leaves_out_where_the_report_goes() -> None:
    argv = ["--labels", "300", "--json", "x.json", "--write-docs", "--docs=d.md", "--note", "a b", "--tracemalloc"]
    assert dataset.shown_command(argv) == ".venv/bin/python -m benchmarks.dataset --labels 300 --tracemalloc"
