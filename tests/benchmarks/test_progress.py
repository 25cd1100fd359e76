"""Progress lines of a grid's runs, read from the runs' own folders."""

from __future__ import annotations

import threading
from pathlib import Path

import pytest

from benchmarks import progress
from benchmarks.learning import cli, grid
from benchmarks.progress import RunProgress


def test_a_line_gives_steps_labels_return_and_the_time_left() -> None:
    line = RunProgress("E rating-5 seed 0", 250_000, 1_000_000, 300, 1000, 123.4, 500.0).line()
    assert line.startswith("E rating-5 seed 0:  25%")
    assert "250k/1.00M" in line and "labels 300/1000" in line and "return 123" in line
    assert "[08:20<25:00" in line  # a quarter in 500 s: 1,500 s to go at that pace
    assert "return –" in RunProgress("E", 10, 100, 0, 0, float("nan"), 1.0).line()


def test_a_runs_first_row_gives_no_pace_rather_than_a_billion_steps_a_second() -> None:
    line = RunProgress("E preference seed 0", 16_000, 1_000_000, 0, 1000, float("nan"), 8e-06).line()
    assert "16.0k/1.00M" in line and "G steps/s" not in line and "? steps/s" in line


@pytest.mark.slow
def test_the_quick_grids_runs_read_back_finished_with_their_labels(tmp_path: Path) -> None:
    configs = grid.build_configs(grid.QUICK_SIZE, terminate=False, quick=True)
    work = tmp_path / "runs"
    assert cli.main(["--quick", "--jobs", "1", "--out", str(tmp_path), "--work", str(work), "--no-markdown",
                          "--conditions", "rating-4"]) == 0
    found = progress.progress_of(configs, lambda c: grid.run_dir(work, c), grid.condition_of)
    assert [p.name for p in found] == ["rating-4"]  # the others never started
    assert found[0].finished and found[0].labels == found[0].label_budget == grid.QUICK_SIZE.label_budget


def test_watch_writes_a_line_per_run_that_stepped_on(monkeypatch: pytest.MonkeyPatch) -> None:
    states = iter([
        [RunProgress("a", 10, 100, 0, 0, 1.0, 1.0), RunProgress("b", 100, 100, 0, 0, 1.0, 1.0)],
        [RunProgress("a", 10, 100, 0, 0, 1.0, 1.0)],  # not stepped on: no line
        [RunProgress("a", 20, 100, 0, 0, 1.0, 2.0)],
    ])
    stop = threading.Event()

    def progress_of(*_: object) -> list[RunProgress]:
        try:
            return next(states)
        except StopIteration:
            stop.set()
            return []

    monkeypatch.setattr(progress, "progress_of", progress_of)
    lines: list[str] = []
    progress.watch([], lambda c: Path(), str, every_s=0.001, stop=stop, write=lines.append)
    assert [line.split(":")[0] for line in lines] == ["a", "a"]  # b had finished
    assert "20.0/100" in lines[1]
