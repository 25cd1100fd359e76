"""The study replay in --quick mode: the real web app and workers as processes, two scripted
participants through the whole study flow over the HTTP API; its CSV, plot and markdown
section are well formed, and labels were given in both conditions at about the paper's pace
(the learning itself is the full size's question, in docs/benchmarks.md)."""

from __future__ import annotations

import csv
import math
from collections import defaultdict
from pathlib import Path

import pytest

from benchmarks import study
from benchmarks.common import update_marked_section

CONDITION_S = 20.0


@pytest.mark.slow
def test_study_quick(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    markdown = tmp_path / "benchmarks.md"
    markdown.write_text("# Benchmarks\n\n## Load\n\nkept as it is\n")
    assert study.main(["--quick", "--out", str(tmp_path), "--markdown", str(markdown),
                       "--condition-minutes", str(CONDITION_S / 60), "--workers", "2"]) == 0

    with (tmp_path / "study-runs.csv").open(newline="") as f:
        rows = list(csv.DictReader(f))
    assert rows and list(rows[0]) == list(study.RUN_FIELDS)
    runs: dict[tuple[str, str], list[dict[str, str]]] = defaultdict(list)
    for row in rows:
        runs[(row["participant"], row["condition"])].append(row)
    # Two participants, each in both conditions, one per order.
    assert sorted(runs) == [(p, c) for p in ("1", "2") for c in ("preference", "rating-2")]
    orders = {row["participant"]: row["order"] for row in rows}
    assert sorted(orders.values()) == ["preference→rating", "rating→preference"]
    for (participant, condition), run_rows in runs.items():
        steps = [int(r["env_steps"]) for r in run_rows]
        assert steps == sorted(steps) and steps[-1] >= 4096, (participant, condition)
        assert all(math.isfinite(float(r["true_return"])) for r in run_rows if r["true_return"])
        given = [int(r["labels_given"]) for r in run_rows]
        assert given == sorted(given)  # labels given by each rollout's end

    assert (tmp_path / "study-HalfCheetah-v5.png").stat().st_size > 10_000
    text = markdown.read_text()
    assert "## Load\n\nkept as it is\n" in text
    assert text.count(study.SECTION_START) == 1 and text.count(study.SECTION_END) == 1
    section = text[text.index(study.SECTION_START):]
    # The table: one row per participant and condition, with the labels given in it.
    table = [line.split(" | ") for line in section.splitlines() if line.startswith("| ") and "---" not in line][1:]
    assert len(table) == 4
    for cells in table:
        condition, labels_given = cells[0].strip("| "), int(cells[2])
        # At the paper's pace a condition of 20 s holds 4 ratings (one each 4.3 s) or 2
        # preferences (6.9 s): never more, and most of them unless the clips ran late.
        paced = int(CONDITION_S / (60 / study.per_minute("rating" if condition.startswith("rating") else "preference")))
        assert max(1, paced // 2) <= labels_given <= paced, (cells, paced)
    assert "## Study replay" in text and "![study replay](study-HalfCheetah-v5.png)" in section
    # No learning benchmark CSV beside it: said so, no number made up.
    assert "no `true-reward` rows for HalfCheetah-v5" in section
    assert "rating-2" in section and "preference" in section
    printed = capsys.readouterr().out
    assert "study replay, HalfCheetah-v5" in printed


def test_the_ppo_ceiling_is_read_from_the_learning_benchmark_at_equal_steps(tmp_path: Path) -> None:
    path = tmp_path / "learning-runs.csv"
    fields = ("env", "condition", "seed", "env_steps", "true_return", "episodes", "true_return_last100",
              "labels_used", "queries_asked", "reward_accuracy", "reward_spearman", "wall_s")
    with path.open("w", newline="") as f:
        writer = csv.DictWriter(f, fieldnames=fields)
        writer.writeheader()
        for seed, returns in enumerate([(0.0, 100.0, 900.0), (0.0, 300.0, 1100.0)]):
            for i, value in enumerate(returns):
                writer.writerow({"env": "HalfCheetah-v5", "condition": "true-reward", "seed": seed,
                                 "env_steps": 1000 * (i + 1), "true_return": value, "episodes": 1,
                                 "true_return_last100": value, "labels_used": 0, "queries_asked": 0,
                                 "reward_accuracy": "", "reward_spearman": "", "wall_s": i})
            writer.writerow({"env": "HalfCheetah-v5", "condition": "rating-2", "seed": seed, "env_steps": 3000,
                             "true_return": 5.0, "episodes": 1, "true_return_last100": 5.0, "labels_used": 1,
                             "queries_asked": 1, "reward_accuracy": "", "reward_spearman": "", "wall_s": 1})
    at_2000 = study.true_reward_ceiling(path, "HalfCheetah-v5", 2000, episodes=1)
    assert at_2000 is not None and at_2000.seeds == 2 and at_2000.at_steps == 2000
    assert at_2000.final == pytest.approx(200.0) and at_2000.se == pytest.approx(100.0)
    longer = study.true_reward_ceiling(path, "HalfCheetah-v5", 10_000, episodes=1)
    assert longer is not None and longer.at_steps == 3000 and longer.final == pytest.approx(1000.0)
    assert study.true_reward_ceiling(path, "Hopper-v5", 2000, episodes=1) is None
    assert study.true_reward_ceiling(tmp_path / "missing.csv", "HalfCheetah-v5", 2000, episodes=1) is None


def test_a_marked_section_is_replaced_in_place_and_nothing_else_changes(tmp_path: Path) -> None:
    path = tmp_path / "b.md"
    path.write_text("# Benchmarks\n\n## A\n\na\n")
    first = f"{study.SECTION_START}\none\n{study.SECTION_END}"
    update_marked_section(path, "Study replay", study.SECTION_START, study.SECTION_END, first)
    path.write_text(path.read_text() + "\n## B\n\nb\n")
    update_marked_section(path, "Study replay", study.SECTION_START, study.SECTION_END,
                          f"{study.SECTION_START}\ntwo\n{study.SECTION_END}")
    assert path.read_text() == (f"# Benchmarks\n\n## A\n\na\n\n## Study replay\n\n{study.SECTION_START}\ntwo\n"
                                f"{study.SECTION_END}\n\n## B\n\nb\n")
    with pytest.raises(ValueError):
        update_marked_section(path, "Study replay", study.SECTION_START, study.SECTION_END, "no markers")
